"""Learners on Ray (``--ray``) against the engine's own training process, in one run on one
machine: what moving training off the engine costs and gives.

For the engine with its local training process, and joined to a Ray head (started here) with
1 and with 2 learner actors:
  1 game     one game's round trip (p50, p99) while its brain trains, one call after another
  16 games   free-running games, each with its own brain: answered calls/s (each forwards one
             transition to the learners), gradient steps/s, the serving process's CPU, and
             the transitions the engine had to drop because the learners were behind
Then two gateways (engines of one cluster name) with half the games each, driving the same
agents: their calls/s together, and whether both show each brain's Step as the sum.
And the hop itself: one awaited delivery of a batch of N transitions to a learner actor (the
messages framed as on the local pipes), and one collect that finds nothing.

    python benchmarks/scale_out.py                           # about five minutes
    python benchmarks/scale_out.py --calls 300 --seconds 2   # quicker
"""

import argparse
import asyncio
import contextlib
import os
import secrets
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from benchmarks.answer_latency import round_trips, summarise  # noqa: E402
from benchmarks.load import run_load  # noqa: E402
from clients.client import EngineClient  # noqa: E402
from clients.embedded import EmbeddedEngine  # noqa: E402
from server.common.channel import encode  # noqa: E402
from server.common.messages import Add, Create, Transition  # noqa: E402
from server.service.cluster import TOTALS_S  # noqa: E402

GAMES = 16
BATCHES = (1, 64, 1024)  # transitions per delivery, for the hop's cost
HOPS = 50


class RayHead(NamedTuple):
    """A Ray cluster engines may join: its head's address and the file of its auth token."""

    address: str
    token_file: str

    @property
    def flags(self) -> list[str]:
        """An engine's flags to join it."""
        return ["--ray", self.address, "--ray-token-file", self.token_file]


@contextlib.contextmanager
def auth_token() -> Iterator[str]:
    """A new Ray auth token in a file of its own, for one cluster, and Ray told to use it
    (RAY_AUTH_TOKEN_PATH, which Ray reads before ~/.ray/auth_token) while the block runs: a
    cluster this process starts takes it, and so do the processes it starts. Ray 2.61 refuses
    to start or join a cluster without one (token authentication is on by default)."""
    with tempfile.TemporaryDirectory(prefix="neurostudio-ray-") as folder:
        token_file = write_token(Path(folder))
        previous = {name: os.environ.pop(name, None) for name in TOKEN_VARIABLES}
        os.environ["RAY_AUTH_TOKEN_PATH"] = token_file
        try:
            yield token_file
        finally:
            for name, value in previous.items():
                os.environ.pop(name, None)
                if value is not None:
                    os.environ[name] = value


TOKEN_VARIABLES = ("RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH")


def write_token(folder: Path) -> str:
    """A new token for one Ray cluster, as ``ray get-auth-token --generate`` makes it, in a
    file only its owner reads: the file's path."""
    token_file = folder / "auth_token"
    token_file.touch(mode=0o600)
    token_file.write_text(secrets.token_hex(32))
    return str(token_file)


@contextlib.contextmanager
def ray_head() -> Iterator[RayHead]:
    """A Ray cluster of this machine, started in this process with a token of its own, while
    the block runs. Only this cluster is stopped at the end, not others of the machine (as
    ``ray stop`` would)."""
    import ray

    with auth_token() as token_file:
        # A new cluster, even where one runs (or a dead one is remembered) on this machine.
        ray.init(
            address="local", include_dashboard=False, log_to_driver=False, configure_logging=False
        )
        try:
            yield RayHead(ray.get_runtime_context().gcs_address, token_file)
        finally:
            ray.shutdown()


async def _learners_ready(url: str, timeout: float = 180.0) -> None:
    async with EngineClient(url) as client, asyncio.timeout(timeout):
        while not all(t.running for t in (await client.status()).trainers):
            await asyncio.sleep(0.2)


async def _dropped(url: str, prefix: str) -> int:
    async with EngineClient(url) as client:
        status = await client.status()
    return sum(b.transitions_dropped for b in status.brains if b.agent.startswith(prefix))


def _engine_row(name: str, flags: list[str], calls: int, seconds: float) -> dict:
    with EmbeddedEngine(flags, timeout=180) as engine:
        asyncio.run(_learners_ready(engine.url))
        one = summarise([asyncio.run(round_trips(engine.url, calls, False))])
        prefix = f"scale-{len(flags)}"
        many = run_load(engine.url, prefix, GAMES, seconds, None, [engine.process.pid])
        dropped = asyncio.run(_dropped(engine.url, prefix))
    if "--cluster-name" in flags:
        end_actors(flags[flags.index("--cluster-name") + 1])
    return {"name": name, "one": one, "many": many, "dropped": dropped}


def end_actors(namespace: str) -> None:
    """End the learner actors of a cluster name: they outlive its engines (detached) and
    keep the CPUs they reserved, which the next row's actors need. From a driver of the
    cluster (``ray_head``)."""
    import ray

    for actor in ray.util.list_named_actors(all_namespaces=True):
        if actor["namespace"] == namespace:
            ray.kill(ray.get_actor(actor["name"], namespace=namespace))


async def _steps(url: str, prefix: str) -> dict[str, int]:
    async with EngineClient(url) as client:
        status = await client.status()
    return {b.agent: b.step for b in status.brains if b.agent.startswith(prefix + "-")}


def _shared_row(head: RayHead, seconds: float) -> dict:
    """Two gateways of one cluster name, half the games on each, driving the same agents:
    the calls/s of both together, and whether each brain's Step, as both show it once the
    games have stopped, is the sum of what both stored."""
    flags = [*head.flags, "--cluster-name", "scale-shared", "--learners", "1"]
    prefix = "shared"
    with EmbeddedEngine(flags, timeout=180) as a, EmbeddedEngine(flags, timeout=180) as b:
        for engine in (a, b):
            asyncio.run(_learners_ready(engine.url))
        with ThreadPoolExecutor(2) as pool:
            loads = [
                pool.submit(run_load, e.url, prefix, GAMES // 2, seconds, None, [e.process.pid])
                for e in (a, b)
            ]
            many = [load.result() for load in loads]
        time.sleep(2 * TOTALS_S)  # the gateways hear each other's last transitions
        on_a, on_b = asyncio.run(_steps(a.url, prefix)), asyncio.run(_steps(b.url, prefix))
    end_actors("scale-shared")
    return {
        "calls_s": sum(m["calls_s"] for m in many),
        "steps_s": max(m["steps_s"] for m in many),  # the brains' own: both see every round
        "agree": sum(on_a[agent] == on_b.get(agent) for agent in on_a),
        "brains": len(on_a),
        "step_total": sum(on_a.values()),
    }


def _hops() -> dict[str, float]:
    """Median ms of an awaited deliver per batch size, and of an empty collect, from this
    process (a driver of the cluster ``ray_head`` started)."""
    import ray

    from protocol.hyperparameters import DEFAULT_HYPERPARAMETERS
    from server.service.cluster import LearnerHost

    host = ray.remote(LearnerHost).remote("cpu", 1)
    try:
        ray.get(host.collect.remote("bench", 0.0))  # warmed up
        hp = DEFAULT_HYPERPARAMETERS.to_wire()
        ray.get(host.deliver.remote("bench", encode([Create("hop", 1, hp, 4, 0)])))
        obs = np.zeros(4, np.float32)
        add = Add("hop", 1, Transition(obs, 0, 1, 0.0, obs, False).packed())
        figures = {}
        for n in BATCHES:
            frame = encode([add] * n)
            times = []
            for _ in range(HOPS):
                started = time.perf_counter()
                ray.get(host.deliver.remote("bench", frame))
                times.append(time.perf_counter() - started)
            figures[f"deliver {n} ({len(frame)} B)"] = statistics.median(times) * 1000
        times = []
        for _ in range(HOPS):
            started = time.perf_counter()
            ray.get(host.collect.remote("nobody", 0.0))
            times.append(time.perf_counter() - started)
        figures["empty collect"] = statistics.median(times) * 1000
        return figures
    finally:
        ray.kill(host)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=1000, help="one game's round trips")
    parser.add_argument("--seconds", type=float, default=5.0, help="the 16 games' run")
    args = parser.parse_args()
    with ray_head() as head:
        rows = [
            _engine_row("local training process", [], args.calls, args.seconds),
            _engine_row(
                "Ray, 1 learner actor",
                [*head.flags, "--cluster-name", "scale-1", "--learners", "1"],
                args.calls,
                args.seconds,
            ),
            _engine_row(
                "Ray, 2 learner actors",
                [*head.flags, "--cluster-name", "scale-2", "--learners", "2"],
                args.calls,
                args.seconds,
            ),
        ]
        shared = _shared_row(head, args.seconds)
        hops = _hops()
    print(f"one game ({args.calls} calls) and {GAMES} free-running games ({args.seconds:g} s)")
    print(
        "learners                | 1 game p50 ms | p99 ms | rounds/s | 16 games calls/s | "
        "grad steps/s | serving CPU % | dropped"
    )
    for row in rows:
        one, many = row["one"], row["many"]
        print(
            f"{row['name']:<23} | {one['p50']:13.3f} | {one['p99']:6.3f} | {one['rounds']:8.0f} "
            f"| {many['calls_s']:16.0f} | {many['steps_s']:12.0f} | {many['cpu']:13.0f} | "
            f"{row['dropped']}"
        )
    print(
        f"2 gateways, 1 learner actor, {GAMES // 2} games on each driving the same "
        f"{GAMES // 2} agents: {shared['calls_s']:.0f} calls/s together, "
        f"{shared['steps_s']:.0f} grad steps/s; Step the same on both gateways for "
        f"{shared['agree']} of {shared['brains']} brains ({shared['step_total']} in all)"
    )
    print("a hop to a learner actor (median of", HOPS, "awaited calls, ms):")
    for name, ms in hops.items():
        print(f"  {name:<28} {ms:7.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
