"""The brain registry: agent names to brains, creation, limits, and the calls the app makes.

This is the seam between the socket layer and learning: the app hands it validated
``protocol`` models and gets ``protocol`` models back. Its calls are async so a learner can
later live elsewhere (another process, a GPU box) without the handlers changing.
"""

import logging
import zlib
from dataclasses import dataclass

import torch

from protocol.hyperparameters import DEFAULT_HYPERPARAMETERS, resolve_hyperparameters
from protocol.inbound import CallLearningEngine, Decoded, Predict, check_transition
from protocol.limits import Limits
from protocol.outbound import BrainStatus, Log, Prediction
from protocol.wire import ProtocolError
from server.brain import Brain
from server.encoding import observation_width
from server.worker import TrainingWorker

log = logging.getLogger("neurostudio.registry")


@dataclass(frozen=True)
class Observed:
    """The answer to one transition: the prediction and what the game should be told."""

    prediction: Prediction
    logs: list[Log]


class BrainRegistry:
    def __init__(self, limits: Limits, device: torch.device, worker: TrainingWorker, seed: int):
        self.limits = limits
        self.device = device
        self.worker = worker
        self.seed = seed
        self.brains: dict[str, Brain] = {}
        self.transitions = 0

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
        logs += self._unknown_keys(brain, decoded.unknown_keys)
        self.transitions += 1
        if brain.ready_to_train():
            self.worker.schedule(brain)
        prediction = brain.predict(call.observations, call.action_selected)
        return Observed(prediction, logs)

    async def predict(self, decoded: Decoded) -> Observed:
        request: Predict = decoded.message
        brain = self.get(request.agent)
        check_transition(request, brain.hp, self.limits)
        brain.check_observation(request.observations)
        logs = self._unknown_keys(brain, decoded.unknown_keys)
        return Observed(brain.predict(request.observations, request.last_action), logs)

    async def reset(self, agent: str) -> Log:
        brain = self.get(agent)
        self.worker.forget(brain)
        brain.reset()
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
        brain = Brain(name, hp, obs_width, self.device, seed)
        self.brains[name] = brain
        log.info("%s", _describe_new(brain))
        return brain

    def _unknown_keys(self, brain: Brain, keys: tuple[str, ...]) -> list[Log]:
        new = [k for k in keys if k not in brain.reported_unknown]
        if not new:
            return []
        brain.reported_unknown.update(new)
        message = (
            f"unknown keys ignored for brain '{brain.name}': {', '.join(new)} "
            "(reported once per agent; see docs/PROTOCOL.md for the keys)"
        )
        log.warning("%s", message)
        return [Log(level="warning", message=message, agent=brain.name)]


def _describe_new(brain: Brain) -> str:
    hp = brain.hp
    return (
        f"new brain '{brain.name}': {hp.layers} x {hp.nodes} ReLU -> {hp.max_actions} actions, "
        f"observation width {brain.learner.obs_width} ({hp.obs_encoding.value}), "
        f"buffer {hp.buffer_size}, batch {hp.batch_size}, {hp.epochs} epochs, "
        f"lr {hp.learning_rate}, gamma {hp.gamma}"
    )
