"""Thread or process for training rounds? Measures what each costs the event loop.

One server process (aiohttp + python-socketio) answers CallLearningEngine-shaped messages
with a NumPy prediction, as the engine does, while training rounds of the default network
(2 x 64, batch 32, 5 epochs) run back to back:
  none     no training (the floor)
  thread   rounds in a thread of the server process (shares the GIL with the event loop)
  thread-si  the same, with sys.setswitchinterval(0.0005): the loop gets the GIL back sooner
  process  rounds in a child process, weights sent back after each round
A client in another process sends calls one after another and times each answer; inside the
server a probe measures event-loop lag (how late a 1 ms sleep wakes up).

    python benchmarks/worker_choice.py --calls 3000
"""

import argparse
import asyncio
import contextlib
import multiprocessing as mp
import queue
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

MESSAGE = {
    "Agent": "bench",
    "LastAction": 7,
    "ActionSelected": 4,
    "Reward": 0,
    "Observations": "1011",
    "PreviousObservations": "1011",
}


def _trainer(stop, publish, nodes: int, layers: int, batch: int, epochs: int) -> None:
    """Back-to-back training rounds on random transitions; publish(weights) after each."""
    import torch

    from server.learning.dqn import qnet

    torch.set_num_threads(1)
    torch.manual_seed(0)
    width, actions = 13, 8
    net = qnet.build_q_network(width, nodes, layers, actions)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    while not stop.is_set():
        b = qnet.TensorBatch(
            torch.rand(batch, width, generator=g),
            torch.randint(0, actions, (batch,), generator=g),
            torch.rand(batch, generator=g),
            torch.rand(batch, width, generator=g),
            torch.zeros(batch),
            torch.ones(batch),
        )
        qnet.train_round(net, optimizer, b, 0.8, epochs)
        publish(qnet.snapshot(net))


def _process_trainer(stop, out: mp.Queue, *args) -> None:
    def publish(weights):
        # Full: the server has not taken the last one yet; it will get a newer one.
        with contextlib.suppress(queue.Full):
            out.put_nowait(weights)

    _trainer(stop, publish, *args)


async def _serve(mode: str, port_out, done, args) -> None:
    import socketio
    import torch
    from aiohttp import web

    from server.common.weights import q_values
    from server.learning.dqn import qnet

    torch.set_num_threads(1)
    state = {"weights": qnet.snapshot(qnet.build_q_network(13, args.nodes, args.layers, 8))}
    rounds = {"n": 0}
    stop = threading.Event() if mode.startswith("thread") else mp.Event()
    train_args = (args.nodes, args.layers, args.batch, args.epochs)
    if mode.startswith("thread"):
        if mode == "thread-si":
            sys.setswitchinterval(0.0005)

        def publish(weights):
            state["weights"] = weights
            rounds["n"] += 1

        threading.Thread(target=_trainer, args=(stop, publish, *train_args), daemon=True).start()
    elif mode == "process":
        channel: mp.Queue = mp.Queue(maxsize=1)
        child = mp.Process(target=_process_trainer, args=(stop, channel, *train_args))
        child.start()

        async def collect():
            while True:
                try:
                    state["weights"] = channel.get_nowait()
                    rounds["n"] += 1
                except queue.Empty:
                    await asyncio.sleep(0.001)

        collector = asyncio.create_task(collect())

    sio = socketio.AsyncServer(async_mode="aiohttp")
    app = web.Application()
    sio.attach(app)

    @sio.on("CallLearningEngine")
    async def call(sid, data):
        x = np.zeros((1, 13), dtype=np.float32)
        x[0, :4] = [float(c) for c in data["Observations"]]
        x[0, 4 + data["ActionSelected"]] = 1.0
        q = q_values(state["weights"], x)[0]
        return {"Agent": data["Agent"], "Action": int(np.argmax(q)) + 1, "QValues": q.tolist()}

    lags: list[float] = []

    async def probe():
        while True:
            t = time.perf_counter()
            await asyncio.sleep(0.001)
            lags.append(time.perf_counter() - t - 0.001)

    runner = web.AppRunner(app, access_log=None)
    await runner.setup()
    site = web.TCPSite(runner, "127.0.0.1", 0)
    await site.start()
    while mode != "none" and rounds["n"] == 0:  # measure only once training is running
        await asyncio.sleep(0.01)
    probe_task = asyncio.create_task(probe())
    started = time.perf_counter()
    rounds["n"] = 0
    port_out.put(runner.addresses[0][1])
    while not done.is_set():
        await asyncio.sleep(0.05)
    elapsed = time.perf_counter() - started
    probe_task.cancel()
    stop.set()
    if mode == "process":
        collector.cancel()
        child.join(5)
        channel.cancel_join_thread()
    await runner.cleanup()
    port_out.put((lags, rounds["n"] / elapsed))


def _server_main(mode, port_out, done, args):
    asyncio.run(_serve(mode, port_out, done, args))


async def _client(port: int, calls: int) -> list[float]:
    import socketio

    client = socketio.AsyncClient()
    await client.connect(f"http://127.0.0.1:{port}", transports=["websocket"])
    for _ in range(200):  # warm up
        await client.call("CallLearningEngine", MESSAGE)
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        await client.call("CallLearningEngine", MESSAGE)
        times.append(time.perf_counter() - t)
    await client.disconnect()
    return times


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) * 1000


def measure(mode: str, args) -> dict:
    ctx = mp.get_context("spawn")
    port_out, done = ctx.Queue(), ctx.Event()
    server = ctx.Process(target=_server_main, args=(mode, port_out, done, args))
    server.start()
    port = port_out.get(timeout=60)
    times = asyncio.run(_client(port, args.calls))
    done.set()
    lags, rounds_per_s = port_out.get(timeout=60)
    server.join(10)
    return {
        "mode": mode,
        "rtt_p50": _pct(times, 50),
        "rtt_p99": _pct(times, 99),
        "lag_p50": _pct(lags, 50),
        "lag_p99": _pct(lags, 99),
        "lag_max": max(lags) * 1000,
        "rounds_s": rounds_per_s,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=3, help="runs per mode; medians shown")
    parser.add_argument("--nodes", type=int, default=64)
    parser.add_argument("--layers", type=int, default=2)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--epochs", type=int, default=5)
    args = parser.parse_args()
    print(
        f"{args.calls} sequential calls per run, median of {args.repeats} runs, "
        f"net {args.layers} x {args.nodes}, batch {args.batch}, {args.epochs} epochs"
    )
    print(
        "mode      | answer p50 ms | answer p99 ms | loop lag p50 ms | p99 ms | max ms | rounds/s"
    )
    base = None
    for mode in ("none", "thread", "thread-si", "process"):
        runs = [measure(mode, args) for _ in range(args.repeats)]
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0] if k != "mode"}
        base = base or med
        print(
            f"{mode:<9} | {med['rtt_p50']:13.3f} | {med['rtt_p99']:13.3f} | "
            f"{med['lag_p50']:15.3f} | {med['lag_p99']:6.3f} | {med['lag_max']:6.2f} | "
            f"{med['rounds_s']:8.0f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
