"""server/brains/lifecycle.py: a brain's life as one state machine. Its table is what the docs show,
and what events do in each phase, in-process with a recorder for the learner service."""

import asyncio
import threading
from pathlib import Path

import pytest
from brains import learner_for
from test_registry import Recorded, call, evicting_registry, next_save, written

from protocol.limits import Limits
from protocol.wire import ProtocolError
from server.brains.lifecycle import (
    AT_ONCE,
    CHANGES,
    STOPPING,
    TABLE,
    Act,
    Event,
    Phase,
    table_markdown,
)
from server.brains.registry import BrainRegistry
from server.common.messages import BrainFailed, Create, Save
from server.common.weights import to_arrays
from server.storage import checkpoints, wal
from server.storage.store import BrainStore

ROOT = Path(__file__).resolve().parent.parent


def test_docs_show_the_table_the_engine_runs() -> None:
    """docs/BRAINS.md's table of a brain's life is ``TABLE``, as ``table_markdown`` writes it:
    a change to either that leaves the other is caught here."""
    assert table_markdown() in (ROOT / "docs" / "BRAINS.md").read_text()


def test_every_phase_says_what_every_event_does_and_the_engine_s_own_events_never_wait() -> None:
    for phase in Phase:
        assert set(TABLE[phase]) == set(Event), phase
        for event in AT_ONCE:
            assert TABLE[phase][event] is not Act.WAIT, (phase, event)
    # Only a client's events create or resume a brain, and only one that is not in memory.
    for phase, row in TABLE.items():
        makes = {e for e, act in row.items() if act in (Act.CREATE, Act.RESUME)}
        assert makes <= CHANGES | {Event.READ}
        assert not makes or phase in (Phase.ABSENT, Phase.ON_DISK)


async def test_phases_follow_a_brain_through_its_eviction(tmp_path) -> None:
    registry, learners = evicting_registry(tmp_path, max_brains=1)
    lives = registry.lives
    assert lives.phase("Idle") is Phase.ABSENT
    await registry.observe(call("Idle"))
    assert lives.phase("Idle") is Phase.RESIDENT
    newcomer = asyncio.create_task(registry.observe(call("New")))  # evicts Idle
    save = await next_save(learners, "Idle")
    assert lives.phase("Idle") is Phase.EVICTING
    lives.trainer_answered([written(save)])
    await asyncio.wait_for(newcomer, 10)
    assert "Idle" not in registry.brains and lives.phase("New") is Phase.RESIDENT


async def test_a_save_that_waited_past_the_start_of_the_stop_is_refused_not_written_again(
    tmp_path,
) -> None:
    """A SaveBrain that waits for the checkpoint in flight (the brain changed since it was asked
    for) resumes into a stopping engine: the stop's own last save holds what it sent, so it is
    refused naming the stop, and asks for no checkpoint after the stop's."""
    registry, learners = evicting_registry(tmp_path, max_brains=4)
    lives = registry.lives
    await registry.observe(call("Guard"))
    lives.autosave()
    first = await next_save(learners, "Guard")
    await registry.observe(call("Guard", previous=None))  # so the write in flight lacks it
    waiting = asyncio.create_task(lives.save("Guard"))
    await asyncio.sleep(0.05)
    assert lives.phase("Guard") is Phase.SAVING and not waiting.done()
    assert await lives.stop() == 1  # the stop begins, and asks for the last checkpoint
    lives.trainer_answered([written(first)])
    with pytest.raises(ProtocolError) as refused:
        await asyncio.wait_for(waiting, 10)
    assert refused.value.problems[0].problem == STOPPING
    saves = [m for m in learners.sent if isinstance(m, Save) and m.agent == "Guard"]
    assert len(saves) == 2  # the autosave's and the stop's: none after it


@pytest.mark.parametrize("event", sorted(CHANGES, key=lambda e: e.value))
async def test_once_the_stop_has_begun_every_event_that_changes_a_brain_is_refused(
    tmp_path, event
) -> None:
    registry, _ = evicting_registry(tmp_path, max_brains=4)
    await registry.observe(call("Guard"))
    await registry.lives.stop()
    with pytest.raises(ProtocolError) as refused:
        await registry.lives.enter("Guard", event)
    assert refused.value.problems[0].field == "(engine)"
    assert await registry.lives.enter("Guard", Event.READ) is Act.SERVE


async def test_a_brain_deleted_during_its_eviction_is_unknown_to_the_events_after(tmp_path) -> None:
    """The eviction still awaits its save when DeleteBrain removes the brain: the name is
    absent from then on (a SaveBrain names it as unknown), not 'evicting' until that eviction
    wakes, and the eviction, once answered, leaves the new brain its room."""
    registry, learners = evicting_registry(tmp_path, max_brains=1)
    lives = registry.lives
    await registry.observe(call("Idle"))
    newcomer = asyncio.create_task(registry.observe(call("New")))  # evicts Idle
    save = await next_save(learners, "Idle")
    await lives.delete("Idle")
    assert lives.phase("Idle") is Phase.ABSENT
    with pytest.raises(ProtocolError) as refused:
        await lives.save("Idle")
    assert "no brain named 'Idle'" in refused.value.problems[0].problem
    lives.trainer_answered([written(save)])
    await asyncio.wait_for(newcomer, 10)
    assert list(registry.brains) == ["New"]


async def test_loading_a_failed_brain_waits_for_its_checkpoint_being_written(tmp_path) -> None:
    registry, learners = evicting_registry(tmp_path, max_brains=4)
    lives = registry.lives
    await registry.observe(call("Guard"))
    brain = registry.brains["Guard"]
    lives.trainer_answered([BrainFailed("Guard", brain.generation, "out of memory")])
    saving = asyncio.create_task(lives.save("Guard"))
    save = await next_save(learners, "Guard")
    assert lives.phase("Guard") is Phase.FAILED
    loading = asyncio.create_task(lives.load("Guard"))
    await asyncio.sleep(0.05)
    assert not loading.done()  # its write could rotate away what the load would read
    lives.trainer_answered([written(save)])
    await asyncio.wait_for(saving, 10)
    with pytest.raises(ProtocolError):  # the recorder's checkpoint is not on disk
        await asyncio.wait_for(loading, 10)


def journaling_registry(tmp_path):
    learners = Recorded()
    store = BrainStore(tmp_path, with_buffer=True)
    limits = Limits(memory_budget=1 << 30)
    registry = BrainRegistry(
        limits, learners, 0, 1 << 20, lambda *_: None, store, journal_to_disk=True
    )
    return registry, learners


def write_checkpoint(registry, learners, agent: str, **meta) -> Path:
    """A checkpoint of ``agent`` as its training process would write it, its meta changed by
    ``meta`` (as the brain's state when it was saved)."""
    brain = registry.brains[agent]
    [create] = [m for m in learners.sent if isinstance(m, Create) and m.agent == agent][-1:]
    weights = to_arrays(learner_for(create).weights())
    state = {**brain.loop_state(), "learner": {"buffer_fill": 0}, **meta}
    folder = registry.store.folder(agent)
    path, _ = checkpoints.write(folder, state, weights, weights, None)
    return path


def write_journal_header(registry, agent: str, builds: int) -> None:
    """The journal as a tick wrote it for build ``builds`` of ``agent`` (no entries)."""
    brain = registry.brains[agent]
    header = {**brain._identity(), "builds": builds, "step": brain.step}
    header |= {"transitions_dropped": 0, "frame_serial": 0}
    batch = wal.Batch(agent, builds, 1, header, [], {}, True)
    wal.write(registry.store.journal_folder(agent), batch)


async def test_a_journal_the_checkpoint_has_seen_and_left_does_not_stand_in_for_it(
    tmp_path,
) -> None:
    """LoadBrain previous-build brought back build 1 of a folder that held 2, and a SaveBrain
    wrote it before a journal tick rewrote the journal's header (still build 2): the brain
    resumes from that checkpoint, not as build 2 from fresh weights."""
    registry, learners = journaling_registry(tmp_path)
    await registry.observe(call("A"))
    checkpoint = write_checkpoint(registry, learners, "A", builds=1, builds_seen=2)
    write_journal_header(registry, "A", builds=2)
    registry.lives.forget("A")
    brain, logs = await registry.lives.resident("A")
    assert (brain.builds, brain.checkpoint) == (1, checkpoint), logs[-1].message
    assert "resumed from its checkpoint" in logs[-1].message


async def test_loadbrain_newest_loads_the_checkpoint_not_the_journal_of_a_rebuild(
    tmp_path,
) -> None:
    """A call of another width rebuilt the brain (build 2) after its checkpoint (build 1), and
    a tick wrote build 2's journal: LoadBrain goes back to the checkpoint, as asked, and a later
    rebuild numbers past the one it replaced."""
    registry, learners = journaling_registry(tmp_path)
    await registry.observe(call("A"))
    checkpoint = write_checkpoint(registry, learners, "A")
    registry.brains["A"].reset()  # build 2
    write_journal_header(registry, "A", builds=2)
    said = await registry.lives.load("A")
    brain = registry.brains["A"]
    assert (brain.builds, brain.checkpoint) == (1, checkpoint), said.message
    assert brain.builds_seen == 2
    brain.reset()
    assert brain.builds == 3


async def test_deletebrain_waits_for_the_journal_being_written(tmp_path, monkeypatch) -> None:
    """A journal flush in a worker thread would put the brain's folder back under a DeleteBrain
    that ran beside it (which then read as refused, or the brain came back at the next start):
    the delete waits for it, then removes everything."""
    registry, _ = journaling_registry(tmp_path)
    await registry.observe(call("A"))
    writing, release = threading.Event(), threading.Event()
    write = wal.write

    def held(folder, batch):  # a failpoint: the write waits until the test lets it go
        writing.set()
        release.wait(10)
        return write(folder, batch)

    monkeypatch.setattr(wal, "write", held)
    flushing = asyncio.create_task(registry.lives.flush_journals())
    assert await asyncio.to_thread(writing.wait, 10)
    deleting = asyncio.create_task(registry.lives.delete("A"))
    await asyncio.sleep(0.05)
    assert not deleting.done()
    release.set()
    said = await asyncio.wait_for(deleting, 10)
    assert "deleted" in said.message
    await flushing
    assert not registry.store.on_disk("A") and "A" not in registry.brains
