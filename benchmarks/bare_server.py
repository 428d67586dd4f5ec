"""The floor: a python-socketio server on aiohttp that answers CallLearningEngine and Predict
with a prediction-shaped reply (ack and event, as the engine does) and does nothing else.

    python benchmarks/bare_server.py PORT      # prints "ready" once listening

By default it is python-socketio as anyone would write it. benchmarks/levers.py starts it
with the transport levers the engine may use, one at a time, to measure each:
    --packet orjson    the engine's packets (protocol/codec.py, no scan for binary data)
    --packet msgpack   python-socketio's msgpack serializer (the client must choose it too)
    --event-loop uvloop
"""

import argparse
import asyncio
import contextlib
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import socketio
from aiohttp import web

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


@contextlib.contextmanager
def running(port: int, *flags: str) -> Iterator[str]:
    """This server in a process of its own while the block runs; yields its URL."""
    with started(port, *flags):
        yield f"http://127.0.0.1:{port}"


@contextlib.contextmanager
def started(port: int, *flags: str) -> Iterator[subprocess.Popen]:
    """This server in a process of its own while the block runs; yields the process."""
    process = subprocess.Popen(
        [sys.executable, __file__, str(port), *flags], stdout=subprocess.PIPE, text=True
    )
    try:
        if process.stdout.readline().strip() != "ready":
            raise RuntimeError(f"the bare server on port {port} did not start")
        yield process
    finally:
        process.terminate()
        process.wait()
        process.stdout.close()


def _serializer(packet: str):
    if packet == "orjson":
        from server.serving.app import EnginePacket

        return EnginePacket
    return {"json": "default", "msgpack": "msgpack"}[packet]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("port", type=int)
    parser.add_argument("--packet", choices=["json", "orjson", "msgpack"], default="json")
    parser.add_argument("--event-loop", choices=["asyncio", "uvloop"], default="asyncio")
    args = parser.parse_args()
    sio = socketio.AsyncServer(async_mode="aiohttp", serializer=_serializer(args.packet))
    app = web.Application()
    sio.attach(app)

    @sio.on("CallLearningEngine")
    @sio.on("Predict")
    async def call(sid, data):
        reply = {
            "Agent": data.get("Agent"),
            "Action": 1,
            "QValues": [0.0] * 8,
            "Explored": False,
            "ModelVersion": 0,
            "Step": 0,
            "PendingRounds": 0,
        }
        await sio.emit("ReceivePrediction", reply, to=sid)
        return reply

    def ready(*_args) -> None:
        print("ready", flush=True)

    if args.event_loop == "uvloop":
        import uvloop

        asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
    web.run_app(app, host="127.0.0.1", port=args.port, print=ready, access_log=None)


if __name__ == "__main__":
    main()
