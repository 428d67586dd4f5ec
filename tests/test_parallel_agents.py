"""Several agents and several clients at once, on the shared engine."""

import asyncio

from harness import Recorder, transition, unique_agent

STEPS = 30


async def drive(rec: Recorder, agent: str, max_actions: int, obs, steps: int) -> list[dict]:
    """``steps`` transitions of ``agent``, each checked against its own action space."""
    answers = []
    previous = obs(0)
    for i in range(steps):
        payload = {
            "Agent": agent,
            "LastAction": answers[-1]["Action"] if answers else 0,
            "ActionSelected": i % max_actions + 1,
            "Reward": float(i % 3 == 0),
            "Observations": obs(i + 1),
            "PreviousObservations": previous,
            "MaxActions": max_actions,
            "BatchSize": 8,
            "Epochs": 2,
        }
        previous = payload["Observations"]
        ack = await rec.learn(payload)
        assert ack["Agent"] == agent
        assert 1 <= ack["Action"] <= max_actions
        assert len(ack["QValues"]) == max_actions
        assert ack["Step"] == i + 1
        answers.append(ack)
    return answers


async def test_two_agents_with_different_action_spaces_in_parallel(recorder_factory, engine_url):
    one, two = await recorder_factory(engine_url), await recorder_factory(engine_url)
    small, large = unique_agent("small"), unique_agent("large")
    await asyncio.gather(
        drive(one, small, 3, lambda i: format(i % 16, "04b"), STEPS),
        drive(two, large, 12, lambda i: [i / 10, 0.5, -1.0, 2.0, 0.0, i % 2], STEPS),
    )
    # Each client hears the training of its own agent, and only that.
    first_small, first_large = await one.next("ReceiveLoss"), await two.next("ReceiveLoss")
    assert first_small["Agent"] == small and first_large["Agent"] == large
    await one.status(), await two.status()  # round trips: later losses have arrived
    assert {loss["Agent"] for loss in one.pending("ReceiveLoss")} <= {small}
    assert {loss["Agent"] for loss in two.pending("ReceiveLoss")} <= {large}
    brains = {b["Agent"]: b for b in (await one.status())["Brains"]}
    assert brains[small]["Step"] == STEPS and brains[large]["Step"] == STEPS
    assert brains[small]["ObservationWidth"] == 4 and brains[large]["ObservationWidth"] == 6
    assert brains[small]["Hyperparameters"]["MaxActions"] == 3
    assert brains[large]["Hyperparameters"]["MaxActions"] == 12
    assert brains[small]["Clients"] == 1 and brains[large]["Clients"] == 1
    # Each brain predicts in its own action space afterwards.
    p = await one.call("Predict", {"Agent": small, "Observations": "0101", "LastAction": 3})
    assert len(p["QValues"]) == 3
    p = await two.call("Predict", {"Agent": large, "Observations": [0, 0, 0, 0, 0, 0]})
    assert len(p["QValues"]) == 12


async def test_clients_sending_the_same_agent_share_one_brain(recorder_factory, engine_url):
    clients = [await recorder_factory(engine_url) for _ in range(3)]
    agent = unique_agent("shared")

    async def npc(rec: Recorder, n: int) -> list[int]:
        steps = []
        for i in range(n):
            ack = await rec.learn(transition(agent, ActionSelected=i % 8 + 1, BatchSize=4))
            steps.append(ack["Step"])
        return steps

    per_client = await asyncio.gather(*(npc(rec, 10) for rec in clients))
    # One brain: the Steps the three clients saw are 1..30, each once.
    assert sorted(s for steps in per_client for s in steps) == list(range(1, 31))
    for steps in per_client:
        assert steps == sorted(steps)
    brain = await clients[0].brain(agent)
    assert brain["Step"] == 30 and brain["BufferFill"] == 30
    assert brain["Clients"] == 3
    # Every client that drives the agent hears its training.
    for rec in clients:
        assert (await rec.next("ReceiveLoss"))["Agent"] == agent
    # A client that only asks for predictions is not a driver and hears nothing.
    watcher = await recorder_factory(engine_url)
    ack = await watcher.call("Predict", {"Agent": agent, "Observations": "1011"})
    assert ack["Step"] == 30
    await clients[0].learn(transition(agent, BatchSize=4))
    await clients[0].next("ReceiveLoss")
    await watcher.status()
    assert watcher.pending("ReceiveLoss") == []
