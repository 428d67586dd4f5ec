"""Crash cycles: the engine, its training process, or both killed with SIGKILL at a random
moment, restarted on the same state folder, and each brain compared with what was acked and
what was saved (issue 25's "How it is shown").

Each cycle starts an engine on one state folder (``--autosave-seconds S``), streams
transitions from one client per brain (``--vector-brains`` digit-string brains,
``--image-brains`` raw 8 x 8 gray frame brains) while a director sends SaveBrain, ResetBrain,
LoadBrain and DeleteBrain at random, records every acked ``Step`` with the wall time of its
ack, and then kills, by cycle kind:

  - target: ``engine`` (its own process; a training process in the middle of a write may
    finish it as an orphan), ``trainer`` (its training process: the engine stays up and
    starts another), or ``both``;
  - moment: ``start`` (0.3 to 6 s after "listening on": the training process is usually still
    importing torch), ``random`` (2 to 14 s after it), or ``write`` (once the training process
    is up: a SaveBrain is sent and the kill lands when that brain's ``ckpt-*.tmp`` folder
    appears, inside the checkpoint write, or 3 s after the SaveBrain if none appears).

After an engine kill the engine is started again on the folder; after a trainer kill the
engine's own replacement is waited for. Per brain, then:

  - lost beyond the promise: with ``--autosave-seconds S`` a kill may lose the transitions
    acked in the last S seconds plus the one write in progress (W: the longest write a
    SaveBrain reported this cycle, 1 s at least). The resumed Step must be at least the Step
    acked S + W before the kill; a brain whose Reset, Load or Delete was sent after that is
    not judged. For a trainer kill nothing acked may be lost: Step - TransitionsDropped must
    equal BufferFill (every brain's BufferSize holds all its transitions, NSteps 1);
  - lost though saved: a SaveBrain answered before the kill that the resumed Step is below;
  - moved aside: new ``*.aside-*`` folders, and the engine's "moved ... aside" lines;
  - wedged: a GetStatus or SaveBrain not answered within 30 s, or a brain whose Problem stays
    set 30 s after its training process is up; zeros: a resumed brain whose Predict answers
    all-zero QValues (a resumed brain answers from its checkpoint's weights; one made again
    from its journal alone, having had no checkpoint, from fresh weights its learner builds:
    it is asked once its training process is up);
  - from journal alone: brains that had no checkpoint yet and came back from their journal
    (``server/storage/wal.py``, written at each autosave tick, training process or not);
  - mismatch: a resumed brain whose Step - TransitionsDropped is not its BufferFill (the
    counters are not those of the buffer it resumed);
  - resume: seconds from the restart (or the trainer kill) to the first answered GetStatus of
    a resumed brain (``train``: until every brain trains again).

Then one cycle each of: a full disk (the folder on a small tmpfs filled up while the engine
runs, where ``mount`` works, else RLIMIT_FSIZE), the folder made read-only while the engine
runs (its brains/ remounted read-only, a bind mount, else chmod for a non-root user),
RLIMIT_NOFILE low (the engine's descriptors used up by connections while on-disk brains are
asked for), and two engines started on one folder.

    python benchmarks/crash.py --cycles 50 --seed 1
    python benchmarks/crash.py --quick            # a smoke test: 2 short cycles, two engines

``--engine-root DIR`` runs another checkout's engine (today's code, say). Exit code 0 when
every cycle's engine came back and answered, whatever the losses (those are the figures).
"""

import argparse
import asyncio
import contextlib
import os
import random
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import socketio  # noqa: E402

from clients.embedded import EmbeddedEngine  # noqa: E402
from server.storage.checkpoints import folder_for  # noqa: E402  (the layout; no torch)

TARGETS = ("engine", "trainer", "both")
MOMENTS = ("start", "random", "write")
KINDS = [f"{target}/{moment}" for target in TARGETS for moment in MOMENTS]
QUICK_KINDS = ["engine/start", "both/start"]
CALL_TIMEOUT_S = 10.0
WEDGED_S = 30.0  # a SaveBrain or GetStatus not answered in this long is wedged
TRAINER_UP_S = 120.0  # the engine's own READY_TIMEOUT_S: torch on a busy machine
MIN_WRITE_S = 1.0
FRAME = (8, 8, 1)
ASIDE = re.compile(r"moved .*aside|moved aside")
LOST = re.compile(r"training process \d+ \(pid \d+\) lost: it was killed by SIGKILL")
WROTE = re.compile(r"bytes in ([\d.]+) s\)")


# -- the engine ---------------------------------------------------------------------------


def program(root: Path, nofile: int | None = None, fsize: int | None = None) -> tuple:
    """``python -c`` running ``root``'s engine, under resource limits its training process
    inherits. RLIMIT_FSIZE with SIGXFSZ ignored makes a write past it fail (EFBIG), as a
    full disk does, instead of killing the writer."""
    lines = ["import resource, runpy, signal, sys", f"sys.path.insert(0, {str(root)!r})"]
    if nofile is not None:
        lines.append(f"resource.setrlimit(resource.RLIMIT_NOFILE, ({nofile}, {nofile}))")
    if fsize is not None:
        lines.append("signal.signal(signal.SIGXFSZ, signal.SIG_IGN)")
        lines.append(f"resource.setrlimit(resource.RLIMIT_FSIZE, ({fsize}, {fsize}))")
    lines.append("runpy.run_module('server', run_name='__main__')")
    return (sys.executable, "-c", "; ".join(lines))


def engine(args, state: Path, **limits) -> EmbeddedEngine:
    flags = ["--state-dir", str(state), "--autosave-seconds", f"{args.autosave_seconds:g}"]
    return EmbeddedEngine(flags, program=program(args.engine_root, **limits), timeout=90)


def kill(pid: int | None) -> None:
    if pid:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


def alive(pid: int | None) -> bool:
    if not pid:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (killed, not yet reaped by its parent) is not running.
    with contextlib.suppress(OSError):
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[-1][0] != "Z"
    return True


def end(running: EmbeddedEngine, trainer_pids: list[int], clean: bool) -> int | None:
    """Stop an engine (SIGTERM, its exit code) or kill it and its training processes."""
    if clean:
        return running.stop()
    kill(running.process.pid)
    for pid in trainer_pids:
        kill(pid)
    running.stop()
    return None


# -- clients ------------------------------------------------------------------------------


@dataclass
class Op:
    kind: str
    sent: float
    answered: float | None = None
    ok: bool = False
    text: str = ""
    step: int = 0  # Step acked before it was sent (a SaveBrain's floor)


@dataclass
class Brain:
    name: str
    image: bool
    acks: list[tuple[float, int]] = field(default_factory=list)  # (monotonic, Step)
    ops: list[Op] = field(default_factory=list)
    refused: int = 0

    @property
    def step(self) -> int:
        return self.acks[-1][1] if self.acks else 0

    def payload(self, i: int, rng: random.Random) -> dict:
        if self.image:
            frame = np.full(FRAME, 20 + 10 * (i % 8), np.uint8)
            frame[i % 8, :, 0] = 230
            return {
                "Agent": self.name,
                "ObsFormat": "raw",
                "ObsShape": list(FRAME),
                "Observations": frame.tobytes(),
                "LastAction": i % 2 + 1,
                "ActionSelected": (i + 1) % 2 + 1,
                "Reward": float(rng.random() < 0.3),
                "MaxActions": 2,
                "BatchSize": 8,
                "BufferSize": 4000,
                "Epochs": 1,
            }
        digits = f"{i % 2}{(i // 2) % 2}{(i // 4) % 2}1"
        before = f"{(i - 1) % 2}{((i - 1) // 2) % 2}{((i - 1) // 4) % 2}1"
        return {
            "Agent": self.name,
            "LastAction": i % 4,
            "ActionSelected": i % 4 + 1,
            "Reward": float(rng.random() < 0.3),
            "Observations": digits,
            "PreviousObservations": before,
            "MaxActions": 4,
            "BatchSize": 16,
            "BufferSize": 8000,
            "Epochs": 2,
        }

    def predict(self) -> dict:
        if self.image:
            frame = np.full(FRAME, 20, np.uint8)
            return {
                "Agent": self.name,
                "ObsFormat": "raw",
                "ObsShape": list(FRAME),
                "Observations": frame.tobytes(),
                "LastAction": 0,
            }
        return {"Agent": self.name, "Observations": "1011", "LastAction": 1}


async def connect(url: str) -> socketio.AsyncClient:
    client = socketio.AsyncClient(reconnection=False)
    await client.connect(url, transports=["websocket"], auth={"Answers": "ack"}, wait_timeout=10)
    return client


async def call(client, event: str, payload: dict, timeout: float = CALL_TIMEOUT_S):
    """The ack, or None if none came (the engine went away, or it is wedged)."""
    try:
        return await client.call(event, payload, timeout=timeout)
    except (socketio.exceptions.TimeoutError, socketio.exceptions.BadNamespaceError):
        return None
    except Exception:  # the connection closed under the call
        return None


async def stream(url: str, brain: Brain, rate: float, rng: random.Random, stop) -> None:
    """One game: a paced CallLearningEngine after another, each ack's Step recorded."""
    try:
        client = await connect(url)
    except Exception:
        return
    i = 0
    try:
        while not stop.is_set():
            ack = await call(client, "CallLearningEngine", brain.payload(i, rng))
            if ack is None:
                return
            if "Errors" in ack:
                brain.refused += 1
            else:
                brain.acks.append((time.monotonic(), int(ack["Step"])))
            i += 1
            await asyncio.sleep(rng.uniform(0.5, 1.5) / rate)
    finally:
        with contextlib.suppress(Exception):
            await client.disconnect()


async def op(client, brain: Brain, kind: str, timeout: float = CALL_TIMEOUT_S) -> Op:
    done = Op(kind, time.monotonic(), step=brain.step)
    brain.ops.append(done)
    ack = await call(client, kind, {"Agent": brain.name}, timeout)
    if ack is not None:
        done.answered, done.ok = time.monotonic(), "Errors" not in ack
        done.text = str(ack.get("Message", ""))
    return done


async def director(url: str, brains: list[Brain], rng: random.Random, stop) -> None:
    """Save, Reset, Load and Delete at random, one every 1 to 3 s."""
    try:
        client = await connect(url)
    except Exception:
        return
    kinds = ["SaveBrain"] * 5 + ["LoadBrain"] * 2 + ["ResetBrain"] * 2 + ["DeleteBrain"]
    try:
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), rng.uniform(1.0, 3.0))
            if stop.is_set():
                return
            await op(client, rng.choice(brains), rng.choice(kinds))
    finally:
        with contextlib.suppress(Exception):
            await client.disconnect()


async def status(client, agent: str | None = None, timeout: float = CALL_TIMEOUT_S):
    return await call(client, "GetStatus", {"Agent": agent} if agent else {}, timeout)


async def trainers(client) -> list[dict]:
    answer = await status(client)
    return answer["Trainers"] if answer and "Trainers" in answer else []


async def trainers_up(client, timeout: float, restarts_over: int = -1) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = await trainers(client)
        if found and all(t["Running"] and t["Restarts"] > restarts_over for t in found):
            return True
        await asyncio.sleep(0.2)
    return False


# -- one cycle ----------------------------------------------------------------------------


@dataclass
class Row:
    """One cycle's figures."""

    kind: str
    cycle: int
    killed_at: float = 0.0  # s after "listening on"
    in_write: bool = False
    acked: int = 0
    lost: int = 0  # transitions lost beyond the promise
    lost_brains: int = 0
    saved_lost: int = 0  # transitions a SaveBrain had confirmed, lost
    absent: int = 0  # brains gone that acked transitions older than the window
    journal_only: int = 0  # brains resumed from their journal alone (no checkpoint yet)
    not_judged: int = 0
    aside: int = 0
    wedged: int = 0
    zeros: int = 0
    mismatch: int = 0
    resume_s: float | None = None
    train_s: float | None = None
    answered: bool = False
    errors: int = 0  # ERROR lines and tracebacks in the engine's output
    orphan: bool = False  # a killed engine's training process still alive at the restart
    notes: list[str] = field(default_factory=list)


def failures(running: EmbeddedEngine) -> int:
    """ERROR lines and tracebacks, but for the engine's report of the training process this
    benchmark killed."""
    return sum(1 for line in running.failures() if not LOST.search(line))


def first_failure(running: EmbeddedEngine, fault: "Fault") -> None:
    """The engine's first logged failure, with the last line of the traceback under it."""
    lines = running.output
    failed = [i for i, line in enumerate(lines) if line in running.failures()]
    failed = [i for i in failed if not LOST.search(lines[i])]
    if not failed:
        return
    said = lines[failed[0]].strip()
    after = range(failed[0], min(failed[0] + 2, len(lines)))
    trace = next((i for i in after if lines[i].startswith("Traceback")), None)
    if trace is not None:
        said = next((x for x in lines[trace + 1 :] if x.strip() and not x[0].isspace()), said)
    fault.notes.append(f"engine: {said.strip()[:200]}")


def asides(state: Path) -> set[str]:
    return {str(p) for p in (state / "brains").glob("*/*.aside-*")}


def window_floor(brain: Brain, kill_at: float, window: float) -> tuple[int | None, bool]:
    """(the Step the promise keeps, whether the brain is judged): the last Step acked
    ``window`` s before the kill, counted from its last Reset, Load or Delete."""
    floor_at = kill_at - window
    boundary = 0.0
    for done in brain.ops:
        if done.kind == "SaveBrain" or done.sent > kill_at:
            continue
        if done.sent >= floor_at or done.answered is None:
            return None, False
        if done.ok:  # a refused Reset, Load or Delete changed nothing
            boundary = max(boundary, done.answered)
    steps = [s for t, s in brain.acks if boundary <= t <= floor_at]
    return (max(steps) if steps else 0), True


def saved_floor(brain: Brain, kill_at: float) -> int:
    """The Step of the newest SaveBrain answered before the kill with no Reset, Load or
    Delete sent after it: a checkpoint holding at least that much was confirmed."""
    floor, since = 0, 0.0
    for done in sorted(brain.ops, key=lambda o: o.sent):
        if done.kind != "SaveBrain" and done.ok:
            floor, since = 0, done.sent
        elif (
            done.ok
            and done.answered is not None
            and done.answered <= kill_at
            and "is not in memory" not in done.text
            and done.sent >= since
        ):
            floor = max(floor, done.step)
    return floor


def write_seconds(brains: list[Brain]) -> float:
    seconds = [float(m.group(1)) for b in brains for o in b.ops if (m := WROTE.search(o.text))]
    return max([MIN_WRITE_S, *seconds])


async def cycle(args, index: int, kind: str, state: Path) -> Row:
    rng = random.Random(f"{args.seed}:{index}")
    target, moment = kind.split("/")
    row = Row(kind, index)
    brains = [Brain(f"c{index:03d}-v{i}", False) for i in range(args.vector_brains)] + [
        Brain(f"c{index:03d}-i{i}", True) for i in range(args.image_brains)
    ]
    before_aside = asides(state)
    first = engine(args, state)
    await asyncio.to_thread(first.start)
    listening = time.monotonic()
    stop = asyncio.Event()
    control = await connect(first.url)
    trainer_pids = [t["Pid"] for t in await trainers(control)]
    games = [
        asyncio.create_task(stream(first.url, b, args.rate, random.Random(rng.random()), stop))
        for b in brains
    ]
    directing = director(first.url, brains, random.Random(rng.random()), stop)
    games.append(asyncio.create_task(directing))
    if moment == "start":
        await asyncio.sleep(max(0.0, listening + rng.uniform(0.3, 6.0) - time.monotonic()))
    elif moment == "random":
        await asyncio.sleep(max(0.0, listening + rng.uniform(2.0, 14.0) - time.monotonic()))
    else:
        up = await trainers_up(control, TRAINER_UP_S)
        await asyncio.sleep(rng.uniform(1.0, 3.0))
        if not up:
            row.notes.append("training process not up: the write kill came without one")
        victim = rng.choice(brains)
        folder = folder_for(state, victim.name)
        saving = asyncio.create_task(op(control, victim, "SaveBrain", WEDGED_S))
        row.in_write = await tmp_appears(folder, 3.0)
        games.append(saving)
    trainer_pids = [t["Pid"] for t in await trainers(control)] or trainer_pids
    restarts = [t["Restarts"] for t in await trainers(control)]
    kill_at = time.monotonic()
    row.killed_at = kill_at - listening
    if target in ("engine", "both"):
        kill(first.process.pid)
    if target in ("trainer", "both"):
        for pid in trainer_pids:
            kill(pid)
    stop.set()
    # A call the kill cut is never answered: its game is not waited for.
    _, cut = await asyncio.wait(games, timeout=2.0)
    for task in cut:
        task.cancel()
    await asyncio.gather(*games, return_exceptions=True)
    row.acked = sum(len(b.acks) for b in brains)
    window = args.autosave_seconds + write_seconds(brains)
    if target == "trainer":
        await after_trainer_kill(args, row, brains, first, control, restarts, kill_at)
        with contextlib.suppress(Exception):
            await control.disconnect()
        row.errors += failures(first)
        row.aside += sum(1 for line in first.output if ASIDE.search(line))
        await asyncio.to_thread(end, first, trainer_pids, not args.quick)
    else:
        with contextlib.suppress(Exception):
            await control.disconnect()
        row.orphan = any(alive(pid) for pid in trainer_pids)
        await asyncio.to_thread(first.stop)  # reaps it and closes its output
        row.errors += failures(first)
        await after_engine_kill(args, row, brains, state, kill_at, window)
    row.aside = max(row.aside, len(asides(state) - before_aside))
    return row


async def tmp_appears(folder: Path, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with contextlib.suppress(FileNotFoundError):
            if any(p.name.endswith(".tmp") for p in folder.iterdir()):
                return True
        await asyncio.sleep(0.002)
    return False


async def after_engine_kill(args, row: Row, brains, state: Path, kill_at: float, window):
    again = engine(args, state)
    restarted = time.monotonic()
    try:
        await asyncio.to_thread(again.start)
    except RuntimeError as error:
        row.notes.append(f"restart failed: {str(error)[-200:]}")
        return
    client = await connect(again.url)
    pids = [t["Pid"] for t in await trainers(client)]
    found = {}
    for brain in brains:
        answer = await status(client, brain.name, WEDGED_S)
        if answer is None:
            row.wedged += 1
            continue
        if row.resume_s is None:
            row.resume_s = time.monotonic() - restarted
        found[brain.name] = answer["Brains"][0] if "Brains" in answer else None
    row.answered = row.resume_s is not None
    for brain in brains:
        floor, judged = window_floor(brain, kill_at, window)
        if brain.name not in found:
            continue
        resumed = found[brain.name]
        step = resumed["Step"] if resumed else 0
        if not judged:
            row.not_judged += 1
        elif floor and step < floor:
            row.lost += floor - step
            row.lost_brains += 1
            row.absent += resumed is None
        saved = saved_floor(brain, kill_at)
        if saved and step < saved:
            row.saved_lost += saved - step
        if resumed is None:
            continue
        if resumed["Step"] - resumed["TransitionsDropped"] != resumed["BufferFill"]:
            row.mismatch += 1
        if resumed["SavedAt"] is None:
            # Made again from its journal alone: fresh weights from its seed, which its
            # learner builds, so it answers zeros until then, as a new brain does (the
            # check once the training process is up, train_checks, holds for it too).
            row.journal_only += 1
            continue
        answer = await call(client, "Predict", brain.predict(), WEDGED_S)
        if answer is not None and "QValues" in answer and not any(answer["QValues"]):
            row.zeros += 1
    if not args.quick:
        await train_checks(row, brains, client, found, restarted)
    row.aside += sum(1 for line in again.output if ASIDE.search(line))
    with contextlib.suppress(Exception):
        await client.disconnect()
    code = await asyncio.to_thread(end, again, pids, not args.quick)
    if code not in (0, None):
        row.notes.append(f"the restarted engine's stop exited {code}")
    row.errors += failures(again)


async def train_checks(row: Row, brains, client, found: dict, since: float) -> None:
    """Once the training process is up: each resumed brain saves, and trains again."""
    if not await trainers_up(client, TRAINER_UP_S):
        row.notes.append("training process not up after the restart")
        return
    present = [b for b in brains if found.get(b.name)]
    for brain in present:
        saved = await op(client, brain, "SaveBrain", WEDGED_S)
        if saved.answered is None:
            row.wedged += 1
            row.notes.append(f"{brain.name}: SaveBrain not answered in {WEDGED_S:.0f} s")
        elif not saved.ok:
            row.notes.append(f"{brain.name}: SaveBrain refused: {saved.text[:120]}")
    stuck = await problems_clear(client, present, WEDGED_S)
    row.wedged += len(stuck)
    row.notes += [f"{name}: Problem stays: {problem}" for name, problem in stuck.items()]
    row.train_s = time.monotonic() - since
    for brain in present:
        answer = await call(client, "Predict", brain.predict(), WEDGED_S)
        if answer is not None and "QValues" in answer and not any(answer["QValues"]):
            row.zeros += 1
            row.notes.append(f"{brain.name}: all-zero QValues once its learner is up")


async def problems_clear(client, brains, timeout: float) -> dict[str, str]:
    """Wait until no brain has a Problem; the ones that still do, with it."""
    deadline = time.monotonic() + timeout
    stuck: dict[str, str] = {}
    while True:
        stuck = {}
        for brain in brains:
            answer = await status(client, brain.name)
            entry = answer["Brains"][0] if answer and answer.get("Brains") else None
            if entry is not None and entry["Problem"]:
                stuck[brain.name] = entry["Problem"]
        if not stuck or time.monotonic() > deadline:
            return stuck
        await asyncio.sleep(0.25)


async def after_trainer_kill(args, row: Row, brains, running, control, restarts, kill_at):
    """The engine stays up: its replacement training process restores every brain, and
    nothing acked may be lost (Step - TransitionsDropped is BufferFill again)."""
    row.answered = await status(control) is not None
    if not await trainers_up(control, TRAINER_UP_S, max(restarts, default=0)):
        row.notes.append("no replacement training process within the wait")
        return
    stuck = await problems_clear(control, brains, WEDGED_S)
    row.wedged += len(stuck)
    row.notes += [f"{name}: Problem stays: {problem}" for name, problem in stuck.items()]
    row.resume_s = row.train_s = time.monotonic() - kill_at
    for brain in brains:
        answer = await status(control, brain.name)
        entry = answer["Brains"][0] if answer and answer.get("Brains") else None
        if entry is None:
            if brain.step:
                row.absent += 1
                row.lost += brain.step
                row.lost_brains += 1
            continue
        held = entry["Step"] - entry["TransitionsDropped"]
        if held > entry["BufferFill"]:
            row.lost += held - entry["BufferFill"]
            row.lost_brains += 1
        predicted = await call(control, "Predict", brain.predict())
        if predicted is not None and "QValues" in predicted and not any(predicted["QValues"]):
            row.zeros += 1
        if not args.quick:
            saved = await op(control, brain, "SaveBrain", WEDGED_S)
            if saved.answered is None:
                row.wedged += 1
                row.notes.append(f"{brain.name}: SaveBrain not answered in {WEDGED_S:.0f} s")


# -- one cycle each of the resource faults -------------------------------------------------


@dataclass
class Fault:
    name: str
    how: str = ""
    saves_answered: int = 0
    saves_refused: int = 0
    saves_hung: int = 0
    aside: int = 0
    lost_saved: int = 0  # transitions of confirmed checkpoints missing after the fault
    errors: int = 0
    answered: bool = False
    notes: list[str] = field(default_factory=list)


async def feed(url: str, brains: list[Brain], calls: int, rng: random.Random) -> None:
    client = await connect(url)
    try:
        for i in range(calls):
            for brain in brains:
                ack = await call(client, "CallLearningEngine", brain.payload(i, rng))
                if ack is not None and "Errors" not in ack:
                    brain.acks.append((time.monotonic(), int(ack["Step"])))
    finally:
        await client.disconnect()


async def save_all(url: str, brains: list[Brain], fault: Fault | None = None) -> list[Op]:
    client = await connect(url)
    try:
        done = [await op(client, b, "SaveBrain", WEDGED_S) for b in brains]
    finally:
        await client.disconnect()
    if fault is not None:
        for saved in done:
            fault.saves_answered += saved.answered is not None
            fault.saves_refused += saved.answered is not None and not saved.ok
            fault.saves_hung += saved.answered is None
    return done


async def up(url: str) -> None:
    client = await connect(url)
    try:
        if not await trainers_up(client, TRAINER_UP_S):
            raise RuntimeError("the training process did not come up")
    finally:
        await client.disconnect()


async def saved_phase(args, state: Path, brains: list[Brain], rng, **limits) -> dict:
    """An engine that trains the brains and saves them; stopped cleanly. Their saved Steps."""
    first = engine(args, state, **limits)
    await asyncio.to_thread(first.start)
    try:
        await up(first.url)
        await feed(first.url, brains, 40, rng)
        await save_all(first.url, brains)
    finally:
        await asyncio.to_thread(first.stop)
    return {b.name: b.step for b in brains}


async def resumed_check(args, state: Path, brains, saved: dict, fault: Fault) -> None:
    """A normal engine on the folder: each brain must resume with its saved Step."""
    again = engine(args, state)
    await asyncio.to_thread(again.start)
    try:
        client = await connect(again.url)
        for brain in brains:
            answer = await status(client, brain.name, WEDGED_S)
            fault.answered |= answer is not None
            step = answer["Brains"][0]["Step"] if answer and answer.get("Brains") else 0
            if step < saved[brain.name]:
                fault.lost_saved += saved[brain.name] - step
        await client.disconnect()
    finally:
        fault.aside += sum(1 for line in again.output if ASIDE.search(line))
        await asyncio.to_thread(again.stop)
        fault.errors += failures(again)


def mounted(folder: Path, size: str) -> bool:
    """A tmpfs of ``size`` on ``folder``, if this machine lets us mount one."""
    folder.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
        capture_output=True,
    )
    return done.returncode == 0


def unmount(folder: Path) -> None:
    subprocess.run(["umount", "-l", str(folder)], capture_output=True)


async def brains_read_only(state: Path) -> None:
    """The state folder's brains/ made read-only under the running engine: a read-only bind
    mount of itself. Not the whole tmpfs: the engine holds its lock files beside brains/ open
    for writing for its whole life, and Linux refuses to remount a file system read-only under
    an open writer ("mount point is busy"). A checkpoint or journal write in progress is one
    too: tried again until the moment falls between writes."""
    brains = state / "brains"
    subprocess.run(["mount", "--bind", str(brains), str(brains)], check=True)
    for _ in range(200):
        done = subprocess.run(
            ["mount", "-o", "remount,bind,ro", str(brains)], capture_output=True, text=True
        )
        if done.returncode == 0:
            return
        await asyncio.sleep(0.05)
    raise RuntimeError(f"brains/ could not be made read-only: {done.stderr.strip()}")


async def full_disk(args, scratch: Path) -> Fault:
    fault = Fault("full disk")
    rng = random.Random(f"{args.seed}:full")
    state = scratch / "full"
    brains = [Brain("full-v0", False), Brain("full-i0", True)]
    tmpfs = mounted(state, "64m")
    try:
        saved = await saved_phase(args, state, brains, rng)
        if tmpfs:
            fault.how = "tmpfs of 64 MiB, filled to the last byte while the engine runs"
            running = engine(args, state)
        else:
            fault.how = "RLIMIT_FSIZE 16 KiB (no mount here): every checkpoint file past it fails"
            running = engine(args, state, fsize=16 << 10)
        await asyncio.to_thread(running.start)
        try:
            await up(running.url)
            if tmpfs:
                fill(state / "filler")
            await feed(running.url, brains, 40, rng)
            await save_all(running.url, brains, fault)
            # The stop saves what changed: on a full disk it must fail cleanly, keep the
            # previous checkpoints and end.
        finally:
            code = await asyncio.to_thread(running.stop)
            fault.errors += failures(running)
            fault.aside += sum(1 for line in running.output if ASIDE.search(line))
            if code != 0:
                fault.notes.append(f"the stop on a full disk exited {code}")
        with contextlib.suppress(FileNotFoundError):
            (state / "filler").unlink()
        await resumed_check(args, state, brains, saved, fault)
    finally:
        if tmpfs:
            unmount(state)
    return fault


def fill(path: Path) -> None:
    """Write until the file system is full (unbuffered: nothing is left to fail at close)."""
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    try:
        for size in (1 << 20, 4096, 1):
            with contextlib.suppress(OSError):
                while True:
                    os.write(descriptor, b"\0" * size)
    finally:
        os.close(descriptor)


async def read_only(args, scratch: Path) -> Fault:
    fault = Fault("state dir read-only")
    rng = random.Random(f"{args.seed}:ro")
    state = scratch / "ro"
    brains = [Brain("ro-v0", False), Brain("ro-i0", True), Brain("ro-gone", False)]
    tmpfs = os.geteuid() == 0 and mounted(state, "64m")
    if os.geteuid() == 0 and not tmpfs:
        fault.how = "not run: root ignores file modes and mount is not allowed here"
        return fault
    try:
        saved = await saved_phase(args, state, brains, rng)
        running = engine(args, state)
        await asyncio.to_thread(running.start)
        try:
            await up(running.url)
            await feed(running.url, brains, 20, rng)
            if tmpfs:
                fault.how = "brains/ remounted read-only (a bind mount) while the engine runs"
                await brains_read_only(state)
            else:
                fault.how = "chmod -R a-w while the engine runs"
                subprocess.run(["chmod", "-R", "a-w", str(state)], check=True)
            await feed(running.url, brains, 20, rng)
            await save_all(running.url, brains[:2], fault)
            client = await connect(running.url)
            deleted = await op(client, brains[2], "DeleteBrain", WEDGED_S)
            kept = "could not be deleted" in deleted.text  # refused: the brain must stay
            await client.disconnect()
            fault.notes.append(f"DeleteBrain on a read-only folder: {deleted.text[:100]!r}")
        finally:
            code = await asyncio.to_thread(running.stop)
            fault.errors += failures(running)
            fault.aside += sum(1 for line in running.output if ASIDE.search(line))
            if code != 0:
                fault.notes.append(f"the stop on a read-only folder exited {code}")
            if tmpfs:
                unmount(state / "brains")  # the read-only bind mount: writable beneath it
            else:
                subprocess.run(["chmod", "-R", "u+w", str(state)], check=True)
        gone = brains[2]
        await resumed_check(args, state, brains[:2], saved, fault)
        back = engine(args, state)
        await asyncio.to_thread(back.start)
        client = await connect(back.url)
        answer = await status(client, gone.name)
        back_again = answer is not None and bool(answer.get("Brains"))
        if back_again != kept:
            fault.notes.append(
                "the brain whose DeleteBrain was answered came back after restart"
                if back_again
                else "the brain whose DeleteBrain was refused was gone after restart"
            )
        await client.disconnect()
        await asyncio.to_thread(back.stop)
    finally:
        if tmpfs:
            unmount(state)
    return fault


async def few_files(args, scratch: Path) -> Fault:
    """RLIMIT_NOFILE low: the engine's descriptors used up by connections while brains that
    are only on disk are asked for (their resume opens their checkpoint's files)."""
    limit = 40
    fault = Fault("RLIMIT_NOFILE low", f"RLIMIT_NOFILE {limit}, descriptors used up by sockets")
    rng = random.Random(f"{args.seed}:nofile")
    state = scratch / "nofile"
    brains = [Brain(f"nofile-v{i}", False) for i in range(3)]
    saved = await saved_phase(args, state, brains, rng)
    running = engine(args, state, nofile=limit)
    await asyncio.to_thread(running.start)
    extra: list[socketio.AsyncClient] = []
    try:
        client = await connect(running.url)
        for _ in range(limit):
            try:
                extra.append(await asyncio.wait_for(connect(running.url), 3))
            except Exception:
                break
        fault.notes.append(f"{len(extra)} more connections before the engine ran out")
        for brain in brains:
            for kind in ("GetStatus", "LoadBrain"):
                payload = {"Agent": brain.name}
                ack = await call(client, kind, payload, WEDGED_S)
                fault.answered |= ack is not None
                if ack is not None and "Errors" in ack:
                    said = f"{kind} of an on-disk brain: {ack['Message'][:90]}"
                    fault.notes += [said] if said not in fault.notes else []
        await client.disconnect()
    finally:
        for other in extra:
            with contextlib.suppress(Exception):
                await other.disconnect()
        await asyncio.to_thread(running.stop)
        fault.errors += failures(running)
        first_failure(running, fault)
        fault.aside += sum(1 for line in running.output if ASIDE.search(line))
    await resumed_check(args, state, brains, saved, fault)
    return fault


async def two_engines(args, scratch: Path) -> Fault:
    fault = Fault("two engines, one dir")
    rng = random.Random(f"{args.seed}:two")
    state = scratch / "two"
    first = engine(args, state)
    await asyncio.to_thread(first.start)
    second = engine(args, state)
    try:
        await asyncio.to_thread(second.start)
    except RuntimeError as error:
        fault.how = "the second refused to start"
        fault.notes.append(str(error).strip().splitlines()[-1][:160])
        await asyncio.to_thread(first.stop)
        return fault
    fault.how = "both started and served"
    brains = {e.url: [Brain("two-v0", False), Brain("two-i0", True)] for e in (first, second)}
    pids = []
    try:
        for running in (first, second):
            client = await connect(running.url)
            pids.append([t["Pid"] for t in await trainers(client)])
            await client.disconnect()
        fault.answered = True
        if not args.quick:
            await asyncio.gather(up(first.url), up(second.url))
        # Different counts, so that the Step the folder resumes says whose checkpoint won.
        feeds = zip(brains.items(), (30, 45), strict=True)
        await asyncio.gather(*(feed(url, bs, calls, rng) for (url, bs), calls in feeds))
        if not args.quick:
            for url, bs in brains.items():
                await save_all(url, bs, fault)
            await asyncio.sleep(3 * args.autosave_seconds)  # autosaves of both, into one folder
    finally:
        for running, trainer_pids in zip((first, second), pids or [[], []], strict=True):
            code = await asyncio.to_thread(end, running, trainer_pids, not args.quick)
            fault.errors += failures(running)
            fault.aside += sum(1 for line in running.output if ASIDE.search(line))
            if code not in (0, None):
                fault.notes.append(f"a stop exited {code}")
            first_failure(running, fault)
    fault.aside = max(fault.aside, len(asides(state)))
    if not args.quick:  # which engine's brains the folder holds now
        again = engine(args, state)
        await asyncio.to_thread(again.start)
        client = await connect(again.url)
        for name in ("two-v0", "two-i0"):
            answer = await status(client, name, WEDGED_S)
            step = answer["Brains"][0]["Step"] if answer and answer.get("Brains") else None
            acked = [next(b.step for b in bs if b.name == name) for bs in brains.values()]
            fault.notes.append(f"{name} resumes at Step {step}; the engines acked {acked}")
        await client.disconnect()
        await asyncio.to_thread(again.stop)
    return fault


# -- the report ---------------------------------------------------------------------------


def table(rows: list[Row]) -> str:
    head = (
        "| kind | cycles | acked | lost beyond promise (brains) | lost though saved | absent "
        "| from journal alone | not judged | moved aside | wedged | zeros | Step/Fill mismatch "
        "| resume s med/max | trains again s med | kill in write | answered | engine errors |"
    )
    lines = [head, "|" + " --- |" * 17]
    for kind in dict.fromkeys(r.kind for r in rows):
        rs = [r for r in rows if r.kind == kind]
        resumes = [r.resume_s for r in rs if r.resume_s is not None]
        trains = [r.train_s for r in rs if r.train_s is not None]
        cells = [
            kind,
            len(rs),
            sum(r.acked for r in rs),
            f"{sum(r.lost for r in rs)} ({sum(r.lost_brains for r in rs)})",
            sum(r.saved_lost for r in rs),
            sum(r.absent for r in rs),
            sum(r.journal_only for r in rs),
            sum(r.not_judged for r in rs),
            sum(r.aside for r in rs),
            sum(r.wedged for r in rs),
            sum(r.zeros for r in rs),
            sum(r.mismatch for r in rs),
            f"{statistics.median(resumes):.2f}/{max(resumes):.2f}" if resumes else "-",
            f"{statistics.median(trains):.1f}" if trains else "-",
            f"{sum(r.in_write for r in rs)}/{len(rs)}",
            f"{sum(r.answered for r in rs)}/{len(rs)}",
            sum(r.errors for r in rs),
        ]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


def fault_table(faults: list[Fault]) -> str:
    lines = [
        "| fault | how | SaveBrain answered/refused/hung | moved aside | saved transitions "
        "lost | answered | engine errors |",
        "|" + " --- |" * 7,
    ]
    for f in faults:
        saves = f"{f.saves_answered}/{f.saves_refused}/{f.saves_hung}"
        cells = [f.name, f.how, saves, f.aside, f.lost_saved, f.answered, f.errors]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


async def main_async(args) -> int:
    kinds = QUICK_KINDS if args.quick else (args.kinds or KINDS)
    scratch = Path(tempfile.mkdtemp(prefix="neurostudio-crash-"))
    state = scratch / "state"
    rows: list[Row] = []
    faults: list[Fault] = []
    started = time.monotonic()
    print(
        f"seed {args.seed}, {args.cycles} cycles of {', '.join(kinds)}; autosave "
        f"{args.autosave_seconds:g} s; {args.vector_brains} vector + {args.image_brains} image "
        f"brains at {args.rate:g} calls/s each; engine {args.engine_root}; "
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores",
        flush=True,
    )
    try:
        for index in range(args.cycles):
            kind = kinds[index % len(kinds)]
            row = await cycle(args, index, kind, state)
            rows.append(row)
            print(
                f"cycle {index} (seed {args.seed}:{index}) {kind}: killed at {row.killed_at:.2f} s"
                f"{' inside a write' if row.in_write else ''}, acked {row.acked}, lost beyond "
                f"promise {row.lost} ({row.lost_brains} brains), lost though saved "
                f"{row.saved_lost}, aside {row.aside}, wedged {row.wedged}, zeros {row.zeros}, "
                f"mismatch {row.mismatch}, resume "
                f"{'-' if row.resume_s is None else f'{row.resume_s:.2f} s'}, answered "
                f"{row.answered}, errors {row.errors}{', orphan trainer' if row.orphan else ''}"
                + "".join(f"\n    {note}" for note in row.notes),
                flush=True,
            )
        if not args.no_faults:
            tests = [two_engines] if args.quick else [full_disk, read_only, few_files, two_engines]
            for test in tests:
                fault = await test(args, scratch)
                faults.append(fault)
                print(f"fault {fault.name}: {fault.how}; " + "; ".join(fault.notes), flush=True)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    print()
    print(table(rows))
    if faults:
        print()
        print(fault_table(faults))
    answered = sum(r.answered for r in rows)
    print(
        f"\nseed {args.seed}: {len(rows)} cycles in {time.monotonic() - started:.0f} s; "
        f"restarted and answered: {answered}/{len(rows)}; load average now "
        f"{os.getloadavg()[0]:.2f}"
    )
    return 0 if answered == len(rows) else 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cycles", type=int, default=None, help="kill cycles (default 50)")
    parser.add_argument("--seed", type=int, default=1, help="every random choice follows it")
    parser.add_argument("--quick", action="store_true", help="a smoke test: 2 short cycles")
    parser.add_argument("--autosave-seconds", type=float, default=2.0, help="the engine's S")
    parser.add_argument("--vector-brains", type=int, default=None, help="default 3 (quick 1)")
    parser.add_argument("--image-brains", type=int, default=None, help="default 1")
    parser.add_argument("--rate", type=float, default=15.0, help="calls/s of each game")
    parser.add_argument("--kinds", nargs="*", choices=KINDS, help="only these cycle kinds")
    parser.add_argument("--no-faults", action="store_true", help="skip the resource faults")
    parser.add_argument("--engine-root", type=Path, default=ROOT, help="run this checkout's engine")
    args = parser.parse_args()
    args.cycles = args.cycles if args.cycles is not None else (2 if args.quick else 50)
    if args.vector_brains is None:
        args.vector_brains = 1 if args.quick else 3
    if args.image_brains is None:
        args.image_brains = 1
    if args.cycles < 0 or args.vector_brains + args.image_brains < 1:
        parser.error("--cycles must be 0 or more, and there must be at least one brain")
    return asyncio.run(main_async(args))


if __name__ == "__main__":
    sys.exit(main())
