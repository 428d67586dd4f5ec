"""Start an engine for convenience, through its public entry point: ``python -m server``.

Used by the demo commands and the tests. The engine runs as a child process on a free port;
``url`` is known once it prints its "listening on" line. Unless the arguments name a
``--state-dir``, it keeps its brains in a temporary folder, removed when it stops: an engine
started for a demo or a test never resumes brains another one saved.
"""

import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Sequence

_LISTENING = re.compile(r"listening on (https?://\S+)")
# The engine logs "HH:MM:SS LEVEL logger: message" (server/serving/cli.py). A failure is told by the
# level's place in that line or by a traceback's first line, never by words anywhere in it:
# a refusal quotes what the client sent, and a client may send " ERROR ".
_FAILURE_LEVELS = ("ERROR", "CRITICAL")
_RAY_PREFIX = re.compile(r"^\(\w+ pid=\d+(, ip=\S+)?\) ")
# Longer than the engine's own stop can take (server/serving/app.py: at most 11 s, while it waits
# for a starting training process to save what arrived).
STOP_TIMEOUT_S = 20.0


class EmbeddedEngine:
    """``with EmbeddedEngine() as engine: ... engine.url ...``; stopped with SIGTERM on exit."""

    def __init__(
        self,
        args: Sequence[str] = (),
        *,
        echo: bool = False,
        timeout: float = 60.0,
        program: Sequence[str] = (sys.executable, "-m", "server"),
    ):
        self._state: tempfile.TemporaryDirectory | None = None
        if "--state-dir" not in args:
            self._state = tempfile.TemporaryDirectory(prefix="neurostudio-state-")
            args = [*args, "--state-dir", self._state.name]
        self.program = list(program)  # another build of the engine: its command line
        self.args = ["--host", "127.0.0.1", "--port", "0", *args]
        self.echo = echo
        self.timeout = timeout
        self.url: str | None = None
        self.output: list[str] = []
        self.process: subprocess.Popen | None = None
        self._ready = threading.Event()
        self._reader: threading.Thread | None = None

    def start(self) -> str:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.process = subprocess.Popen(
            [*self.program, *self.args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        if not self._ready.wait(self.timeout) or self.url is None:
            self.stop()
            raise RuntimeError("the engine did not start:\n" + "".join(self.output[-20:]))
        return self.url

    def _read(self) -> None:
        for line in self.process.stdout:
            self.output.append(line)
            if self.echo:
                sys.stdout.write(line)
            match = _LISTENING.search(line)
            if match and self.url is None:
                self.url = match.group(1)
                self._ready.set()
        self._ready.set()  # the process ended: wake start() instead of letting it time out

    def failures(self) -> list[str]:
        """The lines of its output so far that tell of a failure inside the engine: errors
        it logged, and the first line of each traceback."""
        return [line for line in self.output if _is_failure(line)]

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> int:
        """SIGTERM, then wait; returns the exit code (kills after ``timeout``)."""
        if self.process is None:
            return 0
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            code = self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            self.process.kill()
            code = self.process.wait()
        if self._reader:
            self._reader.join(2)
        if self.process.stdout:
            self.process.stdout.close()
        if self._state is not None:
            self._state.cleanup()
        return code

    def __enter__(self) -> "EmbeddedEngine":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _is_failure(line: str) -> bool:
    line = _RAY_PREFIX.sub("", line, count=1)  # a Ray actor's line, forwarded by the engine
    fields = line.split(" ", 2)
    return line.startswith("Traceback") or (len(fields) == 3 and fields[1] in _FAILURE_LEVELS)
