"""The brains on disk, as the event loop sees them: where each one's checkpoints are, reading
the small part a resumed brain answers from, and the saves in flight.

The training processes write and read the tensors (``server/learning/trainer.py``, through
``server/storage/checkpoints.py``); the event loop reads only a checkpoint's ``meta.json`` and the
weights it answers with, off the loop in a worker thread, and renames or removes folders.

The state folder's bytes are bounded by ``--max-state-bytes`` (0: unbounded): each brain's
folder is measured at start and after each checkpoint, and a save that would take the folder
past the bound is refused (``StateFull``), or, with ``--evict-saved-brains``, first makes room
by removing the least recently written brains that are only on disk. A save's estimate is
reserved from the moment it is let through until it is answered (or abandoned, or its brain
deleted): saves asked for in one go (an autosave round, SaveBrains from many connections) each
see the others' and cannot take the folder past the bound together.

Each brain's journal (``server/storage/wal.py``: what it acknowledged that no checkpoint holds yet)
is in its folder, counts in its bytes, and makes a brain that never got a checkpoint one that is
on disk: ``resumable`` names what a brain resumes from (its newest checkpoint, its journal, or
both). ``flush_journals`` writes them at each autosave tick, in worker threads, one flush of a
brain at a time; a Saved checkpoint trims what it makes redundant.
"""

import asyncio
import contextlib
import itertools
import logging
import os
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any, NamedTuple, Protocol

from protocol.wire import ProtocolError
from server.common.messages import Save, Saved
from server.common.weights import Snapshot, from_arrays
from server.storage import checkpoints, wal

log = logging.getLogger("neurostudio.store")


class Journaled(Protocol):
    """What ``flush_journals`` asks of a brain (``brains.brain.Brain``): its name, and the
    batch its journal lacks, told back whether it was written."""

    name: str

    def journal_batch(self) -> wal.Batch | None: ...

    def journal_flushed(self, batch: wal.Batch) -> None: ...

    def journal_failed(self, batch: wal.Batch) -> None: ...


class Resumable(NamedTuple):
    """What a brain on disk resumes from: its newest checkpoint, and whether it has a journal
    (which holds what came after that checkpoint, or, alone, the whole brain since its build).
    ``BrainStore.newest`` stays the checkpoint alone: SaveBrain, LoadBrain and rotation are
    about checkpoints, and only a resume reads the journal."""

    checkpoint: Path | None
    journal: bool


class Stored(NamedTuple):
    """A brain's newest checkpoint, read: its metadata and the weights it answers with."""

    checkpoint: Path
    meta: dict[str, Any]
    snapshot: Snapshot


class PendingSave(NamedTuple):
    agent: str
    meta: dict[str, Any]  # the event loop's half of the brain it was asked with
    done: asyncio.Future  # the trainer's Saved or SaveFailed


class StateFull(Exception):
    """A checkpoint that would take the state folder past ``--max-state-bytes``."""


class BrainStore:
    def __init__(self, state_dir: Path, with_buffer: bool, max_bytes: int = 0, evict: bool = False):
        self.state_dir = state_dir
        self.with_buffer = with_buffer
        self.max_bytes = max_bytes  # 0: unbounded
        self.evict = evict  # make room by removing the least recently written saved brains
        self._requests = itertools.count(1)
        self.pending: dict[int, PendingSave] = {}
        self._saving: dict[str, int] = {}  # agent -> its save's request, while one is asked
        self.known: set[str] = set()  # names with a checkpoint on disk, as far as this engine knows
        self.sizes: dict[str, int] = {}  # agent -> bytes of its folder, as last measured
        self.written: dict[str, float] = {}  # agent -> when its newest checkpoint was written
        # agent -> the bytes its folder may hold once its next checkpoint is written, from
        # make_room until that is answered
        self._reserved: dict[str, int] = {}
        # agent -> the bytes of its folder that a new checkpoint of its network leaves in place
        # (the previous build's newest checkpoint, which rotation keeps, its journal, what was
        # moved aside): measured with the folder, counted with every estimate
        self._stays: dict[str, int] = {}
        # Saves of brains deleted while they were written: their answers are no one's, and
        # what they wrote goes. (One int per such delete; a Drop can leave one never answered.)
        self._dropped: set[int] = set()
        # agent -> the end of its journal flush in a worker thread, while one is
        self._journaling: dict[str, asyncio.Future] = {}
        self._removals: dict[str, int] = {}  # agent -> its folder's removals, for those flushes

    def folder(self, agent: str) -> Path:
        return checkpoints.folder_for(self.state_dir, agent)

    def newest(self, agent: str) -> Path | None:
        """The brain's newest checkpoint on disk, if any (one listing of its folder)."""
        try:
            return checkpoints.newest(self.folder(agent))
        except OSError as error:  # EMFILE, EACCES: nothing is known of it now, nor changed
            raise ProtocolError.single(
                "Agent",
                f"the checkpoints of brain '{agent}' cannot be listed now "
                f"({error.strerror or error}); they are kept: fix that (ulimit -n, the "
                "folder's permissions) and call again",
            ) from None

    def journal_folder(self, agent: str) -> Path:
        return wal.folder_of(self.folder(agent))

    def resumable(self, agent: str) -> Resumable | None:
        """What the brain resumes from, if it is on disk (its newest checkpoint, its journal,
        or both; ``newest``'s error if its checkpoints cannot be listed now)."""
        checkpoint = self.newest(agent)
        journal = wal.has_header(self.journal_folder(agent))
        return Resumable(checkpoint, journal) if checkpoint or journal else None

    def on_disk(self, agent: str) -> bool:
        return self.resumable(agent) is not None

    def scan(self) -> None:
        """Learn which brains are on disk: a readable checkpoint, or a journal's header (once,
        at start: a listing of the state folder and a read of each newest meta.json)."""
        checkpoints.clear_leftovers(self.state_dir / "brains")  # a DeleteBrain cut short
        saved = checkpoints.saved_brains(self.state_dir)
        self.known = set(saved)
        for agent, checkpoint in saved.items():
            self.sizes[agent] = _folder_bytes(checkpoint.parent)
            self._stays[agent] = max(0, self.sizes[agent] - _folder_bytes(checkpoint))
            self.written[agent] = checkpoint.stat().st_mtime
        for agent, journal in wal.journaled_brains(self.state_dir).items():
            if agent not in self.known:  # a brain that never got a checkpoint
                self.known.add(agent)
                self.sizes[agent] = self._stays[agent] = _folder_bytes(journal.parent)
                self.written[agent] = (journal / wal.HEADER).stat().st_mtime

    @property
    def used_bytes(self) -> int:
        """The state folder's bytes of brains, as this engine knows them: a brain being saved
        counts the larger of its folder and what it will hold after (its new checkpoint's
        estimate, and what that leaves in place: its older checkpoints of the same build go
        once the new one is whole)."""
        return sum(self._held(agent) for agent in self.sizes.keys() | self._reserved.keys())

    def _held(self, agent: str) -> int:
        return max(self.sizes.get(agent, 0), self._reserved.get(agent, 0))

    def make_room(self, agent: str, estimate: int, in_use: set[str], replaces: bool = True) -> None:
        """Before a checkpoint of ``agent`` of about ``estimate`` bytes: StateFull if it would
        take the state folder past ``max_bytes``, unless ``evict`` and removing saved brains
        (least recently written first; never one in ``in_use``, in memory or being saved)
        makes room. Each brain removed is logged. Let through, the folder's size after it is
        reserved for the save that follows (``save``) until it is answered. ``replaces``:
        whether it is of the network of the brain's newest checkpoint, which it then replaces;
        else (a brain rebuilt or reset since) rotation keeps that one, as the previous build's."""
        stays = self._stays.get(agent, 0) if replaces else self.sizes.get(agent, 0)
        after = self.used_bytes - self._held(agent) + estimate + stays
        if not self.max_bytes or after <= self.max_bytes:
            self._reserved[agent] = estimate + stays
            return
        if self.evict:
            spare = set(self.sizes) - in_use - self._saving.keys() - self._reserved.keys()
            spare.discard(agent)
            for other in sorted(spare, key=lambda name: self.written.get(name, 0.0)):
                freed = self.sizes.get(other, 0)
                self.remove(other)
                after -= freed
                log.warning(
                    "removed saved brain '%s' (%d bytes, the least recently written) to make "
                    "room for a checkpoint of '%s' within --max-state-bytes %d",
                    other,
                    freed,
                    agent,
                    self.max_bytes,
                )
                if after <= self.max_bytes:
                    self._reserved[agent] = estimate + stays
                    return
        raise StateFull(
            f"a checkpoint of brain '{agent}' (about {estimate:,} bytes) would take the state "
            f"folder {self.state_dir} to about {after:,} bytes, past --max-state-bytes "
            f"{self.max_bytes:,} ({self.used_bytes:,} held now): DeleteBrain brains no longer "
            "needed, raise --max-state-bytes"
            + (
                ""
                if self.evict
                else ", or start the engine with --evict-saved-brains to remove the least "
                "recently written saved brains"
            )
        )

    def in_flight(self, agent: str) -> PendingSave | None:
        """The save of ``agent`` asked for and not yet answered, if any."""
        request = self._saving.get(agent)
        return self.pending.get(request) if request is not None else None

    async def read(self, checkpoint: Path) -> Stored:
        """A checkpoint's metadata and answering weights, read in a worker thread.
        CheckpointError if they do not read."""
        return await asyncio.to_thread(_read, checkpoint)

    def move_aside(self, agent: str, checkpoint: Path) -> Path:
        """A checkpoint, or a journal (its folder), that did not read: kept for a person."""
        aside = checkpoints.move_aside(checkpoint)
        what = "journal" if checkpoint.name == wal.FOLDER else "checkpoint"
        log.warning("moved the %s of '%s' that did not read to %s", what, agent, aside)
        if not self.on_disk(agent):
            self.known.discard(agent)
        return aside

    # -- journals (server/storage/wal.py) ---------------------------------------------------------

    async def flush_journals(self, brains: Iterable["Journaled"]) -> int:
        """Write to each brain's journal what it lacks, in worker threads, and wait for them;
        a brain whose last flush is still being written (the stop's, during a tick's) waits
        for it first, so a brain's flushes are written one at a time, in order. A flush
        that would take the state folder past ``max_bytes`` is skipped (its entries wait),
        with one warning a round. Returns the brains written."""
        brains = list(brains)
        for brain in brains:  # one flush of a brain at a time, in order: the stop's waits
            if (flushing := self._journaling.get(brain.name)) is not None:
                await asyncio.shield(flushing)
        flushes, full = [], []
        used = self.used_bytes
        for brain in brains:
            if brain.name in self._journaling:  # another round took it meanwhile
                continue
            batch = brain.journal_batch()
            if batch is None:
                continue
            if self.max_bytes and used + batch.estimate > self.max_bytes:
                brain.journal_failed(batch)
                full.append(brain.name)
                continue
            used += batch.estimate
            # Its removals counted now, with its batch taken: a DeleteBrain before its
            # thread starts is one the flush must see too.
            removals = self._removals.get(brain.name, 0)
            done = self._journaling[brain.name] = asyncio.get_running_loop().create_future()
            flushes.append(self._flush_journal(brain, batch, removals, done))
        if full:
            log.warning(
                "%d brain(s)' journal not written: it would take the state folder %s past "
                "--max-state-bytes %d (first: '%s'); what they acknowledged waits in memory "
                "for room (DeleteBrain brains no longer needed, or raise --max-state-bytes)",
                len(full),
                self.state_dir,
                self.max_bytes,
                full[0],
            )
        written = await asyncio.gather(*flushes)
        return sum(written)

    async def _flush_journal(
        self, brain: "Journaled", batch: wal.Batch, removals: int, done: asyncio.Future
    ) -> bool:
        agent, folder = brain.name, self.journal_folder(brain.name)
        try:
            added = await asyncio.to_thread(wal.write, folder, batch)
            if self._removals.get(agent, 0) != removals:  # deleted while it was written
                await asyncio.to_thread(wal.remove, folder)
                return False
        except OSError as error:
            brain.journal_failed(batch)
            log.warning("could not write the journal of '%s' (%s): it tries again", agent, error)
            return False
        finally:
            del self._journaling[agent]
            done.set_result(None)
        brain.journal_flushed(batch)
        self.known.add(agent)
        self.sizes[agent] = max(0, self.sizes.get(agent, 0) + added)
        self._stays[agent] = max(0, self._stays.get(agent, 0) + added)
        self.written.setdefault(agent, time.time())
        return True

    def read_journal(self, agent: str, builds: int) -> list[wal.Segment]:
        """The segments of build ``builds`` in the brain's journal, for a restore (on the
        loop: a rare path, and a checkpoint trims it to about --autosave-seconds of frames).
        Empty if it has none or its header does not read."""
        try:
            journal = wal.read(self.journal_folder(agent), builds)
        except wal.JournalError as error:
            log.warning("the journal of '%s' does not read: %s", agent, error)
            return []
        return journal.segments if journal else []

    def journal_flush(self, agent: str) -> asyncio.Future | None:
        """The end of the brain's journal flush in a worker thread, while one runs."""
        return self._journaling.get(agent)

    async def load_journal(self, agent: str) -> wal.Journal | None:
        """The brain's journal, for a resume (in a worker thread). JournalError if its header
        does not read. A flush of it still being written is waited for: read without it, the
        brain resumed would number its next entries as that flush's."""
        if (flushing := self._journaling.get(agent)) is not None:
            await asyncio.shield(flushing)
        return await asyncio.to_thread(wal.read, self.journal_folder(agent))

    def remove(self, agent: str) -> None:
        """The brain's folder goes, and any save of it in flight is dropped: whoever waits on
        it hears that the brain was deleted, and its late answer is ignored, so what the
        trainer writes then goes too (``answered``) and the brain never comes back."""
        for request, pending in list(self.pending.items()):
            if pending.agent == agent:
                del self.pending[request]
                self._dropped.add(request)
                if not pending.done.done():
                    pending.done.set_result(
                        f"brain '{agent}' was deleted while its checkpoint was being written"
                    )
        self._saving.pop(agent, None)
        self._reserved.pop(agent, None)
        self._removals[agent] = self._removals.get(agent, 0) + 1  # a journal flush's ends
        checkpoints.remove(self.folder(agent))
        self.known.discard(agent)
        self.sizes.pop(agent, None)
        self._stays.pop(agent, None)
        self.written.pop(agent, None)

    def kept(self, agent: str) -> None:
        """A ``remove`` the disk refused: the brain's folder is still there, and counts."""
        self.known.add(agent)
        self.sizes[agent] = self._stays[agent] = _folder_bytes(self.folder(agent))

    def save(self, agent: str, generation: int, meta: dict[str, Any]) -> tuple[Save, PendingSave]:
        """The message that asks a trainer for a checkpoint, and what will hear its answer."""
        request = next(self._requests)
        pending = PendingSave(agent, meta, asyncio.get_running_loop().create_future())
        self.pending[request] = pending
        self._saving[agent] = request
        message = Save(agent, generation, request, str(self.folder(agent)), meta, self.with_buffer)
        return message, pending

    def answered(self, request: int, answer: Any) -> PendingSave | None:
        """A trainer's answer to a save (or why none will come). None if the save is no one's
        (its brain was deleted meanwhile): then what it wrote is removed."""
        if request in self._dropped:
            self._dropped.discard(request)
            if isinstance(answer, Saved):
                self._discard(answer)
            return None
        pending = self.pending.pop(request, None)
        if pending is not None and self._saving.get(pending.agent) == request:
            del self._saving[pending.agent]
            self._reserved.pop(pending.agent, None)
        if pending is not None and not pending.done.done():
            pending.done.set_result(answer)
        if pending is not None and isinstance(answer, Saved):
            meta = pending.meta
            folder = self.journal_folder(pending.agent)
            wal.trim(folder, meta.get("builds"), meta.get("stored_since_build"))
            self.known.add(pending.agent)
            # Rotation keeps the previous build's newest checkpoint too: measured, not assumed.
            folder = _folder_bytes(self.folder(pending.agent))
            self.sizes[pending.agent] = max(answer.bytes, folder)
            self._stays[pending.agent] = max(0, folder - answer.bytes)
            self.written[pending.agent] = time.time()
        return pending

    def abandon(self, agents: set[str], why: str) -> None:
        """Saves that will not be answered (their training process was lost)."""
        for request, pending in list(self.pending.items()):
            if pending.agent in agents:
                self.answered(request, why)

    def _discard(self, late: Saved) -> None:
        """A checkpoint written for a brain deleted meanwhile. Only that checkpoint goes: a
        new brain of the same name may be writing its own in the folder."""
        checkpoints.remove(Path(late.checkpoint))
        with contextlib.suppress(OSError):  # it stays if anything else is in it
            self.folder(late.agent).rmdir()
        log.info(
            "removed %s, written for brain '%s' after it was deleted", late.checkpoint, late.agent
        )


def _folder_bytes(folder: Path) -> int:
    """Bytes of the files under ``folder`` (a brain's checkpoints, moved-aside ones too)."""
    total = 0
    for root, _, files in os.walk(folder):
        for name in files:
            try:
                total += os.stat(os.path.join(root, name)).st_size
            except OSError:
                continue  # removed meanwhile
    return total


def _read(checkpoint: Path) -> Stored:
    meta = checkpoints.read_meta(checkpoint)
    arrays = checkpoints.read_tensors(checkpoint, meta, checkpoints.ANSWER)
    try:
        activation = meta["hyperparameters"]["Activation"]
        snapshot = from_arrays(arrays, activation)
    except (KeyError, TypeError, ValueError) as error:
        raise checkpoints.CheckpointError(
            f"{checkpoint / checkpoints.ANSWER} holds no weights to answer with ({error})"
        ) from None
    return Stored(checkpoint, meta, snapshot)
