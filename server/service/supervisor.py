"""The learner service, as the event loop sees it: training processes, supervised.

``Trainers`` runs ``--trainers`` training processes (``server/learning/trainer.py``), places each
brain on one by its name, and supervises them as gunicorn's arbiter and uvicorn's supervisor do:
end of file on a process's pipe, a broken pipe, and the process's exit (its sentinel) all
lead at once to the same "lost" path, which tells the registry (so brains go on answering,
their clients are told, and their learners are asked for again from the weights the loop
holds) and starts a new process. A process that keeps dying is restarted after a growing
pause. Nothing here can block the event loop on the other side: no locks shared with a child,
no joins; shutdown asks (Stop, after which a process writes the checkpoints asked of it and
ends, and SIGTERM, which gives up a round in progress), waits on the process's sentinel while
it keeps answering, for a bounded time, then kills.
"""

import asyncio
import logging
import multiprocessing as mp
import os
import signal
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from protocol.outbound import TrainerStatus
from server.common.channel import LoopChannel
from server.common.messages import Ready, Stop, ToEngine, ToLearner
from server.learning.trainer import trainer_main

log = logging.getLogger("neurostudio.trainers")

READY_TIMEOUT_S = 120.0  # importing torch in a fresh process on a busy machine
HEALTHY_AFTER_S = 30.0  # a process that ran this long before it was lost is restarted at once
MAX_RESTART_DELAY_S = 30.0
REAP_WITHIN_S = 1.0
CHANNEL_GRACE_S = 0.5


class TrainerProcess:
    """One training process and the channel to it, from its start to its exit."""

    def __init__(
        self,
        index: int,
        options: tuple[str, int, int],
        on_messages: Callable[["TrainerProcess", list[ToEngine]], None],
        on_lost: Callable[["TrainerProcess", str], None],
        state_dir: Path | None = None,
    ):
        """``state_dir``: the engine's --state-dir, which the process holds for its life
        (``server/statedir.hold_for_trainer``); None for one that writes no checkpoints."""
        self.index = index
        self._on_messages = on_messages
        self._on_lost = on_lost
        context = mp.get_context("spawn")  # a clean interpreter: no inherited threads or locks
        self._child_inbox, self._inbox = context.Pipe(duplex=False)
        self._outbox, self._child_outbox = context.Pipe(duplex=False)
        self.process = context.Process(
            target=trainer_main,
            args=(
                self._child_inbox,
                self._child_outbox,
                *options,
                None if state_dir is None else str(state_dir),
                os.getpid(),
            ),
            name=f"neurostudio-trainer-{index}",
            daemon=True,
        )
        self.channel = LoopChannel(self._arrived, self._channel_lost)
        self.ready: asyncio.Future[None] | None = None
        self.exited: asyncio.Future[int | None] | None = None
        self.pid: int | None = None
        self.started_at: float | None = None
        self.heard_at: float | None = None  # when it last sent anything
        self.lost = False
        self._trouble: str | None = None  # what its channel said went wrong
        self._killed = False  # whether this side killed it, for that

    async def start(self) -> None:
        """Start the process; ``ready`` resolves when it has warmed up (sends may come first:
        they wait in the channel)."""
        loop = asyncio.get_running_loop()
        self.ready = loop.create_future()
        self.exited = loop.create_future()
        self.process.start()
        self.pid = self.process.pid
        self.started_at = time.monotonic()
        # The child has its copies now; closing ours lets end of file tell us when it ends.
        self._child_inbox.close()
        self._child_outbox.close()
        loop.add_reader(self.process.sentinel, self._ended)
        read_fd, write_fd = self._outbox.fileno(), self._inbox.fileno()
        await self.channel.open(_detach(self._outbox, read_fd), _detach(self._inbox, write_fd))

    @property
    def running(self) -> bool:
        return self.ready is not None and self.ready.done() and not self.lost

    def send(self, messages: list[ToLearner]) -> None:
        self.channel.send(messages)

    def _arrived(self, messages: list[ToEngine]) -> None:
        self.heard_at = time.monotonic()
        answers = []
        for message in messages:
            if isinstance(message, Ready):
                if self.ready is not None and not self.ready.done():
                    self.ready.set_result(None)
            else:
                answers.append(message)
        if answers:
            self._on_messages(self, answers)

    def _channel_lost(self, reason: str) -> None:
        """End of file, a broken pipe, a broken frame: the process has died, or must. The
        sentinel says how it ended, and that is when the loss is told."""
        if self.lost or self._trouble is not None:
            return
        self._trouble = reason
        # A process that dies closes its pipes a moment before it exits: give it that moment.
        asyncio.get_running_loop().call_later(CHANNEL_GRACE_S, self._kill_if_alive)

    def _kill_if_alive(self) -> None:
        """A process that cannot talk any more cannot be trusted to go on."""
        if not self.lost and self.process.is_alive():
            self._killed = True
            self.process.kill()

    def _ended(self) -> None:
        """The sentinel: the process has exited."""
        asyncio.get_running_loop().remove_reader(self.process.sentinel)
        self._reap(time.monotonic() + REAP_WITHIN_S)

    def _reap(self, deadline: float) -> None:
        # The sentinel closes as the process exits, a moment before it can be reaped.
        self.process.join(0)
        code = self.process.exitcode
        if code is None and time.monotonic() < deadline:
            asyncio.get_running_loop().call_later(0.005, self._reap, deadline)
            return
        if self.exited is not None and not self.exited.done():
            self.exited.set_result(code)
        self._lose(self._trouble if self._killed and self._trouble else describe_exit(code))

    def _lose(self, reason: str) -> None:
        if self.lost:
            return
        self.lost = True
        self.channel.close()
        if self.ready is not None and not self.ready.done():
            self.ready.set_exception(RuntimeError(f"lost while starting: {reason}"))
            self.ready.exception()  # retrieved here: whoever waits for it hears it too
        if self.process.is_alive():
            self.process.kill()
        self._on_lost(self, reason)

    def ask_to_stop(self) -> None:
        """Stop: the process writes the checkpoints it was asked for, then ends; SIGTERM makes
        it give up a round in progress first. Its answers are still heard until it ends."""
        if self.exited is None:
            return
        self.lost = True  # what follows is no loss
        self.channel.send([Stop()], now=True)  # before the signal, behind what waits
        # Not yet ready (still importing torch): Stop waits in its channel behind what it was
        # sent, saves included, and SIGTERM now would end it before it could write them.
        if self.process.is_alive() and self.ready is not None and self.ready.done():
            self.process.terminate()

    async def wait_stopped(self, deadline: float, patience: float, limit: float) -> bool:
        """Wait for the process to end, then kill it: at ``deadline`` (``time.monotonic()``),
        which each answer it sends moves to ``patience`` s after it, up to ``limit``. A
        process still writing checkpoints answers each one: a slow disk gets the time it
        needs, and a process that has gone silent is not waited for. True if it ended."""
        if self.exited is None:
            return True
        while not self.exited.done():
            left = stop_deadline(deadline, self.heard_at, patience, limit) - time.monotonic()
            if left <= 0:
                self.process.kill()
                await asyncio.wait([self.exited], timeout=1.0)
                self.channel.close()
                return False
            await asyncio.wait([self.exited], timeout=left)
        self.channel.close()
        return True


def stop_deadline(deadline: float, heard_at: float | None, patience: float, limit: float) -> float:
    """When a stop stops waiting for a learner: ``deadline``, or ``patience`` s after its last
    answer (``heard_at``) if that is later, but never after ``limit``."""
    heard = heard_at + patience if heard_at is not None else deadline
    return min(max(deadline, heard), limit)


def describe_exit(code: int | None) -> str:
    if code is None:
        return "it ended"
    if code < 0:
        try:
            return f"it was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"it was killed by signal {-code}"
    return f"it exited with code {code}"


def _detach(connection: Any, fd: int) -> int:
    """A file descriptor of our own for ``connection``'s pipe, which is then closed."""
    own = os.dup(fd)
    connection.close()
    return own


class Trainers:
    """The training processes, brains placed on them by name, and their supervision.

    ``on_answer(messages)`` gets what a process says; ``on_lost(index, reason)`` is
    called at once when one is lost, with its replacement already in place: whatever is sent
    from then on waits for the new process.
    """

    def __init__(
        self,
        count: int,
        device: str,
        threads: int,
        niceness: int,
        on_answer: Callable[[list[ToEngine]], None],
        on_lost: Callable[[int, str], None],
        state_dir: Path | None = None,
    ):
        self._options = (device, threads, niceness)
        self._state_dir = state_dir  # held by each process (TrainerProcess)
        self._on_answer = on_answer
        self._on_lost = on_lost
        self.processes = [self._new(index) for index in range(count)]
        self.restarts = [0] * count
        self._quick_deaths = [0] * count
        self._starting: set[asyncio.Task] = set()
        self._stopping = False

    def _new(self, index: int) -> TrainerProcess:
        return TrainerProcess(index, self._options, self._arrived, self._lost, self._state_dir)

    def place(self, agent: str) -> int:
        """Which process holds ``agent``'s learner: by name, the same across restarts."""
        return zlib.crc32(agent.encode()) % len(self.processes)

    def send(self, agent: str, messages: list[ToLearner]) -> None:
        self.processes[self.place(agent)].send(messages)

    def queued_bytes(self, agent: str) -> int:
        """Bytes waiting to reach the process that holds ``agent``."""
        return self.processes[self.place(agent)].channel.queued_bytes

    def running(self, index: int) -> bool:
        return self.processes[index].running

    async def start(self) -> None:
        """Start every process without waiting for it to warm up: importing torch takes a
        fresh process seconds, and the engine answers (and keeps what it is sent, in the
        channels) meanwhile. A process that is not ready in time is lost, so restarted."""
        for process in self.processes:
            await process.start()
            self._track(process.index, self._until_ready(process), "start")

    def _track(self, index: int, job, what: str) -> None:
        task = asyncio.get_running_loop().create_task(job, name=f"{what}-trainer-{index}")
        self._starting.add(task)
        task.add_done_callback(self._starting.discard)

    async def _until_ready(self, process: TrainerProcess) -> bool:
        """Wait for ``process`` to warm up; True if it did. Its loss is handled elsewhere."""
        try:
            await asyncio.wait_for(asyncio.shield(process.ready), READY_TIMEOUT_S)
        except TimeoutError:
            process._lose(f"it was not ready within {READY_TIMEOUT_S:.0f} s")
            return False
        except RuntimeError:  # lost while starting: its loss is logged, and restarts it
            return False
        log.info(
            "training process %d ready (pid %s, %.1f s after it started)",
            process.index,
            process.pid,
            time.monotonic() - (process.started_at or 0),
        )
        return True

    def _arrived(self, process: TrainerProcess, messages: list[ToEngine]) -> None:
        if self.processes[process.index] is process:  # not a replaced one's last words
            self._on_answer(messages)

    def _lost(self, process: TrainerProcess, reason: str) -> None:
        index = process.index
        if self._stopping or self.processes[index] is not process:
            return
        # At once, unless it keeps dying young: then after 1, 2, 4 ... 30 s.
        healthy = time.monotonic() - (process.started_at or 0) > HEALTHY_AFTER_S
        deaths = self._quick_deaths[index] = 0 if healthy else self._quick_deaths[index] + 1
        delay = 0.0 if deaths <= 1 else min(MAX_RESTART_DELAY_S, 2.0 ** (deaths - 2))
        self.restarts[index] += 1
        log.error(
            "training process %d (pid %s) lost: %s; restarting it%s (restart %d)",
            index,
            process.pid,
            reason,
            f" in {delay:.0f} s" if delay else "",
            self.restarts[index],
        )
        replacement = self.processes[index] = self._new(index)
        self._track(index, self._restart(process, replacement, delay), "restart")
        try:
            self._on_lost(index, reason)  # what the registry sends now waits in the replacement
        except Exception:  # the restart goes on whatever went wrong here
            log.exception("could not give training process %d's brains back", index)

    async def _restart(self, old: TrainerProcess, new: TrainerProcess, delay: float) -> None:
        if old.exited is not None:
            await asyncio.wait([old.exited], timeout=5.0)  # reaped, its memory returned
        await asyncio.sleep(delay)
        try:
            await new.start()
        except Exception as error:
            log.error("training process %d did not start: %s", new.index, error)
            new._lose(f"it did not start ({error})")
            return
        if await self._until_ready(new):
            log.info("training process %d is back (pid %s)", new.index, new.pid)

    def ask_to_stop(self) -> None:
        """Every process is asked to end (``TrainerProcess.ask_to_stop``); none restarts."""
        self._stopping = True
        for task in self._starting:
            task.cancel()
        for process in self.processes:
            process.ask_to_stop()

    async def wait_stopped(self, deadline: float, patience: float, limit: float) -> bool:
        """Wait for every process to end, killing what will not
        (``TrainerProcess.wait_stopped``). True if all ended by themselves."""
        await asyncio.gather(*self._starting, return_exceptions=True)
        waits = (p.wait_stopped(deadline, patience, limit) for p in self.processes)
        return all(await asyncio.gather(*waits))

    def status(self, brains_on: Callable[[int], int]) -> list[TrainerStatus]:
        return [
            TrainerStatus(
                index=p.index,
                pid=p.pid,
                running=p.running,
                restarts=self.restarts[p.index],
                brains=brains_on(p.index),
            )
            for p in self.processes
        ]
