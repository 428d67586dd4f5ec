"""The training half of a brain: replay buffer, Q-network, optimizer. Lives in the trainer.

A ``Learner`` is only ever touched by a training process (``server/learning/trainer.py``); the
engine's event loop keeps the other half (``server/brains/brain.py``) and sees the learner's work
as weight snapshots. A change of architecture or a reset replaces the learner whole; a
restore builds one from the weights the event loop held.
"""

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from protocol.hyperparameters import Hyperparameters
from server.common.encoding import action_width, encode_states, stacked_shape, uses_convolutions
from server.common.frames import FrameStore, frame_room
from server.common.messages import Frame, Transition
from server.common.rounds import RoundOutcome, WeightsDiverged
from server.common.weights import Snapshot, Weights, to_arrays
from server.learning.dqn import qnet
from server.learning.dqn.replay import Batch, ReplayBuffer
from server.learning.shared.demos import Demonstrations
from server.learning.shared.state import adam_arrays, load_adam_arrays, prefixed, unprefixed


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
    # DemoPretrainSteps on the demonstrations alone: each epoch draws a sample of its own
    pretraining: bool = False

    @property
    def finished(self) -> bool:
        return len(self.losses) >= self.epochs


def build_network(
    hp: Hyperparameters,
    obs_width: int,
    seed: int,
    frame_shape: tuple[int, int, int] | None = None,
) -> torch.nn.Module:
    """A brain's network with the initial weights that ``seed`` gives, on the CPU: an MLP, or
    for an image brain (``frame_shape``, one frame's (C, H, W)) its convolutions and then
    the MLP, which also takes ``obs_width`` VectorObservations and the last action."""

    def head(inputs: int) -> torch.nn.Sequential:
        return qnet.build_q_network(
            inputs,
            hp.nodes,
            hp.layers,
            hp.max_actions,
            hp.activation,
            dueling=hp.dueling,
            noisy=hp.noisy_nets,
        )

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        if frame_shape is None:
            return head(obs_width + action_width(hp))
        return qnet.ImageQNet(
            stacked_shape(frame_shape, hp),
            uses_convolutions(hp),
            obs_width + action_width(hp),
            head,
        )


class Learner:
    def __init__(
        self,
        hp: Hyperparameters,
        obs_width: int,
        device: torch.device,
        seed: int,
        weights: Weights | None = None,
        frame_shape: tuple[int, int, int] | None = None,
    ):
        """A fresh learner from ``seed``'s weights, or from ``weights`` (a restore: the
        buffer and optimizer start empty). ``frame_shape``: an image brain's, whose buffer
        names frames kept once in a FrameStore (``server/common/frames.py``)."""
        self.hp = hp
        self.device = device
        if frame_shape is None:
            self.frames = None
            self.buffer = ReplayBuffer(hp.buffer_size, obs_width)
        else:
            self.frames = FrameStore(frame_room(hp.buffer_size), frame_shape, obs_width)
            self.buffer = ReplayBuffer(hp.buffer_size, hp.frame_stack, np.int64)
        self.demos = Demonstrations(obs_width)
        self.rng = np.random.default_rng(seed)
        self.noise = torch.Generator().manual_seed(seed)  # noisy nets' noise, its own
        self.net = build_network(hp, obs_width, seed, frame_shape)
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
            if self.frames is not None and frame_room(hp.buffer_size) > self.frames.room:
                self.frames = self.frames.resized(frame_room(hp.buffer_size))
        self.demos.configure(hp)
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
        """Store one transition, as ``Transition.packed`` or with arrays. An image brain's
        names its states' frames; one whose frames never arrived (dropped while the trainer
        was behind) or have left the ring is not stored."""
        if self.frames is None:
            if isinstance(transition.obs, bytes):
                transition = transition.unpacked()
            if not self.demos.take(transition, self.hp):
                self.buffer.add(*transition[:8])  # a replay buffer keeps no trajectories
            return
        refs = self.frames.held_refs(transition.obs, transition.next_obs)
        if refs is not None:
            self.buffer.add(*transition._replace(obs=refs[0], next_obs=refs[1])[:8])

    def add_frame(self, frame: Frame) -> None:
        """Keep an image brain's new frame; transitions naming the one it overwrites leave."""
        self.frames.add(
            frame.serial,
            np.frombuffer(frame.pixels, np.uint8),
            np.frombuffer(frame.vector, np.float32),
        )
        oldest = self.frames.oldest_held()
        while len(self.buffer) and self.buffer.oldest_obs().min() < oldest:
            self.buffer.drop_oldest()

    def start_round(self, batches: int = 1) -> "Round | None":
        """A round of Epochs gradient steps on one sample of ``batches`` x BatchSize (more
        than one: rounds folded into it, ``messages.Train``), its targets computed now and
        fixed for all its epochs. None if the buffer holds fewer transitions than a batch."""
        started = time.perf_counter()
        round_ = self.sample_round(batches)
        if round_ is None:
            return None
        hp = self.hp
        round_.targets = qnet.td_targets(
            self.net, round_.batch, hp.gamma, self.target_net, hp.double_dqn, self.noise
        )
        round_.seconds = time.perf_counter() - started
        return round_

    def sample_round(self, batches: int = 1) -> "Round | None":
        """``start_round`` up to its targets (``server/learning/dqn/batched.py`` computes a group's
        at once): the round's learning rate and sample; None if the buffer holds fewer
        transitions than a batch."""
        hp = self.hp
        if len(self.buffer) + len(self.demos) < hp.batch_size:
            return None
        if self.demos.pretraining(hp):  # on demonstrations alone, a sample each step
            self.set_round_learning_rate(1)
            batch, index = self._sample(hp.batch_size, demos_only=True)
            return Round(
                batch, index, torch.empty(0), hp.demo_pretrain_steps, 0.0, pretraining=True
            )
        self.set_round_learning_rate(batches)
        batch, index = self._sample(batches * hp.batch_size)
        return Round(batch, index, torch.empty(0), hp.epochs, 0.0)

    def set_round_learning_rate(self, batches: int) -> None:
        """LearningRate for the next round: decayed by its rounds so far (LearningRateDecay),
        and for a round of folded batches raised by the square root of their number, the
        square-root rule for Adam (Malladi et al., 2022): one step on k batches then moves
        about as far as the k steps it stands for would, in the noise the larger sample
        leaves. Measured free-running (suite.py, CartPole-v1, 5 seeds, 2 cores): 4/5 seeds at
        475 within 50k steps with it, 2/5 without (docs/PERFORMANCE.md)."""
        hp = self.hp
        rate = hp.learning_rate * hp.learning_rate_decay**self.rounds * batches**0.5
        for group in self.optimizer.param_groups:
            group["lr"] = rate

    def step_round(self, round_: "Round") -> None:
        """The round's next epoch. Raises qnet.TrainingDiverged if the loss was not finite (the
        step is not applied), and WeightsDiverged as ``finish_round`` does."""
        hp = self.hp
        started = time.perf_counter()
        if round_.pretraining and round_.losses:  # a sample and targets of its own
            round_.batch, _ = self._sample(hp.batch_size, demos_only=True)
            round_.targets = qnet.td_targets(
                self.net, round_.batch, hp.gamma, self.target_net, hp.double_dqn, self.noise
            )
        try:
            loss, errors = qnet.gradient_step(
                self.net,
                self.optimizer,
                round_.batch,
                round_.targets,
                huber=hp.loss_function == "huber",
                grad_clip=hp.grad_clip,
                td_error=not round_.losses,
                noise=self.noise,
                margin=(hp.demo_margin, hp.demo_weight),
            )
        except qnet.TrainingDiverged:
            self._keep_finite()
            raise
        if errors is not None:
            round_.td_error = errors
        round_.losses.append(loss)
        if round_.pretraining and self.target_net is not None and not hp.target_update:
            qnet.polyak(self.target_net, self.net, hp.tau)  # its targets move as it learns
        round_.seconds += time.perf_counter() - started

    def finish_round(self, round_: "Round") -> RoundOutcome:
        """Priorities, the target network, and a check that the weights are finite (if not,
        WeightsDiverged: the learner is back at its last finite weights, with a fresh
        optimizer)."""
        started = time.perf_counter()
        qnet.reset_noise(self.net, self.noise)  # answers until the next round: unused noise
        self._keep_finite()
        outcome = self.count_round(round_)
        if self.target_net is not None and not (round_.pretraining and not self.hp.target_update):
            copy, tau = self.target_rule(len(round_.losses))
            if copy:
                self.target_net.load_state_dict(self.net.state_dict())
            elif tau:
                qnet.polyak(self.target_net, self.net, tau)
        return outcome._replace(seconds=round_.seconds + time.perf_counter() - started)

    def count_round(self, round_: "Round") -> RoundOutcome:
        """A finished round counted, its priorities updated: its outcome (``seconds`` 0)."""
        self.rounds += 1
        if self.hp.prioritized_replay and len(round_.index):  # its own transitions come first
            self.buffer.update_priorities(round_.index, round_.td_error[: len(round_.index)])
        return RoundOutcome(
            loss=sum(round_.losses) / len(round_.losses),
            epochs=len(round_.losses),
            buffer_fill=len(self.buffer),
            seconds=0.0,
        )

    def target_rule(self, epochs: int) -> tuple[bool, float]:
        """What the target network takes after a round of ``epochs`` (counted): (a hard copy
        now, Polyak's weight otherwise). A game's TargetUpdate hard copies win over the soft
        default; Tau is per gradient step, so one value suits any Epochs."""
        hp = self.hp
        if hp.target_update > 0:
            return self.rounds % hp.target_update == 0, 0.0
        return False, 1.0 - (1.0 - hp.tau) ** epochs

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

    def checkpoint(self, with_buffer: bool) -> tuple[dict, dict, dict | None, dict[str, Any]]:
        """What a checkpoint holds of this learner (``server/storage/checkpoints.py``): the arrays
        of the weights it answers with, of its networks and Adam's state, of its buffer (or
        None), and the facts for meta.json."""
        learner = prefixed("online", self.net.state_dict())
        if self.target_net is not None:
            learner.update(prefixed("target", self.target_net.state_dict()))
        learner.update(adam_arrays(self.net, self.optimizer))
        learner["noise"] = self.noise.get_state().numpy()
        demo_arrays, demo_facts = self.demos.checkpoint()
        learner.update(demo_arrays)
        facts = {
            "rounds": self.rounds,
            "rng": self.rng.bit_generator.state,
            "buffer_fill": len(self.buffer) if with_buffer else 0,
            **demo_facts,
        }
        buffer = self.buffer.to_arrays() if with_buffer else None
        if buffer is not None and self.frames is not None:
            buffer.update({f"frames.{k}": v for k, v in self.frames.to_arrays().items()})
        return to_arrays(self.weights()), learner, buffer, facts

    @classmethod
    def from_checkpoint(
        cls,
        hp: Hyperparameters,
        obs_width: int,
        device: torch.device,
        seed: int,
        learner: dict[str, np.ndarray],
        buffer: dict[str, np.ndarray] | None,
        facts: dict[str, Any],
        frame_shape: tuple[int, int, int] | None = None,
    ) -> "Learner":
        """The learner a checkpoint holds. ValueError (or torch's RuntimeError) if its arrays
        do not fit the architecture ``hp``, ``obs_width`` and ``frame_shape`` give."""
        made = cls(hp, obs_width, device, seed, frame_shape=frame_shape)
        made.net.load_state_dict(unprefixed("online", learner))
        if made.target_net is not None:
            target = unprefixed("target", learner)
            made.target_net.load_state_dict(target or made.net.state_dict())
        load_adam_arrays(made.net, made.optimizer, learner)
        made.rounds = int(facts["rounds"])
        made.rng.bit_generator.state = facts["rng"]
        if "noise" in learner:
            made.noise.set_state(torch.tensor(learner["noise"]))
        made.demos = Demonstrations.from_checkpoint(hp, obs_width, learner, facts)
        if buffer is not None:
            if made.frames is not None:
                frames = {k[7:]: v for k, v in buffer.items() if k.startswith("frames.")}
                made.frames.load_arrays(frames)
                buffer = {k: v for k, v in buffer.items() if not k.startswith("frames.")}
            made.buffer.load_arrays(buffer)
        made._last_finite = made.weights()
        return made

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

    def _sample(
        self, size: int | None = None, demos_only: bool = False
    ) -> tuple[qnet.TensorBatch, np.ndarray]:
        """``size`` transitions (BatchSize by default) as tensors, and where the buffer keeps
        those of its own (they come first). With demonstrations, DemoFraction of them are
        drawn from those (all before the brain has its own, or ``demos_only``), each twice:
        its one-step transition, with the large-margin term, and its n-step return."""
        hp = self.hp
        size = size or hp.batch_size
        demos = 0
        if len(self.demos):
            own = 0 if demos_only else len(self.buffer)
            # DemoFraction of them, or more while the brain has fewer transitions of its own
            # than the rest (a few would be drawn many times over).
            demos = min(size, max(round(size * hp.demo_fraction), size - own))
        batches, weights, index = [], [], np.zeros(0, np.int64)
        if size > demos:
            alpha = hp.priority_alpha if hp.prioritized_replay else None
            drawn = self.buffer.sample(size - demos, self.rng, alpha, self.priority_beta())
            batches.append(drawn.batch)
            weights.append(drawn.weight)
            index = drawn.index
        if demos:
            shown = self.demos.store.sample(demos, self.rng, hp.gamma, hp.demo_n_steps)
            batches += [shown.one_step, shown.n_step]
            weights.append(np.ones(2 * demos, np.float32))
        b = batches[0]
        if len(batches) > 1:
            b = Batch(*(np.concatenate(column) for column in zip(*batches, strict=True)))
        obs, next_obs = b.obs, b.next_obs
        if self.frames is not None:  # frame serials to the stacked pixels and vectors
            obs, next_obs = self.frames.states(obs), self.frames.states(next_obs)
        parts = [
            encode_states(obs, b.last_action, hp),
            b.action.astype(np.int64) - 1,
            b.reward,
            encode_states(next_obs, b.next_last_action, hp),
            b.done.astype(np.float32),
            weights[0] if len(weights) == 1 else np.concatenate(weights),
            b.steps.astype(np.float32),
        ]
        if demos:  # the margin on each demonstrated step once: its one-step row
            marked = np.zeros(len(b.reward), np.float32)
            marked[size - demos : size] = 1.0
            parts.append(marked)
        tensors = qnet.TensorBatch(*(torch.from_numpy(p).to(self.device) for p in parts))
        return tensors, index


def warm_up(device: torch.device) -> None:
    """Train a throwaway learner once, so PyTorch's lazy set-up (~2 s) happens at start."""
    hp = Hyperparameters(batch_size=2, buffer_size=2, epochs=1)
    learner = Learner(hp, 4, device, seed=0)
    features = np.ones(4, dtype=np.float32)
    for _ in range(2):
        learner.add(Transition(features, 0, 1, 0.0, features, False))
    learner.train_round()
