"""How fast does the real engine answer while it trains? One run, one machine.

Starts the engine (``python -m server``), then measures the round trip of CallLearningEngine
for one agent, sent one after another over a websocket:
  1 game    the game's own brain trains all along: every call schedules a round, and the
            trainer is never idle (rounds/s says how many it ran)
  2 games   a second game keeps another brain training too (its backlog never runs dry)
  bare      the floor (benchmarks/bare_server.py): a python-socketio server that answers
            the same message with a prediction-shaped ack and event and does nothing else
  bare+     the same floor with the engine's transport: its orjson packets and uvloop

    python benchmarks/answer_latency.py --calls 3000
"""

import argparse
import asyncio
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import socketio  # noqa: E402

from benchmarks import bare_server  # noqa: E402
from clients.embedded import EmbeddedEngine  # noqa: E402

MESSAGE = {
    "LastAction": 7,
    "ActionSelected": 4,
    "Reward": 0,
    "Observations": "1011",
    "PreviousObservations": "1011",
}


async def _busy(url: str, stop: asyncio.Event) -> None:
    """Keep one brain training: send a transition whenever its backlog runs low."""
    client = socketio.AsyncClient()
    await client.connect(url, transports=["websocket"])
    while not stop.is_set():
        answer = await client.call("CallLearningEngine", {**MESSAGE, "Agent": "busy"})
        if answer.get("PendingRounds", 0) >= 4:
            await asyncio.sleep(0.002)
    await client.disconnect()


async def _rounds(client: socketio.AsyncClient, agent: str) -> int:
    status = await client.call("GetStatus", {"Agent": agent})
    return status["Brains"][0]["ModelVersion"] if "Brains" in status else 0


async def round_trips(
    url: str, calls: int, training: bool, engine: bool = True, serializer: str = "default"
) -> tuple[list[float], float]:
    """Round trips of ``calls`` calls, and the probe brain's rounds/s (``engine``: the floor
    has no GetStatus). ``serializer``: python-socketio's, for the client."""
    stop = asyncio.Event()
    busy = asyncio.create_task(_busy(url, stop)) if training else None
    client = socketio.AsyncClient(serializer=serializer)
    await client.connect(url, transports=["websocket"])
    for _ in range(200):  # past BatchSize: from here on every call schedules a round
        await client.call("CallLearningEngine", {**MESSAGE, "Agent": "probe"})
    rounds_before = await _rounds(client, "probe") if engine else 0
    times = []
    started = time.perf_counter()
    for _ in range(calls):
        t = time.perf_counter()
        await client.call("CallLearningEngine", {**MESSAGE, "Agent": "probe"})
        times.append(time.perf_counter() - t)
    elapsed = time.perf_counter() - started
    rounds = (await _rounds(client, "probe") - rounds_before) if engine else 0
    await client.disconnect()
    if busy:
        stop.set()
        await busy
    return times, rounds / elapsed


def summarise(runs: list[tuple[list[float], float]]) -> dict[str, float]:
    """Medians over runs of each run's p50, p99, max (ms) and rounds/s."""
    per_run = [
        {
            "p50": float(np.percentile(times, 50)) * 1000,
            "p99": float(np.percentile(times, 99)) * 1000,
            "max": max(times) * 1000,
            "rounds": rounds,
        }
        for times, rounds in runs
    ]
    return {key: statistics.median(r[key] for r in per_run) for key in per_run[0]}


# The floor as anyone would write it, and with the engine's own transport choices (its
# orjson packets and uvloop), which the engine's figures should also be read against.
FLOORS = {"bare": [], "bare+": ["--packet", "orjson", "--event-loop", "uvloop"]}


def _row(name: str, f: dict[str, float], floors: dict[str, float]) -> str:
    ratios = " | ".join(f"{f['p50'] / floor:5.2f}x" for floor in floors.values())
    return (
        f"{name:<9} | {f['p50']:8.3f} | {ratios} | {f['p99']:8.3f} | "
        f"{f['max']:7.2f} | {f['rounds']:9.0f}"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=3, help="runs per row; medians shown")
    parser.add_argument("--port", type=int, default=3399, help="port of the bare server")
    parser.add_argument(
        "--engine-args", default="", help='flags for the engine, e.g. "--trainer-niceness 10"'
    )
    args = parser.parse_args()
    floors = {}
    for name, flags in FLOORS.items():
        with bare_server.running(args.port, *flags) as url:
            floors[name] = summarise(
                [
                    asyncio.run(round_trips(url, args.calls, False, engine=False))
                    for _ in range(args.repeats)
                ]
            )
    with EmbeddedEngine(args.engine_args.split()) as engine:
        rows = {
            name: summarise(
                [
                    asyncio.run(round_trips(engine.url, args.calls, busy))
                    for _ in range(args.repeats)
                ]
            )
            for name, busy in (("1 game", False), ("2 games", True))
        }
    print(
        f"{args.calls} sequential CallLearningEngine round trips per run (websocket), "
        f"medians of {args.repeats} runs"
    )
    print("bare+: the bare server with the engine's orjson packets and uvloop")
    print("run       | p50 ms   | vs bare | vs bare+ | p99 ms   | max ms  | its brain's rounds/s")
    p50s = {name: f["p50"] for name, f in floors.items()}
    for name, figures in {**floors, **rows}.items():
        print(_row(name, figures, p50s))
    return 0


if __name__ == "__main__":
    sys.exit(main())
