"""The trainer: a child process that runs every brain's training rounds.

Why a process (benchmarks/worker_choice.py, figures in the README): a round of small PyTorch
kernels holds the GIL most of the time, so a training thread slows the event loop's answers
and is itself starved by them. In a process of its own, training gets its own core and the
loop answers at the floor. It runs at a lower CPU priority (``--trainer-niceness``), so on a
machine with few cores the answers win when both want the same core (benchmarks/load.py).

The engine talks to it over two pipes (``server/channel.py``), in batches of messages:
  to the trainer:   ("create", agent, generation, hp, obs_width, seed)
                    ("add", agent, generation, Transition)  ("configure", agent, generation, hp)
                    ("train", agent, generation)            ("drop", agent)   ("stop",)
  to the engine:    ("ready",)  ("round", agent, generation, RoundOutcome)
                    ("none", agent, generation)
                    ("failed", agent, generation, message, Snapshot or None)
Every "train" gets exactly one answer. ``generation`` counts a brain's rebuilds and resets:
work for an older generation is dropped on both sides.

Backlog: the engine counts each brain's rounds in flight and sends no more than
``max_pending_rounds``; past that a transition schedules nothing (counted as skipped). Brains
with rounds due take turns, one round each, so a busy agent cannot starve a quiet one.
"""

import asyncio
import collections
import contextlib
import gc
import logging
import multiprocessing as mp
import os
from collections.abc import Callable
from typing import Any

from server.channel import BlockingEnd, LoopEnd

log = logging.getLogger("neurostudio.trainer")

READY_TIMEOUT_S = 120.0  # importing torch in a fresh process on a busy machine


class Rounds:
    """The trainer's state: each brain's learner, the rounds due, whose turn it is.

    Kept apart from the process so that tests can drive it with a learner of their choice.
    """

    def __init__(self, make_learner: Callable[..., Any], parse_hp: Callable[[dict], Any]):
        self._make_learner = make_learner  # (hp, obs_width, seed) -> Learner
        self._parse_hp = parse_hp
        self.learners: dict[str, tuple[int, Any]] = {}  # agent -> (generation, learner)
        self._due: dict[str, collections.deque[int]] = {}  # per agent, each round's generation
        self._turns: collections.deque[str] = collections.deque()  # agents with rounds due
        self._owes_weights: set[str] = set()  # agents whose last round left its weights

    @property
    def pending(self) -> bool:
        return bool(self._turns)

    def handle(self, message: tuple) -> None:
        kind, *rest = message
        if kind == "create":
            agent, generation, hp, width, seed = rest
            self.learners[agent] = (generation, self._make_learner(self._parse_hp(hp), width, seed))
            self._owes_weights.discard(agent)
        elif kind == "drop":
            self.learners.pop(rest[0], None)
            self._owes_weights.discard(rest[0])
        else:
            agent, generation, *payload = rest
            current = self.learners.get(agent)
            if kind == "train":
                if not self._due.get(agent):
                    self._due[agent] = collections.deque()
                    self._turns.append(agent)
                self._due[agent].append(generation)
            elif current and current[0] == generation:
                if kind == "add":
                    current[1].add(payload[0])
                elif kind == "configure":
                    current[1].configure(self._parse_hp(payload[0]))

    def run_next(self, stopping: Callable[[], bool]) -> tuple:
        """Run the next due round (brains take turns); its answer for the engine."""
        agent = self._turns.popleft()
        due = self._due[agent]
        generation = due.popleft()
        if due:
            self._turns.append(agent)
        current = self.learners.get(agent)
        if current is None or current[0] != generation:
            return ("none", agent, generation)
        learner = current[1]
        # When this brain's next round is the very next to run, its weights supersede this
        # one's: only they need to travel.
        superseded = list(self._turns) == [agent] and due[0] == generation
        try:
            outcome = learner.train_round(stopping=stopping, weights=not superseded)
        except Exception as error:  # one brain's failure must not end training for the rest
            # Weights an earlier round left for this one still reach the brain.
            owed = learner.weights() if agent in self._owes_weights else None
            self._owes_weights.discard(agent)
            return ("failed", agent, generation, str(error), owed)
        if outcome and outcome.weights is None:
            self._owes_weights.add(agent)
        else:
            self._owes_weights.discard(agent)
        return ("round" if outcome else "none", agent, generation, outcome)


def trainer_main(
    inbox: Any, outbox: Any, stop: Any, device: str, threads: int, niceness: int
) -> None:
    """The child process: apply messages, and run one due round at a time."""
    import torch

    from protocol.hyperparameters import Hyperparameters
    from server.learner import Learner, warm_up

    with contextlib.suppress(OSError):  # not allowed here: train at the engine's priority
        os.nice(niceness)
    torch.set_num_threads(threads)
    torch_device = torch.device(device)
    warm_up(torch_device)
    gc.collect()
    gc.freeze()  # as in the engine (server/app.py): rounds without long collections
    channel = BlockingEnd(inbox.fileno(), outbox.fileno())
    channel.send([("ready",)])
    rounds = Rounds(
        lambda hp, width, seed: Learner(hp, width, torch_device, seed),
        Hyperparameters.model_validate,
    )
    while True:
        # Take everything that has arrived, so a round sees every stored transition; wait
        # for messages only when no round is due.
        try:
            messages = channel.receive(wait=not rounds.pending)
        except EOFError:  # the engine has gone
            return
        for message in messages:
            if message[0] == "stop":
                return
            rounds.handle(message)
        if rounds.pending:
            channel.send([rounds.run_next(stop.is_set)])
            if stop.is_set():
                return


class Trainer:
    """The engine's side of the training process. Call its methods on the event loop only.

    ``on_message`` gets each answer; ``send`` may be used before ``start`` (the process then
    finds those messages waiting).
    """

    def __init__(
        self, on_message: Callable[[tuple], None], device: str, threads: int, niceness: int
    ):
        self._on_message = on_message
        context = mp.get_context("spawn")  # a clean interpreter: no inherited threads or locks
        self._child_inbox, inbox = context.Pipe(duplex=False)
        outbox, self._child_outbox = context.Pipe(duplex=False)
        self._pipes = (inbox, outbox)
        self._end = LoopEnd(outbox.fileno(), inbox.fileno())
        self._stop = context.Event()
        self._process = context.Process(
            target=trainer_main,
            args=(self._child_inbox, self._child_outbox, self._stop, device, threads, niceness),
            name="neurostudio-trainer",
            daemon=True,
        )
        self._ready: asyncio.Future | None = None
        self._stopping = False  # not the mp.Event: its lock may die with the process
        self.alive = False

    async def start(self) -> None:
        """Start the process and wait until it has imported torch and warmed up."""
        loop = asyncio.get_running_loop()
        self._ready = loop.create_future()
        self._process.start()
        # The child has its copies now; closing ours lets EOF tell us when it ends.
        self._child_inbox.close()
        self._child_outbox.close()
        self._end.attach(loop, self._arrived, self._ended)
        try:
            await asyncio.wait_for(asyncio.shield(self._ready), READY_TIMEOUT_S)
        except TimeoutError:
            raise RuntimeError(
                f"the training process was not ready within {READY_TIMEOUT_S:.0f} s"
            ) from None
        self.alive = True

    def send(self, messages: list[tuple]) -> None:
        self._end.send(messages)

    def _arrived(self, messages: list[tuple]) -> None:
        for message in messages:
            if message == ("ready",):
                if self._ready and not self._ready.done():
                    self._ready.set_result(None)
                continue
            try:
                self._on_message(message)
            except Exception:  # the rest of the batch still counts: each answers a round
                log.exception("could not apply the trainer's answer %r", message[:3])

    def _ended(self) -> None:
        if self._ready and not self._ready.done():
            self._ready.set_exception(RuntimeError("the training process ended while starting"))
        elif self.alive and not self._stopping:
            log.error(
                "the training process ended unexpectedly (exit code %s): brains keep answering "
                "with their last weights but no longer train; restart the engine",
                self._process.exitcode,
            )
        self.alive = False

    async def stop(self, timeout: float) -> bool:
        """End the process (it finishes at most one gradient step). True if it ended in time."""
        self._stopping = True
        self._stop.set()
        self.send([("stop",)])
        await asyncio.to_thread(self._process.join, timeout)
        ended = not self._process.is_alive()
        if not ended:
            self._process.kill()
            await asyncio.to_thread(self._process.join, 1)
        self._end.close()
        for pipe in self._pipes:
            pipe.close()
        self.alive = False
        return ended
