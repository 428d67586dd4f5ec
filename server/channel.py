"""Framed pickle messages over a pipe: the event loop's end, and the training process's end.

Why not ``multiprocessing.Queue`` (the first design): each put woke a feeder thread and each
answer a reader thread, and those threads took turns with the event loop for the GIL on every
call. Here the event loop writes to a non-blocking pipe itself and reads answers through
``loop.add_reader``: no threads on the engine's side, one write per batch of messages.

A frame is a 4-byte little-endian length, then the pickle of a list of messages (tuples).
"""

import asyncio
import contextlib
import fcntl
import os
import pickle
import select
import struct
from collections.abc import Callable

_LENGTH = struct.Struct("<I")
_READ_CHUNK = 1 << 20
_PIPE_BYTES = 1 << 20  # room for a big network's weights in one write, where Linux allows it


def frame(messages: list[tuple]) -> bytes:
    body = pickle.dumps(messages, protocol=pickle.HIGHEST_PROTOCOL)
    return _LENGTH.pack(len(body)) + body


def widen(fd: int) -> None:
    """Ask Linux for a bigger pipe buffer (fewer wake-ups per weights message); best effort."""
    if hasattr(fcntl, "F_SETPIPE_SZ"):  # Linux only
        # Refused above /proc/sys/fs/pipe-max-size: the default buffer works too.
        with contextlib.suppress(OSError):
            fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, _PIPE_BYTES)


class FrameReader:
    """Splits bytes read from a pipe into frames, whatever the chunks."""

    def __init__(self):
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[tuple]:
        self._buffer += data
        messages: list[tuple] = []
        while len(self._buffer) >= _LENGTH.size:
            (length,) = _LENGTH.unpack_from(self._buffer)
            end = _LENGTH.size + length
            if len(self._buffer) < end:
                break
            messages += pickle.loads(memoryview(self._buffer)[_LENGTH.size : end])
            del self._buffer[:end]
        return messages

    @property
    def has_partial(self) -> bool:
        return bool(self._buffer)


class LoopEnd:
    """The event loop's end: non-blocking writes, reads through ``add_reader``. It does not
    own the file descriptors: whoever made the pipe closes them, after ``close``.

    ``send`` may be called before ``attach``: what the pipe cannot take yet waits in memory.
    ``on_messages`` gets each batch of answers on the loop; ``on_closed`` once, at EOF. Once
    the other end has gone or ``close`` was called, ``send`` drops what it is given: nothing
    piles up in memory for a process that will never read it.
    """

    def __init__(self, read_fd: int, write_fd: int):
        self._read_fd = read_fd
        self._write_fd = write_fd
        os.set_blocking(read_fd, False)
        os.set_blocking(write_fd, False)
        widen(write_fd)
        self._pending = bytearray()
        self._reader = FrameReader()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._on_messages: Callable[[list[tuple]], None] = lambda _: None
        self._on_closed: Callable[[], None] = lambda: None
        self._writing = False
        self.closed = False

    def attach(
        self,
        loop: asyncio.AbstractEventLoop,
        on_messages: Callable[[list[tuple]], None],
        on_closed: Callable[[], None],
    ) -> None:
        self._loop = loop
        self._on_messages = on_messages
        self._on_closed = on_closed
        loop.add_reader(self._read_fd, self._readable)
        if self._pending:
            self._start_writing()

    def send(self, messages: list[tuple]) -> None:
        if self.closed:
            return
        data = frame(messages)
        if self._pending:  # keep the order: behind what is already waiting
            self._pending += data
            return
        try:
            written = os.write(self._write_fd, data)
        except BlockingIOError:
            written = 0
        except BrokenPipeError:
            self.close()  # the process has ended; on_closed says so
            return
        if written < len(data):
            self._pending += data[written:]
            self._start_writing()

    def _start_writing(self) -> None:
        if self._loop is not None and not self._writing:
            self._loop.add_writer(self._write_fd, self._writable)
            self._writing = True

    def _writable(self) -> None:
        try:
            written = os.write(self._write_fd, self._pending)
        except BlockingIOError:
            return
        except BrokenPipeError:
            self.close()
            return
        del self._pending[:written]
        if not self._pending and self._loop is not None:
            self._loop.remove_writer(self._write_fd)
            self._writing = False

    def _readable(self) -> None:
        try:
            data = os.read(self._read_fd, _READ_CHUNK)
        except BlockingIOError:
            return
        if not data:
            self.close()
            self._on_closed()
            return
        messages = self._reader.feed(data)
        if messages:
            self._on_messages(messages)

    def close(self) -> None:
        """Stop reading and writing, and drop what waits; call it before closing the fds."""
        self.closed = True
        self._pending.clear()
        if self._loop is not None and not self._loop.is_closed():
            self._loop.remove_reader(self._read_fd)
            if self._writing:
                self._loop.remove_writer(self._write_fd)
        self._writing = False
        self._loop = None


class BlockingEnd:
    """The training process's end: it waits for messages only when it has nothing to do."""

    def __init__(self, read_fd: int, write_fd: int):
        self._read_fd = read_fd
        self._write_fd = write_fd
        widen(write_fd)
        self._reader = FrameReader()
        self._poll = select.poll()  # not select(): that fails for descriptors past 1023
        self._poll.register(read_fd, select.POLLIN)

    def receive(self, wait: bool) -> list[tuple]:
        """The messages that have arrived; with ``wait``, at least one batch. EOFError at EOF."""
        while True:
            if not self._poll.poll(None if wait else 0):
                return []
            data = os.read(self._read_fd, _READ_CHUNK)
            if not data:
                raise EOFError("the engine closed its end of the pipe")
            messages = self._reader.feed(data)
            if messages or not (wait or self._reader.has_partial):
                return messages

    def send(self, messages: list[tuple]) -> None:
        view = memoryview(frame(messages))
        while view:
            view = view[os.write(self._write_fd, view) :]
