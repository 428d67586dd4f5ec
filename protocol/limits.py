"""Server limits and budgets: what one client may ask of the engine. Flags of the engine's CLI.

Each limit's default and description live here only; ``--help``, ``ReceiveEngineInfo`` and
the error messages read them from this model. Limits bound one number each; budgets bound what
numbers cost together (a brain's parameters, its replay memory, a round's compute, and the
memory of all brains), because every size can be within its limit while their product is not.
"""

from pydantic import ByteSize, Field

from protocol.wire import WireModel


def flag_of(name: str) -> str:
    """The engine's command-line flag for setting ``name`` (a Limits or EngineSettings field),
    as server/serving/cli.py makes them: what a message tells an operator to change."""
    return "--" + name.replace("_", "-")


class Limits(WireModel):
    """Safe bounds on every size a game controls, so one client cannot exhaust the engine."""

    max_payload_bytes: int = Field(
        1_048_576,
        ge=256,
        description="largest event payload accepted, in bytes of JSON and binary attachments "
        "(room for a 210 x 160 RGB frame sent raw with the one before it)",
    )
    max_image_bytes: int = Field(
        1_048_576, ge=1, description="largest image observation accepted, in encoded bytes"
    )
    max_image_pixels: int = Field(
        1_048_576,
        ge=1,
        description="largest image observation accepted, in pixels (height x width) as sent, "
        "before ObsResize; a PNG or JPEG is measured from its header, before it is decoded",
    )
    max_events_per_second: int = Field(
        5000,
        ge=1,
        description="events one connection may send per second (a burst of as many is "
        "allowed); past it, events are refused with ReceiveError until it slows down. A "
        "game at 60 Hz sends 60 per agent; a free-running simulation about 1000-2500",
    )
    max_calls_in_flight: int = Field(
        256,
        ge=1,
        description="events of one connection the engine handles at once; past it, more "
        "are refused until answers have gone back",
    )
    max_queued_packets: int = Field(
        10000,
        ge=16,
        description="packets waiting to be sent to one connection; past it, the client is "
        "not reading what it is sent, and is disconnected so that its backlog cannot grow",
    )
    max_queued_bytes: ByteSize = Field(
        ByteSize(64 << 20),
        ge=1 << 16,
        description="bytes waiting to be sent to one connection (what MaxQueuedPackets "
        "counts, by its size: a GetStatus of 1024 brains is about 1 MB); past it, the client "
        "is not reading, and is disconnected. Accepts units like 16MiB",
    )
    # What one event costs the engine, paced apart from MaxEventsPerSecond
    # (server/serving/pacing.py): with 1024 brains one GetStatus takes 20-30 ms of the event loop,
    # so 40 a second from one connection took the whole loop while its 5000 events a second allowed
    # far more.
    max_status_brains_per_second: int = Field(
        2048,
        ge=1,
        description="brains one connection's GetStatus calls may list per second (a "
        "GetStatus lists every brain in memory, or the one Agent it names, and the name of "
        "every brain on disk only, SavedBrains; one GetStatus a second is always allowed); "
        "past it, GetStatus is refused with ReceiveError",
    )
    max_saves_per_second: int = Field(
        8,
        ge=1,
        description="SaveBrain events one connection may send per second (each can write "
        "a checkpoint; a burst of as many)",
    )
    max_loads_per_second: int = Field(
        8,
        ge=1,
        description="LoadBrain events one connection may send per second (each reads a "
        "checkpoint; a burst of as many)",
    )
    max_deletes_per_second: int = Field(
        8,
        ge=1,
        description="DeleteBrain events one connection may send per second (each removes "
        "a brain's checkpoints; a burst of as many)",
    )
    max_layers: int = Field(8, ge=0, description="most hidden layers a brain may have")
    max_nodes: int = Field(1024, ge=1, description="most units per hidden layer")
    max_buffer_size: int = Field(
        1_000_000, ge=1, description="largest replay buffer (transitions) a brain may have"
    )
    max_batch_size: int = Field(4096, ge=1, description="largest BatchSize")
    max_epochs: int = Field(
        100,
        ge=1,
        description="largest Epochs (a gradient step costs at least ~0.5 ms, whatever the "
        "network's size: 100 keep even a tiny network's round short)",
    )
    max_actions: int = Field(1024, ge=1, description="largest MaxActions (action space size)")
    max_observation_length: int = Field(
        1024, ge=1, description="most digits (or numbers) in one observation"
    )
    max_brains: int = Field(
        1024,
        ge=1,
        description="most named brains the engine holds at once; past it a new name is "
        "refused (DeleteBrain makes room)",
    )
    max_instances: int = Field(
        1024,
        ge=1,
        description="most NPCs (Instance values, or connections that name none) one brain "
        "remembers at once; past it, the one unheard from longest is forgotten: its next "
        "call starts an episode, as its first did",
    )
    max_pending_rounds: int = Field(
        8,
        ge=1,
        description=(
            "training rounds a brain may have waiting; when transitions arrive faster than "
            "training, rounds beyond this are owed, and folded into the next round asked "
            "for (MaxFoldedBatches)"
        ),
    )
    lockstep_wait_ms: int = Field(
        2000,
        ge=1,
        le=600_000,
        description="longest a brain's Lockstep holds an answer for its training to catch "
        "up; then the answer goes, with TrainingBehind true",
    )
    max_folded_batches: int = Field(
        8,
        ge=1,
        le=64,
        description="most BatchSize samples one training round draws when rounds were owed "
        "(training fell behind the game): the owed rounds' batches join the next round's "
        "sample, within MaxRoundCost; rounds past it are skipped (RoundsSkipped). 1: owed "
        "rounds are skipped",
    )
    # Budgets. Defaults measured on a 2-core machine (benchmarks/fairness.py, docs/PERFORMANCE.md).
    max_parameters: int = Field(
        2_000_000,
        ge=1,
        description="most network parameters per brain (weights and biases): bounds the "
        "memory of its network and optimizer, and the CPU of each answer (the largest MLP "
        "answers in about 0.2 ms)",
    )
    max_round_cost: int = Field(
        4_000_000_000,
        ge=1,
        description="most Epochs x BatchSize x parameters in one training round (about its "
        "multiply-adds per forward pass): bounds how long one brain's round keeps the "
        "trainer from the others (about 0.25 s at the default on one core). A PPO brain's "
        "counts the larger of Epochs x MiniBatchSize (its update runs a minibatch step at a "
        "time, between the other brains' work) and 3 x RolloutSteps (the update's start, "
        "over its whole rollout at once)",
    )
    max_replay_bytes: ByteSize = Field(
        ByteSize(1 << 30),
        ge=1,
        description="most bytes of replay buffer per brain (BufferSize x bytes per "
        "transition); accepts units like 512MiB or 2GB",
    )
    memory_budget: ByteSize = Field(
        ByteSize(0),
        ge=0,
        description="bytes that all brains together may use, counted before anything is "
        "allocated; 0 = a quarter of this machine's memory (a game runs beside the engine)",
    )

    def transport_buffer_bytes(self) -> int:
        """Engine.IO's own limit on one message, above which it drops the connection: kept
        well above max_payload_bytes, so that an oversized payload gets a ReceiveError."""
        return max(4 * self.max_payload_bytes, 1_000_000)
