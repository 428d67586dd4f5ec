"""Which pipe end should the event loop have? Three, measured the same way, in one run.

    python benchmarks/ipc.py --messages 20000 --repeats 3

Each carries the engine's frames (server/common/channel.py's encode) to a child process that
answers every frame holding a "ping", under uvloop:
  transport   asyncio's pipe transports (connect_read_pipe / connect_write_pipe): what the
              engine uses (server/common/channel.py's LoopChannel)
  reader      the loop's own add_reader and os.write on non-blocking pipes, the remainder
              buffered by hand (the engine's design before the learner service)
  connection  multiprocessing.connection: the loop reads a Connection when add_reader says
              it is readable, and writes with send_bytes
Figures: the round trip of a transition-sized frame and its answer (p50, p99), the event
loop's CPU per round trip, and, for frames sent one way back to back, how many per second
arrive and the loop's CPU for each.
"""

import argparse
import asyncio
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import uvloop  # noqa: E402

from server.common.channel import BlockingEnd, FrameDecoder, LoopChannel, encode  # noqa: E402

TRANSITION = ("add", "agent", 1, b"\x00" * 16, 0, 1, 0.0, b"\x00" * 16, False, None, 1)


def child(mode: str, inbox, outbox) -> None:
    if mode == "connection":
        decoder = FrameDecoder()
        while True:
            messages = decoder.feed(inbox.recv_bytes())
            if ("stop",) in messages:
                return
            pings = [m for m in messages if m[0] == "ping"]
            if pings:
                outbox.send_bytes(encode([("pong", p[1]) for p in pings]))
    end = BlockingEnd(inbox.fileno(), outbox.fileno())
    while True:
        messages = end.receive()
        if ("stop",) in messages:
            return
        pings = [m for m in messages if m[0] == "ping"]
        if pings:
            end.send([("pong", p[1]) for p in pings])


class Reader:
    """The hand-written end: add_reader, and os.write with a buffer for what does not fit."""

    def __init__(self, read_fd: int, write_fd: int, on_messages) -> None:
        os.set_blocking(read_fd, False)
        os.set_blocking(write_fd, False)
        self.read_fd, self.write_fd, self.pending = read_fd, write_fd, bytearray()
        self.decoder, self.on_messages = FrameDecoder(), on_messages
        self.loop = asyncio.get_running_loop()
        self.loop.add_reader(read_fd, self._readable)

    def send(self, messages) -> None:
        data = encode(messages)
        if self.pending:
            self.pending += data
            return
        try:
            written = os.write(self.write_fd, data)
        except BlockingIOError:
            written = 0
        if written < len(data):
            self.pending += data[written:]
            self.loop.add_writer(self.write_fd, self._writable)

    def _writable(self) -> None:
        written = os.write(self.write_fd, self.pending)
        del self.pending[:written]
        if not self.pending:
            self.loop.remove_writer(self.write_fd)

    def _readable(self) -> None:
        data = os.read(self.read_fd, 1 << 20)
        if not data:  # the child has ended
            self.close()
            return
        messages = self.decoder.feed(data)
        if messages:
            self.on_messages(messages)

    def close(self) -> None:
        self.loop.remove_reader(self.read_fd)
        self.loop.remove_writer(self.write_fd)


class ConnectionEnd:
    def __init__(self, inbox, outbox, on_messages) -> None:
        self.inbox, self.outbox, self.on_messages = inbox, outbox, on_messages
        self.decoder = FrameDecoder()
        self.loop = asyncio.get_running_loop()
        self.loop.add_reader(outbox.fileno(), self._readable)

    def send(self, messages) -> None:
        self.inbox.send_bytes(encode(messages))

    def _readable(self) -> None:
        try:
            while self.outbox.poll():
                messages = self.decoder.feed(self.outbox.recv_bytes())
                if messages:
                    self.on_messages(messages)
        except EOFError:  # the child has ended
            self.close()

    def close(self) -> None:
        self.loop.remove_reader(self.outbox.fileno())


async def run(mode: str, count: int) -> tuple[float, float, float, float, float]:
    context = mp.get_context("spawn")
    child_inbox, inbox = context.Pipe(duplex=False)
    outbox, child_outbox = context.Pipe(duplex=False)
    process = context.Process(target=child, args=(mode, child_inbox, child_outbox))
    process.start()
    child_inbox.close()
    child_outbox.close()
    loop = asyncio.get_running_loop()
    waiting: list[asyncio.Future] = []

    def on_messages(messages) -> None:
        for _ in messages:
            if waiting and not waiting[0].done():
                waiting.pop(0).set_result(None)

    if mode == "transport":
        end = LoopChannel(on_messages, lambda reason: None)
        await end.open(os.dup(outbox.fileno()), os.dup(inbox.fileno()))
    elif mode == "reader":
        end = Reader(outbox.fileno(), inbox.fileno(), on_messages)
    else:
        end = ConnectionEnd(inbox, outbox, on_messages)

    async def ping(messages) -> None:
        future = loop.create_future()
        waiting.append(future)
        end.send(messages)
        await future

    for i in range(200):  # warm up
        await ping([("ping", i)])
    trips = []
    cpu = time.process_time()
    for i in range(count):
        sent = time.perf_counter()
        await ping([TRANSITION, ("ping", i)])
        trips.append(time.perf_counter() - sent)
    cpu_per_trip = (time.process_time() - cpu) / count
    cpu, started = time.process_time(), time.perf_counter()
    for _ in range(count):
        end.send([TRANSITION])
    await ping([("ping", -1)])
    per_second = count / (time.perf_counter() - started)
    cpu_per_message = (time.process_time() - cpu) / count
    end.send([("stop",)])
    await asyncio.to_thread(process.join, 10)
    end.close()
    trips.sort()
    return (
        statistics.median(trips) * 1e6,
        trips[int(0.99 * len(trips))] * 1e6,
        cpu_per_trip * 1e6,
        per_second,
        cpu_per_message * 1e6,
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--messages", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    results: dict[str, list] = {"transport": [], "reader": [], "connection": []}
    for _ in range(args.repeats):  # interleaved, so that the machine's moods fall on all
        for mode in results:
            results[mode].append(uvloop.run(run(mode, args.messages)))
    print(f"{args.messages} messages, medians of {args.repeats} runs, uvloop")
    print()
    print(
        "| end | round trip p50 | p99 | loop CPU per round trip | one way: frames/s "
        "| loop CPU per frame |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for mode, runs in results.items():
        m = [statistics.median(column) for column in zip(*runs, strict=True)]
        print(
            f"| {mode} | {m[0]:.1f} us | {m[1]:.1f} us | {m[2]:.1f} us | {m[3]:,.0f} | "
            f"{m[4]:.2f} us |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
