"""The brain registry: agent names to brains, creation, limits, and the calls the app makes.

This is the seam between the socket layer and learning: the app hands it validated
``protocol`` models and gets ``protocol`` models back. Its calls are async so a learner can
later live elsewhere (another process, a GPU box) without the handlers changing.
"""

import logging
import zlib
from collections.abc import Callable
from dataclasses import dataclass

from protocol.hyperparameters import DEFAULT_HYPERPARAMETERS, resolve_hyperparameters
from protocol.inbound import CallLearningEngine, Decoded, Predict, check_transition
from protocol.limits import Limits
from protocol.outbound import BrainStatus, Log, Loss, Prediction
from protocol.wire import ProtocolError
from server.brain import Brain
from server.encoding import observation_width

log = logging.getLogger("neurostudio.registry")

MAX_REMEMBERED_UNKNOWN_KEYS = 256


@dataclass(frozen=True)
class Observed:
    """The answer to one transition: the prediction and what the game should be told."""

    prediction: Prediction
    logs: list[Log]


class BrainRegistry:
    """``send`` delivers a batch of messages to the trainer (``server/trainer.py`` lists them)."""

    def __init__(self, limits: Limits, send: Callable[[list[tuple]], None], seed: int):
        self.limits = limits
        self.send = send
        self.seed = seed
        self.brains: dict[str, Brain] = {}
        self.transitions = 0
        self.train_rounds = 0
        self._reported_unknown: set[str] = set()

    async def observe(self, decoded: Decoded) -> Observed:
        """Validate a CallLearningEngine against its brain, store it, schedule training, answer."""
        call: CallLearningEngine = decoded.message
        brain = self.brains.get(call.agent)
        current = brain.hp if brain else DEFAULT_HYPERPARAMETERS
        hp = resolve_hyperparameters(current, decoded.hyperparameters, self.limits)
        check_transition(call, hp, self.limits, brain.last_observations if brain else None)
        logs = []
        if brain is None:
            brain = self._create(call.agent, hp, observation_width(call.observations, hp))
            logs.append(Log(level="info", message=_describe_new(brain), agent=brain.name))
        for note in brain.observe(call, hp):
            log.log(logging.WARNING if note.level == "warning" else logging.INFO, note.message)
            logs.append(Log(level=note.level, message=note.message, agent=brain.name))
        logs += self.unknown_keys(brain.name, decoded.unknown_keys)
        self.transitions += 1
        if brain.ready_to_train():
            for _ in range(brain.rounds_due()):
                self._schedule(brain)
        self._flush(brain)
        prediction = brain.explore(
            brain.predict_features(brain.newest_features, call.action_selected)
        )
        return Observed(prediction, logs)

    def _schedule(self, brain: Brain) -> None:
        """One more round is due, unless the brain's backlog is full (then it is skipped)."""
        if brain.pending_rounds >= self.limits.max_pending_rounds:
            brain.rounds_skipped += 1
            return
        brain.pending_rounds += 1
        brain.messages.append(("train", brain.name, brain.generation))

    def _flush(self, brain: Brain) -> None:
        """Everything this call has for the trainer, in one write."""
        if brain.messages:
            self.send(brain.messages)
            brain.messages = []

    def trainer_answered(self, message: tuple) -> tuple[Brain, Loss | str] | None:
        """Apply one trainer answer. Returns what the brain's clients should hear, if any."""
        kind, *rest = message
        brain = self.brains.get(rest[0]) if rest else None
        if brain is None:
            return None
        if kind == "failed":
            _, generation, problem, owed = rest
            return (brain, problem) if brain.round_failed(generation, owed) else None
        _, generation, *outcome = rest
        result = brain.round_done(generation, outcome[0] if kind == "round" else None)
        if result is None:
            return None
        self.train_rounds += 1
        return brain, result

    async def predict(self, decoded: Decoded) -> Observed:
        request: Predict = decoded.message
        brain = self.get(request.agent)
        check_transition(request, brain.hp, self.limits)
        brain.check_observation(request.observations)
        logs = self.unknown_keys(brain.name, decoded.unknown_keys)
        return Observed(brain.predict(request.observations, request.last_action), logs)

    async def reset(self, agent: str) -> Log:
        brain = self.get(agent)
        brain.reset()
        self._flush(brain)
        log.info("brain '%s' reset", agent)
        return Log(
            level="info",
            message=f"brain '{agent}' reset: fresh weights, empty replay buffer, counters at 0",
            agent=agent,
        )

    async def status(self, agent: str | None, clients: dict[str, int]) -> list[BrainStatus]:
        brains = [self.get(agent)] if agent is not None else list(self.brains.values())
        return [b.status(clients.get(b.name, 0)) for b in brains]

    def get(self, agent: str) -> Brain:
        brain = self.brains.get(agent)
        if brain is None:
            known = ", ".join(sorted(self.brains)[:10]) or "none yet"
            raise ProtocolError.single(
                "Agent",
                f"no brain named '{agent}' (known: {known}); CallLearningEngine creates one",
            )
        return brain

    def _create(self, name: str, hp, obs_width: int) -> Brain:
        if len(self.brains) >= self.limits.max_brains:
            raise ProtocolError.single(
                "Agent",
                f"cannot create brain '{name}': this engine holds its limit of "
                f"{self.limits.max_brains} brains (--max-brains)",
            )
        # A per-name seed: the same engine seed gives each agent the same first weights.
        seed = zlib.crc32(f"{self.seed}:{name}".encode())
        brain = Brain(name, hp, obs_width, seed)
        self.brains[name] = brain
        log.info("%s", _describe_new(brain))
        return brain

    def unknown_keys(self, agent: str | None, keys: tuple[str, ...]) -> list[Log]:
        """A warning naming keys nobody knows, once per agent (once per engine without one)."""
        brain = self.brains.get(agent) if agent is not None else None
        reported = brain.reported_unknown if brain else self._reported_unknown
        new = [k for k in keys if k not in reported]
        if not new:
            return []
        if len(reported) < MAX_REMEMBERED_UNKNOWN_KEYS:  # bounded, whatever clients send
            reported.update(new)
        where = f"for brain '{agent}'" if brain else "in an engine-wide request"
        message = (
            f"unknown keys ignored {where}: {', '.join(new)} "
            "(reported once; see docs/PROTOCOL.md for the keys)"
        )
        log.warning("%s", message)
        return [Log(level="warning", message=message, agent=agent if brain else None)]


def _describe_new(brain: Brain) -> str:
    hp = brain.hp
    return (
        f"new brain '{brain.name}': {hp.layers} x {hp.nodes} {hp.activation.upper()} -> "
        f"{hp.max_actions} actions, "
        f"observation width {brain.obs_width} ({hp.obs_encoding.value}), "
        f"buffer {hp.buffer_size}, batch {hp.batch_size}, {hp.epochs} epochs, "
        f"lr {hp.learning_rate}, gamma {hp.gamma}"
    )
