"""server/serving/monitor.py: the event-loop lag that GetStatus reports.

The loop's clock is the test's: each timer fires as late as the test says, so the figures are
exact and no test waits for, or blocks, the real loop (benchmarks/ measure real lag).
"""

import asyncio
import types

import pytest

from server.serving import monitor
from server.serving.monitor import INTERVAL_S, WINDOW_S, LoopLag


class LateTimers:
    """Stands in for ``time`` and ``asyncio`` in server/serving/monitor.py: the n-th timer fires
    ``late[n]`` s after it was due, and the clock moves on only by what the timers take."""

    def __init__(self, late: list[float]):
        self.now, self.late, self.fired = 1000.0, list(late), asyncio.Event()

    def monotonic(self) -> float:
        return self.now

    async def sleep(self, seconds: float) -> None:
        if not self.late:
            self.fired.set()
            await asyncio.Event().wait()  # the test has what it asked for: wait to be cancelled
        self.now += seconds + self.late.pop(0)
        await asyncio.sleep(0)


async def lag_after(late: list[float], monkeypatch) -> LoopLag:
    timers = LateTimers(late)
    monkeypatch.setattr(monitor, "time", types.SimpleNamespace(monotonic=timers.monotonic))
    monkeypatch.setattr(monitor, "asyncio", types.SimpleNamespace(sleep=timers.sleep))
    lag = LoopLag()
    task = asyncio.create_task(lag.run())
    try:
        await asyncio.wait_for(timers.fired.wait(), 10)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    return lag


async def test_no_sample_yet_reads_0() -> None:
    assert LoopLag().worst_ms() == 0.0


async def test_a_blocked_loop_shows_as_its_lag(monkeypatch) -> None:
    # A handler that blocked the loop for 0.3 s between quiet timers.
    lag = await lag_after([0.0, 0.002, 0.3, 0.001], monkeypatch)
    assert lag.worst_ms() == pytest.approx(300.0)


async def test_lag_older_than_the_window_is_forgotten(monkeypatch) -> None:
    # After the blocked timer, timers 4 ms late, each INTERVAL_S + 4 ms apart: the block
    # is in the window for `inside` of them and out of it at the next.
    inside = int(WINDOW_S // (INTERVAL_S + 0.004))
    lag = await lag_after([0.3] + [0.004] * inside, monkeypatch)
    assert lag.worst_ms() == pytest.approx(300.0)
    lag = await lag_after([0.3] + [0.004] * (inside + 1), monkeypatch)
    assert lag.worst_ms() == pytest.approx(4.0)
