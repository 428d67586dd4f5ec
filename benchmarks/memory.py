"""Resident memory per stored transition: the replay buffer's formula against what Linux says.

The buffer allocates its arrays at full capacity but zeroed, so the OS maps their pages only
when transitions are written: RSS should grow with the transitions stored, by
``replay.bytes_per_transition`` each, and not with BufferSize. Two measurements:
  learner  a Learner in this process, filled in quarters (no sockets: the buffer alone)
  engine   the real engine, filled over Socket.IO; the engine's process and its trainer's
           RSS, read from /proc, after each quarter

    python benchmarks/memory.py                                   # about a minute
    python benchmarks/memory.py --transitions 2000 --width 16     # smoke test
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


def measure_learner(transitions: int, width: int, capacity: int) -> list[tuple[int, float]]:
    """(transitions stored, RSS growth per transition added in that quarter) per quarter."""
    import torch

    from protocol.hyperparameters import Hyperparameters
    from server.learner import Learner, Transition

    hp = Hyperparameters(buffer_size=capacity, batch_size=32, max_actions=4)
    learner = Learner(hp, width, torch.device("cpu"), seed=0)
    rng = np.random.default_rng(0)
    obs = rng.random((1024, width), dtype=np.float32)
    rows, quarter_size = [], transitions // QUARTERS
    for quarter in range(1, QUARTERS + 1):
        before = _self_rss_bytes()
        for i in range(quarter_size):
            learner.add(Transition(obs[i % 1024], 1, 2, 0.5, obs[(i + 1) % 1024], False))
        rows.append((quarter * quarter_size, (_self_rss_bytes() - before) / quarter_size))
    return rows


async def _fill(url: str, transitions: int, width: int, capacity: int, pids: list[int]) -> list:
    rng = np.random.default_rng(0)
    rows = []
    async with EngineClient(url, timeout=60) as engine:
        # BatchSize above what is stored: no training, so only the buffer can grow.
        hp = {"BufferSize": capacity, "BatchSize": capacity, "MaxActions": 4}
        previous = rng.random(width).round(3).tolist()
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
            for _ in range(quarter_size):
                current = rng.random(width).round(3).tolist()
                await engine.call_learning_engine(
                    agent="memory",
                    last_action=1,
                    action_selected=2,
                    reward=0.0,
                    observations=current,
                    previous_observations=previous,
                    hyperparameters=hp,
                )
                previous = current
            await asyncio.sleep(0.5)  # the trainer stores what is in the pipe
            growth = (rss_mib(pids) - before) * 2**20
            rows.append((quarter * quarter_size + 1, growth / quarter_size))
    return rows


def main() -> int:
    from server.replay import bytes_per_transition

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transitions", type=int, default=20_000)
    parser.add_argument("--width", type=int, default=256, help="observation numbers")
    parser.add_argument("--capacity", type=int, default=200_000, help="BufferSize")
    args = parser.parse_args()
    # No round runs here, so the sum tree is never written: the formula without it.
    formula = bytes_per_transition(args.width, prioritized=False)
    print(
        f"observation width {args.width}, BufferSize {args.capacity}: the formula gives "
        f"{formula} bytes per transition (+16 for the sum tree once prioritized rounds run)"
    )
    print("where   | stored | RSS growth per transition added in this quarter, bytes")
    for stored, per in measure_learner(args.transitions, args.width, args.capacity):
        print(f"learner | {stored:6d} | {per:8.0f}")
    with EmbeddedEngine() as engine:
        pids = engine_processes(engine.process.pid)
        rows = asyncio.run(_fill(engine.url, args.transitions, args.width, args.capacity, pids))
    for stored, per in rows:
        print(f"engine  | {stored:6d} | {per:8.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
