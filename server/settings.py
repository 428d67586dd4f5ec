"""Server settings: one typed model; the CLI flags and their --help are built from it."""

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from protocol.limits import Limits


class EngineSettings(BaseModel):
    """How the engine runs. Each field is a flag of ``neurostudio-engine``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    host: str = Field("127.0.0.1", description="address to listen on (0.0.0.0 for all)")
    port: int = Field(3000, ge=0, le=65535, description="port to listen on (0 picks a free one)")
    device: str = Field(
        "cpu", description="where networks train: cpu, cuda or cuda:N (predictions stay on cpu)"
    )
    verbose: bool = Field(
        False, description="NeuroStudio's verbose mode: a line per transition and training round"
    )
    state_dir: Path = Field(
        Path("neurostudio-state"),
        description="folder for saved brains (accepted now; SaveBrain/LoadBrain will use it)",
    )
    seed: int = Field(0, description="seed of every brain's initial weights and sampling")
    torch_threads: int = Field(
        1,
        ge=1,
        description="PyTorch intra-op threads of the training process (small nets: 1 is fastest)",
    )
    trainer_niceness: int = Field(
        5,
        ge=0,
        le=19,
        description="CPU priority of training below answering, as Unix nice (0: equal; 19: "
        "answers first). It matters only when games and training want more cores than there are",
    )
    serializer: str = Field(
        "json",
        pattern="^(json|msgpack)$",
        description="json (every Socket.IO client) or msgpack (faster, but then only clients "
        "that choose msgpack too can talk to the engine: EngineClient(serializer='msgpack'), "
        "socket.io-msgpack-parser in JavaScript)",
    )
    event_loop: str = Field(
        "auto",
        pattern="^(auto|uvloop|asyncio)$",
        description="auto (uvloop where it is installed: faster answers), uvloop or asyncio",
    )
    limits: Limits = Field(default_factory=Limits)
