"""Helpers of the real-server tests: an event recorder, payload builders, error checks.

Ordering, which the absence checks rely on: the engine emits a request's events (ReceiveLog,
ReceivePrediction, ...) before it returns the ack, one connection delivers packets in order,
and python-socketio hands each received packet to a task of its own, started in arrival
order. ``Recorder`` files events synchronously in its handler, so once an ack has arrived,
every event the engine sent to that connection before it is already in the recorder.
"""

import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections import defaultdict
from pathlib import Path
from typing import Any

import socketio

from clients.embedded import EmbeddedEngine

FIXTURES = Path(__file__).parent / "fixtures"
EVENT_TIMEOUT_S = 10.0
# Lines an engine must never print while it serves the tests: its handlers log unexpected
# failures with a traceback and answer them with a generic error, which a test could miss.


ROOT = Path(__file__).resolve().parent.parent


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """``python -m server ARGS`` to its end: for flags that must stop it at start. On a state
    folder of its own unless ARGS give one (as EmbeddedEngine): never the user's, which an
    engine running on this machine may hold (server/statedir.lock_state_dir)."""
    with tempfile.TemporaryDirectory(prefix="neurostudio-state-") as state:
        chosen = () if "--state-dir" in args else ("--state-dir", state)
        return subprocess.run(
            [sys.executable, "-m", "server", *args, *chosen],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=timeout,
        )


async def logged(engine: EmbeddedEngine, words: str, timeout: float = 10.0) -> str:
    """The engine's log line with ``words``, once its output has it (fails after ``timeout``)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = next((line for line in engine.output if words in line), None)
        if line is not None:
            return line
        await asyncio.sleep(0.02)
    raise AssertionError(f"the engine did not say {words!r} within {timeout} s")


def free_port() -> int:
    """A port nothing listens on now, for an engine that must come back on the same one."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def load_fixture(name: str) -> Any:
    """A payload games really send (tests/fixtures, copied unchanged from shared/fixtures)."""
    return json.loads((FIXTURES / name).read_text())


def unique_agent(prefix: str = "t") -> str:
    """An agent name no other test uses (valid: letters, digits, '-')."""
    return f"{prefix}-{uuid.uuid4().hex[:16]}"


def engine_failures(engine: EmbeddedEngine) -> list[str]:
    return engine.failures()


def stop_engine(engine: EmbeddedEngine) -> int:
    return engine.stop()


def stop_cleanly(engine: EmbeddedEngine) -> None:
    """Stop an engine a test started; it must exit 0 and have logged no internal failure."""
    code = stop_engine(engine)
    assert code == 0, "".join(engine.output[-30:])
    assert engine_failures(engine) == []


# Put on PYTHONPATH, this runs at the start of every Python process: a training process (a
# multiprocessing spawn child) says it has started, then waits for the test to let it go on.
_GATE_SITECUSTOMIZE = """
import os, sys, time
from pathlib import Path
folder = os.environ.get("NEUROSTUDIO_TEST_TRAINER_GATE")
if folder and "--multiprocessing-fork" in sys.argv:
    folder = Path(folder)
    (folder / f"held-{os.getpid()}").touch()
    while not (folder / "open").exists():
        time.sleep(0.01)
"""


class TrainerGate:
    """Holds the training processes of engines started while it is set up at their very
    start, before they import torch, until ``open()``: a test of what an engine does while
    its trainer still starts waits for that, not for torch's import time to be long enough.

    ``gate = TrainerGate(tmp_path, monkeypatch)``; start the engine; ``await gate.held()``;
    ...; ``gate.open()``.
    """

    def __init__(self, folder: Path, monkeypatch: Any):
        self.folder = folder / "trainer-gate"
        self.folder.mkdir()
        (self.folder / "sitecustomize.py").write_text(_GATE_SITECUSTOMIZE)
        path = [str(self.folder), *filter(None, [os.environ.get("PYTHONPATH")])]
        monkeypatch.setenv("PYTHONPATH", os.pathsep.join(path))
        monkeypatch.setenv("NEUROSTUDIO_TEST_TRAINER_GATE", str(self.folder))

    async def held(self, count: int = 1, timeout: float = 60.0) -> None:
        """Wait until ``count`` training processes wait at the gate."""
        deadline = time.monotonic() + timeout
        while len(list(self.folder.glob("held-*"))) < count:
            if time.monotonic() > deadline:
                raise AssertionError(f"no {count} training process(es) at the gate in {timeout} s")
            await asyncio.sleep(0.02)

    def open(self) -> None:
        (self.folder / "open").touch()


def transition(agent: str, **fields: Any) -> dict:
    """A valid CallLearningEngine payload for a small brain; ``fields`` override keys."""
    payload = {
        "Agent": agent,
        "LastAction": 0,
        "ActionSelected": 1,
        "Reward": 0.0,
        "Observations": "1011",
        "PreviousObservations": "1011",
        "MaxActions": 8,
        "BatchSize": 32,
        "BufferSize": 200,
    }
    payload.update(fields)
    return payload


class Recorder:
    """A raw python-socketio client, as a game would have, that files every event it receives.

    ``await rec.call(event, payload)`` returns the ack; ``await rec.next(event)`` waits (with a
    timeout, never a fixed sleep) for the next event of that name; ``rec.pending(event)``
    takes the events already received without waiting.
    """

    def __init__(self, url: str, **client_options: Any):
        self.url = url
        self.sio = socketio.AsyncClient(**{"reconnection": False, **client_options})
        self.queues: defaultdict[str, asyncio.Queue] = defaultdict(asyncio.Queue)
        self.disconnected = asyncio.Event()
        self.sio.on("*", self._record)
        self.sio.on("disconnect", self._on_disconnect)

    def _record(self, event: str, *args: Any) -> None:
        self.queues[event].put_nowait(args[0] if len(args) == 1 else args)

    def _on_disconnect(self, *reason: Any) -> None:
        self.disconnected.set()

    async def connect(self, **options: Any) -> "Recorder":
        """Connect; ``options`` go to python-socketio's connect (auth, headers, transports)."""
        await self.sio.connect(self.url, wait_timeout=EVENT_TIMEOUT_S, **options)
        return self

    async def disconnect(self) -> None:
        if self.sio.connected:
            await self.sio.disconnect()

    @property
    def connected(self) -> bool:
        return self.sio.connected

    async def call(self, event: str, payload: Any, timeout: float = EVENT_TIMEOUT_S) -> Any:
        return await self.sio.call(event, payload, timeout=timeout)

    async def next(self, event: str, timeout: float = EVENT_TIMEOUT_S) -> Any:
        try:
            return await asyncio.wait_for(self.queues[event].get(), timeout)
        except TimeoutError:
            raise AssertionError(f"no {event} within {timeout} s") from None

    def pending(self, event: str) -> list[Any]:
        queue, items = self.queues[event], []
        while not queue.empty():
            items.append(queue.get_nowait())
        return items

    async def learn(self, payload: Any) -> dict:
        """A CallLearningEngine that must succeed: returns the ack, checked against the event."""
        ack = await self.call("CallLearningEngine", payload)
        assert "Errors" not in ack, ack
        assert await self.next("ReceivePrediction") == ack
        return ack

    async def status(self, agent: str | None = None) -> dict:
        """GetStatus through the raw socket; fails the test on a refusal."""
        ack = await self.call("GetStatus", {"Agent": agent} if agent else {})
        assert "Errors" not in ack, ack
        assert await self.next("ReceiveStatus") == ack
        return ack

    async def trainers_running(self, timeout: float = 60.0) -> None:
        """Wait until every training process is up: the engine listens before they are."""
        deadline = asyncio.get_running_loop().time() + timeout
        while not all(t["Running"] for t in (await self.status())["Trainers"]):
            if asyncio.get_running_loop().time() > deadline:
                raise AssertionError(f"the training processes were not up within {timeout} s")
            await asyncio.sleep(0.05)

    async def brain(self, agent: str) -> dict | None:
        """One brain's status entry, or None when the engine holds no brain of that name."""
        brains = (await self.status())["Brains"]
        return next((b for b in brains if b["Agent"] == agent), None)

    async def refused(self, event: str, payload: Any, *fields: str) -> dict:
        """Send a payload the engine must refuse; checks ack and ReceiveError, returns it."""
        ack = await self.call(event, payload)
        emitted = await self.next("ReceiveError")
        assert ack == emitted, (ack, emitted)
        assert set(ack) == {"Event", "Message", "Errors"}, ack
        assert ack["Event"] == event
        assert ack["Message"], ack
        named = [e["Field"] for e in ack["Errors"]]
        for field in fields:
            assert field in named, ack
        assert all(e["Problem"] for e in ack["Errors"]), ack
        # Nothing else answered it: no prediction, no status.
        assert self.pending("ReceivePrediction") == []
        assert self.connected
        return ack


async def steady(rec: Recorder, agent: str, timeout: float) -> dict:
    """The brain's status once no round it asked for is left to answer (within ``timeout``
    seconds: the caller's bound for a round, which a learner's start may hold up)."""
    async with asyncio.timeout(timeout):
        while (brain := await rec.brain(agent))["PendingRounds"]:
            await asyncio.sleep(0.05)
    return brain


def fields_of(error: dict) -> list[str]:
    return [e["Field"] for e in error["Errors"]]


def problem_of(error: dict, field: str) -> str:
    return next(e["Problem"] for e in error["Errors"] if e["Field"] == field)
