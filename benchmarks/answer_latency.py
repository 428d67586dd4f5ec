"""How fast does the real engine answer while it trains? One run, one machine.

Starts the engine (``python -m server``), then measures the round trip of CallLearningEngine
for one agent, sent one after another over a websocket:
  1 game    the game's own brain trains all along: every call schedules a round, and the
            trainer is never idle (rounds/s says how many it ran)
  2 games   a second game keeps another brain training too (its backlog never runs dry)
  bare      the floor (benchmarks/bare_server.py): a python-socketio server that answers
            the same message with a prediction-shaped ack and event and does nothing else
  bare+     the same floor with the engine's transport: its orjson packets and uvloop

With ``--image``: the MLP default's 1-game row beside an image brain's, which is sent an
84 x 84 gray frame a call (raw bytes, FrameStack 4: the Nature CNN), and the answer's forward
pass alone, in NumPy (what the engine uses) and in PyTorch (one thread, inference mode).

    python benchmarks/answer_latency.py --calls 3000
    python benchmarks/answer_latency.py --image --calls 1000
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
IMAGE_SIDE = 84
IMAGE_MESSAGE = {
    "LastAction": 2,
    "ActionSelected": 3,
    "Reward": 0,
    "ObsFormat": "raw",
    "ObsShape": [IMAGE_SIDE, IMAGE_SIDE],
    "Observations": np.random.default_rng(0).integers(0, 256, IMAGE_SIDE**2, np.uint8).tobytes(),
    "FrameStack": 4,
    "MaxActions": 6,
    "BatchSize": 32,
    "Epochs": 1,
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
    url: str,
    calls: int,
    training: bool,
    engine: bool = True,
    serializer: str = "default",
    message: dict = MESSAGE,
) -> tuple[list[float], float]:
    """Round trips of ``calls`` calls, and the probe brain's rounds/s (``engine``: the floor
    has no GetStatus). ``serializer``: python-socketio's, for the client."""
    stop = asyncio.Event()
    busy = asyncio.create_task(_busy(url, stop)) if training else None
    client = socketio.AsyncClient(serializer=serializer)
    await client.connect(url, transports=["websocket"])
    probe = "probe" if message is MESSAGE else "probe-image"
    for _ in range(200):  # past BatchSize: from here on every call schedules a round
        await client.call("CallLearningEngine", {**message, "Agent": probe})
    rounds_before = await _rounds(client, probe) if engine else 0
    times = []
    started = time.perf_counter()
    for _ in range(calls):
        t = time.perf_counter()
        await client.call("CallLearningEngine", {**message, "Agent": probe})
        times.append(time.perf_counter() - t)
    elapsed = time.perf_counter() - started
    rounds = (await _rounds(client, probe) - rounds_before) if engine else 0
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


def forward_passes(repeats: int = 300) -> dict[str, float]:
    """Median microseconds of one answer's forward pass of the MLP default and of the 84 x
    84 x 4 CNN, in NumPy and in PyTorch (one thread)."""
    import torch

    from protocol.hyperparameters import Hyperparameters
    from server.common.encoding import encode_state
    from server.common.weights import q_values
    from server.learning.dqn.learner import Learner

    torch.set_num_threads(1)
    cases = {
        "MLP default": (Hyperparameters(), 4, None),
        "84x84x4 CNN": (
            Hyperparameters(frame_stack=4, max_actions=6),
            0,
            (1, IMAGE_SIDE, IMAGE_SIDE),
        ),
    }
    figures = {}
    for name, (hp, width, frame) in cases.items():
        learner = Learner(hp, width, torch.device("cpu"), 0, frame_shape=frame)
        pixels = 0 if frame is None else 4 * IMAGE_SIDE**2
        state = encode_state(np.ones(width + pixels, np.float32), 1, hp)
        weights = learner.weights().weights
        for label, run in (
            ("numpy", lambda w=weights, x=state: q_values(w, x)),
            ("torch", lambda n=learner.net, x=state: n(torch.from_numpy(x))),
        ):
            times = []
            with torch.inference_mode():
                for _ in range(repeats):
                    started = time.perf_counter()
                    run()
                    times.append(time.perf_counter() - started)
            figures[f"{name}, {label}"] = statistics.median(times) * 1e6
    return figures


async def _trainers_up(url: str) -> None:
    """The engine listens before its training process is up: wait for it, so that the MLP's
    runs, which come first, train as the image brain's do."""
    client = socketio.AsyncClient()
    await client.connect(url, transports=["websocket"])
    while not all(t["Running"] for t in (await client.call("GetStatus", {}))["Trainers"]):
        await asyncio.sleep(0.1)
    await client.disconnect()


def image_rows(calls: int, repeats: int, engine_args: list[str]) -> int:
    with EmbeddedEngine(engine_args) as engine:
        asyncio.run(_trainers_up(engine.url))
        rows = {
            name: summarise(
                [
                    asyncio.run(round_trips(engine.url, calls, False, message=message))
                    for _ in range(repeats)
                ]
            )
            for name, message in (("MLP", MESSAGE), ("84x84x4", IMAGE_MESSAGE))
        }
    print(f"{calls} sequential CallLearningEngine round trips per run, medians of {repeats}")
    print("brain     | p50 ms   | vs MLP | p99 ms   | max ms  | its brain's rounds/s")
    for name, f in rows.items():
        ratio = f["p50"] / rows["MLP"]["p50"]
        print(
            f"{name:<9} | {f['p50']:8.3f} | {ratio:5.2f}x | {f['p99']:8.3f} | "
            f"{f['max']:7.2f} | {f['rounds']:9.0f}"
        )
    print("answer's forward pass alone, median us:")
    for name, micros in forward_passes().items():
        print(f"  {name:<20} {micros:8.1f}")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=3000)
    parser.add_argument("--image", action="store_true", help="the image brain beside the MLP")
    parser.add_argument("--repeats", type=int, default=3, help="runs per row; medians shown")
    parser.add_argument("--port", type=int, default=3399, help="port of the bare server")
    parser.add_argument(
        "--engine-args", default="", help='flags for the engine, e.g. "--trainer-niceness 10"'
    )
    args = parser.parse_args()
    if args.image:
        return image_rows(args.calls, args.repeats, args.engine_args.split())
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
