"""A sum tree over priorities, for proportional prioritized replay (Schaul et al., 2016).

Leaves hold each transition's priority**alpha; every inner node holds the sum of its two
children, so drawing a transition with probability proportional to its priority is a walk
from the root, O(log n). Both updates and draws are vectorised over a whole batch: one NumPy
operation per tree level, not a Python loop per transition.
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
        # Every leaf is at the same depth, so all positions climb a level together. A parent
        # reached twice is just recomputed twice, from the same children: no need to dedupe.
        pos = pos // 2
        while pos.size and pos[0] >= 1:
            self._tree[pos] = self._tree[2 * pos] + self._tree[2 * pos + 1]
            pos = pos // 2

    def find(self, mass: np.ndarray, size: int) -> np.ndarray:
        """The leaf where each cumulative ``mass`` (in [0, total)) falls; never past ``size``."""
        mass = np.array(mass, dtype=np.float64)
        pos = np.ones(mass.shape, dtype=np.int64)
        while pos[0] < self._leaves:
            left = self._tree[2 * pos]
            right = mass >= left
            mass -= left * right
            pos = 2 * pos + right
        # Rounding can walk onto an empty leaf at the very end: clamp to the filled range.
        return np.minimum(pos - self._leaves, size - 1)
