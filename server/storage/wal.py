"""A brain's write-ahead journal: what it acknowledged that no checkpoint holds yet, on disk.

A checkpoint needs the training process (the learner's tensors live there); this journal does
not. The engine writes it at each autosave tick, off the event loop, so a ``kill -9`` of the
engine, of its training process or of both loses at most what came since the last tick, even
before the training process is up (while it imports torch) and for an image brain's frames,
which the brain does not keep in memory (issue 25).

Layout, in the brain's own folder (``checkpoints.folder_for``), so DeleteBrain takes it too::

    brains/<key>/journal/header.json             the brain as its build began: name,
                                                 hyperparameters (``to_wire()``), widths, seed,
                                                 build; enough to make it again from its seed
    brains/<key>/journal/seg-B-Q-F-L.wal         one flush: build B, flush Q, the entries
                                                 numbered F to L
    brains/<key>/journal/<name>.tmp-<writer>     a file being written, or what a crash left

An entry is a message its learner was sent: an ``Add`` numbered by the brain's
stored_since_build after it, or an image brain's ``Frame``, numbered as the next Add will be
(the transitions that name it come at or after that number). A checkpoint holding
stored_since_build N makes every entry numbered N or less redundant: replays skip them, and
``trim`` removes the segments whose last number is at most N.

Every file is written whole or not at all (``checkpoints.write_file``: a temporary of a unique
name, fsynced, renamed, its folder fsynced). A segment is its magic, a JSON table of its
entries, their bytes, and a CRC-32 of all that: one that does not check (a disk that lost the
write in progress) is skipped with a warning, and the others are replayed. Only a header that
does not read makes the journal unreadable (``JournalError``); NumPy and JSON only, no pickle.
"""

import contextlib
import json
import logging
import re
import struct
import zlib
from pathlib import Path
from typing import Any, NamedTuple

from server.common.messages import Add, Frame, Transition
from server.storage import checkpoints

log = logging.getLogger("neurostudio.wal")

FORMAT_VERSION = 1
FOLDER = "journal"
HEADER = "header.json"
MAGIC = b"NSWAL1\n"
MAX_HEADER_BYTES = 1 << 20  # hyperparameters and a few numbers
_SEGMENT = re.compile(r"^seg-(\d+)-(\d+)-(\d+)-(\d+)\.wal$")
_U32 = struct.Struct("<I")
ENTRY_OVERHEAD = 64  # bytes of a segment's table per entry, about: for the budget's estimate


class Entry(NamedTuple):
    """A message for the learner, with the number of the Add it is (or that follows it)."""

    number: int
    message: Add | Frame


class Batch(NamedTuple):
    """One flush of one brain: a header if its build is new to the journal, and entries."""

    agent: str
    builds: int
    seq: int
    header: dict[str, Any] | None
    entries: list[Entry]
    counters: dict[str, int]  # the brain's Step, TransitionsDropped, frame serial, at the flush
    fresh: bool = False  # its brain's first header (it replayed none): every old segment goes

    @property
    def estimate(self) -> int:
        """Bytes it will add to the brain's folder, about."""
        payload = sum(_payload_bytes(entry.message) for entry in self.entries)
        header = len(json.dumps(self.header)) if self.header else 0
        return payload + ENTRY_OVERHEAD * len(self.entries) + header + 256


class Segment(NamedTuple):
    seq: int
    entries: list[Entry]
    counters: dict[str, int]


class Journal(NamedTuple):
    """A journal read back: its header, and its build's segments that check, in order."""

    header: dict[str, Any]
    segments: list[Segment]

    @property
    def builds(self) -> int:
        return int(self.header["builds"])

    def entries(self, past: int = 0) -> list[Entry]:
        """Its entries numbered above ``past`` (what a checkpoint holding ``past`` lacks)."""
        return [e for s in self.segments for e in s.entries if e.number > past]

    def counters(self) -> dict[str, int]:
        """The brain's counters at its last flush (at the header's, if none since)."""
        newest = self.segments[-1].counters if self.segments else {}
        return {key: int(newest.get(key, self.header.get(key, 0))) for key in COUNTERS}

    @property
    def next_seq(self) -> int:
        return max((s.seq for s in self.segments), default=0) + 1


COUNTERS = ("step", "transitions_dropped", "frame_serial")


class JournalError(Exception):
    """A journal whose header does not read: the brain cannot be made from it."""


def folder_of(brain_folder: Path) -> Path:
    return brain_folder / FOLDER


def has_header(folder: Path) -> bool:
    return (folder / HEADER).is_file()


# -- writing ----------------------------------------------------------------------------------


def write(folder: Path, batch: Batch) -> int:
    """Write ``batch`` into journal ``folder``; returns the bytes it added to it (less what a
    new header removed: the segments of other builds, or all, for a ``fresh`` brain's)."""
    added = 0
    checkpoints.clear_leftovers(folder)  # a write a crash cut short
    if batch.header is not None:
        document = json.dumps({**batch.header, "format": FORMAT_VERSION}).encode()
        old = _file_bytes(folder / HEADER)
        checkpoints.write_file(folder / HEADER, document)
        added += len(document) - old
        added -= _remove_segments(
            folder, lambda builds, last: batch.fresh or builds != batch.builds
        )
    if batch.entries:
        data = encode(batch.entries, batch.counters)
        numbers = [entry.number for entry in batch.entries]
        name = f"seg-{batch.builds:06d}-{batch.seq:09d}-{min(numbers):012d}-{max(numbers):012d}"
        checkpoints.write_file(folder / f"{name}.wal", data)
        added += len(data)
    return added


def trim(folder: Path, builds: Any, held: Any) -> int:
    """A checkpoint of build ``builds`` holding stored_since_build ``held`` was written: the
    segments it makes redundant go. Returns their bytes. Not fsynced: one that comes back
    after a crash only repeats what the checkpoint holds, and replays skip it."""
    try:
        builds, held = int(builds), int(held)
    except (TypeError, ValueError):
        return 0
    return _remove_segments(folder, lambda b, last: b == builds and last <= held)


def remove(folder: Path) -> None:
    """The whole journal (a flush that ended after its brain was deleted)."""
    checkpoints.remove(folder)
    with contextlib.suppress(OSError):  # the brain's folder, if nothing else is in it
        folder.parent.rmdir()


def _remove_segments(folder: Path, doomed) -> int:
    freed = 0
    for builds, _seq, _first, last, path in _segments(folder):
        if doomed(builds, last):
            size = _file_bytes(path)
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
                freed += size
    return freed


def _segments(folder: Path) -> list[tuple[int, int, int, int, Path]]:
    found = []
    with contextlib.suppress(FileNotFoundError, NotADirectoryError):
        for entry in folder.iterdir():
            match = _SEGMENT.match(entry.name)
            if match:
                builds, seq, first, last = (int(group) for group in match.groups())
                found.append((builds, seq, first, last, entry))
    return sorted(found, key=lambda found: found[1])


def _file_bytes(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def bytes_of(folder: Path) -> int:
    """The journal's bytes on disk."""
    with contextlib.suppress(FileNotFoundError, NotADirectoryError):
        return sum(_file_bytes(entry) for entry in folder.iterdir())
    return 0


# -- the segment format -----------------------------------------------------------------------


def _payload_bytes(message: Add | Frame) -> int:
    if isinstance(message, Frame):
        return len(message.pixels) + len(message.vector)
    return len(message.transition.obs) + len(message.transition.next_obs)


def encode(entries: list[Entry], counters: dict[str, int]) -> bytes:
    """A segment: magic, table length, JSON table, the entries' bytes, CRC-32 of all before."""
    table, blobs = [], []
    for number, message in entries:
        if isinstance(message, Frame):
            table.append(["f", number, message.serial, len(message.pixels), len(message.vector)])
            blobs += [message.pixels, message.vector]
        else:
            t = message.transition
            table.append(
                [
                    "a",
                    number,
                    int(t.last_action),
                    int(t.action),
                    float(t.reward),
                    bool(t.done),
                    None if t.next_last_action is None else int(t.next_last_action),
                    int(t.steps),
                    len(t.obs),
                    len(t.next_obs),
                    int(t.instance),
                    bool(t.truncated),
                    [float(value) for value in t.continuous],
                    None if t.log_prob is None else float(t.log_prob),
                    bool(t.demonstration),
                ]
            )
            blobs += [bytes(t.obs), bytes(t.next_obs)]
    agent = entries[0].message.agent if entries else ""
    head = json.dumps({"agent": agent, "counters": counters, "entries": table}).encode()
    body = b"".join([MAGIC, _U32.pack(len(head)), head, *blobs])
    return body + _U32.pack(zlib.crc32(body))


def decode(data: bytes) -> tuple[list[Entry], dict[str, int]]:
    """A segment's entries (their generation 0: the replay gives its own) and counters.
    ValueError if it does not check."""
    if len(data) < len(MAGIC) + 8 or not data.startswith(MAGIC):
        raise ValueError("not a journal segment (its magic is missing: truncated?)")
    body, (crc,) = data[:-4], _U32.unpack(data[-4:])
    if zlib.crc32(body) != crc:
        raise ValueError("its CRC-32 is not the one written (torn or damaged)")
    start = len(MAGIC) + 4
    (length,) = _U32.unpack(body[len(MAGIC) : start])
    try:
        head = json.loads(body[start : start + length])
        agent, counters, table = head["agent"], head["counters"], head["entries"]
        at = start + length
        entries = []
        for row in table:
            if row[0] == "f":
                _, number, serial, n_pixels, n_vector = row
                pixels = body[at : at + n_pixels]
                vector = body[at + n_pixels : at + n_pixels + n_vector]
                at += n_pixels + n_vector
                entries.append(Entry(int(number), Frame(agent, 0, int(serial), pixels, vector)))
            else:
                _, number, last_action, action, reward, done, next_last, steps, n_obs, n_next = row[
                    :10
                ]
                instance, truncated, continuous, log_prob, demonstration = _later_fields(row)
                obs, next_obs = body[at : at + n_obs], body[at + n_obs : at + n_obs + n_next]
                at += n_obs + n_next
                transition = Transition(
                    obs,
                    last_action,
                    action,
                    float(reward),
                    next_obs,
                    bool(done),
                    next_last,
                    steps,
                    int(instance),
                    bool(truncated),
                    tuple(float(value) for value in continuous),
                    None if log_prob is None else float(log_prob),
                    bool(demonstration),
                )
                entries.append(Entry(int(number), Add(agent, 0, transition)))
    except (KeyError, TypeError, ValueError, IndexError) as error:
        raise ValueError(f"its table does not read ({error!r})") from None
    if at != len(body):
        raise ValueError(f"its table names {at} bytes, it holds {len(body)}")
    return entries, {key: int(value) for key, value in counters.items()}


def _later_fields(row: list) -> tuple[int, bool, list, float | None, bool]:
    """A transition row's fields added since the first format, or their defaults where the
    row was written before them: (instance, truncated) came with PPO, then continuous
    actions, then the answering policy's log probability, then demonstrations."""
    defaults = (0, False, [], None, False)
    later = tuple(row[10:15])
    return later + defaults[len(later) :]


# -- reading back -----------------------------------------------------------------------------


def read_header(folder: Path) -> dict[str, Any] | None:
    """The journal's header; None if there is none. JournalError if it does not read."""
    path = folder / HEADER
    try:
        if path.stat().st_size > MAX_HEADER_BYTES:
            raise JournalError(f"{path} is larger than any journal writes")
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as error:
        raise JournalError(f"{path} does not read now ({error.strerror or error})") from None
    try:
        header = json.loads(data)
        if header.get("format") != FORMAT_VERSION:
            raise ValueError(f"format {header.get('format')!r}, not {FORMAT_VERSION}")
        for key in ("agent", "hyperparameters", "obs_width", "seed", "builds"):
            header[key]  # noqa: B018 (each must be there)
        int(header["builds"]), int(header["obs_width"]), int(header["seed"])
    except (ValueError, KeyError, TypeError, AttributeError) as error:
        raise JournalError(f"{path} does not describe a brain ({error!r})") from None
    return header


def read(folder: Path, builds: int | None = None) -> Journal | None:
    """The journal in ``folder``: its header and the segments of its build (``builds``: of
    that build, if the header's is another, no segments). None if it has no header. A segment
    that does not check is skipped, with a warning."""
    header = read_header(folder)
    if header is None:
        return None
    wanted = int(header["builds"]) if builds is None else builds
    segments = []
    for seg_builds, seq, _first, _last, path in _segments(folder):
        if seg_builds != wanted or seg_builds != int(header["builds"]):
            continue
        try:
            entries, counters = decode(path.read_bytes())
        except FileNotFoundError:
            continue  # trimmed meanwhile
        except (OSError, ValueError) as error:
            log.warning("skipped journal segment %s: %s", path, error)
            continue
        segments.append(Segment(seq, entries, counters))
    return Journal(header, segments)


def journaled_brains(state_dir: Path) -> dict[str, Path]:
    """Agent name -> journal folder, for each brain folder with a journal header that reads
    and names the folder's agent (``checkpoints.saved_brains``' rule)."""
    found: dict[str, Path] = {}
    with contextlib.suppress(FileNotFoundError):
        for brain_folder in (state_dir / "brains").iterdir():
            if "." in brain_folder.name:
                continue
            folder = folder_of(brain_folder)
            with contextlib.suppress(JournalError):
                header = read_header(folder)
                agent = header.get("agent") if header else None
                if isinstance(agent, str) and brain_folder.name == checkpoints.file_key(agent):
                    found[agent] = folder
    return found
