"""Limits that count what things cost: each costly event's own pace (GetStatus by the brains
it lists; SaveBrain, LoadBrain, DeleteBrain), a client that does not read cut off by the bytes
waiting for it, SaveBrains of one brain merged into one write, the state folder's disk budget,
and, with --ray, what waits in the gateway counted and every actor call given up in time."""

import asyncio
import json
import logging
import os
import urllib.error
from pathlib import Path

import numpy as np
import pytest
from harness import Recorder, logged, stop_cleanly, transition, unique_agent
from test_pacing import Clock, polling

from clients.embedded import EmbeddedEngine
from protocol import events
from protocol.hyperparameters import DEFAULT_HYPERPARAMETERS
from protocol.limits import Limits
from server.brains import budget
from server.common.messages import Saved
from server.service import cluster
from server.serving.pacing import ConnectionPace
from server.storage import checkpoints
from server.storage.store import BrainStore, StateFull

# -- each costly event's own pace ------------------------------------------------------------


def test_a_getstatus_takes_a_token_per_brain_it_lists_and_transitions_go_on() -> None:
    clock = Clock()
    limits = Limits(max_status_brains_per_second=2048)
    pace = ConnectionPace(5000, 100, clock=clock, limits=limits)
    assert pace.admit(events.GET_STATUS, 1024) is None  # two of 1024 brains a second
    assert pace.admit(events.GET_STATUS, 1024) is None
    refusal = pace.admit(events.GET_STATUS, 1024)
    assert refusal is not None
    assert "2048 brains listed by GetStatus a second" in refusal, refusal
    assert "MaxStatusBrainsPerSecond" in refusal and "GetStatus was not handled" in refusal
    assert pace.admit(events.CALL_LEARNING_ENGINE) is None  # its own bucket is untouched
    clock.now += 0.5  # half a second: room for one more
    assert pace.admit(events.GET_STATUS, 1024) is None
    assert pace.admit(events.GET_STATUS, 1) is not None


def test_a_getstatus_costlier_than_the_allowance_is_still_had_once_a_second() -> None:
    clock = Clock()
    pace = ConnectionPace(5000, 100, clock=clock, limits=Limits(max_status_brains_per_second=10))
    assert pace.admit(events.GET_STATUS, 1000) is None
    assert pace.admit(events.GET_STATUS, 1000) is not None
    clock.now += 1.0
    assert pace.admit(events.GET_STATUS, 1000) is None


@pytest.mark.parametrize(
    ("event", "field", "wire"),
    [
        (events.SAVE_BRAIN, "max_saves_per_second", "MaxSavesPerSecond"),
        (events.LOAD_BRAIN, "max_loads_per_second", "MaxLoadsPerSecond"),
        (events.DELETE_BRAIN, "max_deletes_per_second", "MaxDeletesPerSecond"),
    ],
)
def test_saves_loads_and_deletes_each_have_their_own_pace(event, field, wire) -> None:
    clock = Clock()
    pace = ConnectionPace(5000, 100, clock=clock, limits=Limits(**{field: 3}))
    for _ in range(3):
        assert pace.admit(event) is None
        pace.done()
    refusal = pace.admit(event)
    assert refusal is not None and wire in refusal and f"3 {event} events a second" in refusal
    others = {events.SAVE_BRAIN, events.LOAD_BRAIN, events.DELETE_BRAIN} - {event}
    assert all(pace.admit(other) is None for other in others)  # not this one's allowance


@pytest.fixture(scope="module")
def status_paced():
    engine = EmbeddedEngine(["--max-status-brains-per-second", "4"])
    engine.start()
    yield engine
    stop_cleanly(engine)


async def test_a_getstatus_flood_is_refused_naming_its_pace_and_others_are_answered(
    status_paced,
) -> None:
    flooder = await Recorder(status_paced.url).connect()
    other = await Recorder(status_paced.url).connect()
    for _ in range(4):  # 4 brains: one GetStatus of them takes the whole allowance
        await flooder.learn(transition(unique_agent("listed")))
    acks = await asyncio.gather(*(flooder.call("GetStatus", {}) for _ in range(20)))
    refused = [ack for ack in acks if "Errors" in ack]
    assert refused, acks  # 20 of 4 brains each, against 4 brains listed a second
    problem = refused[0]["Errors"][0]
    assert refused[0]["Event"] == "GetStatus" and problem["Field"] == "(connection)"
    assert "4 brains listed by GetStatus a second" in problem["Problem"], problem
    assert "MaxStatusBrainsPerSecond" in problem["Problem"], problem
    error = await flooder.next("ReceiveError")  # told as an event too (once a second)
    assert error["Event"] == "GetStatus"
    # Another connection has an allowance of its own, and transitions are not paced by it.
    status = await other.status()
    assert len(status["Brains"]) >= 4
    await flooder.learn(transition(unique_agent("after")))
    # One brain's status costs one token: had again once the flood's second is over.
    await flooder.disconnect()
    await other.disconnect()


# -- a client that does not read, cut off by bytes -------------------------------------------


async def test_a_client_that_asks_for_status_and_never_reads_is_cut_off_by_its_bytes() -> None:
    engine = EmbeddedEngine(
        [
            "--max-queued-bytes",
            "64KiB",
            "--max-queued-packets",
            "100000",  # far away: only the bytes can cut it
            "--max-events-per-second",
            "100000",
            "--max-status-brains-per-second",
            "100000",
        ]
    )
    engine.start()
    try:
        url = engine.url
        rec = await Recorder(url).connect()
        for index in range(20):  # a status of 20 brains: about 10 kB
            await rec.learn(transition(f"listed-{index}"))
        handshake = await asyncio.to_thread(polling, url)
        sid = json.loads(handshake[1:])["sid"]
        await asyncio.to_thread(polling, url, sid, "40")  # join the namespace
        event = "42" + json.dumps(["GetStatus", {}])
        for _ in range(40):  # it asks, and never polls for the answers
            try:
                await asyncio.to_thread(polling, url, sid, "\x1e".join([event] * 10))
            except urllib.error.HTTPError:
                break  # cut off
        line = await logged(engine, "does not read")
        assert "MaxQueuedBytes" in line and "disconnecting it" in line, line
        status = await rec.status()
        assert status["Connections"] == 1, status  # the deaf client is gone; this one is served
        await rec.learn(transition("listed-0"))
        await rec.disconnect()
    finally:
        stop_cleanly(engine)


# -- merged saves ----------------------------------------------------------------------------


async def test_two_savebrains_at_once_write_one_checkpoint_and_both_are_answered() -> None:
    with EmbeddedEngine() as engine:
        rec = await Recorder(engine.url).connect()
        await rec.trainers_running()  # a save waits for the training process otherwise
        agent = unique_agent("merged")
        await rec.learn(transition(agent, BufferSize=100_000))
        first, second = await asyncio.gather(
            rec.call("SaveBrain", {"Agent": agent}, timeout=60),
            rec.call("SaveBrain", {"Agent": agent}, timeout=60),
        )
        assert "Errors" not in first and "Errors" not in second, (first, second)
        assert "saved to" in first["Message"], first
        assert first["Message"] == second["Message"]  # the same checkpoint, written once
        await logged(engine, "joins the checkpoint being written")
        await logged(engine, f"brain '{agent}' saved:")  # the log may come after the answers
        # A line the engine logs later (a refused event): once it is read, so is any line
        # a second write had logged before the answers went.
        await rec.call("NoSuchEvent", {})
        await logged(engine, "NoSuchEvent")
        written = [line for line in engine.output if f"brain '{agent}' saved:" in line]
        assert len(written) == 1, written
        await rec.disconnect()
        assert engine.failures() == []


# -- the state folder's disk budget ----------------------------------------------------------


async def test_a_save_past_the_disk_budget_is_refused_naming_the_flag_and_nothing_is_written(
    tmp_path: Path,
) -> None:
    with EmbeddedEngine(["--max-state-bytes", "1KB", "--state-dir", str(tmp_path)]) as engine:
        rec = await Recorder(engine.url).connect()
        agent = unique_agent("full")
        await rec.learn(transition(agent))
        refused = await rec.refused("SaveBrain", {"Agent": agent}, "Agent")
        problem = refused["Errors"][0]["Problem"]
        assert "--max-state-bytes 1,000" in problem and "--evict-saved-brains" in problem, problem
        assert checkpoints.newest(checkpoints.folder_for(tmp_path, agent)) is None
        await rec.learn(transition(agent))  # it goes on serving
        await rec.disconnect()
        assert engine.failures() == []


def _saved(state_dir: Path, agent: str, when: float) -> Path:
    """A brain's checkpoint on disk, written ``when`` (seconds since the epoch)."""
    meta = {"agent": agent, "saved_at": "then"}
    answer = {"w": np.zeros(1000, np.float32)}  # 4 kB each
    checkpoint, _ = checkpoints.write(
        checkpoints.folder_for(state_dir, agent), meta, answer, answer, None
    )
    os.utime(checkpoint, (when, when))
    return checkpoint


def test_the_disk_budget_refuses_a_save_it_has_no_room_for(tmp_path: Path) -> None:
    for index, agent in enumerate(("old", "newer")):
        _saved(tmp_path, agent, 1000.0 + index)
    store = BrainStore(tmp_path, with_buffer=True)
    store.scan()
    store.max_bytes = store.used_bytes + 2000
    store.make_room("new", 1000, in_use=set())  # fits
    with pytest.raises(StateFull) as refused:
        store.make_room("new", 8000, in_use=set())
    assert f"--max-state-bytes {store.max_bytes:,}" in str(refused.value)
    assert "--evict-saved-brains" in str(refused.value)
    assert store.known == {"old", "newer"}  # nothing removed


def test_with_eviction_the_least_recently_written_saved_brains_make_room(
    tmp_path: Path, caplog
) -> None:
    for index, agent in enumerate(("oldest", "in-memory", "older", "newest")):
        _saved(tmp_path, agent, 1000.0 + index)
    store = BrainStore(tmp_path, with_buffer=True, evict=True)
    store.scan()
    store.max_bytes = store.used_bytes  # what the four hold
    two = store.sizes["oldest"] + store.sizes["older"]
    with caplog.at_level(logging.WARNING, logger="neurostudio.store"):
        # Room for a checkpoint of two brains' size once two of the four go: the least
        # recently written two that are not in use.
        store.make_room("new", two, in_use={"in-memory"})
    assert store.known == {"in-memory", "newest"}
    for gone in ("oldest", "older"):
        assert not checkpoints.folder_for(tmp_path, gone).exists()
    assert checkpoints.newest(checkpoints.folder_for(tmp_path, "in-memory")) is not None
    removed = [r.getMessage() for r in caplog.records if "removed saved brain" in r.getMessage()]
    assert len(removed) == 2 and "'oldest'" in removed[0] and "'older'" in removed[1], removed
    with pytest.raises(StateFull):  # only brains in use are left: no room can be made
        store.make_room("new", two + 1, in_use={"in-memory", "newest"})


def test_a_checkpoint_s_estimate_counts_what_rotation_keeps_beside_it(tmp_path: Path) -> None:
    """A brain rebuilt since its trained network was saved keeps that network's newest
    checkpoint beside its new ones (LoadBrain previous-build): the next checkpoint takes the
    folder to its own size plus that one, not to its own size alone."""
    folder = checkpoints.folder_for(tmp_path, "a")
    answer = {"w": np.zeros(1000, np.float32)}  # 4 kB each
    for builds in (1, 2):
        meta = {"agent": "a", "saved_at": "then", "builds": builds}
        checkpoints.write(folder, meta, answer, answer, None)
    assert len(list(folder.glob("ckpt-*"))) == 2  # the previous build's newest stays
    store = BrainStore(tmp_path, with_buffer=True)
    store.scan()
    store.max_bytes = held = store.used_bytes  # the folder as it is: about 8 kB
    store.make_room("a", 1000, in_use={"a"})  # about 4 kB stay beside it: it fits
    with pytest.raises(StateFull):  # about 5 kB beside those 4 kB do not
        store.make_room("a", held // 2 + 1000, in_use={"a"})
    with pytest.raises(StateFull):  # rebuilt since: its newest checkpoint stays too
        store.make_room("a", 1000, in_use={"a"}, replaces=False)


async def test_a_saved_checkpoint_counts_its_bytes_against_the_budget(tmp_path: Path) -> None:
    store = BrainStore(tmp_path, with_buffer=True, max_bytes=10_000)
    _, pending = store.save("a", 1, {"saved_at": "now"})
    store.answered(1, Saved("a", 1, 1, str(tmp_path), 9_000, 0.1, 0))
    assert pending.done.done() and store.used_bytes == 9_000
    assert store.in_flight("a") is None
    with pytest.raises(StateFull):
        store.make_room("b", 2_000, in_use={"a"})


# -- with --ray: what waits in the gateway, and actor calls given up in time ------------------


class _Stuck:
    """An actor method call that never answers (a stopped actor)."""

    def remote(self, *args):
        return asyncio.get_running_loop().create_future()


class _StoppedActor:
    deliver = _Stuck()
    collect = _Stuck()


def _learners() -> cluster.RayLearners:
    pytest.importorskip("ray")
    learners = cluster.RayLearners(
        "local", "test", 1, 1.0, 0.0, 1, lambda _: None, lambda *_: None, lambda: False
    )
    learners._actors = [_StoppedActor()]
    return learners


async def _until(condition, timeout: float = 10.0) -> None:
    deadline = asyncio.get_running_loop().time() + timeout
    while not condition():
        assert asyncio.get_running_loop().time() < deadline, "not within the timeout"
        await asyncio.sleep(0.01)


async def test_what_waits_in_the_gateway_for_a_stopped_actor_counts_as_queued() -> None:
    from server.common.messages import Drop

    learners = _learners()
    learners.send("a", [Drop("a", forget=False)])
    await _until(lambda: learners._in_flight[0] > 0)  # the first delivery, never answered
    in_flight = learners.queued_bytes("a")
    for index in range(50):  # names of 1000 bytes, each its own (pickle keeps one of equals)
        learners.send("a", [Drop(f"{index:04d}" * 250, forget=False)])
    await _until(lambda: not learners._outbox[0])  # flushed into a frame that waits
    assert learners.queued_bytes("a") > in_flight + 50 * 1000
    learners._closed = True
    for task in list(learners._tasks):
        task.cancel()


async def test_a_delivery_a_stopped_actor_never_answers_is_given_up_as_lost(monkeypatch) -> None:
    from server.common.messages import Drop

    monkeypatch.setattr(cluster, "ANSWER_S", 0.05)
    learners = _learners()
    learners.send("a", [Drop("a", forget=False)])
    await _until(lambda: learners._lost_deliveries[0])
    assert learners._in_flight[0] == 0  # the next messages may go
    learners._closed = True
    for task in list(learners._tasks):
        task.cancel()


async def test_a_collect_a_stopped_actor_never_answers_is_given_up(monkeypatch) -> None:
    monkeypatch.setattr(cluster, "ANSWER_S", 0.05)
    learners = _learners()
    learners._incarnations[0] = "answered-before"
    with pytest.raises(TimeoutError):
        await learners._collect(0, _StoppedActor(), 0.0)


# -- saves in flight: their bytes reserved, dropped by a delete, and a SaveBrain that joins ---


def _registry(tmp_path: Path, max_bytes: int = 0):
    from test_registry import LIMITS, Recorded

    from server.brains.registry import BrainRegistry

    learners = Recorded()
    store = BrainStore(tmp_path, with_buffer=True, max_bytes=max_bytes)
    return BrainRegistry(LIMITS, learners, 0, 1 << 20, lambda *_: None, store), learners


async def _learn(registry, agent: str, observations: str = "1011") -> None:
    from protocol.inbound import CallLearningEngine, decode

    call = {"Agent": agent, "LastAction": 1, "ActionSelected": 2, "Reward": 0.0}
    payload = {**call, "Observations": observations}
    await registry.observe(decode(CallLearningEngine, payload, registry.limits))


def _saves(learners) -> list:
    from server.common.messages import Save

    return [message for message in learners.sent if isinstance(message, Save)]


async def _asked(learners, count: int) -> list:
    """The Saves sent, once there are ``count`` (a SaveBrain asks from its own task, and
    nothing else runs here: a few turns of the loop are enough, or none will come)."""
    for _ in range(100):
        if len(_saves(learners)) >= count:
            break
        await asyncio.sleep(0)
    assert len(_saves(learners)) == count, _saves(learners)
    return _saves(learners)


def _written(save, state_dir: Path) -> Saved:
    """What a trainer does with a Save: the checkpoint written, and its answer."""
    weights = {"w": np.zeros(1000, np.float32)}
    path, size = checkpoints.write(Path(save.folder), save.meta, weights, weights, None)
    return Saved(save.agent, save.generation, save.request, str(path), size, 0.1, 0)


async def test_an_autosave_round_reserves_each_save_so_together_they_stay_in_the_budget(
    tmp_path: Path,
) -> None:
    from server.brains.lifecycle import checkpoint_bound

    registry, learners = _registry(tmp_path)
    for index in range(10):
        await _learn(registry, f"brain-{index}")
    one = checkpoint_bound(registry.lives.costs["brain-0"], with_buffer=True)
    registry.store.max_bytes = 3 * one + one // 2  # room for three checkpoints, not ten
    learners.sent.clear()
    assert registry.lives.autosave() == 3  # one synchronous loop: no save is answered meanwhile
    assert len(_saves(learners)) == 3
    assert registry.store.used_bytes == 3 * one <= registry.store.max_bytes
    assert len(registry.lives.unsaved()) == 10  # three being written, seven refused for now
    for save in _saves(learners):  # answered: each folder counts as measured, and the
        registry.lives.trainer_answered([_written(save, tmp_path)])  # reservations are gone
    assert registry.store.used_bytes == sum(registry.store.sizes.values())
    assert registry.store._reserved == {}


@pytest.mark.parametrize("recreated", [False, True])
async def test_a_brain_deleted_while_it_is_saved_never_comes_back(
    tmp_path: Path, recreated: bool
) -> None:
    from protocol.wire import ProtocolError

    registry, learners = _registry(tmp_path, max_bytes=1 << 30)
    await _learn(registry, "doomed")
    saving = asyncio.create_task(registry.lives.save("doomed"))
    try:
        [save] = await _asked(learners, 1)
        await registry.lives.delete("doomed")
        if recreated:  # a new brain of that name, before the old save is answered
            await _learn(registry, "doomed")
        # The trainer was already writing: it finishes after the delete, and answers.
        registry.lives.trainer_answered([_written(save, tmp_path)])
        assert checkpoints.newest(registry.store.folder("doomed")) is None
        assert "doomed" not in registry.store.known and "doomed" not in registry.store.sizes
        assert registry.store.used_bytes == 0  # nor is its reservation held
        assert registry.store.in_flight("doomed") is None
        if recreated:
            assert registry.brains["doomed"].saved_at is None  # not the old one's checkpoint
        with pytest.raises(ProtocolError) as refused:
            await asyncio.wait_for(saving, 10)
        assert "was deleted while its checkpoint was being written" in refused.value.message
    finally:
        saving.cancel()


async def test_a_savebrain_after_changes_waits_for_the_next_checkpoint_not_the_one_in_flight(
    tmp_path: Path,
) -> None:
    registry, learners = _registry(tmp_path)
    await _learn(registry, "busy")
    first = asyncio.create_task(registry.lives.save("busy"))
    [save] = await _asked(learners, 1)
    await _learn(registry, "busy", "1100")  # a transition the checkpoint being written lacks
    later = [asyncio.create_task(registry.lives.save("busy")) for _ in range(3)]
    await asyncio.sleep(0)  # they run up to their wait
    registry.lives.trainer_answered([written := _written(save, tmp_path)])
    assert written.checkpoint in (await asyncio.wait_for(first, 10)).message
    saves = await _asked(learners, 2)  # one follow-up for the three, with the transition
    assert not any(task.done() for task in later)
    registry.lives.trainer_answered([follow_up := _written(saves[1], tmp_path)])
    answers = await asyncio.wait_for(asyncio.gather(*later), 10)
    assert all(follow_up.checkpoint in answer.message for answer in answers), answers
    assert len(_saves(learners)) == 2


def test_a_vector_brain_counts_its_journal_only_where_the_engine_keeps_one() -> None:
    """The engine keeps each transition no checkpoint holds yet for a lost training process,
    up to a buffer's worth: counted in MemoryBytes, but not with --ray, where none is kept."""
    hp = DEFAULT_HYPERPARAMETERS.model_copy(update={"buffer_size": 10_000})
    kept = budget.cost_of(hp, 16, 10_000)
    ray = budget.cost_of(hp, 16, 10_000, journal=False)
    assert kept.memory_bytes - ray.memory_bytes == budget.journal_bytes(10_000, 16, None)
    assert budget.journal_bytes(10_000, 16, None) >= 10_000 * (2 * 4 * 16)  # its observations
    assert budget.journal_bytes(10_000, 0, (1, 84, 84)) == 0  # frames wait only for a tick


def test_a_ppo_round_weighs_its_minibatch_steps_and_its_unsliced_start() -> None:
    """A PPO update runs a minibatch step at a time between the other brains' work, but
    starts with passes over its whole rollout at once: the budget weighs the larger."""
    from protocol.hyperparameters import Hyperparameters
    from protocol.wire import ProtocolError

    limits = Limits()
    # SB3's RolloutSteps 2048 (the engine's default before it was measured), 12 x 12 frames.
    catch = Hyperparameters(algorithm="ppo", max_actions=3, rollout_steps=2048)
    cost = budget.cost_of(catch, 0, catch.rollout_steps, (1, 12, 12))
    budget.check_brain("catch", cost, catch, 0, limits, (1, 12, 12))  # fits
    assert cost.round_cost == cost.round_cost // (3 * 2048) * 3 * 2048  # the start weighs most
    huge = Hyperparameters(algorithm="ppo", max_actions=3, rollout_steps=200_000, nodes=512)
    cost = budget.cost_of(huge, 64, huge.rollout_steps)
    with pytest.raises(ProtocolError) as refused:
        budget.check_brain("huge", cost, huge, 64, limits)
    [problem] = refused.value.problems
    assert problem.field == "RolloutSteps" and "passes over its RolloutSteps 200000" in (
        problem.problem
    )


def test_a_ppo_brain_over_the_round_budget_is_told_what_fits_under_both_of_its_terms() -> None:
    from protocol.hyperparameters import Hyperparameters
    from protocol.wire import ProtocolError

    hp = Hyperparameters(
        algorithm="ppo", max_actions=4, frame_stack=4, rollout_steps=2048, mini_batch_size=64
    )
    frame = (1, 84, 84)
    cost = budget.cost_of(hp, 0, hp.rollout_steps, frame)
    with pytest.raises(ProtocolError) as refused:
        budget.check_brain("eyes", cost, hp, 0, Limits(), frame)
    [problem] = refused.value.problems
    # Both terms are over: the update's start and its Epochs steps, each said with its room.
    assert problem.field == "RolloutSteps"
    assert "RolloutSteps up to" in problem.problem and "Epochs up to" in problem.problem
    fits = int(problem.problem.split("RolloutSteps up to ")[1].split()[0])
    epochs = int(problem.problem.split("Epochs up to ")[1].split()[0])
    smaller = hp.model_copy(update={"rollout_steps": max(fits, 64), "epochs": epochs})
    cost = budget.cost_of(smaller, 0, smaller.rollout_steps, frame)
    budget.check_brain("eyes", cost, smaller, 0, Limits(), frame)  # what it said fits
