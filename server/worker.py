"""The training worker: one thread that runs brains' training rounds off the event loop.

Why a thread (see the README's design section for the measurement): a round of the default
network is ~1 ms of small PyTorch kernels; a thread shares the brains' buffers with no copying,
and PyTorch releases the GIL inside its kernels. Rounds are queued per brain, at most
``max_pending_rounds`` deep: when transitions arrive faster than training, the extra rounds are
skipped and counted, so the backlog (and the staleness of predictions) stays bounded. Brains
with rounds due take turns, one round each, so a busy agent cannot starve a quiet one.
"""

import collections
import logging
import threading
from collections.abc import Callable

from server.brain import Brain, RoundResult

log = logging.getLogger("neurostudio.worker")

# Called on the training thread with what a round gave: its result, or why it failed.
TRAINING_THREAD = "neurostudio-trainer"

RoundDone = Callable[[Brain, RoundResult | Exception], None]


class TrainingWorker:
    """Owns the training thread. ``on_round`` is called from that thread after each round."""

    def __init__(self, on_round: RoundDone, max_pending_rounds: int):
        self._on_round = on_round
        self._max_pending = max_pending_rounds
        self._due: collections.deque[Brain] = collections.deque()
        self._wake = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self.rounds = 0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=TRAINING_THREAD, daemon=True)
        self._thread.start()

    def stop(self, timeout: float) -> bool:
        """Ask the thread to finish its current round and end. True if it ended in time."""
        with self._wake:
            self._stopping = True
            self._due.clear()
            self._wake.notify()
        if self._thread is None:
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def schedule(self, brain: Brain) -> None:
        """One more round is due for ``brain`` (or is skipped if its backlog is full)."""
        with self._wake:
            if brain.pending_rounds >= self._max_pending:
                brain.rounds_skipped += 1
                return
            brain.pending_rounds += 1
            if brain.pending_rounds == 1:
                self._due.append(brain)
                self._wake.notify()

    def forget(self, brain: Brain) -> None:
        """Drop the rounds still due for ``brain`` (it was reset)."""
        with self._wake:
            brain.pending_rounds = 0
            if brain in self._due:
                self._due.remove(brain)

    def _run(self) -> None:
        while True:
            with self._wake:
                while not self._due and not self._stopping:
                    self._wake.wait()
                if self._stopping:
                    return
                brain = self._due.popleft()
            try:
                result = brain.train_round(stopping=lambda: self._stopping)
            except Exception as error:  # a failing round must not end training for the others
                log.warning("training round of brain '%s' failed: %r", brain.name, error)
                result = error
            with self._wake:
                if brain.pending_rounds > 0:
                    brain.pending_rounds -= 1
                if brain.pending_rounds > 0:
                    self._due.append(brain)
            if isinstance(result, RoundResult):
                self.rounds += 1
            if result is not None:
                self._on_round(brain, result)
