"""Resident memory per stored transition: the replay buffer's formula against what Linux says.

The buffer allocates its arrays at full capacity but zeroed, so the OS maps their pages only
when transitions are written: RSS should grow with the transitions stored, by
``replay.bytes_per_transition`` each, and not with BufferSize. Two measurements:
  learner  a Learner in this process, filled in quarters (no sockets: the buffer alone)
  engine   the real engine, filled over Socket.IO; the engine's process and its trainer's
           RSS, read from /proc, after each quarter

With ``--image SIDE`` the brain is an image brain sent SIDE x SIDE gray frames, one a call,
FrameStack 4: each transition should cost one frame (stored once, in the learner's frame
ring) and its row of four frame serials, not the stacked observation twice.

    python benchmarks/memory.py                                   # about a minute
    python benchmarks/memory.py --transitions 2000 --width 16     # smoke test
    python benchmarks/memory.py --image 84 --transitions 8000 --capacity 50000
"""

import argparse
import asyncio
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from benchmarks.load import engine_processes, rss_mib  # noqa: E402
from clients.client import EngineClient  # noqa: E402
from clients.embedded import EmbeddedEngine  # noqa: E402

QUARTERS = 4


def _self_rss_bytes() -> int:
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


STACK = 4  # an image brain's FrameStack here


def measure_learner(
    transitions: int, width: int, capacity: int, side: int | None = None
) -> list[tuple[int, float]]:
    """(transitions stored, RSS growth per transition added in that quarter) per quarter."""
    import torch

    from protocol.hyperparameters import Hyperparameters
    from server.common.messages import Frame
    from server.learning.dqn.learner import Learner, Transition

    if side:
        hp = Hyperparameters(buffer_size=capacity, batch_size=32, max_actions=4, frame_stack=STACK)
        learner = Learner(hp, 0, torch.device("cpu"), seed=0, frame_shape=(1, side, side))
    else:
        hp = Hyperparameters(buffer_size=capacity, batch_size=32, max_actions=4)
        learner = Learner(hp, width, torch.device("cpu"), seed=0)
    rng = np.random.default_rng(0)
    obs = rng.random((1024, width), dtype=np.float32)
    frames = rng.integers(0, 256, (64, side * side), np.uint8) if side else None
    rows, quarter_size, serial = [], transitions // QUARTERS, 0

    def refs(s: int) -> np.ndarray:
        return np.maximum(np.arange(s - STACK + 1, s + 1), 0).astype(np.int64)

    for quarter in range(1, QUARTERS + 1):
        before = _self_rss_bytes()
        for i in range(quarter_size):
            if side:
                serial += 1
                learner.add_frame(Frame("m", 1, serial, frames[serial % 64].tobytes(), b""))
                learner.add(Transition(refs(serial - 1), 1, 2, 0.5, refs(serial), False))
            else:
                learner.add(Transition(obs[i % 1024], 1, 2, 0.5, obs[(i + 1) % 1024], False))
        rows.append((quarter * quarter_size, (_self_rss_bytes() - before) / quarter_size))
    return rows


async def _fill(
    url: str, transitions: int, width: int, capacity: int, pids: list[int], side: int | None
) -> list:
    rng = np.random.default_rng(0)
    rows = []
    async with EngineClient(url, timeout=60) as engine:
        # No training (it would never start), so only the buffer can grow.
        hp = {"BufferSize": capacity, "BatchSize": 32, "LearningStarts": 10**9, "MaxActions": 4}
        if side:
            hp["FrameStack"] = STACK
            frames = rng.integers(0, 256, (64, side, side), np.uint8)
        previous = frames[0] if side else rng.random(width).round(3).tolist()
        # The engine listens before its trainer is up; what it is sent meanwhile waits in the
        # engine's own memory, which would be counted as the buffer's.
        while not all(t.running for t in (await engine.status()).trainers):
            await asyncio.sleep(0.1)
        await engine.call_learning_engine(
            agent="memory",
            action_selected=1,
            reward=0.0,
            observations=previous,
            previous_observations=previous,
            hyperparameters=hp,
        )
        quarter_size = transitions // QUARTERS
        for quarter in range(1, QUARTERS + 1):
            before = rss_mib(pids)
            for i in range(quarter_size):
                current = frames[i % 64] if side else rng.random(width).round(3).tolist()
                await engine.call_learning_engine(
                    agent="memory",
                    last_action=1,
                    action_selected=2,
                    reward=0.0,
                    observations=current,
                    previous_observations=None if side else previous,  # frames go once
                    hyperparameters=hp,
                )
                previous = current
            await asyncio.sleep(2.0)  # the trainer stores what is in the pipe
            growth = (rss_mib(pids) - before) * 2**20
            rows.append((quarter * quarter_size + 1, growth / quarter_size))
    return rows


def main() -> int:
    from server.brains.budget import frame_bytes
    from server.learning.dqn.replay import bytes_per_transition

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transitions", type=int, default=20_000)
    parser.add_argument("--width", type=int, default=256, help="observation numbers")
    parser.add_argument("--capacity", type=int, default=200_000, help="BufferSize")
    parser.add_argument("--image", type=int, default=None, metavar="SIDE", help="gray frames")
    args = parser.parse_args()
    # No round runs here, so the sum tree is never written: the formula without it.
    if args.image:
        side = args.image
        formula = bytes_per_transition(STACK, False, np.int64) + frame_bytes((1, side, side), 0)
        what = f"{side} x {side} gray frames, FrameStack {STACK}"
        stacked = 2 * STACK * side * side
        print(f"(the stacked observation twice, as uint8, would be {stacked} bytes)")
    else:
        formula = bytes_per_transition(args.width, prioritized=False)
        what = f"observation width {args.width}"
    print(
        f"{what}, BufferSize {args.capacity}: the formula gives {formula} bytes per "
        "transition (+16 for the sum tree once prioritized rounds run)"
    )
    print("where   | stored | RSS growth per transition added in this quarter, bytes")
    learner_rows = measure_learner(args.transitions, args.width, args.capacity, args.image)
    for stored, per in learner_rows:
        print(f"learner | {stored:6d} | {per:8.0f}")
    with EmbeddedEngine() as engine:
        pids = engine_processes(engine.process.pid)
        rows = asyncio.run(
            _fill(engine.url, args.transitions, args.width, args.capacity, pids, args.image)
        )
    for stored, per in rows:
        print(f"engine  | {stored:6d} | {per:8.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
