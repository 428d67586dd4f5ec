"""What each brain did, a second at a time: for TensorBoard (``--logdir``) and the dashboard.

A brain keeps a ``Tally``, a few sums its calls and rounds add to (no allocation, no I/O on
the answer path). Once a second the engine takes every tally's window (a ``BrainSecond``):
the dashboard's ``ReceiveDashboard`` is made of them, and ``TensorBoard`` hands them to a
thread of its own that writes the event files, one run per brain, so the event loop never
writes a file.
"""

import logging
import queue
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol.outbound import BrainSecond
from server.storage.checkpoints import file_key

log = logging.getLogger("neurostudio.metrics")


def scalars(second: BrainSecond, seconds: float) -> list[tuple[str, float, int]]:
    """A brain's window as TensorBoard scalars: (tag, value, step), step being its Step."""
    values = {
        "reward": second.reward,
        "max_q": second.max_q,
        "loss": second.loss,
        "round_ms": second.round_ms,
        "rounds_per_s": second.rounds / seconds,
        "buffer_fill": second.buffer_fill,
        "epsilon": second.epsilon,
    }
    found = [(tag, float(v), second.step) for tag, v in values.items() if v is not None]
    for step, total, length in second.episodes:
        found += [("episode/return", total, step), ("episode/length", float(length), step)]
    return found


@dataclass
class Tally:
    rewards: float = 0.0
    transitions: int = 0
    max_q: float = 0.0
    answers: int = 0
    losses: float = 0.0
    rounds: int = 0
    round_ms: float = 0.0
    episodes: list[tuple[int, float, int]] = field(default_factory=list)

    def transition(self, reward: float) -> None:
        self.rewards += reward
        self.transitions += 1

    def episode(self, step: int, total: float, length: int) -> None:
        """An episode ended at ``step`` (its NPC's own return and length: several NPCs on one
        brain each have their own, ``server/brains/instances.py``)."""
        if len(self.episodes) < 1000:  # a window's worth of very short episodes is plenty
            self.episodes.append((step, total, length))

    def answered(self, max_q: float) -> None:
        self.max_q += max_q
        self.answers += 1

    def round(self, loss: float, round_ms: float) -> None:
        self.losses += loss
        self.rounds += 1
        self.round_ms += round_ms

    def take(
        self, agent: str, step: int, model_version: int, buffer_fill: int, epsilon: float
    ) -> BrainSecond | None:
        """The window since the last take, and a fresh one; None if nothing happened."""
        if not (self.transitions or self.answers or self.rounds):
            return None
        window = BrainSecond(
            agent=agent,
            step=step,
            model_version=model_version,
            transitions=self.transitions,
            reward=self.rewards / self.transitions if self.transitions else None,
            max_q=self.max_q / self.answers if self.answers else None,
            rounds=self.rounds,
            loss=self.losses / self.rounds if self.rounds else None,
            round_ms=self.round_ms / self.rounds if self.rounds else None,
            buffer_fill=buffer_fill,
            epsilon=epsilon,
            episodes=self.episodes,
        )
        self.rewards = self.max_q = self.losses = self.round_ms = 0.0
        self.transitions = self.answers = self.rounds = 0
        self.episodes = []
        return window


class ScalarWriter:
    """One run's event file of scalars, as torch's ``SummaryWriter.add_scalar`` writes them,
    from the tensorboard package's own writer: the engine's process never imports torch (its
    memory and its seconds at start), ``--logdir`` or not."""

    def __init__(self, logdir: str, flush_secs: float):
        # Imported here: only an engine with --logdir pays for loading tensorboard.
        from tensorboard.compat.proto import event_pb2, summary_pb2
        from tensorboard.summary.writer.event_file_writer import EventFileWriter

        self._event, self._summary = event_pb2.Event, summary_pb2.Summary
        self._file = EventFileWriter(logdir, flush_secs=flush_secs)

    def add_scalar(self, tag: str, value: float, step: int) -> None:
        point = self._summary.Value(tag=tag, simple_value=float(value))
        summary = self._summary(value=[point])
        self._file.add_event(self._event(wall_time=time.time(), step=int(step), summary=summary))

    def close(self) -> None:
        self._file.close()


# A brain that has reported nothing this long has its event file closed (a file and a thread
# each, in tensorboard's writer): an engine that has seen thousands of agents keeps only the
# recent ones open. Its next second opens a new event file in the same run, which TensorBoard
# reads with the others. At most MAX_OPEN_WRITERS are open at once, the least recently
# written closed first.
IDLE_WRITER_S = 60.0
MAX_OPEN_WRITERS = 64


class TensorBoard:
    """Event files under ``logdir``, one run per brain, written by a thread of its own.

    A brain's run is ``logdir/<agent>``, so TensorBoard lists brains by name. Two names that
    a case-folding file system would put in one folder ("Guard", "guard"), and names that
    file systems treat specially (leading or trailing dots and spaces, as in ".."), get the
    checkpoints' safe key instead (``checkpoints.file_key``): never two brains in one run,
    never a folder outside ``logdir``.
    """

    def __init__(
        self,
        logdir: Path,
        *,
        idle_s: float = IDLE_WRITER_S,
        max_open: int = MAX_OPEN_WRITERS,
        writer_type: Callable[..., Any] = ScalarWriter,
        clock: Callable[[], float] = time.monotonic,
    ):
        self._writer_type = writer_type
        self.logdir = logdir
        self.idle_s, self.max_open = idle_s, max_open
        self._clock = clock
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._write, name="tensorboard", daemon=True)
        self._thread.start()

    def add(self, agent: str, scalars: list[tuple[str, float, int]]) -> None:
        self._queue.put(("add", agent, scalars))

    def forget(self, agent: str) -> None:
        """Close ``agent``'s event file now (its brain was deleted or evicted)."""
        self._queue.put(("forget", agent, None))

    def sync(self, timeout: float = 10.0) -> bool:
        """Wait until everything queued so far is written (and idle writers closed)."""
        done = threading.Event()
        self._queue.put(("sync", done, None))
        return done.wait(timeout)

    @staticmethod
    def run_of(agent: str, taken: dict[str, str]) -> str:
        """The run folder's name for ``agent``; ``taken`` maps case-folded names to agents."""
        folded = agent.casefold()
        if agent.strip(" .") == agent and taken.setdefault(folded, agent) == agent:
            return agent
        return file_key(agent)

    def close(self, timeout: float = 2.0) -> None:
        self._queue.put(None)
        self._thread.join(timeout)

    def _write(self) -> None:
        # agent -> (writer, when it last wrote), the least recently written first
        writers: OrderedDict[str, tuple[Any, float]] = OrderedDict()
        taken: dict[str, str] = {}
        while True:
            try:
                item = self._queue.get(timeout=self.idle_s / 2)  # wakes to close idle ones
            except queue.Empty:
                item = ("idle", None, None)
            if item is None:
                break
            kind, agent, scalars = item
            try:
                if kind == "add":
                    writer = self._writer(writers, taken, agent)
                    for tag, value, step in scalars:
                        writer.add_scalar(tag, value, step)
                elif kind == "forget" and agent in writers:
                    writers.pop(agent)[0].close()
                self._close_idle(writers)
            except Exception:  # a full disk: the engine goes on without its event files
                log.exception("could not write TensorBoard events for %s", agent)
            if kind == "sync":
                agent.set()
        for writer, _ in writers.values():
            writer.close()

    def _writer(self, writers: OrderedDict, taken: dict[str, str], agent: str) -> Any:
        now = self._clock()
        if agent in writers:
            writer = writers.pop(agent)[0]
        else:
            while len(writers) >= self.max_open:
                writers.popitem(last=False)[1][0].close()
            writer = self._writer_type(str(self.logdir / self.run_of(agent, taken)), flush_secs=5)
        writers[agent] = (writer, now)
        return writer

    def _close_idle(self, writers: OrderedDict) -> None:
        now = self._clock()
        while writers and now - next(iter(writers.values()))[1] >= self.idle_s:
            writers.popitem(last=False)[1][0].close()
