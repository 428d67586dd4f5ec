"""The trainer: a child process that runs every brain's training rounds.

Why a process (benchmarks/worker_choice.py, figures in the README): a round of small PyTorch
kernels holds the GIL most of the time, so a training thread slows the event loop's answers
and is itself starved by them. In a process of its own, training gets its own core and the
loop answers at the floor.

The engine talks to it through two multiprocessing queues, whose feeder threads do the
pickling, so the event loop never blocks on a pipe:
  to the trainer:   ("create", agent, generation, hp, obs_width, seed)
                    ("add", agent, generation, Transition)  ("configure", agent, generation, hp)
                    ("train", agent, generation)            ("drop", agent)   ("stop",)
  to the engine:    ("ready",)  ("round", agent, generation, RoundOutcome)
                    ("none", agent, generation)  ("failed", agent, generation, message)
Every "train" gets exactly one answer. ``generation`` counts a brain's rebuilds and resets:
work for an older generation is dropped on both sides.

Backlog: the engine counts each brain's rounds in flight and sends no more than
``max_pending_rounds``; past that a transition schedules nothing (counted as skipped). Brains
with rounds due take turns, one round each, so a busy agent cannot starve a quiet one.
"""

import asyncio
import collections
import logging
import multiprocessing as mp
import queue
import threading
from collections.abc import Callable
from typing import Any

log = logging.getLogger("neurostudio.trainer")

READY_TIMEOUT_S = 120.0  # importing torch in a fresh process on a busy machine


def trainer_main(inbox: mp.Queue, outbox: mp.Queue, stop: Any, device: str, threads: int) -> None:
    """The child process: apply messages, and run one due round at a time."""
    import torch

    from protocol.hyperparameters import Hyperparameters
    from server.learner import Learner, warm_up

    torch.set_num_threads(threads)
    torch_device = torch.device(device)
    warm_up(torch_device)
    outbox.put(("ready",))
    learners: dict[str, tuple[int, Learner]] = {}
    due: dict[str, collections.deque[int]] = {}  # per agent, the generation of each round
    turns: collections.deque[str] = collections.deque()  # agents with rounds due, in turn

    def handle(message: tuple) -> bool:
        kind, *rest = message
        if kind == "stop":
            return False
        if kind == "create":
            agent, generation, hp, width, seed = rest
            hp = Hyperparameters.model_validate(hp)
            learners[agent] = (generation, Learner(hp, width, torch_device, seed))
        elif kind == "drop":
            learners.pop(rest[0], None)
        else:
            agent, generation, *payload = rest
            current = learners.get(agent)
            if kind == "train":
                if not due.get(agent):
                    due[agent] = collections.deque()
                    turns.append(agent)
                due[agent].append(generation)
            elif current and current[0] == generation:
                if kind == "add":
                    current[1].add(payload[0])
                elif kind == "configure":
                    current[1].configure(Hyperparameters.model_validate(payload[0]))
        return True

    while True:
        # Drain everything that has arrived, so a round sees every stored transition; wait
        # for messages only when no round is due.
        try:
            message = inbox.get_nowait() if turns else inbox.get()
        except queue.Empty:
            message = None
        if message is not None:
            if not handle(message):
                return
            continue
        agent = turns.popleft()
        generation = due[agent].popleft()
        if due[agent]:
            turns.append(agent)
        current = learners.get(agent)
        if current is None or current[0] != generation:
            outbox.put(("none", agent, generation))
            continue
        try:
            outcome = current[1].train_round(stopping=stop.is_set)
        except Exception as error:  # one brain's failure must not end training for the rest
            outbox.put(("failed", agent, generation, str(error)))
            continue
        outbox.put(("round" if outcome else "none", agent, generation, outcome))
        if stop.is_set():
            return


class Trainer:
    """The engine's side of the training process. Call its methods on the event loop only."""

    def __init__(
        self,
        on_message: Callable[[tuple], None],
        device: str,
        threads: int,
    ):
        self._on_message = on_message
        self._device = device
        self._threads = threads
        context = mp.get_context("spawn")  # a clean interpreter: no inherited threads or locks
        self._inbox: mp.Queue = context.Queue()
        self._outbox: mp.Queue = context.Queue()
        self._stop = context.Event()
        self._process = context.Process(
            target=trainer_main,
            args=(self._inbox, self._outbox, self._stop, device, threads),
            name="neurostudio-trainer",
            daemon=True,
        )
        self._reader: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    async def start(self) -> None:
        """Start the process and wait until it has imported torch and warmed up."""
        self._loop = asyncio.get_running_loop()
        self._process.start()
        first = await asyncio.to_thread(self._outbox.get, True, READY_TIMEOUT_S)
        if first != ("ready",):
            raise RuntimeError(f"the training process did not start: {first!r}")
        self._reader = threading.Thread(target=self._read, name="trainer-reader", daemon=True)
        self._reader.start()

    def send(self, *message: Any) -> None:
        self._inbox.put(message)

    def _read(self) -> None:
        while True:
            try:
                message = self._outbox.get()
            except (EOFError, OSError):
                return
            if message is None:
                return
            loop = self._loop
            if loop is None or loop.is_closed():
                return
            try:
                loop.call_soon_threadsafe(self._on_message, message)
            except RuntimeError:  # the loop closed meanwhile
                return

    def stop(self, timeout: float) -> bool:
        """End the process (it finishes at most one gradient step). True if it ended in time."""
        self._stop.set()
        self._inbox.put(("stop",))
        self._process.join(timeout)
        ended = not self._process.is_alive()
        if not ended:
            self._process.kill()
            self._process.join(1)
        self._outbox.put(None)  # ends the reader thread
        if self._reader:
            self._reader.join(1)
        for channel in (self._inbox, self._outbox):
            channel.close()
            channel.cancel_join_thread()
        return ended
