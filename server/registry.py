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

import itertools
import logging
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from protocol.hyperparameters import (
    DEFAULT_HYPERPARAMETERS,
    Hyperparameters,
    resolve_hyperparameters,
)
from protocol.inbound import CallLearningEngine, Decoded, Predict, check_predict, resolve_previous
from protocol.limits import Limits
from protocol.outbound import BrainStatus, Log, Prediction
from protocol.wire import ProtocolError, WireModel
from server import budget
from server.brain import Brain, Note
from server.encoding import observation_features, observation_width
from server.messages import (
    BrainFailed,
    Created,
    Drop,
    RoundFailed,
    ToEngine,
    ToLearner,
    Trained,
    Untrained,
)

log = logging.getLogger("neurostudio.registry")

MAX_REMEMBERED_UNKNOWN_KEYS = 32  # per agent: past it, unknown keys are no longer reported
MAX_NAMED_UNKNOWN_KEYS = 10  # per warning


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
    """``notify(agent, payload)`` tells the clients of ``agent`` (a Loss or a Log), later."""

    def __init__(
        self,
        limits: Limits,
        learners: Learners,
        seed: int,
        queue_bytes: int,
        notify: Callable[[str, WireModel], None],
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

    # -- transitions ----------------------------------------------------------------------

    async def observe(self, decoded: Decoded) -> Observed:
        """Resolve and check a CallLearningEngine whole; then store it, schedule training, and
        answer."""
        call: CallLearningEngine = decoded.message
        brain = self.brains.get(call.agent)
        given = decoded.hyperparameters
        resent = brain is not None and given == brain.given
        if resent:
            hp = brain.hp  # blueprints resend the same values on every call
        else:
            current = brain.hp if brain else DEFAULT_HYPERPARAMETERS
            hp = resolve_hyperparameters(current, given, self.limits)
        previous = resolve_previous(
            call, hp, self.limits, brain.last_observations if brain else None
        )
        width = observation_width(call.observations, hp)
        new = observation_features(call.observations, hp)
        old = None if previous is None else observation_features(previous, hp)
        _check_finite(new, old)
        cost = None
        if brain is None:
            cost = self._check_new(call.agent, hp, width)
        elif width != brain.obs_width or (hp is not brain.hp and hp != brain.hp):
            cost = self._check_change(brain, hp, width)
        # Everything is checked: from here on, state changes.
        logs: list[Log] = []
        if brain is None:
            brain = self._create(call.agent, hp, width)
            logs.append(Log(level="info", message=_describe_new(brain), agent=brain.name))
        else:
            for note in brain.apply(hp, width):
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
        brain.observe(call, old, new, keep)
        logs += self.unknown_keys(brain.name, decoded.unknown_keys)
        if previous is not None:
            self.transitions += 1
            if keep and brain.ready_to_train():
                for _ in range(brain.rounds_due()):
                    brain.schedule(self.limits.max_pending_rounds)
        self._flush(brain)
        prediction = brain.explore(brain.predict_features(new, call.action_selected))
        return Observed(prediction, logs)

    def _check_new(self, name: str, hp: Hyperparameters, width: int) -> budget.Cost:
        if len(self.brains) >= self.limits.max_brains:
            raise ProtocolError.single(
                "Agent",
                f"cannot create brain '{name}': this engine holds its limit of "
                f"{self.limits.max_brains} brains (--max-brains); DeleteBrain removes one",
            )
        return self._check_budgets(
            name, hp, width, hp.buffer_size, self.memory_used, len(self.brains)
        )

    def _check_change(self, brain: Brain, hp: Hyperparameters, width: int) -> budget.Cost:
        _, room = brain.plan(hp, width)
        others = self.memory_used - self._costs[brain.name].memory_bytes
        return self._check_budgets(brain.name, hp, width, room, others, len(self.brains) - 1)

    def _check_budgets(
        self, name: str, hp: Hyperparameters, width: int, room: int, others: int, count: int
    ) -> budget.Cost:
        """What the brain would cost; ProtocolError if that is over a budget. ``others``:
        what the ``count`` other brains hold."""
        cost = budget.cost_of(hp, width, room)
        budget.check_brain(name, cost, hp, width, self.limits)
        budget.check_engine(name, cost.memory_bytes, others, count, self.limits)
        return cost

    @property
    def memory_used(self) -> int:
        return sum(cost.memory_bytes for cost in self._costs.values())

    def _create(self, name: str, hp: Hyperparameters, width: int) -> Brain:
        # A per-name seed: the same engine seed gives each agent the same first weights.
        seed = zlib.crc32(f"{self.seed}:{name}".encode())
        brain = Brain(name, hp, width, seed, lambda: next(self._generations))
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
                if loss is not None:
                    self.train_rounds += 1
                return loss
            case Untrained():
                brain.untrained(message)
            case RoundFailed():
                return brain.round_failed(message)
            case BrainFailed():
                return brain.brain_failed(message)
        return None

    def trainer_lost(self, index: int, reason: str) -> None:
        """Training process ``index`` was lost: each brain it held asks its replacement for a
        learner from the weights it answers from, and its clients are told."""
        for brain in self.brains.values():
            if self.learners.place(brain.name) == index:
                self.notify(brain.name, self._log(brain.name, brain.restore(reason)))
                self._flush(brain)

    # -- the other events -----------------------------------------------------------------

    async def predict(self, decoded: Decoded) -> Observed:
        request: Predict = decoded.message
        brain = self.get(request.agent)
        check_predict(request, brain.hp, self.limits)
        brain.check_observation(request.observations)
        logs = self.unknown_keys(brain.name, decoded.unknown_keys)
        return Observed(brain.predict(request.observations, request.last_action), logs)

    async def reset(self, agent: str) -> Log:
        brain = self.get(agent)
        brain.reset()
        self._costs[agent] = budget.cost_of(brain.hp, brain.obs_width, brain.replay_room)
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

    async def delete(self, agent: str) -> Log:
        self.get(agent)
        del self.brains[agent]
        self._costs.pop(agent, None)
        self.learners.send(agent, [Drop(agent)])
        log.info("brain '%s' deleted", agent)
        return Log(
            level="info",
            message=f"brain '{agent}' deleted: its weights and replay buffer are gone; a "
            "CallLearningEngine with its name starts a new brain",
            agent=agent,
        )

    async def status(self, agent: str | None, clients: dict[str, int]) -> list[BrainStatus]:
        brains = [self.get(agent)] if agent is not None else list(self.brains.values())
        return [
            b.status(
                clients.get(b.name, 0),
                self._costs[b.name].memory_bytes,
                self.learners.place(b.name),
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


def _check_finite(*features: np.ndarray | None) -> None:
    """The last guard before a buffer: validation keeps inputs within 1e9, so this never
    refuses what the checks let through, unless they have a hole."""
    for array in features:
        if array is not None and not np.isfinite(array).all():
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
    return (
        f"new brain '{brain.name}': {hp.layers} x {hp.nodes} {hp.activation.upper()} -> "
        f"{hp.max_actions} actions, "
        f"observation width {brain.obs_width} ({hp.obs_encoding.value}), "
        f"buffer {hp.buffer_size}, batch {hp.batch_size}, {hp.epochs} epochs, "
        f"lr {hp.learning_rate}, gamma {hp.gamma}"
    )
