"""The engine process: start, stop on signals, survive clients, its flags. Engines of their own."""

import asyncio
import signal
import subprocess
import time
from collections.abc import Callable, Iterator

import pytest
from harness import (
    Recorder,
    TrainerGate,
    logged,
    run_cli,
    stop_cleanly,
    stop_engine,
    transition,
    unique_agent,
)

from clients.client import EngineClient
from clients.embedded import EmbeddedEngine
from protocol.limits import Limits

# A round of about a minute here, which only an engine with raised budgets accepts. The tests
# that stop an engine during it check what shows the round was given up, not the stop's
# duration: no ReceiveLoss came, and the engine did not have to kill its trainer. GIVE_UP_S
# only ends a test whose engine hangs (benchmarks/startup.py times a stop).
VERY_HEAVY = {"Nodes": 1024, "Layers": 8, "BatchSize": 32, "BufferSize": 32, "Epochs": 2000}
RAISED = ["--max-epochs", "10000", "--max-parameters", "10000000", "--max-round-cost", str(10**13)]
GIVE_UP_S = 60.0
KILLED = "killed it"  # the engine's warning when a training process did not stop in time


def gave_up_the_round(engine: EmbeddedEngine) -> None:
    """The engine stopped cleanly and its trainer ended the round between epochs itself."""
    assert not any(KILLED in line for line in engine.output), "".join(engine.output[-20:])
    assert engine.failures() == [], engine.failures()


async def wait_until(condition: Callable[[], bool], timeout: float, what: str) -> None:
    """Poll ``condition`` until true; fail after ``timeout`` s (a deadline, not a fixed sleep)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout} s")
        await asyncio.sleep(0.02)


# -- signals --------------------------------------------------------------------------------


async def stop_with(engine: EmbeddedEngine, sig=signal.SIGTERM) -> int:
    """Send ``sig``; the exit code (a failure if the engine is still there after GIVE_UP_S)."""
    engine.process.send_signal(sig)
    try:
        return await asyncio.to_thread(engine.process.wait, GIVE_UP_S)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"the engine did not stop within {GIVE_UP_S} s") from None


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
async def test_signal_stops_the_engine_promptly_while_it_trains(recorder_factory, sig) -> None:
    engine = EmbeddedEngine(RAISED)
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
        code = await stop_with(engine, sig)
        assert code == 0, "".join(engine.output[-20:])
        await asyncio.wait_for(rec.disconnected.wait(), 5)  # the client was let go
    finally:
        stop_engine(engine)
    assert rec.pending("ReceiveLoss") == []  # the round never finished: it was given up
    assert any("stopped" in line for line in engine.output), engine.output[-5:]
    gave_up_the_round(engine)


async def test_the_port_opens_before_the_trainer_and_what_arrives_meanwhile_is_kept(
    recorder_factory, tmp_path, monkeypatch
) -> None:
    """The engine listens while its training process still imports torch (seconds): a game
    that connects at once is answered, and its transitions wait for the trainer, not lost.
    The trainer is held at its start until the game has played (``TrainerGate``)."""
    gate = TrainerGate(tmp_path, monkeypatch)
    engine = EmbeddedEngine([])
    engine.start()
    try:
        await gate.held()
        rec: Recorder = await recorder_factory(engine.url)
        [trainer] = (await rec.status())["Trainers"]
        assert not trainer["Running"], trainer  # the port opened first
        agent = unique_agent("early")
        calls = 40  # more than BatchSize: rounds are due before the trainer is up
        for i in range(calls):
            ack = await rec.learn(transition(agent, PreviousObservations=None if i else "1011"))
            assert 1 <= ack["Action"] <= 8 and ack["ModelVersion"] == 0
        assert rec.pending("ReceiveLoss") == []
        gate.open()
        loss = await rec.next("ReceiveLoss", timeout=60)
        assert loss["Agent"] == agent
        brain = await rec.brain(agent)
        assert brain["Step"] == calls and brain["BufferFill"] == calls, brain
        assert brain["Training"], brain
    finally:
        stop_cleanly(engine)


async def test_a_stop_while_the_trainer_still_starts_saves_what_arrived(
    tmp_path, recorder_factory, monkeypatch
) -> None:
    args = ["--state-dir", str(tmp_path / "state")]
    gate = TrainerGate(tmp_path, monkeypatch)  # the trainer waits at its start until let go
    engine = EmbeddedEngine(args)
    engine.start()
    agent = unique_agent("hasty")
    try:
        await gate.held()
        rec: Recorder = await recorder_factory(engine.url)
        [trainer] = (await rec.status())["Trainers"]
        assert not trainer["Running"], trainer
        for i in range(5):
            await rec.learn(transition(agent, PreviousObservations=None if i else "1011"))
        await rec.disconnect()
        engine.process.send_signal(signal.SIGTERM)
        await logged(engine, "stopping: 1 brains to save")  # the stop began before the trainer
        gate.open()
        code = await asyncio.to_thread(engine.process.wait, GIVE_UP_S)
    finally:
        stop_engine(engine)
    assert code == 0, "".join(engine.output[-20:])
    said = "".join(engine.output)
    assert f"brain '{agent}' saved" in said and "not saved" not in said, said[-2000:]
    assert engine.failures() == [], engine.failures()
    again = EmbeddedEngine(args)
    again.start()
    try:
        rec = await recorder_factory(again.url)
        [brain] = (await rec.status(agent))["Brains"]  # naming it resumes it
        assert brain["Step"] == 5
    finally:
        stop_cleanly(again)


async def test_sigterm_with_an_idle_client_connected_is_prompt() -> None:
    """No training, one client connected: aiohttp must not wait long for its websocket."""
    engine = EmbeddedEngine([])
    engine.start()
    try:
        async with EngineClient(engine.url, reconnection=False) as client:
            await client.status()
            code = await stop_with(engine)  # aiohttp alone would wait 60 s for the websocket
    finally:
        stop_engine(engine)
    assert code == 0
    assert engine.failures() == [], engine.failures()


async def test_sigterm_while_a_round_trains_without_clients_exits_0_promptly() -> None:
    """A round is training, no client connected: the trainer must stop between epochs."""
    engine = EmbeddedEngine(RAISED)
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
        code = await stop_with(engine)
    finally:
        stop_engine(engine)
    assert code == 0, "".join(engine.output[-5:])
    gave_up_the_round(engine)


# -- clients come and go ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def verbose_engine() -> Iterator[EmbeddedEngine]:
    engine = EmbeddedEngine(["--verbose"])
    engine.start()
    yield engine
    stop_cleanly(engine)


async def test_a_client_that_disconnects_leaves_engine_and_brain(
    verbose_engine, recorder_factory
) -> None:
    agent = unique_agent("returning")
    first = await recorder_factory(verbose_engine.url)
    keys = {"BatchSize": 4, "Epochs": 1}
    for i in range(5):
        await first.learn(transition(agent, ActionSelected=i + 1, Instance="Hero", **keys))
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
    # An NPC it named picks up where it left: its last observation is still remembered.
    omitted = {"PreviousObservations": None, **keys}
    assert (await again.learn(transition(agent, Instance="Hero", **omitted)))["Step"] == 6
    # One it did not name was the connection's own: it went with it, so this starts an episode.
    assert (await again.learn(transition(agent, **omitted)))["Step"] == 6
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

FLAGS = [
    "--host",
    "--port",
    "--device",
    "--verbose",
    "--state-dir",
    "--seed",
    "--trainers",
    "--torch-threads",
    "--trainer-queue-bytes",
    "--token",
    "--cors-origin",
    "--certfile",
    "--keyfile",
]
LIMIT_FLAGS = ["--" + name.replace("_", "-") for name in Limits.model_fields]


def test_help_lists_every_flag() -> None:
    result = run_cli("--help")
    assert result.returncode == 0, result.stderr
    for flag in FLAGS + LIMIT_FLAGS:
        assert flag in result.stdout, flag
    assert "--max-payload-bytes" in LIMIT_FLAGS and "--max-brains" in LIMIT_FLAGS
    assert "--max-pending-rounds" in LIMIT_FLAGS and "--memory-budget" in LIMIT_FLAGS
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
