"""Checkpoints: a brain on disk, written atomically, read back without pickle.

Layout, under ``--state-dir``::

    brains/<key>/ckpt-000042/meta.json            format, counters, hyperparameters, the event
                                                  loop's half of the brain (JSON)
                             answer.safetensors   the weights the brain answers with
                             learner.safetensors  its networks (online, target) and Adam's state
                             buffer.npz           its replay buffer and priorities (optional)
    brains/<key>/ckpt-000041.aside-<when>/        a checkpoint that did not read, kept for a
                                                  person to look at, never loaded again

``<key>`` is the agent's name made safe on every file system: the name's letters and digits
lowercased (other characters as ``_``), then ``-`` and 12 hex digits of the SHA-256 of the exact
name, so "Guard" and "guard" differ even where the file system folds case, and no name (not
even ``..``) can leave its folder.

A checkpoint is written into ``ckpt-N.tmp``: each file fsynced, ``meta.json`` last (it lists
every file with its size, and the safetensors files' CRC-32), then the folder renamed to
``ckpt-N`` and its parent fsynced. A crash at any moment leaves the previous checkpoint whole;
older ones are removed once the new one is in place. Tensors are safetensors, the buffer
``.npz`` read with ``allow_pickle=False`` (its members carry zip CRC-32s), metadata JSON.
"""

import contextlib
import hashlib
import json
import os
import re
import shutil
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np
from safetensors.numpy import load as load_tensors
from safetensors.numpy import save as save_tensors

FORMAT_VERSION = 1
META = "meta.json"
ANSWER = "answer.safetensors"
LEARNER = "learner.safetensors"
BUFFER = "buffer.npz"
MAX_META_BYTES = 64 << 20  # the event loop's half holds at most a few observations
_CHECKPOINT = re.compile(r"^ckpt-(\d{6,})$")


class CheckpointError(Exception):
    """A checkpoint that cannot be used. ``damaged``: its files are broken (move it aside);
    else it is whole but not for this engine (refuse it, and say what to do)."""

    def __init__(self, message: str, damaged: bool = True):
        super().__init__(message)
        self.damaged = damaged


def file_key(agent: str) -> str:
    slug = re.sub(r"[^a-z0-9]", "_", agent.lower())[:40]
    return f"{slug}-{hashlib.sha256(agent.encode()).hexdigest()[:12]}"


def folder_for(state_dir: Path, agent: str) -> Path:
    return state_dir / "brains" / file_key(agent)


def newest(folder: Path) -> Path | None:
    """The brain's newest complete checkpoint (half-written and moved-aside ones do not count)."""
    numbered = []
    with contextlib.suppress(FileNotFoundError):
        for entry in folder.iterdir():
            match = _CHECKPOINT.match(entry.name)
            if match and entry.is_dir():
                numbered.append((int(match.group(1)), entry))
    return max(numbered)[1] if numbered else None


def write(
    folder: Path,
    meta: dict[str, Any],
    answer: dict[str, np.ndarray],
    learner: dict[str, np.ndarray],
    buffer: dict[str, np.ndarray] | None,
) -> tuple[Path, int]:
    """Write a new checkpoint of the brain in ``folder``; returns it and its size in bytes."""
    folder.mkdir(parents=True, exist_ok=True)
    last = newest(folder)
    number = int(_CHECKPOINT.match(last.name).group(1)) + 1 if last else 1
    final = folder / f"ckpt-{number:06d}"
    temporary = folder / f"{final.name}.tmp"
    shutil.rmtree(temporary, ignore_errors=True)  # what a crash left
    temporary.mkdir()
    files: dict[str, dict[str, int]] = {}
    for name, tensors in ((ANSWER, answer), (LEARNER, learner)):
        data = save_tensors(tensors)
        _write_synced(temporary / name, lambda f, data=data: f.write(data))
        files[name] = {"bytes": len(data), "crc32": zlib.crc32(data)}
    if buffer is not None:
        _write_synced(temporary / BUFFER, lambda f: np.savez(f, **buffer))
        files[BUFFER] = {"bytes": (temporary / BUFFER).stat().st_size}
    document = json.dumps({**meta, "format": FORMAT_VERSION, "files": files}).encode()
    _write_synced(temporary / META, lambda f: f.write(document))
    _sync_folder(temporary)
    os.rename(temporary, final)
    _sync_folder(folder)
    for entry in folder.iterdir():  # the older checkpoints, now that this one is whole
        match = _CHECKPOINT.match(entry.name)
        if match and int(match.group(1)) < number:
            shutil.rmtree(entry, ignore_errors=True)
    return final, sum(f["bytes"] for f in files.values()) + len(document)


def _write_synced(path: Path, fill) -> None:
    with open(path, "wb") as f:
        fill(f)
        f.flush()
        os.fsync(f.fileno())


def _sync_folder(path: Path) -> None:
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def read_meta(checkpoint: Path) -> dict[str, Any]:
    """The checkpoint's metadata, checked: its format, and its files' presence and sizes."""
    path = checkpoint / META
    try:
        if path.stat().st_size > MAX_META_BYTES:
            raise CheckpointError(f"{path} is larger than any checkpoint writes")
        meta = json.loads(path.read_bytes())
    except (OSError, ValueError) as error:
        raise CheckpointError(f"{path} does not read: {error}") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path} is not a JSON object")
    version = meta.get("format")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"{checkpoint} is in checkpoint format {version!r}; this engine reads format "
            f"{FORMAT_VERSION}. Run the engine version that wrote it, or DeleteBrain to start "
            "this brain afresh",
            damaged=False,
        )
    files = meta.get("files")
    if not isinstance(files, dict) or ANSWER not in files or LEARNER not in files:
        raise CheckpointError(f"{path} does not list the checkpoint's files")
    for name, facts in files.items():
        try:
            size = (checkpoint / name).stat().st_size
        except OSError:
            raise CheckpointError(f"{checkpoint / name} is missing") from None
        if size != facts.get("bytes"):
            raise CheckpointError(
                f"{checkpoint / name} has {size} bytes, not the {facts.get('bytes')} written "
                "(truncated?)"
            )
    return meta


def read_tensors(checkpoint: Path, meta: dict[str, Any], name: str) -> dict[str, np.ndarray]:
    """``answer.safetensors`` or ``learner.safetensors``, checked against its CRC-32."""
    path = checkpoint / name
    try:
        data = path.read_bytes()
    except OSError as error:
        raise CheckpointError(f"{path} does not read: {error}") from None
    if zlib.crc32(data) != meta["files"][name].get("crc32"):
        raise CheckpointError(f"{path} is damaged: its CRC-32 is not the one written")
    try:
        return load_tensors(data)
    except Exception as error:  # safetensors' own errors: a header that does not parse, say
        raise CheckpointError(f"{path} does not parse: {error}") from None


def read_buffer(checkpoint: Path, meta: dict[str, Any]) -> dict[str, np.ndarray] | None:
    """The replay buffer's arrays, or None if the checkpoint was written without them."""
    if BUFFER not in meta["files"]:
        return None
    path = checkpoint / BUFFER
    try:
        with np.load(path, allow_pickle=False) as archive:
            return {key: archive[key] for key in archive.files}  # reading checks each CRC
    except Exception as error:  # zipfile.BadZipFile, a bad CRC, a member that is not an array
        raise CheckpointError(f"{path} does not read: {error}") from None


def move_aside(checkpoint: Path) -> Path:
    """Keep a checkpoint that did not read where a person can find it, never to load again."""
    aside = checkpoint.with_name(f"{checkpoint.name}.aside-{time.strftime('%Y%m%d-%H%M%S')}")
    os.rename(checkpoint, aside)
    return aside


def remove(folder: Path) -> None:
    """Every checkpoint of a brain (DeleteBrain)."""
    shutil.rmtree(folder, ignore_errors=True)


def saved_brains(state_dir: Path) -> dict[str, Path]:
    """Agent name -> newest checkpoint, for every brain folder under ``state_dir``. A folder
    whose newest checkpoint has no readable name is left for the brain's first use to report."""
    found: dict[str, Path] = {}
    with contextlib.suppress(FileNotFoundError):
        for folder in (state_dir / "brains").iterdir():
            checkpoint = newest(folder)
            if checkpoint is None:
                continue
            with contextlib.suppress(CheckpointError):
                agent = read_meta(checkpoint).get("agent")
                if isinstance(agent, str) and folder.name == file_key(agent):
                    found[agent] = checkpoint
    return found
