"""server/storage/checkpoints.py, and the learner and buffer as a checkpoint holds them."""

import errno
import json
import os
import shutil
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
from server.brains.brain import Brain
from server.common.messages import Create, Transition
from server.common.weights import Snapshot, from_arrays, to_arrays
from server.learning.dqn.learner import Learner
from server.learning.dqn.replay import ReplayBuffer
from server.storage import checkpoints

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
    with pytest.raises(checkpoints.CheckpointError, match="CRC-32") as caught:
        checkpoints.read_tensors(path, meta, checkpoints.LEARNER)
    assert caught.value.damaged and not caught.value.retry  # proof: move it aside


def test_a_flipped_byte_in_the_buffer_is_found_by_the_zip_crc(tmp_path) -> None:
    path = some_checkpoint(tmp_path / "npc", rows=10000)
    data = bytearray((path / checkpoints.BUFFER).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (path / checkpoints.BUFFER).write_bytes(bytes(data))
    with pytest.raises(checkpoints.CheckpointError, match="does not read"):
        checkpoints.read_buffer(path, checkpoints.read_meta(path))


def failing_reads(monkeypatch, name: str, error: BaseException) -> None:
    """Every read of a file called ``name`` fails with ``error``, as the machine would."""
    read_bytes, real_open = Path.read_bytes, open

    def refused_read_bytes(self: Path) -> bytes:
        if self.name == name:
            raise error
        return read_bytes(self)

    def refused_open(file, *args, **kwargs):
        if Path(file).name == name:
            raise error
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(Path, "read_bytes", refused_read_bytes)
    monkeypatch.setattr(checkpoints, "open", refused_open, raising=False)


def read_whole(path: Path) -> None:
    meta = checkpoints.read_meta(path)
    for name in (checkpoints.ANSWER, checkpoints.LEARNER):
        checkpoints.read_tensors(path, meta, name)
    checkpoints.read_buffer(path, meta)


@pytest.mark.parametrize(
    "number, advice",
    [
        (errno.EMFILE, "ulimit -n"),
        (errno.ENFILE, "fs.file-max"),
        (errno.EACCES, "read access"),
        (errno.EIO, "dmesg"),
        (errno.ESTALE, "call again"),
        (errno.ENOMEM, "free memory"),
        (errno.EAGAIN, "call again"),
    ],
)
@pytest.mark.parametrize("name", ["meta.json", "answer.safetensors", "buffer.npz"])
def test_a_read_the_machine_cannot_serve_now_keeps_the_checkpoint(
    tmp_path, monkeypatch, name, number, advice
) -> None:
    path = some_checkpoint(tmp_path / "npc")
    with monkeypatch.context() as patched:
        failing_reads(patched, name, OSError(number, os.strerror(number)))
        with pytest.raises(checkpoints.CheckpointError) as caught:
            read_whole(path)
    error = caught.value
    assert not error.damaged  # nothing proves it broken: it is not moved aside
    assert isinstance(error, checkpoints.CheckpointUnavailable) and error.retry
    assert name in str(error) and "is kept" in str(error) and advice in str(error), error
    assert errno.errorcode[number] in str(error)
    read_whole(path)  # the machine serves it again: it was whole all along


def test_no_memory_for_a_read_keeps_the_checkpoint(tmp_path, monkeypatch) -> None:
    path = some_checkpoint(tmp_path / "npc")
    with monkeypatch.context() as patched:
        failing_reads(patched, checkpoints.LEARNER, MemoryError())
        with pytest.raises(checkpoints.CheckpointError, match="not enough memory") as caught:
            read_whole(path)
    assert not caught.value.damaged and caught.value.retry
    read_whole(path)


def test_a_listed_file_missing_is_damage_and_a_checkpoint_removed_meanwhile_is_not(
    tmp_path,
) -> None:
    path = some_checkpoint(tmp_path / "npc")
    (path / checkpoints.ANSWER).unlink()  # its folder is there: the file was written, and lost
    with pytest.raises(checkpoints.CheckpointError, match="missing") as caught:
        checkpoints.read_meta(path)
    assert caught.value.damaged
    gone = some_checkpoint(tmp_path / "npc")
    meta = checkpoints.read_meta(gone)
    some_checkpoint(tmp_path / "npc")  # rotates ``gone`` away, as another writer's would
    with pytest.raises(checkpoints.CheckpointError, match="newest") as caught:
        checkpoints.read_tensors(gone, meta, checkpoints.ANSWER)
    assert not caught.value.damaged and caught.value.retry  # read the newest one instead
    assert isinstance(caught.value, checkpoints.CheckpointGone)


def built(folder: Path, builds: int, step: int) -> Path:
    meta = {"agent": "npc", "builds": builds, "step": step}
    path, _ = checkpoints.write(folder, meta, {"w": np.full(2, step)}, {"b": np.ones(1)}, None)
    return path


def test_a_rebuilt_brain_s_checkpoints_keep_the_previous_build_s_last(tmp_path) -> None:
    folder = tmp_path / "npc"
    built(folder, 1, 10)
    trained = built(folder, 1, 20)  # the last checkpoint of the trained network
    built(folder, 2, 21)  # a stray call rebuilt the brain
    newer = built(folder, 2, 22)  # the next autosave
    assert sorted(p.name for p in folder.iterdir()) == [trained.name, newer.name]
    assert checkpoints.newest(folder) == newer
    assert checkpoints.previous_build(folder, 2) == trained
    assert checkpoints.previous_build(folder, 1) == newer
    assert checkpoints.previous_build(folder, 3) == newer  # any other build than the one given
    again = built(folder, 3, 23)  # rebuilt once more: build 2 is now the previous one
    assert sorted(p.name for p in folder.iterdir()) == [newer.name, again.name]
    assert checkpoints.previous_build(folder, 3) == newer


def test_rotation_keeps_a_checkpoint_it_cannot_read(tmp_path) -> None:
    folder = tmp_path / "npc"
    unread = built(folder, 1, 10)
    (unread / checkpoints.META).write_text("{")  # its builds cannot be known
    kept = built(folder, 1, 11)
    assert checkpoints.newest(folder) == kept and unread.is_dir()
    assert checkpoints.previous_build(folder, 1) is None  # passed over: it does not read
    assert sorted(p.name for p in folder.iterdir()) == [unread.name, kept.name]


@pytest.fixture
def operations(monkeypatch) -> list[tuple[str, str]]:
    """What the checkpoints module does to folders, in order: ("mkdir" | "rename" |
    "rmtree" | "fsync", path). A path is a fsynced descriptor's, as /proc names it."""
    if not Path("/proc/self/fd").is_dir():
        pytest.skip("names a descriptor's path through /proc")
    done: list[tuple[str, str]] = []
    mkdir, rename, rmtree, fsync = os.mkdir, os.rename, shutil.rmtree, os.fsync

    def recorded(kind, real, path_of=lambda *args: args[0]):
        def operation(*args, **kwargs):
            result = real(*args, **kwargs)
            done.append((kind, str(path_of(*args))))
            return result

        return operation

    monkeypatch.setattr(os, "mkdir", recorded("mkdir", mkdir))
    monkeypatch.setattr(os, "rename", recorded("rename", rename))
    monkeypatch.setattr(shutil, "rmtree", recorded("rmtree", rmtree))
    monkeypatch.setattr(
        os, "fsync", recorded("fsync", fsync, lambda fd: os.readlink(f"/proc/self/fd/{fd}"))
    )
    return done


def not_durable(done: list[tuple[str, str]]) -> list[tuple[str, str]]:
    """Each folder made, renamed or removed whose parent was not fsynced after it."""
    return [
        (kind, path)
        for at, (kind, path) in enumerate(done)
        if kind != "fsync" and ("fsync", str(Path(path).parent)) not in done[at + 1 :]
    ]


def test_every_folder_made_renamed_or_removed_is_durable_in_its_parent(
    tmp_path, operations
) -> None:
    state = tmp_path  # a state folder that holds no brain yet
    folder = checkpoints.folder_for(state, "npc")
    first = some_checkpoint(folder)  # makes brains/ and brains/<key>/
    made = [path for kind, path in operations if kind == "mkdir"]
    assert made[:2] == [str(state / "brains"), str(folder)]
    second = some_checkpoint(folder)  # and removes the first
    assert not first.exists()
    aside = checkpoints.move_aside(second)
    checkpoints.remove(folder)
    assert not aside.exists() and not folder.exists()
    kinds = {kind for kind, _ in operations}
    assert kinds == {"mkdir", "rename", "rmtree", "fsync"}
    assert not_durable(operations) == []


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
# file, for a file), says "inside STAGE" on stdout and waits on stdin: killed there, or told
# "go" to write on (after a rename or a removal, which it does whole). So the SIGKILL lands
# where the test says, not wherever a timer happened to fall.
WRITER = textwrap.dedent(
    """
    import io, os, shutil, sys
    import numpy as np
    from pathlib import Path
    from server.storage import checkpoints
    folder, stage = Path(sys.argv[1]), sys.argv[2]
    stopped = []

    def inside():
        if stopped:
            return  # once: a write that goes on renames and removes more
        stopped.append(stage)
        print("inside", stage, flush=True)
        if sys.stdin.readline() != "go\\n":  # the parent kills this process here, or says go
            raise SystemExit("the parent neither killed the writer nor let it go on")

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
        raise SystemExit("a torn file cannot go on")

    def stopped_rename(source, target):
        if stage == "rename" and ".tmp" in Path(source).name:
            inside()  # every file written and synced, not yet in place
        return rename(source, target)

    def stopped_rmtree(path, *args, **kwargs):
        if stage == "cleanup" and ".trash-" in Path(path).name:
            inside()  # the new checkpoint is in place, the old one out of sight, not removed
        return rmtree(path, *args, **kwargs)

    checkpoints._write_synced = torn_write
    checkpoints.os.rename = stopped_rename
    checkpoints.shutil.rmtree = stopped_rmtree
    buffer = {"obs": np.ones((1000, 256), np.float32)}
    answer = {"weights.0.matrix": np.full((2, 3), 2, np.float32)}
    path, _ = checkpoints.write(
        folder, {"agent": "npc", "step": 7}, answer, {"b": np.ones(3)}, buffer
    )
    print("written", path.name, flush=True)
    """
)


def stopped_writer(folder: Path, stage: str) -> subprocess.Popen:
    """A WRITER of ``folder``, once it says it is inside ``stage``."""
    writer = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(folder), stage],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    said = writer.stdout.readline()  # blocks until the hook is reached (or the end)
    if said != f"inside {stage}\n":
        writer.kill()
        writer.communicate()
        raise AssertionError(f"the writer did not stop inside {stage}: {said!r}")
    return writer


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp" in p.name or ".trash" in p.name)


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
    writer = stopped_writer(folder, stage)
    try:
        writer.send_signal(signal.SIGKILL)
        assert writer.wait(timeout=60) == -signal.SIGKILL
        rest = writer.stdout.read()
    finally:
        writer.stdin.close()
        writer.stdout.close()
    assert "written" not in rest, rest  # the write had begun and had not finished
    number = 2 if previous else 1
    (left_behind,) = leftovers(folder)  # its temporary, or the old checkpoint on its way out
    assert left_behind.startswith(
        f"ckpt-{number:06d}.tmp-" if stage != "cleanup" else "ckpt-000001.trash-"
    )
    newest = checkpoints.newest(folder)
    if left == "none":
        assert newest is None
    else:
        assert newest is not None and newest.name == f"ckpt-{1 if left == 'previous' else 2:06d}"
        meta = checkpoints.read_meta(newest)  # whole: it reads, every size as written
        step, weight, rows = (3, 1, 10) if left == "previous" else (7, 2, 1000)
        assert meta["step"] == step
        answer = checkpoints.read_tensors(newest, meta, checkpoints.ANSWER)
        assert (answer["weights.0.matrix"] == weight).all()
        assert checkpoints.read_buffer(newest, meta)["obs"].shape[0] == rows
    # The next write finds the killed writer gone (its PID names no process) and clears what
    # it left.
    some_checkpoint(folder)
    assert leftovers(folder) == []


def test_two_writers_of_one_brain_leave_each_other_s_temporaries_alone(tmp_path) -> None:
    folder = tmp_path / "npc"
    some_checkpoint(folder)
    other = stopped_writer(folder, "rename")  # its ckpt-000002 written, not yet in place
    try:
        (theirs,) = leftovers(folder)
        mine = some_checkpoint(folder)  # the same number: ckpt-000002
        assert mine.name == "ckpt-000002" and (folder / theirs).is_dir()
        assert checkpoints.read_meta(folder / theirs)["step"] == 7  # still whole
        said, _ = other.communicate("go\n", timeout=60)  # the other writer goes on
    finally:
        if other.poll() is None:
            other.kill()
            other.communicate()
    assert other.returncode == 0 and said == "written ckpt-000003\n", said
    newest = checkpoints.newest(folder)  # the later write is the newest, whole
    meta = checkpoints.read_meta(newest)
    assert newest.name == "ckpt-000003" and meta["step"] == 7
    assert checkpoints.read_buffer(newest, meta)["obs"].shape == (1000, 256)
    assert leftovers(folder) == [] and not mine.exists()  # rotated as any older one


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
