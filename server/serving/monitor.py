"""How late the event loop runs: the lag a game sees on top of the network, as one number.

A timer is due every ``INTERVAL_S``; how much later than due it fires is the time the loop
was busy with something else (a long handler, a burst of messages, a garbage collection).
GetStatus reports the worst of the last ``WINDOW_S``, and what the process holds
(``engine_process``), so that a long run can show nothing leaks.
"""

import asyncio
import collections
import os
import resource
import sys
import time
from pathlib import Path

from protocol.outbound import EngineProcess

INTERVAL_S = 0.05
WINDOW_S = 5.0


class LoopLag:
    def __init__(self):
        self._samples: collections.deque[tuple[float, float]] = collections.deque()

    async def run(self) -> None:
        while True:
            due = time.monotonic() + INTERVAL_S
            await asyncio.sleep(INTERVAL_S)
            now = time.monotonic()
            self._samples.append((now, max(0.0, now - due)))
            while self._samples[0][0] < now - WINDOW_S:
                self._samples.popleft()

    def worst_ms(self) -> float:
        """The largest lag of the last WINDOW_S, in milliseconds (0 before the first sample)."""
        return round(max((lag for _, lag in self._samples), default=0.0) * 1000, 3)


def engine_process() -> EngineProcess:
    """The engine process's resident memory, open files and live tasks (Linux's /proc; where
    it is missing, RSS is the peak from getrusage and open files are not counted: 0)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        resident = pages * os.sysconf("SC_PAGE_SIZE")
        open_files = len(os.listdir("/proc/self/fd"))
    except OSError:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        resident = peak if sys.platform == "darwin" else peak * 1024
        open_files = 0
    return EngineProcess(
        resident_bytes=resident, open_files=open_files, tasks=len(asyncio.all_tasks())
    )
