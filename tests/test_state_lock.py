"""One writer per ``--state-dir`` (issue 25): a second engine on a folder another engine uses
refuses to start, naming the first, which serves on; the folder is free again once the first
has stopped, cleanly or by kill -9, and once the first one's training processes, which
outlive a kill -9 by their last checkpoint write, have ended. Through real engine processes,
and ``--ray`` gateways' shared hold through the lock itself (no Ray cluster needed to hold a
folder)."""

import asyncio
import contextlib
import json
import os
import signal
import socket
from pathlib import Path

import pytest
from harness import TrainerGate, logged, run_cli, stop_cleanly

from clients.embedded import EmbeddedEngine
from server.storage.statedir import LOCK_FILE, StateDirLock, hold_for_trainer, lock_state_dir

REFUSED_WITHIN_S = 60  # a second engine exits at start: only a hung one takes this long
STARTED_WITHIN_S = 60  # an engine's start imports torch: seconds on a busy machine
WAITING = "waiting for the training process of the previous engine"


def port_of(engine: EmbeddedEngine) -> int:
    return int(engine.url.rsplit(":", 1)[1].rstrip("/"))


async def said_first(engine: EmbeddedEngine, *words: str) -> str:
    """The first line of ``engine``'s output with any of ``words``."""
    found = [asyncio.create_task(logged(engine, w, timeout=STARTED_WITHIN_S)) for w in words]
    done, waiting = await asyncio.wait(found, return_when=asyncio.FIRST_COMPLETED)
    for task in waiting:
        task.cancel()
    lines = [task.result() for task in done]
    return min(lines, key=engine.output.index)


async def locked_once_trainers_ended(path: Path, wait_s: float = 0) -> StateDirLock:
    """The engine's hold on ``path``, as serve() takes it before the engine starts."""
    lock = lock_state_dir(path)
    assert await lock.earlier_trainers_ended(asyncio.Event(), wait_s)
    return lock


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


async def killed_engine_with_a_stopped_trainer(
    state: Path, recorder_factory
) -> tuple[EmbeddedEngine, int]:
    """An engine on ``state`` killed by kill -9 while its training process (the pid returned)
    is stopped (SIGSTOP): as one still inside a long checkpoint write."""
    first = EmbeddedEngine(["--state-dir", str(state)])
    first.start()
    rec = await recorder_factory(first.url)
    await rec.trainers_running()  # each holds the folder from its start on
    trainer = (await rec.status())["Trainers"][0]["Pid"]
    await rec.disconnect()
    os.kill(trainer, signal.SIGSTOP)
    first.process.send_signal(signal.SIGKILL)
    first.process.wait()
    return first, trainer


@pytest.mark.parametrize("release", [signal.SIGCONT, signal.SIGKILL], ids=["cont", "kill"])
async def test_a_new_engine_waits_for_the_training_process_of_a_killed_one(
    tmp_path, recorder_factory, release
) -> None:
    first, trainer = await killed_engine_with_a_stopped_trainer(tmp_path, recorder_factory)
    again = EmbeddedEngine(["--state-dir", str(tmp_path)], timeout=STARTED_WITHIN_S)
    starting = asyncio.create_task(asyncio.to_thread(again.start))
    try:
        try:
            # The old trainer is stopped: the new engine waits before it listens or trains.
            line = await said_first(again, WAITING, "listening on")
            assert WAITING in line and f"(pid {trainer})" in line, "".join(again.output)
            assert not starting.done() and again.url is None, "".join(again.output)
            assert not any("training process 0 ready" in said for said in again.output)
        finally:
            os.kill(trainer, release)  # cont: it reads its pipe's end and ends; kill: it ends
        url = await starting
        await logged(again, "the previous engine's training process has ended")
        rec = await recorder_factory(url)
        await rec.trainers_running()  # its own training process holds the folder beside it
        assert holder(tmp_path)["pid"] == again.process.pid
        stop_cleanly(again)
    finally:
        await asyncio.wait([starting])
        again.stop()
        first.stop()  # its output's reader: the old training process held its end until now


async def test_a_training_process_still_starting_when_its_engine_was_killed_writes_nothing(
    tmp_path, monkeypatch, recorder_factory
) -> None:
    # Its pipe holds what the killed engine sent it (Saves among them); the new engine found
    # the folder free, since the process did not hold it yet (it was importing torch).
    gate = TrainerGate(tmp_path, monkeypatch)
    state = tmp_path / "state"
    first = EmbeddedEngine(["--state-dir", str(state)], timeout=STARTED_WITHIN_S)
    first.start()  # it listens before its training process is up
    await gate.held()
    first.process.send_signal(signal.SIGKILL)
    first.process.wait()

    again = EmbeddedEngine(["--state-dir", str(state)], timeout=STARTED_WITHIN_S)
    try:
        await asyncio.to_thread(again.start)
        await gate.held(2)  # its own training process, at the gate too
        gate.open()
        # The old process's output still reaches the first engine's reader, through its stdout.
        line = await logged(first, "has gone and another engine uses", timeout=STARTED_WITHIN_S)
        assert f"(pid {first.process.pid})" in line, line
        rec = await recorder_factory(again.url)
        await rec.trainers_running()
        stop_cleanly(again)
    finally:
        gate.open()
        again.stop()
        first.stop()


async def test_an_engine_refuses_a_state_dir_a_training_process_still_holds(tmp_path) -> None:
    # As an earlier engine's training process, stopped or hung, that does not end in the
    # bound a new engine waits (TRAINERS_WAIT_S; none here, the outcome is the same).
    trainer = hold_for_trainer(tmp_path, os.getpid())
    assert trainer is not None
    with pytest.raises(ValueError) as refused:
        await locked_once_trainers_ended(tmp_path)
    said = str(refused.value)
    assert said.startswith(f"--state-dir {tmp_path}: a training process"), said
    assert f"(pid {os.getpid()})" in said, said
    assert "kill -CONT it) or end it" in said and "another --state-dir" in said, said

    trainer.release()  # the refusal let go of the engine's lock too
    (await locked_once_trainers_ended(tmp_path)).release()


async def test_the_wait_for_a_training_process_leaves_the_event_loop_free(tmp_path) -> None:
    # The loop serves everything else meanwhile (here: this test, which lets the process go).
    trainer = hold_for_trainer(tmp_path, os.getpid())
    lock = lock_state_dir(tmp_path)
    waiting = asyncio.create_task(lock.earlier_trainers_ended(asyncio.Event()))
    await asyncio.sleep(0)  # the wait has begun: it found the trainer's hold
    assert not waiting.done()
    trainer.release()
    assert await waiting
    with pytest.raises(ValueError, match="another engine uses this folder"):
        lock_state_dir(tmp_path)  # the engine's hold is kept for its life
    lock.release()


async def test_a_stop_ends_the_wait_and_lets_go_of_the_folder(tmp_path) -> None:
    trainer = hold_for_trainer(tmp_path, os.getpid())
    stop = asyncio.Event()
    lock = lock_state_dir(tmp_path)
    waiting = asyncio.create_task(lock.earlier_trainers_ended(stop))
    await asyncio.sleep(0)
    stop.set()
    assert await waiting is False
    lock_state_dir(tmp_path).release()  # let go of: another engine may take the folder
    trainer.release()


async def test_an_engine_waiting_for_a_killed_ones_training_process_stops_at_sigterm(
    tmp_path, recorder_factory
) -> None:
    """Fails before the wait was awaited: it blocked the event loop, so the SIGTERM handler
    ran only once the wait had run out (TRAINERS_WAIT_S, 30 s, the old process still
    stopped) and the engine exited 2, refusing the folder, instead of stopping when told."""
    first, trainer = await killed_engine_with_a_stopped_trainer(tmp_path, recorder_factory)
    again = EmbeddedEngine(["--state-dir", str(tmp_path)], timeout=STARTED_WITHIN_S)
    starting = asyncio.create_task(asyncio.to_thread(again.start))
    try:
        await logged(again, WAITING, timeout=STARTED_WITHIN_S)
        again.process.send_signal(signal.SIGTERM)
        with pytest.raises(RuntimeError, match="did not start"):
            await starting  # it ends without listening; its output is all read then
        said = "".join(again.output)
        assert again.process.returncode == 0, said
        assert "stopped while waiting for the previous engine's training process" in said, said
        assert "still writes it after" not in said, said  # the refusal at the wait's end
        assert "training process 0 ready" not in said, said
        os.kill(trainer, 0)  # still there, still stopped: the stop did not wait for it
    finally:
        os.kill(trainer, signal.SIGKILL)
        with contextlib.suppress(RuntimeError):
            await starting
        again.stop()
        first.stop()  # its output's reader: the old training process held its end until now


async def test_training_processes_of_one_engine_share_its_state_dir(tmp_path) -> None:
    # Several at once (--trainers), and a restarted one beside one still ending.
    engine = await locked_once_trainers_ended(tmp_path)
    first = hold_for_trainer(tmp_path, os.getpid())
    second = hold_for_trainer(tmp_path, os.getpid())
    assert first is not None and second is not None
    first.release()
    second.release()
    engine.release()


async def test_a_training_process_of_another_engine_is_refused_its_folder(tmp_path) -> None:
    engine = await locked_once_trainers_ended(tmp_path)  # this process's, in the lock file
    assert hold_for_trainer(tmp_path, os.getpid() + 1) is None
    engine.release()
