"""One agent's brain, as the event loop holds it: hyperparameters, counters, weights.

The other half, the ``Learner`` (replay buffer, network, optimizer), lives in a training
process (``server/learning/trainer.py``). This half stores validated transitions (through the n-step
accumulator), answers predictions from the newest weights snapshot (a NumPy forward pass, no
lock, no waiting for a round), and turns all that its learner must know into messages
(``messages``, which the registry sends). It never touches torch: its first weights come from
the learner that builds them, and until they arrive it answers with Q-values of 0.

Each learner it asks for (when it is made, rebuilt, reset, or restored after its training
process was lost) has a generation of its own; answers for an older one are ignored.
"""

import collections
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from protocol.hyperparameters import Algorithm, Change, Hyperparameters, changes
from protocol.inbound import CallLearningEngine, Observation
from protocol.limits import Limits
from protocol.outbound import BrainSecond, BrainStatus, Loss, Prediction
from protocol.wire import ProtocolError
from server.brains.instances import Instances, Trajectory
from server.brains.metrics import Tally
from server.common.continuous import (
    HALF_LOG_2PI,
    LOG_STD_RANGE,
    from_bounds,
    same_values,
    to_bounds,
)
from server.common.encoding import encode_state, observation_features, observation_width
from server.common.frames import Frame, FrameHistory, frame_room, frame_text
from server.common.messages import (
    Add,
    BrainFailed,
    Configure,
    Counters,
    Create,
    Created,
    Load,
    RoundFailed,
    Saved,
    ToLearner,
    Totals,
    Train,
    Trained,
    Transition,
    Untrained,
)
from server.common.messages import Frame as FrameMessage
from server.common.weights import Snapshot, Weights, q_values
from server.storage.wal import Batch, Entry, Journal, Segment

BUILDING = "its learner is being built"
MAX_PREDICT_STACKS = 64  # an image brain's Predict stacks: one per connection, the newest
MOST_INSTANCES = Limits.model_fields["max_instances"].default
# An image brain's NPCs each hold a frame stack: no more of them than of Predict's stacks.
MOST_IMAGE_INSTANCES = MAX_PREDICT_STACKS
# The journal header's keys that name the brain's network (server/storage/wal.py): a change rewrites
# it.
IDENTITY = ("agent", "hyperparameters", "obs_width", "frame_shape", "seed", "builds")


def _softmax(logits: np.ndarray) -> np.ndarray:
    """The policy's probabilities; uniform for logits that are not finite (weights a failed
    round left behind must not stop the brain answering)."""
    if not np.isfinite(logits).all():
        return np.full(len(logits), 1.0 / len(logits))
    shifted = np.exp(logits - logits.max(), dtype=np.float64)
    return shifted / shifted.sum()


def _finite(values: np.ndarray) -> np.ndarray:
    """Means or log deviations a failed round left non-finite, as 0 (the bounds' middle, a
    deviation of 1): the brain must go on answering."""
    return np.nan_to_num(np.asarray(values, np.float64), nan=0.0, posinf=0.0, neginf=0.0)


def _saved_instances(saved: Any) -> list[tuple[str, tuple[float, ...] | str]]:
    """A checkpoint's remembered NPCs, as ``loop_state`` wrote them. ValueError if they are not
    (a damaged meta.json): the checkpoint is then set aside, not half-read."""
    if not isinstance(saved, dict):
        raise ValueError("its instances are not a map of names to observations")
    found = []
    for name, obs in saved.items():
        if isinstance(obs, list) and all(isinstance(x, int | float) for x in obs):
            found.append((str(name), tuple(float(x) for x in obs)))
        elif isinstance(obs, str) and obs.isdigit():
            found.append((str(name), obs))
        else:
            raise ValueError(f"instance {str(name)[:64]!r} remembers no observation")
    return found


def _as_json(obs: tuple[float, ...] | str) -> list[float] | str:
    return list(obs) if isinstance(obs, tuple) else obs


def _hwc(frame_shape: tuple[int, int, int]) -> list[int]:
    channels, height, width = frame_shape
    return [height, width, channels]


class Note(NamedTuple):
    """Something the game should read in a ReceiveLog: level ``info`` or ``warning``."""

    level: str
    message: str


class Brain:
    """A named DQN brain. ``next_generation`` gives a generation no learner has had."""

    def __init__(
        self,
        name: str,
        hp: Hyperparameters,
        obs_width: int,
        seed: int,
        next_generation: Callable[[], int],
        checkpoint: Path | None = None,
        frame_shape: tuple[int, int, int] | None = None,
        journal: bool = True,
        build: int = 1,
        disk_journal: bool = True,
        most_instances: int = MOST_INSTANCES,
    ):
        """A new brain; or, with ``checkpoint``, the one it holds (``resume`` then gives it its
        counters) with a learner loaded from it. ``frame_shape``: an image brain's frames, (C,
        H, W) after preprocessing; its ``obs_width`` is then its VectorObservations' count.
        ``journal``: keep the transitions no checkpoint holds yet, for a lost learner and for
        the journal on disk (``server/storage/wal.py``; ``disk_journal`` False: none is written, so
        no entry waits in memory for it). ``build``: a new brain's build number (a brain made
        again from its journal alone is of the build its journal says). ``most_instances``:
        the NPCs it remembers at once (MaxInstances, ``server/brains/instances.py``)."""
        self.name = name
        self.hp = hp
        self.frame_shape = frame_shape
        self._most_instances = most_instances
        self.instances = Instances(most_instances)  # each NPC's episode in progress
        self.said_instances_full = False  # a warning that MaxInstances forgot one, said once
        self.said_departures = False  # a PPO brain's note on actions it did not propose
        self._serial = 0  # the next frame's
        self._predict_stacks: collections.OrderedDict[str, FrameHistory] = collections.OrderedDict()
        self.seed = seed
        self._next_generation = next_generation
        self.builds = 0  # learners asked for with fresh weights: each has a seed of its own
        # The highest build its folder has held: a fresh network numbers past it, so that a
        # brain brought back to an earlier build (LoadBrain previous-build) and then rebuilt
        # never takes a number, and so a checkpoint or journal, of another network.
        self.builds_seen = 0
        self.step = 0
        self.train_step = 0
        self.model_version = 0
        self.last_loss: float | None = None
        self.rounds_skipped = 0
        self.rounds_folded = 0
        self._owed_rounds = 0  # rounds due while too many waited: the next one's sample holds them
        self.transitions_dropped = 0
        self.behind = False  # its transitions were last dropped, the trainer being behind
        # The last observe's new observation, whichever NPC sent it: what a Lockstep answer
        # falls back on when another call rebuilt the brain while it waited.
        self.newest_features = np.zeros(0, np.float32)
        self.reported_unknown: set[str] = set()
        self.reported_foreign: set[str] = set()  # another algorithm's keys, said ignored
        self.given: dict | None = None  # the hyperparameter keys that gave ``hp``, as sent
        self.messages: list[ToLearner] = []
        self.snapshot: Snapshot | None = None  # None until its learner's first weights arrive
        self.weights_lag = 0  # rounds done since the weights it answers from (WeightsLag)
        self._explore_rng = np.random.default_rng(seed)
        self._step_credit = 0.0  # gradient steps owed under ReplayRatio
        self._rollout_fill = 0  # a PPO brain's transitions since it last asked for an update
        # Whether this network stored an own transition yet (a DQN learner pre-trains on its
        # demonstrations at its next round then; a PPO brain asks for a round of cloning).
        self._own_stored = False
        self._cloning_due = False
        self.saved_at: str | None = None  # when its newest checkpoint was written (UTC)
        self.checkpoint: Path | None = None  # that checkpoint, while it is of this network
        self.unsaved = True  # it changed since its last checkpoint was asked for
        self._checkpoint_fill = 0  # what its checkpoint holds of its buffer
        self._checkpoint_demos = 0  # and of its demonstrations
        self._checkpoint_counters = (0, 0, 0)  # its (ModelVersion, TrainStep, stored_since_build)
        # The Adds its checkpoint does not hold yet, each with its number since the build (a
        # vector brain's, on local training processes): a training process that is lost takes
        # its buffer with it, and its replacement is sent these again after the checkpoint's.
        # Bounded by the buffer's size: older ones would have left the buffer anyway.
        self._journals = journal
        self._disk_journal = journal and disk_journal
        self._journal: collections.deque[Entry] = collections.deque(maxlen=hp.buffer_capacity)
        # Its demonstrations no checkpoint holds yet, apart: own transitions never push one out.
        self._demo_journal: collections.deque[Entry] = collections.deque(maxlen=hp.demo_buffer_size)
        # What the journal on disk does not hold yet (Adds, and an image brain's Frames), and
        # the batch being written: an image brain keeps its entries only until they are
        # written (frames are large), a vector brain keeps them in ``_journal`` too.
        self._unflushed: collections.deque[Entry] = collections.deque(
            maxlen=self._journal_room(hp.buffer_capacity)
        )
        self._flushing: Batch | None = None
        self.journal_build: int | None = None  # the build whose header the journal holds
        self.journal_seq = 1  # the next flush's number
        self._journal_header: dict[str, Any] | None = None
        self.last_used = time.monotonic()
        self.tally = Tally()  # for TensorBoard and the dashboard (server/brains/metrics.py)
        if checkpoint is None:
            self.builds = build - 1
            self._fresh_learner(obs_width)
        else:
            self.builds = 1
            self.stored_since_build = 0
            self._learner(obs_width, None, checkpoint)

    # -- transitions and predictions ------------------------------------------------------

    def trajectory(self, instance: str, named: bool = True) -> tuple[Trajectory, int]:
        """``instance``'s episode in progress (a new one on its first call), for a call that
        was checked whole, and how many others were forgotten to make room (MaxInstances):
        their n-step chains are stored first. ``named``: the game named it (Instance), so it
        outlives its connection and goes into checkpoints; else it is the connection's."""
        trajectory, forgotten = self.instances.take(instance, named)
        for gone in forgotten:
            self._end_chain(gone)
        return trajectory, len(forgotten)

    def forget_instance(self, instance: str) -> None:
        """Its connection went away (the instance was the connection's id): store its n-step
        chain and forget it."""
        gone = self.instances.pop(instance)
        if gone is not None:
            self._end_chain(gone)

    def _end_chain(self, trajectory: Trajectory) -> None:
        for transition in trajectory.nstep.flush(self.hp.gamma):
            self._store(transition, keep=True)

    def observe(
        self,
        call: CallLearningEngine,
        trajectory: Trajectory,
        old: np.ndarray | None,
        new: np.ndarray,
        keep: bool = True,
    ) -> bool:
        """Take a validated transition of ``trajectory``'s NPC whose old and new observations
        are encoded (``old`` None: the call starts an episode, and stores nothing). ``keep``
        False: answer it, count it, but store nothing (the trainer is too far behind). True if
        it was a transition."""
        # Whether the transition starts from the state this NPC was last answered in (the
        # answer's draw is then the action it learns from, if the game played it).
        answered_here = (
            old is not None
            and trajectory.last_observations is not None
            and (old is trajectory.features or np.array_equal(old, trajectory.features))
        )
        self.newest_features = trajectory.features = new
        self._record(call, trajectory, old, new, keep, answered_here)
        # After an episode ends, nothing carries over: the next call says where it starts.
        ended = call.done or call.truncated
        trajectory.last_observations = None if ended else call.observations
        return old is not None

    def observe_frames(
        self,
        call: CallLearningEngine,
        trajectory: Trajectory,
        previous: Frame | None,
        new: Frame,
        keep: bool = True,
    ) -> bool:
        """An image brain's ``observe``: ``previous`` as sent (None: omitted, so the stack
        goes on, or the call starts an episode). A previous frame that is not the stack's
        newest starts a new stack from it. Each new frame goes to the learner once."""
        history = trajectory.history
        answered_here = history is not None and (
            previous is None or history.newest.same_as(previous)
        )
        if previous is not None and (history is None or not history.newest.same_as(previous)):
            history = FrameHistory(self.hp.frame_stack, self._send(previous, keep), previous)
        if history is None:  # the episode's first call: its first state, nothing stored
            history = FrameHistory(self.hp.frame_stack, self._send(new, keep), new)
            old = None
        else:
            old = history.refs()
            history.push(self._send(new, keep), new)
        self.newest_features = history.state()  # an image NPC's state is its stack
        self._record(call, trajectory, old, history.refs(), keep, answered_here)
        trajectory.history = None if call.done or call.truncated else history
        trajectory.last_observations = None  # the stack is what it remembers
        return old is not None

    def _send(self, frame: Frame, keep: bool) -> int:
        """A new frame's serial; the frame goes to the learner unless nothing is kept."""
        serial, self._serial = self._serial, self._serial + 1
        if keep and self.failed is None:
            pixels, vector = frame.pixels.tobytes(), frame.vector.astype(np.float32).tobytes()
            message = FrameMessage(self.name, self.generation, serial, pixels, vector)
            self.messages.append(message)
            if self._disk_journal:  # numbered as the next Add: the transitions naming it follow
                self._unflushed.append(Entry(self.stored_since_build + 1, message))
        return serial

    def _record(
        self,
        call: CallLearningEngine,
        trajectory: Trajectory,
        old: np.ndarray | None,
        new: np.ndarray,
        keep: bool,
        answered_here: bool,
    ) -> None:
        """Store the transition (``old`` None: none, the call starts an episode).
        ``answered_here``: it starts from the state of the NPC's last answer, whose draw it
        learns from where the game played it."""
        if old is None:
            return
        # The answer was for the state of these features and its LastAction.
        answered_here = answered_here and call.last_action == trajectory.answered_with
        # A teacher's move is learnt as played, whatever the engine proposed.
        played_draw = (
            answered_here and not call.demonstration and self._played_proposal(call, trajectory)
        )
        transition = Transition(
            old,
            call.last_action,
            call.action_selected or 0,  # none: MaxActions 0, its actions all continuous
            call.reward,
            new,
            call.done,
            instance=trajectory.number,
            truncated=call.truncated,
            continuous=self._continuous_played(call, trajectory, played_draw),
            log_prob=trajectory.proposed_log_prob if played_draw else None,
        )
        ends = call.done or call.truncated
        chain = trajectory.nstep
        if call.demonstration:  # one-step: its learner builds a demonstration's n-step returns
            self._end_chain(trajectory)  # a person took over: the agent's own chain ends here
            self._store(transition._replace(demonstration=True), keep)
        else:
            cut = self.hp.n_step_cut and call.action_selected != trajectory.answered
            for stored in chain.push(transition, self.hp.n_steps, self.hp.gamma, ends, cut):
                self._store(stored, keep)
        self.step += 1
        self.tally.transition(call.reward)
        trajectory.episode_return += call.reward
        trajectory.episode_length += 1
        if ends:
            self.tally.episode(self.step, trajectory.episode_return, trajectory.episode_length)
            trajectory.episode_return, trajectory.episode_length = 0.0, 0

    def _continuous_played(
        self, call: CallLearningEngine, trajectory: Trajectory, played_draw: bool
    ) -> tuple[float, ...]:
        """The continuous values a transition learns from, in the policy's -1..1: the draw
        behind the NPC's last answer where the game played it from that answer's state
        (``played_draw``: the clip into the bounds undone), else what it played."""
        played = call.continuous_action_selected
        if not self.hp.continuous_actions or played is None:
            return ()
        if played_draw and trajectory.proposed is not None:
            return trajectory.proposed
        return tuple(from_bounds(played, self.hp).tolist())

    def _played_proposal(self, call: CallLearningEngine, trajectory: Trajectory) -> bool:
        """Whether the game played what a PPO brain's last answer to this NPC drew (its
        transition then carries the probability the answering policy gave it)."""
        return trajectory.proposed_log_prob is not None and not self.departed(call, trajectory)

    def departed(self, call: CallLearningEngine, trajectory: Trajectory) -> bool:
        """Whether the game played another action than the one proposed to this NPC,
        mid-episode (an episode's first action may come from anywhere: Predict, a script)."""
        in_episode = trajectory.last_observations is not None or trajectory.history is not None
        if not in_episode:
            return False
        answered, played = trajectory.answered_values, call.continuous_action_selected
        if (
            answered is not None
            and played is not None
            and not same_values(played, answered, self.hp)
        ):
            return True
        return trajectory.answered is not None and call.action_selected != trajectory.answered

    def _store(self, transition: Transition, keep: bool) -> None:
        if self.failed is not None:
            return  # its learner failed: nothing would take the transition
        if not keep:
            self.transitions_dropped += 1
            return
        add = Add(self.name, self.generation, transition.packed())
        self.messages.append(add)
        self._count_stored([add])
        if not transition.demonstration:
            self._rollout_fill += 1
            if not self._own_stored:  # its first own transition: a PPO brain's cloning is due
                self._own_stored = True
                self._cloning_due = (
                    self.hp.algorithm is Algorithm.PPO
                    and self.demonstrations > 0
                    and self.hp.demo_pretrain_steps > 0
                )
        self.stored_since_build += 1
        if self._journals:
            entry = Entry(self.stored_since_build, add)
            if self._disk_journal:
                self._unflushed.append(entry)
            if self.frame_shape is None:
                self._journal_of(add).append(entry)
        self.unsaved = True

    def _count_stored(self, adds: list[Add]) -> None:
        """What its learner holds after ``adds``: its buffer, and its demonstrations apart."""
        shown = sum(add.transition.demonstration for add in adds)
        self.demonstrations = min(self.demonstrations + shown, self.hp.demo_buffer_size)
        self.buffer_fill = min(self.buffer_fill + len(adds) - shown, self.hp.buffer_capacity)

    def _journal_of(self, add: Add) -> collections.deque[Entry]:
        return self._demo_journal if add.transition.demonstration else self._journal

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

    def predict_frame(self, frame: Frame, last_action: int, stream: str) -> Prediction:
        """An image brain's Predict. Each ``stream`` (a connection) stacks its own frames, so
        an evaluation never mixes with the episode being trained: LastAction 0 (no action
        yet) starts its stack afresh, as an episode's first frame."""
        stacks = self._predict_stacks
        history = stacks.pop(stream, None)
        if history is None or last_action == 0:
            history = FrameHistory(self.hp.frame_stack, 0, frame)
        else:
            history.push(0, frame)
        stacks[stream] = history
        while len(stacks) > MAX_PREDICT_STACKS:
            stacks.popitem(last=False)
        return self.predict_features(history.state(), last_action, greedy=True)

    def check_frame(self, frame: Frame, field: str = "Observations") -> None:
        """Refuse a frame this image brain's network cannot take."""
        if self.frame_shape is None:
            raise ProtocolError.single(
                field,
                f"is an image, but brain '{self.name}' takes {self.obs_width} numbers (send "
                "CallLearningEngine with images to make it an image brain)",
            )
        if frame.pixels.shape != self.frame_shape or len(frame.vector) != self.obs_width:
            raise ProtocolError.single(
                field,
                f"is a frame of {frame_text(frame.pixels.shape, len(frame.vector))} but brain "
                f"'{self.name}' takes {frame_text(self.frame_shape, self.obs_width)}",
            )

    def predict_features(
        self, features: np.ndarray, last_action: int, greedy: bool = False
    ) -> Prediction:
        """The answer for an observation already encoded (``newest_features`` after observe);
        with noisy nets, through this round's noise unless ``greedy``. A PPO brain's is its
        policy's most likely action and its continuous actions' means."""
        return self._prediction(self._outputs(features, last_action, greedy))

    def _outputs(self, features: np.ndarray, last_action: int, greedy: bool) -> np.ndarray:
        """The network's outputs for a state: a DQN's Q-values; a PPO policy's logits, then
        its continuous actions' means. Zeros until its learner's first weights arrive."""
        hp = self.hp
        if self.snapshot is None:
            return np.zeros(hp.max_actions + hp.continuous_actions, np.float32)
        weights = self.snapshot.greedy if greedy else self.snapshot.weights
        out = q_values(weights, encode_state(features, last_action, hp))[0]
        if hp.algorithm is Algorithm.DQN:
            self.tally.answered(float(out.max()))
        return out

    def _prediction(
        self,
        out: np.ndarray,
        action: int | None = None,
        continuous: np.ndarray | None = None,
        probabilities: np.ndarray | None = None,
    ) -> Prediction:
        """An answer from the network's outputs: its most likely action and the means of its
        continuous actions, unless ``action`` or ``continuous`` (the policy's, -1..1) say
        which were drawn instead (Explored: the discrete action is not the most likely).
        ``probabilities``: a PPO policy's, where the draw computed them already."""
        hp = self.hp
        ppo = hp.algorithm is Algorithm.PPO  # then ``out`` is its policy's
        logits, means = out[: hp.max_actions], out[hp.max_actions :]
        best = int(np.argmax(logits)) + 1 if hp.max_actions else None
        if hp.continuous_actions:
            values = to_bounds(_finite(means) if continuous is None else continuous, hp)
        return Prediction(
            agent=self.name,
            action=best if action is None else action,
            continuous_action=values.tolist() if hp.continuous_actions else None,
            q_values=[] if ppo else logits.tolist(),
            probabilities=(
                (_softmax(logits) if probabilities is None else probabilities).tolist()
                if ppo and hp.max_actions
                else []
            ),
            explored=action is not None and action != best,
            model_version=self.model_version,
            step=self.step,
            pending_rounds=self.pending_rounds,
        )

    def answer(
        self, features: np.ndarray, last_action: int, trajectory: Trajectory, instance: str
    ) -> Prediction:
        """A CallLearningEngine's answer for its NPC's new state: the policy's action,
        remembered so that the NPC's next transition tells whether the game followed it
        (NStepCut; a PPO brain's continuous sample), or the exploration schedule's random
        one."""
        out = self._outputs(features, last_action, greedy=False)
        if self.hp.algorithm is Algorithm.PPO:
            prediction = self._sample(out, trajectory)
        else:
            prediction = self.explore(self._prediction(out))
        trajectory.answered, trajectory.answered_with = prediction.action, last_action
        return prediction.model_copy(update={"instance": instance})

    def _sample(self, out: np.ndarray, trajectory: Trajectory) -> Prediction:
        """An on-policy brain's answer, drawn from its policy: a discrete action by its
        probabilities, continuous values from its Gaussian (the unclipped sample kept for
        the NPC's next transition). That transition learns from what the game played."""
        hp, rng = self.hp, self._explore_rng
        logits = out[: hp.max_actions]
        action = continuous = probabilities = None
        log_prob = 0.0  # of the draw, under the policy that answers: its update's old one
        if hp.max_actions:
            probabilities = _softmax(logits)
            action = int(rng.choice(hp.max_actions, p=probabilities)) + 1
            log_prob += math.log(max(probabilities[action - 1], 1e-300))
        if hp.continuous_actions:
            weights = self.snapshot.weights if self.snapshot is not None else None
            log_std = weights.log_std if weights is not None else None
            log_std = np.clip(
                _finite(log_std) if log_std is not None else np.zeros(hp.continuous_actions),
                *LOG_STD_RANGE,
            )
            noise = rng.standard_normal(hp.continuous_actions)
            continuous = _finite(out[hp.max_actions :]) + np.exp(log_std) * noise
            log_prob += float(np.sum(-0.5 * noise * noise - log_std - HALF_LOG_2PI))
        prediction = self._prediction(out, action, continuous, probabilities)
        trajectory.proposed_log_prob = log_prob
        if continuous is not None:
            trajectory.proposed = tuple(continuous.tolist())
            trajectory.answered_values = tuple(prediction.continuous_action)
        return prediction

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

    # -- training rounds ------------------------------------------------------------------

    @property
    def held_behind_update(self) -> int:
        """1 for a PPO brain: Lockstep counts its pending update as the one to wait for."""
        return 1 if self.hp.algorithm is Algorithm.PPO else 0

    def ready_to_train(self) -> bool:
        hp = self.hp
        if self.failed is not None:
            return False
        if hp.algorithm is Algorithm.PPO:  # an update once a rollout is full
            return self._rollout_fill >= hp.rollout_steps or self._cloning_due
        held = self.buffer_fill + self.demonstrations
        return held >= hp.batch_size and self.stored_since_build >= hp.learning_starts

    def rounds_due(self) -> int:
        """Rounds this transition schedules: one, or as many as ReplayRatio has built up (a
        PPO brain: the update of the rollout just filled)."""
        hp = self.hp
        if hp.algorithm is Algorithm.PPO:
            if self._cloning_due:  # its behavioural cloning, before the first update
                self._cloning_due = False
                return 1
            self._rollout_fill = self.buffer_fill = 0  # the update takes its rollout
            return 1
        if hp.replay_ratio == 0:
            return 1
        self._step_credit += hp.replay_ratio
        rounds = int(self._step_credit // hp.epochs)
        self._step_credit -= rounds * hp.epochs
        return rounds

    def schedule(self, max_pending: int, most_batches: int) -> None:
        """One more round is due. While ``max_pending`` wait already, it is owed instead: the
        next round asked for draws the owed rounds' batches into its sample (up to
        ``most_batches`` batches in all), so a game that outruns the trainer still has its
        transitions learnt from, in fewer and larger steps. Only rounds past that are skipped
        (RoundsSkipped)."""
        if self.pending_rounds >= max_pending:
            if 1 + self._owed_rounds < most_batches:
                self._owed_rounds += 1
            else:
                self.rounds_skipped += 1
            return
        # Within the cap as it is now: a tuning since may have made each batch dearer.
        batches, self._owed_rounds = min(1 + self._owed_rounds, most_batches), 0
        self._ask_round(batches)

    @property
    def owes_while_idle(self) -> bool:
        """Rounds are owed and none is pending: no round asked for will carry them."""
        return bool(self._owed_rounds) and not self.pending_rounds

    def pay_owed(self, most_batches: int) -> None:
        """Rounds still owed once none is pending (the game stopped or paused after outrunning
        its trainer, so no new round comes to carry them): asked for now, as one round of up to
        ``most_batches`` batches; what is left waits for the next answer."""
        if self.owes_while_idle:
            batches = min(self._owed_rounds, most_batches)
            self._owed_rounds -= batches
            self._ask_round(batches)

    def _ask_round(self, batches: int) -> None:
        """A round of ``batches`` batches (all but one folded) goes to the learner."""
        self.rounds_folded += batches - 1
        self.pending_rounds += 1
        self.messages.append(Train(self.name, self.generation, batches))

    # -- what its learner says ------------------------------------------------------------

    def created(self, message: Created) -> Note | None:
        """Its learner exists: answer from its weights. A Note if that ends a restore."""
        if message.generation != self.generation:
            return None
        self.snapshot, self.weights_lag = message.snapshot, 0
        if message.counters is not None:  # a learner that other engines share: its counters
            self._take(message.counters)
        restored, self._restoring = self._restoring, False
        self.problem = None
        self.loading = False
        if restored:
            return Note("info", f"brain '{self.name}' trains again: its training process is back")
        return None

    def trained(self, message: Trained) -> Loss | None:
        """A round of its learner ran (one this engine asked for, or another engine that shares
        the learner). Returns the round's ReceiveLoss, if it was this generation's."""
        if not self._settle(message):
            return None
        self.model_version += 1
        if message.snapshot is None:  # its weights come with the brain's next answer
            self.weights_lag += 1
        self.train_step += message.epochs
        self.last_loss = message.loss
        self.unsaved = True
        self.tally.round(message.loss, message.seconds * 1000)
        return Loss(
            agent=self.name,
            loss=message.loss,
            train_step=self.train_step,
            epochs=message.epochs,
            buffer_fill=message.buffer_fill,
            model_version=self.model_version,
            pending_rounds=self.pending_rounds,
            round_ms=round(message.seconds * 1000, 3),
        )

    def untrained(self, message: Untrained) -> None:
        self._settle(message)

    def round_failed(self, message: RoundFailed) -> Note | None:
        """A round failed; its learner's weights are finite. A Note for its clients, if it was
        a round this engine asked for."""
        if not self._settle(message) or not message.asked:
            return None
        return Note("warning", f"brain '{self.name}': a training round failed: {message.problem}")

    def brain_failed(self, message: BrainFailed) -> Note | None:
        """Its learner is gone. It answers from its last weights until a rebuild or reset."""
        if message.generation != self.generation:
            return None
        # Its buffer and demonstrations went with it.
        self.pending_rounds = self.buffer_fill = self.demonstrations = 0
        self._restoring = False
        self.failed = self.problem = f"its learner failed: {message.problem}"
        return Note(
            "warning",
            f"brain '{self.name}' no longer trains: {self.failed}. It answers from its last "
            "weights; ResetBrain, or a change that rebuilds it, tries again",
        )

    def saved(self, message: Saved, meta: dict[str, Any]) -> None:
        """A checkpoint of it was written, of the state ``meta`` (its ``loop_state``) holds."""
        self.saved_at = meta["saved_at"]
        if message.generation == self.generation:  # of this network: a restore can load it
            self.took_checkpoint(Path(message.checkpoint), message.buffer_fill, meta)

    def took_checkpoint(self, checkpoint: Path, buffer_fill: int, meta: dict[str, Any]) -> None:
        """``checkpoint`` (holding ``buffer_fill`` transitions, and the counters of ``meta``)
        is the one a restore of this network loads."""
        self.checkpoint = checkpoint
        self._checkpoint_fill = min(buffer_fill, self.hp.buffer_capacity)
        self._checkpoint_demos = int(meta.get("learner", {}).get("demonstrations", 0))
        held = int(meta["stored_since_build"])
        self._checkpoint_counters = (int(meta["model_version"]), int(meta["train_step"]), held)
        for entries in (self._journal, self._demo_journal, self._unflushed):
            while entries and entries[0].number <= held:
                entries.popleft()

    def _send_again(self, held: int, written: list[Segment] = ()) -> list[Add]:
        """Its new learner is sent again the journal's Adds past the ``held`` first ones (what
        its checkpoint holds), in the order they were sent; they count in its buffer. An image
        brain's (Frames too) are those its journal on disk holds (``written``, its build's
        segments, read by the caller), the batch being written, and those not written yet."""
        image = self.frame_shape is not None
        if image:
            entries = self.journal_entries(written)
        else:  # in the order they were stored
            entries = sorted([*self._journal, *self._demo_journal], key=lambda entry: entry.number)
        return self._resend([entry for entry in entries if entry.number > held])

    def journal_entries(self, written: list[Segment]) -> list[Entry]:
        """An image brain's journal, in order: what is on disk (``written``, its build's
        segments), then what is on its way there and what is not yet."""
        entries = [entry for segment in written for entry in segment.entries]
        flushing = self._flushing
        # Its segment not on disk yet (or already: then read above, not twice).
        on_its_way = flushing is not None and flushing.builds == self.builds
        if on_its_way and all(segment.seq != flushing.seq for segment in written):
            entries += flushing.entries
        return entries + list(self._unflushed)

    def _resend(self, entries: list[Entry]) -> list[Add]:
        again = []
        for _, message in entries:
            self.messages.append(message._replace(generation=self.generation))
            if isinstance(message, Add):
                again.append(message)
        self._count_stored(again)
        if again:  # what its learner holds now, no checkpoint does yet
            self.unsaved = True
        return again

    # -- the journal on disk (server/storage/wal.py) ----------------------------------------------

    def journal_batch(self) -> Batch | None:
        """What the journal lacks, taken for a flush (``journal_flushed`` or
        ``journal_failed`` follows); None if it lacks nothing, or this brain keeps none."""
        if not self._disk_journal or self.failed is not None:
            return None
        identity = self._identity()
        new = identity != self._journal_header or self.journal_build != self.builds
        if not new and not self._unflushed:
            return None
        entries = list(self._unflushed)
        self._unflushed.clear()
        counters = {
            "step": self.step,
            "transitions_dropped": self.transitions_dropped,
            "frame_serial": self._serial,
        }
        header = {**identity, **counters} if new else None
        fresh = self.journal_build is None  # what the folder holds is no entry of this brain's
        batch = Batch(self.name, self.builds, self.journal_seq, header, entries, counters, fresh)
        self._flushing = batch
        return batch

    def journal_flushed(self, batch: Batch) -> None:
        """``batch`` is on disk."""
        if self._flushing is batch:
            self._flushing = None
        if batch.header is not None:
            self.journal_build = batch.builds
            self._journal_header = {key: batch.header[key] for key in IDENTITY}
        if batch.entries:
            self.journal_seq = max(self.journal_seq, batch.seq + 1)

    def journal_failed(self, batch: Batch) -> None:
        """``batch`` was not written (no room, a disk error): its entries wait for the next
        flush, unless the brain was rebuilt meanwhile (they are of a network it no longer has)."""
        if self._flushing is batch:
            self._flushing = None
        if batch.builds == self.builds:  # the oldest go first if they no longer fit
            self._unflushed = collections.deque(
                [*batch.entries, *self._unflushed], maxlen=self._unflushed.maxlen
            )

    def _identity(self) -> dict[str, Any]:
        """What the journal's header says of the brain: enough to make it again (its
        hyperparameters are rewritten when they are tuned, its build when it is rebuilt)."""
        return {
            "agent": self.name,
            "hyperparameters": self.hp.to_wire(),
            "obs_width": self.obs_width,
            "frame_shape": list(self.frame_shape) if self.frame_shape else None,
            "seed": self.seed,
            "builds": self.builds,
        }

    def replay(self, journal: Journal, past: int) -> int:
        """Resumed (from a checkpoint holding ``past`` of this build's transitions, or from its
        journal alone, ``past`` 0): its learner is sent the journal's entries past those, and
        its counters become those the brain had at the journal's last flush. Returns how many
        transitions it replayed."""
        entries = journal.entries(past)
        again = self._resend(entries)
        counters = journal.counters()
        self.step = max(self.step, counters["step"])
        self.transitions_dropped = max(self.transitions_dropped, counters["transitions_dropped"])
        serials = [e.message.serial for e in entries if isinstance(e.message, FrameMessage)]
        self._serial = max(self._serial, counters["frame_serial"], max(serials, default=-1) + 1)
        numbers = [e.number for e in entries if isinstance(e.message, Add)]
        self.stored_since_build = max(self.stored_since_build, *numbers, 0)
        if self.frame_shape is None:
            for entry in entries:
                self._journal_of(entry.message).append(entry)
        self.journal_build, self.journal_seq = journal.builds, journal.next_seq
        if journal.builds == self.builds:
            self._journal_header = {key: journal.header.get(key) for key in IDENTITY}
        return len(again)

    def _journal_room(self, room: int) -> int:
        """Entries kept for the journal: a vector brain's buffer and demonstrations (its own
        transitions must not push unwritten demonstrations out); an image brain's frames."""
        if self.frame_shape is not None:
            return room + frame_room(room)
        return room + self.hp.demo_buffer_size

    def consider_checkpoint(self, checkpoint: Path, meta: dict[str, Any]) -> None:
        """A checkpoint found on disk, for a restore: taken if it is of this network (its
        build and width) and holds at least what the one this brain knows does (it was
        written after: a --ray twin's save, or a save whose answer the lost process took)."""
        try:
            mine = meta["builds"] == self.builds and meta["obs_width"] == self.obs_width
            held = int(meta["stored_since_build"])
            fill = int(meta["learner"]["buffer_fill"])
        except (KeyError, TypeError, ValueError):
            return
        if mine and checkpoint != self.checkpoint and held >= self._checkpoint_counters[2]:
            self.took_checkpoint(checkpoint, fill, meta)

    def load_failed(self, problem: str, aside: Path | None) -> Note:
        """Its checkpoint's learner did not read: ask for a learner from the weights it
        answers with instead (its buffer and optimizer state are lost, but for what its
        journal holds). ``aside``: where the damaged checkpoint was moved; None if it was not
        damaged, and stays."""
        self._learner(self.obs_width, self.snapshot.greedy if self.snapshot else None)
        again = self._send_again(0)
        kept = f"it was moved aside to {aside}" if aside else "the checkpoint stays as it is"
        return Note(
            "warning",
            f"brain '{self.name}': its checkpoint's learner did not read ({problem}); {kept}. "
            "The brain goes on from the weights it answers with and a fresh optimizer; its "
            f"replay buffer holds only the {len(again)} transitions stored since",
        )

    def totals(self, message: Totals) -> None:
        """What a learner that other engines share says of the brain's counters."""
        if message.generation == self.generation and self.failed is None:
            self._take(message.counters)

    def _take(self, counters: Counters) -> None:
        """A shared learner's counters: they include this engine's transitions and rounds up to
        some moment, and this engine's own since then come on top, so the larger is the newer."""
        self.step = max(self.step, counters.step)
        self.model_version = max(self.model_version, counters.model_version)
        self.train_step = max(self.train_step, counters.train_step)
        self.buffer_fill = min(max(self.buffer_fill, counters.buffer_fill), self.hp.buffer_capacity)
        self.stored_since_build = max(self.stored_since_build, counters.stored)
        self.demonstrations = min(
            max(self.demonstrations, counters.demonstrations), self.hp.demo_buffer_size
        )

    def counters(self) -> Counters:
        return Counters(
            self.step,
            self.model_version,
            self.train_step,
            self.buffer_fill,
            self.stored_since_build,
            self.demonstrations,
        )

    def _settle(self, message: Trained | Untrained | RoundFailed) -> bool:
        """One of its learner's rounds was answered. True if it was this generation's."""
        if message.generation != self.generation:
            return False  # rebuilt, reset or restored since: those rounds were forgotten
        if message.asked:  # a round another engine asked for is not one this one waits for
            self.pending_rounds = max(0, self.pending_rounds - 1)
        if message.snapshot is not None:
            self.snapshot, self.weights_lag = message.snapshot, 0
        return True

    # -- lifecycle ------------------------------------------------------------------------

    def plan(
        self, hp: Hyperparameters, obs_width: int, frame_shape: tuple | None = None
    ) -> tuple[bool, int]:
        """What ``apply`` would do: whether it rebuilds, and the buffer's room after it."""
        rebuilds = (
            obs_width != self.obs_width
            or frame_shape != self.frame_shape
            or bool(changes(self.hp, hp)[Change.REBUILD])
        )
        return rebuilds, hp.buffer_capacity if rebuilds else max(
            self.replay_room, hp.buffer_capacity
        )

    def apply(
        self, hp: Hyperparameters, obs_width: int, frame_shape: tuple | None = None
    ) -> list[Note]:
        """Take new hyperparameters or a new observation shape. What the game should read."""
        self.unsaved = True
        if hp is self.hp and obs_width == self.obs_width and frame_shape == self.frame_shape:
            return []  # a blueprint's resent values: nothing to compare
        found = changes(self.hp, hp)
        rebuilt = found[Change.REBUILD]
        if frame_shape != self.frame_shape:
            rebuilt.append(
                f"frames {frame_text(self.frame_shape, self.obs_width)} -> "
                f"{frame_text(frame_shape, obs_width)}"
            )
            self.frame_shape = frame_shape
        elif obs_width != self.obs_width:
            rebuilt.append(f"observation width {self.obs_width} -> {obs_width}")
        old, self.hp = self.hp, hp
        notes = []
        if rebuilt:
            dropped = self.buffer_fill
            # Its counters are those of the weights it answers from: none yet (it answers
            # zeros until the new network's first weights), so they start again, as after a
            # reset; Step, the transitions it was sent, goes on.
            self.model_version = self.train_step = 0
            self.last_loss = None
            self._fresh_learner(obs_width)  # after the counters: its Create carries them
            notes.append(
                Note(
                    "warning",
                    f"brain '{self.name}' rebuilt ({', '.join(rebuilt)}): new network with "
                    f"fresh weights, an empty replay buffer ({dropped} transitions dropped) "
                    "and ModelVersion and TrainStep at 0",
                )
            )
        elif found[Change.TUNE]:
            if hp.n_steps != old.n_steps:  # the partial sums so far, as an episode's end would
                for trajectory in self.instances:
                    for transition in trajectory.nstep.flush(old.gamma):
                        self._store(transition, keep=True)
            self.buffer_fill = min(self.buffer_fill, hp.buffer_capacity)
            self.replay_room = max(self.replay_room, hp.buffer_capacity)
            self._journal = collections.deque(self._journal, maxlen=self.replay_room)
            self._demo_journal = collections.deque(self._demo_journal, maxlen=hp.demo_buffer_size)
            self.demonstrations = min(self.demonstrations, hp.demo_buffer_size)
            self._unflushed = collections.deque(
                self._unflushed, maxlen=self._journal_room(self.replay_room)
            )
            self.messages.append(Configure(self.name, self.generation, hp.to_wire()))
        if found[Change.TUNE]:
            tuned = ", ".join(found[Change.TUNE])
            notes.append(Note("info", f"brain '{self.name}': {tuned}, applied from the next round"))
        return notes

    def reset(self) -> None:
        """Fresh weights, empty buffer, counters at zero; same name and hyperparameters."""
        self.step = self.train_step = self.model_version = self.rounds_skipped = 0
        self.rounds_folded = self.transitions_dropped = 0
        self._fresh_learner(self.obs_width)  # after the counters: its Create carries them
        self.last_loss = None
        self.instances.clear()
        self._predict_stacks.clear()

    def restore(self, reason: str, written: list[Segment] = ()) -> Note:
        """Its training process was lost: ask the new one for its learner back, from its
        newest checkpoint if that is of this network, else from the weights it answers from
        (its buffer and optimizer state then are gone), and send it again what no checkpoint
        holds (an image brain's from its journal on disk: ``written``, its build's segments)."""
        dropped, checkpoint, saved_at = self.buffer_fill, self.checkpoint, self.saved_at
        if checkpoint is not None:
            # The counters of the weights it will answer from once that is loaded (its Step,
            # what it was sent, stays).
            self.model_version, self.train_step, held = self._checkpoint_counters
            self._learner(self.obs_width, None, checkpoint)
            self.buffer_fill = self._checkpoint_fill
            self.demonstrations = self._checkpoint_demos
            since = (
                f"its learner goes on from its checkpoint of {saved_at} (buffer, optimizer and "
                "weights as they were then; the rounds trained since are lost), and it answers "
                "from its last weights until that is loaded"
            )
        else:
            held = 0
            self._learner(self.obs_width, self.snapshot.greedy if self.snapshot else None)
            since = (
                f"it goes on answering from its last weights (ModelVersion "
                f"{self.model_version}) with a fresh optimizer (it had no checkpoint)"
            )
        again = self._send_again(held, written)
        lost = dropped - self.buffer_fill
        if self._journals:
            since += f"; the {len(again)} transitions stored since were sent to it again"
        if lost > 0:
            since += f"; {lost} transitions of its buffer are lost"
        self.problem = "its training process is restarting"
        self._restoring = True
        return Note(
            "warning",
            f"brain '{self.name}': its training process was lost ({reason}) and is "
            f"restarting; {since}",
        )

    def second(self) -> BrainSecond | None:
        """What it did since the last look (``server/brains/metrics.py``); None if nothing."""
        return self.tally.take(
            self.name, self.step, self.model_version, self.buffer_fill, self.epsilon()
        )

    def loop_state(self) -> dict[str, Any]:
        """This half of the brain as a checkpoint's meta.json holds it (plain JSON). The n-step
        chains in progress (at most NSteps - 1 transitions each) are not kept, nor an image
        brain's frame stacks: after a restore, each NPC's episode goes on from the observation
        it last sent (unless it was mid-stack)."""
        return {
            **self._identity(),  # what makes the brain again, as its journal's header says
            # Serials go on from here after a restore: its learner's ring holds frames by
            # serial, and a serial used twice would overwrite a frame that stored
            # transitions still name.
            "frame_serial": self._serial,
            "builds_seen": max(self.builds, self.builds_seen),
            "step": self.step,
            "train_step": self.train_step,
            "model_version": self.model_version,
            "last_loss": self.last_loss,
            "rounds_skipped": self.rounds_skipped,
            "rounds_folded": self.rounds_folded,
            "transitions_dropped": self.transitions_dropped,
            "instances": {  # the NPCs the game named: a connection's own end with it
                name: _as_json(t.last_observations)
                for name, t in self.instances.items()
                if t.named and isinstance(t.last_observations, tuple | str)
            },
            "stored_since_build": self.stored_since_build,
            "step_credit": self._step_credit,
            "explore_rng": self._explore_rng.bit_generator.state,
            "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }

    def resume(self, meta: dict[str, Any]) -> None:
        """Take the counters of a checkpoint's ``loop_state``. ValueError if they are not."""
        try:
            self.builds = int(meta["builds"])
            self.builds_seen = max(self.builds, int(meta.get("builds_seen", 0)))
            for key in ("step", "train_step", "model_version", "rounds_skipped"):
                setattr(self, key, int(meta[key]))
            self.transitions_dropped = int(meta["transitions_dropped"])
            self.rounds_folded = int(meta.get("rounds_folded", 0))  # 0: saved before folding
            self.last_loss = None if meta["last_loss"] is None else float(meta["last_loss"])
            # A checkpoint from before protocol 1.2 remembers one observation, of no NPC
            # known now: each NPC's next call then starts an episode.
            self.instances.clear()
            for name, obs in _saved_instances(meta.get("instances", {})):
                trajectory, _ = self.instances.take(name, named=True)
                trajectory.last_observations = obs
            self.stored_since_build = int(meta["stored_since_build"])
            self._serial = int(meta.get("frame_serial", 0))  # 0: an MLP brain's
            self._step_credit = float(meta["step_credit"])
            self._explore_rng.bit_generator.state = meta["explore_rng"]
            self.saved_at = str(meta["saved_at"])
            self.buffer_fill = min(int(meta["learner"]["buffer_fill"]), self.hp.buffer_capacity)
            self._checkpoint_fill = self.buffer_fill
            learner = meta["learner"]
            self.demonstrations = int(learner.get("demonstrations", 0))
            self._checkpoint_demos = self.demonstrations
            # As its learner knows it: whether its own first transition came, and whether a
            # PPO brain's cloning is still due (older checkpoints: both settled).
            self._own_stored = bool(learner.get("pretrained", True))
            self._cloning_due = self.hp.algorithm is Algorithm.PPO and bool(
                learner.get("pretrain_due", False)
            )
            self._checkpoint_counters = (
                self.model_version,
                self.train_step,
                self.stored_since_build,
            )
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"its counters do not read ({error!r})") from None
        self.unsaved = False
        # Its Load, asked for before these were known, carries them to a shared learner.
        self.messages = [
            m._replace(counters=self.counters()) if isinstance(m, Load) else m
            for m in self.messages
        ]

    def status(self, clients: int, memory_bytes: int, trainer: int, saving: bool) -> BrainStatus:
        """``saving``: a checkpoint of it is being written (the store knows)."""
        return BrainStatus(
            agent=self.name,
            step=self.step,
            train_step=self.train_step,
            model_version=self.model_version,
            last_loss=self.last_loss,
            buffer_fill=self.buffer_fill,
            demonstrations=self.demonstrations,
            pending_rounds=self.pending_rounds,
            rounds_skipped=self.rounds_skipped,
            rounds_folded=self.rounds_folded,
            weights_lag=self.weights_lag,
            clients=clients,
            instances=len(self.instances),
            observation_width=self.obs_width,
            observation_frame=None if self.frame_shape is None else _hwc(self.frame_shape),
            training=self.problem is None,
            problem=self.problem,
            transitions_dropped=self.transitions_dropped,
            memory_bytes=memory_bytes,
            trainer=trainer,
            saved_at=self.saved_at,
            unsaved=self.unsaved or saving,
            hyperparameters=self.hp,
        )

    def _fresh_learner(self, obs_width: int) -> None:
        """A learner with the initial weights of a seed of its own."""
        self.builds = max(self.builds, self.builds_seen) + 1
        self.builds_seen = self.builds
        self.stored_since_build = 0  # LearningStarts counts for each new network
        self._own_stored = self._cloning_due = False
        self._journal = collections.deque(maxlen=self.hp.buffer_capacity)
        self._demo_journal = collections.deque(maxlen=self.hp.demo_buffer_size)
        self._unflushed = collections.deque(maxlen=self._journal_room(self.hp.buffer_capacity))
        self.snapshot, self.weights_lag = None, 0  # another network's cannot answer for it
        self._learner(obs_width, None)

    def _learner(
        self, obs_width: int, weights: Weights | None, checkpoint: Path | None = None
    ) -> None:
        """Ask for a learner of a new generation: from ``checkpoint``, else from ``weights``,
        else from the seed's."""
        self.generation = self._next_generation()
        self._rollout_fill = 0
        for trajectory in self.instances:  # a new learner holds no frames or chains of theirs
            trajectory.forget_episode()
        self.instances.most = (
            self._most_instances
            if self.frame_shape is None
            else min(self._most_instances, MOST_IMAGE_INSTANCES)
        )
        self.reported_foreign.clear()  # a new algorithm's keys are others'

        self.obs_width = obs_width
        self.buffer_fill = self.demonstrations = 0
        self.replay_room = self.hp.buffer_capacity
        self.pending_rounds = self._owed_rounds = 0
        self.failed: str | None = None
        self.problem: str | None = BUILDING
        self._restoring = False
        self.checkpoint = checkpoint
        self.loading = checkpoint is not None
        self.unsaved = checkpoint is None
        seed = self.seed + self.builds
        if checkpoint is not None:
            self.messages.append(
                Load(
                    self.name,
                    self.generation,
                    self.hp.to_wire(),
                    obs_width,
                    seed,
                    str(checkpoint),
                    self.frame_shape,
                    self.counters(),
                )
            )
        else:
            self.messages.append(
                Create(
                    self.name,
                    self.generation,
                    self.hp.to_wire(),
                    obs_width,
                    seed,
                    weights,
                    self.frame_shape,
                    self.counters(),
                )
            )
