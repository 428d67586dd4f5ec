"""Learning over the wire: training reduces the loss, and answers never wait for training."""

import asyncio
import statistics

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


# A brain at the round budget: Epochs 14 x BatchSize 256 x 1,072,136 parameters = 3.8e9, just
# under the default --max-round-cost of 4e9 (rounds of a few hundred ms here), and a light one.
HEAVY = {"Nodes": 1024, "Layers": 2, "BatchSize": 256, "BufferSize": 256, "Epochs": 14}
LIGHT = {"BatchSize": 1, "BufferSize": 50, "Epochs": 1}


async def test_a_light_brain_trains_beside_a_brain_at_the_round_budget(rec, recorder_factory):
    heavy, light = unique_agent("heavy"), unique_agent("light")
    game = await recorder_factory(rec.url)
    for i in range(HEAVY["BatchSize"] + 8):  # a batch, then a backlog of rounds
        previous = None if i else "1011"
        await rec.learn(transition(heavy, PreviousObservations=previous, **HEAVY))
    assert (await rec.brain(heavy))["PendingRounds"] == 8

    # The light brain's game, as fast as the engine answers. It stops when asked, between
    # calls: a task cancelled inside python-socketio's call can swallow the cancellation on
    # Python 3.11 (asyncio.wait_for) and go on playing.
    stop = asyncio.Event()

    async def play() -> None:
        while not stop.is_set():
            await game.call("CallLearningEngine", transition(light, **LIGHT))

    game_task = asyncio.create_task(play())
    try:
        await rec.next("ReceiveLoss", timeout=120)  # the heavy brain's first round is over
        before = len(game.pending("ReceiveLoss"))
        for _ in range(2):
            assert (await rec.next("ReceiveLoss", timeout=120))["Agent"] == heavy
        light_rounds = len(game.pending("ReceiveLoss"))
    finally:
        stop.set()
        await game_task
    # Shares of the trainer's time, not turns: while the heavy brain ran two rounds, the
    # light one ran many (turns would give it two or three; about 200 is typical here).
    assert light_rounds >= 30, (before, light_rounds)
    brains = {b["Agent"]: b for b in (await game.status())["Brains"]}
    assert brains[light]["ModelVersion"] > 10 * brains[heavy]["ModelVersion"]
