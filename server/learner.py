"""The training half of a brain: replay buffer, Q-network, optimizer. Lives in the trainer.

A ``Learner`` is only ever touched by a training process (``server/trainer.py``); the
engine's event loop keeps the other half (``server/brain.py``) and sees the learner's work
as weight snapshots. A change of architecture or a reset replaces the learner whole; a
restore builds one from the weights the event loop held.
"""

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch

from protocol.hyperparameters import Hyperparameters
from server import qnet
from server.encoding import action_width, encode_states
from server.messages import Transition
from server.replay import ReplayBuffer
from server.weights import Snapshot, Weights


class RoundOutcome(NamedTuple):
    """What one training round did."""

    loss: float
    epochs: int
    buffer_fill: int
    seconds: float


class WeightsDiverged(ArithmeticError):
    """A round left non-finite weights; the learner went back to its last finite ones."""


@dataclass
class Round:
    """A round in progress: its sample and targets fixed, its epochs still to run."""

    batch: qnet.TensorBatch
    index: np.ndarray
    targets: torch.Tensor
    epochs: int
    seconds: float  # the round's own compute so far, whatever ran between its epochs
    losses: list[float] = field(default_factory=list)
    td_error: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))

    @property
    def finished(self) -> bool:
        return len(self.losses) >= self.epochs


def build_network(hp: Hyperparameters, obs_width: int, seed: int) -> torch.nn.Sequential:
    """A brain's network with the initial weights that ``seed`` gives, on the CPU."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return qnet.build_q_network(
            obs_width + action_width(hp),
            hp.nodes,
            hp.layers,
            hp.max_actions,
            hp.activation,
            dueling=hp.dueling,
            noisy=hp.noisy_nets,
        )


class Learner:
    def __init__(
        self,
        hp: Hyperparameters,
        obs_width: int,
        device: torch.device,
        seed: int,
        weights: Weights | None = None,
    ):
        """A fresh learner from ``seed``'s weights, or from ``weights`` (a restore: the
        buffer and optimizer start empty)."""
        self.hp = hp
        self.device = device
        self.buffer = ReplayBuffer(hp.buffer_size, obs_width)
        self.rng = np.random.default_rng(seed)
        self.net = build_network(hp, obs_width, seed)
        if weights is not None:
            qnet.load_snapshot(self.net, weights)
        self.net.to(device)
        self.optimizer = qnet.adam(self.net, hp.learning_rate)
        self.rounds = 0
        self.target_net: torch.nn.Sequential | None = None
        self._sync_target_network()
        self._last_finite = self.weights()

    def configure(self, hp: Hyperparameters) -> None:
        """New tuning (never a new architecture): applies from the next round."""
        if hp.buffer_size != self.buffer.capacity:
            self.buffer.resize(hp.buffer_size)
        self.hp = hp
        self._sync_target_network()

    def _sync_target_network(self) -> None:
        """Keep a target network exactly when TargetUpdate or Tau asks for one."""
        wanted = self.hp.target_update > 0 or self.hp.tau > 0
        if wanted and self.target_net is None:
            self.target_net = copy.deepcopy(self.net)
        elif not wanted:
            self.target_net = None

    def add(self, transition: Transition) -> None:
        """Store one transition, as ``Transition.packed`` or with arrays."""
        if isinstance(transition.obs, bytes):
            transition = transition.unpacked()
        self.buffer.add(*transition)

    def start_round(self) -> "Round | None":
        """A round of Epochs gradient steps on one BatchSize sample, its targets computed now
        and fixed for all its epochs. None if the buffer holds too few transitions."""
        hp = self.hp
        if len(self.buffer) < hp.batch_size:
            return None
        started = time.perf_counter()
        for group in self.optimizer.param_groups:
            group["lr"] = hp.learning_rate * hp.learning_rate_decay**self.rounds
        batch, index = self._sample()
        targets = qnet.td_targets(self.net, batch, hp.gamma, self.target_net, hp.double_dqn)
        return Round(batch, index, targets, hp.epochs, time.perf_counter() - started)

    def step_round(self, round_: "Round") -> None:
        """The round's next epoch. Raises qnet.TrainingDiverged if the loss was not finite (the
        step is not applied), and WeightsDiverged as ``finish_round`` does."""
        hp = self.hp
        started = time.perf_counter()
        try:
            loss, errors = qnet.gradient_step(
                self.net,
                self.optimizer,
                round_.batch,
                round_.targets,
                huber=hp.loss_function == "huber",
                grad_clip=hp.grad_clip,
                td_error=not round_.losses,
            )
        except qnet.TrainingDiverged:
            self._keep_finite()
            raise
        if errors is not None:
            round_.td_error = errors
        round_.losses.append(loss)
        round_.seconds += time.perf_counter() - started

    def finish_round(self, round_: "Round") -> RoundOutcome:
        """Priorities, the target network, and a check that the weights are finite (if not,
        WeightsDiverged: the learner is back at its last finite weights, with a fresh
        optimizer)."""
        hp = self.hp
        started = time.perf_counter()
        qnet.reset_noise(self.net)  # answers until the next round explore with unused noise
        self._keep_finite()
        self.rounds += 1
        if hp.prioritized_replay:
            self.buffer.update_priorities(round_.index, round_.td_error)
        if self.target_net is not None:
            if hp.tau > 0:
                qnet.polyak(self.target_net, self.net, hp.tau)
            elif self.rounds % hp.target_update == 0:
                self.target_net.load_state_dict(self.net.state_dict())
        return RoundOutcome(
            loss=sum(round_.losses) / len(round_.losses),
            epochs=len(round_.losses),
            buffer_fill=len(self.buffer),
            seconds=round_.seconds + time.perf_counter() - started,
        )

    def train_round(self, stopping: Callable[[], bool] = lambda: False) -> RoundOutcome | None:
        """A whole round at once (``stopping`` is checked between epochs): what tests and
        warm-up use; a trainer runs the epochs one unit of work at a time."""
        round_ = self.start_round()
        if round_ is None:
            return None
        while not round_.finished and not (round_.losses and stopping()):
            self.step_round(round_)
        return self.finish_round(round_)

    def _keep_finite(self) -> None:
        if qnet.is_finite(self.net):
            return
        qnet.load_snapshot(self.net, self._last_finite.greedy)
        self.optimizer = qnet.adam(self.net, self.hp.learning_rate)
        if self.target_net is not None:
            self.target_net.load_state_dict(self.net.state_dict())
        raise WeightsDiverged(
            "the weights became non-finite (rewards far too large, or a learning rate too "
            "high?): back to the last finite weights, with a fresh optimizer"
        )

    def weights(self) -> Snapshot:
        """The network's weights for answers, and for Predict with noisy nets."""
        greedy = qnet.snapshot(self.net, greedy=True) if self.hp.noisy_nets else None
        self._last_finite = Snapshot(qnet.snapshot(self.net), greedy)
        return self._last_finite

    def priority_beta(self) -> float:
        """PriorityBeta, annealed linearly to 1 over PriorityBetaRounds (Schaul et al.)."""
        hp = self.hp
        if hp.priority_beta_rounds == 0:
            return hp.priority_beta
        fraction = min(1.0, self.rounds / hp.priority_beta_rounds)
        return hp.priority_beta + (1.0 - hp.priority_beta) * fraction

    def _sample(self) -> tuple[qnet.TensorBatch, np.ndarray]:
        hp = self.hp
        alpha = hp.priority_alpha if hp.prioritized_replay else None
        drawn = self.buffer.sample(hp.batch_size, self.rng, alpha, self.priority_beta())
        b = drawn.batch
        parts = (
            encode_states(b.obs, b.last_action, hp),
            b.action.astype(np.int64) - 1,
            b.reward,
            encode_states(b.next_obs, b.next_last_action, hp),
            b.done.astype(np.float32),
            drawn.weight,
            b.steps.astype(np.float32),
        )
        tensors = qnet.TensorBatch(*(torch.from_numpy(p).to(self.device) for p in parts))
        return tensors, drawn.index


def warm_up(device: torch.device) -> None:
    """Train a throwaway learner once, so PyTorch's lazy set-up (~2 s) happens at start."""
    hp = Hyperparameters(batch_size=2, buffer_size=2, epochs=1)
    learner = Learner(hp, 4, device, seed=0)
    features = np.ones(4, dtype=np.float32)
    for _ in range(2):
        learner.add(Transition(features, 0, 1, 0.0, features, False))
    learner.train_round()
