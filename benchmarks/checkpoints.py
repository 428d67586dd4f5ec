"""What keeping brains costs: answers while autosave writes every second, the checkpoint of a
brain of 100k transitions, a restart's resume, a stop that must save, and the write of a
buffer at the budget's 1 GiB. One run.

    python benchmarks/checkpoints.py                  # about 3 minutes on a 2-core machine
    python benchmarks/checkpoints.py --transitions 5000 --calls 300    # a smoke run

A brain of the default hyperparameters with BufferSize 100000 is filled over Socket.IO with
100k transitions, on two engines: one with --autosave-seconds 1, one with autosave off. Then
each answers CALLS sequential CallLearningEngine round trips while the brain trains (every
call schedules a round); the rows alternate between the engines, medians of REPEATS.
"""

import argparse
import asyncio
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import socketio  # noqa: E402

from clients.embedded import EmbeddedEngine  # noqa: E402
from server.storage import checkpoints  # noqa: E402

AGENT = "kept"
HP = {"BufferSize": 100_000}


def message() -> dict:
    """A transition that says where it starts: the games are NPCs (connections) of their own,
    and each one's first call stores one too (protocol 1.2 Instance)."""
    return {
        "Agent": AGENT,
        "ActionSelected": 3,
        "Reward": 0.0,
        "Observations": "1011",
        "PreviousObservations": "1011",
        **HP,
    }


async def connect(url: str) -> socketio.AsyncClient:
    client = socketio.AsyncClient(reconnection=False)
    await client.connect(url, transports=["websocket"])
    return client


async def fill(url: str, count: int) -> None:
    """``count`` transitions, eight games at a time."""
    clients = [await connect(url) for _ in range(8)]
    await clients[0].call("CallLearningEngine", message())

    async def game(client: socketio.AsyncClient, calls: int) -> None:
        for _ in range(calls):
            await client.call("CallLearningEngine", message(), timeout=60)

    await asyncio.gather(*(game(c, (count - 1) // 8) for c in clients))
    for client in clients:
        await client.disconnect()


async def round_trips(url: str, calls: int) -> list[float]:
    client = await connect(url)
    times = []
    for _ in range(calls):
        sent = time.perf_counter()
        await client.call("CallLearningEngine", message(), timeout=60)
        times.append(time.perf_counter() - sent)
    await client.disconnect()
    return times


async def status(url: str) -> dict:
    client = await connect(url)
    answer = await client.call("GetStatus", {"Agent": AGENT}, timeout=60)
    await client.disconnect()
    return answer["Brains"][0]


async def timed(url: str, event: str) -> tuple[float, dict]:
    client = await connect(url)
    started = time.perf_counter()
    answer = await client.call(event, {"Agent": AGENT}, timeout=120)
    took = time.perf_counter() - started
    await client.disconnect()
    return took, answer


def quantiles(times: list[float]) -> tuple[float, float, float]:
    ordered = sorted(times)
    return (
        statistics.median(ordered) * 1000,
        ordered[int(0.99 * len(ordered))] * 1000,
        ordered[-1] * 1000,
    )


async def main_async(args: argparse.Namespace) -> None:
    print(f"checkpoints.py: a brain of {args.transitions:,} transitions (BufferSize 100000)")
    print()
    with tempfile.TemporaryDirectory() as saving, tempfile.TemporaryDirectory() as quiet:
        autosaving = EmbeddedEngine(["--state-dir", saving, "--autosave-seconds", "1"])
        not_saving = EmbeddedEngine(["--state-dir", quiet, "--autosave-seconds", "0"])
        engines = {"autosave every 1 s": autosaving, "autosave off": not_saving}
        try:
            for engine in engines.values():
                engine.start()
                await fill(engine.url, args.transitions)
            rows: dict[str, list] = {label: [] for label in engines}
            for _ in range(args.repeats):  # alternating, so that the machine's moods fall on both
                for label, engine in engines.items():
                    rows[label].append(quantiles(await round_trips(engine.url, args.calls)))
            print("| engine | answer p50 | answer p99 | max |")
            print("| --- | --- | --- | --- |")
            for label, runs in rows.items():
                p50, p99, top = (statistics.median(column) for column in zip(*runs, strict=True))
                print(f"| {label} | {p50:.3f} ms | {p99:.3f} ms | {top:.2f} ms |")
            print()
            save_s, saved = await timed(not_saving.url, "SaveBrain")
            checkpoint = checkpoints.newest(checkpoints.folder_for(Path(quiet), AGENT))
            sizes = {p.name: p.stat().st_size for p in checkpoint.iterdir()}
            brain = await status(not_saving.url)
            print(
                f"SaveBrain: {save_s:.2f} s for {sum(sizes.values()) / 2**20:.1f} MiB "
                f"({', '.join(f'{n} {b / 2**20:.1f} MiB' for n, b in sizes.items())}), "
                f"buffer {brain['BufferFill']:,} transitions"
            )
            load_s, _ = await timed(not_saving.url, "LoadBrain")
            print(f"LoadBrain: {load_s * 1000:.1f} ms")
            # A stop with the brain changed since its checkpoint: it saves it as it goes.
            await round_trips(not_saving.url, 50)
            asked = time.monotonic()
            not_saving.process.send_signal(signal.SIGTERM)
            code = await asyncio.to_thread(not_saving.process.wait, 60)
            print(
                f"SIGTERM with that brain unsaved: exit code {code} after "
                f"{time.monotonic() - asked:.2f} s"
            )
            resumed = EmbeddedEngine(["--state-dir", quiet])
            resumed.start()
            try:
                first = quantiles(await round_trips(resumed.url, 1))[0]
                after = await status(resumed.url)
                print(
                    f"after a restart: the first call (which resumes the brain) took "
                    f"{first:.1f} ms; Step {after['Step']:,}, buffer {after['BufferFill']:,}"
                )
            finally:
                resumed.stop()
        finally:
            for engine in engines.values():
                engine.stop()
    if args.large_mib:
        large_buffer(args.large_mib)


def large_buffer(mib: int) -> None:
    """What a clean stop must write for the largest buffer the budget allows (1 GiB by
    default): the trainer's own write, timed here in-process on the same disk."""
    buffer = {"observations": np.ones((mib << 20) // 4, np.float32)}
    with tempfile.TemporaryDirectory(dir=Path(tempfile.gettempdir())) as folder:
        started = time.perf_counter()
        checkpoint, size = checkpoints.write(Path(folder), {"step": 0}, {}, {}, buffer)
        wrote = time.perf_counter() - started
        started = time.perf_counter()
        checkpoints.read_buffer(checkpoint, checkpoints.read_meta(checkpoint))
        read = time.perf_counter() - started
    print(
        f"a {size / 2**20:,.0f} MiB buffer: written (fsynced) in {wrote:.2f} s "
        f"({size / 2**20 / wrote:,.0f} MiB/s), read back in {read:.2f} s"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--transitions", type=int, default=100_000)
    parser.add_argument("--calls", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--large-mib", type=int, default=1024, help="size of the large buffer's write (0: none)"
    )
    args = parser.parse_args()
    asyncio.run(main_async(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
