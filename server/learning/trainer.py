"""A training process: it holds brains' learners and runs their work, fairly.

Why a process (benchmarks/worker_choice.py, figures in docs/DESIGN.md): a round of small PyTorch
kernels holds the GIL most of the time, so a training thread slows the event loop's answers
and is itself starved by them. In a process of its own, training gets its own core and the
loop answers at the floor. It runs at a lower CPU priority (``--trainer-niceness``), so on a
machine with few cores the answers win when both want the same core (benchmarks/load.py).

It talks to the engine in the typed messages of ``server/common/messages.py``, over the pipes of
``server/common/channel.py``. Each brain's messages wait in its own queue, in order; whose queue is
worked next is the fair queue's choice (``server/learning/scheduler.py``): the brain that has used
the least of this process's time, so that a brain with heavy rounds cannot take the trainer
from a light one. A unit of work is a brain's queued messages up to and including one Create
or the start of one round, and then the round's epochs for up to TIME_SLICE_S; a round with
epochs left goes on in the brain's next unit, its queue waiting behind it. Its time is
charged to the brain. A newer Create empties a brain's queue first (of all but its Saves,
below): a brain rebuilt again and again costs one build, not one per call.

A round due joins the rounds due of other waiting brains of its shape (the same network,
Epochs and BatchSize: ``server/learning/dqn/batched.py``), picked in the fair queue's order, and
they run as one batched step, each brain's result as if it had trained alone; each is charged its
share of the step's time, so fairness keeps its meaning. Small networks' rounds cost PyTorch's
per-operation overhead more than arithmetic, which a batched step pays once for all; heavy
rounds (more than half of GROUP_SLICE_S) are arithmetic, and train alone.

Every Save it accepts is answered once, Saved or SaveFailed, since the engine marks the brain
as saving until it hears (``store.py``): a Save asked before a newer Create (the
dashboard's Save, then Reset) is written by the learner it was asked of, before the new one is
built (``retired``); one asked before a Drop or a Load, or of a learner that failed, fails
and says why.

Whatever goes wrong with one brain's message fails that brain or that round, and is
answered (BrainFailed, RoundFailed); the process goes on for the others.
"""

import collections
import contextlib
import gc
import logging
import os
import signal
import time
from collections.abc import Callable, Hashable
from pathlib import Path
from typing import Any, NamedTuple

from server.common.channel import BlockingEnd
from server.common.messages import (
    Add,
    BrainFailed,
    Configure,
    Create,
    Created,
    Drop,
    Frame,
    Load,
    Ready,
    RoundFailed,
    Save,
    Saved,
    SaveFailed,
    Stop,
    ToEngine,
    ToLearner,
    Train,
    Trained,
    Untrained,
)
from server.learning.scheduler import FairQueue
from server.storage import checkpoints, statedir

log = logging.getLogger("neurostudio.trainer")

# How long a unit of work may run before the trainer looks at the other brains again, if the
# brain's round has epochs left: a round of heavy epochs is shared out between them.
TIME_SLICE_S = 0.02
# How often at most a brain's weights go to the engine while it has more rounds queued (its
# last round's always go): each costs the trainer about a tenth of a small round, and the
# serving process its unpickling. An answer's weights are then at most this much, or the
# brain's next round, older than its newest round (docs/PERFORMANCE.md).
WEIGHTS_EVERY_S = 0.005
# Brains of one shape whose rounds are due train as one batched step
# (server/learning/dqn/batched.py): at most this many, and as many as their last round says fit in
# this long, so that a batched round holds the trainer from other brains little longer than a heavy
# round's slice. A shape's first round runs alone, to be measured; a shape whose round takes more
# than half of this always runs alone (batching gains nothing on rounds of arithmetic, and a batched
# round is not cut into slices).
MOST_GROUPED = 64
GROUP_SLICE_S = 0.05
# A stop's SIGTERM can overtake the Saves and the Stop the engine wrote just before it (they
# may still wait in its end of the pipe): after a SIGTERM the process reads on until Stop
# comes, for this long at most (a SIGTERM sent by someone else brings no Stop).
STOP_AFTER_SIGTERM_S = 2.0


class Slot:
    """One brain in the trainer: its newest generation, its learner, its work in order."""

    __slots__ = (
        "generation",
        "learner",
        "queue",
        "round",
        "failed",
        "owes_weights",
        "weights_sent_at",
    )

    def __init__(self, generation: int):
        self.generation = generation
        self.learner: Any = None  # built when its Create is worked
        self.queue: collections.deque[ToLearner] = collections.deque()
        self.round: Any = None  # a round in progress: its queue waits behind it
        self.failed = False  # BrainFailed was answered: this generation's messages are dropped
        self.owes_weights = False  # its last round left its weights for the next to bring
        self.weights_sent_at = float("-inf")  # on the trainer's clock


class Together(NamedTuple):
    """How a trainer batches brains' rounds (``server/learning/dqn/batched.py``)."""

    key: Callable[[Any], Hashable | None]  # learners whose rounds can be one step share it
    train: Callable[[list, int], list]  # (learners, batches): each one's outcome, in order


class Trainer:
    """The process's brains and their fair queue. Kept apart from the process, so tests can
    drive it with a learner of their choice. ``make_learner(create)`` builds a learner."""

    def __init__(
        self,
        make_learner: Callable[[Create], Any],
        parse_hp: Callable[[dict], Any],
        clock: Callable[[], float] = time.perf_counter,
        together: "Together | None" = None,
    ):
        self._make_learner = make_learner
        self._parse_hp = parse_hp
        self._clock = clock
        self._together = together
        # Per group key: the seconds a member's round took in its last batched round.
        self._member_seconds: dict[Hashable, float] = {}
        self.slots: dict[str, Slot] = {}
        # Learners a newer Create replaced while checkpoints were still asked of them, oldest
        # first: their work up to their last Save, done before anything of the brain's newer
        # learner, so each checkpoint is of the learner it was asked of, in the order asked.
        self.retired: dict[str, collections.deque[Slot]] = {}
        self.queue = FairQueue()
        self.closing = False

    @property
    def has_work(self) -> bool:
        return bool(self.queue)

    def accept(self, message: ToLearner) -> list[ToEngine]:
        """File a message in its brain's queue (a Drop acts at once). Answers the Saves that
        no learner will write: one for a learner that is gone, and those a Drop or a Load
        overtakes."""
        answers: list[ToEngine] = []
        match message:
            case Create(agent=agent, generation=generation):
                self._retire(agent)
                slot = self.slots[agent] = Slot(generation)
            case Load(agent=agent, generation=generation):
                # Not written first, as for a Create: a newer checkpoint would rotate away the
                # one this Load is to read.
                answers = self._forget(agent, REPLACED_BY_LOAD)
                slot = self.slots[agent] = Slot(generation)
            case Drop(agent=agent):
                self.queue.forget(agent)
                return self._forget(agent, DROPPED)
            case (
                Add(agent=agent, generation=generation)
                | Frame(agent=agent, generation=generation)
                | Configure(agent=agent, generation=generation)
                | Train(agent=agent, generation=generation)
                | Save(agent=agent, generation=generation)
            ):
                slot = self.slots.get(agent)
                if slot is None or slot.generation != generation or slot.failed:
                    # For a learner that is gone or failed, which the engine knows (or will).
                    if isinstance(message, Save):
                        return [SaveFailed(agent, generation, message.request, GONE)]
                    return []
                if self.closing and isinstance(message, Train):
                    return []
            case _:
                raise TypeError(f"not a message for a learner: {message!r}")
        slot.queue.append(message)
        self.queue.ready(agent)
        return answers

    def _retire(self, agent: str) -> None:
        """A newer Create replaces the brain's learner: its Saves are still to be written,
        the rest of its work (rounds, transitions after its last Save) is not."""
        old = self.slots.pop(agent, None)
        if old is None or old.failed:
            return
        _keep_until_last_save(old)
        if old.queue:
            self.retired.setdefault(agent, collections.deque()).append(old)

    def _forget(self, agent: str, why: str) -> list[ToEngine]:
        """The brain's learners go now, the retired ones too: their Saves fail, saying ``why``."""
        gone = [*self.retired.pop(agent, ()), *filter(None, [self.slots.pop(agent, None)])]
        return [failed for slot in gone for failed in _unwritten(agent, slot, why)]

    def _has_work(self, agent: str) -> bool:
        slots = [*self.retired.get(agent, ()), self.slots.get(agent)]
        return any(s is not None and (s.queue or s.round is not None) for s in slots)

    def close(self) -> None:
        """The process is to end: rounds are given up (in progress and queued), and what is
        left is every brain's work up to its last Save, so those checkpoints are written."""
        self.closing = True
        for agent in self.slots:
            self.give_up(agent)

    def give_up(self, agent: str) -> None:
        """The brain's rounds are given up (in progress and queued) and what is left is its
        work up to its last Save: no engine waits for the rest. (Its retired learners hold
        no more than that already.)"""
        _keep_until_last_save(self.slots[agent])
        if not self._has_work(agent):
            self.queue.forget(agent)

    def work(self, stopping: Callable[[], bool] = lambda: False) -> list[ToEngine]:
        """One unit of the next brain's work; what the engine should hear of it."""
        agent = self.queue.pop()
        retired = self.retired.get(agent)
        slot = retired[0] if retired else self.slots[agent]
        started = self._clock()
        self._grouped: list[str] = []  # brains whose rounds ran beside this one's, batched
        self._also: list[ToEngine] = []  # answers for brains that failed as they were looked at
        answers = self._run(agent, slot, stopping) + self._also
        worked = [agent, *self._grouped]
        for brain in worked:  # a batched round's time is shared by its members
            self.queue.charge(brain, (self._clock() - started) / len(worked))
        if retired and not slot.queue:  # its checkpoints are written: the old learner goes
            retired.popleft()
            if not retired:
                del self.retired[agent]
        for brain in worked:
            if self._has_work(brain):
                self.queue.ready(brain)
        return answers

    def _run(self, agent: str, slot: Slot, stopping: Callable[[], bool]) -> list[ToEngine]:
        try:
            if slot.round is not None:
                return self._continue(agent, slot, stopping)
            while slot.queue:
                match slot.queue.popleft():
                    case Create() | Load() as build:
                        slot.learner = self._make_learner(build)
                        slot.weights_sent_at = self._clock()
                        return [Created(agent, slot.generation, slot.learner.weights())]
                    case Save() as save:
                        return [self._save(agent, slot, save)]
                    case Add() | Frame() | Configure() as taken:
                        self._take(slot, taken)
                    case Train(batches=batches):
                        if self._together is not None and slot is self.slots.get(agent):
                            grouped = self._train_together(agent, slot, batches)
                            if grouped is not None:
                                return grouped
                        slot.round = slot.learner.start_round(batches)
                        if slot.round is None:  # fewer transitions than a batch
                            return self._round_answer(agent, slot, None)
                        return self._continue(agent, slot, stopping)
        except Exception as error:  # one brain's failure must not end the process
            return self._failed(agent, slot, error)
        return []

    def _failed(self, agent: str, slot: Slot, error: Exception) -> list[ToEngine]:
        """The brain's learner failed: it is gone, and the engine hears why."""
        problem = describe(error)
        log.warning("brain '%s' failed in the trainer: %s", agent, problem)
        unwritten = _unwritten(agent, slot, f"its learner failed: {problem}")
        slot.failed, slot.learner, slot.round = True, None, None
        slot.queue.clear()
        damaged = isinstance(error, checkpoints.CheckpointError) and error.damaged
        return [BrainFailed(agent, slot.generation, problem, damaged), *unwritten]

    # -- rounds of several brains as one batched step ---------------------------------------

    def _train_together(self, agent: str, slot: Slot, batches: int) -> list[ToEngine] | None:
        """The brain's round, and the rounds due of other waiting brains of its shape, as one
        batched step (``server/learning/dqn/batched.py``); None if it runs alone: no other brain can
        join it, its shape has not been measured yet, or its rounds are too heavy. The members are
        the brains that have used the least of the trainer's time, as the fair queue would
        have picked them next, and as many as fit in GROUP_SLICE_S by the shape's last round."""
        key = self._key(slot)
        seconds = self._member_seconds.get(key)
        if key is None or seconds is None:
            return None
        most = min(MOST_GROUPED, int(GROUP_SLICE_S / max(seconds, 1e-6)))
        if most < 2:
            return None
        members, answers = [(agent, slot)], []
        for other in self.queue.waiting():
            if len(members) >= most:
                break
            joined = self._joins(other, key, batches)
            if joined is not None:
                members.append((other, joined))
        if len(members) == 1:
            return None
        started = self._clock()
        try:
            outcomes = self._together.train([s.learner for _, s in members], batches)
        except Exception as error:  # not one brain's: every member's round fails, they go on
            log.exception("a batched round of %d brains failed", len(members))
            outcomes = [error] * len(members)
        self._member_seconds[key] = (self._clock() - started) / len(members)
        for (other, member), outcome in zip(members, outcomes, strict=True):
            if other != agent:
                self._grouped.append(other)
            try:
                answers += self._round_answer(other, member, outcome)
            except Exception as error:  # that brain's alone: the others are answered
                answers += self._failed(other, member, error)
        return answers

    def _key(self, slot: Slot) -> Hashable | None:
        return self._together.key(slot.learner)

    def _joins(self, agent: str, key: Hashable, batches: int) -> Slot | None:
        """The slot of waiting brain ``agent`` if its next work is a round that can join a
        batched round of ``key`` and ``batches``; its transitions and tuning queued before
        the round are taken first, as its own unit of work would. A brain that fails meanwhile
        is answered with this unit's answers, and leaves the queue."""
        slot = self.slots.get(agent)
        if agent in self.retired or slot is None or slot.failed or slot.round is not None:
            return None
        if slot.learner is None:
            return None
        try:
            while slot.queue and isinstance(slot.queue[0], Add | Frame | Configure):
                self._take(slot, slot.queue.popleft())
            if not slot.queue:
                return None
            head = slot.queue[0]
            if not isinstance(head, Train) or head.batches != batches:
                return None
            if self._key(slot) != key:
                return None
        except Exception as error:
            self._also += self._failed(agent, slot, error)
            self.queue.take(agent)
            return None
        slot.queue.popleft()
        self.queue.take(agent)
        return slot

    def _take(self, slot: Slot, message: Add | Frame | Configure) -> None:
        """A transition, a frame or new tuning into the brain's learner."""
        match message:
            case Add(transition=transition):
                slot.learner.add(transition)
            case Frame() as frame:
                slot.learner.add_frame(frame)
            case Configure(hyperparameters=hp):
                slot.learner.configure(self._parse_hp(hp))

    def _round_answer(self, agent: str, slot: Slot, outcome: Any) -> list[ToEngine]:
        """What the engine hears of a round of the brain that ran in a batched step."""
        learner = slot.learner
        if isinstance(outcome, Exception):  # a diverged round: the learner's weights are finite
            slot.owes_weights, slot.weights_sent_at = False, self._clock()
            return [RoundFailed(agent, slot.generation, describe(outcome), learner.weights())]
        if outcome is None:  # fewer transitions than a batch
            owed = learner.weights() if slot.owes_weights else None
            slot.owes_weights, slot.weights_sent_at = False, self._clock()
            return [Untrained(agent, slot.generation, owed)]
        return [self._trained(agent, slot, outcome)]

    def _continue(self, agent: str, slot: Slot, stopping: Callable[[], bool]) -> list[ToEngine]:
        """Epochs of the brain's round for up to TIME_SLICE_S (one at least): a round of
        heavy epochs lets other brains' work in between them."""
        learner, round_ = slot.learner, slot.round
        until = self._clock() + TIME_SLICE_S
        try:
            while not round_.finished and not stopping():
                learner.step_round(round_)
                if self._clock() >= until:
                    break
            if not round_.finished:
                return []  # more in its next unit of work (or the process is stopping)
            slot.round = None
            outcome = learner.finish_round(round_)
        except Exception as error:  # a diverged round: the learner's weights are finite
            slot.round = None
            return self._round_answer(agent, slot, error)
        if self._together is not None and (key := self._key(slot)) is not None:
            self._member_seconds.setdefault(key, outcome.seconds)  # a shape's first: alone
        return [self._trained(agent, slot, outcome)]

    def _trained(self, agent: str, slot: Slot, outcome: Any) -> Trained:
        # While the brain has another round queued and its weights went lately, the next
        # round's supersede these: only they need to travel. Whatever answers this brain next
        # brings them, so they cannot be lost.
        now = self._clock()
        slot.owes_weights = any(isinstance(m, Train) for m in slot.queue) and (
            now - slot.weights_sent_at < WEIGHTS_EVERY_S
        )
        if not slot.owes_weights:
            slot.weights_sent_at = now
        return Trained(
            agent,
            slot.generation,
            outcome.loss,
            outcome.epochs,
            outcome.buffer_fill,
            outcome.seconds,
            None if slot.owes_weights else slot.learner.weights(),
        )

    def _save(self, agent: str, slot: Slot, save: Save) -> ToEngine:
        """A checkpoint of the brain; a failure to write one fails the save, not the brain."""
        started = self._clock()
        try:
            answer, learner, buffer, facts = slot.learner.checkpoint(save.buffer)
            meta = {**save.meta, "learner": facts}
            path, size = checkpoints.write(Path(save.folder), meta, answer, learner, buffer)
        except Exception as error:  # a full disk, a folder not writable
            log.warning("brain '%s' could not be saved: %s", agent, describe(error))
            return SaveFailed(agent, slot.generation, save.request, describe(error))
        seconds = self._clock() - started
        fill = facts["buffer_fill"]
        return Saved(agent, slot.generation, save.request, str(path), size, seconds, fill)


# Why a Save was not written (its SaveFailed's problem).
GONE = "its learner was replaced, deleted or failed before this save was asked of it"
DROPPED = (
    "the brain was deleted, left memory or was replaced by its checkpoint before this "
    "checkpoint was written"
)
REPLACED_BY_LOAD = (
    "its learner was replaced by one read from a checkpoint before this checkpoint was written"
)


def _keep_until_last_save(slot: Slot) -> None:
    """The slot's rounds are given up, in progress and queued, and its work after its last
    Save is dropped."""
    slot.round = None
    kept = [m for m in slot.queue if not isinstance(m, Train)]
    last_save = max((i for i, m in enumerate(kept) if isinstance(m, Save)), default=-1)
    slot.queue = collections.deque(kept[: last_save + 1])


def _unwritten(agent: str, slot: Slot, why: str) -> list[SaveFailed]:
    """A SaveFailed for each Save in the slot's queue: they will not be written."""
    saves = [m for m in slot.queue if isinstance(m, Save)]
    return [SaveFailed(agent, slot.generation, save.request, why) for save in saves]


def describe(error: BaseException) -> str:
    text = str(error) or type(error).__name__
    return text if isinstance(error, ArithmeticError) else f"{type(error).__name__}: {text}"


class _StopFlag:
    """Set by SIGTERM: the engine asks this process to end after the step in hand. A plain
    flag, not a multiprocessing.Event, whose lock a killed process could leave held."""

    def __init__(self):
        self.set_ = False

    def set(self, *_: object) -> None:
        self.set_ = True

    def __call__(self) -> bool:
        return self.set_


def warmed_up(device: str, threads: int) -> Any:
    """PyTorch imported, set up and warmed up for training on ``device``; its torch.device."""
    import torch

    from server.learning.dqn.learner import warm_up

    torch.set_num_threads(threads)
    torch_device = torch.device(device)
    warm_up(torch_device)
    return torch_device


def new_trainer(torch_device: Any) -> Trainer:
    """A Trainer whose learners train on ``torch_device`` (a warmed-up one)."""
    from protocol.hyperparameters import Hyperparameters
    from server.learning.algorithms import learner_class
    from server.learning.dqn import batched

    def make_learner(build: Create | Load) -> Any:
        hp = Hyperparameters.model_validate(build.hyperparameters)
        learner = learner_class(hp.algorithm)
        if isinstance(build, Create):
            return learner(
                hp, build.obs_width, torch_device, build.seed, build.weights, build.frame_shape
            )
        checkpoint = Path(build.checkpoint)
        meta = checkpoints.read_meta(checkpoint)
        return learner.from_checkpoint(
            hp,
            build.obs_width,
            torch_device,
            build.seed,
            checkpoints.read_tensors(checkpoint, meta, checkpoints.LEARNER),
            checkpoints.read_buffer(checkpoint, meta),
            meta["learner"],
            build.frame_shape,
        )

    together = Together(batched.group_key, batched.train_together)
    return Trainer(make_learner, Hyperparameters.model_validate, together=together)


def trainer_main(
    inbox: Any,
    outbox: Any,
    device: str,
    threads: int,
    niceness: int,
    state_dir: str | None = None,
    engine_pid: int | None = None,
) -> None:
    """The child process: take messages, and work one unit at a time. With ``state_dir``, the
    ``--state-dir`` of its engine (``engine_pid``, by default its parent), it holds that
    folder for its life, beside its engine."""
    # Ctrl-C in a terminal signals the whole process group: the engine decides when this
    # process stops (it sends Stop, then SIGTERM for a round in progress).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    stopping = _StopFlag()
    signal.signal(signal.SIGTERM, stopping.set)
    hold = None
    if state_dir is not None:
        # First, before torch's import (seconds): a new engine on the folder waits for this
        # process's last checkpoint write if its engine is killed (server/storage/statedir.py). One
        # killed before this line is caught by the hold's check of who holds the folder.
        hold = statedir.hold_for_trainer(Path(state_dir), engine_pid or os.getppid())
        if hold is None:
            log.warning(
                "training process %d: its engine (pid %s) has gone and another engine uses "
                "--state-dir %s: it ends without writing what that engine had sent it",
                os.getpid(),
                engine_pid,
                state_dir,
            )
            return
    try:
        _serve(inbox, outbox, device, threads, niceness, stopping)
    finally:
        if hold is not None:
            hold.release()  # its last write is done: a new engine on the folder may go on


def _serve(
    inbox: Any, outbox: Any, device: str, threads: int, niceness: int, stopping: "_StopFlag"
) -> None:
    with contextlib.suppress(OSError):  # not allowed here: train at the engine's priority
        os.nice(niceness)
    torch_device = warmed_up(device, threads)
    gc.collect()
    gc.freeze()  # as in the engine (server/serving/app.py): rounds without long collections

    channel = BlockingEnd(inbox.fileno(), outbox.fileno())
    trainer = new_trainer(torch_device)
    stop_asked = False
    give_up_at = None  # after a SIGTERM: when to end without a Stop
    try:
        channel.send([Ready()])
        while True:
            # Take everything that has arrived, so a round sees every stored transition;
            # wait for messages only when there is no work.
            answers = []
            if trainer.has_work:
                timeout = 0.0
            elif give_up_at is not None:
                timeout = max(0.0, give_up_at - time.monotonic())
            else:
                timeout = None
            for message in channel.receive(timeout):
                if isinstance(message, Stop):
                    stop_asked = True
                    trainer.close()
                else:
                    answers += trainer.accept(message)
            if stopping() and give_up_at is None:  # rounds are given up at once
                give_up_at = time.monotonic() + STOP_AFTER_SIGTERM_S
                trainer.close()
            if trainer.has_work:
                answers += trainer.work(stopping)
            if answers:
                channel.send(answers)
            given_up = give_up_at is not None and time.monotonic() >= give_up_at
            if trainer.closing and not trainer.has_work and (stop_asked or given_up):
                return
    except (EOFError, BrokenPipeError):  # the engine has gone
        return
