"""server/storage/wal.py, a brain's journal on disk: its format, a torn segment, trimming by a
checkpoint, a new build, the --max-state-bytes budget, and a brain made again from it; then
through real engine processes, killed: an engine and its training process killed before that
process was up, and an image brain's training process killed after a checkpoint."""

import asyncio
import contextlib
import json
import logging
import os
import signal
import struct
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from harness import TrainerGate, steady, stop_engine, transition, unique_agent

from clients.embedded import EmbeddedEngine
from protocol.hyperparameters import Hyperparameters
from protocol.inbound import CallLearningEngine
from server.brains.brain import Brain
from server.common.encoding import observation_features
from server.common.frames import Frame
from server.common.messages import Add, Create, Saved
from server.common.messages import Frame as FrameMessage
from server.storage import checkpoints, wal
from server.storage.store import BrainStore

HP = Hyperparameters(batch_size=2, buffer_size=50, epochs=1, max_actions=4)
IMAGE_HP = Hyperparameters(batch_size=2, buffer_size=50, epochs=1, max_actions=2, frame_stack=2)


def generations():
    count = iter(range(1, 1_000_000))
    return lambda: next(count)


def vector_brain(name: str = "v") -> Brain:
    brain = Brain(name, HP, 4, 7, generations())
    brain.messages.clear()
    return brain


def image_brain(name: str = "i") -> Brain:
    brain = Brain(name, IMAGE_HP, 1, 7, generations(), frame_shape=(1, 4, 4))
    brain.messages.clear()
    return brain


def feed(brain: Brain, calls: int, start: int = 0) -> None:
    """``calls`` transitions, each with its own reward (so each is told apart on replay)."""
    for i in range(start, start + calls):
        call = CallLearningEngine(action_selected=1 + i % 4, reward=float(i), observations="1011")
        features = observation_features("1011", brain.hp)
        brain.observe(call, brain.trajectory("npc")[0], features, features)


def feed_frames(brain: Brain, calls: int) -> None:
    for i in range(calls):
        call = CallLearningEngine(action_selected=1 + i % 2, reward=float(i), observations="1")
        pixels = np.full((1, 4, 4), i % 256, np.uint8)
        brain.observe_frames(
            call, brain.trajectory("npc")[0], None, Frame(pixels, np.array([i / 10], np.float32))
        )


def flush(store: BrainStore, *brains: Brain) -> int:
    return asyncio.run(store.flush_journals(brains))


def rewards(messages) -> list[float]:
    return [m.transition.reward for m in messages if isinstance(m, Add)]


@pytest.fixture
def store(tmp_path: Path) -> BrainStore:
    return BrainStore(tmp_path, with_buffer=True)


def test_a_brain_that_never_got_a_checkpoint_is_made_again_from_its_journal(store) -> None:
    brain = vector_brain()
    feed(brain, 5)
    assert flush(store, brain) == 1
    feed(brain, 3, start=5)
    assert flush(store, brain) == 1
    assert flush(store, brain) == 0  # nothing new: nothing written
    segments = sorted(p.name for p in store.journal_folder("v").glob("seg-*"))
    assert len(segments) == 2, segments  # one per flush, only what came since the last

    assert store.resumable("v") == (None, True)
    journal = wal.read(store.journal_folder("v"))
    assert journal.header["hyperparameters"] == HP.to_wire() and journal.builds == 1
    again = Brain("v", HP, 4, journal.header["seed"], generations(), build=journal.builds)
    [create] = [m for m in again.messages if isinstance(m, Create)]
    assert create.seed == 7 + 1  # the seed's first network, as the brain had
    assert again.replay(journal, 0) == 8
    assert rewards(again.messages) == [float(i) for i in range(8)]
    assert (again.step, again.buffer_fill, again.stored_since_build) == (8, 8, 8)
    sent = [m for m in again.messages if isinstance(m, Add)][0].transition
    original = [e.message for e in brain._journal][0].transition
    assert sent._replace() == original  # every field, the observations' bytes too


def test_a_torn_segment_is_skipped_with_a_warning_and_the_rest_replays(store, caplog) -> None:
    brain = vector_brain()
    for start in (0, 3, 6):
        feed(brain, 3, start=start)
        flush(store, brain)
    paths = sorted(store.journal_folder("v").glob("seg-*"))
    data = paths[1].read_bytes()
    paths[1].write_bytes(data[: len(data) // 2])  # the write a kill cut short
    with caplog.at_level(logging.WARNING, logger="neurostudio.wal"):
        journal = wal.read(store.journal_folder("v"))
    assert "skipped journal segment" in caplog.text and paths[1].name in caplog.text
    assert [e.message.transition.reward for e in journal.entries()] == [0, 1, 2, 6, 7, 8]
    flipped = bytearray(paths[2].read_bytes())
    flipped[-10] ^= 1
    paths[2].write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="CRC-32"):
        wal.decode(paths[2].read_bytes())


def test_a_damaged_header_makes_the_journal_unreadable(store) -> None:
    brain = vector_brain()
    feed(brain, 2)
    flush(store, brain)
    (store.journal_folder("v") / wal.HEADER).write_bytes(b'{"format": 1, "agent": "v"')
    with pytest.raises(wal.JournalError, match="does not describe a brain"):
        wal.read(store.journal_folder("v"))


def test_a_checkpoint_trims_the_segments_it_holds(store) -> None:
    brain = vector_brain()
    for start in (0, 4, 8):
        feed(brain, 4, start=start)
        flush(store, brain)
    meta = brain.loop_state()
    meta["stored_since_build"] = 8  # the checkpoint holds the first two flushes
    asyncio.run(_save(store, brain, meta))
    assert len(list(store.journal_folder("v").glob("seg-*"))) == 1
    [left] = wal.read(store.journal_folder("v")).segments
    assert [e.number for e in left.entries] == [9, 10, 11, 12]
    # Of another build, a checkpoint trims nothing.
    assert wal.trim(store.journal_folder("v"), 2, 100) == 0


async def _save(store: BrainStore, brain: Brain, meta: dict):
    message, pending = store.save(brain.name, brain.generation, meta)
    folder = store.folder(brain.name) / "ckpt-000001"
    answer = Saved(brain.name, brain.generation, message.request, str(folder), 10, 1.0, 8)
    store.answered(message.request, answer)
    return message, pending


def test_a_new_build_rewrites_the_header_and_its_segments_go(store) -> None:
    brain = vector_brain()
    feed(brain, 4)
    flush(store, brain)
    brain.reset()
    feed(brain, 2, start=100)
    flush(store, brain)
    journal = wal.read(store.journal_folder("v"))
    assert journal.builds == 2 and journal.counters()["step"] == 2  # counted from the reset
    names = [p.name for p in store.journal_folder("v").glob("seg-*")]
    assert len(names) == 1 and names[0].startswith("seg-000002-"), names
    assert [e.message.transition.reward for e in journal.entries()] == [100, 101]


def test_a_flush_past_max_state_bytes_is_skipped_and_its_entries_wait(tmp_path, caplog) -> None:
    store = BrainStore(tmp_path, with_buffer=True, max_bytes=2_000)
    brains = [vector_brain("a"), vector_brain("b")]
    for brain in brains:
        feed(brain, 30)
    with caplog.at_level(logging.WARNING, logger="neurostudio.store"):
        assert flush(store, *brains) == 0
    warnings = [r for r in caplog.records if "journal not written" in r.message]
    assert len(warnings) == 1 and "2 brain(s)" in warnings[0].message  # one line a round
    assert not store.journal_folder("a").exists()
    store.max_bytes = 0  # room again: what waited is written
    assert flush(store, *brains) == 2
    assert len(wal.read(store.journal_folder("a")).entries()) == 30
    assert store.sizes["a"] == wal.bytes_of(store.journal_folder("a"))


def test_the_scan_counts_a_journal_only_brain_as_on_disk(store, tmp_path) -> None:
    brain = vector_brain("Guard")
    feed(brain, 2)
    flush(store, brain)
    later = BrainStore(tmp_path, with_buffer=True)
    later.scan()
    assert later.known == {"Guard"} and later.sizes["Guard"] > 0
    assert later.resumable("Guard") == (None, True) and later.resumable("guard") is None


def test_an_image_brain_keeps_its_frames_only_until_they_are_written(store) -> None:
    brain = image_brain()
    feed_frames(brain, 6)
    assert sum(isinstance(e.message, FrameMessage) for e in brain._unflushed) == 6
    flush(store, brain)
    assert not brain._unflushed and not brain._journal  # on disk, not in memory
    feed_frames(brain, 2)  # the tail not written yet
    brain.messages.clear()
    note = brain.restore("killed", store.read_journal("i", brain.builds))
    frames = [m for m in brain.messages if isinstance(m, FrameMessage)]
    adds = [m for m in brain.messages if isinstance(m, Add)]
    assert [f.serial for f in frames] == list(range(8))
    assert rewards(adds) == [1.0, 2.0, 3.0, 4.0, 5.0, 0.0, 1.0]  # every transition acked
    assert brain.buffer_fill == len(adds) == brain.stored_since_build
    assert all(m.generation == brain.generation for m in brain.messages[1:])
    assert f"the {len(adds)} transitions stored since were sent to it again" in note.message


def test_a_batch_being_written_is_sent_again_once(store) -> None:
    brain = image_brain()
    feed_frames(brain, 4)
    batch = brain.journal_batch()  # on its way to disk
    entries = brain.journal_entries([])
    assert entries == batch.entries
    wal.write(store.journal_folder("i"), batch)
    on_disk = store.read_journal("i", brain.builds)
    read_back = brain.journal_entries(on_disk)  # read from disk, not twice
    assert [(n, m._replace(generation=0)) for n, m in read_back] == [
        (n, m._replace(generation=0)) for n, m in batch.entries
    ]


def test_a_segment_is_magic_table_bytes_and_crc(store) -> None:
    brain = vector_brain()
    feed(brain, 1)
    batch = brain.journal_batch()
    data = wal.encode(batch.entries, batch.counters)
    assert data.startswith(wal.MAGIC)
    (length,) = struct.unpack("<I", data[len(wal.MAGIC) : len(wal.MAGIC) + 4])
    assert length < len(data)
    entries, counters = wal.decode(data)
    assert counters == {"step": 1, "transitions_dropped": 0, "frame_serial": 0}
    assert entries[0].number == 1 and entries[0].message.transition.reward == 0.0


# -- through a real engine, killed -------------------------------------------------------------

PIXELS = (6, 6, 1)


def image_call(agent: str, i: int) -> dict:
    frame = np.full(PIXELS, 20 + 10 * (i % 8), np.uint8)
    frame[i % 6, :, 0] = 230
    return {
        "Agent": agent,
        "ObsFormat": "raw",
        "ObsShape": list(PIXELS),
        "Observations": frame.tobytes(),
        "LastAction": i % 2 + 1,
        "ActionSelected": (i + 1) % 2 + 1,
        "Reward": float(i % 3 == 0),
        "MaxActions": 2,
        "BatchSize": 4,
        "BufferSize": 64,
    }


async def journaled(state: Path, agent: str, step: int, timeout: float = 20.0) -> bool:
    """Whether the brain's journal on disk came to hold Step ``step`` within ``timeout`` (an
    autosave tick writes it). Not asserted: without a journal, the game's view is."""
    folder = wal.folder_of(checkpoints.folder_for(state, agent))
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with contextlib.suppress(wal.JournalError, OSError):
            journal = wal.read(folder)
            if journal is not None and journal.counters()["step"] >= step:
                return True
        await asyncio.sleep(0.05)
    return False


def engine_on(state: Path, *flags: str) -> EmbeddedEngine:
    engine = EmbeddedEngine(["--state-dir", str(state), "--autosave-seconds", "1", *flags])
    engine.start()
    return engine


def killed(engine: EmbeddedEngine) -> None:
    engine.process.send_signal(signal.SIGKILL)
    engine.process.wait()


async def test_a_brain_whose_training_process_never_came_up_outlives_kill_9_of_both(
    tmp_path, monkeypatch, recorder_factory
) -> None:
    # Its training process is held at its start (as while torch imports, only for as long as
    # the test needs): no checkpoint can be written, the engine acknowledges anyway, and only
    # the journal keeps what it acknowledged through a kill -9 of the engine and the process.
    gate = TrainerGate(tmp_path, monkeypatch)
    state = tmp_path / "state"
    first = engine_on(state)
    try:
        rec = await recorder_factory(first.url)
        await gate.held()
        agent = unique_agent("unbuilt")
        for _ in range(12):
            acked = (await rec.learn(transition(agent, **{"BatchSize": 4})))["Step"]
        await journaled(state, agent, acked)
        [held] = [int(p.name.split("-")[1]) for p in gate.folder.glob("held-*")]
        killed(first)
        os.kill(held, signal.SIGKILL)
    finally:
        stop_engine(first)
    gate.open()

    second = engine_on(state)
    try:
        rec = await recorder_factory(second.url)
        assert agent in (await rec.status())["SavedBrains"], "".join(second.output[-20:])
        ack = await rec.learn(transition(agent, **{"BatchSize": 4}))
        assert ack["Step"] == acked + 1  # resumed, not afresh: every acknowledged one is there
        brain = await rec.brain(agent)
        assert brain["BufferFill"] == acked + 1 and brain["TransitionsDropped"] == 0
        [note] = [log for log in rec.pending("ReceiveLog") if "journal" in log["Message"]]
        assert f"{acked} transitions sent to its learner again" in note["Message"]
        await rec.trainers_running()
        async with asyncio.timeout(60):  # its learner is built, from its seed and journal
            while (await rec.brain(agent))["Problem"] is not None:
                await asyncio.sleep(0.05)
    finally:
        assert stop_engine(second) == 0, "".join(second.output[-20:])


async def test_an_image_brain_loses_no_acknowledged_frame_with_its_training_process(
    tmp_path, recorder_factory
) -> None:
    # After a checkpoint, the training process stops (SIGSTOP: it writes no checkpoint of
    # what follows) while the game goes on; then it is killed. Its replacement loads the
    # checkpoint and is sent the frames and transitions since, from the journal on disk.
    state = tmp_path / "state"
    engine = engine_on(state)
    try:
        rec = await recorder_factory(engine.url)
        await rec.trainers_running()
        agent = unique_agent("pixels")
        for i in range(8):
            await rec.learn(image_call(agent, i))
        saved = await rec.call("SaveBrain", {"Agent": agent})
        assert "saved to" in saved["Message"], saved
        [pid] = [t["Pid"] for t in (await rec.status())["Trainers"]]
        os.kill(pid, signal.SIGSTOP)
        for i in range(8, 20):
            acked = (await rec.learn(image_call(agent, i)))["Step"]
        await journaled(state, agent, acked)
        rec.pending("ReceiveLog")
        os.kill(pid, signal.SIGKILL)
        async with asyncio.timeout(60):
            while not any("restarting" in log["Message"] for log in rec.pending("ReceiveLog")):
                await asyncio.sleep(0.05)
        await rec.trainers_running()
        brain = await steady(rec, agent, 60)
        assert brain["Step"] == acked and brain["TransitionsDropped"] == 0
        assert brain["BufferFill"] == acked, brain  # none lost with the process's buffer
    finally:
        assert stop_engine(engine) == 0, "".join(engine.output[-20:])


def test_a_flush_that_ends_after_its_brain_was_deleted_leaves_nothing(store) -> None:
    async def flush_during_delete() -> None:
        brain = vector_brain()
        feed(brain, 3)
        flushing = asyncio.create_task(store.flush_journals([brain]))
        await asyncio.sleep(0)  # the write is in its worker thread
        store.remove("v")  # DeleteBrain
        await flushing

    asyncio.run(flush_during_delete())
    assert not store.folder("v").exists() and not store.on_disk("v")


def test_a_ppo_transition_s_fields_survive_a_segment_and_older_rows_read_as_before() -> None:
    from server.common.messages import Add, Transition

    obs = np.array([1.0, 2.0], np.float32).tobytes()
    full = Transition(obs, 0, 0, 1.5, obs, False, None, 1, 7, True, (0.25, -1.5), -2.25)
    entries, _ = wal.decode(wal.encode([wal.Entry(1, Add("b", 1, full))], {}))
    assert entries[0].message.transition == full
    # A row of a journal written before continuous actions (12 fields): their defaults.
    data = wal.encode([wal.Entry(1, Add("b", 1, full))], {})
    head_at = len(wal.MAGIC) + 4
    (length,) = struct.unpack("<I", data[len(wal.MAGIC) : head_at])
    head = json.loads(data[head_at : head_at + length])
    head["entries"][0] = head["entries"][0][:12]
    table = json.dumps(head).encode()
    body = wal.MAGIC + struct.pack("<I", len(table)) + table + data[head_at + length : -4]
    older = body + struct.pack("<I", zlib.crc32(body))
    [entry], _ = wal.decode(older)
    assert entry.message.transition == full._replace(continuous=(), log_prob=None)
