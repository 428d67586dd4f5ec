"""Learning over the wire: training reduces the loss, and answers never wait for training."""

import statistics
import time

from harness import transition, unique_agent

from clients.client import EngineClient
from protocol.outbound import Loss

# A fixed set of 40 one-step transitions: 10 states (4 digits), 4 actions, one rewarded action
# per state, every episode done after one action (targets are the rewards: no bootstrap).
STATES = [format(k, "04b") for k in range(1, 11)]
ACTIONS = 4


def rewarded(state_index: int) -> int:
    return state_index % ACTIONS + 1


FIXED_SET = [
    (state, action, 1.0 if action == rewarded(k) else 0.0)
    for k, state in enumerate(STATES)
    for action in range(1, ACTIONS + 1)
]
PASSES = 8


async def test_training_reduces_the_loss_on_a_fixed_set(client: EngineClient, agent) -> None:
    losses: list[Loss] = []
    client.on_loss(lambda loss: losses.append(loss) if loss.agent == agent else None)
    hp = {"MaxActions": ACTIONS, "BufferSize": 40, "BatchSize": 32, "Epochs": 5}
    for _ in range(PASSES):
        for state, action, reward in FIXED_SET:
            prediction = await client.call_learning_engine(
                agent=agent,
                action_selected=action,
                reward=reward,
                observations="0000",
                previous_observations=state,
                done=True,
                learning_rate=0.01,
                **hp,
            )
            await client.wait_for_training(prediction)  # lockstep: every round counted
    # Rounds start once the buffer holds a batch: one per call from the 32nd on (lockstep
    # leaves no round waiting, so none is skipped).
    assert len(losses) == PASSES * len(FIXED_SET) - 31
    first = statistics.mean(loss.loss for loss in losses[:5])
    last = statistics.mean(loss.loss for loss in losses[-5:])
    assert last < first / 4, (first, last)
    assert losses[-1].model_version == len(losses)
    # The learned Q of each state's rewarded action is clearly above its unrewarded ones.
    for k, state in enumerate(STATES):
        q = (await client.predict(state, agent=agent)).q_values
        good = q[rewarded(k) - 1]
        others = [v for a, v in enumerate(q, start=1) if a != rewarded(k)]
        assert good > max(others) + 0.5, (state, q)
        assert abs(good - 1.0) < 0.3, (state, q)


# A round of this brain takes seconds on one CPU thread (1.5 s for 20 epochs measured on the
# 2-core dev machine); the limits allow it (Nodes <= 1024, Layers <= 8, no epoch limit).
HEAVY = {"Nodes": 1024, "Layers": 6, "BatchSize": 64, "BufferSize": 64, "Epochs": 40}
PROMPT_S = 0.25


async def test_answers_are_prompt_while_a_heavy_round_trains(rec, recorder_factory) -> None:
    heavy, light = unique_agent("heavy"), unique_agent("light")
    game = await recorder_factory(rec.url)
    # A light brain that trains on every call (BatchSize 1); its first round runs at once.
    await game.learn(transition(light, BatchSize=1, BufferSize=50, Epochs=1))
    assert (await game.next("ReceiveLoss"))["Agent"] == light
    for i in range(HEAVY["BatchSize"]):
        previous = None if i else "1011"
        await rec.learn(transition(heavy, PreviousObservations=previous, **HEAVY))
    scheduled = time.monotonic()  # the buffer holds a batch: its first round is due now
    assert rec.pending("ReceiveLoss") == []
    light_calls = 0
    for i in range(15):
        started = time.monotonic()
        if i % 5 == 1:
            ack = await game.call("Predict", {"Agent": light, "Observations": "0110"})
        else:
            payload = transition(light, BatchSize=1, BufferSize=50, Epochs=1)
            ack = await game.call("CallLearningEngine", {**payload, "PreviousObservations": None})
            light_calls += 1
        took = time.monotonic() - started
        assert "Errors" not in ack, ack
        assert took < PROMPT_S, f"answer {i} took {took:.3f} s"
    brains = {b["Agent"]: b for b in (await game.status())["Brains"]}
    # The heavy round had not finished when the answers came ...
    assert brains[heavy]["ModelVersion"] == 0
    # ... so the light brain's rounds waited behind it, at most MaxPendingRounds (8) deep.
    assert light_calls == 12
    assert brains[light]["PendingRounds"] == 8
    assert brains[light]["RoundsSkipped"] == light_calls - 8
    assert brains[light]["Step"] == 1 + light_calls
    heavy_answer = await rec.call("Predict", {"Agent": heavy, "Observations": "1011"})
    assert heavy_answer["ModelVersion"] == 0
    loss = await rec.next("ReceiveLoss", timeout=120)
    finished = time.monotonic()
    assert loss["Agent"] == heavy and loss["ModelVersion"] == 1
    assert finished - scheduled > 1.0, "the heavy round was not heavy: the test proves nothing"
    # Then the light brain's backlog drains.
    for _ in range(8):
        assert (await game.next("ReceiveLoss"))["Agent"] == light
    assert (await game.brain(light))["PendingRounds"] == 0
