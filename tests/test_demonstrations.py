"""Learning from demonstrations (protocol 1.2): kept apart from the replay buffer, their
n-step returns and large-margin term, the pre-training, persistence and a lost training
process, refusals, and demonstration files, through a real engine where a game would see it."""

import asyncio
import base64
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from harness import Recorder, fields_of, problem_of, steady, transition, unique_agent
from test_brain import brain, deliver, observe, sent, started

from clients.client import EngineClient, EngineError
from clients.demonstrations import (
    DemonstrationFileError,
    DemonstrationWriter,
    read_demonstrations,
)
from clients.embedded import EmbeddedEngine
from clients.experts import record_expert
from protocol.hyperparameters import Hyperparameters
from server.common.messages import Add, Create, Transition
from server.learning.dqn import qnet
from server.learning.dqn.learner import Learner
from server.learning.ppo.learner import PPOLearner
from server.learning.shared.demos import DemoStore
from server.storage import wal

CPU = torch.device("cpu")
HP = Hyperparameters(batch_size=4, buffer_size=8, epochs=1, max_actions=3)
# Two states, each with its demonstrated action; no reward: only the margin teaches them.
LEFT, RIGHT = [1.0, 0.0], [0.0, 1.0]
TAUGHT = {tuple(LEFT): 2, tuple(RIGHT): 3}
SMALL = {"MaxActions": 3, "BatchSize": 4, "BufferSize": 16}


def features(*values: float) -> np.ndarray:
    return np.array(values, np.float32)


def demo(obs, action, reward=0.0, next_obs=None, done=False, instance=1, last=0) -> Transition:
    next_obs = obs if next_obs is None else next_obs
    return Transition(
        features(*obs),
        last,
        action,
        reward,
        features(*next_obs),
        done,
        instance=instance,
        demonstration=True,
    )


# -- the store ------------------------------------------------------------------------------


def test_a_demonstration_episode_gives_n_step_returns_that_stop_at_its_end() -> None:
    store = DemoStore(16, 1)
    for i in range(4):  # states 0..3, the reward at the last step, then Done
        store.add(demo([i], 1, 1.0 if i == 3 else 0.0, [i + 1], done=i == 3, last=1 if i else 0))
    drawn = store.sample(400, np.random.default_rng(0), gamma=0.5, n=10)
    by_state = {
        float(o[0]): (r, s, d)
        for o, r, s, d in zip(
            drawn.n_step.obs,
            drawn.n_step.reward,
            drawn.n_step.steps,
            drawn.n_step.done,
            strict=True,
        )
    }
    assert by_state == {
        0.0: (pytest.approx(0.125), 4, True),
        1.0: (pytest.approx(0.25), 3, True),
        2.0: (pytest.approx(0.5), 2, True),
        3.0: (pytest.approx(1.0), 1, True),
    }
    # The one-step rows are the transitions as stored.
    assert set(drawn.one_step.steps.tolist()) == {1}
    assert drawn.one_step.reward[drawn.one_step.obs[:, 0] == 0].max() == 0.0


def test_links_follow_an_episode_only_where_the_next_step_starts_where_it_ended() -> None:
    store = DemoStore(16, 1)
    store.add(demo([0], 1, 0.0, [1], instance=1))
    store.add(demo([5], 1, 1.0, [6], instance=2, done=True))  # another NPC's
    store.add(demo([9], 1, 1.0, [9], instance=1, done=True))  # not from state 1: no link
    drawn = store.sample(200, np.random.default_rng(1), gamma=0.9, n=5)
    first = drawn.n_step.obs[:, 0] == 0
    assert set(drawn.n_step.steps[first].tolist()) == {1}  # bootstraps from state 1 itself
    assert drawn.n_step.next_obs[first, 0].tolist() == [1.0] * int(first.sum())


def test_beyond_its_capacity_the_oldest_demonstration_leaves_and_links_stay_valid() -> None:
    store = DemoStore(3, 1)
    for i in range(5):
        store.add(demo([i], 1, float(i), [i + 1], last=1 if i else 0))
    assert len(store) == 3
    assert sorted(store.to_arrays()["obs"][:, 0].tolist()) == [2.0, 3.0, 4.0]
    again = DemoStore(3, 1)
    again.load_arrays(store.to_arrays())
    drawn = again.sample(100, np.random.default_rng(2), gamma=1.0, n=3)
    returns = {
        float(o[0]): float(r) for o, r in zip(drawn.n_step.obs, drawn.n_step.reward, strict=True)
    }
    assert returns == {2.0: 9.0, 3.0: 7.0, 4.0: 4.0}  # 2+3+4, 3+4, 4
    smaller = store.resized(2)
    assert sorted(smaller.to_arrays()["obs"][:, 0].tolist()) == [3.0, 4.0]


def test_the_margin_term_is_zero_once_the_demonstrated_action_leads_by_the_margin() -> None:
    q = torch.tensor([[1.0, 2.0, 0.0], [1.0, 1.5, 0.0]])
    action, marked = torch.tensor([1, 1]), torch.tensor([1.0, 1.0])
    # Row 1: 2.0 leads 1.0 by 1.0 > 0.8; row 2: 1.5 leads by 0.5, short of 0.8 by 0.3.
    assert qnet.margin_loss(q, action, marked, 0.8).item() == pytest.approx(0.3 / 2)
    assert qnet.margin_loss(q, action, torch.tensor([1.0, 0.0]), 0.8).item() == 0.0


# -- the learner ----------------------------------------------------------------------------


def test_own_transitions_never_push_a_demonstration_out() -> None:
    learner = Learner(HP, 2, CPU, seed=0)
    for _ in range(5):
        learner.add(demo(LEFT, 2))
    for i in range(100):
        learner.add(Transition(features(i, 0), 0, 1, 0.0, features(i, 0), False))
    assert len(learner.buffer) == 8 and len(learner.demos) == 5


def test_demonstrations_alone_teach_their_actions_before_the_first_own_transition() -> None:
    hp = HP.model_copy(update={"demo_pretrain_steps": 300})
    learner = Learner(hp, 2, CPU, seed=0)
    for obs, action in TAUGHT.items():
        for _ in range(3):
            learner.add(demo(obs, action))
    assert learner.train_round().buffer_fill == 0  # a round on demonstrations alone
    learner.add(Transition(features(*LEFT), 0, 1, 0.0, features(*RIGHT), False))
    pretraining = learner.train_round()
    assert pretraining.epochs == 300  # the pre-training: one round of DemoPretrainSteps
    assert learner.train_round().epochs == 1  # and once only
    for obs, action in TAUGHT.items():
        state = torch.tensor([[*obs, 1.0, 0.0, 0.0, 0.0]])  # LastAction 0, one-hot
        with torch.no_grad():
            assert int(learner.net(state).argmax()) + 1 == action


def test_a_learners_demonstrations_and_pretraining_state_go_into_its_checkpoint() -> None:
    learner = Learner(HP, 2, CPU, seed=0)
    for i in range(3):
        learner.add(demo([float(i), 0.0], 2, next_obs=[float(i + 1), 0.0], last=2 if i else 0))
    _, arrays, _, facts = learner.checkpoint(with_buffer=False)  # demonstrations all the same
    assert facts["demonstrations"] == 3
    made = Learner.from_checkpoint(HP, 2, CPU, 0, arrays, None, facts)
    assert len(made.demos) == 3 and not made.demos.pretrained
    drawn = made.demos.store.sample(50, np.random.default_rng(0), 1.0, 5)
    assert max(drawn.n_step.steps.tolist()) == 3  # the episode's links came back


def test_a_journal_row_keeps_the_demonstration_flag_and_older_rows_read_as_own() -> None:
    t = demo(LEFT, 2)
    data = wal.encode([wal.Entry(1, Add("b", 0, t.packed()))], {"step": 1})
    [(_, add)], _ = wal.decode(data)
    assert add.transition.demonstration is True
    assert wal._later_fields(["a", 1, 0, 1, 0.0, False, None, 1, 4, 4, 0, False, [], None]) == (
        0,
        False,
        [],
        None,
        False,
    )


# -- the brain ------------------------------------------------------------------------------


def test_a_demonstration_is_stored_one_step_apart_and_ends_the_npcs_own_n_step_chain() -> None:
    b = brain(Hyperparameters(batch_size=2, buffer_size=10, epochs=1, max_actions=4, n_steps=3))
    observe(b, reward=1.0)  # the agent's own: waits in its 3-step chain
    assert sent(b, Add) == []
    observe(b, reward=0.5, demonstration=True)
    own, shown = (a.transition for a in sent(b, Add))
    assert (own.demonstration, own.steps, own.reward) == (False, 1, 1.0)  # the chain, stored
    assert (shown.demonstration, shown.steps, shown.reward) == (True, 1, 0.5)
    assert (b.buffer_fill, b.demonstrations) == (1, 1)
    assert b.ready_to_train()  # a batch of two: one own, one demonstrated


def test_a_lost_training_process_gets_the_demonstrations_again_however_many_own_came_after() -> (
    None
):
    b, learner = started(HP.model_copy(update={"buffer_size": 4}))
    for _ in range(3):
        observe(b, demonstration=True)
    for _ in range(20):
        observe(b)
    deliver(b, learner)
    b.restore("it was killed by SIGKILL")
    [create] = sent(b, Create)
    again = [a.transition for a in sent(b, Add) if a.generation == create.generation]
    assert sum(t.demonstration for t in again) == 3 and len(again) == 3 + 4
    assert (b.demonstrations, b.buffer_fill) == (3, 4)


# -- through a real engine ------------------------------------------------------------------


def call_of(agent: str, keys: dict, **fields) -> dict:
    """A transition under ``keys`` alone (a PPO brain refuses the harness's DQN sizes)."""
    payload = transition(agent, **fields)
    del payload["BatchSize"], payload["BufferSize"]
    return {**payload, **keys}


async def demonstrate(rec: Recorder, agent: str, keys: dict = SMALL) -> None:
    """Four demonstrations of each taught state's action."""
    for obs, action in TAUGHT.items():
        for _ in range(4):
            shown = list(obs)
            payload = call_of(
                agent, keys, ActionSelected=action, Observations=shown, PreviousObservations=shown
            )
            await rec.learn({**payload, "Demonstration": True})


async def test_an_engine_keeps_demonstrations_apart_counts_them_and_imitates_them(rec) -> None:
    agent = unique_agent("taught")
    await demonstrate(rec, agent)
    status = await rec.brain(agent)
    assert (status["Demonstrations"], status["BufferFill"], status["Step"]) == (8, 0, 8)
    # The NPC's own first move (not what was shown): the pre-training runs, then answers.
    ack = await rec.learn(
        transition(agent, ActionSelected=1, Observations=RIGHT, PreviousObservations=LEFT, **SMALL)
    )
    status = await steady(rec, agent, timeout=60)
    assert status["TrainStep"] >= 500 and (status["Demonstrations"], status["BufferFill"]) == (8, 1)
    rec.pending("ReceivePrediction")
    for obs, action in TAUGHT.items():
        answer = await rec.call("Predict", {"Agent": agent, "Observations": list(obs)})
        assert answer["Action"] == action, (obs, answer, ack)


async def test_demonstration_is_refused_by_name_where_the_brain_cannot_learn_from_it(rec) -> None:
    agent = unique_agent("image-demo")
    bad = {"Agent": agent, "ActionSelected": 1, "Reward": 0, "Observations": LEFT}
    pixels = base64.b64encode(bytes(16 * 16)).decode()
    frame = {"ObsFormat": "raw", "ObsShape": [16, 16], "Observations": pixels, **SMALL}
    error = await rec.refused(
        "CallLearningEngine",
        {**bad, **frame, "PreviousObservations": pixels, "Demonstration": True},
        "Demonstration",
    )
    assert "vector observations" in problem_of(error, "Demonstration")
    assert fields_of(error) == ["Demonstration"]
    assert await rec.brain(agent) is None  # nothing was made or stored from it
    error = await rec.refused(
        "CallLearningEngine", {**bad, "Demonstration": "yes please", **SMALL}, "Demonstration"
    )
    assert "boolean" in problem_of(error, "Demonstration")
    # And the engine goes on serving: the same NPC's valid call is answered.
    await rec.learn(transition(agent, Observations=LEFT, PreviousObservations=LEFT, **SMALL))


async def test_a_ppo_brain_clones_its_demonstrations_before_its_first_update(rec) -> None:
    agent = unique_agent("ppo-taught")
    ppo = {"Algorithm": "ppo", "MaxActions": 3, "RolloutSteps": 64, "MiniBatchSize": 8}
    await demonstrate(rec, agent, ppo)
    status = await rec.brain(agent)
    assert (status["Demonstrations"], status["BufferFill"], status["ModelVersion"]) == (8, 0, 0)
    ack = await rec.learn(
        call_of(agent, ppo, ActionSelected=1, Observations=RIGHT, PreviousObservations=LEFT)
    )
    assert ack["PendingRounds"] == 1  # its cloning, long before a rollout of 64 is full
    status = await steady(rec, agent, timeout=60)
    assert (status["ModelVersion"], status["TrainStep"]) == (1, 500)
    rec.pending("ReceivePrediction")
    for obs, action in TAUGHT.items():
        answer = await rec.call("Predict", {"Agent": agent, "Observations": list(obs)})
        assert answer["Action"] == action and answer["Probabilities"][action - 1] > 0.9, answer


async def test_demonstrations_survive_a_restart_with_the_checkpoint(
    tmp_path, recorder_factory
) -> None:
    agent = unique_agent("kept")
    with EmbeddedEngine(["--state-dir", str(tmp_path), "--no-save-buffer"]) as engine:
        rec = await recorder_factory(engine.url)
        await demonstrate(rec, agent)
        reply = await rec.call("SaveBrain", {"Agent": agent})
        assert "Errors" not in reply, reply
        await rec.disconnect()
    with EmbeddedEngine(["--state-dir", str(tmp_path)]) as engine:
        rec = await recorder_factory(engine.url)
        await rec.call("Predict", {"Agent": agent, "Observations": LEFT})  # resumes it
        status = await rec.brain(agent)
        assert status["Demonstrations"] == 8 and status["BufferFill"] == 0


# -- demonstration files --------------------------------------------------------------------


async def test_a_recording_round_trips_into_another_brain(client: EngineClient, tmp_path) -> None:
    path, teacher, pupil = tmp_path / "guard.jsonl", unique_agent("teacher"), unique_agent("pupil")
    with client.recording(path, agent=teacher):
        for obs, action in TAUGHT.items():
            await client.call_learning_engine(
                agent=teacher,
                action_selected=action,
                reward=0.25,
                observations=obs,
                previous_observations=obs,
                **SMALL,
            )
    header, *lines = (json.loads(line) for line in path.read_text().splitlines())
    assert header["Format"] == "neurostudio-demonstrations" and header["Version"] == 1
    assert [line["ActionSelected"] for line in lines] == [2, 3]
    assert all("MaxActions" not in line and "Agent" not in line for line in lines)
    assert (await client.status(teacher)).brains[0].demonstrations == 2
    assert await client.send_demonstrations(path, agent=pupil, **SMALL) == 2
    [status] = (await client.status(pupil)).brains
    assert (status.demonstrations, status.buffer_fill) == (2, 0)
    assert read_demonstrations(path) == lines


@pytest.mark.parametrize(
    ("lines", "says"),
    [
        (["not json"], "line 1: is not JSON"),
        (['{"Format": "something-else", "Version": 1}'], "line 1: is not a demonstration"),
        (['{"Format": "neurostudio-demonstrations", "Version": 2}'], "Version 2"),
        ([None], "holds a header and no transition"),
        (
            [None, '{"ActionSelected": "x", "Reward": 0, "Observations": [1]}'],
            "line 2: ActionSelected",
        ),
        ([None, '{"Reward": 0}'], "line 2: Observations"),
        (
            [None, '{"ActionSelected": 1, "Reward": 0, "Observations": [1], "BatchSize": 4}'],
            "BatchSize may not",
        ),
        (
            [None, '{"ActionSelected": 1, "Reward": 0, "Observations": [1], "Colour": 4}'],
            "unknown keys",
        ),
        ([None, "[1, 2]"], "line 2: must be a JSON object"),
    ],
)
async def test_a_bad_demonstration_file_is_named_and_nothing_of_it_is_sent(
    client: EngineClient, tmp_path, lines, says
) -> None:
    header = '{"Format": "neurostudio-demonstrations", "Version": 1}'
    path = tmp_path / "bad.jsonl"
    path.write_text("\n".join(header if line is None else line for line in lines) + "\n")
    agent = unique_agent("unsent")
    with pytest.raises(DemonstrationFileError, match=says):
        await client.send_demonstrations(path, agent=agent, **SMALL)
    assert (await client.status()).brains == [] or agent not in {
        b.agent for b in (await client.status()).brains
    }


async def test_a_file_the_engine_refuses_a_line_of_stops_there_with_the_engines_reason(
    client: EngineClient, tmp_path
) -> None:
    path = tmp_path / "wide.jsonl"
    with DemonstrationWriter(path) as writer:  # valid lines, but ActionSelected 5 of 3
        writer.write(
            {"ActionSelected": 5, "Reward": 0, "Observations": LEFT, "PreviousObservations": LEFT}
        )
    with pytest.raises(EngineError) as caught:
        await client.send_demonstrations(path, agent=unique_agent("wide"), **SMALL)
    assert "ActionSelected" in str(caught.value.reply.errors[0].field)


def test_recording_into_a_file_that_is_no_demonstration_file_is_refused(tmp_path: Path) -> None:
    other = tmp_path / "notes.txt"
    other.write_text("shopping list\n")
    with pytest.raises(DemonstrationFileError, match="not JSON"):
        DemonstrationWriter(other)
    assert other.read_text() == "shopping list\n"


def test_an_experts_recording_adds_up_and_reads_back(tmp_path: Path) -> None:
    path = tmp_path / "cartpole.jsonl"
    assert record_expert("CartPole-v1", path, episodes=1, seed=0) == [500.0]
    assert record_expert("CartPole-v1", path, episodes=1, seed=1) == [500.0]  # added to it
    lines = read_demonstrations(path)
    assert len(lines) == 1000 and lines[-1]["Truncated"] is True
    assert {line["ActionSelected"] for line in lines} == {1, 2}
    with pytest.raises(ValueError, match="no scripted expert for Acrobot-v1"):
        record_expert("Acrobot-v1", tmp_path / "a.jsonl", episodes=1)


async def test_the_gym_bridge_teaches_a_recorded_file_before_it_trains(tmp_path: Path) -> None:
    from clients.gym_bridge import train_gym

    path = tmp_path / "expert.jsonl"
    record_expert("CartPole-v1", path, episodes=1, seed=100)
    with EmbeddedEngine() as engine:
        async with EngineClient(engine.url) as client:
            agent = unique_agent("bridge")
            await train_gym(
                client,
                "CartPole-v1",
                steps=64,
                eval_every=64,
                eval_episodes=1,
                agent=agent,
                demonstrations=path,
            )
            [status] = (await client.status(agent)).brains
    assert status.demonstrations == 500 and status.step == 500 + 64
    asyncio.get_running_loop()  # the test ran on the loop it started with


# -- a PPO learner --------------------------------------------------------------------------

PPO_HP = Hyperparameters(
    algorithm="ppo", max_actions=3, rollout_steps=16, mini_batch_size=8, epochs=4,
    demo_pretrain_steps=50,
)  # fmt: skip


def ppo_learner(**update) -> PPOLearner:
    return PPOLearner(PPO_HP.model_copy(update=update), 2, CPU, seed=0)


def probability(learner: PPOLearner, obs, action: int) -> float:
    state = torch.tensor([[*obs, 1.0, 0.0, 0.0, 0.0]])  # LastAction 0, one-hot
    with torch.no_grad():
        logits = learner.net.actor(state)[0]
    return float(torch.softmax(logits, 0)[action - 1])


def test_a_ppo_learner_clones_first_and_keeps_its_rollout_for_the_update() -> None:
    learner = ppo_learner()
    for _ in range(4):
        learner.add(demo(LEFT, 2))
    assert learner.start_round() is None  # demonstrations are no rollout
    learner.add(Transition(features(*LEFT), 0, 1, 0.0, features(*RIGHT), False))
    before = probability(learner, LEFT, 2)
    cloning = learner.train_round()
    assert cloning.epochs == 50 and cloning.buffer_fill == 1 and learner.rounds == 0
    assert probability(learner, LEFT, 2) > max(0.9, before + 0.5)
    assert learner.train_round() is None  # once: now it waits for a minibatch of its own


@pytest.mark.parametrize(("decay", "pulled"), [(1.0, True), (0.0, False)])
def test_the_cloning_term_pulls_an_update_towards_the_teacher_while_it_lasts(decay, pulled):
    learner = ppo_learner(
        demo_pretrain_steps=0, demo_weight=5.0, demo_decay=decay, learning_rate=0.01
    )
    learner.add(demo(LEFT, 2))
    for i in range(16):  # rewards that say nothing: the update's surrogate has no direction
        learner.add(Transition(features(*LEFT), 0, 1 + i % 3, 0.0, features(*LEFT), False))
    before = probability(learner, LEFT, 2)
    assert learner.imitation_weight == (5.0 if pulled else 0.0)
    learner.train_round()
    moved = probability(learner, LEFT, 2) - before
    assert (moved > 0.3) is pulled, moved
    assert learner.imitation_weight == (5.0 if pulled else 0.0)  # decay^2 of 1 or 0


def test_a_ppo_learners_demonstrations_go_into_its_checkpoint_with_their_continuous_values():
    hp = PPO_HP.model_copy(update={"max_actions": 0, "continuous_actions": 2})
    learner = PPOLearner(hp, 2, CPU, seed=0)
    shown = demo(LEFT, 0)._replace(continuous=(0.5, -0.25))
    learner.add(shown)
    _, arrays, _, facts = learner.checkpoint(with_buffer=True)
    made = PPOLearner.from_checkpoint(hp, 2, CPU, 0, arrays, None, facts)
    assert len(made.demos) == 1 and facts["demonstrations"] == 1
    assert made.demos.store.shown(1, np.random.default_rng(0)).continuous.tolist() == [[0.5, -0.25]]


def test_a_recording_cut_short_loses_its_last_line_only_and_adding_to_it_writes_over_it(
    tmp_path: Path,
) -> None:
    path = tmp_path / "torn.jsonl"
    line = {"ActionSelected": 2, "Reward": 0, "Observations": LEFT, "PreviousObservations": LEFT}
    with DemonstrationWriter(path) as writer:
        writer.write(line)
        writer.write(line)
    whole = path.read_text()
    path.write_text(whole[: -len(json.dumps(line)) // 2])  # the last write, half done
    assert len(read_demonstrations(path)) == 1
    with DemonstrationWriter(path) as writer:
        writer.write({**line, "ActionSelected": 3})
    assert [d["ActionSelected"] for d in read_demonstrations(path)] == [2, 3]
    path.write_text(path.read_text().replace('"Reward":0', '"Reward":', 1))  # mid-file: named
    with pytest.raises(DemonstrationFileError, match="line 2: is not JSON"):
        read_demonstrations(path)


def test_a_few_own_transitions_are_not_drawn_many_times_over_beside_demonstrations() -> None:
    learner = Learner(
        HP.model_copy(update={"batch_size": 8, "prioritized_replay": False}), 2, CPU, 0
    )
    for _ in range(7):
        learner.add(demo(LEFT, 2))
    learner.add(Transition(features(*RIGHT), 0, 1, 0.0, features(*RIGHT), False))
    batch, index = learner._sample()
    assert len(index) == 1  # its one own transition, once; the rest demonstrations
    assert int(batch.demonstrated.sum()) == 7 and len(batch.reward) == 1 + 2 * 7


def test_pre_training_tuned_away_after_it_was_due_runs_no_empty_round() -> None:
    learner = Learner(HP.model_copy(update={"batch_size": 2}), 2, CPU, 0)
    learner.add(demo(LEFT, 2))
    learner.add(Transition(features(*RIGHT), 0, 1, 0.0, features(*RIGHT), False))
    assert learner.demos.pretrain_due
    learner.configure(learner.hp.model_copy(update={"demo_pretrain_steps": 0}))
    assert learner.train_round().epochs == 1  # an ordinary round
