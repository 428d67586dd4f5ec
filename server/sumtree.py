"""A sum tree over priorities, for proportional prioritized replay (Schaul et al., 2016).

Leaves hold each transition's priority**alpha; every inner node holds the sum of its two
children, so drawing a transition with probability proportional to its priority is a walk
from the root, O(log n). Both updates and draws are vectorised over a whole batch: one NumPy
operation per tree level, not a Python loop per transition; but one leaf, as each stored
transition sets, is a walk of scalars (about 5 against 80 us for 50,000 leaves).
"""

import numpy as np


class SumTree:
    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"Invalid sum tree capacity: {capacity}")
        self.capacity = capacity
        self._leaves = 1 << max(0, (capacity - 1).bit_length())  # a power of two >= capacity
        self._tree = np.zeros(2 * self._leaves, dtype=np.float64)

    @property
    def total(self) -> float:
        return float(self._tree[1])

    def values(self, index: np.ndarray) -> np.ndarray:
        return self._tree[np.asarray(index) + self._leaves]

    def set(self, index: np.ndarray, value: np.ndarray) -> None:
        """Set leaves ``index`` to ``value`` (a repeated index keeps its last value)."""
        pos = np.asarray(index, dtype=np.int64) + self._leaves
        self._tree[pos] = value
        if pos.size == 1:  # one stored transition: a walk of scalars, 20x cheaper than arrays
            self._climb(int(pos[0]) // 2)
            return
        # Every leaf is at the same depth, so all positions climb a level together. A parent
        # reached twice is just recomputed twice, from the same children: no need to dedupe.
        pos = pos // 2
        while pos.size and pos[0] >= 1:
            self._tree[pos] = self._tree[2 * pos] + self._tree[2 * pos + 1]
            pos = pos // 2

    def _climb(self, node: int) -> None:
        tree = self._tree
        while node:
            tree[node] = tree[2 * node] + tree[2 * node + 1]
            node //= 2

    def find(self, mass: np.ndarray, size: int) -> np.ndarray:
        """The leaf where each cumulative ``mass`` (in [0, total)) falls; never past ``size``."""
        mass = np.array(mass, dtype=np.float64)
        pos = np.ones(mass.shape, dtype=np.int64)
        while pos[0] < self._leaves:  # in place: each NumPy call costs more than its work
            pos <<= 1
            left = self._tree[pos]
            right = mass >= left
            np.subtract(mass, left, out=mass, where=right)
            pos += right
        # Rounding can walk onto an empty leaf at the very end: clamp to the filled range.
        return np.minimum(pos - self._leaves, size - 1)
