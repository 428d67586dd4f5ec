"""A brain's life, as one state machine: which phase each name is in, what every event does
in each phase (``TABLE``), and the transitions that move a brain into memory, out of it, to
disk and back.

The registry (``server/brains/registry.py``) keeps the map of names to brains and resolves a call's
content; everything that decides whether a brain is in memory, what is on disk, and what a
training process's answers change, is here, so no flag is checked in one module and trusted
in another.

A phase is read each time an event arrives (``phase``): the transitions that await (a resume
reading its checkpoint, an eviction waiting for its save) hold their name as *busy* for as
long, and every event that finds a name busy either goes on beside the transition or waits
for it to end and then looks again, as ``TABLE`` says. Each await inside a transition is
followed by a check of what it resumes into (the same brain, still in memory, still idle),
and every request to a training process gets exactly one answer (``server/learning/trainer.py``), so
nothing here can wait for ever. docs/BRAINS.md shows ``TABLE`` as ``table_markdown`` writes it.
"""

import asyncio
import enum
import itertools
import logging
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from protocol.hyperparameters import (
    Algorithm,
    Hyperparameters,
    OverLimits,
    stored_hyperparameters,
)
from protocol.inbound import Checkpoint
from protocol.limits import Limits
from protocol.outbound import Log
from protocol.wire import ProtocolError, WireModel
from server.brains import budget
from server.brains.brain import Brain, Note
from server.common.encoding import uses_convolutions
from server.common.frames import frame_text
from server.common.messages import (
    BrainFailed,
    Created,
    Drop,
    RoundFailed,
    Saved,
    SaveFailed,
    ToEngine,
    ToLearner,
    Totals,
    Trained,
    Untrained,
)
from server.storage import checkpoints, wal
from server.storage.store import BrainStore, PendingSave, Resumable, StateFull

log = logging.getLogger("neurostudio.lifecycle")

SAVE_TIMEOUT_S = 120.0  # a checkpoint of the largest buffer on a slow disk
EVICTION_SAVES = 3  # saves of a brain to evict that each found it changed: then it stays
STOPPING = (
    "the engine is stopping: nothing of this call was stored (every brain is being saved "
    "as it was when the stop began); send it again once the engine is back"
)


class Phase(enum.Enum):
    ABSENT = "absent"  # neither in memory nor on disk
    ON_DISK = "on disk"  # a checkpoint, not in memory
    RESUMING = "resuming"  # its checkpoint being read into memory (busy)
    RESIDENT = "resident"  # in memory, its learner built or being built
    SAVING = "saving"  # resident, a checkpoint of it being written
    EVICTING = "evicting"  # resident, being saved to leave memory (busy)
    FAILED = "failed"  # resident, its learner failed: it answers from its last weights


class Event(enum.Enum):
    CALL = "CallLearningEngine"
    READ = "Predict, GetStatus"
    SAVE = "SaveBrain"
    LOAD = "LoadBrain"
    RESET = "ResetBrain"
    DELETE = "DeleteBrain"
    EVICT = "another brain needs room"
    AUTOSAVE = "autosave"
    STOP = "stop (the last save)"
    LOST = "training process lost"
    ANSWER = "training process answers"


class Act(enum.Enum):
    SERVE = "serve"  # the event's own work, on the brain in memory
    CREATE = "create"  # a new brain, under the budgets
    RESUME = "resume, then serve"  # from its checkpoint, under the budgets
    DISK = "from disk"  # SaveBrain: its checkpoint is all there is; DeleteBrain: remove it
    WAIT = "wait, then again"  # until the busy transition (or the save) ends, then look again
    SETTLE = "its save settled"  # a Saved or SaveFailed answers its waiters; the rest is dropped
    UNKNOWN = "refuse: unknown"  # a clear error naming the agent
    SKIP = "nothing"


# Events that change a brain: refused, whatever the phase, once the stop has begun.
CHANGES = frozenset({Event.CALL, Event.SAVE, Event.LOAD, Event.RESET, Event.DELETE})
# Events applied as they come, from a training process or the engine's own timers: none
# waits for another transition to end (an eviction awaits only its own saves), so no phase
# makes them WAIT.
AT_ONCE = frozenset({Event.EVICT, Event.AUTOSAVE, Event.STOP, Event.LOST, Event.ANSWER})

S, W, U, N = Act.SERVE, Act.WAIT, Act.UNKNOWN, Act.SKIP
R, C, D, T = Act.RESUME, Act.CREATE, Act.DISK, Act.SETTLE
# fmt: off
_ROWS = {  # CALL READ SAVE LOAD RESET DELETE EVICT AUTOSAVE STOP LOST ANSWER
    Phase.ABSENT:   (C, U, U, U, U, U, N, N, N, N, T),
    Phase.ON_DISK:  (R, R, D, R, R, D, N, N, N, N, T),
    Phase.RESUMING: (W, W, W, W, W, W, N, N, N, N, T),
    Phase.RESIDENT: (S, S, S, S, S, S, S, S, S, S, S),
    Phase.SAVING:   (S, S, S, W, S, S, S, N, S, S, S),
    Phase.EVICTING: (S, S, S, W, S, S, N, N, S, S, S),
    Phase.FAILED:   (S, S, S, W, S, S, N, N, N, S, T),
}
# fmt: on
TABLE: dict[Phase, dict[Event, Act]] = {
    phase: dict(zip(Event, acts, strict=True)) for phase, acts in _ROWS.items()
}
del S, W, U, N, R, C, D, T
# Why each phase's row reads as it does: the notes under the table in docs/BRAINS.md.
NOTES = {
    Phase.ABSENT: "only a CallLearningEngine makes a brain; any other event names the agent "
    "as unknown (LoadBrain: it has no checkpoint); a training process's answer for it (a "
    "brain deleted since) settles its save: the waiters hear, and what it wrote goes",
    Phase.ON_DISK: "the first event for the name reads its newest checkpoint (LoadBrain: the "
    "one it asks for) and is then served; SaveBrain answers with that checkpoint; DeleteBrain "
    "removes it",
    Phase.RESUMING: "the events of clients wait for the resume to end and look again (a "
    "DeleteBrain or LoadBrain must not be undone by it); the resume admits the brain only "
    "within --max-brains and the memory budget, and a refusal keeps the checkpoint",
    Phase.RESIDENT: "served; an eviction may pick it while no connected client drives it",
    Phase.SAVING: "calls go on (the next checkpoint holds them); SaveBrain joins the write, "
    "or waits for it and asks for the next if the brain changed since; LoadBrain waits for "
    "the write, which could rotate away what it reads; the stop asks again, since the write "
    "lacks what came after it",
    Phase.EVICTING: "calls go on and keep it in memory (the eviction saves it again, up to "
    f"{EVICTION_SAVES} times, and leaves it if it is driven again); no second eviction picks it",
    Phase.FAILED: "it answers from its last weights and takes no transitions; ResetBrain or a "
    "change that rebuilds it tries again; it is neither evicted nor autosaved; LoadBrain waits "
    "for a checkpoint being written, if one is",
}


def table_markdown() -> str:
    """``TABLE`` as docs/BRAINS.md shows it (a test holds the two equal)."""
    lines = [
        "| phase | " + " | ".join(event.value for event in Event) + " |",
        "| --- " * (len(Event) + 1) + "|",
    ]
    for phase, row in TABLE.items():
        lines.append(f"| {phase.value} | " + " | ".join(row[e].value for e in Event) + " |")
    lines.append("")
    lines += [f"- **{phase.value}**: {note}." for phase, note in NOTES.items()]
    return "\n".join(lines) + "\n"


class Learners(Protocol):
    """What a brain's life needs of the learner service (``server/supervisor.Trainers``)."""

    def place(self, agent: str) -> int: ...
    def send(self, agent: str, messages: list[ToLearner]) -> None: ...
    def queued_bytes(self, agent: str) -> int: ...
    def running(self, index: int) -> bool: ...


@dataclass
class _Busy:
    """A transition that awaits, holding its name: the events that must not overlap it wait
    for ``done``."""

    phase: Phase
    brain: Brain | None  # the one an eviction holds; None for a resume
    done: asyncio.Future = field(default_factory=lambda: asyncio.get_running_loop().create_future())


class Lifecycle:
    """The life of every brain of one engine. ``brains`` is the registry's map (this object
    moves brains into and out of it); ``notify(agent, payload)`` tells the clients of ``agent``;
    ``driven(agent)``: whether a connected client drives it (then it is not evicted)."""

    def __init__(
        self,
        brains: dict[str, Brain],
        limits: Limits,
        learners: Learners,
        store: BrainStore,
        seed: int,
        notify: Callable[[str, WireModel], None],
        driven: Callable[[str], bool],
        journal: bool,
        journal_to_disk: bool = False,
    ):
        self.brains = brains
        self.limits = limits
        self.learners = learners
        self.store = store
        self.seed = seed
        self.notify = notify
        self.driven = driven
        # Brains keep what no checkpoint holds yet for a lost training process (Brain's
        # journal); not with --ray, where a restarted learner actor is shared by gateways
        # whose counts of a brain's transitions differ.
        self.journal = journal
        # Whether brains' journals are written to disk (server/storage/wal.py), at each autosave
        # tick.
        self.journal_to_disk = journal_to_disk
        self.costs: dict[str, budget.Cost] = {}  # of each brain in memory
        self.train_rounds = 0
        self._busy: dict[str, _Busy] = {}
        self._generations = itertools.count(1)
        # Set by the stop before its last checkpoints are asked for: a call whose awaits
        # (a resume, an eviction) outlasted the stop's wait for it changes nothing after.
        self.frozen = False

    # -- the machine ----------------------------------------------------------------------

    def phase(self, agent: str) -> Phase:
        busy = self._busy.get(agent)
        brain = self.brains.get(agent)
        # An eviction whose brain was deleted (or replaced) during its save has not woken
        # to see it yet: the name's phase is the map's, not that eviction's.
        if busy is not None and (busy.brain is None or busy.brain is brain):
            return busy.phase
        if brain is None:
            return Phase.ON_DISK if self.store.on_disk(agent) else Phase.ABSENT
        if brain.failed is not None:
            return Phase.FAILED
        return Phase.SAVING if self.store.in_flight(agent) else Phase.RESIDENT

    async def enter(self, agent: str, event: Event) -> Act:
        """What ``event`` does to ``agent`` now, once any transition it must not overlap has
        ended; ProtocolError if the stop has begun and ``event`` would change a brain."""
        while True:
            self.refuse_if_stopping(event)
            act = TABLE[self.phase(agent)][event]
            if act is not Act.WAIT:
                return act
            busy = self._busy.get(agent)
            if busy is not None and self.phase(agent) is busy.phase:
                await asyncio.shield(busy.done)
            elif (pending := self.store.in_flight(agent)) is not None:
                await asyncio.wait_for(asyncio.shield(pending.done), SAVE_TIMEOUT_S)
            else:  # nothing in progress to wait for (a failed brain with no write): go on
                return Act.SERVE

    def now(self, agent: str, event: Event) -> Act:
        """What an ``AT_ONCE`` event does to ``agent``: it never waits."""
        return TABLE[self.phase(agent)][event]

    def refuse_if_stopping(self, event: Event = Event.CALL) -> None:
        if self.frozen and event in CHANGES:
            raise ProtocolError.single("(engine)", STOPPING)

    def _hold(self, agent: str, phase: Phase, brain: Brain | None = None) -> _Busy:
        busy = self._busy[agent] = _Busy(phase, brain)
        return busy

    def _release(self, agent: str, busy: _Busy) -> None:
        if self._busy.get(agent) is busy:
            del self._busy[agent]
        busy.done.set_result(None)

    # -- into memory ----------------------------------------------------------------------

    async def resident(
        self, agent: str, event: Event = Event.READ
    ) -> tuple[Brain | None, list[Log]]:
        """The brain in memory, resumed from its newest checkpoint and its journal if it was
        only on disk: never a fresh one while a checkpoint exists. None, for a
        CallLearningEngine, if it is neither (the call creates it); for any other event,
        ProtocolError naming the agent. A checkpoint that is damaged is moved aside, and the
        logs say so."""
        if await self.enter(agent, event) is Act.RESUME:
            brain, logs = await self._resume_held(agent, self.store.resumable(agent))
        else:
            brain, logs = self.brains.get(agent), []
        if brain is None and event is not Event.CALL:
            self.get(agent)  # the error for an unknown agent
        return brain, logs

    async def for_call(self, agent: str) -> tuple[Brain | None, list[Log]]:
        """A CallLearningEngine's brain: in memory, or resumed if it is on disk; if it is
        absent, room made for it past --max-brains (an idle brain evicted) and its phase read
        again, since another call may have made or resumed it meanwhile. None: the call
        creates it (``create``, once its budgets are checked)."""
        brain, logs = await self.resident(agent, Event.CALL)
        if brain is None and len(self.brains) >= self.limits.max_brains:
            await self.evict_one()
            brain, resumed = await self.resident(agent, Event.CALL)
            logs += resumed
        return brain, logs

    async def _resume_held(self, agent: str, on_disk: Resumable | None):
        if on_disk is None:  # removed since the phase was read
            return None, []
        busy = self._hold(agent, Phase.RESUMING)
        try:
            journal, logs = await self._journal_of(agent, on_disk)
            if on_disk.checkpoint is None:  # it never got one: its journal is all of it
                if journal is None:
                    return None, logs
                return await self._resume_from_journal(agent, journal, logs)
            brain, more = await self._resume(agent, on_disk.checkpoint, journal)
            return brain, logs + more
        finally:
            self._release(agent, busy)

    async def _journal_of(self, agent: str, on_disk: Resumable) -> tuple[wal.Journal | None, list]:
        """The brain's journal (``server/storage/wal.py``), if it has one and brains keep one; one
        whose header does not read is moved aside, as a checkpoint is."""
        if not (on_disk.journal and self.journal):
            return None, []
        try:
            return await self.store.load_journal(agent), []
        except wal.JournalError as error:
            folder = self.store.journal_folder(agent)
            aside = self.store.move_aside(agent, folder)
            note = Note(
                "warning",
                f"brain '{agent}': its journal did not read ({error}); it was moved aside to "
                f"{aside}" + ("" if on_disk.checkpoint else ", and the brain starts afresh"),
            )
            return None, [log_note(agent, note)]

    async def _resume_from_journal(
        self, agent: str, journal: wal.Journal, logs: list[Log]
    ) -> tuple[Brain | None, list[Log]]:
        """A brain that never got a checkpoint (or whose journal is of a newer build than its
        checkpoint): fresh weights from its seed, as it had them, and its journal replayed."""
        header = journal.header
        try:
            hp = stored_hyperparameters(header["hyperparameters"], self.limits)
            frame_shape = header.get("frame_shape")
            brain = Brain(
                agent,
                hp,
                int(header["obs_width"]),
                int(header["seed"]),
                self._next_generation,
                frame_shape=tuple(int(side) for side in frame_shape) if frame_shape else None,
                journal=self.journal,
                build=journal.builds,
                most_instances=self.limits.max_instances,
                disk_journal=self.journal_to_disk,
            )
        except OverLimits as error:  # whole: above a limit lowered since, or a newer engine's
            raise ProtocolError.single("Agent", f"brain '{agent}': {error.message}") from None
        except (ProtocolError, KeyError, TypeError, ValueError) as error:
            problem = error.message if isinstance(error, ProtocolError) else str(error)
            aside = self.store.move_aside(agent, self.store.journal_folder(agent))
            note = Note(
                "warning",
                f"brain '{agent}': its journal does not describe a brain ({problem}); it was "
                f"moved aside to {aside}, and the brain starts afresh",
            )
            return None, [*logs, log_note(agent, note)]
        replayed = brain.replay(journal, 0)
        note = Note(
            "info",
            f"brain '{agent}' resumed from its journal (it had no checkpoint of this network "
            f"yet): Step {brain.step}, {replayed} transitions sent to its learner again, "
            "fresh weights from its seed",
        )
        return await self._admit(agent, brain, None, [*logs, log_note(agent, note)])

    async def _resume(
        self, agent: str, checkpoint: Path, journal: wal.Journal | None = None
    ) -> tuple[Brain | None, list[Log]]:
        try:
            try:
                stored = await self.store.read(checkpoint)
            except checkpoints.CheckpointGone:  # replaced by a newer one while read: that one
                checkpoint = self.store.newest(agent) or checkpoint
                stored = await self.store.read(checkpoint)
            hp = stored_hyperparameters(stored.meta["hyperparameters"], self.limits)
            width = int(stored.meta["obs_width"])
            frame_shape = stored.meta.get("frame_shape")  # None: an MLP brain (or older)
            brain = Brain(
                agent,
                hp,
                width,
                int(stored.meta["seed"]),
                self._next_generation,
                checkpoint,
                tuple(int(side) for side in frame_shape) if frame_shape else None,
                journal=self.journal,
                disk_journal=self.journal_to_disk,
                most_instances=self.limits.max_instances,
            )
            brain.resume(stored.meta)
        except OverLimits as error:  # whole: above a limit lowered since, or a newer engine's
            raise ProtocolError.single("Agent", f"brain '{agent}': {error.message}") from None
        except checkpoints.CheckpointError as error:
            if not error.damaged:  # whole, but not for this engine: refuse, and keep it
                raise ProtocolError.single("Agent", str(error)) from None
            return None, [self._aside(agent, checkpoint, str(error))]
        except (ProtocolError, KeyError, TypeError, ValueError) as error:
            problem = error.message if isinstance(error, ProtocolError) else str(error)
            return None, [
                self._aside(agent, checkpoint, f"it does not describe a brain ({problem})")
            ]
        # Rebuilt since its save: its journal is of a network newer than any its checkpoint
        # knew of. Not a journal of a build the checkpoint had seen and left (a LoadBrain
        # previous-build, then saved, before a tick rewrote the journal): that one is stale.
        if journal is not None and journal.builds > max(brain.builds, brain.builds_seen):
            return await self._resume_from_journal(agent, journal, [])
        replayed = ""
        if journal is not None and journal.builds == brain.builds:
            count = brain.replay(journal, brain.stored_since_build)
            replayed = f", and {count} transitions from its journal" if count else ""
        note = Note(
            "info",
            f"brain '{agent}' resumed from its checkpoint of {brain.saved_at} (Step "
            f"{brain.step}, ModelVersion {brain.model_version}): {checkpoint}{replayed}",
        )
        return await self._admit(agent, brain, stored.snapshot, [log_note(agent, note)])

    async def _admit(
        self, agent: str, brain: Brain, snapshot, logs: list[Log]
    ) -> tuple[Brain | None, list[Log]]:
        """A resumed brain into memory, under --max-brains and the budgets."""
        if len(self.brains) >= self.limits.max_brains:
            await self.evict_one()
        # Resumed into: no other transition can have put a brain under this name (every
        # event for it waits while it is RESUMING). The stop may have begun meanwhile: a
        # resume stores nothing new, so a Predict is still served; the events that change a
        # brain look at the stop again once it is back (CallLearningEngine, ResetBrain).
        # No await from the checks to the brain's place in memory: the budgets hold on every
        # path into it. A refusal keeps the checkpoint; a later call may find room.
        cost = self.check_new(
            agent,
            brain.hp,
            brain.obs_width,
            brain.frame_shape,
            "resume (its checkpoint is kept)",
            demos=brain.demonstrations > 0,
        )
        brain.snapshot = snapshot
        self.brains[agent] = brain
        self.costs[agent] = cost
        self.flush(brain)
        return brain, logs

    def _aside(self, agent: str, checkpoint: Path, problem: str) -> Log:
        aside = self.store.move_aside(agent, checkpoint)
        note = Note(
            "warning",
            f"brain '{agent}': its checkpoint did not read ({problem}); it was moved aside to "
            f"{aside}, and the brain starts afresh",
        )
        return log_note(agent, note)

    def create(
        self, name: str, hp: Hyperparameters, width: int, frame_shape: tuple | None, cost
    ) -> Brain:
        """A new brain in memory (its ``cost`` checked by ``check_new``, with no await since)."""
        # A per-name seed: the same engine seed gives each agent the same first weights.
        seed = zlib.crc32(f"{self.seed}:{name}".encode())
        brain = Brain(
            name,
            hp,
            width,
            seed,
            self._next_generation,
            frame_shape=frame_shape,
            journal=self.journal,
            disk_journal=self.journal_to_disk,
            most_instances=self.limits.max_instances,
        )
        self.brains[name] = brain
        self.costs[name] = cost
        log.info("%s", describe_new(brain))
        return brain

    def _next_generation(self) -> int:
        return next(self._generations)

    # -- room -----------------------------------------------------------------------------

    def check_new(
        self,
        name: str,
        hp: Hyperparameters,
        width: int,
        frame_shape: tuple | None = None,
        doing: str = "create",
        demos: bool = False,
    ) -> budget.Cost:
        """What a brain that comes into memory (``doing``: created, or resumed from its
        checkpoint) would cost; ProtocolError if --max-brains or a budget has no room."""
        if len(self.brains) >= self.limits.max_brains:
            raise ProtocolError.single(
                "Agent",
                f"cannot {doing} brain '{name}': this engine holds its limit of "
                f"{self.limits.max_brains} brains (--max-brains) and none of them is idle "
                "(each is driven by a connected client): DeleteBrain removes one",
            )
        return self._check_budgets(
            name,
            hp,
            width,
            hp.buffer_capacity,
            self.memory_used,
            len(self.brains),
            frame_shape,
            demos,
        )

    def check_change(
        self,
        brain: Brain,
        hp: Hyperparameters,
        width: int,
        frame_shape: tuple | None = None,
        demonstration: bool = False,
    ) -> budget.Cost:
        """``demonstration``: the call brings one (a rebuild forgets those it held)."""
        rebuilds, room = brain.plan(hp, width, frame_shape)
        demos = demonstration or (brain.demonstrations > 0 and not rebuilds)
        others = self.memory_used - self.costs[brain.name].memory_bytes
        return self._check_budgets(
            brain.name, hp, width, room, others, len(self.brains) - 1, frame_shape, demos
        )

    def _check_budgets(
        self,
        name: str,
        hp: Hyperparameters,
        width: int,
        room: int,
        others: int,
        count: int,
        frame_shape: tuple | None = None,
        demos: bool = False,
    ) -> budget.Cost:
        """What the brain would cost; ProtocolError if that is over a budget. ``others``:
        what the ``count`` other brains hold."""
        cost = budget.cost_of(hp, width, room, frame_shape, self.journal, demos)
        budget.check_brain(name, cost, hp, width, self.limits, frame_shape)
        budget.check_engine(name, cost.memory_bytes, others, count, self.limits)
        return cost

    @property
    def memory_used(self) -> int:
        return sum(cost.memory_bytes for cost in self.costs.values())

    async def evict_one(self) -> None:
        """Make room for a brain past --max-brains: save the least recently used brain that no
        connected client drives, then let it leave memory (its next call brings it back).
        Nothing, if every brain is driven (the caller's checks then refuse the new one).

        It leaves only once a checkpoint holds all it acknowledged (a call that came during
        its save is saved again) and only if it is still idle then; a brain being evicted is
        not another eviction's pick, so two new names make room with two brains."""
        idle = [
            b
            for name, b in self.brains.items()
            if not self.driven(name) and self.now(name, Event.EVICT) is Act.SERVE
        ]
        if not idle:
            return
        brain = min(idle, key=lambda b: b.last_used)
        busy = self._hold(brain.name, Phase.EVICTING, brain)
        try:
            for _ in range(EVICTION_SAVES):
                try:
                    pending = self.store.in_flight(brain.name) or self._save(brain)
                except StateFull as error:
                    log.warning("brain '%s' stays in memory: %s", brain.name, error)
                    return
                answer = await asyncio.wait_for(asyncio.shield(pending.done), SAVE_TIMEOUT_S)
                # Resumed into: the same brain, still in memory and idle, or it stays.
                if (
                    not isinstance(answer, Saved)
                    or self.brains.get(brain.name) is not brain
                    or self.driven(brain.name)
                ):
                    return
                if not brain.unsaved and self.store.in_flight(brain.name) is None:
                    self.forget(brain.name, evicted=True)
                    log.info("brain '%s' evicted to %s to make room", brain.name, answer.checkpoint)
                    return
            log.info("brain '%s' stays in memory: it changed during each of its saves", brain.name)
        finally:
            self._release(brain.name, busy)

    def forget(self, agent: str, evicted: bool = False) -> None:
        """The brain leaves memory (its checkpoints stay). Its learner goes too, unless it was
        only ``evicted`` and other engines share that learner (``server/service/sharing.py``)."""
        if self.brains.pop(agent, None) is not None:
            self.costs.pop(agent, None)
            self.learners.send(agent, [Drop(agent, forget=not evicted)])

    def flush(self, brain: Brain) -> None:
        """Everything this event has for the brain's learner, in one write."""
        if brain.messages:
            self.learners.send(brain.name, brain.messages)
            brain.messages = []

    # -- the clients' events --------------------------------------------------------------

    async def reset(self, agent: str) -> Log:
        brain, _ = await self.resident(agent, Event.RESET)
        self.refuse_if_stopping()  # its resume may have outlasted the stop's wait
        brain.reset()
        self.costs[agent] = budget.cost_of(  # its demonstrations went with the rest
            brain.hp, brain.obs_width, brain.replay_room, brain.frame_shape, self.journal
        )
        self.flush(brain)
        log.info("brain '%s' reset", agent)
        later = (
            ""
            if self.learners.running(self.learners.place(agent))
            else " (it trains once its training process has restarted)"
        )
        return Log(
            level="info",
            message=f"brain '{agent}' reset: fresh weights, empty replay buffer, counters at "
            f"0{later}",
            agent=agent,
        )

    async def delete(self, agent: str) -> Log:
        # Not while its journal is being written in a worker thread: that write would put a
        # file back in the folder just removed, and the delete would read as refused.
        while True:
            act = await self.enter(agent, Event.DELETE)
            if (flushing := self.store.journal_flush(agent)) is None:
                break
            await asyncio.shield(flushing)
        if act is Act.UNKNOWN:
            self.get(agent)  # the error for an unknown agent
        # No await from here: no other event sees the brain half deleted.
        self.store.remove(agent)
        if self.store.on_disk(agent):  # a read-only --state-dir, say: it stays
            self.store.kept(agent)
            if agent in self.brains:
                self.brains[agent].unsaved = True  # a save in flight was dropped with it
            raise ProtocolError.single(
                "Agent",
                f"brain '{agent}' could not be deleted: its checkpoints in "
                f"{self.store.folder(agent)} could not be removed (is --state-dir writable?); "
                "the brain is kept as it was",
            )
        self.forget(agent)
        log.info("brain '%s' deleted", agent)
        return Log(
            level="info",
            message=f"brain '{agent}' deleted: its weights, replay buffer and checkpoints are "
            "gone; a CallLearningEngine with its name starts a new brain",
            agent=agent,
        )

    async def save(self, agent: str) -> Log:
        """SaveBrain: a checkpoint now; answered once it is written."""
        act = await self.enter(agent, Event.SAVE)
        if act is Act.UNKNOWN:
            self.get(agent)
        if act is Act.DISK:
            newest = self.store.newest(agent)
            held = (
                f"its newest checkpoint, {newest},"
                if newest
                else f"its journal, {self.store.journal_folder(agent)},"
            )
            return Log(
                level="info",
                message=f"brain '{agent}' is not in memory: {held} is all there is to save",
                agent=agent,
            )
        brain = self.get(agent)
        # A SaveBrain while the brain's checkpoint is being written joins that one: both are
        # answered when it is written, and a flood of SaveBrains writes once. If the brain
        # changed since that one was asked for, it lacks what this caller sent: this call
        # waits for it, then asks for the next one, which the other such calls join.
        pending = self.store.in_flight(agent)
        if pending is not None and brain.unsaved:
            log.info("SaveBrain of '%s' waits for the checkpoint being written", agent)
            await asyncio.wait_for(asyncio.shield(pending.done), SAVE_TIMEOUT_S)
            if self.brains.get(agent) is not brain:  # resumed into: deleted or replaced
                self.get(agent)  # the error for an unknown agent
                raise ProtocolError.single(
                    "Agent", f"brain '{agent}' was replaced (LoadBrain) while its save waited"
                )
            self.refuse_if_stopping()  # the stop's own save holds what this call sent
            pending = self.store.in_flight(agent)
        if pending is not None:
            log.info("SaveBrain of '%s' joins the checkpoint being written", agent)
        else:
            try:
                pending = self._save(brain)
            except StateFull as error:
                raise ProtocolError.single("Agent", str(error)) from None
        # Shielded: a caller that gives up must not cancel the answer the other waits for.
        answer = await asyncio.wait_for(asyncio.shield(pending.done), SAVE_TIMEOUT_S)
        if not isinstance(answer, Saved):
            problem = answer.problem if isinstance(answer, SaveFailed) else answer
            raise ProtocolError.single("Agent", f"brain '{agent}' could not be saved: {problem}")
        return Log(
            level="info",
            message=f"brain '{agent}' saved to {answer.checkpoint} ({answer.bytes:,} bytes in "
            f"{answer.seconds:.2f} s)",
            agent=agent,
        )

    async def load(self, agent: str, which: Checkpoint = Checkpoint.NEWEST) -> Log:
        """LoadBrain: the brain in memory replaced by its newest checkpoint, or by the newest
        of the network it had before its last rebuild (``which``)."""
        act = await self.enter(agent, Event.LOAD)  # a save in flight could rotate it away
        newest = self.store.newest(agent)
        if act is Act.UNKNOWN or newest is None:
            raise ProtocolError.single(
                "Agent",
                f"no checkpoint of brain '{agent}' in {self.store.state_dir} (SaveBrain writes "
                "one; the engine also saves every --autosave-seconds and when it stops)",
            )
        chosen = newest if which is Checkpoint.NEWEST else self._previous_build(agent, newest)
        before = self.brains.get(agent)
        seen = before.builds_seen if before else 0
        self.forget(agent)  # no await since enter: nothing overlaps the swap
        # The checkpoint alone, as asked: what its journal holds past it is what a LoadBrain
        # replaces too (the brain's next journal write starts the journal anew), and a journal
        # of a network rebuilt since must not stand in for the checkpoint.
        brain, logs = await self._resume_held(agent, Resumable(chosen, False))
        if brain is None:  # the checkpoint did not read: it was moved aside, as logs say
            raise ProtocolError.single("Agent", logs[-1].message if logs else "did not load")
        # A later rebuild numbers past every network the brain had, the one replaced too.
        brain.builds_seen = max(brain.builds_seen, seen, _builds_of(newest))
        if chosen != newest:  # an earlier network: the newest on disk is not it until saved
            brain.unsaved = True  # so a restart (even after a clean stop) brings back this one
        return Log(level="info", message=logs[-1].message, agent=agent)

    def _previous_build(self, agent: str, newest: Path) -> Path:
        """The checkpoint LoadBrain's ``previous-build`` reads; ProtocolError if none."""
        brain = self.brains.get(agent)
        try:
            builds = brain.builds if brain else checkpoints.read_meta(newest).get("builds")
            found = checkpoints.previous_build(newest.parent, builds)
        except checkpoints.CheckpointError as error:
            raise ProtocolError.single("Checkpoint", str(error)) from None
        if found is None:
            raise ProtocolError.single(
                "Checkpoint",
                f"brain '{agent}' has no checkpoint of an earlier network (it was not rebuilt "
                "or reset since one was saved): 'newest' loads its newest checkpoint",
            )
        return found

    # -- the engine's own events ----------------------------------------------------------

    def unsaved(self) -> list[str]:
        """Brains whose last changes no checkpoint holds (nor one being written)."""
        return sorted(n for n, b in self.brains.items() if b.unsaved or self.store.in_flight(n))

    def autosave(self, final: bool = False) -> int:
        """A checkpoint for every brain that changed since its last was asked for: the
        autosave's round, or (``final``) the stop's last one, which also asks of a brain whose
        checkpoint is being written, since that one lacks what came after it (the trainer
        writes them in order). Returns how many were asked for (not waited for)."""
        event = Event.STOP if final else Event.AUTOSAVE
        asked, full = 0, []
        for name, brain in list(self.brains.items()):
            if not brain.unsaved or self.now(name, event) is not Act.SERVE:
                continue
            try:
                self._save(brain)
            except StateFull as error:
                full.append(str(error))
                continue
            asked += 1
        if full:  # one line a round, not one per brain
            log.warning("%d brain(s) not saved: %s", len(full), full[0])
        return asked

    async def stop(self) -> int:
        """The stop's transition: from now on every event that changes a brain is refused (a
        call whose awaits outlast the stop's wait for it stores nothing); each journal gets
        what its brain acknowledged (no training process may live to write a checkpoint: one
        still starting, say); then every brain that changed is asked for its last checkpoint.
        Returns how many were asked for (the caller waits for their writes)."""
        self.frozen = True
        try:
            await self.flush_journals()
        except Exception:  # the checkpoints are still asked for
            log.exception("journal flush failed")
        return self.autosave(final=True)

    async def flush_journals(self) -> int:
        """What each brain in memory acknowledged since the last round, to its journal on
        disk (``server/storage/wal.py``), in worker threads: at each autosave tick, and before the
        stop's last save. Returns the brains written."""
        return await self.store.flush_journals(list(self.brains.values()))

    def _save(self, brain: Brain) -> PendingSave:
        """Ask for a checkpoint of ``brain``; StateFull if --max-state-bytes has no room."""
        cost = self.costs.get(brain.name)
        self.store.make_room(
            brain.name,
            checkpoint_bound(cost, self.store.with_buffer) if cost else 0,
            set(self.brains) | set(self._busy),
            replaces=brain.checkpoint is not None,  # else its newest stays, as the previous build
        )
        message, pending = self.store.save(brain.name, brain.generation, brain.loop_state())
        brain.unsaved = False
        brain.messages.append(message)
        self.flush(brain)
        return pending

    # -- what the training processes say --------------------------------------------------

    def trainer_answered(self, messages: list[ToEngine]) -> None:
        """Apply answers of a training process; tell the clients what they should hear."""
        for message in messages:
            brain = self.brains.get(message.agent)
            if brain is None:  # absent, on disk or resuming: SETTLE in each (no listing needed)
                if isinstance(message, Saved | SaveFailed):  # its waiters hear; or, deleted,
                    self.store.answered(message.request, message)  # what it wrote goes
                continue
            try:
                heard = self._apply(brain, message)
            except Exception:  # the rest still counts; and the trainer's pipe stays open
                log.exception(
                    "could not apply %s for brain '%s'", type(message).__name__, brain.name
                )
                continue
            if isinstance(heard, Note):
                heard = log_note(brain.name, heard)
            if heard is not None:
                self.notify(brain.name, heard)

    def _apply(self, brain: Brain, message: ToEngine) -> WireModel | Note | None:
        match message:
            case Created():
                return brain.created(message)
            case Trained():
                loss = brain.trained(message)
                if loss is not None and message.asked:
                    self.train_rounds += 1
                return loss
            case Totals():
                brain.totals(message)
            case Untrained():
                brain.untrained(message)
            case RoundFailed():
                return brain.round_failed(message)
            case BrainFailed() if brain.loading and message.generation == brain.generation:
                # The checkpoint's learner did not read: go on from the weights the brain
                # answers with. A damaged checkpoint is kept aside for a person; any other
                # (a read the machine could not serve, one replaced meanwhile) stays.
                aside = None
                if message.damaged:
                    aside = self.store.move_aside(brain.name, brain.checkpoint)
                note = brain.load_failed(message.problem, aside)
                self.flush(brain)
                return note
            case BrainFailed():
                return brain.brain_failed(message)
            case Saved() | SaveFailed():
                pending = self.store.answered(message.request, message)
                if pending is None:
                    return None  # a save of a brain deleted since (this one is a new one)
                if isinstance(message, Saved):
                    brain.saved(message, pending.meta)
                    log.info(
                        "brain '%s' saved: %s (%d bytes)",
                        brain.name,
                        message.checkpoint,
                        message.bytes,
                    )
                else:
                    brain.unsaved = True  # the next autosave tries again
                    return Note(
                        "warning", f"brain '{brain.name}' could not be saved: {message.problem}"
                    )
        return None

    def trainer_lost(self, index: int, reason: str) -> None:
        """Training process ``index`` was lost: each brain it held asks its replacement for a
        learner from the weights it answers from, and its clients are told."""
        lost = {name for name in self.brains if self.learners.place(name) == index}
        self.store.abandon(lost, f"its training process was lost ({reason})")
        for name in lost:
            brain = self.brains[name]
            if self.now(name, Event.LOST) is not Act.SERVE:
                continue
            self._find_checkpoint(brain)
            # An image brain's frames are in its journal on disk, not in memory.
            image = self.journal and brain.frame_shape is not None
            written = self.store.read_journal(name, brain.builds) if image else []
            self.notify(brain.name, log_note(brain.name, brain.restore(reason, written)))
            self.flush(brain)

    def _find_checkpoint(self, brain: Brain) -> None:
        """Before a restore: the newest checkpoint on disk, which the brain takes if it is of
        its network and newer than the one it knows (a --ray gateway that never saved it,
        where another did through their shared learner; a save the lost process wrote and
        did not live to answer, which rotated away the older one)."""
        try:
            newest = self.store.newest(brain.name)
            if newest is not None:
                meta = checkpoints.read_meta(newest)  # a small JSON file, on a rare path
                brain.consider_checkpoint(newest, meta)
        except (checkpoints.CheckpointError, ProtocolError):
            return  # none to read now: the one it knows, or its weights

    def get(self, agent: str) -> Brain:
        """The brain in memory; ProtocolError naming the agent if it is not."""
        brain = self.brains.get(agent)
        if brain is None:
            known = ", ".join(sorted(self.brains)[:10]) or "none yet"
            raise ProtocolError.single(
                "Agent",
                f"no brain named '{agent}' (known: {known}); CallLearningEngine creates one",
            )
        return brain


def _builds_of(checkpoint: Path) -> int:
    """The build a checkpoint is of (its meta's ``builds``), 0 if that does not read."""
    try:
        return int(checkpoints.read_meta(checkpoint).get("builds", 0))
    except (checkpoints.CheckpointError, TypeError, ValueError):
        return 0


def log_note(agent: str, note: Note) -> Log:
    """A brain's note, logged here and as the Log its clients are sent."""
    log.log(logging.WARNING if note.level == "warning" else logging.INFO, "%s", note.message)
    return Log(level=note.level, message=note.message, agent=agent)


def checkpoint_bound(cost: budget.Cost, with_buffer: bool) -> int:
    """The most bytes a brain's checkpoint holds: its weights as it answers (1x), its online
    and target networks and Adam's two moments (4x), float32; its demonstrations, and its
    whole replay buffer."""
    return 20 * cost.parameters + cost.demo_bytes + (cost.replay_bytes if with_buffer else 0)


def describe_new(brain: Brain) -> str:
    hp = brain.hp
    if brain.frame_shape is None:
        sees = f"observation width {brain.obs_width} ({hp.obs_encoding.value})"
    else:
        core = "convolutions" if uses_convolutions(hp) else "flattened, no convolutions"
        sees = (
            f"frames {frame_text(brain.frame_shape, brain.obs_width)}, {hp.frame_stack} "
            f"stacked ({core})"
        )
    if hp.algorithm is Algorithm.PPO:
        learns = f"PPO: rollout {hp.rollout_steps}, minibatch {hp.mini_batch_size}"
    else:
        learns = f"DQN: buffer {hp.buffer_size}, batch {hp.batch_size}"
    actions = [f"{hp.max_actions} actions"] if hp.max_actions else []
    if hp.continuous_actions:
        low, high = hp.bounds
        spans = ", ".join(f"{lo:g}..{hi:g}" for lo, hi in zip(low, high, strict=True))
        actions.append(f"{hp.continuous_actions} continuous ({spans})")
    return (
        f"new brain '{brain.name}': {hp.layers} x {hp.nodes} {hp.activation.upper()} -> "
        f"{' and '.join(actions)}, {sees}, {learns}, {hp.epochs} epochs, "
        f"lr {hp.learning_rate}, gamma {hp.gamma}"
    )
