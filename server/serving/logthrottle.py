"""Log lines about a client's faults, a few per client per window, with a count of the rest.

A client that floods refused payloads (up to its 5000 events/s) or refused connects would
otherwise write as many lines to the engine's log: the disk fills and the lines that matter
scroll away. Each source (a connection's sid, a remote address) may log ``lines`` lines in
``window_s``; the rest are counted, and the next line that is allowed says how many were
left out ("... (and 4211 more like it from this client in the last 10 s)"). The client is
still answered every time: this bounds only what the engine writes about it.
"""

import logging
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass

LINES_PER_WINDOW = 10  # enough to see what a client does wrong, and that it goes on
WINDOW_S = 10.0
# Sources remembered at once, the least recently heard from forgotten first: a source
# forgotten early only logs its next lines sooner.
SOURCES = 4096


@dataclass
class _Window:
    started: float
    lines: int = 0
    suppressed: int = 0


class LogThrottle:
    """``throttle.warning(log, sid, "%s refused: %s", event, why)``, per source."""

    def __init__(
        self,
        who: str,
        lines: int = LINES_PER_WINDOW,
        window_s: float = WINDOW_S,
        sources: int = SOURCES,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.who = who  # "this client", "this address": what the count's words name
        self.lines, self.window_s, self.sources = lines, window_s, sources
        self._clock = clock
        self._windows: OrderedDict[Hashable, _Window] = OrderedDict()

    def warning(self, logger: logging.Logger, source: Hashable, message: str, *args) -> None:
        self.log(logger, logging.WARNING, source, message, *args)

    def log(
        self, logger: logging.Logger, level: int, source: Hashable, message: str, *args
    ) -> None:
        now = self._clock()
        window = self._windows.get(source)
        if window is None:
            window = self._windows[source] = _Window(now)
            if len(self._windows) > self.sources:
                self._windows.popitem(last=False)
        else:
            self._windows.move_to_end(source)
        if now - window.started >= self.window_s:
            told, since = window.suppressed, now - window.started
            window.started, window.lines, window.suppressed = now, 0, 0
            if told:
                message += f" (and %d more like it from {self.who} in the last %.0f s)"
                args = (*args, told, since)
        if window.lines >= self.lines:
            window.suppressed += 1
            return
        window.lines += 1
        logger.log(level, message, *args)

    def forget(self, source: Hashable, logger: logging.Logger | None = None) -> None:
        """Drop a source (a connection that ended); says what it left untold, if anything."""
        window = self._windows.pop(source, None)
        if window is not None and window.suppressed and logger is not None:
            logger.warning(
                "%s: %d more lines like its last were left out of the log in its last %.0f s "
                "(at most %d per %g s)",
                source,
                window.suppressed,
                self._clock() - window.started,
                self.lines,
                self.window_s,
            )
