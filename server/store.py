"""The brains on disk, as the event loop sees them: where each one's checkpoints are, reading
the small part a resumed brain answers from, and the saves in flight.

The training processes write and read the tensors (``server/trainer.py``, through
``server/checkpoints.py``); the event loop reads only a checkpoint's ``meta.json`` and the
weights it answers with, off the loop in a worker thread, and renames or removes folders.
"""

import asyncio
import itertools
import logging
from pathlib import Path
from typing import Any, NamedTuple

from server import checkpoints
from server.messages import Save, Saved
from server.weights import Snapshot, from_arrays

log = logging.getLogger("neurostudio.store")


class Stored(NamedTuple):
    """A brain's newest checkpoint, read: its metadata and the weights it answers with."""

    checkpoint: Path
    meta: dict[str, Any]
    snapshot: Snapshot


class PendingSave(NamedTuple):
    agent: str
    saved_at: str
    done: asyncio.Future  # the trainer's Saved or SaveFailed


class BrainStore:
    def __init__(self, state_dir: Path, with_buffer: bool):
        self.state_dir = state_dir
        self.with_buffer = with_buffer
        self._requests = itertools.count(1)
        self.pending: dict[int, PendingSave] = {}
        self.known: set[str] = set()  # names with a checkpoint on disk, as far as this engine knows

    def folder(self, agent: str) -> Path:
        return checkpoints.folder_for(self.state_dir, agent)

    def newest(self, agent: str) -> Path | None:
        """The brain's newest checkpoint on disk, if any (one listing of its folder)."""
        return checkpoints.newest(self.folder(agent))

    def scan(self) -> None:
        """Learn which brains have a readable checkpoint (once, at start: a listing of the
        state folder and a read of each newest meta.json)."""
        self.known = set(checkpoints.saved_brains(self.state_dir))

    async def read(self, checkpoint: Path) -> Stored:
        """A checkpoint's metadata and answering weights, read in a worker thread.
        CheckpointError if they do not read."""
        return await asyncio.to_thread(_read, checkpoint)

    def move_aside(self, agent: str, checkpoint: Path) -> Path:
        aside = checkpoints.move_aside(checkpoint)
        log.warning("moved the checkpoint of '%s' that did not read to %s", agent, aside)
        if self.newest(agent) is None:
            self.known.discard(agent)
        return aside

    def remove(self, agent: str) -> None:
        checkpoints.remove(self.folder(agent))
        self.known.discard(agent)

    def save(self, agent: str, generation: int, meta: dict[str, Any]) -> tuple[Save, PendingSave]:
        """The message that asks a trainer for a checkpoint, and what will hear its answer."""
        request = next(self._requests)
        pending = PendingSave(agent, meta["saved_at"], asyncio.get_running_loop().create_future())
        self.pending[request] = pending
        message = Save(agent, generation, request, str(self.folder(agent)), meta, self.with_buffer)
        return message, pending

    def answered(self, request: int, answer: Any) -> PendingSave | None:
        pending = self.pending.pop(request, None)
        if pending is not None and not pending.done.done():
            pending.done.set_result(answer)
        if pending is not None and isinstance(answer, Saved):
            self.known.add(pending.agent)
        return pending

    def abandon(self, agents: set[str], why: str) -> None:
        """Saves that will not be answered (their training process was lost)."""
        for request, pending in list(self.pending.items()):
            if pending.agent in agents:
                self.answered(request, why)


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
