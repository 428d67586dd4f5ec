"""The supervised learner service on a real engine: training processes that die, brains whose
learner fails, several training processes. Each test starts engines of its own; the last, how
long a stop waits for a training process, drive the supervisor's side alone."""

import asyncio
import os
import signal
import time
from collections.abc import Callable

import numpy as np
import pytest
from harness import Recorder, engine_failures, stop_engine, transition, unique_agent

from clients.embedded import EmbeddedEngine
from protocol.hyperparameters import Hyperparameters
from server.common.messages import (
    Add,
    Create,
    Created,
    Save,
    Saved,
    Stop,
    Train,
    Trained,
    Transition,
)
from server.service.supervisor import TrainerProcess, stop_deadline
from server.storage import checkpoints

# A named NPC: its remembered observation outlives connections, restarts and gateways.
SMALL = {"BatchSize": 4, "Epochs": 1, "Instance": "Hero"}
RESTART_S = 60.0  # a new training process imports torch: seconds on a busy machine


@pytest.fixture
async def engine_factory():
    made: list[EmbeddedEngine] = []

    def make(*args: str) -> EmbeddedEngine:
        engine = EmbeddedEngine(list(args))
        engine.start()
        made.append(engine)
        return engine

    yield make
    for engine in made:
        assert stop_engine(engine) == 0, "".join(engine.output[-30:])
        # The losses these tests cause are logged as errors; nothing else may be.
        unexpected = [line for line in engine_failures(engine) if "lost: it was killed" not in line]
        assert unexpected == []


async def trainer_pids(rec: Recorder) -> list[int]:
    return [t["Pid"] for t in (await rec.status())["Trainers"]]


async def next_matching(rec: Recorder, event: str, test: Callable[[dict], bool], timeout: float):
    """The next ``event`` that passes ``test``, skipping others."""
    async with asyncio.timeout(timeout):
        while True:
            payload = await rec.next(event, timeout=timeout)
            if test(payload):
                return payload


async def trained(rec: Recorder, agent: str, calls: int) -> None:
    """``calls`` transitions for ``agent``, the first saying where its episode starts."""
    for i in range(calls):
        previous = "1011" if i == 0 else None
        await rec.learn(transition(agent, PreviousObservations=previous, **SMALL))


async def test_a_killed_trainer_is_restarted_under_load_and_clients_are_told(
    engine_factory, recorder_factory
) -> None:
    engine = engine_factory()
    rec = await recorder_factory(engine.url)
    agent = unique_agent("survivor")
    await trained(rec, agent, 8)
    await rec.next("ReceiveLoss")
    [pid] = await trainer_pids(rec)
    answered = 0
    stop = asyncio.Event()  # not a cancel: see test_training.py

    async def play() -> None:  # the game goes on all along
        nonlocal answered
        while not stop.is_set():
            ack = await rec.call("CallLearningEngine", transition(agent, **SMALL))
            assert "Errors" not in ack, ack
            answered += 1

    game = asyncio.create_task(play())
    try:
        async with asyncio.timeout(30):  # in the middle of the game's calls and its rounds
            while answered < 20:
                await asyncio.sleep(0.01)
        os.kill(pid, signal.SIGKILL)
        warning = await next_matching(
            rec, "ReceiveLog", lambda log: "training process was lost" in log["Message"], 10
        )
        assert warning["Level"] == "warning" and warning["Agent"] == agent
        assert "SIGKILL" in warning["Message"] and "sent to it again" in warning["Message"]
        during = answered
        back = await next_matching(
            rec, "ReceiveLog", lambda log: "trains again" in log["Message"], RESTART_S
        )
        assert back["Level"] == "info"
        assert answered > during  # answers kept coming while the trainer restarted
        rec.pending("ReceiveLoss")
        loss = await rec.next("ReceiveLoss", timeout=RESTART_S)  # training has resumed
        assert loss["Agent"] == agent
    finally:
        stop.set()
        await game
    status = await rec.status()
    assert status["TrainerRestarts"] == 1
    [trainer] = status["Trainers"]
    assert trainer["Running"] and trainer["Restarts"] == 1 and trainer["Pid"] != pid
    brain = next(b for b in status["Brains"] if b["Agent"] == agent)
    assert brain["Training"] and brain["Problem"] is None


@pytest.mark.parametrize("extra", [{}, {"Dueling": True}, {"NoisyNets": True}])
async def test_a_restarted_trainer_goes_on_from_the_weights_that_answered(
    engine_factory, recorder_factory, extra
) -> None:
    engine = engine_factory()
    rec = await recorder_factory(engine.url)
    agent = unique_agent("kept")
    for i in range(12):
        previous = "1011" if i == 0 else None
        await rec.learn(transition(agent, PreviousObservations=previous, **SMALL, **extra))
        if i >= 3:  # lockstep: no round is left running
            await rec.next("ReceiveLoss")
    probe = {"Agent": agent, "Observations": "0110", "LastAction": 2}
    before = await rec.call("Predict", probe)
    assert before["ModelVersion"] == 9
    [pid] = await trainer_pids(rec)
    os.kill(pid, signal.SIGKILL)
    await next_matching(rec, "ReceiveLog", lambda log: "trains again" in log["Message"], RESTART_S)
    after = await rec.call("Predict", probe)
    # The new learner was built from the weights the brain answered with, and answers so.
    assert after["ModelVersion"] == before["ModelVersion"]
    assert after["QValues"] == pytest.approx(before["QValues"], abs=1e-5)
    brain = await rec.brain(agent)
    # Its transitions no checkpoint held were sent to the new learner again: none lost.
    assert brain["Training"] and brain["BufferFill"] == 12


async def test_the_engine_stops_cleanly_with_a_trainer_just_killed(engine_factory) -> None:
    engine = EmbeddedEngine([])
    engine.start()
    try:
        rec = await Recorder(engine.url).connect()
        [pid] = await trainer_pids(rec)
        await rec.disconnect()
        os.kill(pid, signal.SIGKILL)  # no lock it held can keep the engine from stopping
        engine.process.send_signal(signal.SIGTERM)
        code = await asyncio.to_thread(engine.process.wait, 30)
    finally:
        engine.stop()
    assert code == 0, "".join(engine.output[-20:])


async def test_a_learner_that_cannot_be_built_fails_its_brain_not_the_trainer(
    engine_factory, recorder_factory
) -> None:
    # Budgets opened far beyond any machine, so the trainer itself meets a buffer of 10^16
    # transitions (about 500 PB): numpy's MemoryError, inside the real training process.
    huge = str(10**16)
    engine = engine_factory(
        "--max-buffer-size", huge, "--max-replay-bytes", "1EB", "--memory-budget", "10EB"
    )
    rec = await recorder_factory(engine.url)
    other = await recorder_factory(engine.url)
    doomed, bystander = unique_agent("doomed"), unique_agent("bystander")
    await trained(other, bystander, 5)
    await other.next("ReceiveLoss")
    other.pending("ReceiveLog")  # its "new brain"
    [pid] = await trainer_pids(rec)
    ack = await rec.learn(transition(doomed, BufferSize=10**16, **SMALL))
    assert ack["QValues"] == [0.0] * 8  # no weights yet: it has never had a learner
    warning = await next_matching(
        rec, "ReceiveLog", lambda log: "no longer trains" in log["Message"], 30
    )
    assert warning["Level"] == "warning" and warning["Agent"] == doomed
    assert "MemoryError" in warning["Message"] and "ResetBrain" in warning["Message"]
    brain = await rec.brain(doomed)
    assert not brain["Training"] and "MemoryError" in brain["Problem"]
    # It still answers, and stores nothing; the trainer and the other brain go on.
    await rec.learn(transition(doomed, PreviousObservations=None, **SMALL))
    assert (await rec.brain(doomed))["BufferFill"] == 0
    other.pending("ReceiveLoss")
    await other.learn(transition(bystander, PreviousObservations=None, **SMALL))
    assert (await other.next("ReceiveLoss"))["Agent"] == bystander
    status = await rec.status()
    assert status["TrainerRestarts"] == 0 and await trainer_pids(rec) == [pid]
    assert other.pending("ReceiveLog") == []  # nothing was said to the other brain's client
    await rec.call("DeleteBrain", {"Agent": doomed})


async def test_two_trainers_hold_brains_by_name_and_one_lost_leaves_the_other(
    engine_factory, recorder_factory
) -> None:
    engine = engine_factory("--trainers", "2")
    rec = await recorder_factory(engine.url)
    names = [unique_agent("placed") for _ in range(12)]
    for name in names:
        await rec.learn(transition(name))
    brains = {b["Agent"]: b for b in (await rec.status())["Brains"]}
    on = {index: [n for n in names if brains[n]["Trainer"] == index] for index in (0, 1)}
    assert on[0] and on[1], on  # both processes hold brains
    status = await rec.status()
    assert [t["Brains"] for t in status["Trainers"]] == [len(on[0]), len(on[1])]
    victim, spared = on[0][0], on[1][0]
    watcher = await recorder_factory(engine.url)
    await watcher.learn(transition(spared))
    watcher.pending("ReceiveLog")
    os.kill(status["Trainers"][0]["Pid"], signal.SIGKILL)
    await next_matching(
        rec,
        "ReceiveLog",
        lambda log: log.get("Agent") == victim and "trains again" in log["Message"],
        RESTART_S,
    )
    after = await rec.status()
    assert [t["Restarts"] for t in after["Trainers"]] == [1, 0]
    assert after["Trainers"][1]["Pid"] == status["Trainers"][1]["Pid"]
    assert watcher.pending("ReceiveLog") == []  # the spared brain's client heard nothing
    spared_brain = next(b for b in after["Brains"] if b["Agent"] == spared)
    assert spared_brain["BufferFill"] == 2  # its buffer is untouched


class _Exiting:
    """Stands in for a training process's multiprocessing.Process at its stop: it ends when
    told (or killed), so the test decides when it answers and when it exits."""

    def __init__(self, exited: asyncio.Future):
        self.exited, self.killed = exited, False

    def kill(self) -> None:
        self.killed = True
        if not self.exited.done():
            self.exited.set_result(-signal.SIGKILL)


def stopping_process() -> tuple[TrainerProcess, _Exiting]:
    process = TrainerProcess(0, ("cpu", 1, 0), lambda *_: None, lambda *_: None)
    process.exited = asyncio.get_running_loop().create_future()
    process.process = _Exiting(process.exited)
    return process, process.process


@pytest.mark.parametrize(
    ("deadline", "heard_at", "patience", "limit", "ends"),
    [
        (10.0, None, 5.0, 20.0, 10.0),  # never heard from: the deadline
        (10.0, 2.0, 5.0, 20.0, 10.0),  # an answer long before it does not shorten it
        (10.0, 8.0, 5.0, 20.0, 13.0),  # a late answer moves it to patience after it
        (10.0, 18.0, 5.0, 20.0, 20.0),  # but never past the limit
    ],
)
def test_a_stop_waits_until_the_deadline_each_answer_moves_up_to_the_limit(
    deadline, heard_at, patience, limit, ends
) -> None:
    assert stop_deadline(deadline, heard_at, patience, limit) == ends


# The waits below turn on events, not on how long anything takes: each deadline is either
# already past or an hour away, so the outcome is the same on any machine.
HOUR = 3600.0


async def test_a_trainer_that_answers_is_waited_for_until_it_exits() -> None:
    process, child = stopping_process()
    now = time.monotonic()
    process._arrived([])  # it just answered (a Saved would do the same)
    waiting = asyncio.create_task(process.wait_stopped(now - 1, patience=HOUR, limit=now + HOUR))
    for _ in range(3):  # past its deadline, it goes on answering: it is still waited for
        await asyncio.sleep(0.01)
        process._arrived([])
        assert not waiting.done() and not child.killed
    child.exited.set_result(0)
    assert await waiting is True and not child.killed


async def test_a_trainer_silent_past_its_deadline_is_killed() -> None:
    process, child = stopping_process()
    now = time.monotonic()
    ended = await process.wait_stopped(now - 1, patience=HOUR, limit=now + HOUR)
    assert ended is False and child.killed


async def test_a_trainer_whose_last_answer_is_older_than_its_patience_is_killed() -> None:
    process, child = stopping_process()
    now = time.monotonic()
    process._arrived([])
    process.heard_at = now - 10  # it answered, 10 s ago
    ended = await process.wait_stopped(now - 1, patience=5, limit=now + HOUR)
    assert ended is False and child.killed


async def test_a_trainer_still_answering_at_the_limit_is_killed() -> None:
    process, child = stopping_process()
    now = time.monotonic()
    process._arrived([])  # answering: patience would wait an hour more, the limit is past
    ended = await process.wait_stopped(now - 1, patience=HOUR, limit=now - 0.001)
    assert ended is False and child.killed


async def test_a_trainer_that_exits_before_its_deadline_is_not_killed() -> None:
    process, child = stopping_process()
    now = time.monotonic()
    waiting = asyncio.create_task(process.wait_stopped(now + HOUR, patience=1, limit=now + HOUR))
    await asyncio.sleep(0.01)
    assert not waiting.done()
    child.exited.set_result(0)
    assert await waiting is True and not child.killed


async def test_saves_that_a_sigterm_overtakes_are_still_written(tmp_path) -> None:
    """A stop writes its Saves and Stop, then sends SIGTERM: on a busy machine the signal
    can arrive while they still wait in the pipe. Found in CI: 1 of 3 brains saved at a stop,
    since the process ended on the SIGTERM, in the middle of a round, with only the first
    Save read."""
    heard: list = []
    process = TrainerProcess(0, ("cpu", 1, 0), lambda _p, got: heard.extend(got), lambda *_: None)
    await process.start()
    await asyncio.wait_for(process.ready, RESTART_S)
    hp = Hyperparameters(BatchSize=4, Epochs=100_000).to_wire()  # a round of many seconds
    obs = np.zeros(4, np.float32)
    transitions = [Transition(obs, 0, 1, 1.0, obs, False).packed() for _ in range(8)]
    process.send(
        [
            Create("overtaken", 1, hp, obs_width=4, seed=0),
            *(Add("overtaken", 1, t) for t in transitions),
            Train("overtaken", 1),
        ]
    )
    async with asyncio.timeout(30):
        while not any(isinstance(m, Created) for m in heard):
            await asyncio.sleep(0.01)
    await asyncio.sleep(0.3)  # in its round
    os.kill(process.pid, signal.SIGTERM)
    await asyncio.sleep(0.3)  # the signal first, by far
    folder = tmp_path / "overtaken"
    process.send([Save("overtaken", 1, 7, str(folder), {"agent": "overtaken"}, True), Stop()])
    now = time.monotonic()
    assert await process.wait_stopped(now + 10, patience=4, limit=now + 20)
    assert not any(isinstance(m, Trained) for m in heard)  # the round was given up
    [saved] = [m for m in heard if isinstance(m, Saved)]
    assert saved.request == 7 and checkpoints.newest(folder) is not None
    assert saved.buffer_fill == 8
