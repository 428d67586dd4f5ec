"""Framed messages over the pipes between the event loop and a training process.

The event loop's end (``LoopChannel``) rides on asyncio's pipe transports (uvloop's where it
runs): their end of file, errors and write buffer are the loop's own. ``benchmarks/ipc.py``
measured them against multiprocessing.connection and against the hand-written reader and
writer they replaced: round trips the same as the hand-written end's (about 115-125 us), a
loop CPU per round trip of 47-51 us against multiprocessing.connection's 69-70. The training
process's end (``BlockingEnd``) blocks: it waits for messages only when it has nothing to do.

A frame is an 8-byte little-endian length and a body: the pickle's length (4 bytes), the
count of out-of-band buffers (4 bytes), each buffer's length (8 bytes each), the pickle
(protocol 5), then the buffers, each at a multiple of 64 bytes into the body. Large NumPy
arrays (weights) travel out of band and decode as views into the frame's body: a weights
message costs the event loop a few microseconds per array, however large, where an ordinary
pickle copies every byte on the loop.

Only processes of this engine write these pipes; a frame that does not decode means the other
end is broken, and the channel is lost.
"""

import asyncio
import contextlib
import fcntl
import os
import pickle
import select
import struct
from collections.abc import Callable
from typing import Any

_LENGTH = struct.Struct("<Q")
_BODY_HEADER = struct.Struct("<II")
_ALIGN = 64
_OUT_OF_BAND_BYTES = 4096  # smaller buffers stay in the pickle: a view costs more than a copy
MAX_FRAME_BYTES = 1 << 32  # far above any message: a longer frame means a broken stream
_READ_CHUNK = 1 << 20
_PIPE_BYTES = 1 << 20  # room for a big network's weights in one write, where Linux allows it
FLUSH_S = 0.002  # how long a message to a training process waits for the others of its frame


def encode(messages: list[Any]) -> bytes:
    """One frame holding ``messages``."""
    buffers: list[memoryview] = []

    def out_of_band(buffer: pickle.PickleBuffer) -> bool:
        raw = buffer.raw()
        if raw.nbytes < _OUT_OF_BAND_BYTES:
            return True  # in band
        buffers.append(raw)
        return False

    data = pickle.dumps(messages, protocol=5, buffer_callback=out_of_band)
    parts = [
        _BODY_HEADER.pack(len(data), len(buffers)),
        struct.pack(f"<{len(buffers)}Q", *(b.nbytes for b in buffers)),
        data,
    ]
    offset = sum(len(p) for p in parts)
    for buffer in buffers:
        padding = -offset % _ALIGN
        parts += [bytes(padding), buffer]
        offset += padding + buffer.nbytes
    return b"".join([_LENGTH.pack(offset), *parts])


def _decode_body(body: bytearray) -> list[Any]:
    view = memoryview(body)
    pickle_length, count = _BODY_HEADER.unpack_from(body)
    lengths = struct.unpack_from(f"<{count}Q", body, _BODY_HEADER.size)
    offset = _BODY_HEADER.size + 8 * count
    data = view[offset : offset + pickle_length]
    offset += pickle_length
    buffers = []
    for length in lengths:
        offset += -offset % _ALIGN
        buffers.append(view[offset : offset + length])
        offset += length
    return pickle.loads(data, buffers=buffers)


class FrameDecoder:
    """Splits bytes read from a pipe into messages, whatever the chunks. Each frame's body is
    one allocation, filled chunk by chunk: arrays decoded from it are views into it."""

    def __init__(self):
        self._length = bytearray()
        self._body: bytearray | None = None
        self._filled = 0

    def feed(self, data: bytes) -> list[Any]:
        messages: list[Any] = []
        view, position = memoryview(data), 0
        while position < len(view):
            if self._body is None:
                take = view[position : position + _LENGTH.size - len(self._length)]
                self._length += take
                position += len(take)
                if len(self._length) < _LENGTH.size:
                    break
                (length,) = _LENGTH.unpack(self._length)
                self._length.clear()
                if not 0 < length <= MAX_FRAME_BYTES:
                    raise ValueError(f"a frame of {length} bytes: the stream is broken")
                self._body, self._filled = bytearray(length), 0
            take = min(len(self._body) - self._filled, len(view) - position)
            self._body[self._filled : self._filled + take] = view[position : position + take]
            self._filled += take
            position += take
            if self._filled == len(self._body):
                messages += _decode_body(self._body)
                self._body = None
        return messages

    @property
    def has_partial(self) -> bool:
        return bool(self._length) or self._body is not None


def widen(fd: int) -> None:
    """Ask Linux for a bigger pipe buffer (fewer wake-ups per weights message); best effort."""
    if hasattr(fcntl, "F_SETPIPE_SZ"):  # Linux only
        # Refused above /proc/sys/fs/pipe-max-size: the default buffer works too.
        with contextlib.suppress(OSError):
            fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, _PIPE_BYTES)


class LoopChannel:
    """The event loop's end of one training process's two pipes.

    ``send`` may be called before ``open``: frames wait in memory, in order, and go first.
    ``on_messages`` gets each batch of messages; ``on_lost`` is called once, with a reason,
    whichever way the other end goes: end of file, a broken pipe, a frame that does not
    decode. After that (or ``close``) ``send`` drops what it is given. ``queued_bytes`` is
    what waits to be written: the caller decides what to send when it is large.
    """

    def __init__(
        self, on_messages: Callable[[list[Any]], None], on_lost: Callable[[str], None]
    ) -> None:
        self._on_messages = on_messages
        self._on_lost = on_lost
        self._early: list[bytes] = []
        self._early_bytes = 0
        self._pending: list[Any] = []  # sent within the last FLUSH_S, not yet written
        self._flushing = False
        self._decoder = FrameDecoder()
        self._reader: asyncio.ReadTransport | None = None
        self._writer: asyncio.WriteTransport | None = None
        self.closed = False

    async def open(self, read_fd: int, write_fd: int) -> None:
        """Take over both file descriptors (the transports close them)."""
        loop = asyncio.get_running_loop()
        widen(write_fd)
        self._reader, _ = await loop.connect_read_pipe(
            lambda: _Reading(self), os.fdopen(read_fd, "rb", buffering=0)
        )
        self._writer, _ = await loop.connect_write_pipe(
            lambda: _Writing(self), os.fdopen(write_fd, "wb", buffering=0)
        )
        if self.closed:  # lost or closed while connecting
            self.close()
            return
        for frame in self._early:
            self._writer.write(frame)
        self._early.clear()
        self._early_bytes = 0

    def send(self, messages: list[Any], now: bool = False) -> None:
        """Messages go within FLUSH_S, with all that is sent meanwhile, as one frame: one
        pickling and one write for many calls, where a write to a pipe costs about a tenth
        of a call's CPU. ``now``: with what waits, at once."""
        if self.closed:
            return
        self._pending.extend(messages)
        if now:
            self.flush()
        elif not self._flushing:
            try:
                asyncio.get_running_loop().call_later(FLUSH_S, self.flush)
                self._flushing = True
            except RuntimeError:  # no loop runs (a test's own calls): at once
                self.flush()

    def flush(self) -> None:
        self._flushing = False
        if self.closed or not self._pending:
            return
        frame = encode(self._pending)
        self._pending = []
        if self._writer is None:
            self._early.append(frame)
            self._early_bytes += len(frame)
        else:
            self._writer.write(frame)

    @property
    def queued_bytes(self) -> int:
        """Bytes that wait to be written (not counting the last FLUSH_S's messages)."""
        if self._writer is None:
            return self._early_bytes
        return self._writer.get_write_buffer_size()

    def _received(self, data: bytes) -> None:
        try:
            messages = self._decoder.feed(data)
        except Exception as error:  # a broken stream: nothing after it can be trusted
            self._lose(f"it sent a frame that does not decode ({error})")
            return
        if messages:
            self._on_messages(messages)

    def _lose(self, reason: str) -> None:
        if self.closed:
            return
        self.close()
        self._on_lost(reason)

    def close(self) -> None:
        """Stop reading and writing; what waits is dropped."""
        self.closed = True
        self._early.clear()
        self._early_bytes = 0
        self._pending.clear()
        if self._reader is not None and not self._reader.is_closing():
            self._reader.close()
        if self._writer is not None and not self._writer.is_closing():
            self._writer.abort()  # drops what waits: nobody will read it


class _Reading(asyncio.Protocol):
    def __init__(self, channel: LoopChannel):
        self._channel = channel

    def data_received(self, data: bytes) -> None:
        self._channel._received(data)

    def eof_received(self) -> bool:
        self._channel._lose("it closed its pipe")
        return False

    def connection_lost(self, exc: Exception | None) -> None:
        self._channel._lose(f"its pipe failed: {exc}" if exc else "it closed its pipe")


class _Writing(asyncio.BaseProtocol):
    def __init__(self, channel: LoopChannel):
        self._channel = channel

    def connection_lost(self, exc: Exception | None) -> None:
        self._channel._lose(f"its pipe failed: {exc}" if exc else "it closed its pipe")


class BlockingEnd:
    """The training process's end: it waits for messages only when it has nothing to do."""

    def __init__(self, read_fd: int, write_fd: int):
        self._read_fd = read_fd
        self._write_fd = write_fd
        widen(write_fd)
        self._decoder = FrameDecoder()
        self._poll = select.poll()  # not select(): that fails for descriptors past 1023
        self._poll.register(read_fd, select.POLLIN)

    def receive(self, timeout: float | None = None) -> list[Any]:
        """The messages that have arrived, waiting for them up to ``timeout`` s (None: until
        at least one has; 0: not at all). EOFError at EOF."""
        wait_ms = None if timeout is None else round(timeout * 1000)
        while True:
            if not self._poll.poll(wait_ms):
                return []
            data = os.read(self._read_fd, _READ_CHUNK)
            if not data:
                raise EOFError("the engine closed its end of the pipe")
            messages = self._decoder.feed(data)
            if messages or not (timeout is None or self._decoder.has_partial):
                return messages

    def send(self, messages: list[Any]) -> None:
        view = memoryview(encode(messages))
        while view:
            view = view[os.write(self._write_fd, view) :]
