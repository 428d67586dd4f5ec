"""The floor: a python-socketio server on aiohttp that answers CallLearningEngine with a
prediction-shaped reply (ack and event, as the engine does) and does nothing else.

    python benchmarks/bare_server.py PORT      # prints "ready" once listening
"""

import sys

import socketio
from aiohttp import web


def main(port: int) -> None:
    sio = socketio.AsyncServer(async_mode="aiohttp")
    app = web.Application()
    sio.attach(app)

    @sio.on("CallLearningEngine")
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

    web.run_app(app, host="127.0.0.1", port=port, print=ready, access_log=None)


if __name__ == "__main__":
    main(int(sys.argv[1]))
