"""One agent's brain, as the event loop holds it: hyperparameters, counters, weights.

The other half, the ``Learner`` (replay buffer, network, optimizer), lives in the training
process (``server/trainer.py``). This half encodes transitions, answers predictions from the
newest weights snapshot (a NumPy forward pass, no lock, no waiting for a round), decides
between tuning and rebuilding, and turns everything the learner must know into messages.
A rebuild or reset starts a new ``generation``; whatever the trainer still does for an older
one is ignored when it comes back.
"""

import collections
from typing import NamedTuple

import numpy as np

from protocol.hyperparameters import Hyperparameters
from protocol.inbound import CallLearningEngine, Observation
from protocol.outbound import BrainStatus, Loss, Prediction
from protocol.wire import ProtocolError
from server import qnet
from server.encoding import encode_state, observation_features, observation_width
from server.learner import RoundOutcome, Snapshot, Transition, build_network

# Which hyperparameters change the network itself (a rebuild), and which a running brain
# takes from its next round. Every Hyperparameters field is in exactly one of the two.
_REBUILT_BY = {
    "Layers": "layers",
    "Nodes": "nodes",
    "MaxActions": "max_actions",
    "Activation": "activation",
    "Dueling": "dueling",
    "NoisyNets": "noisy_nets",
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
    "PriorityBetaRounds": "priority_beta_rounds",
    "NSteps": "n_steps",
    "ReplayRatio": "replay_ratio",
    "LearningStarts": "learning_starts",
    "TargetUpdate": "target_update",
    "Tau": "tau",
    "DoubleDqn": "double_dqn",
    "LossFunction": "loss_function",
    "GradClip": "grad_clip",
    "LearningRateDecay": "learning_rate_decay",
    "EpsilonStart": "epsilon_start",
    "EpsilonEnd": "epsilon_end",
    "EpsilonDecaySteps": "epsilon_decay_steps",
}


class Note(NamedTuple):
    """Something the game should read in a ReceiveLog: level ``info`` or ``warning``."""

    level: str
    message: str


class Brain:
    """A named DQN brain. ``messages`` collects what the trainer must be sent."""

    def __init__(self, name: str, hp: Hyperparameters, obs_width: int, seed: int):
        self.name = name
        self.hp = hp
        self.seed = seed
        self.generation = 0
        self.step = 0
        self.train_step = 0
        self.model_version = 0
        self.last_loss: float | None = None
        self.pending_rounds = 0
        self.rounds_skipped = 0
        self.buffer_fill = 0  # mirrors the learner's buffer, which fills the same way
        self.last_observations: Observation | None = None
        self.newest_features = np.zeros(0, np.float32)  # the last observe's new observation
        self.reported_unknown: set[str] = set()
        self.messages: list[tuple] = []
        self._explore_rng = np.random.default_rng(seed)
        self._chain: collections.deque[Transition] = collections.deque()  # for n-step returns
        self._step_credit = 0.0  # gradient steps owed under ReplayRatio
        self._new_learner(obs_width)

    # -- transitions and predictions ------------------------------------------------------

    def observe(self, call: CallLearningEngine, hp: Hyperparameters) -> list[Note]:
        """Store a validated transition under ``hp``. Returns what the game should be told."""
        notes = self._apply(hp, observation_width(call.observations, hp))
        previous = call.previous_observations
        if previous is None:
            previous = self.last_observations
        self.newest_features = observation_features(call.observations, self.hp)
        transition = Transition(
            observation_features(previous, self.hp),
            call.last_action,
            call.action_selected,
            call.reward,
            self.newest_features,
            call.done,
        )
        for stored in self._n_step(transition, ends=call.done or call.truncated):
            self.messages.append(("add", self.name, self.generation, stored.packed()))
            self.buffer_fill = min(self.buffer_fill + 1, self.hp.buffer_size)
            self.stored_since_build += 1
        self.step += 1
        # After an episode ends, nothing carries over: the next call must say where it starts.
        self.last_observations = None if call.done or call.truncated else call.observations
        return notes

    def _n_step(self, transition: Transition, ends: bool) -> list[Transition]:
        """The transitions to store once ``transition`` joins the chain of the last n.

        A chain holds consecutive one-step transitions of one episode; when it holds NSteps of
        them, its first becomes an n-step transition. When the episode ends (Done: no
        bootstrap; Truncated: bootstrap) every transition left is stored with the rewards it
        has. A transition that does not continue the chain (another NPC on the same agent
        name, a game that jumped) first ends the chain as if truncated.
        """
        n = self.hp.n_steps
        if n == 1:
            return [transition]
        chain, stored = self._chain, []
        if chain and not (
            transition.last_action == chain[-1].action
            and np.array_equal(transition.obs, chain[-1].next_obs)
        ):
            stored += self._flush_chain()
        chain.append(transition)
        if ends:
            stored += self._flush_chain()
        elif len(chain) == n:
            stored.append(self._n_step_transition(list(chain)))
            chain.popleft()
        return stored

    def _flush_chain(self) -> list[Transition]:
        chain = list(self._chain)
        self._chain.clear()
        return [self._n_step_transition(chain[i:]) for i in range(len(chain))]

    def _n_step_transition(self, chain: list[Transition]) -> Transition:
        gamma = self.hp.gamma
        first, last = chain[0], chain[-1]
        reward = sum(gamma**k * t.reward for k, t in enumerate(chain))
        return Transition(
            first.obs,
            first.last_action,
            first.action,
            reward,
            last.next_obs,
            last.done,
            next_last_action=last.action,
            steps=len(chain),
        )

    def check_observation(self, obs: Observation, field: str = "Observations") -> None:
        """Refuse an observation this brain's network cannot take."""
        width = observation_width(obs, self.hp)
        if width != self.obs_width:
            raise ProtocolError.single(
                field,
                f"encodes to {width} inputs but brain '{self.name}' takes "
                f"{self.obs_width} (send CallLearningEngine to change its shape)",
            )

    def predict(self, obs: Observation, last_action: int) -> Prediction:
        """The greedy answer for state (obs, last_action) from the newest complete weights
        (Predict: with noisy nets, from their means)."""
        features = observation_features(obs, self.hp)
        return self.predict_features(features, last_action, greedy=True)

    def predict_features(
        self, features: np.ndarray, last_action: int, greedy: bool = False
    ) -> Prediction:
        """The answer for an observation already encoded (``newest_features`` after observe);
        with noisy nets, through this round's noise unless ``greedy``."""
        weights = self.greedy_weights if greedy else self.weights
        q = qnet.q_values(weights, encode_state(features, last_action, self.hp))[0]
        return Prediction(
            agent=self.name,
            action=int(np.argmax(q)) + 1,
            q_values=q.tolist(),
            model_version=self.model_version,
            step=self.step,
            pending_rounds=self.pending_rounds,
        )

    def epsilon(self) -> float:
        """The exploration schedule's chance of a random answer now (linear in transitions)."""
        hp = self.hp
        fraction = min(1.0, self.step / hp.epsilon_decay_steps)
        return hp.epsilon_start + (hp.epsilon_end - hp.epsilon_start) * fraction

    def explore(self, prediction: Prediction) -> Prediction:
        """With the schedule's chance, answer a uniformly random action instead (Explored)."""
        chance = self.epsilon()
        if chance <= 0 or self._explore_rng.random() >= chance:
            return prediction
        action = int(self._explore_rng.integers(1, self.hp.max_actions + 1))
        return prediction.model_copy(update={"action": action, "explored": True})

    def ready_to_train(self) -> bool:
        hp = self.hp
        return self.buffer_fill >= hp.batch_size and self.stored_since_build >= hp.learning_starts

    def rounds_due(self) -> int:
        """Rounds this transition schedules: one, or as many as ReplayRatio has built up."""
        hp = self.hp
        if hp.replay_ratio == 0:
            return 1
        self._step_credit += hp.replay_ratio
        rounds = int(self._step_credit // hp.epochs)
        self._step_credit -= rounds * hp.epochs
        return rounds

    # -- training results -----------------------------------------------------------------

    def round_done(self, generation: int, outcome: RoundOutcome | None) -> Loss | None:
        """The trainer answered one "train". Returns the round's ReceiveLoss, if one applied."""
        if generation != self.generation:
            return None  # rebuilt or reset since: those rounds were already forgotten
        self.pending_rounds = max(0, self.pending_rounds - 1)
        if outcome is None:
            return None
        if outcome.weights is not None:  # else the next round's weights are on their way
            self._use_weights(outcome.weights, outcome.greedy_weights)
        self.model_version += 1
        self.train_step += outcome.epochs
        self.last_loss = outcome.loss
        return Loss(
            agent=self.name,
            loss=outcome.loss,
            train_step=self.train_step,
            epochs=outcome.epochs,
            buffer_fill=outcome.buffer_fill,
            model_version=self.model_version,
            pending_rounds=self.pending_rounds,
            round_ms=round(outcome.seconds * 1000, 3),
        )

    def round_failed(self, generation: int, owed: Snapshot | None = None) -> bool:
        """A round failed in the trainer. True if it was this generation's.

        ``owed``: the weights an earlier round left for this one to bring (with the steps
        this round applied before it failed)."""
        if generation != self.generation:
            return False
        self.pending_rounds = max(0, self.pending_rounds - 1)
        if owed is not None:
            self._use_weights(*owed)
        return True

    def _use_weights(self, weights: qnet.Weights, greedy: qnet.Weights | None) -> None:
        """Answer from ``weights``; Predict from ``greedy`` (noisy nets' means), else the same."""
        self.weights = weights
        self.greedy_weights = greedy or weights

    # -- lifecycle ------------------------------------------------------------------------

    def reset(self) -> None:
        """Fresh weights, empty buffer, counters at zero; same name and hyperparameters."""
        self._new_learner(self.obs_width)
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
            buffer_fill=self.buffer_fill,
            pending_rounds=self.pending_rounds,
            rounds_skipped=self.rounds_skipped,
            clients=clients,
            observation_width=self.obs_width,
            hyperparameters=self.hp,
        )

    def _apply(self, hp: Hyperparameters, obs_width: int) -> list[Note]:
        old = self.hp
        if hp == old and obs_width == self.obs_width:
            return []
        rebuilt = [
            f"{key} {getattr(old, name)} -> {getattr(hp, name)}"
            for key, name in _REBUILT_BY.items()
            if getattr(old, name) != getattr(hp, name)
        ]
        if obs_width != self.obs_width:
            rebuilt.append(f"observation width {self.obs_width} -> {obs_width}")
        tuned = [
            f"{key} {getattr(old, name)} -> {getattr(hp, name)}"
            for key, name in _APPLIED_NEXT_ROUND.items()
            if getattr(old, name) != getattr(hp, name)
        ]
        self.hp = hp
        notes = []
        if hp.n_steps != old.n_steps:
            self._chain.clear()  # partial sums of the old n are not worth storing
        if rebuilt:
            dropped = self.buffer_fill
            self._new_learner(obs_width)
            notes.append(
                Note(
                    "warning",
                    f"brain '{self.name}' rebuilt ({', '.join(rebuilt)}): new network with "
                    f"fresh weights and an empty replay buffer ({dropped} transitions dropped)",
                )
            )
        else:
            self.buffer_fill = min(self.buffer_fill, hp.buffer_size)
            self.messages.append(("configure", self.name, self.generation, hp.to_wire()))
        if tuned:
            notes.append(
                Note(
                    "info", f"brain '{self.name}': {', '.join(tuned)}, applied from the next round"
                )
            )
        return notes

    def _new_learner(self, obs_width: int) -> None:
        """A new generation: fresh initial weights here, and a learner built from them there."""
        self.generation += 1
        self._chain.clear()
        self.obs_width = obs_width
        self.buffer_fill = 0
        self.stored_since_build = 0  # LearningStarts counts for each new network
        self.pending_rounds = 0
        seed = self.seed + self.generation
        net = build_network(self.hp, obs_width, seed)
        self._use_weights(
            qnet.snapshot(net), qnet.snapshot(net, greedy=True) if self.hp.noisy_nets else None
        )
        self.messages.append(
            ("create", self.name, self.generation, self.hp.to_wire(), obs_width, seed)
        )
