"""The messages between the event loop and its learners: plain, typed, in one place.

They are the learner service's seam (shared/DESIGN.md): plain data only (numbers, strings,
bytes, NumPy arrays and NamedTuples of them), never tensors or sockets, so the same messages
can travel over a pipe to a local process today and to other machines later. Each is a
NamedTuple whose type is its tag (``match message: case Train(agent, generation): ...``);
one pickles in about 2 us, which matters on the path of every call.

Engine to learner: Create, Load, Frame, Add, Configure, Train, Save, Drop, Stop.
Learner to engine: Ready, Created, Trained, Untrained, RoundFailed, BrainFailed, Saved,
SaveFailed, and Totals (from a learner that several engines share, ``server/service/sharing.py``).

``generation`` is a token the engine gives every learner it asks for (a new brain, a rebuild,
a reset, a restore after the training process was lost); it is unique within the engine, so
work for an older learner is recognised and dropped on both sides. Every Train gets one
answer (Trained, Untrained or RoundFailed), unless a newer Create or a Drop for its brain
overtakes it, or its learner failed (BrainFailed): the engine forgets a generation's rounds
when it starts another.
"""

from typing import Any, NamedTuple

import numpy as np

from server.common.weights import Snapshot, Weights


class Counters(NamedTuple):
    """A brain's counters, as the learner that several engines (gateways) share knows them:
    what any of them should show, whoever stored the transitions or asked for the rounds."""

    step: int = 0
    model_version: int = 0
    train_step: int = 0
    buffer_fill: int = 0
    stored: int = 0  # transitions stored since its network was built (for LearningStarts)
    demonstrations: int = 0  # those its learner keeps apart (protocol 1.2)


class Transition(NamedTuple):
    """One stored transition, encoded (the fields of ``rows.Batch``, one row)."""

    obs: np.ndarray
    last_action: int
    action: int
    reward: float
    next_obs: np.ndarray
    done: bool
    next_last_action: int | None = None  # None: the action (a one-step transition)
    steps: int = 1  # rewards summed in ``reward``: the bootstrap is discounted gamma**steps
    # An on-policy learner's (server/learning/ppo): whose trajectory it is (a number of the
    # brain's Instance), and whether a time limit ended the episode here (bootstrap, then cut).
    instance: int = 0
    truncated: bool = False
    # The continuous actions' values, in the policy's -1..1 (server/common/continuous.py):
    # the unclipped sample behind an answer the game played, else what it played instead.
    continuous: tuple[float, ...] = ()
    # The log probability the answering policy gave the action played (an on-policy
    # learner's old one), where the game played what that policy drew; None: the learner's
    # own policy at its update's start stands in (a departure, a journal of before this).
    log_prob: float | None = None
    # Played by a person or a scripted expert (protocol 1.2): kept apart from the agent's own
    # (server/learning/shared/demos.py), always one-step.
    demonstration: bool = False

    def packed(self) -> "Transition":
        """For the pipe: the observations as float32 bytes, which pickle in about a tenth of
        the time that arrays do (the largest cost of a message otherwise)."""
        return self._replace(obs=self.obs.tobytes(), next_obs=self.next_obs.tobytes())

    def unpacked(self) -> "Transition":
        obs, next_obs = (np.frombuffer(o, np.float32) for o in (self.obs, self.next_obs))
        return self._replace(obs=obs, next_obs=next_obs)


# -- engine to learner ------------------------------------------------------------------------


class Create(NamedTuple):
    """Build a learner: a new network and an empty buffer."""

    agent: str
    generation: int
    hyperparameters: dict[str, Any]  # wire form: Hyperparameters.to_wire()
    obs_width: int
    seed: int  # initial weights, and the learner's sampling
    weights: Weights | None = None  # start from these (a restore), not from ``seed``'s
    frame_shape: tuple[int, int, int] | None = None  # an image brain's frames (C, H, W)
    counters: Counters = Counters()  # the brain's so far: a shared learner starts from them


class Load(NamedTuple):
    """Build a learner from a checkpoint (``server/storage/checkpoints.py``): its networks, Adam's
    state and its buffer, as they were saved. Answered like a Create."""

    agent: str
    generation: int
    hyperparameters: dict[str, Any]
    obs_width: int
    seed: int
    checkpoint: str  # the ckpt-N folder
    frame_shape: tuple[int, int, int] | None = None
    counters: Counters = Counters()


class Frame(NamedTuple):
    """An image brain's new frame, sent once: the transitions after it name it by ``serial``
    (``server/common/frames.py``)."""

    agent: str
    generation: int
    serial: int
    pixels: bytes  # uint8, (C, H, W) in C order
    vector: bytes  # float32 VectorObservations


class Add(NamedTuple):
    agent: str
    generation: int
    transition: Transition  # packed


class Configure(NamedTuple):
    """New tuning, never a new architecture: applies from the next round."""

    agent: str
    generation: int
    hyperparameters: dict[str, Any]


class Train(NamedTuple):
    """One round is due: Epochs gradient steps on one sample of ``batches`` x BatchSize. More
    than one batch: the rounds a game outran the trainer by, folded into this one's sample
    (``Brain.schedule``), so their transitions are still learnt from."""

    agent: str
    generation: int
    batches: int = 1


class Save(NamedTuple):
    """Write a checkpoint of the brain: ``meta`` is the event loop's half (counters,
    hyperparameters, its last observation: plain JSON), the learner adds its own. Answered
    with Saved or SaveFailed; ``request`` pairs the answer with the ask."""

    agent: str
    generation: int
    request: int
    folder: str  # the brain's folder under the state directory
    meta: dict[str, Any]
    buffer: bool  # with the replay buffer (--no-save-buffer: without)


class Drop(NamedTuple):
    """Forget the brain's learner (DeleteBrain). ``forget`` False: the brain only leaves the
    engine's memory (evicted), and a learner that other engines share goes on for them."""

    agent: str
    forget: bool = True


class Stop(NamedTuple):
    """End the process: rounds are given up, but Saves already sent are written first."""


# -- learner to engine ------------------------------------------------------------------------


class Ready(NamedTuple):
    """The process has imported torch, warmed up, and reads its pipe. (Its pid is known
    from its start.)"""


class Created(NamedTuple):
    """The learner exists; its weights, for the brain to answer from. ``counters``: from a
    learner that other engines built and share, the brain's counters to go on from."""

    agent: str
    generation: int
    snapshot: Snapshot
    counters: Counters | None = None


class Trained(NamedTuple):
    """A round ran. ``snapshot`` is None when the brain's next round runs right after this
    one and will bring newer weights (the trainer's ``superseded``)."""

    agent: str
    generation: int
    loss: float
    epochs: int
    buffer_fill: int
    seconds: float
    snapshot: Snapshot | None
    asked: bool = True  # False: a round another engine sharing the learner asked for


class Untrained(NamedTuple):
    """No round ran (the buffer held less than a batch); brings weights an earlier round
    left to it, if any."""

    agent: str
    generation: int
    snapshot: Snapshot | None
    asked: bool = True


class RoundFailed(NamedTuple):
    """The round failed (a loss that was not finite, say: that step was not applied); the
    learner's weights as they now are, which the brain answers from."""

    agent: str
    generation: int
    problem: str
    snapshot: Snapshot
    asked: bool = True


class BrainFailed(NamedTuple):
    """The learner could not be built or kept (out of memory, say): it is gone, the rest of
    the process goes on. The brain answers from its last weights until it is rebuilt, reset
    or restored."""

    agent: str
    generation: int
    problem: str
    # The checkpoint it was read from is proven damaged (server/checkpoints.CheckpointError's
    # ``damaged``): only then does the engine move it aside. A read the machine could not
    # serve, or a checkpoint replaced meanwhile, keeps it.
    damaged: bool = False


class Saved(NamedTuple):
    agent: str
    generation: int
    request: int
    checkpoint: str
    bytes: int
    seconds: float
    buffer_fill: int  # the transitions it holds of the brain's buffer


class SaveFailed(NamedTuple):
    agent: str
    generation: int
    request: int
    problem: str


class Totals(NamedTuple):
    """A shared learner's counters of the brain changed: transitions that other engines
    stored count in its Step and its buffer."""

    agent: str
    generation: int
    counters: Counters


ToLearner = Create | Load | Frame | Add | Configure | Train | Save | Drop | Stop
ToEngine = (
    Ready | Created | Trained | Untrained | RoundFailed | BrainFailed | Saved | SaveFailed | Totals
)
