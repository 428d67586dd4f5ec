"""How fast does the real engine answer while it trains? One run, one machine.

Starts the engine (``python -m server``), then measures the round trip of CallLearningEngine
for one agent, sent one after another over a websocket:
  idle      nothing else happens
  training  a second client keeps another brain training back to back (its rounds are
            never allowed to run dry), so the trainer is always busy
  bare      the floor: a python-socketio server that answers the same message with a
            prediction-shaped reply and does nothing else

    python benchmarks/answer_latency.py --calls 3000
"""

import argparse
import asyncio
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import socketio  # noqa: E402

from clients.embedded import EmbeddedEngine  # noqa: E402

MESSAGE = {
    "LastAction": 7,
    "ActionSelected": 4,
    "Reward": 0,
    "Observations": "1011",
    "PreviousObservations": "1011",
}

BARE_SERVER = """
import socketio, sys
from aiohttp import web
sio = socketio.AsyncServer(async_mode="aiohttp")
app = web.Application(); sio.attach(app)
@sio.on("CallLearningEngine")
async def call(sid, data):
    return {"Agent": data.get("Agent"), "Action": 1, "QValues": [0.0] * 8, "Explored": False,
            "ModelVersion": 0, "Step": 0}
def ready(*_):
    print("ready", flush=True)
web.run_app(app, host="127.0.0.1", port=int(sys.argv[1]), print=ready)
"""


async def _busy(url: str, stop: asyncio.Event) -> int:
    """Keep one brain training: send a transition whenever its backlog runs low."""
    client = socketio.AsyncClient()
    await client.connect(url, transports=["websocket"])
    sent = 0
    while not stop.is_set():
        answer = await client.call("CallLearningEngine", {**MESSAGE, "Agent": "busy"})
        sent += 1
        if answer.get("PendingRounds", 0) >= 4:
            await asyncio.sleep(0.002)
    status = await client.call("GetStatus", {"Agent": "busy"})
    await client.disconnect()
    return status["Brains"][0]["ModelVersion"]


async def _measure(url: str, calls: int, training: bool) -> tuple[list[float], float]:
    stop = asyncio.Event()
    busy = asyncio.create_task(_busy(url, stop)) if training else None
    client = socketio.AsyncClient()
    await client.connect(url, transports=["websocket"])
    for _ in range(200):
        await client.call("CallLearningEngine", {**MESSAGE, "Agent": "probe"})
    times = []
    started = time.perf_counter()
    for _ in range(calls):
        t = time.perf_counter()
        await client.call("CallLearningEngine", {**MESSAGE, "Agent": "probe"})
        times.append(time.perf_counter() - t)
    elapsed = time.perf_counter() - started
    await client.disconnect()
    rounds = 0
    if busy:
        stop.set()
        rounds = await busy
    return times, rounds / elapsed


def _row(name: str, times: list[float], rounds_per_s: float, floor: float | None) -> str:
    p50, p99 = (float(np.percentile(times, q)) * 1000 for q in (50, 99))
    ratio = f"{p50 / floor:5.2f}x" if floor else "  1.00x"
    worst = max(times) * 1000
    return f"{name:<9} | {p50:8.3f} | {ratio} | {p99:8.3f} | {worst:7.2f} | {rounds_per_s:9.0f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=3000)
    parser.add_argument("--port", type=int, default=3399, help="port of the bare server")
    args = parser.parse_args()
    bare = subprocess.Popen(
        [sys.executable, "-c", BARE_SERVER, str(args.port)], stdout=subprocess.PIPE, text=True
    )
    try:
        bare.stdout.readline()
        floor_times, _ = asyncio.run(_measure(f"http://127.0.0.1:{args.port}", args.calls, False))
    finally:
        bare.terminate()
        bare.wait()
        bare.stdout.close()
    floor = statistics.median(floor_times) * 1000
    with EmbeddedEngine() as engine:
        idle, _ = asyncio.run(_measure(engine.url, args.calls, False))
        busy, rounds = asyncio.run(_measure(engine.url, args.calls, True))
    print(f"{args.calls} sequential CallLearningEngine round trips per row (websocket)")
    print("run       | p50 ms   | vs bare | p99 ms   | max ms  | rounds/s")
    print(_row("bare", floor_times, 0, None))
    print(_row("idle", idle, 0, floor))
    print(_row("training", busy, rounds, floor))
    return 0


if __name__ == "__main__":
    sys.exit(main())
