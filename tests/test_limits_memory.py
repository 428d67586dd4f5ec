"""What a hostile client can make the engine keep or write: the key cache, the log, the
TensorBoard writers, and a state dir that cannot be written (issue 24). The memory figures
themselves are measured by ``benchmarks/fuzz.py --memory``, not asserted here."""

import asyncio
import time
from pathlib import Path

import pytest
import socketio
from harness import EVENT_TIMEOUT_S, stop_cleanly, unique_agent

from clients.embedded import EmbeddedEngine
from protocol.keys import MAX_AUTH_KEYS, MAX_KEY_LENGTH, auth_problem, normalise_key, value_of
from server.brains.metrics import TensorBoard
from server.serving.logthrottle import LogThrottle
from server.storage import statedir

# -- the key cache -------------------------------------------------------------------------------


def test_long_auth_keys_never_enter_the_key_cache() -> None:
    before = normalise_key.cache_info().currsize
    for i in range(50):
        auth = {f"{i:02d}" + "k" * 100_000: "x", "Token": "wrong"}
        assert value_of(auth, "Token") == "wrong"
    assert normalise_key.cache_info().currsize <= before + 1  # "Token" alone, at most
    assert normalise_key("Learning_Rate" + "x" * MAX_KEY_LENGTH) == "learningrate" + "x" * 100


def test_an_auth_with_long_or_many_keys_is_refused_with_the_reason() -> None:
    assert auth_problem({"Token": "t", "Answers": "ack"}) is None
    long = auth_problem({"k" * 1_000_000: 1})
    assert "1000000 characters" in long and f"at most {MAX_KEY_LENGTH}" in long
    assert len(long) < 300  # the key itself is not quoted whole
    many = auth_problem({f"K{i}": i for i in range(MAX_AUTH_KEYS + 1)})
    assert f"at most {MAX_AUTH_KEYS}" in many


async def test_a_client_with_a_long_auth_key_is_refused_with_the_reason(engine_url) -> None:
    client = socketio.AsyncClient(reconnection=False)
    reasons = []
    client.on("connect_error", reasons.append)
    with pytest.raises(socketio.exceptions.ConnectionError):
        await client.connect(engine_url, auth={"k" * 50_000: 1}, wait_timeout=EVENT_TIMEOUT_S)
    [error] = reasons
    assert error["message"].startswith("(auth) has a key of 50000 characters"), error


# -- the log throttle ----------------------------------------------------------------------------


class Lines:
    """A logger's stand-in: the lines it was given, formatted."""

    def __init__(self):
        self.lines: list[str] = []

    def log(self, _level, message, *args):
        self.lines.append(message % args)

    def warning(self, message, *args):
        self.log(30, message, *args)


def test_a_source_logs_a_few_lines_per_window_then_says_how_many_it_left_out() -> None:
    now = [0.0]
    throttle = LogThrottle("this client", lines=3, window_s=10.0, clock=lambda: now[0])
    logger = Lines()
    for i in range(100):
        throttle.warning(logger, "sid-a", "refused %d", i)
        throttle.warning(logger, "sid-b", "other %d", i)
    assert logger.lines == ["refused 0", "other 0", "refused 1", "other 1", "refused 2", "other 2"]
    now[0] = 12.0
    throttle.warning(logger, "sid-a", "refused %d", 100)
    assert logger.lines[-1] == "refused 100 (and 97 more like it from this client in the last 12 s)"
    throttle.forget("sid-b", logger)
    assert logger.lines[-1].startswith("sid-b: 97 more lines like its last were left out")


def test_the_throttle_remembers_a_bounded_number_of_sources() -> None:
    throttle = LogThrottle("this address", lines=1, sources=8, clock=lambda: 0.0)
    logger = Lines()
    for i in range(1000):
        throttle.warning(logger, f"10.0.{i // 256}.{i % 256}", "refused")
    assert len(throttle._windows) == 8


async def test_a_flood_of_refused_payloads_is_answered_every_time_but_logged_briefly(
    engine_url, shared_engine
) -> None:
    client = socketio.AsyncClient(reconnection=False)
    errors: asyncio.Queue = asyncio.Queue()
    client.on("ReceiveError", errors.put_nowait)
    await client.connect(engine_url, transports=["websocket"], wait_timeout=EVENT_TIMEOUT_S)
    sid = client.get_sid()
    agent = unique_agent()
    flood = 200
    for i in range(flood):
        ack = await client.call(
            "CallLearningEngine", {"Agent": agent, "Reward": f"bad{i}"}, timeout=EVENT_TIMEOUT_S
        )
        assert ack["Errors"], ack
        event = await asyncio.wait_for(errors.get(), EVENT_TIMEOUT_S)
        assert event == ack
    await client.disconnect()
    gone = f"client {sid} disconnected"
    deadline = time.monotonic() + EVENT_TIMEOUT_S
    while not any(gone in line for line in shared_engine.output):
        assert time.monotonic() < deadline, "the engine did not log the disconnect"
        await asyncio.sleep(0.05)
    about = [line for line in shared_engine.output if f" from {sid} refused" in line]
    [summary] = [line for line in shared_engine.output if f"{sid}: " in line and "left out" in line]
    assert 1 <= len(about) <= 10, len(about)  # 10 per 10 s: more only on a very slow machine
    assert f"{sid}: {flood - len(about)} more lines like its last were left out" in summary


# -- TensorBoard writers -------------------------------------------------------------------------


class Writers:
    """ScalarWriter's stand-in: which runs are open, and every one opened."""

    def __init__(self):
        self.opened: list[str] = []
        self.open: set[str] = set()

    def __call__(self, run: str, flush_secs: int):
        self.opened.append(Path(run).name)
        self.open.add(Path(run).name)
        writers = self

        class Writer:
            def add_scalar(self, *_):
                pass

            def close(self):
                writers.open.discard(Path(run).name)

        return Writer()


def test_idle_writers_are_closed_and_reopened_and_few_are_open(tmp_path) -> None:
    now = [0.0]
    writers = Writers()
    board = TensorBoard(
        tmp_path, idle_s=60.0, max_open=3, writer_type=writers, clock=lambda: now[0]
    )
    try:
        for agent in ["a", "b", "c", "d"]:
            board.add(agent, [("reward", 1.0, 1)])
        assert board.sync()
        assert writers.open == {"b", "c", "d"}  # a, written least recently, was closed
        now[0] = 30.0
        board.add("d", [("reward", 1.0, 2)])
        now[0] = 70.0  # b and c idle 70 s, d 40 s
        assert board.sync()
        assert writers.open == {"d"}
        board.add("b", [("reward", 1.0, 3)])  # back: a new event file in its run
        board.forget("d")  # deleted
        assert board.sync()
        assert writers.open == {"b"} and writers.opened == ["a", "b", "c", "d", "b"]
    finally:
        board.close()
    assert writers.open == set()


# -- the state dir -------------------------------------------------------------------------------


def test_a_state_dir_on_a_full_disk_is_refused(tmp_path, monkeypatch) -> None:
    statedir.check_state_dir(tmp_path / "brains")  # a writable one passes
    assert not list((tmp_path / "brains").iterdir())  # and keeps no probe

    class Usage:
        free = 3 * 2**20

    monkeypatch.setattr(statedir.shutil, "disk_usage", lambda _path: Usage)
    with pytest.raises(ValueError, match=r"--state-dir .*only 3\.0 MiB free, less than the 16"):
        statedir.check_state_dir(tmp_path / "brains")


@pytest.mark.parametrize("where", ["/proc", "FILE/brains"])
def test_the_engine_refuses_to_start_on_a_state_dir_it_cannot_write(tmp_path, where) -> None:
    # As root, permissions do not stop a write: /proc exists but takes no new file, and a
    # path under a regular file cannot be a folder.
    (tmp_path / "FILE").write_text("not a folder")
    path = where.replace("FILE", str(tmp_path / "FILE"))
    engine = EmbeddedEngine(["--state-dir", path], timeout=60)
    try:
        engine.start()
    except RuntimeError:
        pass  # it did not listen: what it said is below
    else:
        stop_cleanly(engine)
        pytest.fail(f"the engine started on --state-dir {path}")
    assert engine.process.wait(20) == 2
    said = "".join(engine.output)
    assert f"--state-dir {path}: brains cannot be saved there" in said, said
