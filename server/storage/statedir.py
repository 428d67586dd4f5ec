"""The start-up check of ``--state-dir``: that brains can be written there at all.

Without it, a read-only or full folder is noticed only at the first save or autosave, long
after start, as log lines the user may never read, and what the brains learnt is lost at the
stop. So the engine writes, syncs and removes a probe file before it listens, and refuses to
start (exit code 2, as for any bad flag) if it cannot, or if less than MIN_FREE_BYTES are free.
"""

import asyncio
import contextlib
import errno
import json
import logging
import os
import shutil
import socket
import sys
import time
from pathlib import Path

import platformdirs

from server import ENGINE_NAME

log = logging.getLogger("neurostudio.statedir")

# --state-dir's default (the engine's and neurostudio-export's): this user's data folder.
DEFAULT_STATE_DIR = Path(platformdirs.user_data_dir(ENGINE_NAME))

# About a few small brains' checkpoints: less means the first saves would fail (or fill the
# disk for everything else on the machine).
MIN_FREE_BYTES = 16 * 1024 * 1024
PROBE = ".neurostudio-write-probe"


def check_state_dir(path: Path, min_free: int = MIN_FREE_BYTES) -> None:
    """Create ``path`` if needed and prove it writable; ValueError naming --state-dir if not."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f"{PROBE}-{os.getpid()}"
        with open(probe, "wb") as file:
            file.write(b"neurostudio")
            file.flush()
            os.fsync(file.fileno())
        probe.unlink()
    except OSError as error:
        raise ValueError(
            f"--state-dir {path}: brains cannot be saved there ({error.strerror or error}); "
            "give a folder this user can create and write"
        ) from None
    free = shutil.disk_usage(path).free
    if free < min_free:
        raise ValueError(
            f"--state-dir {path}: only {free / 2**20:.1f} MiB free, less than the "
            f"{min_free / 2**20:.0f} MiB the engine needs to save brains; free some space or "
            "give a folder on another disk"
        )


# -- one writer per state dir --------------------------------------------------------------
#
# Two engines on one folder write the same brains' folders, rotate away each other's
# checkpoints and clear each other's temporary folders (issue 25). So an engine holds a lock
# on LOCK_FILE for its whole life: exclusive without --ray (its training processes are the
# folder's only writers), shared between the --ray gateways of one cluster name (the learner
# actor that holds a brain writes its checkpoints, one actor per brain and cluster name;
# docs/CLUSTER.md). The lock is the operating system's, on an open file: it ends with the
# process however that ends (kill -9 included), so a file left behind is never stale, only
# rewritten. The file is never removed: a process that opened it just before the removal
# would lock a file the next one no longer sees.
LOCK_FILE = "engine.lock"
# Held only while a gateway joins (a few milliseconds): "am I the first, and if not, of which
# cluster name are the others?" must not interleave with another gateway's answer.
GATEWAYS_FILE = "gateways.lock"
# Held shared by each training process for its life, waited for alone by a new engine
# (hold_for_trainer, StateDirLock.earlier_trainers_ended: below).
TRAINERS_FILE = "trainers.lock"
# A checkpoint write takes seconds for a buffer of hundreds of MB on a slow disk; a process
# still there after this is not finishing a write: it is stopped or hung.
TRAINERS_WAIT_S = 30.0
TRAINERS_TOLD_AFTER_S = 1.0  # a wait the user notices is said, once
TRAINERS_POLL_S = 0.05
# Lock errors that mean "this file system has no locks" (some network and FUSE mounts), not
# "someone holds it": the engine then starts unguarded and says so, rather than not at all.
_NO_LOCKS = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL}

# The platform's lock calls. _try_lock returns the region it locked (which _unlock needs
# again), or None where another process holds the lock.
Region = tuple[int, int]
_BINARY = getattr(os, "O_BINARY", 0)  # Windows: no newline translation

if sys.platform == "win32":
    import msvcrt

    # msvcrt.locking has exclusive byte ranges only. A shared lock is one byte of SLOTS that
    # each holder takes for itself; the exclusive lock is all of them, so it fails while any
    # shared holder is there and keeps all of them out. The range lies far past the holder's
    # details at the start of the file: Windows keeps other processes from reading locked bytes.
    _BASE = 1 << 30
    _SLOTS = 4096

    def _try_lock(fd: int, shared: bool) -> Region | None:
        for region in ((_BASE + s, 1) for s in range(_SLOTS)) if shared else [(_BASE, _SLOTS)]:
            os.lseek(fd, region[0], os.SEEK_SET)
            try:
                msvcrt.locking(fd, msvcrt.LK_NBLCK, region[1])
            except OSError:
                continue
            return region
        return None

    def _wait_lock(fd: int) -> None:
        while True:
            os.lseek(fd, _BASE, os.SEEK_SET)
            try:  # LK_LOCK tries once a second for 10 s, then fails: long enough to go again
                msvcrt.locking(fd, msvcrt.LK_LOCK, _SLOTS)
                return
            except OSError as error:
                if error.errno != errno.EDEADLOCK:
                    raise

    def _unlock(fd: int, region: Region) -> None:
        # Closing the file would release it too, but "after a time that depends on available
        # system resources" (LockFile's documentation): the next engine should not wait.
        os.lseek(fd, region[0], os.SEEK_SET)
        msvcrt.locking(fd, msvcrt.LK_UNLCK, region[1])

else:
    import fcntl

    def _try_lock(fd: int, shared: bool) -> Region | None:
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except BlockingIOError:
            return None
        return (0, 0)  # flock's lock is the whole file's

    def _wait_lock(fd: int) -> None:
        fcntl.flock(fd, fcntl.LOCK_EX)

    def _unlock(fd: int, region: Region) -> None:
        fcntl.flock(fd, fcntl.LOCK_UN)


class StateDirLock:
    """This engine's hold on its ``--state-dir`` (``lock_state_dir``), until ``release``."""

    def __init__(self, path: Path, fd: int | None, cluster: str | None):
        self.path = path
        self._fd = fd  # None: a file system without locks, or released
        self._region: Region | None = None  # what this engine locked of the file
        self._cluster = cluster
        self._details = {"pid": os.getpid(), "host": socket.gethostname(), "port": 0}

    def listening(self, port: int) -> None:
        """Name the port in the lock file, for a second engine's refusal (known only now)."""
        self._details["port"] = port
        if self._region is None:
            return
        if self._cluster is None:
            self._write()
            return
        with _held(self.path / GATEWAYS_FILE):  # the other gateways of the folder write it too
            self._write()

    def release(self) -> None:
        _let_go(self._fd, self._region)
        self._fd = self._region = None

    async def earlier_trainers_ended(
        self, stop: asyncio.Event, wait_s: float = TRAINERS_WAIT_S
    ) -> bool:
        """True once no training process of an earlier engine writes the folder (waited for up
        to ``wait_s``); False if ``stop`` is set first. Awaited before this engine writes the
        folder or starts its own training processes (they hold it too). Polled on the event
        loop, never blocking it, so a SIGINT or SIGTERM meanwhile ends the wait at once. This
        lock is let go of where it returns False or raises (ValueError: one does not end)."""
        if self._fd is None:  # a file system without locks: nothing to wait for
            return True
        try:
            ended = await _wait_for_earlier_trainers(self.path, wait_s, stop)
        except BaseException:
            self.release()
            raise
        if not ended:
            self.release()
        return ended

    def _take(self) -> bool:
        """Alone (no --ray, or --ray local: its cluster ends with this engine)."""
        self._region = _try_lock(self._fd, shared=False)
        if self._region is None:
            return False
        self._write()
        return True

    def _join(self) -> bool:
        """Beside the other gateways of this cluster name, under the gateways' lock: the
        first one names its cluster in the file, a later one joins only under that name."""
        alone = _try_lock(self._fd, shared=False)
        if alone is not None:  # the first: nobody else holds the folder
            self._write()
            _unlock(self._fd, alone)  # for a shared lock; an engine that comes in between wins
            self._region = _try_lock(self._fd, shared=True)
            return self._region is not None
        shared = _try_lock(self._fd, shared=True)
        if shared is None:  # an engine without --ray holds it alone
            return False
        if _holder(self.path).get("cluster") != self._cluster:  # gateways of another name
            _unlock(self._fd, shared)
            return False
        self._region = shared
        self._write()  # the newest gateway, the likeliest to be still there when named
        return True

    def _write(self) -> None:
        details = {**self._details, "cluster": self._cluster} if self._cluster else self._details
        line = json.dumps(details).encode() + b"\n"
        # Written in place (not renamed: the lock is on this file). A reader of the moment may
        # see the new line over the old one's tail; it reads the first line only.
        os.lseek(self._fd, 0, os.SEEK_SET)
        os.write(self._fd, line)
        os.ftruncate(self._fd, len(line))


def lock_state_dir(path: Path, cluster: str | None = None) -> StateDirLock:
    """Hold ``path`` for this engine's life: alone, or with ``cluster`` (a --ray gateway's
    cluster name) beside the other gateways of that name; ValueError naming --state-dir if
    another engine has it. At once: the wait for an earlier engine's training processes is
    the lock's ``earlier_trainers_ended``, awaited before the engine writes the folder."""
    file = path / LOCK_FILE
    try:
        fd = os.open(file, os.O_RDWR | os.O_CREAT | _BINARY, 0o644)
    except OSError as error:
        raise ValueError(
            f"--state-dir {path}: cannot open its lock file {file.name} "
            f"({error.strerror or error}); give a folder this user can write"
        ) from None
    lock = StateDirLock(path, fd, cluster)
    try:
        if cluster is None:
            taken = lock._take()
        else:
            with _held(path / GATEWAYS_FILE):
                taken = lock._join()
    except OSError as error:
        lock.release()
        if error.errno not in _NO_LOCKS:
            raise ValueError(
                f"--state-dir {path}: cannot lock it ({error.strerror or error})"
            ) from None
        log.warning(
            "--state-dir %s cannot be locked (%s): nothing keeps a second engine from using "
            "it, and two engines on one folder overwrite each other's brains",
            path,
            error.strerror or error,
        )
        return StateDirLock(path, None, cluster)
    if not taken:
        lock.release()
        raise ValueError(_refusal(path, cluster))
    return lock


class _held:
    """``with _held(file):`` an exclusive lock on ``file``, waited for."""

    def __init__(self, file: Path):
        self._file = file

    def __enter__(self) -> None:
        self._fd = os.open(self._file, os.O_RDWR | os.O_CREAT | _BINARY, 0o644)
        try:
            _wait_lock(self._fd)
        except OSError:
            os.close(self._fd)
            raise

    def __exit__(self, *exc: object) -> None:
        os.close(self._fd)  # which releases the lock


def _holder(path: Path) -> dict:
    """The details the holder of ``path``'s lock wrote; {} where there are none yet."""
    try:
        with open(path / LOCK_FILE, "rb") as file:
            details = json.loads(file.readline())
    except (OSError, ValueError):
        return {}
    return details if isinstance(details, dict) else {}


def _refusal(path: Path, cluster: str | None) -> str:
    """Why this engine cannot have ``path``, and what to do, for the exit-2 line."""
    holder = _holder(path)
    pid, host, port = holder.get("pid"), holder.get("host"), holder.get("port")
    if pid == os.getpid() and host == socket.gethostname():
        pid = None  # what it read is its own line: the one that came in between is starting
    who = (
        f"PID {pid} on {host}, {f'port {port}' if port else 'not listening yet'}"
        if pid
        else "its details are not written yet"
    )
    others = holder.get("cluster")
    if others is None:
        return (
            f"--state-dir {path}: another engine uses this folder ({who}), and two engines "
            "on one folder overwrite each other's brains: stop that engine first, or give "
            "this one another --state-dir"
        )
    if cluster is None:
        return (
            f"--state-dir {path}: the --ray gateways of --cluster-name {others} use this "
            f"folder (the newest: {who}), and their learners write its brains: stop them "
            "first, or give this engine another --state-dir"
        )
    return (
        f"--state-dir {path}: the --ray gateways of --cluster-name {others} use this folder "
        f"(the newest: {who}); a brain's checkpoints are written by the one learner its "
        f"cluster name places it on, so one folder serves one cluster name: give "
        f"--cluster-name {others}, or another --state-dir"
    )


# -- the training processes' hold ------------------------------------------------------------
#
# The engine's lock ends with the engine, not with what it started: after a kill -9 its
# training processes (spawned children, server/service/supervisor.py) go on with the checkpoint
# write they are in, and with what waits in their pipes, until they read the pipe's end (seconds for
# a big replay buffer). A new engine that wrote the folder meanwhile would race them. So each
# training process holds a shared lock on TRAINERS_FILE for its life (hold_for_trainer), and an
# engine, once it holds LOCK_FILE and before it starts its own, waits until it can lock
# TRAINERS_FILE alone: then no training process of an earlier engine is alive. The file lists
# the pids of the processes that took it since, one a line, to name them while they are waited
# for; an engine that got it alone empties it.


class TrainerHold:
    """A training process's shared hold on its engine's ``--state-dir``, until ``release``."""

    def __init__(self, fd: int | None, region: Region | None):
        self._fd = fd  # None: a file system without locks
        self._region = region

    def release(self) -> None:
        _let_go(self._fd, self._region)
        self._fd = self._region = None


def _let_go(fd: int | None, region: Region | None) -> None:
    """Unlock ``region`` of the lock file open as ``fd`` (None: none, or already let go)."""
    if fd is None:
        return
    if region is not None:
        _unlock(fd, region)
    os.close(fd)


def hold_for_trainer(path: Path, engine_pid: int) -> TrainerHold | None:
    """A training process's hold on ``path`` for its life, beside its engine's other ones; None
    where the engine that started it (``engine_pid``) has gone and another engine has the
    folder: the process must end without writing anything."""
    try:
        fd = os.open(path / TRAINERS_FILE, os.O_RDWR | os.O_CREAT | os.O_APPEND | _BINARY, 0o644)
    except OSError as error:
        return _unguarded(path, error)
    try:
        region = _try_lock(fd, shared=True)
    except OSError as error:
        os.close(fd)
        return _unguarded(path, error)
    hold = TrainerHold(fd, region)
    # Held alone by an engine that is making sure no earlier process is alive: ours has gone.
    # Got, but the folder's lock names another engine: ours went while this process started
    # (importing torch takes seconds), and that engine found the file free before we took it.
    # Either way, what waits in this process's pipe is the earlier engine's, not to be written.
    holder = _holder(path)
    ours = holder.get("pid") in (None, engine_pid) and holder.get("host") in (
        None,
        socket.gethostname(),
    )
    if region is None or not ours:
        hold.release()
        return None
    os.write(fd, f"{os.getpid()}\n".encode())  # at the end (O_APPEND): one whole line
    return hold


def _unguarded(path: Path, error: OSError) -> TrainerHold:
    log.warning(
        "--state-dir %s: a training process cannot hold %s (%s): a new engine started after a "
        "kill -9 of this one would not wait for this process's last checkpoint write",
        path,
        TRAINERS_FILE,
        error.strerror or error,
    )
    return TrainerHold(None, None)


async def _wait_for_earlier_trainers(path: Path, wait_s: float, stop: asyncio.Event) -> bool:
    """True once no training process of an earlier engine holds ``path``, False if ``stop`` is
    set first; ValueError if one still holds it after ``wait_s``. Each try is a lock call that
    does not wait (flock LOCK_NB, LK_NBLCK), and the polls sleep on the event loop: a blocking
    lock in a thread could not be given up when the engine is told to stop."""
    try:
        fd = os.open(path / TRAINERS_FILE, os.O_RDWR | os.O_CREAT | _BINARY, 0o644)
    except OSError as error:
        raise ValueError(
            f"--state-dir {path}: cannot open its lock file {TRAINERS_FILE} "
            f"({error.strerror or error}); give a folder this user can write"
        ) from None
    try:
        started = time.monotonic()
        told = False
        while (region := _try_lock(fd, shared=False)) is None:
            if stop.is_set():
                return False
            waited = time.monotonic() - started
            if waited >= wait_s:
                raise ValueError(_trainers_refusal(path, fd, waited))
            if not told and waited >= TRAINERS_TOLD_AFTER_S:
                told = True
                log.warning(
                    "--state-dir %s: waiting for the training process of the previous engine "
                    "(%s) to finish its checkpoint write (up to %.0f s)",
                    path,
                    _pids(fd),
                    wait_s,
                )
            await asyncio.sleep(TRAINERS_POLL_S)
        # Alone: the pids listed are of processes that have all ended.
        with contextlib.suppress(OSError):  # Windows may refuse it; the list only grows then
            os.ftruncate(fd, 0)
        _unlock(fd, region)
        if told:
            log.info("--state-dir %s: the previous engine's training process has ended", path)
        return True
    except OSError as error:
        if error.errno in _NO_LOCKS:  # as LOCK_FILE, which this engine could lock: not here
            return True
        raise ValueError(
            f"--state-dir {path}: cannot lock {TRAINERS_FILE} ({error.strerror or error})"
        ) from None
    finally:
        os.close(fd)


def _pids(fd: int) -> str:
    """The processes listed in TRAINERS_FILE that are alive (all listed where that cannot be
    asked), as "pid 123" or "pids 123, 456"; "pid not known" where none is."""
    os.lseek(fd, 0, os.SEEK_SET)
    listed = []
    for word in os.read(fd, 1 << 16).split():
        with contextlib.suppress(ValueError):
            listed.append(int(word))
    alive = [pid for pid in dict.fromkeys(listed) if _alive(pid)]
    if not alive:
        return "pid not known"
    return f"pid{'s' if len(alive) > 1 else ''} {', '.join(map(str, alive))}"


def _alive(pid: int) -> bool:
    if sys.platform == "win32":  # os.kill(pid, 0) would end it there
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's: alive
        return True
    return True


def _trainers_refusal(path: Path, fd: int, waited: float) -> str:
    return (
        f"--state-dir {path}: a training process of the previous engine on this folder "
        f"({_pids(fd)}) still writes it after {waited:.0f} s of waiting, and two writers of one "
        "brain folder overwrite each other's checkpoints: let it end (a stopped one: kill -CONT "
        "it) or end it (kill it; a checkpoint it was writing is not used), then start this "
        "engine again; or give this one another --state-dir"
    )
