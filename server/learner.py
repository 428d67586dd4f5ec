"""The training half of a brain: replay buffer, Q-network, optimizer. Lives in the trainer.

A ``Learner`` is only ever touched by the training process (``server/trainer.py``); the
engine's event loop keeps the other half (``server/brain.py``) and sees the learner's work
as weight snapshots. A change of architecture or a reset replaces the learner whole.
"""

import copy
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch

from protocol.hyperparameters import Hyperparameters
from server import qnet
from server.encoding import action_width, encode_states
from server.replay import ReplayBuffer


class Transition(NamedTuple):
    """One stored transition, encoded (the fields of ``replay.Batch``, one row)."""

    obs: np.ndarray
    last_action: int
    action: int
    reward: float
    next_obs: np.ndarray
    done: bool
    next_last_action: int | None = None  # None: the action (a one-step transition)
    steps: int = 1  # rewards summed in ``reward``: the bootstrap is discounted gamma**steps

    def packed(self) -> "Transition":
        """For the pipe to the trainer: the observations as float32 bytes, which pickle in
        about a tenth of the time that arrays do (the largest cost of a message otherwise)."""
        return self._replace(obs=self.obs.tobytes(), next_obs=self.next_obs.tobytes())

    def unpacked(self) -> "Transition":
        obs, next_obs = (np.frombuffer(o, np.float32) for o in (self.obs, self.next_obs))
        return self._replace(obs=obs, next_obs=next_obs)


class RoundOutcome(NamedTuple):
    """What one training round did, as the trainer reports it."""

    loss: float
    epochs: int
    buffer_fill: int
    seconds: float
    # What answers act on (with noisy nets: this round's noise). None when the brain's next
    # round runs right after this one: its weights supersede these (server/trainer.py).
    weights: qnet.Weights | None
    greedy_weights: qnet.Weights | None = None  # noisy nets only: the means, for Predict


class Snapshot(NamedTuple):
    """The weights fields of a RoundOutcome."""

    weights: qnet.Weights
    greedy_weights: qnet.Weights | None = None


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
    ):
        self.hp = hp
        self.device = device
        self.buffer = ReplayBuffer(hp.buffer_size, obs_width)
        self.rng = np.random.default_rng(seed)
        # The same seed builds the same weights here and on the event loop's side (brain.py),
        # so both start from one network without sending it.
        self.net = build_network(hp, obs_width, seed).to(device)
        self.optimizer = qnet.adam(self.net, hp.learning_rate)
        self.rounds = 0
        self.target_net: torch.nn.Sequential | None = None
        self._sync_target_network()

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

    def train_round(
        self, stopping: Callable[[], bool] = lambda: False, weights: bool = True
    ) -> RoundOutcome | None:
        """Epochs gradient steps on one BatchSize sample. None if the buffer holds too few.

        ``weights`` False leaves the snapshot out of the outcome (about a tenth of a round's
        cost for a 256x256 network): for a round that another of the same brain follows.

        Raises qnet.TrainingDiverged if the loss overflowed (that step is not applied).
        """
        hp = self.hp
        if len(self.buffer) < hp.batch_size:
            return None
        started = time.perf_counter()
        for group in self.optimizer.param_groups:
            group["lr"] = hp.learning_rate * hp.learning_rate_decay**self.rounds
        batch, index = self._sample()
        loss, td_error = qnet.train_round(
            self.net,
            self.optimizer,
            batch,
            hp.gamma,
            hp.epochs,
            stopping,
            target_net=self.target_net,
            double=hp.double_dqn,
            huber=hp.loss_function == "huber",
            grad_clip=hp.grad_clip,
        )
        self.rounds += 1
        if hp.prioritized_replay:
            self.buffer.update_priorities(index, td_error)
        if self.target_net is not None:
            if hp.tau > 0:
                qnet.polyak(self.target_net, self.net, hp.tau)
            elif self.rounds % hp.target_update == 0:
                self.target_net.load_state_dict(self.net.state_dict())
        seconds = time.perf_counter() - started
        snapshot = self.weights() if weights else None
        return RoundOutcome(
            loss=loss,
            epochs=hp.epochs,
            buffer_fill=len(self.buffer),
            seconds=seconds,
            weights=snapshot.weights if snapshot else None,
            greedy_weights=snapshot.greedy_weights if snapshot else None,
        )

    def weights(self) -> Snapshot:
        """The network's weights for answers, and for Predict with noisy nets."""
        greedy = qnet.snapshot(self.net, greedy=True) if self.hp.noisy_nets else None
        return Snapshot(qnet.snapshot(self.net), greedy)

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
