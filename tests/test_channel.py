"""server/common/channel.py: framed messages over pipes, whatever the chunks and however full."""

import asyncio
import os

import numpy as np
import pytest

from server.common.channel import BlockingEnd, FrameDecoder, LoopChannel, encode
from server.common.messages import Add, Train, Transition


def transition(k: int) -> Transition:
    f = np.full(4, k, np.float32)
    return Transition(f, 0, 1, float(k), f, False).packed()


def test_frames_split_anywhere_come_out_whole_and_in_order() -> None:
    batches = [[Add("a", 1, transition(k))] for k in range(3)] + [[Train("a", 1)]]
    data = b"".join(encode(batch) for batch in batches)
    for chunk in (1, 7, 64, len(data)):
        decoder, out = FrameDecoder(), []
        for start in range(0, len(data), chunk):
            out += decoder.feed(data[start : start + chunk])
        assert out == [m for batch in batches for m in batch]
        assert not decoder.has_partial


def test_large_arrays_decode_as_aligned_views_into_the_frame() -> None:
    big = np.arange(300_000, dtype=np.float32).reshape(600, 500)
    small = np.arange(8, dtype=np.float32)
    data = encode([("weights", big, small)])
    [(_, got, got_small)] = FrameDecoder().feed(data)
    np.testing.assert_array_equal(got, big)
    np.testing.assert_array_equal(got_small, small)
    # Out of band: a view into the frame's one buffer, aligned for the matrix product.
    assert got.base is not None and not got.flags.owndata
    assert got.ctypes.data % 16 == 0 and got.flags.aligned
    assert len(data) < big.nbytes + 1024  # no second copy in the frame


def test_a_broken_length_is_refused() -> None:
    with pytest.raises(ValueError, match="broken"):
        FrameDecoder().feed(b"\xff" * 8)


def pipes() -> tuple[int, int, int, int]:
    to_child_r, to_child_w = os.pipe()
    to_loop_r, to_loop_w = os.pipe()
    return to_child_r, to_child_w, to_loop_r, to_loop_w


async def test_more_than_a_pipe_holds_waits_in_memory_and_arrives_in_order() -> None:
    to_child_r, to_child_w, to_loop_r, to_loop_w = pipes()
    answers: list = []
    arrived = asyncio.Event()

    def on_messages(batch: list) -> None:
        answers.extend(batch)
        arrived.set()

    lost: list[str] = []
    channel = LoopChannel(on_messages, lost.append)
    child_end = BlockingEnd(to_child_r, to_loop_w)
    big = np.arange(1_000_000, dtype=np.float32)  # 4 MB: more than any pipe buffer
    try:
        # Sent before the channel is open, and more than the pipe takes: nothing blocks.
        channel.send([("weights", big)])
        channel.send([("after", 1)])
        channel.flush()  # as FLUSH_S later
        assert channel.queued_bytes > big.nbytes
        await channel.open(to_loop_r, to_child_w)

        def child() -> list:
            got: list = []
            while len(got) < 2:
                got += child_end.receive()
            child_end.send([("echo", len(got))])
            return got

        got = await asyncio.to_thread(child)
        assert got[0][0] == "weights" and np.array_equal(got[0][1], big)
        assert got[1] == ("after", 1)
        await asyncio.wait_for(arrived.wait(), 10)
        assert answers == [("echo", 2)]
        assert child_end.receive(0) == []  # nothing more, and no waiting
        assert channel.queued_bytes == 0 and lost == []
    finally:
        channel.close()
        for fd in (to_child_r, to_loop_w):
            os.close(fd)


async def opened() -> tuple[LoopChannel, asyncio.Event, list[str], int, int]:
    """A channel on fresh pipes; ``lost`` fills (and the event is set) when it is lost.
    Returns the other ends: the child's read end and its write end."""
    to_child_r, to_child_w, to_loop_r, to_loop_w = pipes()
    lost: list[str] = []
    event = asyncio.Event()
    channel = LoopChannel(lambda _: None, lambda reason: (lost.append(reason), event.set()))
    await channel.open(to_loop_r, to_child_w)
    return channel, event, lost, to_child_r, to_loop_w


async def test_end_of_file_is_lost_once_and_sends_are_dropped_after() -> None:
    channel, event, lost, to_child_r, to_loop_w = await opened()
    try:
        os.close(to_loop_w)  # the training process has gone
        os.close(to_child_r)  # and so has its reading end: a write would break the pipe
        await asyncio.wait_for(event.wait(), 5)
        channel.send([Train("a", 1)] * 100_000)  # dropped: nobody will ever read it
        assert lost == ["it closed its pipe"]  # once, though both pipes went
        assert channel.closed and channel.queued_bytes == 0
    finally:
        channel.close()


async def test_a_frame_that_does_not_decode_loses_the_channel() -> None:
    channel, event, lost, to_child_r, to_loop_w = await opened()
    try:
        os.write(to_loop_w, b"\x00" * 8)  # a frame of length 0
        await asyncio.wait_for(event.wait(), 5)
        assert len(lost) == 1 and "does not decode" in lost[0]
    finally:
        channel.close()
        for fd in (to_child_r, to_loop_w):
            os.close(fd)
