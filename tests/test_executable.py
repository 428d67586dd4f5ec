"""The standalone executable (scripts/build-executable.sh): built, started, trained, stopped.

Marked slow: the build takes minutes (PyInstaller collects PyTorch). It runs in CI with the
rest; ``pytest -m "not slow"`` leaves it out. How long the bundle takes to start and to stop
is a figure, not a check: ``python benchmarks/startup.py --program DIST/neurostudio-engine``.
"""

import asyncio
import os
import signal
import subprocess
import urllib.request
from pathlib import Path

import pytest
from harness import Recorder, engine_failures, transition, unique_agent

from clients.embedded import EmbeddedEngine

ROOT = Path(__file__).resolve().parent.parent
BUILD_TIMEOUT_S = 1200


@pytest.fixture(scope="module")
def program(tmp_path_factory) -> Path:
    """The bundle, built once for this module into a temporary folder."""
    where = tmp_path_factory.mktemp("executable")
    env = {**os.environ, "DIST": str(where / "dist"), "WORK": str(where / "work")}
    build = subprocess.run(
        ["bash", "scripts/build-executable.sh"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=BUILD_TIMEOUT_S,
    )
    assert build.returncode == 0, build.stdout[-4000:] + build.stderr[-4000:]
    built = where / "dist" / "neurostudio-engine" / "neurostudio-engine"
    assert built.is_file() and os.access(built, os.X_OK), build.stdout[-2000:]
    return built


def fetch(url: str) -> tuple[int, bytes]:
    with urllib.request.urlopen(url, timeout=30) as response:
        return response.status, response.read()


@pytest.mark.slow
@pytest.mark.timeout(BUILD_TIMEOUT_S + 300)
async def test_the_built_program_serves_trains_saves_exports_and_stops(program, tmp_path) -> None:
    state = tmp_path / "state"
    engine = EmbeddedEngine(["--state-dir", str(state)], program=[str(program)], timeout=120)
    engine.start()
    agent = unique_agent("bundled")
    try:
        rec = await Recorder(engine.url).connect()
        for i in range(32):  # BatchSize: the 32nd transition schedules the first round
            await rec.learn(transition(agent, PreviousObservations=None if i else "1011"))
        loss = await rec.next("ReceiveLoss", timeout=120)  # its trainer is the program too
        assert loss["Agent"] == agent and loss["Loss"] >= 0
        saved = await rec.call("SaveBrain", {"Agent": agent})
        assert "Errors" not in saved, saved
        # The files it serves come from the bundle: the dashboard, the browser game, and the
        # Socket.IO client they load.
        for path, starts in (
            ("/", b"<!doctype html>"),
            ("/play/match-to-sample", b"<!doctype html>"),
            ("/static/play/match-to-sample.js", b"// The match-to-sample game"),
        ):
            status, page = await asyncio.to_thread(fetch, engine.url + path)
            assert status == 200 and page.lower().startswith(starts.lower()), (path, page[:80])
        status, script = await asyncio.to_thread(
            fetch, engine.url + "/static/vendor/socket.io.min.js"
        )
        assert status == 200 and len(script) > 10_000
        await rec.disconnect()
        engine.process.send_signal(signal.SIGTERM)
        code = await asyncio.to_thread(engine.process.wait, 30)  # a hang fails, not a slow stop
    finally:
        engine.stop()
    assert code == 0, "".join(engine.output[-30:])
    assert any(f"brain '{agent}' saved" in line for line in engine.output), engine.output[-30:]
    assert engine_failures(engine) == [], engine_failures(engine)
    # The same program exports the brain it saved (as neurostudio-export does).
    onnx = tmp_path / "brain.onnx"
    export = subprocess.run(
        [str(program), "export", "--state-dir", str(state), "--agent", agent, "--out", str(onnx)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert export.returncode == 0, export.stdout + export.stderr
    assert onnx.stat().st_size > 1000


@pytest.mark.slow
def test_the_built_program_answers_help_and_version(program) -> None:
    shown = subprocess.run([str(program), "--help"], capture_output=True, text=True, timeout=60)
    assert shown.returncode == 0 and "--autosave-seconds" in shown.stdout, shown.stderr
    version = subprocess.run(
        [str(program), "--version"], capture_output=True, text=True, timeout=60
    )
    assert version.returncode == 0 and version.stdout.startswith("neurostudio-engine "), version
