"""server/brains/registry.py in-process: what a CallLearningEngine stores, seen in the messages the
registry hands the learner service (a recorder here: this is about what is sent, not how)."""

import asyncio
import errno
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from protocol.inbound import CallLearningEngine, decode
from protocol.limits import Limits
from protocol.wire import ProtocolError
from server.brains.registry import BrainRegistry
from server.common.messages import Add, Save, Saved
from server.storage import checkpoints
from server.storage.store import BrainStore

LIMITS = Limits(memory_budget=1 << 30)


class Recorded:
    """The learner service's seam (lifecycle.Learners), keeping what it is sent."""

    def __init__(self):
        self.sent: list = []

    def place(self, agent: str) -> int:
        return 0

    def send(self, agent: str, messages: list) -> None:
        self.sent += messages

    def queued_bytes(self, agent: str) -> int:
        return 0

    def running(self, index: int) -> bool:
        return True


@pytest.fixture
def registry(tmp_path) -> tuple[BrainRegistry, Recorded]:
    learners = Recorded()
    store = BrainStore(tmp_path, with_buffer=True)
    registry = BrainRegistry(LIMITS, learners, 0, 1 << 20, lambda *_: None, store)
    return registry, learners


async def stored(registry: BrainRegistry, learners: Recorded, **payload) -> tuple:
    """One call's stored transition: its old and new observations, as the learner gets them."""
    call = {"Agent": "Guard", "LastAction": 1, "ActionSelected": 2, "Reward": 0.0, **payload}
    learners.sent.clear()
    await registry.observe(decode(CallLearningEngine, call, LIMITS))
    [add] = [m for m in learners.sent if isinstance(m, Add)]
    transition = add.transition.unpacked()
    return transition.obs.tolist(), transition.next_obs.tolist()


async def test_the_old_observation_is_the_remembered_one_or_the_one_sent_under_the_new_encoding(
    registry,
) -> None:
    registry, learners = registry
    old, new = await stored(registry, learners, Observations="1011", PreviousObservations="0000")
    assert (old, new) == ([0, 0, 0, 0], [1, 0, 1, 1])
    old, new = await stored(registry, learners, Observations="1100")  # the remembered one
    assert (old, new) == ([1, 0, 1, 1], [1, 1, 0, 0])
    old, _ = await stored(registry, learners, Observations="0110", PreviousObservations="0101")
    assert old == [0, 1, 0, 1]  # sent, and not the remembered one
    # A new encoding in the call: its old observation is encoded anew under it.
    reduced = {"ObsEncoding": "reduced", "ObsReducer": 100}
    old, new = await stored(registry, learners, Observations="0111", **reduced)
    assert old == pytest.approx([1.1]) and new == pytest.approx([1.11])
    old, _ = await stored(registry, learners, Observations="0001", **reduced)
    assert old == pytest.approx([np.float32(1.11)])


def evicting_registry(tmp_path, max_brains: int) -> tuple[BrainRegistry, Recorded]:
    learners = Recorded()
    store = BrainStore(tmp_path, with_buffer=True)
    limits = Limits(memory_budget=1 << 30, max_brains=max_brains)
    return BrainRegistry(limits, learners, 0, 1 << 20, lambda *_: None, store), learners


def call(agent: str, previous: str | None = "0000"):
    payload = {"Agent": agent, "LastAction": 1, "ActionSelected": 2, "Reward": 0.0}
    payload |= {"Observations": "1011", "PreviousObservations": previous}
    return decode(CallLearningEngine, payload, LIMITS)


async def next_save(learners: Recorded, agent: str, after: int = 0) -> Save:
    """The next Save of ``agent`` the registry sends, past the first ``after`` of them."""
    async with asyncio.timeout(10):
        while True:
            saves = [m for m in learners.sent if isinstance(m, Save) and m.agent == agent]
            if len(saves) > after:
                return saves[after]
            await asyncio.sleep(0.01)


def written(save: Save) -> Saved:
    return Saved(save.agent, save.generation, save.request, f"{save.folder}/ckpt", 1, 0.0, 0)


async def test_an_evicted_brain_leaves_only_once_a_checkpoint_holds_every_call_it_acknowledged(
    tmp_path,
) -> None:
    registry, learners = evicting_registry(tmp_path, max_brains=1)
    await registry.observe(call("Idle"))
    newcomer = asyncio.create_task(registry.observe(call("New")))  # evicts Idle: saves it first
    first = await next_save(learners, "Idle")
    assert first.meta["step"] == 1
    await registry.observe(call("Idle", previous=None))  # acknowledged while that is written
    registry.lives.trainer_answered([written(first)])
    second = await next_save(learners, "Idle", after=1)  # that one lacks it: saved again
    assert second.meta["step"] == 2
    assert "Idle" in registry.brains
    registry.lives.trainer_answered([written(second)])
    await asyncio.wait_for(newcomer, 10)
    assert set(registry.brains) == {"New"}


async def test_two_new_names_make_room_with_two_brains_not_one(tmp_path) -> None:
    registry, learners = evicting_registry(tmp_path, max_brains=2)
    for agent in ("Oldest", "Older"):
        await registry.observe(call(agent))
    newcomers = [asyncio.create_task(registry.observe(call(a))) for a in ("First", "Second")]
    for agent in ("Oldest", "Older"):  # each eviction picks a brain of its own
        registry.lives.trainer_answered([written(await next_save(learners, agent))])
    await asyncio.wait_for(asyncio.gather(*newcomers), 10)
    assert set(registry.brains) == {"First", "Second"}


async def test_a_delete_the_disk_refuses_is_refused_and_the_brain_stays(
    tmp_path, monkeypatch
) -> None:
    # As on a --state-dir made read-only while the engine runs: DeleteBrain must not answer
    # "deleted" for a brain whose checkpoints come back at the next start.
    registry, _ = evicting_registry(tmp_path, max_brains=4)
    await registry.observe(call("Kept"))
    (registry.store.folder("Kept") / "ckpt-000001").mkdir(parents=True)

    def read_only(*_args, **_kwargs):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(os, "rename", read_only)
    monkeypatch.setattr(shutil, "rmtree", lambda *args, **kwargs: None)  # ignore_errors=True
    with pytest.raises(ProtocolError) as refused:
        await registry.lives.delete("Kept")
    assert "could not be deleted" in refused.value.message and "Kept" in registry.brains


async def test_checkpoints_that_cannot_be_listed_now_refuse_the_call_and_stay(
    tmp_path, monkeypatch
) -> None:
    registry, _ = evicting_registry(tmp_path, max_brains=4)
    (registry.store.folder("OnDisk") / "ckpt-000001").mkdir(parents=True)
    real_iterdir = Path.iterdir

    def no_descriptors(self):
        if self.name.startswith("ondisk"):
            raise OSError(errno.EMFILE, "Too many open files")
        return real_iterdir(self)

    monkeypatch.setattr(Path, "iterdir", no_descriptors)
    for act in (registry.lives.save, registry.lives.delete, registry.lives.load):
        with pytest.raises(ProtocolError) as refused:
            await act("OnDisk")
        assert "cannot be listed now (Too many open files)" in refused.value.message
    monkeypatch.undo()
    assert checkpoints.newest(registry.store.folder("OnDisk")) is not None
