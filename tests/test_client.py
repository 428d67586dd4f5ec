"""clients/client.py and the match-to-sample loop, against the real engine."""

import asyncio
from itertools import pairwise

import pydantic
import pytest
from harness import free_port, stop_cleanly, unique_agent

from clients.client import EngineClient, EngineError, from_engine, hyperparameter_payload
from clients.embedded import EmbeddedEngine
from clients.match_to_sample_demo import blueprint_hyperparameters, run_match_to_sample
from protocol.hyperparameters import DEFAULT_HYPERPARAMETERS, Hyperparameters
from protocol.outbound import EngineInfo

# What seed 3's 80 random moves earn in its world (clients.match_to_sample, seeded).
EXPLORE_REWARDS_OF_SEED_3 = 2


def test_hyperparameter_payload_takes_any_spelling_and_models() -> None:
    assert hyperparameter_payload(learning_rate=0.01, MaxActions=3) == {
        "LearningRate": 0.01,
        "MaxActions": 3,
    }
    wire = hyperparameter_payload(Hyperparameters(nodes=16), batch_size=8)
    assert wire["Nodes"] == 16 and wire["BatchSize"] == 8 and wire["Activation"] == "elu"
    with pytest.raises(TypeError, match="not a hyperparameter"):
        hyperparameter_payload(learnin_rate=0.01)


def test_blueprint_messages_carry_every_hyperparameter() -> None:
    hp = blueprint_hyperparameters()
    # Every key of its algorithm's (a DQN's, as NeuroStudio's), none that a DQN would refuse.
    assert set(hyperparameter_payload(hp)) == set(DEFAULT_HYPERPARAMETERS.to_message())
    assert "ClipRange" not in hyperparameter_payload(hp)
    assert (hp.max_actions, hp.obs_reducer) == (8, 10000)


async def test_the_client_reads_a_newer_engine_that_sends_keys_it_does_not_know(client) -> None:
    info = client.engine_info.to_wire()
    newer = {**info, "Cluster": "eu-1", "Defaults": {**info["Defaults"], "FutureOption": 3}}
    assert from_engine(EngineInfo, newer) == client.engine_info
    wrong = {**newer, "ProtocolVersion": "one"}  # a known key of the wrong type still fails
    with pytest.raises(pydantic.ValidationError, match="ProtocolVersion"):
        from_engine(EngineInfo, wrong)


async def test_the_whole_match_to_sample_loop_runs_in_lockstep(client) -> None:
    agent = unique_agent("mts")
    losses, answers = [], []  # answers: ("call" or "predict", the Prediction), in order
    client.on_loss(losses.append)
    for kind, name in (("call", "call_learning_engine"), ("predict", "predict")):
        method = getattr(client, name)

        async def recorded(*args, _kind=kind, _method=method, **kwargs):
            answer = await _method(*args, **kwargs)
            answers.append((_kind, answer))
            return answer

        setattr(client, name, recorded)
    result = await run_match_to_sample(
        client, seed=3, explore_steps=80, exploit_steps=10, agent=agent
    )
    assert (result.explore.steps, result.exploit.steps) == (80, 10)
    # Random moves in a seeded world: the same rewards every run, whatever the engine learns.
    assert result.explore.rewards == EXPLORE_REWARDS_OF_SEED_3
    # 80 calls, then for each exploit step a Predict (after training caught up) and its call.
    assert [kind for kind, _ in answers] == ["call"] * 80 + ["predict", "call"] * 10
    calls = [a for kind, a in answers if kind == "call"]
    assert [a.step for a in calls] == list(range(1, 91))  # each call answered, in order
    batch = blueprint_hyperparameters().batch_size
    for (_, before), (kind, answer) in pairwise(answers):
        caught_up = before.model_version + before.pending_rounds
        if kind == "predict":
            # Lockstep: every round due at the call before it had run, and none more.
            assert (answer.model_version, answer.pending_rounds) == (caught_up, 0), answer
            assert answer.step == before.step and not answer.explored
            # The action is the learned values' best (keys 1..MaxActions).
            assert answer.action == 1 + answer.q_values.index(max(answer.q_values)), answer
        elif before.step < 80:  # explore: each call waited for the one before it to train
            assert answer.model_version == caught_up, (before, answer)
            assert answer.pending_rounds == (1 if answer.step >= batch else 0), answer
    await client.wait_for_training(calls[-1], timeout=30)
    status = (await client.status(agent)).brains[0]
    rounds_due = 90 - batch + 1  # one round per call from the one that fills a batch
    assert (status.step, status.model_version, status.rounds_skipped) == (90, rounds_due, 0)
    assert [loss.model_version for loss in losses] == list(range(1, rounds_due + 1))
    assert all(loss.agent == agent for loss in losses)


async def test_wait_for_training_waits_for_the_rounds_pending_at_an_answer(client) -> None:
    agent = unique_agent("wait")
    small = {"batch_size": 2, "buffer_size": 50, "max_actions": 3}
    prediction = None
    for i in range(6):
        prediction = await client.call_learning_engine(
            agent=agent,
            action_selected=1 + i % 3,
            reward=float(i % 2),
            observations="101",
            previous_observations="101",
            **small,
        )
    await client.wait_for_training(prediction, timeout=30)
    status = (await client.status(agent)).brains[0]
    assert status.model_version >= prediction.model_version + prediction.pending_rounds
    assert status.model_version + status.rounds_skipped == 5  # one round per call from the 2nd


async def test_wait_for_training_with_a_lag_leaves_that_many_rounds_running(client) -> None:
    agent = unique_agent("lag")
    # Slow rounds (many epochs of a wide net), so several are still pending at the answer.
    slow = {"batch_size": 2, "buffer_size": 50, "epochs": 100, "nodes": 1024, "max_actions": 3}
    answers = []
    for i in range(5):
        answers.append(
            await client.call_learning_engine(
                agent=agent,
                action_selected=1 + i % 3,
                reward=float(i % 2),
                observations="101",
                previous_observations="101",
                **slow,
            )
        )
    last = answers[-1]
    assert last.pending_rounds >= 2
    await client.wait_for_training(last, timeout=60, lag=last.pending_rounds)  # nothing to wait
    assert (await client.status(agent)).brains[0].pending_rounds >= 1
    await client.wait_for_training(last, timeout=60, lag=1)
    done = (await client.status(agent)).brains[0]
    assert done.model_version >= last.model_version + last.pending_rounds - 1


async def test_errors_raise_engine_error_and_reach_the_error_handler(client) -> None:
    seen = []
    client.on_error(seen.append)
    with pytest.raises(EngineError) as caught:
        await client.call_learning_engine(
            agent=unique_agent(), action_selected=0, reward=0.0, observations="1"
        )
    fields = [p.field for p in caught.value.reply.errors]
    assert "ActionSelected" in fields and "ActionSelected" in str(caught.value)
    for _ in range(50):
        if seen:
            break
        await asyncio.sleep(0.01)
    assert seen and seen[0].event == "CallLearningEngine"


async def test_reset_and_logs(client) -> None:
    agent = unique_agent()
    logs = []
    client.on_log(logs.append)
    await client.call_learning_engine(
        agent=agent, action_selected=1, reward=0.0, observations="1", previous_observations="0"
    )
    reply = await client.reset(agent)
    assert reply.level == "info" and "reset" in reply.message
    assert (await client.status(agent)).brains[0].step == 0
    assert any("new brain" in log.message for log in logs)


async def test_the_client_reconnects_when_the_engine_comes_back() -> None:
    """Like the Unreal plugin: the game keeps running while the engine restarts."""
    port = free_port()
    first = EmbeddedEngine(["--port", str(port)])
    first.start()
    engine = EngineClient(f"http://127.0.0.1:{port}", reconnection=True, timeout=20)
    try:
        await engine.connect()
        await asyncio.to_thread(stop_cleanly, first)
        for _ in range(200):
            if not engine.connected:
                break
            await asyncio.sleep(0.05)
        assert not engine.connected
        second = EmbeddedEngine(["--port", str(port)])
        await asyncio.to_thread(second.start)
        try:
            for _ in range(300):  # python-socketio retries with a back-off of up to 5 s
                if engine.connected:
                    break
                await asyncio.sleep(0.05)
            assert engine.connected
            prediction = await engine.call_learning_engine(
                agent="back",
                action_selected=1,
                reward=0.0,
                observations="1",
                previous_observations="1",
            )
            assert prediction.step == 1  # a new engine: brains live in memory only, for now
        finally:
            await engine.disconnect()
            await asyncio.to_thread(stop_cleanly, second)
    finally:
        first.stop()


async def test_msgpack_works_when_both_sides_choose_it() -> None:
    with pytest.raises(ValueError, match="serializer"):
        EngineClient(serializer="xml")
    with EmbeddedEngine(["--serializer", "msgpack"]) as started:
        async with EngineClient(started.url, serializer="msgpack") as engine:
            assert engine.engine_info is not None  # the connect event came through msgpack
            agent = unique_agent()
            answer = await engine.call_learning_engine(
                agent=agent,
                action_selected=2,
                reward=1.0,
                observations="1011",
                previous_observations="0011",
            )
            assert 1 <= answer.action <= DEFAULT_HYPERPARAMETERS.max_actions
            # Bad input is refused the same way, and nothing is stored from it.
            with pytest.raises(EngineError) as caught:
                await engine.call_learning_engine(
                    agent=agent, action_selected=0, reward=0.0, observations="1011"
                )
            assert [p.field for p in caught.value.reply.errors] == ["ActionSelected"]
            assert (await engine.status(agent)).brains[0].step == 1
        await asyncio.to_thread(stop_cleanly, started)
