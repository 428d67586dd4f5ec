"""Demonstration files: a person's or a scripted expert's play, kept to teach a brain later.

One format for the Python client (``EngineClient(record=...)``, ``engine.recording(...)``),
the Gym bridge (``--record``, ``--demonstrations``) and anything else that can write text:
JSON lines, UTF-8. The first line is a header::

    {"Format": "neurostudio-demonstrations", "Version": 1, "Agent": "Guard", "Recorded": "..."}

and every line after it one CallLearningEngine payload as the wire carries it (protocol 1.2),
without its Agent and hyperparameter keys (the brain it is sent to has its own), e.g.::

    {"LastAction": 7, "ActionSelected": 6, "Reward": 1.0, "Observations": "1011", ...}

Why JSON lines: the lines are the protocol's own payloads, so a blueprint, a browser or a
script in any language writes them with what it already has; a recording that stops half-way
(a crash, a closed editor) loses at most its last line; a later recording adds to a file;
and reading one evaluates nothing (no pickle). Images would go as base64 text, as JSON-only
clients send them; demonstrations are learnt from vector observations for now.

A file is read whole and checked before anything is sent: each line against the protocol's
own models, so a bad line is named (line number, key, what is allowed) and nothing of the file
reaches a brain. A last line without its newline that does not read is a write a crash cut
short: it is left out (and a recording that adds to the file writes over it).
"""

import json
import time
from pathlib import Path
from typing import Any, TextIO

from protocol.hyperparameters import HYPERPARAMETER_KEYS
from protocol.inbound import CallLearningEngine, decode
from protocol.keys import normalise_key
from protocol.limits import Limits
from protocol.wire import ProtocolError

FORMAT = "neurostudio-demonstrations"
VERSION = 1
SUFFIX = ".jsonl"

_HEADER_KEYS = {"Format", "Version", "Agent", "Recorded", "Hyperparameters"}
# Keys a line may not carry: the brain a file is sent to decides them.
_NOT_IN_LINES = {normalise_key(k) for k in HYPERPARAMETER_KEYS} | {
    normalise_key("Agent"),
    normalise_key("Demonstration"),
}


class DemonstrationFileError(ValueError):
    """A demonstration file that does not read: the message names the file, line and key."""


class DemonstrationWriter:
    """Writes a demonstration file, a line per transition, flushed as it goes. A file that
    exists already (a demonstration file) is added to; anything else there is refused."""

    def __init__(self, path: str | Path, agent: str = "", hyperparameters: dict | None = None):
        self.path = Path(path)
        self.count = 0
        adding = self.path.exists() and self.path.stat().st_size > 0
        if adding:
            read_header(self.path)  # DemonstrationFileError if it is not one of ours
            _drop_torn_line(self.path)
        self._file: TextIO = self.path.open("a", encoding="utf-8")
        if not adding:
            header = {
                "Format": FORMAT,
                "Version": VERSION,
                "Agent": agent,
                "Recorded": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            }
            if hyperparameters:
                header["Hyperparameters"] = hyperparameters
            self._write(header)

    def write(self, payload: dict[str, Any]) -> None:
        """One CallLearningEngine payload (its Agent and hyperparameter keys are left out)."""
        kept = {k: v for k, v in payload.items() if normalise_key(k) not in _NOT_IN_LINES}
        self._write(kept)
        self.count += 1

    def _write(self, line: dict[str, Any]) -> None:
        self._file.write(json.dumps(line, separators=(",", ":"), allow_nan=False) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "DemonstrationWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_header(path: Path) -> dict[str, Any]:
    """The file's header line, checked. DemonstrationFileError if it is not one."""
    with _opened(path) as lines:
        first = next(lines, None)
    if first is None:
        raise DemonstrationFileError(f"{path}: is empty (its first line is the header)")
    return _header(path, first)


def read_demonstrations(path: str | Path, limits: Limits | None = None) -> list[dict[str, Any]]:
    """Every transition of the file, each checked as the engine would check a
    CallLearningEngine's keys. DemonstrationFileError naming the first bad line's problems."""
    path, limits = Path(path), limits or Limits()
    with _opened(path) as lines:
        first = next(lines, None)
        if first is None:
            raise DemonstrationFileError(f"{path}: is empty (its first line is the header)")
        _header(path, first)
        payloads = []
        for number, text in enumerate(lines, start=2):
            if not text.strip():
                continue
            try:
                payloads.append(_transition(path, number, text, limits))
            except DemonstrationFileError:
                if text.endswith("\n"):
                    raise
                break  # the last line, cut short by a crash as it was written
    if not payloads:
        raise DemonstrationFileError(f"{path}: holds a header and no transition")
    return payloads


def _drop_torn_line(path: Path) -> None:
    """Cut a last line that has no newline (a write a crash cut short) off the file."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with path.open("r+b") as file:
            file.truncate(data.rfind(b"\n") + 1)


def _opened(path: Path) -> TextIO:
    try:
        return path.open(encoding="utf-8")
    except OSError as error:
        raise DemonstrationFileError(f"{path}: cannot be read ({error.strerror})") from None


def _header(path: Path, text: str) -> dict[str, Any]:
    line = _json_object(path, 1, text)
    if line.get("Format") != FORMAT:
        raise DemonstrationFileError(
            f"{path} line 1: is not a demonstration file's header (its Format must be {FORMAT!r})"
        )
    if line.get("Version") != VERSION:
        raise DemonstrationFileError(
            f"{path} line 1: Version {line.get('Version')!r}; this engine reads version "
            f"{VERSION} (a newer file needs a newer engine)"
        )
    unknown = sorted(set(line) - _HEADER_KEYS)
    if unknown:
        raise DemonstrationFileError(f"{path} line 1: unknown header keys {unknown}")
    return line


def _transition(path: Path, number: int, text: str, limits: Limits) -> dict[str, Any]:
    line = _json_object(path, number, text)
    foreign = [k for k in line if normalise_key(k) in _NOT_IN_LINES]
    if foreign:
        raise DemonstrationFileError(
            f"{path} line {number}: {', '.join(foreign)} may not be in a transition's line "
            "(the brain a file is sent to has its own name and hyperparameters)"
        )
    try:
        decoded = decode(CallLearningEngine, line, limits)
    except ProtocolError as error:
        problems = "; ".join(f"{p.field} {p.problem}" for p in error.problems)
        raise DemonstrationFileError(f"{path} line {number}: {problems}") from None
    if decoded.unknown_keys:
        raise DemonstrationFileError(
            f"{path} line {number}: unknown keys {list(decoded.unknown_keys)}"
        )
    return line


def _json_object(path: Path, number: int, text: str) -> dict[str, Any]:
    try:
        line = json.loads(text)
    except json.JSONDecodeError as error:
        raise DemonstrationFileError(
            f"{path} line {number}: is not JSON ({error.msg} at column {error.colno})"
        ) from None
    if not isinstance(line, dict):
        raise DemonstrationFileError(f"{path} line {number}: must be a JSON object")
    return line
