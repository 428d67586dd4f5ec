"""Checkpoints: a brain on disk, written atomically, read back without pickle.

Layout, under ``--state-dir``::

    brains/<key>/ckpt-000042/meta.json            format, counters, hyperparameters, the event
                                                  loop's half of the brain (JSON)
                             answer.safetensors   the weights the brain answers with
                             learner.safetensors  its networks (online, target) and Adam's state
                             buffer.npz           its replay buffer and priorities (optional)
    brains/<key>/ckpt-000037/                     the last checkpoint of the brain's previous
                                                  build (``previous_build``), if it had one
    brains/<key>/ckpt-000043.tmp-<writer>/        a checkpoint being written, or what a crash
                                                  left of one
    brains/<key>/ckpt-000041.aside-<when>/        a checkpoint that did not read, kept for a
                                                  person to look at, never loaded again
    brains/<key>/ckpt-000036.trash-<writer>/      a checkpoint being removed
    brains/<key>.trash-<writer>/                  a brain being removed (DeleteBrain)

``<key>`` is the agent's name made safe on every file system: the name's letters and digits
lowercased (other characters as ``_``), then ``-`` and 12 hex digits of the SHA-256 of the exact
name, so "Guard" and "guard" differ even where the file system folds case, and no name (not
even ``..``) can leave its folder. ``<writer>`` names the process that made the folder: 8 hex
digits of its host name's SHA-256, its PID and 8 random hex digits, so two writers never share
a temporary, and what a crash left is told from what a live writer is filling (``_alive``).

A checkpoint is written into its own temporary folder: each file fsynced, ``meta.json`` last (it
lists every file with its size, and the safetensors files' CRC-32), the folder fsynced, renamed
to ``ckpt-N`` and its parent fsynced. A crash at any moment leaves the previous checkpoint
whole. Once the new one is in place the older ones go, except the newest of another build (its
meta's ``builds``: a stray call that rebuilt the brain must not take its trained network with
the next autosave) and any whose meta does not read. What goes is first renamed out of sight, so
a reader finds a checkpoint whole or not at all. Every folder made, renamed or removed has its
parent fsynced (Pillai et al., "All File Systems Are Not Created Equal", OSDI 2014: a new entry,
a rename and a removal are durable only once their directory is). Tensors are safetensors, the
buffer ``.npz`` read with ``allow_pickle=False`` (its members carry zip CRC-32s), metadata JSON.

Only proven damage is ``CheckpointError.damaged``: a CRC-32 or a size that is not the one
written, a file that does not parse, a listed file missing from a checkpoint folder that is
there. A read the machine could not serve now (too many open files, permission, I/O, memory)
is ``CheckpointUnavailable``: the checkpoint is whole as far as anyone knows, and kept.
"""

import contextlib
import errno
import hashlib
import json
import os
import re
import secrets
import shutil
import socket
import stat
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
_WRITER = r"(?P<host>[0-9a-f]{8})-(?P<pid>\d+)-[0-9a-f]{8}"
# What a writer leaves while it works (and a crash leaves for good): a checkpoint being
# written, a checkpoint or a brain's folder being removed.
_LEFTOVER = re.compile(rf"^.+\.(?:tmp|trash)-{_WRITER}$")
_OLD_TEMPORARY = re.compile(r"^ckpt-\d{6,}\.tmp$")  # what engines before unique names wrote


class CheckpointError(Exception):
    """A checkpoint that cannot be used. ``damaged``: its files are proven broken (move it
    aside); else it is whole but not for this engine (refuse it, and say what to do).
    ``retry``: whole as far as anyone knows, and not readable now (``CheckpointUnavailable``)."""

    retry = False

    def __init__(self, message: str, damaged: bool = True):
        super().__init__(message)
        self.damaged = damaged


class CheckpointUnavailable(CheckpointError):
    """A checkpoint that could not be read now: too many open files, no permission, an I/O
    error, no memory. Nothing proves it damaged: keep it, refuse the call with the message (it
    says what to fix), and read it again on a later call."""

    retry = True

    def __init__(self, message: str):
        super().__init__(message, damaged=False)


class CheckpointGone(CheckpointUnavailable):
    """The checkpoint was removed while it was read (a newer checkpoint of the brain replaced
    it, or the brain was deleted): read the brain's ``newest`` checkpoint instead."""


# Why a read failed, and what a person does about it, for the errors that say nothing about
# the checkpoint's files. Any errno not named here is treated alike: not proof of damage.
_ADVICE = {
    errno.EMFILE: "raise the limit of open files (ulimit -n) and call again",
    errno.ENFILE: "the machine has too many files open: close some, or raise its limit "
    "(fs.file-max), and call again",
    errno.EACCES: "give the engine's user read access to it (chmod, chown) and call again",
    errno.EPERM: "give the engine's user read access to it (chmod, chown) and call again",
    errno.EIO: "the disk or network file system failed to read: check it (dmesg) and call again",
    errno.ESTALE: "the network file system lost its handle: call again",
    errno.ENOMEM: "free memory (or lower --memory-budget) and call again",
    errno.EAGAIN: "call again",
    errno.EINTR: "call again",
    errno.EBUSY: "call again",
    errno.ETIMEDOUT: "the network file system did not answer: call again",
}


def _unavailable(path: Path, error: BaseException) -> CheckpointUnavailable:
    if isinstance(error, MemoryError):
        reason, advice = "not enough memory", _ADVICE[errno.ENOMEM]
    else:
        reason = error.strerror or str(error)
        advice = _ADVICE.get(error.errno, "call again once that is fixed")
        if error.errno in errno.errorcode:
            reason = f"{reason} ({errno.errorcode[error.errno]})"
    return CheckpointUnavailable(
        f"{path} could not be read now: {reason}. The checkpoint is kept as it is: {advice}"
    )


def _read_failed(checkpoint: Path, path: Path, error: OSError) -> CheckpointError:
    """What an OSError reading ``path`` of ``checkpoint`` proves. A listed file that is not
    there (or not a file) in a checkpoint folder that is: damage, since a folder gets its
    ``ckpt-N`` name only once every file in it is written and synced. The folder itself gone:
    removed while it was read. Anything else is the machine's trouble, not the files'."""
    if error.errno in (errno.ENOENT, errno.ENOTDIR):
        try:
            whole_folder = os.stat(checkpoint)
        except FileNotFoundError:
            return CheckpointGone(
                f"{checkpoint} was removed while it was read (a newer checkpoint of the brain "
                "replaced it, or the brain was deleted): read the brain's newest checkpoint"
            )
        except OSError as other:
            return _unavailable(checkpoint, other)
        if stat.S_ISDIR(whole_folder.st_mode):
            return CheckpointError(f"{path} is missing")
    if error.errno == errno.EISDIR:
        return CheckpointError(f"{path} is a folder, not the file written")
    return _unavailable(path, error)


def file_key(agent: str) -> str:
    slug = re.sub(r"[^a-z0-9]", "_", agent.lower())[:40]
    return f"{slug}-{hashlib.sha256(agent.encode()).hexdigest()[:12]}"


def folder_for(state_dir: Path, agent: str) -> Path:
    return state_dir / "brains" / file_key(agent)


def _numbered(folder: Path) -> list[tuple[int, Path]]:
    """The brain's complete checkpoints and their numbers (half-written, moved-aside and
    half-removed ones do not count)."""
    numbered = []
    with contextlib.suppress(FileNotFoundError):
        for entry in folder.iterdir():
            match = _CHECKPOINT.match(entry.name)
            if match and entry.is_dir():
                numbered.append((int(match.group(1)), entry))
    return numbered


def newest(folder: Path) -> Path | None:
    """The brain's newest complete checkpoint (half-written and moved-aside ones do not count)."""
    numbered = _numbered(folder)
    return max(numbered)[1] if numbered else None


def previous_build(folder: Path, builds: Any) -> Path | None:
    """The newest checkpoint in ``folder`` of another build than ``builds`` (the meta's
    ``builds``: the counter of fresh networks the brain was given), None if there is none.
    ``write`` keeps it when a rebuilt brain is saved, so ``LoadBrain`` can bring back the network
    trained before a stray rebuild (another observation width, ResetBrain). Checkpoints whose
    meta is damaged or of another format are passed over; CheckpointUnavailable if one could not
    be read now (none is passed over unread)."""
    for _, checkpoint in sorted(_numbered(folder), reverse=True):
        try:
            meta = read_meta(checkpoint)
        except CheckpointGone:
            continue  # rotated away meanwhile: an older one may be the answer
        except CheckpointUnavailable:
            raise
        except CheckpointError:
            continue
        if meta.get("builds") != builds:
            return checkpoint
    return None


def write(
    folder: Path,
    meta: dict[str, Any],
    answer: dict[str, np.ndarray],
    learner: dict[str, np.ndarray],
    buffer: dict[str, np.ndarray] | None,
) -> tuple[Path, int]:
    """Write a new checkpoint of the brain in ``folder``; returns it and its size in bytes.
    The older checkpoints go once it is whole, but the newest of another build (``builds``)."""
    _make_folders(folder)
    clear_leftovers(folder)
    last = newest(folder)
    number = int(_CHECKPOINT.match(last.name).group(1)) + 1 if last else 1
    temporary = folder / f"ckpt-{number:06d}.tmp-{_writer()}"
    temporary.mkdir()
    try:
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
        final = _put_in_place(temporary, folder, number)
    except BaseException:
        shutil.rmtree(temporary, ignore_errors=True)  # a full disk, say: nothing half left
        raise
    _sync_folder(folder)
    _rotate(folder, int(_CHECKPOINT.match(final.name).group(1)), meta.get("builds"))
    return final, sum(f["bytes"] for f in files.values()) + len(document)


def _put_in_place(temporary: Path, folder: Path, number: int) -> Path:
    """Rename ``temporary`` to the next checkpoint's name. Another writer of the brain (two
    engines on one state folder) may have taken ``number`` meanwhile: then the next free one,
    so neither write is lost and the later is the newest. (A few tries: writers that keep
    taking each other's numbers are a state folder shared against the one-writer rule.)"""
    for _ in range(8):
        final = folder / f"ckpt-{number:06d}"
        try:
            os.rename(temporary, final)
            return final
        except OSError as error:
            if error.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                raise
            taken = error
        last = newest(folder)
        number = max(number, int(_CHECKPOINT.match(last.name).group(1)) if last else 0) + 1
    raise OSError(
        taken.errno,
        f"{temporary} could not take a checkpoint's name in {folder}: other writers took each "
        "next one first. Is a second engine writing this state folder?",
    )


def _rotate(folder: Path, number: int, builds: Any) -> None:
    """Remove the checkpoints older than ``number``, but the newest of another build than
    ``builds`` and any whose meta does not read (never delete what could not be looked at)."""
    kept_previous_build = False
    doomed = []
    for older, checkpoint in sorted(_numbered(folder), reverse=True):
        if older >= number:
            continue
        try:
            other = read_meta(checkpoint).get("builds")
        except CheckpointError:
            continue
        if other != builds and not kept_previous_build:
            kept_previous_build = True
            continue
        doomed.append(checkpoint)
    trash = []
    for checkpoint in doomed:
        with contextlib.suppress(FileNotFoundError):  # another writer rotated it already
            trash.append(_out_of_sight(checkpoint))
    if trash:
        _sync_folder(folder)  # the renames first: a crash then leaves only leftovers
        for path in trash:
            shutil.rmtree(path, ignore_errors=True)
        _sync_folder(folder)


def _writer() -> str:
    """This writer, for the names of its temporary folders (see the module's docstring). The
    PID is taken at each call: a forked training process is another writer than its parent."""
    return f"{_host()}-{os.getpid()}-{secrets.token_hex(4)}"


def _host() -> str:
    return hashlib.sha256(socket.gethostname().encode()).hexdigest()[:8]


def _alive(name: str) -> bool:
    """Whether the writer named in a leftover's ``name`` could still be working on it. Only a
    process of this host that no longer exists is proven gone: another host's (a network file
    system shared by --ray gateways) and a PID reused since count as alive, and are left."""
    match = _LEFTOVER.match(name)
    if match is None:
        return not _OLD_TEMPORARY.match(name)  # no engine writes that name any more
    if match["host"] != _host():
        return True
    if os.name == "nt":
        # os.kill(pid, 0) on Windows terminates the process: the Windows port must ask
        # OpenProcess instead. Until then a crashed writer's leftovers stay (they never count
        # as a checkpoint, only as bytes).
        return True
    try:
        os.kill(int(match["pid"]), 0)
    except ProcessLookupError:
        return False
    except OSError:  # PermissionError: another user's process, alive
        return True
    return True


def clear_leftovers(folder: Path) -> list[Path]:
    """Remove from a brain's folder what writers that are gone left (the temporary folder of a
    write a crash cut short, a checkpoint half removed), never what a live writer may still be
    filling (``_alive``); returns what it removed. ``write`` calls it for the brain it writes;
    call it at start-up for ``<state dir>/brains`` too, where a DeleteBrain cut short leaves
    ``<key>.trash-<writer>``."""
    removed = []
    with contextlib.suppress(FileNotFoundError):
        for entry in folder.iterdir():
            if (_LEFTOVER.match(entry.name) or _OLD_TEMPORARY.match(entry.name)) and not _alive(
                entry.name
            ):
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry, ignore_errors=True)
                else:  # a file's temporary (``write_file``)
                    with contextlib.suppress(OSError):
                        entry.unlink()
                removed.append(entry)
    if removed:
        with contextlib.suppress(OSError):  # their bytes are back either way
            _sync_folder(folder)
    return removed


def _make_folders(folder: Path) -> None:
    """``folder`` and any of its parents that are missing, each made durable in its parent."""
    missing = []
    while not folder.is_dir():
        missing.append(folder)
        folder = folder.parent
    for path in reversed(missing):
        with contextlib.suppress(FileExistsError):  # another writer made it meanwhile
            path.mkdir()
        _sync_folder(path.parent)


def _out_of_sight(path: Path) -> Path:
    """``path`` renamed to a name no reader looks for, on its way out."""
    trash = path.with_name(f"{path.name}.trash-{_writer()}")
    os.rename(path, trash)
    return trash


def write_file(path: Path, data: bytes) -> None:
    """``data`` as file ``path``, whole or not at all, with a checkpoint's care: the missing
    folders made durable, a temporary of this writer's unique name fsynced, renamed over
    ``path``, its folder fsynced. For the small files beside a brain's checkpoints (its
    journal, ``server/storage/wal.py``); a crash leaves the old file or the new one, and at most a
    temporary that ``clear_leftovers`` removes."""
    _make_folders(path.parent)
    temporary = path.with_name(f"{path.name}.tmp-{_writer()}")
    try:
        _write_synced(temporary, lambda f: f.write(data))
        os.replace(temporary, path)
    except BaseException:
        with contextlib.suppress(OSError):
            temporary.unlink()
        raise
    _sync_folder(path.parent)


def _write_synced(path: Path, fill) -> None:
    with open(path, "wb") as f:
        fill(f)
        f.flush()
        os.fsync(f.fileno())


def _sync_folder(path: Path) -> None:
    """Make the entries of folder ``path`` (files made, renamed, removed in it) durable."""
    if os.name == "nt":
        # Windows cannot open a folder to fsync it, and NTFS journals its metadata: a rename
        # there is as durable as the journal. (The engine goes native on Windows later.)
        return
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def read_meta(checkpoint: Path) -> dict[str, Any]:
    """The checkpoint's metadata, checked: its format, and its files' presence and sizes."""
    path = checkpoint / META
    try:
        size = path.stat().st_size
        if size > MAX_META_BYTES:
            raise CheckpointError(f"{path} is larger than any checkpoint writes")
        data = path.read_bytes()
    except OSError as error:
        raise _read_failed(checkpoint, path, error) from error
    except MemoryError as error:
        raise _unavailable(path, error) from error
    try:
        meta = json.loads(data)
    except ValueError as error:  # UnicodeDecodeError too
        raise CheckpointError(f"{path} does not parse as JSON: {error}") from None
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
        if not isinstance(facts, dict) or "/" in name or name in ("", ".", ".."):
            raise CheckpointError(f"{path} lists {name!r} in a form no checkpoint writes")
        try:
            size = (checkpoint / name).stat().st_size
        except OSError as error:
            raise _read_failed(checkpoint, checkpoint / name, error) from error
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
        raise _read_failed(checkpoint, path, error) from error
    except MemoryError as error:
        raise _unavailable(path, error) from error
    if zlib.crc32(data) != meta["files"][name].get("crc32"):
        raise CheckpointError(f"{path} is damaged: its CRC-32 is not the one written")
    try:
        return load_tensors(data)
    except MemoryError as error:
        raise _unavailable(path, error) from error
    except Exception as error:  # safetensors' own errors: a header that does not parse, say
        raise CheckpointError(f"{path} does not parse: {error}") from None


def read_buffer(checkpoint: Path, meta: dict[str, Any]) -> dict[str, np.ndarray] | None:
    """The replay buffer's arrays, or None if the checkpoint was written without them."""
    if BUFFER not in meta["files"]:
        return None
    path = checkpoint / BUFFER
    try:
        file = open(path, "rb")  # noqa: SIM115 (np.load reads it, the with below closes it)
    except OSError as error:
        raise _read_failed(checkpoint, path, error) from error
    try:
        with file, np.load(file, allow_pickle=False) as archive:
            return {key: archive[key] for key in archive.files}  # reading checks each CRC
    except MemoryError as error:
        raise _unavailable(path, error) from error
    except OSError as error:
        if error.errno is None:  # raised by numpy or zipfile about what they read
            raise CheckpointError(f"{path} does not read: {error}") from None
        raise _read_failed(checkpoint, path, error) from error
    except Exception as error:  # zipfile.BadZipFile, a bad CRC, a member that is not an array
        raise CheckpointError(f"{path} does not read: {error}") from None


def move_aside(checkpoint: Path) -> Path:
    """Keep a checkpoint that did not read where a person can find it, never to load again."""
    aside = checkpoint.with_name(f"{checkpoint.name}.aside-{time.strftime('%Y%m%d-%H%M%S')}")
    os.rename(checkpoint, aside)
    with contextlib.suppress(OSError):  # moved either way; a crash could only bring it back
        _sync_folder(checkpoint.parent)
    return aside


def remove(path: Path) -> None:
    """A brain's folder, every checkpoint of it (DeleteBrain), or one checkpoint. It is renamed
    out of sight first: no reader finds it half removed, and a write into it in progress fails
    at its rename rather than bringing the brain back."""
    try:
        doomed = _out_of_sight(path)
    except FileNotFoundError:
        return
    except OSError:  # not renamable here (permissions, say): removed in place, as it can be
        doomed = path
    # Best effort, as the removal itself: the caller's brain is gone already, and a crash can
    # only leave a leftover for clear_leftovers, or the whole brain as it was.
    with contextlib.suppress(OSError):
        _sync_folder(path.parent)
    shutil.rmtree(doomed, ignore_errors=True)
    with contextlib.suppress(OSError):
        _sync_folder(path.parent)


def saved_brains(state_dir: Path) -> dict[str, Path]:
    """Agent name -> newest checkpoint, for every brain folder under ``state_dir``. A folder
    whose newest checkpoint has no readable name is left for the brain's first use to report."""
    found: dict[str, Path] = {}
    with contextlib.suppress(FileNotFoundError):
        for folder in (state_dir / "brains").iterdir():
            if "." in folder.name:  # a brain being removed: keys have no dots
                continue
            checkpoint = newest(folder)
            if checkpoint is None:
                continue
            with contextlib.suppress(CheckpointError):
                agent = read_meta(checkpoint).get("agent")
                if isinstance(agent, str) and folder.name == file_key(agent):
                    found[agent] = checkpoint
    return found
