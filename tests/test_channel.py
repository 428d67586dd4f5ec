"""server/channel.py: framed messages over a pipe, whatever the chunks and however full."""

import asyncio
import os

import numpy as np

from server.channel import BlockingEnd, FrameReader, LoopEnd, frame


def test_frames_split_anywhere_come_out_whole_and_in_order() -> None:
    messages = [[("add", "a", 1, b"x" * 300)], [("train", "a", 1)], [("stop",)]]
    data = b"".join(frame(m) for m in messages)
    for chunk in (1, 7, 64, len(data)):
        reader, out = FrameReader(), []
        for start in range(0, len(data), chunk):
            out += reader.feed(data[start : start + chunk])
        assert out == [m for batch in messages for m in batch]
        assert not reader.has_partial


async def test_more_than_a_pipe_holds_waits_in_memory_and_arrives_in_order() -> None:
    to_child_r, to_child_w = os.pipe()
    to_loop_r, to_loop_w = os.pipe()
    loop_end = LoopEnd(to_loop_r, to_child_w)
    child_end = BlockingEnd(to_child_r, to_loop_w)
    big = np.arange(1_000_000, dtype=np.float32)  # 4 MB: more than any pipe buffer
    try:
        # Sent before the loop is attached, and more than the pipe takes: nothing blocks.
        loop_end.send([("weights", big)])
        loop_end.send([("after", 1)])
        answers: list[tuple] = []
        arrived = asyncio.Event()

        def on_messages(batch: list[tuple]) -> None:
            answers.extend(batch)
            arrived.set()

        loop_end.attach(asyncio.get_running_loop(), on_messages, lambda: None)

        def child() -> list[tuple]:
            got: list[tuple] = []
            while len(got) < 2:
                got += child_end.receive(wait=True)
            child_end.send([("echo", len(got))])
            return got

        got = await asyncio.to_thread(child)
        assert got[0][0] == "weights" and np.array_equal(got[0][1], big)
        assert got[1] == ("after", 1)
        await asyncio.wait_for(arrived.wait(), 10)
        assert answers == [("echo", 2)]
        assert child_end.receive(wait=False) == []  # nothing more, and no waiting
    finally:
        loop_end.close()
        for fd in (to_child_r, to_child_w, to_loop_r, to_loop_w):
            os.close(fd)


async def test_the_loop_end_hears_when_the_other_end_closes() -> None:
    to_child_r, to_child_w = os.pipe()
    to_loop_r, to_loop_w = os.pipe()
    closed = asyncio.Event()
    loop_end = LoopEnd(to_loop_r, to_child_w)
    loop_end.attach(asyncio.get_running_loop(), lambda _: None, closed.set)
    try:
        os.close(to_loop_w)  # the training process has gone
        await asyncio.wait_for(closed.wait(), 5)
        assert loop_end.closed
        loop_end.send([("train", "a", 1)] * 100_000)  # dropped: nobody will ever read it
        assert not loop_end._pending
    finally:
        loop_end.close()
        for fd in (to_child_r, to_child_w, to_loop_r):
            os.close(fd)
