"""server/monitor.py: the event-loop lag that GetStatus reports."""

import asyncio
import time

from server.monitor import LoopLag


async def test_a_blocked_loop_shows_as_lag() -> None:
    lag = LoopLag()
    task = asyncio.create_task(lag.run())
    try:
        await asyncio.sleep(0.12)
        quiet = lag.worst_ms()
        time.sleep(0.3)  # a handler that blocks the loop
        await asyncio.sleep(0.12)
        assert lag.worst_ms() >= 250 > quiet
    finally:
        task.cancel()
