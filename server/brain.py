"""One agent's learner: encoder, replay buffer, Q-network, optimizer and counters.

Two threads touch a brain: the event loop (``observe``, ``predict``, hyperparameter changes)
and the training worker (``train_round``). The loop never waits for a round: it reads
``weights``, a NumPy snapshot the worker replaces whole after each round. A rebuild or reset
swaps in a new ``Learner``; a round that was running on the old one is thrown away.
"""

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from protocol.hyperparameters import Hyperparameters
from protocol.inbound import CallLearningEngine, Observation
from protocol.outbound import BrainStatus, Prediction
from protocol.wire import ProtocolError
from server import qnet
from server.encoding import action_width, encode_states, observation_features, observation_width
from server.replay import ReplayBuffer

# Which hyperparameters change the network itself (a rebuild), and which a running brain
# takes from its next round. Every Hyperparameters field is in exactly one of the two.
_REBUILT_BY = {
    "Layers": "layers",
    "Nodes": "nodes",
    "MaxActions": "max_actions",
    "Activation": "activation",
    "ObsEncoding": "obs_encoding",
    "ActionEncoding": "action_encoding",
}
_APPLIED_NEXT_ROUND = {
    "LearningRate": "learning_rate",
    "Gamma": "gamma",
    "BatchSize": "batch_size",
    "Epochs": "epochs",
    "BufferSize": "buffer_size",
    "ObsReducer": "obs_reducer",
    "PrioritizedReplay": "prioritized_replay",
    "PriorityAlpha": "priority_alpha",
    "PriorityBeta": "priority_beta",
}


class Note(NamedTuple):
    """Something the game should read in a ReceiveLog: level ``info`` or ``warning``."""

    level: str
    message: str


@dataclass(frozen=True)
class RoundResult:
    """What one training round did, for ``ReceiveLoss``."""

    loss: float
    epochs: int
    train_step: int
    model_version: int
    buffer_fill: int
    seconds: float


class Learner:
    """The part of a brain that a change of architecture replaces whole."""

    def __init__(self, hp: Hyperparameters, obs_width: int, device: torch.device, seed: int):
        self.obs_width = obs_width
        self.device = device
        self.buffer = ReplayBuffer(hp.buffer_size, obs_width)
        self.rng = np.random.default_rng(seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.net = qnet.build_q_network(
                obs_width + action_width(hp), hp.nodes, hp.layers, hp.max_actions, hp.activation
            ).to(device)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=hp.learning_rate)

    def sample(self, hp: Hyperparameters) -> tuple[qnet.TensorBatch, np.ndarray]:
        """A BatchSize sample, encoded, as tensors on the device; and where it came from."""
        alpha = hp.priority_alpha if hp.prioritized_replay else None
        drawn = self.buffer.sample(hp.batch_size, self.rng, alpha, hp.priority_beta)
        b = drawn.batch
        parts = (
            encode_states(b.obs, b.last_action, hp),
            b.action.astype(np.int64) - 1,
            b.reward,
            encode_states(b.next_obs, b.action, hp),
            b.done.astype(np.float32),
            drawn.weight,
        )
        tensors = qnet.TensorBatch(*(torch.from_numpy(p).to(self.device) for p in parts))
        return tensors, drawn.index


class Brain:
    """A named DQN brain. Exposes observe, predict, train_round, reset and status."""

    def __init__(
        self, name: str, hp: Hyperparameters, obs_width: int, device: torch.device, seed: int
    ):
        self.name = name
        self.hp = hp
        self.device = device
        self._seed = seed
        self._generation = 0
        self._publish = threading.Lock()  # a finished round and a rebuild never interleave
        self.step = 0
        self.train_step = 0
        self.model_version = 0
        self.last_loss: float | None = None
        self.pending_rounds = 0  # guarded by the training worker's lock
        self.rounds_skipped = 0
        self.last_observations: Observation | None = None
        self.reported_unknown: set[str] = set()
        self._new_learner(obs_width)

    # -- the event loop's side ------------------------------------------------------------

    def observe(self, call: CallLearningEngine, hp: Hyperparameters) -> list[Note]:
        """Store a validated transition under ``hp``. Returns what the game should be told."""
        notes = self._apply(hp, observation_width(call.observations, hp))
        previous = call.previous_observations
        if previous is None:
            previous = self.last_observations
        self.learner.buffer.add(
            observation_features(previous, self.hp),
            call.last_action,
            call.action_selected,
            call.reward,
            observation_features(call.observations, self.hp),
            call.done,
        )
        self.step += 1
        # After an episode ends, nothing carries over: the next call must say where it starts.
        self.last_observations = None if call.done or call.truncated else call.observations
        return notes

    def check_observation(self, obs: Observation, field: str = "Observations") -> None:
        """Refuse an observation this brain's network cannot take."""
        width = observation_width(obs, self.hp)
        if width != self.learner.obs_width:
            raise ProtocolError.single(
                field,
                f"encodes to {width} inputs but brain '{self.name}' takes "
                f"{self.learner.obs_width} (send CallLearningEngine to change its shape)",
            )

    def predict(self, obs: Observation, last_action: int) -> Prediction:
        """Best action for state (obs, last_action) from the newest complete weights."""
        features = observation_features(obs, self.hp)[None, :]
        state = encode_states(features, np.array([last_action]), self.hp)
        q = qnet.q_values(self.weights, state)[0]
        return Prediction(
            agent=self.name,
            action=int(np.argmax(q)) + 1,
            q_values=q.tolist(),
            model_version=self.model_version,
            step=self.step,
            pending_rounds=self.pending_rounds,
        )

    def ready_to_train(self) -> bool:
        return len(self.learner.buffer) >= self.hp.batch_size

    def reset(self) -> None:
        """Fresh weights, empty buffer, counters at zero; same name and hyperparameters."""
        self._new_learner(self.learner.obs_width)
        self.step = self.train_step = self.model_version = self.rounds_skipped = 0
        self.last_loss = None
        self.last_observations = None

    def status(self, clients: int) -> BrainStatus:
        return BrainStatus(
            agent=self.name,
            step=self.step,
            train_step=self.train_step,
            model_version=self.model_version,
            last_loss=self.last_loss,
            buffer_fill=len(self.learner.buffer),
            pending_rounds=self.pending_rounds,
            rounds_skipped=self.rounds_skipped,
            clients=clients,
            observation_width=self.learner.obs_width,
            hyperparameters=self.hp,
        )

    def _apply(self, hp: Hyperparameters, obs_width: int) -> list[Note]:
        old = self.hp
        if hp == old and obs_width == self.learner.obs_width:
            return []
        rebuilt = [
            f"{key} {getattr(old, name)} -> {getattr(hp, name)}"
            for key, name in _REBUILT_BY.items()
            if getattr(old, name) != getattr(hp, name)
        ]
        if obs_width != self.learner.obs_width:
            rebuilt.append(f"observation width {self.learner.obs_width} -> {obs_width}")
        tuned = [
            f"{key} {getattr(old, name)} -> {getattr(hp, name)}"
            for key, name in _APPLIED_NEXT_ROUND.items()
            if getattr(old, name) != getattr(hp, name)
        ]
        self.hp = hp
        notes = []
        if rebuilt:
            dropped = len(self.learner.buffer)
            self._new_learner(obs_width)
            notes.append(
                Note(
                    "warning",
                    f"brain '{self.name}' rebuilt ({', '.join(rebuilt)}): new network with "
                    f"fresh weights and an empty replay buffer ({dropped} transitions dropped)",
                )
            )
        elif hp.buffer_size != old.buffer_size:
            self.learner.buffer.resize(hp.buffer_size)
        if tuned:
            notes.append(
                Note(
                    "info", f"brain '{self.name}': {', '.join(tuned)}, applied from the next round"
                )
            )
        return notes

    def _new_learner(self, obs_width: int) -> None:
        learner = Learner(self.hp, obs_width, self.device, self._seed + self._generation)
        weights = qnet.snapshot(learner.net)
        with self._publish:
            self._generation += 1
            self.learner, self.weights = learner, weights

    # -- the training worker's side -------------------------------------------------------

    def train_round(self, stopping: Callable[[], bool] = lambda: False) -> RoundResult | None:
        """One round: Epochs passes over one random BatchSize sample. None if nothing to do.

        Raises qnet.TrainingDiverged if the loss overflowed; nothing is published then.
        """
        learner, hp = self.learner, self.hp
        if len(learner.buffer) < hp.batch_size:
            return None
        started = time.perf_counter()
        for group in learner.optimizer.param_groups:
            group["lr"] = hp.learning_rate
        batch, index = learner.sample(hp)
        loss, td_error = qnet.train_round(
            learner.net, learner.optimizer, batch, hp.gamma, hp.epochs, stopping
        )
        if hp.prioritized_replay:
            learner.buffer.update_priorities(index, td_error)
        weights = qnet.snapshot(learner.net)
        with self._publish:
            if learner is not self.learner:
                return None  # rebuilt or reset while this round ran: its weights are stale
            self.weights = weights
            self.model_version += 1
            self.train_step += hp.epochs
            self.last_loss = loss
            return RoundResult(
                loss=loss,
                epochs=hp.epochs,
                train_step=self.train_step,
                model_version=self.model_version,
                buffer_fill=len(learner.buffer),
                seconds=time.perf_counter() - started,
            )


def warm_up(device: torch.device) -> None:
    """Build and train a throwaway brain once, so PyTorch's lazy set-up happens at start."""
    hp = Hyperparameters(batch_size=2, buffer_size=2, epochs=1)
    brain = Brain("warm-up", hp, 4, device, seed=0)
    for _ in range(2):
        call = CallLearningEngine(
            action_selected=1, reward=0.0, observations="1011", previous_observations="1011"
        )
        brain.observe(call, hp)
    brain.train_round()
    brain.predict("1011", 1)
