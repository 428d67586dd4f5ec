"""Brains that several engines share: a learner actor's side of ``--cluster-name``.

Every engine (gateway) started with one cluster name places a brain on the same learner actor
(by name), so the brain's one learner takes the transitions of every gateway and trains once
for all of them. Each gateway keeps its own half of the brain (``server/brains/brain.py``): it
answers from its snapshot, counts its own calls, asks for rounds as its transitions come. What
this module adds between the gateways and the actor's Trainer (``server/learning/trainer.py``):

- Generations. Each engine numbers the learners it asks for; the trainer's learner of a brain
  has a number of this module's, and messages are translated both ways. A message of an
  engine's older learner is dropped, as the trainer drops its own.
- Joining. An engine's Create or Load for a brain whose learner is already here, built for the
  same network, joins it: the engine is answered at once with its weights and the brain's
  counters (``Counters``), and is not rebuilt. A Create that asks for another network (a
  different observation width or architecture), or a reset (a Create from an engine that
  already holds the brain, with fresh weights), builds a new learner: the last one asked
  wins, and the other engines' brains are told it is gone (``BrainFailed``) and answer from
  their last weights until they are reset or rebuilt. Image brains are not shared: a second
  engine's image brain is refused, since each engine numbers its frames itself.
- Answers. Created, Trained and the other rounds' answers go to every engine that holds the
  brain, ``asked`` True only for the engine whose Train it was (rounds are answered in the
  order they were asked); Saved and SaveFailed go to the engine that asked, whichever
  learner answered them: the trainer answers every Save it was sent (a reset's old learner
  writes those asked of it first; a Load, a Drop or a failure fails them), so this module
  only routes them. ``totals`` tells each engine the brain's counters when other engines'
  transitions changed them.
- Engines that go. An engine's Stop, or its silence for ENGINE_SILENT_S (a gateway that died),
  lets go of its brains. A brain no engine holds gives up its rounds, writes the checkpoints
  asked of it, and is kept for ORPHAN_S, so a gateway that restarts finds it as it was (a
  learner not yet built is built first: an engine that joins it waits for its Created);
  then it is dropped (its checkpoints stay). An engine that was let go of is told so by the
  actor once it is heard again: its brains then ask to join again.

Plain Python, no Ray: the actor (``server/service/cluster.py``) calls it from one thread.
"""

import collections
import itertools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from protocol.hyperparameters import Algorithm, Change, changes
from server.common.messages import (
    Add,
    BrainFailed,
    Configure,
    Counters,
    Create,
    Created,
    Drop,
    Frame,
    Load,
    RoundFailed,
    Save,
    Saved,
    SaveFailed,
    Stop,
    ToEngine,
    ToLearner,
    Totals,
    Train,
    Trained,
    Untrained,
)

ENGINE_SILENT_S = 30.0  # an engine collects at least every second (cluster.POLL_S)
ORPHAN_S = 120.0  # a brain no engine holds stays for a gateway that restarts
NOT_SHARED_IMAGES = (
    "image brains are not shared between gateways yet: it trains through the gateway that "
    "made it (give this gateway's agents another name, or another --cluster-name)"
)

log = logging.getLogger("neurostudio.sharing")

Routed = tuple[str, ToEngine]  # (to which engine, what)


@dataclass
class _Shared:
    """One brain's learner, as the engines that hold it share it."""

    generation: int  # the trainer's
    build: Create | Load  # what built it: its network, for engines that would join
    counters: Counters
    engines: dict[str, int] = field(default_factory=dict)  # engine -> its generation
    asked: collections.deque = field(default_factory=collections.deque)  # whose each Train is
    told: dict[str, Counters] = field(default_factory=dict)  # engine -> what it was last told
    ready: bool = False  # its learner is built
    failed: bool = False
    orphaned_at: float | None = None


class SharedBrains:
    """The brains of one learner actor and the engines that hold them. ``trainer`` is the
    actor's Trainer; ``parse_hp`` reads a message's wire hyperparameters."""

    def __init__(self, trainer: Any, parse_hp: Callable[[dict], Any], clock=time.monotonic):
        self.trainer = trainer
        self._parse_hp = parse_hp
        self._clock = clock
        self.brains: dict[str, _Shared] = {}
        self._generations = itertools.count(1)
        self._requests = itertools.count(1)
        # ours -> (engine, its request, its generation): until the trainer answers it
        self._saves: dict[int, tuple[str, int, int]] = {}
        self.heard: dict[str, float] = {}  # engine -> when it was last heard

    # -- from the engines -----------------------------------------------------------------

    def hear(self, engine: str, at: float | None = None) -> None:
        """``engine`` was alive ``at`` (now if None): it collected, or sent."""
        at = self._clock() if at is None else at
        self.heard[engine] = max(at, self.heard.get(engine, at))

    def accept(self, engine: str, message: ToLearner) -> list[Routed]:
        """A message of ``engine``; what must be answered at once."""
        self.hear(engine)
        match message:
            case Create() | Load():
                return self._build_or_join(engine, message)
            case Drop(agent=agent, forget=False):  # it leaves the engine's memory
                self._let_go(engine, agent)
                return []
            case Drop(agent=agent):  # deleted, or replaced by its checkpoint: for every engine
                return self._drop(engine, agent)
            case Stop():
                self.leave(engine)
                return []
        shared = self.brains.get(message.agent)
        if shared is None or shared.engines.get(engine) != message.generation or shared.failed:
            if isinstance(message, Save):  # a learner it no longer holds
                return [
                    (
                        engine,
                        SaveFailed(
                            message.agent, message.generation, message.request, "no learner"
                        ),
                    )
                ]
            return []
        match message:
            case Add(transition=transition):
                shown = int(transition.demonstration)
                shared.counters = _more(shared.counters, shared.build, stored=1, shown=shown)
            case Train():
                shared.asked.append(engine)
            case Save(request=request, generation=generation):
                ours = next(self._requests)
                self._saves[ours] = (engine, request, generation)
                message = message._replace(request=ours)
            case Configure(hyperparameters=hp):
                shared.build = shared.build._replace(hyperparameters=hp)
            case Frame():
                pass
        return self.answered(self.trainer.accept(message._replace(generation=shared.generation)))

    def _build_or_join(self, engine: str, build: Create | Load) -> list[Routed]:
        agent = build.agent
        shared = self.brains.get(agent)
        if shared is not None and not shared.failed:
            others = set(shared.engines) - {engine}
            if build.frame_shape is not None and others:
                return [(engine, BrainFailed(agent, build.generation, NOT_SHARED_IMAGES))]
            if self._joins(shared, engine, build):
                shared.engines[engine] = build.generation
                shared.orphaned_at = None
                # The brain's Step is the most any engine acknowledged: after a lost learner
                # each engine restores with its own count, and whichever rebuilds first is a
                # race. Totals tell the others.
                if build.counters.step > shared.counters.step:
                    shared.counters = shared.counters._replace(step=build.counters.step)
                if not shared.ready:  # it hears Created with the others
                    return []
                weights = self.trainer.slots[agent].learner.weights()
                shared.told[engine] = shared.counters
                return [(engine, Created(agent, build.generation, weights, shared.counters))]
        # A new learner: the engines that held the old one are told it is gone.
        told = []
        if shared is not None:
            why = f"it was rebuilt through another gateway ({self._why_rebuilt(shared, build)})"
            told = [
                (other, BrainFailed(agent, generation, why))
                for other, generation in shared.engines.items()
                if other != engine
            ]
        generation = next(self._generations)
        self.brains[agent] = _Shared(generation, build, build.counters, {engine: build.generation})
        # The old learner's Saves are the trainer's to answer: a Create lets it write them
        # first (answered as they are written), a Load fails them now.
        return told + self.answered(self.trainer.accept(build._replace(generation=generation)))

    def _joins(self, shared: _Shared, engine: str, build: Create | Load) -> bool:
        """Whether ``build`` asks for the network the brain's learner has: so the engine
        joins it (a new gateway, a restore after a lost learner, a resume from a checkpoint)
        rather than replacing it (a reset: fresh weights asked by an engine that holds it)."""
        if engine in shared.engines and isinstance(build, Create) and build.weights is None:
            return False
        return not self._network_change(shared, build)

    def _why_rebuilt(self, shared: _Shared, build: Create | Load) -> str:
        return self._network_change(shared, build) or "a reset"

    def _network_change(self, shared: _Shared, build: Create | Load) -> str:
        """How ``build``'s network differs from the learner's; empty if it does not."""
        old = shared.build
        if (build.obs_width, build.frame_shape) != (old.obs_width, old.frame_shape):
            return f"observation width {old.obs_width} -> {build.obs_width}"
        old_hp, new_hp = (self._parse_hp(b.hyperparameters) for b in (old, build))
        return ", ".join(changes(old_hp, new_hp)[Change.REBUILD])

    def _let_go(self, engine: str, agent: str) -> None:
        shared = self.brains.get(agent)
        if shared is None or shared.engines.pop(engine, None) is None:
            return
        shared.told.pop(engine, None)
        if not shared.engines:
            shared.orphaned_at = self._clock()
            # The trainer's give_up keeps only a learner's work up to its last Save, which
            # would drop a Create not yet worked: an engine that comes back (or joins) would
            # wait for its Created for ever. Its rounds are given up once it is built.
            if shared.ready:
                self._give_up(agent, shared)

    def _give_up(self, agent: str, shared: _Shared) -> None:
        """No engine holds the brain: its rounds are given up, its checkpoints written."""
        shared.asked.clear()  # nobody waits for its rounds
        if agent in self.trainer.slots:
            self.trainer.give_up(agent)

    def _drop(self, engine: str, agent: str) -> list[Routed]:
        shared = self.brains.pop(agent, None)
        if shared is None:
            return []
        why = "it was deleted or loaded from its checkpoint through another gateway"
        told = [
            (other, BrainFailed(agent, generation, why))
            for other, generation in shared.engines.items()
            if other != engine
        ]
        return told + self.answered(self.trainer.accept(Drop(agent)))  # its Saves fail

    def leave(self, engine: str) -> None:
        """``engine`` stops, or has gone: it lets go of every brain it held."""
        for agent in list(self.brains):
            self._let_go(engine, agent)
        self.heard.pop(engine, None)

    def sweep(self) -> set[str]:
        """Let go of the engines that have gone silent, and return them; drop brains no
        engine held for ORPHAN_S once the checkpoints asked of them are written."""
        now = self._clock()
        silent = {engine for engine, heard in self.heard.items() if now - heard > ENGINE_SILENT_S}
        for engine in silent:
            self.leave(engine)
        for agent, shared in list(self.brains.items()):
            slot = self.trainer.slots.get(agent)
            idle = slot is None or (not slot.queue and slot.round is None)
            if shared.orphaned_at is not None and now - shared.orphaned_at > ORPHAN_S and idle:
                del self.brains[agent]
                self.trainer.accept(Drop(agent))
        return silent

    # -- from the trainer -----------------------------------------------------------------

    def answered(self, answers: list[ToEngine]) -> list[Routed]:
        """What the trainer answered, to the engines that should hear it."""
        routed: list[Routed] = []
        for answer in answers:
            if isinstance(answer, Saved | SaveFailed):  # by its request, of any learner
                routed += self._save_answered(answer)
                continue
            shared = self.brains.get(answer.agent)
            if shared is None or answer.generation != shared.generation:
                continue  # a learner replaced since
            match answer:
                case Created():
                    shared.ready = True
                    shared.told = dict.fromkeys(shared.engines, shared.counters)
                    if not shared.engines:  # let go of while it was built (_let_go)
                        self._give_up(answer.agent, shared)
                case Trained():
                    shared.counters = _more(
                        shared.counters,
                        shared.build,
                        rounds=1,
                        epochs=answer.epochs,
                        fill=answer.buffer_fill,
                    )
                case BrainFailed():
                    shared.failed = True
            asker = shared.asked.popleft() if _answers_round(answer) and shared.asked else None
            for engine, generation in shared.engines.items():
                if isinstance(answer, Untrained) and engine != asker and answer.snapshot is None:
                    continue  # nothing for an engine that did not ask
                mine = answer._replace(generation=generation)
                if _answers_round(answer):
                    mine = mine._replace(asked=engine == asker)
                if isinstance(answer, Created):
                    mine = mine._replace(counters=shared.counters)
                routed.append((engine, mine))
        return routed

    def _save_answered(self, answer: Saved | SaveFailed) -> list[Routed]:
        """The trainer's answer to a Save, to the engine that asked, in its numbers: a
        learner replaced since (a reset) still wrote it, and the engine waits to hear."""
        asked = self._saves.pop(answer.request, None)
        if asked is None:  # every Save sent to the trainer is in _saves until answered
            log.warning("brain '%s': an answer to a save nobody asked for", answer.agent)
            return []
        engine, request, generation = asked
        return [(engine, answer._replace(request=request, generation=generation))]

    def totals(self) -> list[Routed]:
        """The counters of each brain that changed since its engines last heard them (others'
        transitions, mostly): one Totals for each engine that holds it."""
        routed = []
        for agent, shared in self.brains.items():
            if not shared.ready or shared.failed:
                continue
            for engine, generation in shared.engines.items():
                if shared.told.get(engine) != shared.counters:
                    shared.told[engine] = shared.counters
                    routed.append((engine, Totals(agent, generation, shared.counters)))
        return routed


def _answers_round(answer: ToEngine) -> bool:
    return isinstance(answer, Trained | Untrained | RoundFailed)


def _more(
    counters: Counters,
    build: Create | Load,
    stored: int = 0,
    rounds: int = 0,
    epochs: int = 0,
    fill: int | None = None,
    shown: int = 0,
) -> Counters:
    """``counters`` after ``stored`` more transitions (``shown`` of them demonstrations, kept
    apart from the buffer) and ``rounds`` more rounds of ``epochs`` (``fill``: the buffer's
    fill after them, as the learner said)."""
    given = build.hyperparameters  # wire form: a PPO brain's rollout is its buffer
    key = "RolloutSteps" if given.get("Algorithm") == Algorithm.PPO.value else "BufferSize"
    own = stored - shown
    buffer_size = int(given.get(key, counters.buffer_fill + own))
    demo_size = int(given.get("DemoBufferSize", counters.demonstrations + shown))
    return Counters(
        step=counters.step + stored,
        model_version=counters.model_version + rounds,
        train_step=counters.train_step + epochs,
        buffer_fill=min(counters.buffer_fill + own, buffer_size) if fill is None else fill,
        stored=counters.stored + stored,
        demonstrations=min(counters.demonstrations + shown, demo_size),
    )
