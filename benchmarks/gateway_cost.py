"""What one call costs the engine's serving process, in CPU, against a bare python-socketio
server (``benchmarks/bare_server.py``: it answers CallLearningEngine and Predict with a reply of
the same shape, and does nothing else) under the same load, in one run.

16 free-running games (connections in a process of their own, the next call as soon as the
answer is back), each driving its own agent with blueprint-style messages: every
hyperparameter in every CallLearningEngine, as an Unreal blueprint sends them. The figure is
CPU seconds of the serving process (utime + stime from /proc, the engine's training process
not counted) per answered call, and beside it the games' median round trip (the games'
process shares the cores, so part of that is theirs). The bare server and the engine are
measured in alternating slices, so that the machine's drift falls on both; medians over the
slices, and the ratios.
The engine is measured twice: with its default answers (the ack and the event, as the bare
server sends them) and for clients that connect with ``Answers: "ack"`` (the ack alone).
Training is kept out of the way (``LearningStarts`` above what a run sends): on 2 cores its
process would take the core the games need. What the engine does for a call still counts in
full: validation, the answer, the transition sent to the training process.

    python benchmarks/gateway_cost.py                         # 5 slices of 4 s each
    python benchmarks/gateway_cost.py --slices 1 --seconds 1  # smoke test
"""

import argparse
import asyncio
import multiprocessing as mp
import random
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import bare_server  # noqa: E402
from benchmarks.load import _cpu_seconds  # noqa: E402
from clients.client import hyperparameter_payload  # noqa: E402
from clients.embedded import EmbeddedEngine  # noqa: E402
from protocol.hyperparameters import DEFAULT_HYPERPARAMETERS  # noqa: E402

GAMES = 16
EVENTS = ("CallLearningEngine", "Predict")
# Every hyperparameter, each call; no round trains in a run (a run sends far fewer).
BLUEPRINT = hyperparameter_payload(DEFAULT_HYPERPARAMETERS, LearningStarts=10_000_000)


def _payload(event: str, agent: str, rng: random.Random, last: int, lights: str) -> dict:
    observations = "".join(rng.choice("01") for _ in range(3)) + "1"
    if event == "Predict":
        return {"Agent": agent, "LastAction": last, "Observations": observations}
    return {
        "Agent": agent,
        "LastAction": last,
        "ActionSelected": rng.randint(1, DEFAULT_HYPERPARAMETERS.max_actions),
        "Reward": float(rng.random() < 0.1),
        "Observations": observations,
        "PreviousObservations": lights,
        **BLUEPRINT,
    }


async def _game(url: str, agent: str, event: str, auth: dict | None, phase: dict) -> list[float]:
    import socketio

    client = socketio.AsyncClient(reconnection=False)
    await client.connect(url, transports=["websocket"], auth=auth)
    rng = random.Random(agent)
    # The brain exists before the slice starts (its creation is not a call's steady cost).
    first = _payload("CallLearningEngine", agent, rng, 0, "1011")
    await client.call("CallLearningEngine", first, timeout=30)
    phase["connected"] += 1
    round_trips, last, lights = [], 1, first["Observations"]
    while phase["now"] != "stop":
        payload = _payload(event, agent, rng, last, lights)
        sent = time.perf_counter()
        await client.call(event, payload, timeout=30)
        if phase["now"] == "count":
            round_trips.append(time.perf_counter() - sent)
        last, lights = payload.get("ActionSelected", last), payload["Observations"]
    await client.disconnect()
    return round_trips


def _games_main(url: str, prefix: str, event: str, auth: dict | None, commands, results) -> None:
    """The games' process: all connected, then the calls answered between "count" and
    "stop" and their median round trip (free-running before, so the servers are warm when
    counting starts)."""

    async def run() -> None:
        phase = {"now": "warm", "connected": 0}
        games = [
            asyncio.create_task(_game(url, f"{prefix}-{i}", event, auth, phase))
            for i in range(GAMES)
        ]
        while phase["connected"] < GAMES:
            await asyncio.sleep(0.05)
        results.put("connected")
        loop = asyncio.get_running_loop()
        for step in ("count", "stop"):
            assert await loop.run_in_executor(None, commands.get) == step
            phase["now"] = step
        round_trips = [t for game in await asyncio.gather(*games) for t in game]
        results.put((len(round_trips), statistics.median(round_trips)))

    asyncio.run(run())


def cpu_per_call(url: str, pid: int, prefix: str, event: str, seconds: float, auth: dict | None):
    """One slice: (CPU µs of process ``pid`` per answered call, answered calls/s, the calls'
    median round trip in ms)."""
    context = mp.get_context("spawn")
    commands, results = context.Queue(), context.Queue()
    games = context.Process(
        target=_games_main, args=(url, prefix, event, auth, commands, results), daemon=True
    )
    games.start()
    assert results.get(timeout=120) == "connected"
    time.sleep(0.5)  # warm
    before, started = _cpu_seconds([pid]), time.perf_counter()
    commands.put("count")
    time.sleep(seconds)
    spent, elapsed = _cpu_seconds([pid]) - before, time.perf_counter() - started
    commands.put("stop")
    calls, round_trip = results.get(timeout=60)
    games.join(10)
    return spent / calls * 1e6, calls / elapsed, round_trip * 1e3


SERVERS = {
    "bare server": None,
    "engine": None,  # the default answers: ack and event, as the bare server sends
    'engine, Answers "ack"': {"Answers": "ack"},  # the ack alone (a client that uses acks)
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--slices", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--port", type=int, default=3398, help="port of the bare server")
    args = parser.parse_args()
    figures: dict[tuple[str, str], list[tuple[float, float]]] = {}
    with bare_server.started(args.port) as bare, EmbeddedEngine() as engine:
        where = {"bare server": (f"http://127.0.0.1:{args.port}", bare.pid)}
        for name in SERVERS:
            where.setdefault(name, (engine.url, engine.process.pid))
        for k in range(args.slices):
            for event in EVENTS:
                for n, (name, auth) in enumerate(SERVERS.items()):
                    url, pid = where[name]
                    prefix = f"g{k}{event[0]}{n}"
                    slice_ = cpu_per_call(url, pid, prefix, event, args.seconds, auth)
                    figures.setdefault((event, name), []).append(slice_)
    print(
        f"CPU of the serving process per answered call, {GAMES} free-running games, "
        f"{args.slices} alternating slices of {args.seconds:g} s each (medians; ratio: of "
        "the slices' ratios to the bare server's slice beside them; p50: the games' median "
        "round trip)"
    )
    print("event              | server                | µs/call | ratio | calls/s | p50 ms | ratio")
    for event in EVENTS:
        bare = figures[(event, "bare server")]
        for name in SERVERS:
            ours = figures[(event, name)]
            ratios = [o[0] / b[0] for o, b in zip(ours, bare, strict=True)]
            p50_ratios = [o[2] / b[2] for o, b in zip(ours, bare, strict=True)]
            print(
                f"{event:<18} | {name:<21} | {statistics.median(o[0] for o in ours):7.0f} | "
                f"{statistics.median(ratios):5.2f} | {statistics.median(o[1] for o in ours):7.0f}"
                f" | {statistics.median(o[2] for o in ours):6.2f} | "
                f"{statistics.median(p50_ratios):5.2f}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
