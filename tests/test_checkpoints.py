"""server/checkpoints.py, and the learner and buffer as a checkpoint holds them."""

import json
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from brains import learner_for

from protocol.hyperparameters import Hyperparameters
from server import checkpoints
from server.brain import Brain
from server.learner import Learner
from server.messages import Create, Transition
from server.replay import ReplayBuffer
from server.weights import Snapshot, from_arrays, to_arrays

ROOT = Path(__file__).resolve().parent.parent


def some_checkpoint(folder: Path, buffer: bool = True, rows: int = 10) -> Path:
    meta = {"agent": "npc", "step": 3}
    answer = {"weights.0.matrix": np.ones((2, 3), np.float32), "weights.0.bias": np.zeros(3)}
    learner = {"online.0.weight": np.arange(6, dtype=np.float32).reshape(3, 2)}
    arrays = {"obs": np.arange(rows * 4, dtype=np.float32).reshape(rows, 4)} if buffer else None
    path, _ = checkpoints.write(folder, meta, answer, learner, arrays)
    return path


def test_a_checkpoint_reads_back_as_written(tmp_path) -> None:
    path = some_checkpoint(tmp_path / "npc")
    assert path.name == "ckpt-000001" and checkpoints.newest(tmp_path / "npc") == path
    meta = checkpoints.read_meta(path)
    assert meta["agent"] == "npc" and meta["format"] == checkpoints.FORMAT_VERSION
    learner = checkpoints.read_tensors(path, meta, checkpoints.LEARNER)
    np.testing.assert_array_equal(learner["online.0.weight"], np.arange(6).reshape(3, 2))
    assert checkpoints.read_buffer(path, meta)["obs"].shape == (10, 4)
    # A second one replaces the first once it is whole.
    second = some_checkpoint(tmp_path / "npc")
    assert second.name == "ckpt-000002" and not path.exists()


def test_without_the_buffer_there_is_no_buffer_file(tmp_path) -> None:
    path = some_checkpoint(tmp_path / "npc", buffer=False)
    meta = checkpoints.read_meta(path)
    assert checkpoints.read_buffer(path, meta) is None and not (path / checkpoints.BUFFER).exists()


@pytest.mark.parametrize("name", ["answer.safetensors", "learner.safetensors", "buffer.npz"])
def test_a_truncated_file_is_found_before_anything_is_used(tmp_path, name) -> None:
    path = some_checkpoint(tmp_path / "npc")
    data = (path / name).read_bytes()
    (path / name).write_bytes(data[: len(data) // 2])
    with pytest.raises(checkpoints.CheckpointError, match="truncated") as caught:
        checkpoints.read_meta(path)
    assert caught.value.damaged


def test_a_flipped_byte_is_found_by_its_crc(tmp_path) -> None:
    path = some_checkpoint(tmp_path / "npc")
    data = bytearray((path / checkpoints.LEARNER).read_bytes())
    data[-1] ^= 0xFF  # inside the tensor data, where no parser would notice
    (path / checkpoints.LEARNER).write_bytes(bytes(data))
    meta = checkpoints.read_meta(path)  # sizes are right
    with pytest.raises(checkpoints.CheckpointError, match="CRC-32"):
        checkpoints.read_tensors(path, meta, checkpoints.LEARNER)


def test_a_flipped_byte_in_the_buffer_is_found_by_the_zip_crc(tmp_path) -> None:
    path = some_checkpoint(tmp_path / "npc", rows=10000)
    data = bytearray((path / checkpoints.BUFFER).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (path / checkpoints.BUFFER).write_bytes(bytes(data))
    with pytest.raises(checkpoints.CheckpointError, match="does not read"):
        checkpoints.read_buffer(path, checkpoints.read_meta(path))


def test_another_format_is_refused_not_damaged(tmp_path) -> None:
    path = some_checkpoint(tmp_path / "npc")
    meta = json.loads((path / checkpoints.META).read_text())
    (path / checkpoints.META).write_text(json.dumps({**meta, "format": 99}))
    with pytest.raises(checkpoints.CheckpointError, match="format 99") as caught:
        checkpoints.read_meta(path)
    assert not caught.value.damaged and "DeleteBrain" in str(caught.value)


def test_a_checkpoint_moved_aside_is_never_the_newest_again(tmp_path) -> None:
    path = some_checkpoint(tmp_path / "npc")
    aside = checkpoints.move_aside(path)
    assert aside.exists() and ".aside-" in aside.name
    assert checkpoints.newest(tmp_path / "npc") is None


def test_what_a_crash_mid_write_leaves_is_ignored_and_cleaned(tmp_path) -> None:
    first = some_checkpoint(tmp_path / "npc")
    half = tmp_path / "npc" / "ckpt-000002.tmp"  # a crash before the rename
    half.mkdir()
    (half / checkpoints.ANSWER).write_bytes(b"half")
    assert checkpoints.newest(tmp_path / "npc") == first
    checkpoints.read_meta(first)
    second = some_checkpoint(tmp_path / "npc")
    assert second.name == "ckpt-000002" and not half.exists()


# A process that writes one checkpoint (step 7, answer weights of 2) and is stopped inside
# the write at STAGE: a hook in the write path writes what it would up to there (half of the
# file, for a file), says "inside STAGE" on stdout and waits on stdin, which never answers.
# So the SIGKILL lands where the test says, not wherever a timer happened to fall.
WRITER = textwrap.dedent(
    """
    import io, os, shutil, sys
    import numpy as np
    from pathlib import Path
    from server import checkpoints
    folder, stage = Path(sys.argv[1]), sys.argv[2]

    def inside():
        print("inside", stage, flush=True)
        sys.stdin.read()  # the parent kills this process here
        raise SystemExit("the parent did not kill the writer")

    write_synced, rename, rmtree = checkpoints._write_synced, os.rename, shutil.rmtree

    def torn_write(path, fill):
        if path.name != stage:
            return write_synced(path, fill)
        whole = io.BytesIO()
        fill(whole)
        with open(path, "wb") as f:  # half of the file reaches the disk
            f.write(whole.getvalue()[: len(whole.getvalue()) // 2])
            f.flush()
            os.fsync(f.fileno())
        inside()

    def stopped_rename(source, target):
        if stage == "rename":
            inside()
        return rename(source, target)

    def stopped_rmtree(path, *args, **kwargs):
        if stage == "cleanup" and not Path(path).name.endswith(".tmp"):
            inside()  # the new checkpoint is in place, the old one not yet removed
        return rmtree(path, *args, **kwargs)

    checkpoints._write_synced = torn_write
    checkpoints.os.rename = stopped_rename
    checkpoints.shutil.rmtree = stopped_rmtree
    buffer = {"obs": np.ones((1000, 256), np.float32)}
    answer = {"weights.0.matrix": np.full((2, 3), 2, np.float32)}
    checkpoints.write(folder, {"agent": "npc", "step": 7}, answer, {"b": np.ones(3)}, buffer)
    print("written", flush=True)
    """
)


@pytest.mark.parametrize(
    "stage, previous, left",
    [
        (checkpoints.BUFFER, True, "previous"),
        (checkpoints.META, True, "previous"),
        ("rename", True, "previous"),  # every file written and synced, not yet in place
        ("cleanup", True, "new"),  # in place: the new one is whole and the newest
        (checkpoints.BUFFER, False, "none"),  # the brain's first checkpoint
    ],
)
def test_a_process_killed_while_it_writes_leaves_a_whole_checkpoint(
    tmp_path, stage, previous, left
) -> None:
    folder = tmp_path / "npc"
    if previous:
        some_checkpoint(folder)  # ckpt-000001: step 3, answer weights of 1
    writer = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(folder), stage],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        said = writer.stdout.readline()  # blocks until the hook is reached (or the end)
        writer.send_signal(signal.SIGKILL)
        assert writer.wait(timeout=60) == -signal.SIGKILL
        rest = writer.stdout.read()
    finally:
        writer.stdin.close()
        writer.stdout.close()
    # The write had begun (the hook is inside it) and had not finished.
    assert said == f"inside {stage}\n" and "written" not in rest, (said, rest)
    number = 2 if previous else 1
    assert (folder / f"ckpt-{number:06d}.tmp").exists() == (stage != "cleanup")
    newest = checkpoints.newest(folder)
    if left == "none":
        assert newest is None
        return
    assert newest is not None and newest.name == f"ckpt-{1 if left == 'previous' else 2:06d}"
    meta = checkpoints.read_meta(newest)  # whole: it reads, every size as written
    step, weight, rows = (3, 1, 10) if left == "previous" else (7, 2, 1000)
    assert meta["step"] == step
    answer = checkpoints.read_tensors(newest, meta, checkpoints.ANSWER)
    assert (answer["weights.0.matrix"] == weight).all()
    assert checkpoints.read_buffer(newest, meta)["obs"].shape[0] == rows


def test_file_keys_are_safe_and_distinct() -> None:
    names = ["Guard", "guard", "..", ".", "a b", "A-B_c.d", "x" * 64]
    keys = [checkpoints.file_key(n) for n in names]
    assert len(set(keys)) == len(names)  # "Guard" and "guard" too, on case-folding disks
    assert len({k.lower() for k in keys}) == len(names)
    for key in keys:
        assert "/" not in key and key not in (".", "..") and len(key) <= 60
        assert all(c.isalnum() or c in "_-" for c in key), key
    root = Path("/state")
    assert checkpoints.folder_for(root, "..").parent == root / "brains"


def test_snapshots_as_arrays_and_back() -> None:
    learner = learner_for(Brain("b", Hyperparameters(noisy_nets=True), 4, 0, lambda: 1).messages[0])
    snapshot = learner.weights()
    back = from_arrays(to_arrays(snapshot), "elu")
    for a, b in zip(
        (*snapshot.weights.matrices, *snapshot.greedy_weights.matrices),
        (*back.weights.matrices, *back.greedy_weights.matrices),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError):
        from_arrays({"weights.0.matrix": np.ones((2, 2))}, "elu")


@pytest.mark.parametrize(
    "options",
    [{}, {"target_update": 3, "dueling": True}, {"noisy_nets": True, "tau": 0.1}],
    ids=["plain", "dueling-target", "noisy-polyak"],
)
def test_a_learner_from_its_checkpoint_goes_on_as_it_would_have(tmp_path, options) -> None:
    hp = Hyperparameters(batch_size=4, buffer_size=20, epochs=2, **options)
    learner = Learner(hp, 4, torch.device("cpu"), 1)
    f = np.ones(4, np.float32)
    for i in range(30):  # more than the buffer holds: a wrapped ring
        learner.add(Transition(f * i, 0, 1 + i % 8, float(i % 3), f * (i + 1), i % 7 == 0))
    for _ in range(5):
        learner.train_round()
    answer, arrays, buffer, facts = learner.checkpoint(with_buffer=True)
    path, _ = checkpoints.write(tmp_path / "b", {"learner": facts}, answer, arrays, buffer)
    meta = checkpoints.read_meta(path)
    again = Learner.from_checkpoint(
        hp,
        4,
        torch.device("cpu"),
        1,
        checkpoints.read_tensors(path, meta, checkpoints.LEARNER),
        checkpoints.read_buffer(path, meta),
        meta["learner"],
    )
    assert len(again.buffer) == len(learner.buffer) == 20 and again.rounds == 5
    for _ in range(3):  # same samples, same noise, same steps: the same losses
        assert again.train_round().loss == learner.train_round().loss


def test_a_buffer_refilled_from_a_bigger_one_keeps_the_newest() -> None:
    big = ReplayBuffer(10, 2)
    for k in range(14):
        big.add(np.full(2, k, np.float32), 0, 1, 0.0, np.full(2, k, np.float32), False)
    small = ReplayBuffer(4, 2)
    small.load_arrays(big.to_arrays())
    assert [int(small._arrays.obs[i, 0]) for i in small.window()] == [10, 11, 12, 13]
    with pytest.raises(ValueError):
        ReplayBuffer(4, 3).load_arrays(big.to_arrays())  # another width


def test_learner_checkpoint_facts_say_what_the_buffer_holds() -> None:
    create = Create("b", 1, Hyperparameters(batch_size=2, buffer_size=8).to_wire(), 4, 0)
    learner = learner_for(create)
    f = np.ones(4, np.float32)
    for _ in range(3):
        learner.add(Transition(f, 0, 1, 0.0, f, False))
    assert learner.checkpoint(with_buffer=True)[3]["buffer_fill"] == 3
    assert learner.checkpoint(with_buffer=False)[3]["buffer_fill"] == 0
    assert isinstance(learner.weights(), Snapshot)
