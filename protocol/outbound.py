"""Engine-to-client payloads."""

from typing import Literal

from pydantic import Field

from protocol.hyperparameters import Hyperparameters
from protocol.limits import Limits
from protocol.wire import FieldProblem, WireModel


class Prediction(WireModel):
    """``ReceivePrediction``: the best next action, and where the brain stands."""

    agent: str
    instance: str = Field(
        "", description="the NPC this answer is for: the call's Instance, else the connection's id"
    )
    action: int | None = Field(
        None, description="int key, 1..MaxActions (absent: a brain of MaxActions 0)"
    )
    continuous_action: list[float] | None = Field(
        None,
        description="a brain with ContinuousActions: the value of each, within ActionLow.."
        "ActionHigh (a CallLearningEngine's answer draws them from its policy; Predict's "
        "are the policy's means); absent otherwise",
    )
    q_values: list[float] = Field(
        description="Q-value of every action, key 1 first (a PPO brain: empty)"
    )
    probabilities: list[float] = Field(
        default_factory=list,
        description="a PPO brain: its policy's probability of every action, key 1 first "
        "(a DQN brain: empty)",
    )
    explored: bool = Field(
        False,
        description="true when the answer is not the brain's most likely action: a DQN's "
        "exploration schedule chose at random, or a PPO brain's draw from its policy (of its "
        "discrete action: continuous values are always a draw, never exactly the means)",
    )
    model_version: int = Field(description="training rounds completed so far")
    step: int = Field(description="transitions seen")
    pending_rounds: int = Field(0, description="training rounds waiting behind this answer")
    waited_ms: float = Field(
        0.0, description="how long Lockstep held this answer for training to catch up"
    )
    training_behind: bool = Field(
        False,
        description="Lockstep held this answer for LockstepWaitMs and training had still not "
        "caught up: it comes from the weights there were",
    )

    def to_wire(self) -> dict:
        """Without the kind of action the brain does not have (Action, ContinuousAction)."""
        return self.model_dump(by_alias=True, mode="json", exclude_none=True)


class Loss(WireModel):
    """``ReceiveLoss``: after each training round, to the clients that drive the agent."""

    agent: str
    loss: float = Field(description="mean loss over the round's epochs")
    train_step: int = Field(description="gradient steps so far")
    epochs: int
    buffer_fill: int = Field(description="transitions in the replay buffer")
    model_version: int
    pending_rounds: int = 0
    round_ms: float = Field(0.0, description="how long the round took in the trainer")


class Log(WireModel):
    """``ReceiveLog``: information and warnings a designer should read."""

    level: Literal["info", "warning"]
    message: str
    agent: str | None = None


class ErrorReply(WireModel):
    """``ReceiveError``: a refused payload. The connection stays open; nothing was stored."""

    event: str
    message: str
    errors: list[FieldProblem]


class BrainStatus(WireModel):
    """One brain's counters, in ``ReceiveStatus``."""

    agent: str
    step: int = Field(description="transitions seen")
    train_step: int = Field(description="gradient steps")
    model_version: int = Field(description="training rounds completed")
    last_loss: float | None
    buffer_fill: int
    demonstrations: int = Field(
        0,
        description="demonstrations its learner keeps apart from the replay buffer (calls "
        "sent with Demonstration, up to DemoBufferSize)",
    )
    pending_rounds: int
    rounds_skipped: int = Field(
        description="rounds dropped because training fell behind, past what could be folded"
    )
    rounds_folded: int = Field(
        0,
        description="rounds that training fell behind by, whose batches were drawn into a "
        "later round's sample instead of being dropped (MaxFoldedBatches)",
    )
    weights_lag: int = Field(
        0,
        description="rounds done whose weights have not reached the answers yet (a brain "
        "with rounds queued gets new weights at most every 5 ms): answers come from the "
        "network of ModelVersion minus this",
    )
    clients: int = Field(description="connected clients driving this brain")
    instances: int = Field(
        0,
        description="NPCs (Instance values, or connections that named none) whose episode "
        "the brain remembers now",
    )
    observation_width: int | None = Field(
        description="network inputs from the observation (an image brain: its VectorObservations)"
    )
    observation_frame: list[int] | None = Field(
        None, description="an image brain's frames as its network sees each: [H, W, C]"
    )
    training: bool = Field(
        description="its learner is up: false while its training process restarts, or after "
        "a failure (Problem says which); it answers from its last weights meanwhile"
    )
    problem: str | None = Field(None, description="why it is not training, when it is not")
    transitions_dropped: int = Field(
        0,
        description="transitions answered but not stored, because the trainer was too far "
        "behind to take them (its queue held --trainer-queue-bytes)",
    )
    memory_bytes: int = Field(
        description="what the brain counts against the memory budget: replay buffer at full "
        "capacity, network, optimizer and weight copies, and (a vector brain) the transitions "
        "the engine keeps for a lost training process"
    )
    trainer: int = Field(description="which training process holds it (0..--trainers - 1)")
    saved_at: str | None = Field(
        None, description="when its newest checkpoint was written (UTC, ISO 8601); none yet"
    )
    unsaved: bool = Field(
        True,
        description="it holds changes that no checkpoint has written yet (the next autosave, "
        "SaveBrain or a clean stop writes them)",
    )
    hyperparameters: Hyperparameters


class TrainerStatus(WireModel):
    """One training process, in ``ReceiveStatus``."""

    index: int
    pid: int | None = Field(description="its process id")
    running: bool = Field(description="started and answering")
    restarts: int = Field(description="times it was lost and started again")
    brains: int = Field(description="brains placed on it")


class EngineProcess(WireModel):
    """The engine's own process (not its training processes): flat over a long run."""

    resident_bytes: int = Field(description="its resident memory (RSS)")
    open_files: int = Field(description="its open file descriptors: sockets, pipes, files")
    tasks: int = Field(description="asyncio tasks alive in its event loop")


class Status(WireModel):
    """``ReceiveStatus``: the engine's counters and each brain's."""

    engine: str
    version: str
    uptime_s: float
    connections: int
    transitions: int
    train_rounds: int
    loop_lag_ms: float = Field(
        description="the event loop's worst delay over the last 5 s: how late a timer due "
        "every 50 ms ran (time the engine was busy before it could read your next message)"
    )
    trainer_restarts: int = Field(description="training processes lost and started again")
    memory_used: int = Field(description="bytes all brains count against the memory budget")
    memory_budget: int = Field(description="the engine's memory budget (--memory-budget)")
    process: "EngineProcess" = Field(
        description="what the engine's own process holds, to see that nothing leaks"
    )
    trainers: list[TrainerStatus]
    state_dir: str = Field("", description="where brains are saved (--state-dir)")
    saved_brains: list[str] = Field(
        [], description="brains on disk and not in memory: their next use resumes them"
    )
    brains: list[BrainStatus]


class BrainSecond(WireModel):
    """One brain's last second, in ``ReceiveDashboard``: means over it (none when nothing of
    that kind happened), and the episodes that ended in it."""

    agent: str
    step: int = Field(description="transitions seen, at the second's end")
    model_version: int
    transitions: int = Field(description="transitions in the second")
    reward: float | None = Field(description="mean reward per transition (null: none came)")
    max_q: float | None = Field(
        description="mean of the answers' largest Q-value (null: no answer from a network)"
    )
    rounds: int = Field(description="training rounds in the second")
    loss: float | None = Field(description="mean loss of those rounds (null: none)")
    round_ms: float | None = Field(description="mean time of those rounds in the trainer")
    buffer_fill: int = Field(description="transitions in the replay buffer")
    epsilon: float = Field(description="the exploration schedule's epsilon now (0: none)")
    episodes: list[tuple[int, float, int]] = Field(
        description="[Step at its end, return, length] of each episode that ended"
    )


class Dashboard(WireModel):
    """``ReceiveDashboard``: every second, to connections that sent ``WatchDashboard``."""

    uptime_s: float
    brains: list[BrainSecond]


class EngineInfo(WireModel):
    """``ReceiveEngineInfo``: sent on connect."""

    engine: str
    version: str
    protocol_version: int
    device: str
    defaults: Hyperparameters
    limits: Limits
    transport_buffer_bytes: int = Field(
        description="largest Engine.IO message; a bigger one closes the connection (payloads "
        "over MaxPayloadBytes and below this get a ReceiveError instead)"
    )
