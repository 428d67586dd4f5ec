"""A PPO brain's training half (Schulman et al., 2017): an actor and a critic, and the rollout
they learn from. Lives in a training process, as the DQN's ``Learner`` does, and speaks the
same interface to it (``server/learning/trainer.py``): transitions in, rounds out, snapshots
of the actor for the serving process, checkpoints.

What it does, and why:

- **Networks**: an actor (MaxActions logits, then the means of ContinuousActions) and a
  critic (one value), separate MLPs of Layers x Nodes, as Stable-Baselines3's ``MlpPolicy``
  (no shared layers: the two losses never pull one trunk two ways), with its orthogonal
  initialisation (hidden gain sqrt 2, the actor's last layer 0.01 so the first policy is
  near uniform, the critic's 1). The serving
  process answers from the actor's snapshot: the same NumPy forward pass as a DQN's.
- **Continuous actions**: a diagonal Gaussian in the policy's -1..1 (its bounds mapped there,
  ``server/common/continuous.py``), its log standard deviations parameters of their own
  (state-independent, from 0). A step's log probability is the sum of its discrete and its
  continuous parts, and so is its entropy. Each transition carries the values it learns from:
  the unclipped draw behind the answer the game played, or what the game played instead.
- **Rollout**: the brain's transitions, at most RolloutSteps, of any number of instances
  (NPCs). A round (an update) is asked each time RolloutSteps have arrived. Its old log
  probabilities are those of the policy that answered: each transition whose action the game
  played as drawn carries the log probability the serving process's snapshot gave it, so a
  real-time game that plays on during an update (with the policy before it, or one an
  update behind) still has exact ratios. A departure (the game's own action) has none: the
  learner's policy at the round's start stands in, as it does for every transition when the
  game waits for each update (the Gym bridge, Lockstep: then the two are the same policy).
  The values are the critic's at the round's start. The ratio is clipped around that old
  policy: a transition drawn by a policy an update or more behind may start outside the
  clip and then gives no gradient (the update never moves far from what was played).
- **GAE** (lambda) per instance, in arrival order: a transition's advantage takes the next
  one's only where that one continues its trajectory (the same instance, from the state this
  one reached, no Done or Truncated between). Done does not bootstrap; Truncated, or a
  trajectory the rollout ends in the middle of, bootstraps from the critic's value.
- **Update**: Epochs passes over the rollout in shuffled minibatches of MiniBatchSize;
  advantages normalised per minibatch; clipped surrogate, value MSE (ValueCoef), entropy bonus
  (EntropyCoef), gradients clipped to MaxGradNorm, Adam (eps 1e-5, as SB3's PPO).
- **Demonstrations** (protocol 1.2), kept apart (``server/learning/shared/demos.py``), never
  in a rollout: behavioural cloning first, DemoPretrainSteps steps of the actor's negative
  log-likelihood of what the teacher did (a minibatch each), as one round when the brain's
  first own transition arrives after them; then every update's loss adds that term on a
  minibatch of demonstrations, weighted DemoWeight x DemoDecay^(updates + 1): DAPG's decaying
  schedule (Rajeswaran et al., 2018) without its advantage scaling, so the policy starts
  where the teacher is and reinforcement takes over as the term fades. The critic learns from
  rollouts only: a teacher's rewards come from another policy's play.
"""

import collections
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from protocol.hyperparameters import Hyperparameters
from server.common.continuous import HALF_LOG_2PI, LOG_STD_RANGE
from server.common.encoding import action_width, encode_states, stacked_shape, uses_convolutions
from server.common.frames import FrameStore, rollout_frame_room
from server.common.messages import Frame, Transition
from server.common.rounds import RoundOutcome, WeightsDiverged
from server.common.weights import Snapshot, Weights, to_arrays
from server.learning.shared import frames
from server.learning.shared.demos import Demonstrations
from server.learning.shared.state import adam_arrays, load_adam_arrays, prefixed, unprefixed

_ACTIVATIONS = {"relu": nn.ReLU, "elu": nn.ELU, "tanh": nn.Tanh}


def _mlp(inputs: int, hp: Hyperparameters, outputs: int, last_gain: float) -> nn.Sequential:
    modules: list[nn.Module] = []
    width = inputs
    for _ in range(hp.layers):
        layer = nn.Linear(width, hp.nodes)
        nn.init.orthogonal_(layer.weight, math.sqrt(2))
        nn.init.zeros_(layer.bias)
        modules += [layer, _ACTIVATIONS[hp.activation]()]
        width = hp.nodes
    last = nn.Linear(width, outputs)
    nn.init.orthogonal_(last.weight, last_gain)
    nn.init.zeros_(last.bias)
    return nn.Sequential(*modules, last)


class ActorCritic(nn.Module):
    """The actor's outputs: MaxActions logits, then the means of the ContinuousActions (in
    the policy's -1..1, ``server/common/continuous.py``), whose log standard deviations are
    parameters of their own, state-independent, starting at 0 (a standard deviation of 1:
    half the bounds' width), as SB3's ``log_std_init``."""

    def __init__(self, inputs: int, hp: Hyperparameters, image: tuple[int, int, int] | None = None):
        """``inputs``: the state's numbers; an image brain's (``image``: its stacked frames'
        (C, H, W)) are those beside its frames, which go through convolutions that the actor
        and the critic share (as SB3's CnnPolicy: one feature extractor)."""
        super().__init__()
        self.discrete = hp.max_actions
        self.image = image
        if image is not None:
            self.convs, seen = frames.convolutions(image, uses_convolutions(hp))
            inputs += seen
        self.actor = _mlp(inputs, hp, hp.max_actions + hp.continuous_actions, 0.01)
        self.critic = _mlp(inputs, hp, 1, 1.0)
        self.log_std = nn.Parameter(torch.zeros(hp.continuous_actions))

    def features(self, states: torch.Tensor) -> torch.Tensor:
        """What the actor and the critic take: the state, an image brain's frames through the
        convolutions."""
        if self.image is None:
            return states
        return frames.features(self.convs, self.image, states)

    def policy(
        self, features: torch.Tensor, actions: torch.Tensor, continuous: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Log probability of each (discrete action index, continuous values) under the
        policy, and each state's entropy: the sums over the action's parts."""
        out = self.actor(features)
        log_prob = torch.zeros(len(features), device=features.device)
        entropy = torch.zeros(len(features), device=features.device)
        if self.discrete:
            log_probs = torch.log_softmax(out[:, : self.discrete], dim=1)
            log_prob = log_probs.gather(1, actions[:, None]).squeeze(1)
            entropy = -(log_probs.exp() * log_probs).sum(1)
        if len(self.log_std):
            mean, log_std = out[:, self.discrete :], self.log_std
            z = (continuous - mean) * torch.exp(-log_std)
            log_prob = log_prob + (-0.5 * z * z - log_std - HALF_LOG_2PI).sum(1)
            entropy = entropy + (0.5 + HALF_LOG_2PI + log_std).sum()
        return log_prob, entropy


def actor_weights(net: ActorCritic, activation: str) -> Weights:
    """The actor as the serving process runs it (``server/common/weights.q_values``: logits,
    then means), with its log standard deviations."""
    linears = [m for m in net.actor if isinstance(m, nn.Linear)]
    convolutions = frames.kernel_weights(net.convs, net.image) if net.image else {}
    with torch.no_grad():
        log_std = net.log_std.detach().cpu().numpy().copy() if len(net.log_std) else None
        return Weights(
            tuple(m.weight.detach().cpu().numpy().T.copy() for m in linears),
            tuple(m.bias.detach().cpu().numpy().copy() for m in linears),
            activation,
            log_std=log_std,
            **convolutions,
        )


def load_actor(net: ActorCritic, weights: Weights) -> None:
    """Make the actor answer as ``weights`` do (a restore from the serving process's snapshot:
    the critic then starts afresh). ValueError if the shapes differ."""
    linears = [m for m in net.actor if isinstance(m, nn.Linear)]
    shapes = [m.weight.shape[::-1] for m in linears]
    if [tuple(w.shape) for w in weights.matrices] != [tuple(s) for s in shapes]:
        raise ValueError(f"weights of layers {[w.shape for w in weights.matrices]} for {shapes}")
    log_std = weights.log_std if weights.log_std is not None else np.zeros(0, np.float32)
    if log_std.shape != tuple(net.log_std.shape):
        raise ValueError(f"{log_std.shape} log standard deviations for {tuple(net.log_std.shape)}")
    if net.image is not None:
        frames.load_kernels(net.convs, net.image, weights)
    with torch.no_grad():
        for m, w, b in zip(linears, weights.matrices, weights.biases, strict=True):
            m.weight.copy_(torch.from_numpy(np.ascontiguousarray(w.T)))
            m.bias.copy_(torch.from_numpy(b))
        net.log_std.copy_(torch.from_numpy(np.asarray(log_std, np.float32)))


@dataclass
class Round:
    """An update in progress: the rollout's tensors, and the minibatches still to run."""

    states: torch.Tensor
    actions: torch.Tensor
    continuous: torch.Tensor  # (n, ContinuousActions): the policy's values, unclipped
    old_log_probs: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    minibatches: list[np.ndarray]
    seconds: float
    losses: list[float] = field(default_factory=list)

    @property
    def finished(self) -> bool:
        return len(self.losses) >= len(self.minibatches)


@dataclass
class CloningRound:
    """Behavioural cloning on the demonstrations alone: ``steps`` minibatches, each drawn
    afresh."""

    steps: int
    seconds: float = 0.0
    losses: list[float] = field(default_factory=list)

    @property
    def finished(self) -> bool:
        return len(self.losses) >= self.steps


def advantages(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    done: np.ndarray,
    continues: np.ndarray,
    gamma: float,
    lam: float,
) -> np.ndarray:
    """GAE(lambda) of a rollout in arrival order. ``continues[i]``: the index of the
    transition that continues i's trajectory, or -1 (its trajectory ends or leaves the
    rollout there: its own bootstrap, ``next_values[i]`` unless ``done``, is all)."""
    deltas = rewards + gamma * next_values * (1.0 - done) - values
    found = np.zeros_like(deltas)
    for i in range(len(deltas) - 1, -1, -1):
        after = continues[i]
        found[i] = deltas[i] + (gamma * lam * found[after] if after >= 0 else 0.0)
    return found


def continuations(
    instances: np.ndarray, obs: np.ndarray, next_obs: np.ndarray, ends: np.ndarray
) -> np.ndarray:
    """For each transition, the next one of its instance if that one starts from the state
    it reached and no episode ended between; else -1."""
    found = np.full(len(instances), -1, np.int64)
    last: dict[int, int] = {}
    for i, instance in enumerate(instances.tolist()):
        before = last.get(instance)
        if before is not None and not ends[before] and np.array_equal(next_obs[before], obs[i]):
            found[before] = i
        last[instance] = i
    return found


class PPOLearner:
    """A PPO brain's learner (the trainer's interface: see ``server/learning/dqn/learner.py``)."""

    def __init__(
        self,
        hp: Hyperparameters,
        obs_width: int,
        device: torch.device,
        seed: int,
        weights: Weights | None = None,
        frame_shape: tuple[int, int, int] | None = None,
    ):
        self.hp = hp
        self.device = device
        self.rng = np.random.default_rng(seed)
        # An image brain's frames, kept once by serial; its transitions name them.
        self.frames = None
        image = None
        if frame_shape is not None:
            self.frames = FrameStore(rollout_frame_room(hp.rollout_steps), frame_shape, obs_width)
            image = stacked_shape(frame_shape, hp)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.net = ActorCritic(obs_width + action_width(hp), hp, image)
        if weights is not None:
            load_actor(self.net, weights)
        self.net.to(device)
        self.optimizer = _adam(self.net, hp.learning_rate)
        self.rollout: collections.deque[Transition] = collections.deque(maxlen=hp.rollout_steps)
        self.demos = Demonstrations(obs_width)  # its cloning is their pre-training
        self.rounds = 0
        self._finite_state = _copied(self.net)  # both networks, for a round that diverges
        self._last_finite = self.weights()

    # -- transitions ------------------------------------------------------------------------

    def configure(self, hp: Hyperparameters) -> None:
        """New tuning (never a new architecture): applies from the next round."""
        if hp.rollout_steps != self.rollout.maxlen:
            self.rollout = collections.deque(self.rollout, maxlen=hp.rollout_steps)
        room = rollout_frame_room(hp.rollout_steps)
        if self.frames is not None and room > self.frames.room:
            self.frames = self.frames.resized(room)
        self.demos.configure(hp)
        self.hp = hp

    def add(self, transition: Transition) -> None:
        """One transition of the rollout; past RolloutSteps (training fell behind), the
        oldest leave: they are the furthest from the policy an update would learn. An image
        brain's names its states' frames: one whose frames never arrived (dropped while the
        trainer was behind) is not kept."""
        if self.frames is None:
            if isinstance(transition.obs, bytes):
                transition = transition.unpacked()
            if not self.demos.take(transition, self.hp):
                self.rollout.append(transition)
            return
        refs = self.frames.held_refs(transition.obs, transition.next_obs)
        if refs is not None:
            self.rollout.append(transition._replace(obs=refs[0], next_obs=refs[1]))

    def add_frame(self, frame: Frame) -> None:
        """Keep an image brain's new frame; transitions naming the one it overwrites leave
        (the ring holds two frames a transition, more than a rollout needs)."""
        self.frames.add(
            frame.serial,
            np.frombuffer(frame.pixels, np.uint8),
            np.frombuffer(frame.vector, np.float32),
        )
        oldest = self.frames.oldest_held()
        while self.rollout and self.rollout[0].obs.min() < oldest:
            self.rollout.popleft()

    # -- rounds -----------------------------------------------------------------------------

    def start_round(self, batches: int = 1) -> Round | CloningRound | None:
        """An update on the rollout as it is (``batches`` is the DQN's folding: an update
        already takes every transition there is), or the cloning that is due before it (the
        rollout then waits for the next). None if it holds less than a minibatch."""
        hp = self.hp
        if self.demos.pretraining(hp):
            return CloningRound(hp.demo_pretrain_steps)
        if self.frames is not None:  # an NPC slow to send may name frames the ring lost
            held = self.frames.held_refs
            kept = [t for t in self.rollout if held(t.obs, t.next_obs) is not None]
            if len(kept) < len(self.rollout):
                self.rollout = collections.deque(kept, maxlen=self.rollout.maxlen)
        if len(self.rollout) < hp.mini_batch_size:
            return None
        started = time.perf_counter()
        taken = list(self.rollout)
        self.rollout.clear()  # the update owns them: what arrives next is the next rollout
        obs = np.stack([t.obs for t in taken])
        next_obs = np.stack([t.next_obs for t in taken])
        last_action = np.array([t.last_action for t in taken], np.int64)
        action = np.array([t.action for t in taken], np.int64)
        next_last = np.array(
            [t.action if t.next_last_action is None else t.next_last_action for t in taken],
            np.int64,
        )
        reward = np.array([t.reward for t in taken], np.float32)
        done = np.array([t.done for t in taken], np.float32)
        ends = np.array([t.done or t.truncated for t in taken])
        instance = np.array([t.instance for t in taken], np.int64)
        follows = continuations(instance, obs, next_obs, ends)  # on frame serials, if images
        if self.frames is not None:
            obs, next_obs = self.frames.states(obs), self.frames.states(next_obs)
        states = torch.from_numpy(encode_states(obs, last_action, hp)).to(self.device)
        next_states = torch.from_numpy(encode_states(next_obs, next_last, hp)).to(self.device)
        actions = torch.from_numpy(np.maximum(action - 1, 0)).to(self.device)
        continuous = torch.from_numpy(
            np.array([t.continuous for t in taken], np.float32).reshape(len(taken), -1)
        ).to(self.device)
        with torch.no_grad():
            seen = self.net.features(states)
            values = self.net.critic(seen).squeeze(1).cpu().numpy()
            next_values = self.net.critic(self.net.features(next_states)).squeeze(1).cpu().numpy()
            learners, _ = self.net.policy(seen, actions, continuous)
        # The answering policy's, where the transition carries it (the game played its draw):
        # PPO's ratio is then exact for a game that played on while an update ran.
        carried = np.array([np.nan if t.log_prob is None else t.log_prob for t in taken])
        old_log_probs = torch.where(
            torch.from_numpy(np.isnan(carried)).to(self.device),
            learners,
            torch.from_numpy(carried.astype(np.float32)).to(self.device),
        )
        found = advantages(reward, values, next_values, done, follows, hp.gamma, hp.gae_lambda)
        rate = hp.learning_rate * hp.learning_rate_decay**self.rounds
        for group in self.optimizer.param_groups:
            group["lr"] = rate
        minibatches = []
        for _ in range(hp.epochs):
            order = self.rng.permutation(len(taken))
            # Full minibatches only (a short last one would weigh its few transitions more);
            # each pass drops a different remainder.
            whole = len(order) // hp.mini_batch_size * hp.mini_batch_size
            minibatches += list(order[:whole].reshape(-1, hp.mini_batch_size))
        return Round(
            states,
            actions,
            continuous,
            old_log_probs,
            torch.from_numpy(found).to(self.device),
            torch.from_numpy(found + values).to(self.device),
            minibatches,
            time.perf_counter() - started,
        )

    def step_round(self, round_: Round | CloningRound) -> None:
        """The update's next minibatch: one gradient step."""
        hp = self.hp
        started = time.perf_counter()
        if isinstance(round_, CloningRound):
            loss = self._cloning_loss()
            self._step(loss, "the cloning loss")
            round_.losses.append(float(loss.detach()))
            round_.seconds += time.perf_counter() - started
            return
        index = torch.from_numpy(round_.minibatches[len(round_.losses)]).to(self.device)
        states, actions = round_.states[index], round_.actions[index]
        advantage = round_.advantages[index]
        if len(advantage) > 1:
            advantage = (advantage - advantage.mean()) / (advantage.std() + 1e-8)
        seen = self.net.features(states)
        log_prob, entropy = self.net.policy(seen, actions, round_.continuous[index])
        ratio = torch.exp(log_prob - round_.old_log_probs[index])
        surrogate = torch.min(
            ratio * advantage, torch.clamp(ratio, 1 - hp.clip_range, 1 + hp.clip_range) * advantage
        )
        value_loss = torch.nn.functional.mse_loss(
            self.net.critic(seen).squeeze(1), round_.returns[index]
        )
        loss = -surrogate.mean() + hp.value_coef * value_loss - hp.entropy_coef * entropy.mean()
        if len(self.demos) and self.imitation_weight > 0:
            loss = loss + self.imitation_weight * self._cloning_loss()
        self._step(loss, "the PPO loss")
        round_.losses.append(float(loss.detach()))
        round_.seconds += time.perf_counter() - started

    @property
    def imitation_weight(self) -> float:
        """The cloning term's weight in this update: DemoWeight x DemoDecay^(updates so far
        + 1), so DemoDecay 0 leaves the pre-training alone."""
        return self.hp.demo_weight * self.hp.demo_decay ** (self.rounds + 1)

    def _cloning_loss(self) -> torch.Tensor:
        """The actor's negative log-likelihood of a minibatch of demonstrated actions."""
        hp = self.hp
        shown = self.demos.store.shown(hp.mini_batch_size, self.rng)
        states = torch.from_numpy(encode_states(shown.obs, shown.last_action, hp)).to(self.device)
        actions = torch.from_numpy(np.maximum(shown.action.astype(np.int64) - 1, 0))
        continuous = torch.from_numpy(shown.continuous).to(self.device)
        log_prob, _ = self.net.policy(
            self.net.features(states), actions.to(self.device), continuous
        )
        return -log_prob.mean()

    def _step(self, loss: torch.Tensor, what: str) -> None:
        """One gradient step of ``loss`` (WeightsDiverged, not applied, if it is not finite)."""
        if not torch.isfinite(loss):
            self._keep_finite()  # an earlier step of the round may have left them so
            raise WeightsDiverged(
                f"{what} was not finite (rewards far too large, or a learning rate too "
                "high?): this step was not applied"
            )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.hp.max_grad_norm > 0:
            nn.utils.clip_grad_norm_(self.net.parameters(), self.hp.max_grad_norm)
        self.optimizer.step()
        with torch.no_grad():  # held in range as a parameter, so its gradient never stops
            self.net.log_std.clamp_(*LOG_STD_RANGE)

    def finish_round(self, round_: Round | CloningRound) -> RoundOutcome:
        started = time.perf_counter()
        if isinstance(round_, Round):  # updates count (LearningRateDecay, DemoDecay)
            self.rounds += 1
        self._keep_finite()
        return RoundOutcome(
            loss=sum(round_.losses) / max(1, len(round_.losses)),
            epochs=len(round_.losses),
            buffer_fill=len(self.rollout),
            seconds=round_.seconds + time.perf_counter() - started,
        )

    def train_round(self, stopping: Callable[[], bool] = lambda: False) -> RoundOutcome | None:
        """A whole update at once: what tests use; a trainer runs it a slice at a time."""
        round_ = self.start_round()
        if round_ is None:
            return None
        while not round_.finished and not (round_.losses and stopping()):
            self.step_round(round_)
        return self.finish_round(round_)

    def _keep_finite(self) -> None:
        """Both networks back at their last finite weights (and a fresh optimizer) if a step
        left either non-finite: WeightsDiverged. Else the finite copy becomes these."""
        if all(torch.isfinite(p).all() for p in self.net.parameters()):
            self._finite_state = _copied(self.net)
            return
        self.net.load_state_dict(self._finite_state)
        self.optimizer = _adam(self.net, self.hp.learning_rate)
        raise WeightsDiverged(
            "the weights became non-finite (rewards far too large, or a learning rate too "
            "high?): back to the last finite actor and critic, with a fresh optimizer"
        )

    # -- weights and checkpoints ------------------------------------------------------------

    def weights(self) -> Snapshot:
        """The actor, for the serving process: its logits are what answers sample from."""
        self._last_finite = Snapshot(actor_weights(self.net, self.hp.activation))
        return self._last_finite

    def checkpoint(self, with_buffer: bool) -> tuple[dict, dict, dict | None, dict[str, Any]]:
        """What a checkpoint holds (``server/storage/checkpoints.py``): the actor it answers
        with, both networks and Adam's state. Not the rollout in progress: at most
        RolloutSteps transitions of the policy as it was, which the restored brain collects
        afresh (its trajectories' instance numbers would not survive a restart anyway)."""
        learner = {
            **prefixed("net", self.net.state_dict()),
            **adam_arrays(self.net, self.optimizer),
        }
        demo_arrays, demo_facts = self.demos.checkpoint()
        learner.update(demo_arrays)
        facts = {
            "rounds": self.rounds,
            "rng": self.rng.bit_generator.state,
            "buffer_fill": 0,
            **demo_facts,
        }
        return to_arrays(self.weights()), learner, None, facts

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
    ) -> "PPOLearner":
        """The learner a checkpoint holds. ValueError (or torch's RuntimeError) if its arrays
        do not fit the networks ``hp`` and ``obs_width`` give."""
        made = cls(hp, obs_width, device, seed, frame_shape=frame_shape)
        made.net.load_state_dict(unprefixed("net", learner))
        load_adam_arrays(made.net, made.optimizer, learner)
        made.rounds = int(facts["rounds"])
        made.rng.bit_generator.state = facts["rng"]
        made.demos = Demonstrations.from_checkpoint(hp, obs_width, learner, facts)
        made._finite_state = _copied(made.net)
        made._last_finite = made.weights()
        return made


def _copied(net: nn.Module) -> dict[str, torch.Tensor]:
    return {key: value.detach().clone() for key, value in net.state_dict().items()}


def _adam(net: nn.Module, rate: float) -> torch.optim.Adam:
    return torch.optim.Adam(net.parameters(), lr=rate, eps=1e-5)
