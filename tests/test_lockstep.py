"""Lockstep (protocol 1.2): a brain's answers wait while it has more rounds pending than its
Lockstep, for at most LockstepWaitMs, and say how long they waited and whether training was
still behind. Without the key, answers never wait, and the rounds a game outran are owed and
trained later, even once it stops sending."""

import asyncio
import os
import signal

from harness import Recorder, problem_of, steady, stop_cleanly, transition, unique_agent
from test_supervision import trainer_pids

from clients.embedded import EmbeddedEngine

# Rounds of tens of milliseconds, against answers of about one: a game that sends as fast as
# it is answered outruns this brain's training by far.
SLOW = {"Nodes": 512, "Layers": 2, "BatchSize": 32, "BufferSize": 256, "Epochs": 8}
CALLS = 160


async def play(rec: Recorder, agent: str, calls: int, **keys) -> list[dict]:
    """``calls`` transitions as fast as the engine answers them; the answers."""
    answers = []
    for i in range(calls):
        previous = "1011" if i == 0 else None
        payload = transition(agent, PreviousObservations=previous, **SLOW, **keys)
        answers.append(await rec.learn(payload))
    return answers


async def test_a_lockstep_answer_waits_until_at_most_lockstep_rounds_are_pending(rec) -> None:
    free, held = unique_agent("free"), unique_agent("lockstep")
    # The same game without the key: its rounds pile up behind its answers.
    assert max(a["PendingRounds"] for a in await play(rec, free, CALLS)) > 2
    answers = await play(rec, held, CALLS, Lockstep=1)
    assert all(a["PendingRounds"] <= 1 for a in answers), [a["PendingRounds"] for a in answers]
    assert not any(a["TrainingBehind"] for a in answers)
    waited = [a["WaitedMs"] for a in answers if a["WaitedMs"] > 0]
    assert len(waited) > CALLS // 4, waited  # most answers past the first batch were held
    assert (await rec.brain(held))["ModelVersion"] > (await rec.brain(free))["ModelVersion"]


async def test_a_held_answer_goes_after_the_bound_and_says_training_was_behind(
    recorder_factory,
) -> None:
    engine = EmbeddedEngine(["--lockstep-wait-ms", "300"])
    engine.start()
    try:
        rec = await recorder_factory(engine.url)
        info = await rec.next("ReceiveEngineInfo")
        assert info["Limits"]["LockstepWaitMs"] == 300  # the bound, stated to every client
        await rec.trainers_running()
        agent, other = unique_agent("held"), unique_agent("other")
        small = {"BatchSize": 2, "BufferSize": 50, "Epochs": 1}
        await rec.learn(transition(agent, Lockstep=1, **small))
        (pid,) = await trainer_pids(rec)
        os.kill(pid, signal.SIGSTOP)  # training stops answering: rounds stay pending
        try:
            answers = [
                await rec.learn(transition(agent, Lockstep=1, PreviousObservations=None, **small))
                for _ in range(4)
            ]
            # The engine serves everyone else while an answer is held.
            game = await recorder_factory(engine.url)
            held = asyncio.create_task(
                game.call("CallLearningEngine", transition(agent, Lockstep=1, **small))
            )
            await rec.learn(transition(other, **small))
            assert not held.done()
            last = await held
        finally:
            os.kill(pid, signal.SIGCONT)
        # The first round pending is within Lockstep 1; each after it waits out the bound.
        assert [a["TrainingBehind"] for a in answers] == [False, True, True, True], answers
        assert [a["PendingRounds"] for a in answers] == [1, 2, 3, 4]
        assert answers[0]["WaitedMs"] == 0
        # About the bound (the event loop's timers may fire a millisecond early).
        assert all(a["WaitedMs"] >= 290 for a in answers[1:]), answers
        assert last["TrainingBehind"] and last["WaitedMs"] >= 290, last
        await rec.trainers_running()
    finally:
        stop_cleanly(engine)


async def test_a_held_answer_goes_when_its_brain_is_deleted_or_reset(recorder_factory) -> None:
    """The bound is a minute here: the held answers come back because their brain no longer
    has rounds to wait for, not because the bound passed."""
    engine = EmbeddedEngine(["--lockstep-wait-ms", "60000"])
    engine.start()
    try:
        rec = await recorder_factory(engine.url)
        await rec.trainers_running()
        small = {"BatchSize": 2, "BufferSize": 50, "Epochs": 1, "Lockstep": 1}
        deleted, reset = unique_agent("deleted"), unique_agent("reset")
        for agent in (deleted, reset):
            await rec.learn(transition(agent, **small))
            await rec.learn(transition(agent, PreviousObservations=None, **small))
            await steady(rec, agent, timeout=60)  # its first round is done
        (pid,) = await trainer_pids(rec)
        os.kill(pid, signal.SIGSTOP)  # rounds stay pending: the next answers are held
        try:
            for agent in (deleted, reset):  # one round pending: within Lockstep 1
                assert (await rec.learn(transition(agent, **small)))["PendingRounds"] == 1
            games = [await recorder_factory(engine.url) for _ in range(2)]
            held = [
                asyncio.create_task(
                    game.call("CallLearningEngine", transition(agent, **small), timeout=30)
                )
                for game, agent in zip(games, (deleted, reset), strict=True)
            ]
            await asyncio.sleep(0.5)  # both are held by now (nothing asserts on this time)
            assert not any(task.done() for task in held)
            await rec.call("DeleteBrain", {"Agent": deleted})
            await rec.call("ResetBrain", {"Agent": reset})
            answers = await asyncio.gather(*held)  # within their 30 s, not the bound's 60
        finally:
            os.kill(pid, signal.SIGCONT)
        assert all(answer["WaitedMs"] > 0 for answer in answers), answers
        assert not any(answer["TrainingBehind"] for answer in answers), answers
    finally:
        stop_cleanly(engine)


async def test_rounds_a_game_outran_are_trained_after_it_stops_sending(recorder_factory) -> None:
    """Rounds due while MaxPendingRounds (8) waited are owed; with no transition after them
    to carry them, they go as one round of their batches once the pending ones are done."""
    engine = EmbeddedEngine()
    engine.start()
    try:
        rec = await recorder_factory(engine.url)
        await rec.trainers_running()
        agent, small = unique_agent("outran"), {"BatchSize": 2, "BufferSize": 100, "Epochs": 1}
        await rec.learn(transition(agent, **small))
        await rec.learn(transition(agent, PreviousObservations=None, **small))
        await steady(rec, agent, timeout=60)  # its first round is done
        rec.pending("ReceiveLoss")
        (pid,) = await trainer_pids(rec)
        os.kill(pid, signal.SIGSTOP)  # the game outruns its training by far
        try:
            for _ in range(8 + 5):  # 8 rounds pending, then 5 owed
                await rec.learn(transition(agent, **small))
            assert (await rec.brain(agent))["PendingRounds"] == 8
        finally:
            os.kill(pid, signal.SIGCONT)
        losses = [await rec.next("ReceiveLoss", timeout=60) for _ in range(8 + 1)]
        assert {loss["Agent"] for loss in losses} == {agent}
        status = await steady(rec, agent, timeout=60)
        assert (status["PendingRounds"], status["RoundsFolded"], status["RoundsSkipped"]) == (
            0,
            5 - 1,  # the 5 owed rounds went as one round of 5 batches
            0,
        )
    finally:
        stop_cleanly(engine)


async def test_a_bad_lockstep_is_refused_by_name_and_stores_nothing(rec, agent) -> None:
    await rec.learn(transition(agent))
    step = (await rec.brain(agent))["Step"]
    for bad in (-1, 1.5, "often", 5000):
        error = await rec.refused("CallLearningEngine", transition(agent, Lockstep=bad), "Lockstep")
        assert problem_of(error, "Lockstep"), error
    assert (await rec.brain(agent))["Step"] == step
