"""The brain registry: the map of agent names to brains, and what a call's content makes of
them. Whether a brain is in memory, on disk, being resumed or saved, and what a training
process's answers change, is its life's (``server/brains/lifecycle.py``), which this map is lent to.

This is the seam between the socket layer and learning: the app hands it validated
``protocol`` models and gets ``protocol`` models back. Its calls are async so a learner can
later live elsewhere (another process, a GPU box) without the handlers changing.

A CallLearningEngine is resolved whole before anything changes: its hyperparameters, its
effective old observation (the remembered one too), both observations encoded under the
hyperparameters that will apply, and every budget. A call that any check refuses has
rebuilt, resized and stored nothing.
"""

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from protocol.hyperparameters import (
    DEFAULT_HYPERPARAMETERS,
    Algorithm,
    Core,
    Hyperparameters,
    foreign_keys,
    resolve_hyperparameters,
)
from protocol.inbound import (
    CallLearningEngine,
    Decoded,
    Predict,
    action_problems,
    check_predict,
    continuous_problems,
    image_demonstration_problems,
    raise_if,
    resolve_previous,
)
from protocol.limits import Limits, flag_of
from protocol.outbound import BrainStatus, Log, Prediction
from protocol.wire import FieldProblem, ProtocolError, WireModel
from server.brains import images
from server.brains.brain import Brain, Note
from server.brains.images import Preprocessing
from server.brains.instances import Trajectory
from server.brains.lifecycle import Learners, Lifecycle, Phase, describe_new, log_note
from server.brains.lockstep import Holds
from server.common import convspec
from server.common.encoding import observation_features, observation_width, uses_convolutions
from server.common.frames import Frame, frame_text
from server.common.messages import RoundFailed, ToEngine, Trained, Untrained
from server.storage.store import BrainStore

log = logging.getLogger("neurostudio.registry")
ROUND_ANSWERS = (Trained, Untrained, RoundFailed)  # what answers a round a brain asked for
PAYS = frozenset({Phase.RESIDENT, Phase.SAVING})  # phases in which owed rounds are asked for

MAX_REMEMBERED_UNKNOWN_KEYS = 32  # per agent: past it, unknown keys are no longer reported
MAX_NAMED_UNKNOWN_KEYS = 10  # per warning


@dataclass(frozen=True)
class Observed:
    """The answer to one transition: the prediction and what the game should be told."""

    prediction: Prediction
    logs: list[Log]


class BrainRegistry:
    """``notify(agent, payload)`` tells the clients of ``agent`` (a Loss or a Log), later;
    ``store`` keeps the brains on disk (``server/storage/store.py``); ``lives`` moves them between
    memory and disk, and takes the training processes' answers."""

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
        journal_to_disk: bool = False,
    ):
        if not limits.memory_budget:
            raise ValueError(
                "a memory budget of 0 means 'resolve me': EngineSettings.effective_limits"
            )
        self.limits = limits
        self.learners = learners
        self.queue_bytes = queue_bytes
        self.brains: dict[str, Brain] = {}
        self.transitions = 0
        self._reported_unknown: set[str] = set()
        self.store = store
        self.lives = Lifecycle(
            self.brains, limits, learners, store, seed, notify, driven, journal, journal_to_disk
        )
        self.holds = Holds(self.brains)  # answers that Lockstep holds for training

    def trainer_answered(self, messages: list[ToEngine]) -> None:
        """A training process's answers: applied, rounds still owed asked for where none is
        pending now, and the answers they caught up released."""
        self.lives.trainer_answered(messages)
        if not self.lives.frozen:  # a stop has begun: nothing more is asked of training
            for agent in dict.fromkeys(m.agent for m in messages if isinstance(m, ROUND_ANSWERS)):
                brain = self.brains.get(agent)
                if brain is None or not brain.owes_while_idle:
                    continue  # nearly always: only a game that outran training and stopped
                # Not while it is being evicted (it is idle and leaving), failed, or its
                # learner's queue is over its bound.
                if not brain.behind and self.lives.phase(agent) in PAYS:
                    brain.pay_owed(self._most_batches(brain))
                    self.lives.flush(brain)
        self.holds.settle()

    def trainer_lost(self, index: int, reason: str) -> None:
        self.lives.trainer_lost(index, reason)
        self.holds.settle()

    # -- transitions ----------------------------------------------------------------------

    async def observe(self, decoded: Decoded, stream: str = "") -> Observed:
        """Resolve and check a CallLearningEngine whole; then store it, schedule training, and
        answer. ``stream``: the connection, the NPC a call naming no Instance is about."""
        call: CallLearningEngine = decoded.message
        instance = call.instance or stream
        given = decoded.hyperparameters
        # Images are decoded first, off the loop where that is costly, and under the
        # preprocessing the brain has now: checked again below, with no await in between.
        decoded_frames = await self._decode_frames(call, given) if call.obs_format else None
        brain, logs = await self.lives.for_call(call.agent)
        # Read only, until the call is checked whole: a refused call touches no NPC's episode.
        held = brain.instances.find(instance) if brain is not None else None
        resent = brain is not None and given == brain.given
        if resent:
            hp = brain.hp  # blueprints resend the same values on every call
        else:
            current = brain.hp if brain else DEFAULT_HYPERPARAMETERS
            hp = resolve_hyperparameters(current, given, self.limits)
        frame_shape = frames = None
        if decoded_frames is None:
            previous = resolve_previous(
                call, hp, self.limits, held.last_observations if held else None
            )
            width = observation_width(call.observations, hp)
            new = observation_features(call.observations, hp)
            if previous is None:
                old = None
            elif _continues(brain, held, hp, previous, width):
                old = held.features  # encoded (and checked) by the NPC's last call
            else:
                old = observation_features(previous, hp)
            _check_finite(new, old)
        else:
            frames = self._frames_under(call, hp, decoded_frames, brain, held)
            width, frame_shape = len(frames[1].vector), frames[1].pixels.shape
        cost = None
        if brain is None:
            cost = self.lives.check_new(
                call.agent, hp, width, frame_shape, demos=call.demonstration
            )
        elif (
            width != brain.obs_width
            or frame_shape != brain.frame_shape
            or (hp is not brain.hp and hp != brain.hp)
            or (call.demonstration and not brain.demonstrations)  # its store is counted now
        ):
            cost = self.lives.check_change(brain, hp, width, frame_shape, call.demonstration)
        self.lives.refuse_if_stopping()
        # Everything is checked: from here on, state changes (with no await until the answer).
        if brain is None:
            brain = self.lives.create(call.agent, hp, width, frame_shape, cost)
            logs.append(Log(level="info", message=describe_new(brain), agent=brain.name))
        else:
            for note in brain.apply(hp, width, frame_shape):
                logs.append(log_note(brain.name, note))
        if not resent:  # remembered to skip resolving the same keys next time; not if a value
            # is long text (a valid number padded with spaces), so no brain keeps a client's bulk
            brain.given = given if all(len(str(v)) <= 64 for v in given.values()) else None
        if cost is not None:
            self.lives.costs[brain.name] = cost
        keep = self.learners.queued_bytes(brain.name) <= self.queue_bytes
        if not keep and not brain.behind:  # said once each time it falls behind
            logs.append(log_note(brain.name, _behind_note(brain.name, self.queue_bytes)))
        brain.behind = not keep
        trajectory, forgotten = brain.trajectory(instance, named=call.instance is not None)
        if forgotten and not brain.said_instances_full:  # once per brain in memory
            brain.said_instances_full = True
            logs.append(log_note(brain.name, _instances_note(brain.name, self.limits)))
        if (
            brain.hp.algorithm is Algorithm.PPO
            and not brain.said_departures
            and not call.demonstration  # a teacher's move is no departure: it is imitated
            and brain.departed(call, trajectory)
        ):
            brain.said_departures = True
            logs.append(log_note(brain.name, _departure_note(brain.name, call, trajectory)))
        if frames is None:
            stored = brain.observe(call, trajectory, old, new, keep)
        else:
            stored = brain.observe_frames(call, trajectory, *frames, keep)
        logs += self.unknown_keys(brain.name, decoded.unknown_keys)
        if not resent:
            logs += _foreign_keys_ignored(brain, given)
        if stored:
            self.transitions += 1
            if keep and brain.ready_to_train():
                most_batches = self._most_batches(brain)
                for _ in range(brain.rounds_due()):
                    brain.schedule(self.limits.max_pending_rounds, most_batches)
        self.lives.flush(brain)
        brain.last_used = time.monotonic()
        features, lockstep = brain.newest_features, brain.hp.lockstep
        waited = 0.0
        if lockstep:  # another call of the brain may come meanwhile: this one's state is kept
            bound = self.limits.lockstep_wait_ms / 1000
            waited = await self.holds.until_caught_up(brain, lockstep, bound)
        if waited and len(features) != len(brain.newest_features):
            # Another call rebuilt the brain for observations of another width meanwhile:
            # this state cannot go through its network; its newest state's answer goes.
            features = brain.newest_features
        prediction = brain.answer(features, call.action_selected or 0, trajectory, instance)
        if waited:
            behind = self.holds.behind(brain, lockstep)
            update = {"waited_ms": round(waited * 1000, 3), "training_behind": behind}
            prediction = prediction.model_copy(update=update)
        return Observed(prediction, logs)

    def forget_stream(self, stream: str) -> None:
        """A connection went away: the NPCs that were its own (their calls named no Instance)
        end their episodes, their n-step chains stored."""
        for brain in self.brains.values():
            if brain.instances.find(stream) is not None:
                brain.forget_instance(stream)
                self.lives.flush(brain)

    def _most_batches(self, brain: Brain) -> int:
        """The most batches one round of ``brain`` may draw when rounds were owed: the limit,
        and no more than its round cost allows (a folded round must not hold the trainer
        longer than MaxRoundCost lets any round)."""
        cost = self.lives.costs.get(brain.name)
        within = self.limits.max_round_cost // cost.round_cost if cost else 1
        return max(1, min(self.limits.max_folded_batches, within))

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
        self,
        call: CallLearningEngine,
        hp: Hyperparameters,
        decoded: tuple,
        brain: Brain | None,
        trajectory: Trajectory | None,
    ) -> tuple[Frame | None, Frame]:
        """An image call's (previous, new) frames under ``hp``, checked against each other and
        against the episode its NPC is in (``trajectory``, None on its first call).
        ProtocolError naming each field that does not."""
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
        history = trajectory.history if trajectory is not None else None
        held = history.newest if history is not None else None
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
        stores = previous is not None or held is not None  # else the call starts an episode
        problems += continuous_problems(call, hp, stores)
        problems += image_demonstration_problems(call)
        if problems:
            names = ", ".join(p.field for p in problems)
            raise ProtocolError(f"bad CallLearningEngine payload: {names}", problems)
        return previous, new

    def _decode_now(self, call, data: bytes, field: str, hp: Hyperparameters) -> np.ndarray:
        preprocessing = Preprocessing(hp.obs_resize, hp.obs_grayscale)
        return images.decode(
            data, field, call.obs_format, call.obs_shape, preprocessing, self.limits
        )

    async def predict(self, decoded: Decoded, stream: str = "") -> Observed:
        """Predict; its Instance, else ``stream`` (the connection), keeps an image brain's
        frames of its own."""
        request: Predict = decoded.message
        stream = request.instance or stream
        if request.obs_format is not None:
            decoded_frames = await self._decode_frames(request, {})
        brain, logs = await self.lives.resident(request.agent)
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

    async def status(self, agent: str | None, clients: dict[str, int]) -> list[BrainStatus]:
        brains = (
            [(await self.lives.resident(agent))[0]] if agent is not None else self.brains.values()
        )
        return [
            b.status(
                clients.get(b.name, 0),
                self.lives.costs[b.name].memory_bytes,
                self.learners.place(b.name),
                self.store.in_flight(b.name) is not None,
            )
            for b in brains
        ]

    def brains_on(self, index: int) -> int:
        return sum(1 for name in self.brains if self.learners.place(name) == index)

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


def _continues(
    brain: Brain | None, trajectory: Trajectory | None, hp: Hyperparameters, previous, width: int
) -> bool:
    """Whether a call's old observation is its NPC's last one, under the same encoding: the
    features its last call encoded for it are then this call's old features."""
    return (
        trajectory is not None
        and hp is brain.hp
        and len(trajectory.features) == width
        and previous == trajectory.last_observations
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


def _foreign_keys_ignored(brain: Brain, given: dict) -> list[Log]:
    """Keys of another algorithm, sent at their defaults (a client that echoes the engine's
    Defaults): let through, and said once per key per brain, never silently ignored."""
    new = [k for k in foreign_keys(brain.hp, given) if k not in brain.reported_foreign]
    if not new:
        return []
    brain.reported_foreign.update(new)
    algorithm = brain.hp.algorithm.value
    message = (
        f"brain '{brain.name}' (Algorithm {algorithm}) ignores {', '.join(new)}: keys of "
        "another algorithm, sent at their defaults (with another value they are refused; "
        "said once)"
    )
    return [Log(level="info", message=message, agent=brain.name)]


def _departure_note(agent: str, call: CallLearningEngine, trajectory: Trajectory) -> Note:
    if trajectory.answered is not None and call.action_selected != trajectory.answered:
        what = f"action {trajectory.answered} and the game played {call.action_selected}"
    else:
        proposed = ", ".join(f"{v:.4g}" for v in trajectory.answered_values or ())
        played = ", ".join(f"{v:.4g}" for v in call.continuous_action_selected or ())
        what = f"continuous actions [{proposed}] and the game played [{played}]"
    return Note(
        "info",
        f"brain '{agent}' (PPO) proposed {what}: a PPO brain learns from the action played "
        "as if its policy had drawn it (the update weighs it by its probability under the "
        "policy, and ClipRange bounds how far one such step moves it). A few departures (a "
        "scripted override) cost little; a game that explores on its own makes the update "
        "off-policy and slows learning: play the proposed answer, which is already drawn "
        "from the policy (said once)",
    )


def _instances_note(agent: str, limits: Limits) -> Note:
    return Note(
        "warning",
        f"brain '{agent}' is driven by more than {limits.max_instances} NPCs (Instance values, "
        f"or connections that name none; {flag_of('max_instances')}): the one unheard from "
        "longest was forgotten, and its next call starts an episode (said once)",
    )


def _behind_note(agent: str, queue_bytes: int) -> Note:
    return Note(
        "warning",
        f"brain '{agent}': its training process is too far behind ({queue_bytes} bytes "
        "wait for it, --trainer-queue-bytes): transitions are answered but not stored until "
        "it catches up (TransitionsDropped counts them)",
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
