"""The engine process: start, stop on signals, survive clients, its flags. Engines of their own."""

import asyncio
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from harness import (
    Recorder,
    stop_cleanly,
    stop_engine,
    transition,
    unique_agent,
)

from clients.client import EngineClient
from clients.embedded import EmbeddedEngine
from protocol.limits import Limits

ROOT = Path(__file__).resolve().parent.parent
STOP_WITHIN_S = 5.0
# A round of many seconds: a stop that waited for it would miss STOP_WITHIN_S.
VERY_HEAVY = {"Nodes": 1024, "Layers": 8, "BatchSize": 32, "BufferSize": 32, "Epochs": 400}


async def wait_until(condition: Callable[[], bool], timeout: float, what: str) -> None:
    """Poll ``condition`` until true; fail after ``timeout`` s (a deadline, not a fixed sleep)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout} s")
        await asyncio.sleep(0.02)


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "server", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


# -- signals --------------------------------------------------------------------------------


async def signal_and_time(engine: EmbeddedEngine, sig=signal.SIGTERM) -> tuple[int, float]:
    """Send ``sig``; the exit code and how long the engine took to end."""
    started = time.monotonic()
    engine.process.send_signal(sig)
    code = await asyncio.to_thread(engine.process.wait, 30)
    return code, time.monotonic() - started


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
async def test_signal_stops_the_engine_promptly_while_it_trains(recorder_factory, sig) -> None:
    engine = EmbeddedEngine([])
    engine.start()
    try:
        rec: Recorder = await recorder_factory(engine.url)
        agent = unique_agent("heavy")
        for i in range(VERY_HEAVY["BatchSize"]):
            previous = None if i else "1011"
            await rec.learn(transition(agent, PreviousObservations=previous, **VERY_HEAVY))
        brain = await rec.brain(agent)
        assert (brain["PendingRounds"], brain["ModelVersion"]) == (1, 0)  # its round is on
        assert rec.connected
        code, took = await signal_and_time(engine, sig)
        assert code == 0, "".join(engine.output[-20:])
        assert took < STOP_WITHIN_S, f"stopping took {took:.2f} s"
        await asyncio.wait_for(rec.disconnected.wait(), 5)  # the client was let go
    finally:
        stop_engine(engine)
    assert any("stopped" in line for line in engine.output), engine.output[-5:]
    assert not any("Traceback" in line for line in engine.output), "".join(engine.output)


async def test_sigterm_with_an_idle_client_connected_is_prompt() -> None:
    """No training, one client connected: aiohttp must not wait long for its websocket."""
    engine = EmbeddedEngine([])
    engine.start()
    try:
        async with EngineClient(engine.url, reconnection=False) as client:
            await client.status()
            code, took = await signal_and_time(engine)
    finally:
        stop_engine(engine)
    assert code == 0
    assert took < STOP_WITHIN_S, f"stopping took {took:.2f} s"


async def test_sigterm_while_a_round_trains_without_clients_exits_0_promptly() -> None:
    """A round is training, no client connected: the trainer must stop between epochs."""
    engine = EmbeddedEngine([])
    engine.start()
    try:
        async with EngineClient(engine.url, reconnection=False) as client:
            agent = unique_agent("heavy")
            for i in range(VERY_HEAVY["BatchSize"]):
                await client.call_learning_engine(
                    agent=agent,
                    action_selected=1,
                    reward=0.0,
                    observations="1011",
                    previous_observations=None if i else "1011",
                    **VERY_HEAVY,
                )
            brain = (await client.status(agent)).brains[0]
            assert (brain.pending_rounds, brain.model_version) == (1, 0)
        code, took = await signal_and_time(engine)
    finally:
        stop_engine(engine)
    assert code == 0, "".join(engine.output[-5:])
    assert took < STOP_WITHIN_S, f"stopping took {took:.2f} s"


# -- clients come and go ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def verbose_engine() -> Iterator[EmbeddedEngine]:
    engine = EmbeddedEngine(["--verbose"])
    engine.start()
    yield engine
    # With its clients gone and nothing training, a stop is quick and clean.
    started = time.monotonic()
    stop_cleanly(engine)
    assert time.monotonic() - started < STOP_WITHIN_S


async def test_a_client_that_disconnects_leaves_engine_and_brain(
    verbose_engine, recorder_factory
) -> None:
    agent = unique_agent("returning")
    first = await recorder_factory(verbose_engine.url)
    for i in range(5):
        await first.learn(transition(agent, ActionSelected=i + 1, BatchSize=4, Epochs=1))
    await first.next("ReceiveLoss")
    await first.disconnect()
    await asyncio.wait_for(first.disconnected.wait(), 5)

    again = await recorder_factory(verbose_engine.url)
    assert verbose_engine.process.poll() is None
    brain = await again.brain(agent)
    assert brain is not None
    assert brain["Step"] == 5 and brain["BufferFill"] == 5
    assert brain["ModelVersion"] >= 1
    assert brain["Clients"] == 0  # nobody drives it now
    # The game picks up where it left: the last observation is still remembered.
    ack = await again.learn(transition(agent, BatchSize=4, Epochs=1, PreviousObservations=None))
    assert ack["Step"] == 6
    # Its training now reaches the new connection.
    assert (await again.next("ReceiveLoss"))["Agent"] == agent
    assert (await again.brain(agent))["Clients"] == 1


async def test_verbose_prints_a_line_per_transition_and_per_round(verbose_engine) -> None:
    agent = unique_agent("chatty")
    rounds = []
    async with EngineClient(verbose_engine.url, reconnection=False) as client:
        client.on_loss(lambda loss: rounds.append(loss) if loss.agent == agent else None)
        for i in range(12):
            prediction = await client.call_learning_engine(
                agent=agent,
                action_selected=i % 8 + 1,
                reward=1.0,
                observations="1011",
                previous_observations="1011",
                batch_size=4,
                epochs=1,
            )
            await client.wait_for_training(prediction)
    assert len(rounds) == 12 - 3

    def lines(marker: str) -> list[str]:
        return [line for line in verbose_engine.output if f"{agent} {marker} " in line]

    await wait_until(
        lambda: len(lines("step")) >= 12 and len(lines("round")) >= 9, 5, "verbose lines"
    )
    assert len(lines("step")) == 12, lines("step")
    assert len(lines("round")) == len(rounds), lines("round")
    assert "step 12: predict" in lines("step")[-1]
    assert "loss" in lines("round")[-1]


# -- the command line -------------------------------------------------------------------------

FLAGS = ["--host", "--port", "--device", "--verbose", "--state-dir", "--seed", "--torch-threads"]
LIMIT_FLAGS = ["--" + name.replace("_", "-") for name in Limits.model_fields]


def test_help_lists_every_flag() -> None:
    result = run_cli("--help")
    assert result.returncode == 0, result.stderr
    for flag in FLAGS + LIMIT_FLAGS:
        assert flag in result.stdout, flag
    assert "--max-payload-bytes" in LIMIT_FLAGS and "--max-brains" in LIMIT_FLAGS
    assert "--max-pending-rounds" in LIMIT_FLAGS and len(LIMIT_FLAGS) == 8
    assert "(default: 3000)" in result.stdout


def test_version_flag() -> None:
    result = run_cli("--version")
    assert result.returncode == 0
    assert "neurostudio-engine" in result.stdout


def test_device_cuda_without_cuda_exits_nonzero_with_a_clear_message() -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    result = run_cli("--port", "0", "--device", "cuda")
    assert result.returncode != 0
    output = result.stdout + result.stderr
    assert "CUDA is not available" in output and "--device cpu" in output, output
    assert "Traceback" not in output
    assert "listening" not in output


def test_bad_flag_value_exits_2_without_starting() -> None:
    result = run_cli("--port", "0", "--max-payload-bytes", "10")
    assert result.returncode == 2
    assert "max_payload_bytes" in result.stderr or "MaxPayloadBytes" in result.stderr
    assert "Traceback" not in result.stderr


def test_embedded_engine_stop_closes_its_pipe() -> None:
    engine = EmbeddedEngine(["--port", "-1"])  # refused at once, before torch is imported
    with pytest.raises(RuntimeError, match="did not start"):
        engine.start()
    assert engine.stop() == 2
    assert engine.process.stdout.closed
