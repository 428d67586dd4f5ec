"""Server settings: one typed model; the CLI flags and their --help are built from it."""

import os
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ByteSize, ConfigDict, Field, field_validator, model_validator

from protocol.limits import Limits
from server.serving.access import host_name
from server.storage import statedir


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
        statedir.DEFAULT_STATE_DIR,
        description="folder of saved brains (checkpoints): this user's data folder for the engine",
    )
    autosave_seconds: float = Field(
        30.0,
        ge=0,
        description="seconds between checkpoints of every brain that changed (0: none but "
        "SaveBrain's and the one at a clean stop)",
    )
    max_state_bytes: ByteSize = Field(
        ByteSize(0),
        ge=0,
        description="most bytes of checkpoints the state folder may hold (units like 20GB); a "
        "save past it is refused (SaveBrain gets the error; autosave logs it), unless "
        "--evict-saved-brains. 0: no bound (the default: a refused save loses a brain's "
        "learning, and only the user knows the disk it may fill)",
    )
    evict_saved_brains: bool = Field(
        False,
        description="with --max-state-bytes: make room for a save by removing the least "
        "recently written brains that are only on disk (never one in memory), each logged",
    )
    logdir: Path | None = Field(
        None,
        description="write TensorBoard event files here, one run per brain (tensorboard "
        "--logdir DIR shows them)",
    )
    no_save_buffer: bool = Field(
        False,
        description="leave replay buffers out of checkpoints: smaller files, and a resumed "
        "brain fills its buffer afresh",
    )
    seed: int = Field(0, description="seed of every brain's initial weights and sampling")
    trainers: int | Literal["auto"] = Field(
        "auto",
        description="training processes (1..64); brains are placed on them by name. auto: "
        "one per CPU core this process may use, less one for answering and one for the game "
        "beside it, at least 1 and at most 8 (each holds PyTorch's few hundred MB; one "
        "process trains many brains of a shape at once). 1 is best on 2 cores "
        "(benchmarks/fairness.py)",
    )
    torch_threads: int = Field(
        1,
        ge=1,
        description="PyTorch intra-op threads of each training process (small nets: 1 is fastest)",
    )
    trainer_niceness: int = Field(
        5,
        ge=0,
        le=19,
        description="CPU priority of training below answering, as Unix nice (0: equal; 19: "
        "answers first). It matters only when games and training want more cores than there are",
    )
    trainer_queue_bytes: ByteSize = Field(
        ByteSize(64 << 20),
        ge=1 << 16,
        description="bytes of messages that may wait for a training process that is behind "
        "(restarting, or busy with a long round); past it, transitions for its brains are "
        "answered but not stored (TransitionsDropped), so the engine's memory stays bounded",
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
    token: str | None = Field(
        None,
        min_length=8,
        description='a shared secret every client must connect with, as auth {"Token": '
        "...} (or the header Authorization: Bearer ...). The environment variable "
        "NEUROSTUDIO_TOKEN sets it without showing it in process lists",
    )
    cors_origin: tuple[str, ...] = Field(
        (),
        description="another web origin whose pages may connect, as scheme://host:port "
        "(repeatable; '*' for any). The engine's own address and localhost always may",
    )
    allowed_host: tuple[str, ...] = Field(
        (),
        description="another name clients reach this engine by, as a page's address shows it "
        "(repeatable; a DNS name or IP, no port). Requests for other names are refused, so a "
        "web page whose name re-resolves to this machine (DNS rebinding) cannot drive it; "
        "localhost, loopback addresses and --host (any IP with 0.0.0.0 or ::) always may",
    )
    trust_proxy: bool = Field(
        False,
        description="believe X-Forwarded-Host and X-Forwarded-Proto: only behind a reverse "
        "proxy that sets them and that every client goes through",
    )
    certfile: Path | None = Field(
        None, description="serve https and wss with this PEM certificate (with --keyfile)"
    )
    keyfile: Path | None = Field(None, description="the certificate's PEM private key")
    ray: str | None = Field(
        None,
        description="train on a Ray cluster's learner actors instead of this machine's "
        "training processes: auto, HOST:PORT of its head, or local (a cluster of this "
        'machine). Needs pip install ".[ray]"; answers stay here',
    )
    ray_token_file: Path | None = Field(
        None,
        description="with --ray: the file of the Ray cluster's auth token (Ray 2.61's token "
        "authentication; on the head, ray get-auth-token prints it). Unset, Ray looks in "
        "RAY_AUTH_TOKEN, then RAY_AUTH_TOKEN_PATH, then ~/.ray/auth_token",
    )
    cluster_name: str = Field(
        "neurostudio",
        pattern=r"^[A-Za-z0-9_.\-]{1,64}$",
        description="with --ray: the Ray namespace of the learner actors; engines started "
        "with one cluster name share its brains (gateways)",
    )
    learners: int = Field(
        1,
        ge=1,
        le=256,
        description="with --ray: learner actors; brains are placed on them by name (the same "
        "on every engine of a cluster name)",
    )
    learner_cpus: float = Field(
        1.0, gt=0, description="with --ray: CPUs the cluster reserves for each learner actor"
    )
    learner_gpus: float = Field(
        0.0,
        ge=0,
        description="with --ray: GPUs for each learner actor (a fraction shares one); above "
        "0, its brains train on cuda",
    )
    limits: Limits = Field(default_factory=Limits)

    @field_validator("ray_token_file")
    @classmethod
    def _token_file_readable(cls, file: Path | None) -> Path | None:
        if file is None:
            return None
        file = file.expanduser().resolve()
        try:
            token = file.read_text().strip()
        except OSError as error:
            raise ValueError(f"cannot read it ({error.strerror}): {file}") from None
        if not token:
            raise ValueError(
                f"{file} is empty: save the token that ray get-auth-token prints on the head"
            )
        return file

    @field_validator("state_dir")
    @classmethod
    def _absolute(cls, folder: Path) -> Path:
        # Checkpoints are written where this names, by a training process or a learner actor
        # on another machine (--ray), whose working folder is not the engine's.
        return folder.expanduser().resolve()

    @field_validator("allowed_host")
    @classmethod
    def _host_names(cls, names: tuple[str, ...]) -> tuple[str, ...]:
        return tuple(host_name(name) for name in names)  # the Host check's own parsing

    @model_validator(mode="after")
    def _certificate_and_key(self) -> "EngineSettings":
        if (self.certfile is None) != (self.keyfile is None):
            raise ValueError("--certfile and --keyfile go together: give both, or neither")
        return self

    @model_validator(mode="after")
    def _eviction_needs_a_bound(self) -> "EngineSettings":
        if self.evict_saved_brains and not self.max_state_bytes:
            raise ValueError(
                "--evict-saved-brains: only with --max-state-bytes (it makes room within it)"
            )
        return self

    @model_validator(mode="after")
    def _ray_flags(self) -> "EngineSettings":
        fields = type(self).model_fields
        given = [n for n in RAY_ONLY if getattr(self, n) != fields[n].default]
        if self.ray is None and given:
            flags = ", ".join(f"--{name.replace('_', '-')}" for name in given)
            raise ValueError(f"{flags}: only with --ray (they set up a Ray cluster's learners)")
        return self

    @field_validator("trainers")
    @classmethod
    def _trainer_count(cls, count: int | str) -> int | str:
        if count != "auto" and not 1 <= count <= MOST_TRAINERS:
            raise ValueError(f"--trainers: auto, or 1..{MOST_TRAINERS}")
        return count

    def trainer_count(self) -> int:
        """--trainers, with auto made a number for this machine (``auto_trainers``)."""
        return auto_trainers(usable_cores()) if self.trainers == "auto" else self.trainers

    def effective_limits(self) -> Limits:
        """``limits`` with the memory budget's 0 made a quarter of this machine's memory."""
        if self.limits.memory_budget:
            return self.limits
        return self.limits.model_copy(update={"memory_budget": ByteSize(machine_memory() // 4)})


MOST_TRAINERS = 64
AUTO_MOST_TRAINERS = 8


def auto_trainers(cores: int) -> int:
    """--trainers auto on ``cores`` cores: a core is left to answering (the event loop) and
    one to the game, which in development runs on the same machine; past 8 processes, each
    holding PyTorch's memory, the batched step that trains a process's many brains of one
    shape at once serves better than more processes."""
    return max(1, min(AUTO_MOST_TRAINERS, cores - 2))


def usable_cores() -> int:
    """The CPU cores this process may run on: its affinity where the system has one, and no
    more than a container's CPU quota (cgroup v2 cpu.max: a pod limited to 2 CPUs on a
    32-core host has 2)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    try:
        quota, period = Path("/sys/fs/cgroup/cpu.max").read_text().split()[:2]
        if quota != "max" and int(period) > 0:
            cores = min(cores or 1, max(1, int(quota) // int(period)))
    except (OSError, ValueError):  # no cgroup v2 here, or no quota
        pass
    return cores or 1


RAY_ONLY = ("ray_token_file", "cluster_name", "learners", "learner_cpus", "learner_gpus")


def machine_memory() -> int:
    """Bytes of memory this process may use: the machine's, or its cgroup's if lower."""
    total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    for limit in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(limit).read_text().strip()
        except OSError:
            continue
        if text.isdigit():
            total = min(total, int(text))
    return total
