"""One writer per ``--state-dir`` (issue 25): a second engine on a folder another engine uses
refuses to start, naming the first, which serves on; the folder is free again once the first
has stopped, cleanly or by kill -9. Through real engine processes, and ``--ray`` gateways'
shared hold through the lock itself (no Ray cluster needed to hold a folder)."""

import asyncio
import json
import signal
import socket
from pathlib import Path

import pytest
from harness import run_cli, stop_cleanly

from clients.embedded import EmbeddedEngine
from server.statedir import LOCK_FILE, lock_state_dir

REFUSED_WITHIN_S = 60  # a second engine exits at start: only a hung one takes this long


def port_of(engine: EmbeddedEngine) -> int:
    return int(engine.url.rsplit(":", 1)[1].rstrip("/"))


def holder(state: Path) -> dict:
    return json.loads((state / LOCK_FILE).read_text().splitlines()[0])


async def second_engine(state: Path):
    return await asyncio.to_thread(
        run_cli, "--port", "0", "--state-dir", str(state), timeout=REFUSED_WITHIN_S
    )


async def test_a_second_engine_on_one_state_dir_exits_2_naming_the_first_which_serves_on(
    tmp_path, recorder_factory
) -> None:
    first = EmbeddedEngine(["--state-dir", str(tmp_path)])
    first.start()
    try:
        second = await second_engine(tmp_path)
        said = second.stdout + second.stderr
        assert second.returncode == 2, said
        assert f"--state-dir {tmp_path}" in said, said
        assert f"PID {first.process.pid}" in said and f"port {port_of(first)}" in said, said
        assert "stop that engine first, or give this one another --state-dir" in said, said
        assert "listening on" not in said, said

        rec = await recorder_factory(first.url)
        assert (await rec.status())["StateDir"] == str(tmp_path)
    finally:
        stop_cleanly(first)

    again = EmbeddedEngine(["--state-dir", str(tmp_path)])
    again.start()  # the folder is free once the first engine has stopped
    assert holder(tmp_path)["pid"] == again.process.pid
    stop_cleanly(again)


async def test_after_kill_9_of_the_engine_a_new_one_starts_on_its_state_dir(tmp_path) -> None:
    first = EmbeddedEngine(["--state-dir", str(tmp_path)])
    first.start()
    first.process.send_signal(signal.SIGKILL)  # the lock ends with the process; its file stays
    first.process.wait()
    first.stop()
    assert holder(tmp_path)["pid"] == first.process.pid

    again = EmbeddedEngine(["--state-dir", str(tmp_path)])
    again.start()
    assert holder(tmp_path) == {
        "pid": again.process.pid,
        "host": socket.gethostname(),
        "port": port_of(again),
    }
    stop_cleanly(again)


async def test_a_gateway_is_refused_a_state_dir_an_engine_without_ray_holds(tmp_path) -> None:
    engine = EmbeddedEngine(["--state-dir", str(tmp_path)])
    engine.start()
    try:
        with pytest.raises(ValueError, match=f"PID {engine.process.pid} on .*, port"):
            lock_state_dir(tmp_path, cluster="guards")
    finally:
        stop_cleanly(engine)
    lock_state_dir(tmp_path, cluster="guards").release()


def test_gateways_of_one_cluster_name_share_a_state_dir_and_keep_the_others_out(
    tmp_path,
) -> None:
    # Each brain's checkpoints are written by the learner actor its cluster name gives it:
    # gateways of one name share the folder; another name, or an engine without --ray
    # (its own training processes), would be a second writer of the same brains.
    a = lock_state_dir(tmp_path, cluster="guards")
    a.listening(3001)
    b = lock_state_dir(tmp_path, cluster="guards")
    with pytest.raises(ValueError) as other_name:
        lock_state_dir(tmp_path, cluster="archers")
    assert "--cluster-name guards" in str(other_name.value), other_name.value
    assert "give --cluster-name guards, or another --state-dir" in str(other_name.value)
    with pytest.raises(ValueError) as alone:
        lock_state_dir(tmp_path)
    assert "the --ray gateways of --cluster-name guards" in str(alone.value), alone.value

    a.release()  # one gateway of the name is enough to keep the others out
    with pytest.raises(ValueError, match="--cluster-name guards"):
        lock_state_dir(tmp_path, cluster="archers")
    b.release()
    archers = lock_state_dir(tmp_path, cluster="archers")  # all gone: another name may come
    with pytest.raises(ValueError, match="--cluster-name archers"):
        lock_state_dir(tmp_path, cluster="guards")
    archers.release()
    lock_state_dir(tmp_path).release()
