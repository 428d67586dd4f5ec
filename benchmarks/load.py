"""Many games at once: answer latency, throughput and training while every brain trains.

For each number of games (separate connections, each driving its own agent with
blueprint-style CallLearningEngine messages: every hyperparameter in every call), free-running
(the next call as soon as the answer is back) and at 60 Hz (one call per 16.7 ms frame):
latency to the answer (p50, p95, p99, max), answered calls/s, gradient steps/s, the share of
60 Hz answers later than a frame, and the engine's CPU and resident memory (its process and
the trainer's). In the same run, the floors: the bare python-socketio server
(``benchmarks/bare_server.py``) under the same load, and a plain PyTorch loop training the same
network on the same batch size, outside any server. The games run in a process of their own.

    python benchmarks/load.py                               # 1, 16, 64, 256 games, 5 s each
    python benchmarks/load.py --games 1 4 --seconds 1       # smoke test
"""

import argparse
import asyncio
import multiprocessing as mp
import os
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from benchmarks import bare_server  # noqa: E402
from clients.client import EngineClient, hyperparameter_payload  # noqa: E402
from clients.embedded import EmbeddedEngine  # noqa: E402
from protocol.hyperparameters import DEFAULT_HYPERPARAMETERS  # noqa: E402

FRAME_S = 1 / 60
BLUEPRINT = hyperparameter_payload(DEFAULT_HYPERPARAMETERS)


async def _game(
    url: str,
    agent: str,
    seconds: float,
    hz: float | None,
    out: list,
    ready: asyncio.Barrier,
    serializer: str,
) -> None:
    import socketio

    client = socketio.AsyncClient(reconnection=False, serializer=serializer)
    await client.connect(url, transports=["websocket"])
    rng = random.Random(agent)
    lights, last_action = "1011", 0
    latencies: list[float] = []
    # Steady state only: every game connected and its brain created before the clock starts
    # (connecting 256 games and creating their brains is a burst of its own).
    await client.call("CallLearningEngine", _message(agent, 0, 1, lights, lights, 0.0))
    await ready.wait()
    started = time.perf_counter()
    next_frame = started
    while time.perf_counter() - started < seconds:
        if hz:
            next_frame += 1 / hz
            await asyncio.sleep(max(0.0, next_frame - time.perf_counter()))
        action = rng.randint(1, DEFAULT_HYPERPARAMETERS.max_actions)
        new_lights = "".join(rng.choice("01") for _ in range(3)) + "1"
        message = _message(
            agent, last_action, action, new_lights, lights, float(rng.random() < 0.1)
        )
        sent = time.perf_counter()
        await client.call("CallLearningEngine", message, timeout=30)
        latencies.append(time.perf_counter() - sent)
        lights, last_action = new_lights, action
    await client.disconnect()
    out.append(latencies)


def _message(agent: str, last: int, action: int, obs: str, previous: str, reward: float) -> dict:
    """A blueprint-style CallLearningEngine: every hyperparameter in every call."""
    return {
        "Agent": agent,
        "LastAction": last,
        "ActionSelected": action,
        "Reward": reward,
        "Observations": obs,
        "PreviousObservations": previous,
        **BLUEPRINT,
    }


def _games_main(
    url: str, prefix: str, games: int, seconds: float, hz, results, serializer: str
) -> None:
    async def run() -> list:
        out: list = []
        ready = asyncio.Barrier(games + 1)
        measuring = asyncio.create_task(ready.wait())
        games_done = asyncio.gather(
            *(
                _game(url, f"{prefix}-{i}", seconds, hz, out, ready, serializer)
                for i in range(games)
            )
        )
        await measuring
        results.put("measuring")
        await games_done
        return out

    results.put(asyncio.run(run()))


def _cpu_seconds(pids: list[int]) -> float:
    total = 0
    for pid in pids:
        with open(f"/proc/{pid}/stat") as handle:
            fields = handle.read().rsplit(")", 1)[1].split()
        total += int(fields[11]) + int(fields[12])  # utime, stime
    return total / os.sysconf("SC_CLK_TCK")


def rss_mib(pids: list[int]) -> float:
    total = 0
    for pid in pids:
        with open(f"/proc/{pid}/status") as handle:
            for line in handle:
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
    return total / 1024


def engine_processes(pid: int) -> list[int]:
    """A process and its children (the engine and its trainer)."""
    children = []
    for task in os.listdir(f"/proc/{pid}/task"):
        path = f"/proc/{pid}/task/{task}/children"
        if os.path.exists(path):
            with open(path) as handle:
                children += [int(c) for c in handle.read().split()]
    return [pid, *children]


async def _engine_figures(url: str, prefix: str) -> tuple[int, float, int]:
    """This row's brains: gradient steps so far and rounds still pending; the engine's loop
    lag over the last 5 s."""
    async with EngineClient(url) as engine:
        status = await engine.status()
    mine = [b for b in status.brains if b.agent.startswith(prefix + "-")]
    return sum(b.train_step for b in mine), status.loop_lag_ms, sum(b.pending_rounds for b in mine)


def _drain(url: str, prefix: str, timeout: float = 60.0) -> None:
    """Wait until this row's backlog has been trained, so it does not slow the next row."""
    deadline = time.monotonic() + timeout
    while asyncio.run(_engine_figures(url, prefix))[2] and time.monotonic() < deadline:
        time.sleep(0.5)


def run_load(
    url: str, prefix: str, games: int, seconds: float, hz, pids, serializer: str = "default"
) -> dict:
    """One row: ``games`` games for ``seconds`` (``pids``: the engine's processes, for its
    figures; empty for the bare server). ``serializer``: python-socketio's, for the games."""
    context = mp.get_context("spawn")
    results = context.Queue()
    worker = context.Process(
        target=_games_main,
        args=(url, prefix, games, seconds, hz, results, serializer),
        daemon=True,
    )
    worker.start()
    # The engine's figures cover the games' measured seconds, not their start-up. The row's
    # brains are new (one transition each, no training yet), so its steps start at 0; asking
    # the engine now would put a GetStatus of every brain inside the window.
    assert results.get(timeout=120) == "measuring"
    started = time.perf_counter()
    cpu_before = _cpu_seconds(pids) if pids else 0.0
    time.sleep(seconds)
    if pids:
        cpu_after = _cpu_seconds(pids)
        steps, lag, _ = asyncio.run(_engine_figures(url, prefix))
    elapsed = time.perf_counter() - started
    per_game = results.get(timeout=120)
    worker.join(10)
    if pids:
        _drain(url, prefix)
    latencies = np.concatenate([np.asarray(g) for g in per_game]) * 1000
    figures = {
        "p50": np.percentile(latencies, 50),
        "p95": np.percentile(latencies, 95),
        "p99": np.percentile(latencies, 99),
        "max": latencies.max(),
        "calls_s": len(latencies) / seconds,
        "late": float(np.mean(latencies > FRAME_S * 1000)) if hz else None,
    }
    if pids:
        figures["lag"] = lag
        figures["steps_s"] = steps / elapsed
        figures["cpu"] = (cpu_after - cpu_before) / elapsed * 100
        figures["rss"] = rss_mib(pids)
    return figures


def bare_training_steps_per_s(seconds: float = 2.0) -> float:
    """The physical floor: Adam steps of the default network and batch, nothing else."""
    import torch

    from server.learning.dqn.learner import build_network

    torch.set_num_threads(1)
    hp = DEFAULT_HYPERPARAMETERS
    net = build_network(hp, 4, seed=0)
    optimizer = torch.optim.Adam(net.parameters(), lr=hp.learning_rate)
    x = torch.randn(hp.batch_size, 4 + hp.max_actions + 1)
    y = torch.randn(hp.batch_size)
    a = torch.randint(0, hp.max_actions, (hp.batch_size, 1))
    steps, started = 0, time.perf_counter()
    while time.perf_counter() - started < seconds:
        loss = ((net(x).gather(1, a).squeeze(1) - y) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        steps += 1
    return steps / (time.perf_counter() - started)


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--games", type=int, nargs="+", default=[1, 16, 64, 256])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--port", type=int, default=3397, help="port of the bare server")
    parser.add_argument(
        "--engine-args", default="", help='flags for the engine, e.g. "--trainer-niceness 10"'
    )
    args = parser.parse_args()
    floor_steps = bare_training_steps_per_s()
    rows = []
    with (
        bare_server.running(args.port) as bare_url,
        EmbeddedEngine(args.engine_args.split()) as engine,
    ):
        pids = engine_processes(engine.process.pid)
        for games in args.games:
            for mode, hz in (("free", None), ("60 Hz", 60.0)):
                prefix = f"load{games}-{mode[:2]}"
                floor = run_load(bare_url, prefix, games, args.seconds, hz, [])
                ours = run_load(engine.url, prefix, games, args.seconds, hz, pids)
                rows.append((games, mode, floor, ours))
                print(f"measured {games} games {mode}", file=sys.stderr, flush=True)
    print(f"{args.seconds:g} s per row; bare PyTorch training loop: {floor_steps:.0f} steps/s")
    print(
        "games | mode  | p50 ms (bare) | p95 ms | p99 ms | max ms | calls/s (bare)  | "
        "late > 16.7 ms (bare) | grad steps/s (of bare loop) | loop lag ms | CPU % | RSS MiB"
    )
    for games, mode, floor, ours in rows:
        print(
            f"{games:5d} | {mode:<5} | {ours['p50']:6.2f} ({floor['p50']:5.2f}) | "
            f"{ours['p95']:6.2f} | {ours['p99']:6.2f} | {ours['max']:6.1f} | "
            f"{ours['calls_s']:6.0f} ({floor['calls_s']:6.0f}) | "
            f"{_fmt(ours['late'], '6.1%')} ({_fmt(floor['late'], '5.1%')}) | "
            f"{ours['steps_s']:6.0f} ({ours['steps_s'] / floor_steps:4.0%}) | "
            f"{ours['lag']:6.1f} | "
            f"{ours['cpu']:5.0f} | {ours['rss']:6.0f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
