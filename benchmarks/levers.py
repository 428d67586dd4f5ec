"""Issue 5's levers, one at a time, each against its own baseline measured in the same run.

wire     the bare server (benchmarks/bare_server.py) with python-socketio's JSON, with the
         engine's packets (orjson, no scan for binary data), with msgpack, and on uvloop:
         one client's round trip (p50) and 16 free-running games (answered calls/s)
engine   the real engine on asyncio and on uvloop, and with 2 PyTorch threads for training:
         one game's round trip while its brain trains, and 64 games' calls/s and gradient
         steps/s
inside   what a prediction and a round's weights cost in the engine's process: PyTorch
         (no_grad, inference_mode) against the NumPy snapshot, one batch of 64 states
         against 64 single ones, and the weights message of the default and a 256 x 256 net

  python benchmarks/levers.py                       # about two minutes
  python benchmarks/levers.py --calls 200 --seconds 1 --only inside    # smoke test
"""

import argparse
import asyncio
import pickle
import statistics
import sys
import timeit
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from benchmarks import bare_server  # noqa: E402
from benchmarks.answer_latency import round_trips, summarise  # noqa: E402
from benchmarks.load import engine_processes, run_load  # noqa: E402
from clients.embedded import EmbeddedEngine  # noqa: E402

WIRE_VARIANTS = {
    "python-socketio JSON (the floor)": [],
    "engine packets (orjson)": ["--packet", "orjson"],
    "msgpack": ["--packet", "msgpack"],
    "uvloop": ["--event-loop", "uvloop"],
    "orjson + uvloop": ["--packet", "orjson", "--event-loop", "uvloop"],
}
ENGINE_VARIANTS = {
    "asyncio": ["--event-loop", "asyncio"],
    "uvloop (default)": ["--event-loop", "uvloop"],
    "uvloop, --torch-threads 2": ["--event-loop", "uvloop", "--torch-threads", "2"],
}


def _wire(calls: int, seconds: float, port: int) -> None:
    print("wire: the bare server, one lever at a time")
    print("variant                          | 1 client p50 ms | 16 games calls/s")
    for name, flags in WIRE_VARIANTS.items():
        serializer = "msgpack" if "msgpack" in flags else "default"
        with bare_server.running(port, *flags) as url:
            one = summarise(
                [asyncio.run(round_trips(url, calls, False, engine=False, serializer=serializer))]
            )
            many = run_load(url, "w", 16, seconds, None, [], serializer=serializer)
        print(f"{name:<32} | {one['p50']:15.3f} | {many['calls_s']:16.0f}")


def _engine(calls: int, seconds: float) -> None:
    print("engine: the real engine, one lever at a time")
    print("variant                    | 1 game p50 ms | 64 games calls/s | grad steps/s")
    for name, flags in ENGINE_VARIANTS.items():
        with EmbeddedEngine(flags) as engine:
            one = summarise([asyncio.run(round_trips(engine.url, calls, False))])
            many = run_load(
                engine.url, "e", 64, seconds, None, engine_processes(engine.process.pid)
            )
        print(
            f"{name:<26} | {one['p50']:13.3f} | {many['calls_s']:16.0f} | {many['steps_s']:12.0f}"
        )


def _us(function, number: int = 2000) -> float:
    """Median over 5 repeats of the time per call, in microseconds."""
    return statistics.median(timeit.repeat(function, number=number, repeat=5)) / number * 1e6


def _inside() -> None:
    import torch

    from protocol.hyperparameters import DEFAULT_HYPERPARAMETERS
    from server.common.weights import q_values
    from server.learning.dqn import qnet
    from server.learning.dqn.learner import build_network

    torch.set_num_threads(1)
    net = build_network(DEFAULT_HYPERPARAMETERS, 4, seed=0)
    weights = qnet.snapshot(net)
    width = net[0].in_features
    one = np.random.default_rng(0).random((1, width), dtype=np.float32)
    batch = np.repeat(one, 64, axis=0)
    one_t = torch.from_numpy(one)

    def no_grad() -> None:
        with torch.no_grad():
            net(one_t)

    def inference_mode() -> None:
        with torch.inference_mode():
            net(one_t)

    print("inside: one prediction of the default network (2 x 64 ELU), microseconds")
    print(f"  PyTorch, no_grad        {_us(no_grad):7.1f}")
    print(f"  PyTorch, inference_mode {_us(inference_mode):7.1f}")
    print(f"  NumPy snapshot          {_us(lambda: q_values(weights, one)):7.1f}")
    singles = _us(lambda: [q_values(weights, one) for _ in range(64)], number=100)
    batched = _us(lambda: q_values(weights, batch), number=500)
    print(f"  64 states one at a time {singles:7.1f}; as one batch {batched:7.1f}")
    print("inside: a round's weights message (pickle, then unpickle), microseconds")
    for nodes in (DEFAULT_HYPERPARAMETERS.nodes, 256):
        hp = DEFAULT_HYPERPARAMETERS.model_copy(update={"nodes": nodes})
        snapshot = qnet.snapshot(build_network(hp, 4, seed=0))
        data = pickle.dumps(snapshot, protocol=pickle.HIGHEST_PROTOCOL)
        cost = _us(lambda s=snapshot: pickle.loads(pickle.dumps(s, pickle.HIGHEST_PROTOCOL)), 500)
        print(f"  2 x {nodes:<3} network: {len(data) / 1024:6.1f} KiB, {cost:7.1f}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=2000, help="round trips per latency figure")
    parser.add_argument("--seconds", type=float, default=3.0, help="seconds per load figure")
    parser.add_argument("--port", type=int, default=3395, help="port of the bare server")
    parser.add_argument("--only", choices=["wire", "engine", "inside"], action="append")
    args = parser.parse_args()
    sections = args.only or ["wire", "engine", "inside"]
    if "wire" in sections:
        _wire(args.calls, args.seconds, args.port)
    if "engine" in sections:
        _engine(args.calls, args.seconds)
    if "inside" in sections:
        _inside()
    return 0


if __name__ == "__main__":
    sys.exit(main())
