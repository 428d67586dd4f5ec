"""The brain registry: agent names to brains, their creation, budgets and removal, and what
the training processes say of them.

This is the seam between the socket layer and learning: the app hands it validated
``protocol`` models and gets ``protocol`` models back. Its calls are async so a learner can
later live elsewhere (another process, a GPU box) without the handlers changing.

A CallLearningEngine is resolved whole before anything changes: its hyperparameters, its
effective old observation (the remembered one too), both observations encoded under the
hyperparameters that will apply, and every budget. A call that any check refuses has
rebuilt, resized and stored nothing.
"""

import asyncio
import itertools
import logging
import math
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from protocol.hyperparameters import (
    DEFAULT_HYPERPARAMETERS,
    Core,
    Hyperparameters,
    OverLimits,
    resolve_hyperparameters,
    stored_hyperparameters,
)
from protocol.inbound import (
    CallLearningEngine,
    Checkpoint,
    Decoded,
    Predict,
    action_problems,
    check_predict,
    raise_if,
    resolve_previous,
)
from protocol.limits import Limits
from protocol.outbound import BrainStatus, Log, Prediction
from protocol.wire import FieldProblem, ProtocolError, WireModel
from server import budget, checkpoints, convspec, images
from server.brain import Brain, Note
from server.encoding import observation_features, observation_width, uses_convolutions
from server.frames import frame_text
from server.images import Frame, Preprocessing
from server.messages import (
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
from server.store import BrainStore, StateFull

log = logging.getLogger("neurostudio.registry")

MAX_REMEMBERED_UNKNOWN_KEYS = 32  # per agent: past it, unknown keys are no longer reported
MAX_NAMED_UNKNOWN_KEYS = 10  # per warning
SAVE_TIMEOUT_S = 120.0  # a checkpoint of the largest buffer on a slow disk
EVICTION_SAVES = 3  # saves of a brain to evict that each found it changed: then it stays
STOPPING = (
    "the engine is stopping: nothing of this call was stored (every brain is being saved "
    "as it was when the stop began); send it again once the engine is back"
)


class Learners(Protocol):
    """What the registry needs of the learner service (``server/supervisor.Trainers``)."""

    def place(self, agent: str) -> int: ...
    def send(self, agent: str, messages: list[ToLearner]) -> None: ...
    def queued_bytes(self, agent: str) -> int: ...
    def running(self, index: int) -> bool: ...


@dataclass(frozen=True)
class Observed:
    """The answer to one transition: the prediction and what the game should be told."""

    prediction: Prediction
    logs: list[Log]


class BrainRegistry:
    """``notify(agent, payload)`` tells the clients of ``agent`` (a Loss or a Log), later;
    ``store`` keeps the brains on disk (``server/store.py``)."""

    def __init__(
        self,
        limits: Limits,
        learners: Learners,
        seed: int,
        queue_bytes: int,
        notify: Callable[[str, WireModel], None],
        store: BrainStore,
        driven: Callable[[str], bool] = lambda agent: False,
        journal: bool = True,
    ):
        if not limits.memory_budget:
            raise ValueError(
                "a memory budget of 0 means 'resolve me': EngineSettings.effective_limits"
            )
        self.limits = limits
        self.learners = learners
        self.seed = seed
        self.queue_bytes = queue_bytes
        self.notify = notify
        self.brains: dict[str, Brain] = {}
        self.transitions = 0
        self.train_rounds = 0
        self._generations = itertools.count(1)
        self._costs: dict[str, budget.Cost] = {}
        self._reported_unknown: set[str] = set()
        self.store = store
        self.driven = driven  # whether a connected client drives the agent (not evicted)
        self._resuming: dict[str, asyncio.Future] = {}
        self._evicting: set[str] = set()  # brains being saved to leave memory
        # Set by the stop before its last checkpoints are asked for: a call whose awaits
        # (a resume, an eviction) outlasted the stop's wait for it changes nothing after.
        self.frozen = False
        # Brains keep what no checkpoint holds yet for a lost training process (Brain's
        # journal); not with --ray, where a restarted learner actor is shared by gateways
        # whose counts of a brain's transitions differ.
        self.journal = journal

    # -- transitions ----------------------------------------------------------------------

    async def observe(self, decoded: Decoded) -> Observed:
        """Resolve and check a CallLearningEngine whole; then store it, schedule training, and
        answer."""
        call: CallLearningEngine = decoded.message
        given = decoded.hyperparameters
        # Images are decoded first, off the loop where that is costly, and under the
        # preprocessing the brain has now: checked again below, with no await in between.
        decoded_frames = await self._decode_frames(call, given) if call.obs_format else None
        brain, logs = await self._in_memory(call.agent)
        if brain is None and len(self.brains) >= self.limits.max_brains:
            await self._evict_one()
            brain = self.brains.get(call.agent)  # another call may have made it meanwhile
        resent = brain is not None and given == brain.given
        if resent:
            hp = brain.hp  # blueprints resend the same values on every call
        else:
            current = brain.hp if brain else DEFAULT_HYPERPARAMETERS
            hp = resolve_hyperparameters(current, given, self.limits)
        frame_shape = frames = None
        if decoded_frames is None:
            previous = resolve_previous(
                call, hp, self.limits, brain.last_observations if brain else None
            )
            width = observation_width(call.observations, hp)
            new = observation_features(call.observations, hp)
            if previous is None:
                old = None
            elif _continues(brain, hp, previous, width):
                old = brain.newest_features  # encoded (and checked) by the last call
            else:
                old = observation_features(previous, hp)
            _check_finite(new, old)
        else:
            frames = self._frames_under(call, hp, decoded_frames, brain)
            width, frame_shape = len(frames[1].vector), frames[1].pixels.shape
        cost = None
        if brain is None:
            cost = self._check_new(call.agent, hp, width, frame_shape)
        elif (
            width != brain.obs_width
            or frame_shape != brain.frame_shape
            or (hp is not brain.hp and hp != brain.hp)
        ):
            cost = self._check_change(brain, hp, width, frame_shape)
        if self.frozen:
            raise ProtocolError.single("(engine)", STOPPING)
        # Everything is checked: from here on, state changes (with no await until the answer).
        if brain is None:
            brain = self._create(call.agent, hp, width, frame_shape)
            logs.append(Log(level="info", message=_describe_new(brain), agent=brain.name))
        else:
            for note in brain.apply(hp, width, frame_shape):
                logs.append(self._log(brain.name, note))
        if not resent:  # remembered to skip resolving the same keys next time; not if a value
            # is long text (a valid number padded with spaces), so no brain keeps a client's bulk
            brain.given = given if all(len(str(v)) <= 64 for v in given.values()) else None
        if cost is not None:
            self._costs[brain.name] = cost
        keep = self.learners.queued_bytes(brain.name) <= self.queue_bytes
        if not keep and not brain.behind:  # said once each time it falls behind
            logs.append(self._log(brain.name, _behind_note(brain.name, self.queue_bytes)))
        brain.behind = not keep
        if frames is None:
            stored = brain.observe(call, old, new, keep)
        else:
            stored = brain.observe_frames(call, *frames, keep)
        logs += self.unknown_keys(brain.name, decoded.unknown_keys)
        if stored:
            self.transitions += 1
            if keep and brain.ready_to_train():
                for _ in range(brain.rounds_due()):
                    brain.schedule(self.limits.max_pending_rounds)
        self._flush(brain)
        brain.last_used = time.monotonic()
        prediction = brain.answer(brain.newest_features, call.action_selected)
        return Observed(prediction, logs)

    async def _decode_frames(self, call: CallLearningEngine | Predict, given: dict) -> tuple:
        """(preprocessing, new pixels, previous pixels or None) of an image call, decoded
        under the preprocessing its brain has now (or that this call gives it)."""
        resident = self.brains.get(call.agent)
        if resident is not None and (not given or given == resident.given):
            hp = resident.hp  # as observe: the same keys again resolve to the same values
        else:
            current = resident.hp if resident else DEFAULT_HYPERPARAMETERS
            hp = resolve_hyperparameters(current, given, self.limits)
        preprocessing = Preprocessing(hp.obs_resize, hp.obs_grayscale)
        decoded = []
        for field, data in (
            ("Observations", call.observations),
            ("PreviousObservations", getattr(call, "previous_observations", None)),
        ):
            decoded.append(
                None
                if data is None
                else await images.decode_off_loop(
                    data, field, call.obs_format, call.obs_shape, preprocessing, self.limits
                )
            )
        return preprocessing, *decoded

    def _frames_under(
        self, call: CallLearningEngine, hp: Hyperparameters, decoded: tuple, brain: Brain | None
    ) -> tuple[Frame | None, Frame]:
        """An image call's (previous, new) frames under ``hp``, checked against each other and
        against the episode its brain is in. ProtocolError naming each field that does not."""
        preprocessing, new_pixels, previous_pixels = decoded
        if preprocessing != Preprocessing(hp.obs_resize, hp.obs_grayscale):
            # This call changed them, or another did meanwhile: decode again, here (rare).
            new_pixels, previous_pixels = (
                None if data is None else self._decode_now(call, data, field, hp)
                for data, field in (
                    (call.observations, "Observations"),
                    (call.previous_observations, "PreviousObservations"),
                )
            )
        vector = np.asarray(call.vector_observations or (), np.float32)
        new = Frame(new_pixels, vector)
        held = brain.history.newest if brain is not None and brain.history else None
        if held is not None and _rebuilds_frames(brain.hp, hp):
            held = None  # a new preprocessing or stack rebuilds the brain: its episode ends
        problems = action_problems(call, hp) + _core_problems(hp, new_pixels.shape)
        previous = None
        if previous_pixels is not None:
            continuing = held is not None and np.array_equal(held.pixels, previous_pixels)
            if call.previous_vector_observations is not None:
                previous_vector = np.asarray(call.previous_vector_observations, np.float32)
            elif continuing or not len(vector):
                previous_vector = held.vector if continuing else vector
            else:
                previous_vector = vector
                problems.append(NO_PREVIOUS_VECTOR)
            previous = Frame(previous_pixels, previous_vector)
            problems += _pair_problems(previous, new)
        elif held is not None and not _same_size(held, new):
            problems.append(
                FieldProblem(
                    field="Observations",
                    problem=f"is a frame of {_frame_text(new)} in an episode whose frames are "
                    f"{_frame_text(held)}: a frame's size may change only where an episode "
                    "starts (after Done or Truncated)",
                )
            )
        if problems:
            names = ", ".join(p.field for p in problems)
            raise ProtocolError(f"bad CallLearningEngine payload: {names}", problems)
        return previous, new

    def _decode_now(self, call, data: bytes, field: str, hp: Hyperparameters) -> np.ndarray:
        preprocessing = Preprocessing(hp.obs_resize, hp.obs_grayscale)
        return images.decode(
            data, field, call.obs_format, call.obs_shape, preprocessing, self.limits
        )

    def _check_new(
        self,
        name: str,
        hp: Hyperparameters,
        width: int,
        frame_shape: tuple | None = None,
        doing: str = "create",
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
            name, hp, width, hp.buffer_size, self.memory_used, len(self.brains), frame_shape
        )

    def _check_change(
        self, brain: Brain, hp: Hyperparameters, width: int, frame_shape: tuple | None = None
    ) -> budget.Cost:
        _, room = brain.plan(hp, width, frame_shape)
        others = self.memory_used - self._costs[brain.name].memory_bytes
        return self._check_budgets(
            brain.name, hp, width, room, others, len(self.brains) - 1, frame_shape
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
    ) -> budget.Cost:
        """What the brain would cost; ProtocolError if that is over a budget. ``others``:
        what the ``count`` other brains hold."""
        cost = budget.cost_of(hp, width, room, frame_shape)
        budget.check_brain(name, cost, hp, width, self.limits, frame_shape)
        budget.check_engine(name, cost.memory_bytes, others, count, self.limits)
        return cost

    @property
    def memory_used(self) -> int:
        return sum(cost.memory_bytes for cost in self._costs.values())

    def _create(
        self, name: str, hp: Hyperparameters, width: int, frame_shape: tuple | None = None
    ) -> Brain:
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
        )
        self.brains[name] = brain
        log.info("%s", _describe_new(brain))
        return brain

    def _flush(self, brain: Brain) -> None:
        """Everything this call has for the brain's learner, in one write."""
        if brain.messages:
            self.learners.send(brain.name, brain.messages)
            brain.messages = []

    # -- what the training processes say --------------------------------------------------

    def trainer_answered(self, messages: list[ToEngine]) -> None:
        """Apply answers of a training process; tell the clients what they should hear."""
        for message in messages:
            brain = self.brains.get(message.agent)
            if brain is None:
                if isinstance(message, Saved | SaveFailed):  # its waiters hear; or, deleted,
                    self.store.answered(message.request, message)  # what it wrote goes
                continue  # deleted since
            try:
                heard = self._apply(brain, message)
            except Exception:  # the rest still counts; and the trainer's pipe stays open
                log.exception(
                    "could not apply %s for brain '%s'", type(message).__name__, brain.name
                )
                continue
            if isinstance(heard, Note):
                heard = self._log(brain.name, heard)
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
                self._flush(brain)
                return note
            case BrainFailed():
                return brain.brain_failed(message)
            case Saved() | SaveFailed():
                pending = self.store.answered(message.request, message)
                if pending is None:
                    return None  # a save of a brain deleted since (this one is a new one)
                if isinstance(message, Saved) and pending is not None:
                    brain.saved(message, pending.meta)
                    log.info(
                        "brain '%s' saved: %s (%d bytes)",
                        brain.name,
                        message.checkpoint,
                        message.bytes,
                    )
                elif isinstance(message, SaveFailed):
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
            self._find_checkpoint(brain)
            self.notify(brain.name, self._log(brain.name, brain.restore(reason)))
            self._flush(brain)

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

    # -- the other events -----------------------------------------------------------------

    async def predict(self, decoded: Decoded, stream: str = "") -> Observed:
        """Predict; ``stream`` (the connection) keeps an image brain's frames of its own."""
        request: Predict = decoded.message
        if request.obs_format is not None:
            decoded_frames = await self._decode_frames(request, {})
        brain, logs = await self._resident(request.agent)
        if request.obs_format is None:
            if brain.frame_shape is not None:
                raise ProtocolError.single(
                    "ObsFormat",
                    f"is missing: brain '{brain.name}' is an image brain; send its frame with "
                    "ObsFormat (and ObsShape for raw)",
                )
            check_predict(request, brain.hp, self.limits)
            brain.check_observation(request.observations)
            prediction = brain.predict(request.observations, request.last_action)
        else:
            raise_if(action_problems(request, brain.hp), request)
            pixels = decoded_frames[1]
            if decoded_frames[0] != Preprocessing(brain.hp.obs_resize, brain.hp.obs_grayscale):
                pixels = self._decode_now(request, request.observations, "Observations", brain.hp)
            frame = Frame(pixels, np.asarray(request.vector_observations or (), np.float32))
            brain.check_frame(frame)
            prediction = brain.predict_frame(frame, request.last_action, stream)
        logs += self.unknown_keys(brain.name, decoded.unknown_keys)
        brain.last_used = time.monotonic()
        return Observed(prediction, logs)

    async def reset(self, agent: str) -> Log:
        brain, _ = await self._resident(agent)
        if self.frozen:
            raise ProtocolError.single("(engine)", STOPPING)
        brain.reset()
        self._costs[agent] = budget.cost_of(
            brain.hp, brain.obs_width, brain.replay_room, brain.frame_shape
        )
        self._flush(brain)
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

    async def _resumed(self, agent: str) -> None:
        """Once no call is resuming ``agent``: a resume that ends after a DeleteBrain or a
        LoadBrain would bring back what they removed or replaced."""
        while (waiting := self._resuming.get(agent)) is not None:
            await waiting

    async def delete(self, agent: str) -> Log:
        await self._resumed(agent)
        if agent not in self.brains and self.store.newest(agent) is None:
            self.get(agent)  # the error for an unknown agent
        self.store.remove(agent)
        if self.store.newest(agent) is not None:  # a read-only --state-dir, say: it stays
            self.store.kept(agent)
            if agent in self.brains:
                self.brains[agent].unsaved = True  # a save in flight was dropped with it
            raise ProtocolError.single(
                "Agent",
                f"brain '{agent}' could not be deleted: its checkpoints in "
                f"{self.store.folder(agent)} could not be removed (is --state-dir writable?); "
                "the brain is kept as it was",
            )
        self._forget(agent)
        log.info("brain '%s' deleted", agent)
        return Log(
            level="info",
            message=f"brain '{agent}' deleted: its weights, replay buffer and checkpoints are "
            "gone; a CallLearningEngine with its name starts a new brain",
            agent=agent,
        )

    async def save(self, agent: str) -> Log:
        """SaveBrain: a checkpoint now; answered once it is written."""
        brain = self.brains.get(agent)
        if brain is None:
            checkpoint = self.store.newest(agent)
            if checkpoint is None:
                self.get(agent)  # the error for an unknown agent
            return Log(
                level="info",
                message=f"brain '{agent}' is not in memory: its newest checkpoint, {checkpoint}, "
                "is all there is to save",
                agent=agent,
            )
        # A SaveBrain while the brain's checkpoint is being written joins that one: both are
        # answered when it is written, and a flood of SaveBrains writes once. If the brain
        # changed since that one was asked for, it lacks what this caller sent: this call
        # waits for it, then asks for the next one, which the other such calls join.
        pending = self.store.in_flight(agent)
        if pending is not None and brain.unsaved:
            log.info("SaveBrain of '%s' waits for the checkpoint being written", agent)
            await asyncio.wait_for(asyncio.shield(pending.done), SAVE_TIMEOUT_S)
            brain = self.get(agent)  # deleted meanwhile: the error for an unknown agent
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
        await self._resumed(agent)
        pending = self.store.in_flight(agent)
        if pending is not None:  # its write may rotate away the checkpoint this would read
            await asyncio.wait_for(asyncio.shield(pending.done), SAVE_TIMEOUT_S)
        newest = self.store.newest(agent)
        if newest is None:
            raise ProtocolError.single(
                "Agent",
                f"no checkpoint of brain '{agent}' in {self.store.state_dir} (SaveBrain writes "
                "one; the engine also saves every --autosave-seconds and when it stops)",
            )
        chosen = None if which is Checkpoint.NEWEST else self._previous_build(agent, newest)
        self._forget(agent)
        brain, logs = await self._in_memory(agent, chosen)
        if brain is None:  # the checkpoint did not read: it was moved aside, as logs say
            raise ProtocolError.single("Agent", logs[-1].message if logs else "did not load")
        # No logs: another call's resume, which this one waited for, brought it back.
        said = logs[-1].message if logs else f"brain '{agent}' resumed from its checkpoint"
        return Log(level="info", message=said, agent=agent)

    def unsaved(self) -> list[str]:
        """Brains whose last changes no checkpoint holds (nor one being written)."""
        return sorted(n for n, b in self.brains.items() if b.unsaved or self.store.in_flight(n))

    def autosave(self, final: bool = False) -> int:
        """A checkpoint for every brain that changed since its last was asked for: the
        autosave's round, or (``final``) the last one at a stop, which also asks of a brain
        whose checkpoint is being written, since that one lacks what came after it (the
        trainer writes them in order). Returns how many were asked for (not waited for)."""
        asked, full = 0, []
        for name, brain in list(self.brains.items()):
            busy = self.store.in_flight(name) is not None and not final
            if brain.unsaved and not busy and brain.failed is None:
                try:
                    self._save(brain)
                except StateFull as error:
                    full.append(str(error))
                    continue
                asked += 1
        if full:  # one line a round, not one per brain
            log.warning("%d brain(s) not saved: %s", len(full), full[0])
        return asked

    def _save(self, brain: Brain):
        """Ask for a checkpoint of ``brain``; StateFull if --max-state-bytes has no room."""
        cost = self._costs.get(brain.name)
        self.store.make_room(
            brain.name,
            checkpoint_bound(cost, self.store.with_buffer) if cost else 0,
            set(self.brains) | set(self._resuming),
        )
        message, pending = self.store.save(brain.name, brain.generation, brain.loop_state())
        brain.unsaved = False
        brain.messages.append(message)
        self._flush(brain)
        return pending

    def _forget(self, agent: str, evicted: bool = False) -> None:
        """The brain leaves memory (its checkpoints stay). Its learner goes too, unless it was
        only ``evicted`` and other engines share that learner (``server/sharing.py``)."""
        if self.brains.pop(agent, None) is not None:
            self._costs.pop(agent, None)
            self.learners.send(agent, [Drop(agent, forget=not evicted)])

    async def _resident(self, agent: str) -> tuple[Brain, list[Log]]:
        """The brain, in memory or resumed from its checkpoint; ProtocolError if neither."""
        brain, logs = await self._in_memory(agent)
        return brain or self.get(agent), logs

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

    async def _in_memory(
        self, agent: str, checkpoint: Path | None = None
    ) -> tuple[Brain | None, list[Log]]:
        """The brain in memory; or, the first time its name is used since it was last in
        memory, resumed from its newest checkpoint (``checkpoint``, if given: LoadBrain's
        choice), never a fresh one while a checkpoint exists. None if it has none. A
        checkpoint that does not read is moved aside, and the logs say so."""
        brain = self.brains.get(agent)
        if brain is not None:
            return brain, []
        waiting = self._resuming.get(agent)
        if waiting is not None:  # another call is resuming it
            await waiting
            return self.brains.get(agent), []
        checkpoint = checkpoint or self.store.newest(agent)
        if checkpoint is None:
            return None, []
        done = self._resuming[agent] = asyncio.get_running_loop().create_future()
        try:
            return await self._resume(agent, checkpoint)
        finally:
            del self._resuming[agent]
            done.set_result(None)

    async def _resume(self, agent: str, checkpoint) -> tuple[Brain | None, list[Log]]:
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
            )
            brain.resume(stored.meta)
        except OverLimits as error:  # whole, trained above a limit lowered since: keep it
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
        if len(self.brains) >= self.limits.max_brains:
            await self._evict_one()
        # No await from the checks to the brain's place in memory: the budgets hold on every
        # path into it. A refusal keeps the checkpoint; a later call may find room.
        cost = self._check_new(
            agent, brain.hp, brain.obs_width, brain.frame_shape, "resume (its checkpoint is kept)"
        )
        brain.snapshot = stored.snapshot
        self.brains[agent] = brain
        self._costs[agent] = cost
        self._flush(brain)
        note = Note(
            "info",
            f"brain '{agent}' resumed from its checkpoint of {brain.saved_at} (Step "
            f"{brain.step}, ModelVersion {brain.model_version}): {checkpoint}",
        )
        return brain, [self._log(agent, note)]

    def _aside(self, agent: str, checkpoint, problem: str) -> Log:
        aside = self.store.move_aside(agent, checkpoint)
        note = Note(
            "warning",
            f"brain '{agent}': its checkpoint did not read ({problem}); it was moved aside to "
            f"{aside}, and the brain starts afresh",
        )
        return self._log(agent, note)

    async def _evict_one(self) -> None:
        """Make room for a brain past --max-brains: save the least recently used brain that no
        connected client drives, then let it leave memory (its next call brings it back).
        Nothing, if every brain is driven (the caller's checks then refuse the new one).

        It leaves only once a checkpoint holds all it acknowledged (a call that came during
        its save is saved again) and only if it is still idle then; a brain being evicted is
        not another eviction's pick, so two new names make room with two brains."""
        idle = [
            b
            for name, b in self.brains.items()
            if not self.driven(name) and b.failed is None and name not in self._evicting
        ]
        if not idle:
            return
        brain = min(idle, key=lambda b: b.last_used)
        self._evicting.add(brain.name)
        try:
            for _ in range(EVICTION_SAVES):
                try:
                    pending = self.store.in_flight(brain.name) or self._save(brain)
                except StateFull as error:
                    log.warning("brain '%s' stays in memory: %s", brain.name, error)
                    return
                answer = await asyncio.wait_for(asyncio.shield(pending.done), SAVE_TIMEOUT_S)
                if (
                    not isinstance(answer, Saved)
                    or self.brains.get(brain.name) is not brain
                    or self.driven(brain.name)
                ):
                    return  # not saved, gone meanwhile, or driven again: it stays
                if not brain.unsaved and self.store.in_flight(brain.name) is None:
                    self._forget(brain.name, evicted=True)
                    log.info("brain '%s' evicted to %s to make room", brain.name, answer.checkpoint)
                    return
            log.info("brain '%s' stays in memory: it changed during each of its saves", brain.name)
        finally:
            self._evicting.discard(brain.name)

    def _next_generation(self) -> int:
        return next(self._generations)

    async def status(self, agent: str | None, clients: dict[str, int]) -> list[BrainStatus]:
        brains = [(await self._resident(agent))[0]] if agent is not None else self.brains.values()
        return [
            b.status(
                clients.get(b.name, 0),
                self._costs[b.name].memory_bytes,
                self.learners.place(b.name),
                self.store.in_flight(b.name) is not None,
            )
            for b in brains
        ]

    def brains_on(self, index: int) -> int:
        return sum(1 for name in self.brains if self.learners.place(name) == index)

    def get(self, agent: str) -> Brain:
        brain = self.brains.get(agent)
        if brain is None:
            known = ", ".join(sorted(self.brains)[:10]) or "none yet"
            raise ProtocolError.single(
                "Agent",
                f"no brain named '{agent}' (known: {known}); CallLearningEngine creates one",
            )
        return brain

    def unknown_keys(self, agent: str | None, keys: tuple[str, ...]) -> list[Log]:
        """A warning naming keys nobody knows, once per agent (once per engine without one).

        Bounded, whatever clients send: keys come cut to a bounded length (``shown_key``),
        a warning names at most MAX_NAMED_UNKNOWN_KEYS, and each agent remembers at most
        MAX_REMEMBERED_UNKNOWN_KEYS; past that its unknown keys are no longer reported.
        """
        if not keys:
            return []
        brain = self.brains.get(agent) if agent is not None else None
        reported = brain.reported_unknown if brain else self._reported_unknown
        if len(reported) >= MAX_REMEMBERED_UNKNOWN_KEYS:
            return []
        new = list(dict.fromkeys(k for k in keys if k not in reported))
        if not new:
            return []
        room = MAX_REMEMBERED_UNKNOWN_KEYS - len(reported)
        reported.update(new[:room])
        named = ", ".join(new[:MAX_NAMED_UNKNOWN_KEYS])
        if len(new) > MAX_NAMED_UNKNOWN_KEYS:
            named += f" and {len(new) - MAX_NAMED_UNKNOWN_KEYS} more"
        where = f"for brain '{agent}'" if brain else "in an engine-wide request"
        last = (
            f"; that makes {MAX_REMEMBERED_UNKNOWN_KEYS}, and no more will be reported here"
            if len(reported) >= MAX_REMEMBERED_UNKNOWN_KEYS
            else ""
        )
        message = (
            f"unknown keys ignored {where}: {named} (reported once{last}; see "
            "docs/PROTOCOL.md for the keys)"
        )
        log.warning("%s", message)
        return [Log(level="warning", message=message, agent=agent if brain else None)]

    def _log(self, agent: str, note: Note) -> Log:
        log.log(logging.WARNING if note.level == "warning" else logging.INFO, "%s", note.message)
        return Log(level=note.level, message=note.message, agent=agent)


def checkpoint_bound(cost: budget.Cost, with_buffer: bool) -> int:
    """The most bytes a brain's checkpoint holds: its weights as it answers (1x), its online
    and target networks and Adam's two moments (4x), float32; and its whole replay buffer."""
    return 20 * cost.parameters + (cost.replay_bytes if with_buffer else 0)


def _continues(brain: Brain | None, hp: Hyperparameters, previous, width: int) -> bool:
    """Whether a call's old observation is the brain's last one, under the same encoding:
    the features the last call encoded for it are then this call's old features."""
    return (
        brain is not None
        and hp is brain.hp
        and len(brain.newest_features) == width
        and previous == brain.last_observations
    )


def _check_finite(*features: np.ndarray | None) -> None:
    """The last guard before a buffer: validation keeps inputs within 1e9, so this never
    refuses what the checks let through, unless they have a hole. (A sum of such values
    cannot overflow, and is not finite exactly when one of them is not: one pass.)"""
    for array in features:
        if array is not None and not math.isfinite(array.sum()):
            raise ProtocolError.single(
                "Observations", "encodes to values that are not finite: nothing was stored"
            )


def _behind_note(agent: str, queue_bytes: int) -> Note:
    return Note(
        "warning",
        f"brain '{agent}': its training process is too far behind ({queue_bytes} bytes "
        "wait for it, --trainer-queue-bytes): transitions are answered but not stored until "
        "it catches up (TransitionsDropped counts them)",
    )


def _describe_new(brain: Brain) -> str:
    hp = brain.hp
    if brain.frame_shape is None:
        sees = f"observation width {brain.obs_width} ({hp.obs_encoding.value})"
    else:
        core = "convolutions" if uses_convolutions(hp) else "flattened, no convolutions"
        sees = (
            f"frames {frame_text(brain.frame_shape, brain.obs_width)}, {hp.frame_stack} "
            f"stacked ({core})"
        )
    return (
        f"new brain '{brain.name}': {hp.layers} x {hp.nodes} {hp.activation.upper()} -> "
        f"{hp.max_actions} actions, {sees}, buffer {hp.buffer_size}, batch {hp.batch_size}, "
        f"{hp.epochs} epochs, lr {hp.learning_rate}, gamma {hp.gamma}"
    )


NO_PREVIOUS_VECTOR = FieldProblem(
    field="PreviousVectorObservations",
    problem="is needed where PreviousObservations starts an episode's stack: the engine has no "
    "VectorObservations for that frame",
)


def _same_size(a: Frame, b: Frame) -> bool:
    return a.pixels.shape == b.pixels.shape and len(a.vector) == len(b.vector)


def _frame_text(frame: Frame) -> str:
    return frame_text(frame.pixels.shape, len(frame.vector))


def _pair_problems(previous: Frame, new: Frame) -> list[FieldProblem]:
    """The two frames of one transition must be of one size."""
    if previous.pixels.shape != new.pixels.shape:
        return [
            FieldProblem(
                field="PreviousObservations",
                problem=f"is a frame of {frame_text(previous.pixels.shape)} but Observations "
                f"is {frame_text(new.pixels.shape)}: they must match",
            )
        ]
    if len(previous.vector) != len(new.vector):
        return [
            FieldProblem(
                field="PreviousVectorObservations",
                problem=f"has {len(previous.vector)} numbers but VectorObservations has "
                f"{len(new.vector)}: they must match",
            )
        ]
    return []


def _core_problems(hp: Hyperparameters, frame_shape: tuple[int, int, int]) -> list[FieldProblem]:
    """Convolutions need frames of at least 3 x 3."""
    if not uses_convolutions(hp):
        return []
    try:
        convspec.conv_layers(*frame_shape[1:])
    except ValueError as error:
        field = "Core" if hp.core is Core.CNN else "ObsShape"
        return [FieldProblem(field=field, problem=str(error))]
    return []


def _rebuilds_frames(old: Hyperparameters, new: Hyperparameters) -> bool:
    """Whether going from ``old`` to ``new`` changes how frames are read (a rebuild)."""
    keys = ("obs_resize", "obs_grayscale", "frame_stack", "core")
    return any(getattr(old, key) != getattr(new, key) for key in keys)
