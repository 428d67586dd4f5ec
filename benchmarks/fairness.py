"""One client cannot hurt another: measured on the real engine, in one run.

    python benchmarks/fairness.py            # about 3 minutes on a 2-core machine
    python benchmarks/fairness.py --quick    # a smoke run

1. Shares: a light brain (the engine's default hyperparameters), alone, then beside a brain
   at the round budget (Epochs 14 x BatchSize 256 x 1.07 M parameters = 3.8e9 of the
   default 4e9); each game keeps its brain's backlog at 4 rounds or more, pausing 2 ms when
   it is, so that the games do not take the trainer's core. Rounds per second of each, and
   the share of the trainer's time each had (the sum of its RoundMs).
   Then SIGTERM to the engine while the heavy brain trains: seconds until it has exited.
2. Restarts: kill -9 of the training process while a game trains its brain: seconds to the
   clients' warning, to the new process's "trains again", and to its first round.
3. The largest brain the default budgets allow (1024 numbers observed, 2 x 992 units, a
   replay buffer at the per-brain budget, rounds at the round budget): its answer latency
   against the default brain's in the same engine, and the engine's resident memory (its
   process and its trainer) against what the budget counts for it.
4. ``--trainers`` 1 against 2: four brains of the Gym benchmarks' size (2 x 256), four
   free-running games: gradient steps per second and answer latency.
"""

import argparse
import asyncio
import os
import signal
import statistics
import sys
import time
import zlib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import socketio  # noqa: E402

from benchmarks.load import engine_processes, rss_mib  # noqa: E402
from clients.embedded import EmbeddedEngine  # noqa: E402
from protocol.hyperparameters import Hyperparameters  # noqa: E402
from protocol.limits import Limits  # noqa: E402
from server.brains import budget  # noqa: E402
from server.learning.dqn.replay import allocated_bytes  # noqa: E402

HEAVY = {"Nodes": 1024, "Layers": 2, "BatchSize": 256, "BufferSize": 256, "Epochs": 14}
GYM_SIZED = {"Nodes": 256, "Layers": 2, "BatchSize": 64, "Epochs": 10}


class Game:
    """One agent's game: a connection, a free-running loop of CallLearningEngine, and what the
    engine tells it (ReceiveLoss, ReceiveLog) with the time it arrived."""

    def __init__(self, url: str, agent: str, hp: dict, width: int = 0):
        self.url, self.agent, self.hp = url, agent, hp
        self.obs: str | list[float] = [0.5] * width if width else "1011"
        self.client = socketio.AsyncClient(reconnection=False)
        self.losses: list[tuple[float, dict]] = []
        self.logs: list[tuple[float, dict]] = []
        self.latencies: list[float] = []
        self.client.on("ReceiveLoss", self._loss)
        self.client.on("ReceiveLog", lambda log: self.logs.append((time.monotonic(), log)))

    def _loss(self, loss: dict) -> None:
        if loss["Agent"] == self.agent:
            self.losses.append((time.monotonic(), loss))

    async def connect(self, warm: int) -> "Game":
        await self.client.connect(self.url, transports=["websocket"])
        for i in range(warm):  # past BatchSize: from here on every call schedules a round
            await self.call(previous=i == 0)
        self.latencies.clear()
        return self

    async def call(self, previous: bool = False) -> dict:
        message = {"Agent": self.agent, "ActionSelected": 1, "Reward": 0.0, **self.hp}
        message["Observations"] = self.obs
        if previous:
            message["PreviousObservations"] = self.obs
        sent = time.perf_counter()
        answer = await self.client.call("CallLearningEngine", message, timeout=60)
        self.latencies.append(time.perf_counter() - sent)
        if "Errors" in answer:
            raise RuntimeError(f"{self.agent}: {answer}")
        return answer

    async def play(self, stop: asyncio.Event, backlog: int | None = None) -> None:
        """Calls back to back; with ``backlog``, a pause of 2 ms whenever that many rounds
        wait already (the brain's training is kept busy without the game taking a core)."""
        while not stop.is_set():
            answer = await self.call()
            if backlog is not None and answer["PendingRounds"] >= backlog:
                await asyncio.sleep(0.002)

    def rounds_since(self, since: float) -> list[dict]:
        return [loss for at, loss in self.losses if at >= since]

    async def status(self) -> dict:
        return await self.client.call("GetStatus", {}, timeout=60)

    async def close(self) -> None:
        await self.client.disconnect()


async def play_for(games: list[Game], seconds: float, backlog: int | None = None) -> float:
    """Every game playing for ``seconds`` (``Game.play``); returns when the window began."""
    stop = asyncio.Event()
    began = time.monotonic()
    tasks = [asyncio.create_task(g.play(stop, backlog)) for g in games]
    await asyncio.sleep(seconds)
    stop.set()
    await asyncio.gather(*tasks)
    return began


def _brain(status: dict, agent: str) -> dict:
    return next(b for b in status["Brains"] if b["Agent"] == agent)


def ms(values: list[float], q: float) -> float:
    return statistics.quantiles(values, n=100)[int(q) - 1] * 1000 if len(values) > 1 else 0.0


async def shares(seconds: float) -> None:
    print("## 1. A light brain alone, and beside a brain at the round budget")
    print()
    print("| run | light rounds/s | heavy rounds/s | light's share of the trainer | heavy's |")
    print("| --- | --- | --- | --- | --- |")
    engine = EmbeddedEngine([])
    engine.start()
    try:
        light = await Game(engine.url, "light", {}).connect(warm=100)
        heavy = await Game(engine.url, "heavy", HEAVY).connect(warm=HEAVY["BatchSize"] + 8)
        # Let the heavy brain's backlog drain first: the light one is to be alone.
        async with asyncio.timeout(120):
            while _brain(await heavy.status(), "heavy")["PendingRounds"]:
                await asyncio.sleep(0.05)
        for label, games in (("alone", [light]), ("beside the heavy brain", [light, heavy])):
            began = await play_for(games, seconds, backlog=4)
            rows = [g.rounds_since(began) for g in (light, heavy)]
            rate = [len(r) / seconds for r in rows]
            share = [sum(loss["RoundMs"] for loss in r) / 1000 / seconds for r in rows]
            heavy_rate = f"{rate[1]:.1f}" if label != "alone" else ""
            heavy_share = f"{share[1]:.0%}" if label != "alone" else ""
            print(f"| {label} | {rate[0]:.0f} | {heavy_rate} | {share[0]:.0%} | {heavy_share} |")
        # SIGTERM while the heavy brain's round is on.
        stop = asyncio.Event()
        busy = asyncio.create_task(heavy.play(stop))
        await asyncio.sleep(0.3)
        asked = time.monotonic()
        engine.process.send_signal(signal.SIGTERM)
        code = await asyncio.to_thread(engine.process.wait, 60)
        took = time.monotonic() - asked
        stop.set()
        busy.cancel()  # its call is left without an answer by the engine's exit
        await asyncio.gather(busy, return_exceptions=True)
        for game in (light, heavy):
            await game.client.eio.disconnect(abort=True)
        print()
        print(f"SIGTERM while the heavy brain trains: exit code {code} after {took:.2f} s")
    finally:
        engine.stop()
    print()


async def restarts(kills: int) -> None:
    print("## 2. kill -9 of the training process while a game trains")
    print()
    print("Each kill on an engine of its own, its trainer up for a few seconds: a trainer that")
    print("keeps dying within 30 s of its start is restarted after 1, 2, 4 ... 30 s instead.")
    print()
    print("| kill | to the warning | to 'trains again' | to the first round after |")
    print("| --- | --- | --- | --- |")
    firsts = []
    for kill in range(1, kills + 1):
        engine = EmbeddedEngine([])
        engine.start()
        try:
            game = await Game(engine.url, "survivor", {}).connect(warm=100)
            stop = asyncio.Event()
            playing = asyncio.create_task(game.play(stop))
            await asyncio.sleep(1.0)  # training all along
            pid = (await game.status())["Trainers"][0]["Pid"]
            killed = time.monotonic()
            os.kill(pid, signal.SIGKILL)
            warned = await _log_after(game, killed, "was lost")
            back = await _log_after(game, killed, "trains again")
            first = await _round_after(game, back)
            firsts.append(first - killed)
            print(
                f"| {kill} | {warned - killed:.3f} s | {back - killed:.2f} s | "
                f"{first - killed:.2f} s |"
            )
            stop.set()
            await playing
            await game.close()
        finally:
            engine.stop()
    print()
    median = statistics.median(firsts)
    print(f"median time from trainer death to the first round after: {median:.2f} s")
    print()


async def _log_after(game: Game, since: float, text: str, timeout: float = 120) -> float:
    async with asyncio.timeout(timeout):
        while True:
            for at, log in game.logs:
                if at >= since and text in log["Message"]:
                    return at
            await asyncio.sleep(0.005)


async def _round_after(game: Game, since: float, timeout: float = 120) -> float:
    async with asyncio.timeout(timeout):
        while not game.rounds_since(since):
            await asyncio.sleep(0.005)
    return next(at for at, _ in game.losses if at >= since)


def largest_brain(limits: Limits, width: int) -> dict:
    """The largest brain of two layers the default budgets allow for ``width`` numbers."""
    hp = Hyperparameters(layers=2, max_actions=8, action_encoding="onehot")
    nodes = max(
        n
        for n in range(1, limits.max_nodes + 1)
        if budget.parameter_count(hp.model_copy(update={"nodes": n}), width)
        <= limits.max_parameters
    )
    parameters = budget.parameter_count(hp.model_copy(update={"nodes": nodes}), width)
    buffer = max(
        b
        for b in range(1000, limits.max_buffer_size + 1, 1000)
        if allocated_bytes(b, width) <= limits.max_replay_bytes
    )
    batch = 64
    epochs = min(limits.max_epochs, limits.max_round_cost // (batch * parameters))
    return {"Nodes": nodes, "Layers": 2, "BufferSize": buffer, "BatchSize": batch, "Epochs": epochs}


async def largest(seconds: float, fill: int) -> None:
    width = 1024
    hp = largest_brain(Limits(), width)
    print("## 3. The largest brain the default budgets allow")
    print()
    print(f"Observations of {width} numbers, {hp}.")
    print()
    engine = EmbeddedEngine([])
    engine.start()
    try:
        pids = engine_processes(engine.process.pid)
        before = rss_mib(pids)
        small = await Game(engine.url, "default", {}).connect(warm=100)
        big = await Game(engine.url, "largest", hp, width=width).connect(warm=fill)
        print("| brain (its game alone, calls back to back) | answer p50 | answer p99 | rounds |")
        print("| --- | --- | --- | --- |")
        for game in (small, big):  # one after the other: each game's own latency
            game.losses.clear()
            await play_for([game], seconds / 2)
            p50, p99 = ms(game.latencies, 50), ms(game.latencies, 99)
            print(f"| {game.agent} | {p50:.2f} ms | {p99:.2f} ms | {len(game.losses)} |")
        brain = _brain(await big.status(), "largest")
        after = rss_mib(engine_processes(engine.process.pid))
        for game in (small, big):
            await game.close()
        print()
        print(
            f"parameters {budget.parameter_count(Hyperparameters.model_validate(hp), width):,}; "
            f"buffer holding {brain['BufferFill']:,} of {hp['BufferSize']:,}; the budget counts "
            f"{brain['MemoryBytes'] / 2**20:.0f} MiB for it (its buffer full); the engine and "
            f"its trainer grew from {before:.0f} to {after:.0f} MiB resident"
        )
    finally:
        engine.stop()
    print()


def placed(count: int, trainers: int, prefix: str) -> list[str]:
    """Names that the engine places evenly on ``trainers`` processes (by crc32, as it does)."""
    names, k = [], 0
    while len(names) < count:
        name = f"{prefix}{k}"
        if zlib.crc32(name.encode()) % trainers == len(names) % trainers:
            names.append(name)
        k += 1
    return names


async def trainer_counts(seconds: float) -> None:
    print("## 4. --trainers 1 against 2: four brains of 2 x 256, four free-running games")
    print()
    print("| --trainers | gradient steps/s | rounds/s | answer p50 | answer p99 |")
    print("| --- | --- | --- | --- | --- |")
    for count in (1, 2):
        engine = EmbeddedEngine(["--trainers", str(count)])
        engine.start()
        try:
            games = [
                await Game(engine.url, name, GYM_SIZED).connect(warm=80)
                for name in placed(4, 2, "gym")
            ]
            began = await play_for(games, seconds)
            rounds = [loss for g in games for loss in g.rounds_since(began)]
            steps = sum(loss["Epochs"] for loss in rounds)
            latencies = [t for g in games for t in g.latencies]
            print(
                f"| {count} | {steps / seconds:.0f} | {len(rounds) / seconds:.0f} | "
                f"{ms(latencies, 50):.2f} ms | {ms(latencies, 99):.2f} ms |"
            )
            for game in games:
                await game.close()
        finally:
            engine.stop()
    print()


async def main_async(args: argparse.Namespace) -> None:
    print(f"fairness.py on {os.cpu_count()} cores, {args.seconds:g} s per window")
    print()
    await shares(args.seconds)
    await restarts(args.kills)
    await largest(args.seconds, args.fill)
    await trainer_counts(args.seconds)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="each measured window")
    parser.add_argument("--kills", type=int, default=3, help="trainer deaths to time")
    parser.add_argument("--fill", type=int, default=2000, help="transitions into the largest")
    parser.add_argument("--quick", action="store_true", help="a smoke run: 1 s windows")
    args = parser.parse_args()
    if args.quick:
        args.seconds, args.kills, args.fill = 1.0, 1, 100
    asyncio.run(main_async(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
