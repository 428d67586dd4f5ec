"""Fixtures of the real-server harness: one shared engine, connected clients, recorders.

Starting an engine costs ~3 s (it listens after half a second; its training process imports
torch and warms up meanwhile), so the protocol tests share one (``engine_url``), ready to
train before the first test, and keep apart by giving every test its own agent names
(``harness.unique_agent``). Tests that need special flags start their own ``EmbeddedEngine``.
"""

import time
from collections.abc import AsyncIterator, Iterator

import pytest
from harness import EVENT_TIMEOUT_S, Recorder, stop_cleanly, unique_agent

from clients.client import EngineClient
from clients.embedded import EmbeddedEngine

TRAINER_READY, TRAINER_READY_S = "training process 0 ready", 120.0
_running: list[EmbeddedEngine] = []  # the shared engine, for the report of a failed test


@pytest.fixture(scope="session")
def shared_engine() -> Iterator[EmbeddedEngine]:
    engine = EmbeddedEngine(["--max-pending-rounds", "8"])
    engine.start()
    deadline = time.monotonic() + TRAINER_READY_S  # so no test depends on the ones before it
    while not any(TRAINER_READY in line for line in engine.output):
        assert time.monotonic() < deadline, "".join(engine.output[-20:])
        time.sleep(0.05)
    _running.append(engine)
    yield engine
    _running.remove(engine)
    stop_cleanly(engine)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    """A failed test's report shows what the shared engine printed last."""
    report = yield
    if report.failed and _running:
        report.sections.append(("shared engine's output", "".join(_running[0].output[-60:])))
    return report


@pytest.fixture(autouse=True)
def _the_shared_engine_logs_no_failure():
    """A test after which the shared engine has logged a failure fails itself, so the report
    names it (the session's end checks the whole run again, in ``stop_cleanly``)."""
    before = len(_running[0].failures()) if _running else None
    yield
    if _running and before is not None:
        new = _running[0].failures()[before:]
        assert new == [], "the shared engine logged failures:\n" + "".join(new)


@pytest.fixture(scope="session")
def engine_url(shared_engine: EmbeddedEngine) -> str:
    assert shared_engine.url is not None
    return shared_engine.url


@pytest.fixture
async def client(engine_url: str) -> AsyncIterator[EngineClient]:
    engine = EngineClient(engine_url, reconnection=False, timeout=EVENT_TIMEOUT_S)
    await engine.connect()
    yield engine
    await engine.disconnect()


@pytest.fixture
def agent() -> str:
    return unique_agent()


@pytest.fixture
async def recorder_factory() -> AsyncIterator:
    """``await recorder_factory(url)``: connected Recorders, all disconnected after the test."""
    made: list[Recorder] = []

    async def make(url: str) -> Recorder:
        recorder = Recorder(url)
        made.append(recorder)
        return await recorder.connect()

    yield make
    for recorder in made:
        await recorder.disconnect()


@pytest.fixture
async def rec(engine_url: str, recorder_factory) -> Recorder:
    """A Recorder connected to the shared engine."""
    return await recorder_factory(engine_url)
