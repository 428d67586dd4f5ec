"""Churn, faults and soak on loopback: many connections that come and go, a flood, a client that
never reads, and the engine restarted under them. Bounded in connections and time.

  - ``--connections`` games connect, send transitions for one of ``--agents`` brains (each
    call acked), and after a random handful disconnect, a third of the time in the middle of
    a call, then connect again, for ``--seconds``;
  - one client floods without waiting for answers (refused past MaxEventsPerSecond);
  - one long-polling client sends and never reads (cut off at MaxQueuedPackets);
  - with ``--restart``, the engine is stopped (SIGTERM) half way and started again on the same
    port and state folder; the games reconnect.

At the end, with every game gone: each brain's Step must count at least every transition
acknowledged to a game (a clean stop saves them all); the engine's own process must hold no
more tasks, open files or connections than after its warm-up, and its memory must be flat
(within ``--memory-tolerance`` of the first sample taken once every brain's buffer is full).
Prints the figures and a verdict line.

    python benchmarks/soak.py --connections 200 --seconds 60 --restart

What things cost, one case at a time (``--engine-root DIR`` runs another checkout's engine,
today's code say, for the figures before and after):

    python benchmarks/soak.py --case status-flood --brains 1024 --seconds 10
    python benchmarks/soak.py --case deaf-status --brains 1024 --seconds 20
    python benchmarks/soak.py --case disk-churn --brains 200 --max-state-bytes 2MB

  - status-flood: a game's answer latency (the loop lag it sees) p50/p99 with 1024 brains,
    alone and while one connection asks for the whole status as fast as it is answered;
  - deaf-status: the engine's memory while a long-polling client asks for status and never
    reads, and what it had queued when it was cut (the case stops at 1 GiB of growth);
  - disk-churn: brains that pass through --max-brains 16 one name each, each evicted to disk:
    the state folder's bytes, under --max-state-bytes with --evict-saved-brains.
"""

import argparse
import asyncio
import itertools
import json
import random
import socket
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import socketio  # noqa: E402

from clients.embedded import EmbeddedEngine  # noqa: E402

BUFFER = 64  # small buffers: every brain is full early, so memory can be seen to be flat
SETTLE_S = 3.0  # after the warm-up and a restart
# python-engineio keeps a closed connection's ping timer (and with it the connection's
# objects) until its next ping would have been due: up to its ping interval, 25 s. So the
# engine's memory follows the churn of the last 25 s, and is flat from then on; and the leak
# checks wait that long after the games leave.
PING_INTERVAL_S = 25.0
# Tasks and files that come and go whatever the churn (an autosave in progress, the status
# call that counts them): a leak grows with the sessions, thousands of them here.
TRANSIENT = 3
RAMP_S = PING_INTERVAL_S + 5.0


def call(agent: str, step: int) -> dict:
    return {
        "Agent": agent,
        "LastAction": step % 8,
        "ActionSelected": step % 8 + 1,
        "Reward": float(step % 5 == 0),
        "Observations": f"{step % 2}{(step // 2) % 2}11",
        "PreviousObservations": "1011",
        "MaxActions": 8,
        "BatchSize": 16,
        "BufferSize": BUFFER,
        "Epochs": 1,
    }


class Counts:
    def __init__(self):
        self.acked: Counter[str] = Counter()
        self.sent = self.cut_mid_call = self.sessions = self.failures = 0


async def game(url_of, index: int, agents: int, until: float, counts: Counts, rng) -> None:
    """Connect, call, leave (sometimes mid-call), again, until ``until``."""
    agent = f"soak-{index % agents}"
    while time.monotonic() < until:
        client = socketio.AsyncClient(reconnection=False)
        try:
            await client.connect(url_of(), transports=["websocket"], wait_timeout=5)
        except (socketio.exceptions.ConnectionError, OSError):
            await asyncio.sleep(0.2)  # the engine is restarting
            continue
        counts.sessions += 1
        pending = None
        try:
            for _ in range(rng.randint(1, 20)):
                counts.sent += 1
                pending = asyncio.ensure_future(
                    client.call("CallLearningEngine", call(agent, counts.sent), timeout=10)
                )
                if rng.random() < 0.02:  # leave in the middle of a call
                    await asyncio.sleep(rng.random() * 0.002)
                    counts.cut_mid_call += 1
                    break
                ack = await pending
                if "Errors" in ack:
                    counts.failures += 1
                else:
                    counts.acked[agent] += 1
                await asyncio.sleep(rng.random() * 0.02)
        except (socketio.exceptions.TimeoutError, socketio.exceptions.BadNamespaceError):
            pass  # the engine went away mid-call: not acked, not counted
        finally:
            await client.disconnect()
            if pending is not None and not pending.done():
                pending.cancel()


async def flooder(url_of, until: float) -> int:
    """Emit as fast as the socket takes it; returns the ReceiveErrors heard."""
    heard = 0
    while time.monotonic() < until:
        client = socketio.AsyncClient(reconnection=False)

        def count(_):
            nonlocal heard
            heard += 1

        client.on("ReceiveError", count)
        try:
            await client.connect(url_of(), transports=["websocket"], wait_timeout=5)
            while time.monotonic() < until and client.connected:
                await client.emit("CallLearningEngine", {})  # cheap to refuse
                await asyncio.sleep(0)
        except (socketio.exceptions.ConnectionError, OSError):
            await asyncio.sleep(0.2)
        finally:
            await client.disconnect()
    return heard


def deaf_client(url: str, posts: int = 2000, until: float = float("inf")) -> None:
    """A long-polling client that sends and never reads, until the engine cuts it off (or
    ``posts`` POSTs, or ``until``)."""
    base = f"{url}/socket.io/?EIO=4&transport=polling"
    with urllib.request.urlopen(base, timeout=10) as response:
        sid = json.loads(response.read().decode()[1:])["sid"]
    event = "42" + json.dumps(["GetStatus", {}])
    bodies = itertools.chain(["40"], itertools.repeat("\x1e".join([event] * 10), posts))
    for body in bodies:
        if time.monotonic() > until:
            return
        request = urllib.request.Request(f"{base}&sid={sid}", data=body.encode())
        try:
            urllib.request.urlopen(request, timeout=10).read()
        except OSError:  # its session is gone (HTTP 400), or the engine is restarting
            return


async def status(url: str) -> dict:
    client = socketio.AsyncClient(reconnection=False)
    await client.connect(url, transports=["websocket"], wait_timeout=10)
    try:
        return await client.call("GetStatus", {}, timeout=10)
    finally:
        await client.disconnect()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def soak(args) -> dict:
    port = free_port()
    state = tempfile.TemporaryDirectory(prefix="soak-")
    engine_args = ["--port", str(port), "--state-dir", state.name]
    engine_args += ["--max-events-per-second", str(args.events_per_second)]
    engine_args += ["--max-queued-packets", "500"]  # the deaf client is cut off soon
    said: list[str] = []  # what every engine of the run logged
    failures: list[str] = []  # and what of it told of a failure
    engine = EmbeddedEngine(engine_args)
    await asyncio.to_thread(engine.start)
    url = engine.url
    rng = random.Random(args.seed)
    counts = Counts()
    try:
        # Warm up: every brain exists and its buffer is full; then the baseline.
        warm = socketio.AsyncClient(reconnection=False)
        await warm.connect(url, transports=["websocket"])
        for step in range(BUFFER + 1):
            for agent in range(args.agents):
                ack = await warm.call("CallLearningEngine", call(f"soak-{agent}", step))
                counts.acked[f"soak-{agent}"] += 1
                assert "Errors" not in ack, ack
        await warm.disconnect()
        await asyncio.sleep(SETTLE_S)
        before = await status(url)
        started = time.monotonic()
        until = started + args.seconds
        jobs = [
            asyncio.create_task(game(lambda: url, i, args.agents, until, counts, rng))
            for i in range(args.connections)
        ]
        flood = asyncio.create_task(flooder(lambda: url, until))
        deaf = asyncio.create_task(asyncio.to_thread(deaf_client, url))
        memory: list[int] = []  # RSS once the churn has ramped up (RAMP_S)
        restarted, restarted_at = False, 0.0
        while time.monotonic() < until:
            await asyncio.sleep(min(2.0, max(0.0, until - time.monotonic())))
            if args.restart and not restarted and time.monotonic() > started + args.seconds / 2:
                assert await asyncio.to_thread(engine.stop) == 0, "".join(engine.output[-20:])
                said += engine.output
                failures += engine.failures()
                engine = EmbeddedEngine(engine_args)
                await asyncio.to_thread(engine.start)
                restarted, memory, restarted_at = True, [], time.monotonic()
                await asyncio.sleep(SETTLE_S)  # the restarted engine takes its brains back
            ramped = time.monotonic() > (restarted_at if restarted else started) + RAMP_S
            if ramped and time.monotonic() < until - 1:
                memory.append((await status(url))["Process"]["ResidentBytes"])
        await asyncio.gather(*jobs)
        floods_refused = await flood
        await deaf
        await asyncio.sleep(RAMP_S)  # the closed connections' ping timers end
        after = await status(url)
        said += engine.output
        failures += engine.failures()
        deaf_cut = any("does not read" in line for line in said)
    finally:
        await asyncio.to_thread(engine.stop)
        state.cleanup()
    steps = {b["Agent"]: b["Step"] for b in after["Brains"]}
    short = {a: (steps.get(a, 0), n) for a, n in counts.acked.items() if steps.get(a, 0) < n}
    growth = (memory[-1] - memory[0]) / memory[0] if len(memory) >= 2 else None
    return {
        "before": before["Process"],
        "after": after["Process"],
        "connections": after["Connections"],
        "brains": len(after["Brains"]),
        "counts": counts,
        "short": short,
        "growth": growth,
        "floods_refused": floods_refused,
        "deaf_cut": deaf_cut,
        "failures": failures,
        "restarted": args.restart,
        "memory": memory,
    }


# -- what things cost: a status flood, a deaf client asking for status, disk churn ------------


def engine_at(root: str | None, args: list[str]) -> EmbeddedEngine:
    """An engine of this checkout, or of another (``--engine-root``: today's code, say)."""
    if root is None:
        return EmbeddedEngine(args)
    run = (
        f"import runpy, sys; sys.path.insert(0, {root!r}); "
        "runpy.run_module('server', run_name='__main__')"
    )
    return EmbeddedEngine(args, program=(sys.executable, "-c", run))


def resident_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def folder_bytes(folder: Path) -> int:
    return sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())


async def make_brains(url: str, count: int, prefix: str = "many") -> None:
    client = socketio.AsyncClient(reconnection=False)
    await client.connect(url, transports=["websocket"], wait_timeout=10)
    try:
        for start in range(0, count, 64):  # 64 at a time: within MaxCallsInFlight
            acks = await asyncio.gather(
                *(
                    client.call("CallLearningEngine", call(f"{prefix}-{i}", 1), timeout=60)
                    for i in range(start, min(count, start + 64))
                )
            )
            assert all("Errors" not in ack for ack in acks), acks[0]
    finally:
        await client.disconnect()


async def probe(url: str, until: float, latencies: list[float]) -> None:
    """A game at 100 Hz: each answer's round trip, which the engine's loop lag delays."""
    client = socketio.AsyncClient(reconnection=False)
    await client.connect(url, transports=["websocket"], wait_timeout=10)
    try:
        step = 0
        while time.monotonic() < until:
            step += 1
            sent = time.perf_counter()
            await client.call("CallLearningEngine", call("probe", step), timeout=30)
            latencies.append(time.perf_counter() - sent)
            await asyncio.sleep(0.01)
    finally:
        await client.disconnect()


async def status_flood(url: str, until: float, in_flight: int = 8) -> tuple[int, int]:
    """One connection asking for the engine's whole status as fast as it is answered."""
    client = socketio.AsyncClient(reconnection=False)
    await client.connect(url, transports=["websocket"], wait_timeout=10)
    answered = refused = 0

    async def ask() -> None:
        nonlocal answered, refused
        while time.monotonic() < until:
            ack = await client.call("GetStatus", {}, timeout=60)
            if "Errors" in ack:
                refused += 1
                await asyncio.sleep(0.001)
            else:
                answered += 1

    try:
        await asyncio.gather(*(ask() for _ in range(in_flight)))
    finally:
        await client.disconnect()
    return answered, refused


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))] * 1000 if ordered else 0.0


async def case_status_flood(args) -> None:
    with tempfile.TemporaryDirectory(prefix="soak-") as state:
        flags = ["--state-dir", state, "--autosave-seconds", "0", *args.engine_args.split()]
        engine = engine_at(args.engine_root, flags)
        await asyncio.to_thread(engine.start)
        try:
            await make_brains(engine.url, args.brains)
            # Warm-up, not counted: the probe's own brain, and the training process taking in
            # the brains just made.
            await probe(engine.url, time.monotonic() + 5.0, [])
            for flood in (False, True):
                latencies: list[float] = []
                until = time.monotonic() + args.seconds
                jobs = [probe(engine.url, until, latencies)]
                if flood:
                    jobs.append(status_flood(engine.url, until))
                done = await asyncio.gather(*jobs)
                answered, refused = done[1] if flood else (0, 0)
                beside = "one connection flooding GetStatus" if flood else "no flood"
                print(
                    f"status flood ({args.brains} brains, {beside}): "
                    f"a game's answer p50 {percentile(latencies, 0.5):.1f} ms, p99 "
                    f"{percentile(latencies, 0.99):.1f} ms over {len(latencies)} answers"
                    + (
                        f"; GetStatus answered {answered / args.seconds:.1f}/s, refused "
                        f"{refused / args.seconds:.0f}/s"
                        if flood
                        else ""
                    )
                )
        finally:
            await asyncio.to_thread(engine.stop)


async def case_deaf_status(args) -> None:
    with tempfile.TemporaryDirectory(prefix="soak-") as state:
        flags = ["--state-dir", state, "--autosave-seconds", "0", *args.engine_args.split()]
        engine = engine_at(args.engine_root, flags)
        await asyncio.to_thread(engine.start)
        try:
            await make_brains(engine.url, args.brains)
            pid = engine.process.pid
            start = resident_bytes(pid)
            began = time.monotonic()
            deaf = asyncio.create_task(
                asyncio.to_thread(deaf_client, engine.url, 10**9, began + args.seconds)
            )
            samples = []
            # Today's code would queue ~10 GB before its cut: the case stops at 1 GiB.
            while not deaf.done() and time.monotonic() - began < args.seconds:
                await asyncio.sleep(0.5)
                samples.append(resident_bytes(pid) - start)
                if samples[-1] > 1 << 30:
                    break
            cut = next((line for line in engine.output if "does not read" in line), None)
            peak = max(samples, default=0)
            print(
                f"deaf client asking for status ({args.brains} brains): engine RSS "
                f"{start / 2**20:.0f} MiB, grew at most {peak / 2**20:.0f} MiB over "
                f"{time.monotonic() - began:.1f} s; "
                + (f"cut: {cut.split(': ', 1)[-1].strip()}" if cut else "not cut within the case")
            )
            print("  RSS growth samples (MiB):", " ".join(f"{m / 2**20:.0f}" for m in samples))
        finally:
            await asyncio.to_thread(engine.stop)


async def case_disk_churn(args) -> None:
    with tempfile.TemporaryDirectory(prefix="soak-") as state:
        budget = ["--max-state-bytes", args.max_state_bytes, "--evict-saved-brains"]
        flags = ["--state-dir", state, "--max-brains", "16", "--autosave-seconds", "0"]
        engine = engine_at(args.engine_root, flags + (budget if args.max_state_bytes else []))
        await asyncio.to_thread(engine.start)
        samples = []
        try:
            for index in range(args.brains):  # each name once, from a connection that goes
                client = socketio.AsyncClient(reconnection=False)
                await client.connect(engine.url, transports=["websocket"], wait_timeout=10)
                ack = await client.call("CallLearningEngine", call(f"churn-{index}", 1), timeout=60)
                await client.disconnect()
                assert "Errors" not in ack, ack
                if index % 16 == 0:
                    samples.append(await asyncio.to_thread(folder_bytes, Path(state)))
            samples.append(await asyncio.to_thread(folder_bytes, Path(state)))
            removed = sum("removed saved brain" in line for line in engine.output)
            print(
                f"eviction churn ({args.brains} brains through --max-brains 16, "
                f"--max-state-bytes {args.max_state_bytes or 'none'}): state folder at most "
                f"{max(samples) / 2**20:.2f} MiB, {samples[-1] / 2**20:.2f} MiB at the end; "
                f"saved brains removed: {removed}"
            )
        finally:
            await asyncio.to_thread(engine.stop)


CASES = {
    "status-flood": case_status_flood,
    "deaf-status": case_deaf_status,
    "disk-churn": case_disk_churn,
}


def memory_note(growth: float | None, memory: list[int]) -> str:
    if growth is None:
        return f"memory not judged: the run is shorter than {RAMP_S:.0f} s of churn"
    return f"{growth:+.1%} from {memory[0] / 2**20:.0f} MiB once ramped, {len(memory)} samples"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connections", type=int, default=200)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--agents", type=int, default=20)
    parser.add_argument("--restart", action="store_true")
    parser.add_argument("--memory-tolerance", type=float, default=0.10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--events-per-second",
        type=int,
        default=1000,
        help="the engine's MaxEventsPerSecond: above any one game's rate here, below the flood's",
    )
    parser.add_argument(
        "--case",
        choices=["churn", *CASES],
        default="churn",
        help="churn (the above), or one case of what things cost: status-flood (loop lag "
        "while one connection floods GetStatus), deaf-status (memory while a client that does "
        "not read asks for status), disk-churn (the state folder under eviction churn)",
    )
    parser.add_argument("--brains", type=int, default=1024, help="brains of the cost cases")
    parser.add_argument(
        "--max-state-bytes", default="", help="disk-churn: the engine's --max-state-bytes"
    )
    parser.add_argument(
        "--engine-root", default=None, help="the cost cases: run the engine of this checkout"
    )
    parser.add_argument(
        "--engine-args", default="", help="status-flood, deaf-status: more engine flags"
    )
    args = parser.parse_args()
    if args.case != "churn":
        asyncio.run(CASES[args.case](args))
        return
    r = asyncio.run(soak(args))
    before, after, counts = r["before"], r["after"], r["counts"]
    print(
        f"soak: {args.connections} connections for {args.seconds:g} s"
        f"{' with a restart' if r['restarted'] else ''}: {counts.sessions} sessions, "
        f"{counts.sent} calls, {sum(counts.acked.values())} acked, {counts.cut_mid_call} cut "
        f"mid-call; the flood got {r['floods_refused']} ReceiveErrors; deaf client cut off: "
        f"{r['deaf_cut']}"
    )
    print(
        f"engine process before -> after: tasks {before['Tasks']} -> {after['Tasks']}, open "
        f"files {before['OpenFiles']} -> {after['OpenFiles']}, RSS "
        f"{before['ResidentBytes'] / 2**20:.1f} -> {after['ResidentBytes'] / 2**20:.1f} MiB "
        f"({memory_note(r['growth'], r['memory'])}); connections left {r['connections'] - 1}; "
        f"brains {r['brains']}"
    )
    ok = (
        not r["short"]
        and after["Tasks"] <= before["Tasks"] + TRANSIENT
        and after["OpenFiles"] <= before["OpenFiles"] + TRANSIENT
        and r["connections"] == 1
        and r["brains"] == args.agents
        and (r["growth"] is None or r["growth"] <= args.memory_tolerance)
        and r["deaf_cut"]
        and not r["failures"]
        and counts.failures == 0
    )
    print(
        f"verdict: {'no leaks' if ok else 'LEAK OR LOSS'}; acked transitions missing from "
        f"Step: {r['short'] or 'none'}; refused calls {counts.failures}; internal errors "
        f"{len(r['failures'])}"
    )
    print("RSS samples (MiB):", " ".join(f"{m / 2**20:.0f}" for m in r["memory"]))
    for line in r["failures"][:5]:
        print("  ", line.rstrip())
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
