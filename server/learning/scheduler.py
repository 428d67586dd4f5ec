"""Whose work a trainer does next: fair shares of its time, not turns.

Each brain with work waiting has used some of the trainer's time; the one that has used the
least goes next (the idea of Linux's completely fair scheduler). Two brains that always have
rounds due, one whose rounds take 100 ms and one whose rounds take 1 ms, each get half of the
trainer: the light one runs about 100 rounds for each of the heavy one's, instead of one (as
turns by count would give it). A brain that becomes ready after idling starts from the least
time any ready brain had used when the last pick was made, so idling earns no credit to burst
with later.
"""

import heapq
import itertools


class FairQueue:
    """Keys (brain names) that have work, ordered by the time they have used."""

    def __init__(self):
        self._used: dict[str, float] = {}
        self._ready: set[str] = set()
        self._heap: list[tuple[float, int, str]] = []
        self._order = itertools.count()  # ties go first come, first served
        self._now = 0.0  # the used time of the key picked last: the queue's virtual clock

    def __bool__(self) -> bool:
        return bool(self._ready)

    def __contains__(self, key: str) -> bool:
        return key in self._ready

    def used(self, key: str) -> float:
        return self._used.get(key, self._now)

    def ready(self, key: str) -> None:
        """``key`` has work (again); nothing if it is already waiting."""
        if key in self._ready:
            return
        used = max(self._used.get(key, self._now), self._now)
        self._used[key] = used
        self._ready.add(key)
        heapq.heappush(self._heap, (used, next(self._order), key))

    def pop(self) -> str:
        """The waiting key that has used the least time; it is no longer waiting."""
        self._drop_stale()
        used, _, key = heapq.heappop(self._heap)
        self._ready.discard(key)
        self._now = used
        return key

    def waiting(self) -> list[str]:
        """The waiting keys, the one that has used the least time first."""
        return sorted(self._ready, key=lambda key: self._used[key])

    def take(self, key: str) -> None:
        """``key`` is worked beside the one popped (a batched round): no longer waiting."""
        self._ready.discard(key)

    def charge(self, key: str, seconds: float) -> None:
        """``key`` used ``seconds`` of the trainer."""
        self._used[key] = self.used(key) + seconds
        if key in self._ready:  # its heap entry is stale now: queue it under its new time
            heapq.heappush(self._heap, (self._used[key], next(self._order), key))

    def forget(self, key: str) -> None:
        self._ready.discard(key)
        self._used.pop(key, None)

    def _drop_stale(self) -> None:
        """Heap entries of keys no longer waiting, or waiting with another used time."""
        heap = self._heap
        while heap and (heap[0][2] not in self._ready or heap[0][0] != self._used[heap[0][2]]):
            heapq.heappop(heap)
