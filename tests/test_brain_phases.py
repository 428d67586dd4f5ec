"""server/lifecycle.py: a brain's life as one state machine. Its table is what the docs show,
and what events do in each phase, in-process with a recorder for the learner service."""

import asyncio
from pathlib import Path

import pytest
from test_registry import call, evicting_registry, next_save, written

from protocol.wire import ProtocolError
from server.lifecycle import AT_ONCE, CHANGES, STOPPING, TABLE, Act, Event, Phase, table_markdown
from server.messages import BrainFailed, Save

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
