"""A sum tree over priorities, for proportional prioritized replay (Schaul et al., 2016).

Leaves hold each transition's priority**alpha; every inner node holds the sum of its
children, so drawing a transition with probability proportional to its priority is a walk
from the root. The tree is wide rather than binary: each node has FANOUT children, and the
top level, up to TOP_MOST nodes, is searched with one cumulative sum. In NumPy each
operation costs more than its arithmetic, so fewer levels are cheaper: for the default
10,000 leaves, a draw of 64 is two levels instead of fourteen, and setting 64 priorities
after a round is one sum of their blocks instead of fourteen levels of pairs (about 54 against
165 us in all, draw and set, in one process). Both are vectorised over the whole batch; one
leaf, as each stored transition sets, is a walk of scalars.
"""

import itertools

import numpy as np

FANOUT = 32  # children of an inner node below the top
TOP_MOST = 1024  # most nodes in the top level: one cumulative sum over them is cheap


def level_sizes(capacity: int) -> list[int]:
    """Nodes per level, the leaves first: every level but the top is padded with zeros to
    whole blocks of FANOUT, so that a node's children are a row."""
    sizes, nodes = [], capacity
    while True:
        padded = -(-nodes // FANOUT) * FANOUT
        sizes.append(padded)
        nodes = padded // FANOUT
        if nodes <= TOP_MOST:
            return [*sizes, nodes]


def allocated_bytes(capacity: int) -> int:
    """What a tree of ``capacity`` leaves allocates (a float64 a node)."""
    return 8 * sum(level_sizes(capacity))


class SumTree:
    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"Invalid sum tree capacity: {capacity}")
        self.capacity = capacity
        self._levels = [np.zeros(size, np.float64) for size in level_sizes(capacity)]

    @property
    def total(self) -> float:
        return float(self._levels[-1].sum())

    def values(self, index: np.ndarray) -> np.ndarray:
        return self._levels[0][np.asarray(index)]

    def set(self, index: np.ndarray, value: np.ndarray) -> None:
        """Set leaves ``index`` to ``value`` (a repeated index keeps its last value)."""
        index = np.asarray(index, dtype=np.int64)
        levels = self._levels
        levels[0][index] = value
        if index.size == 1:  # one stored transition: scalars, cheaper than arrays
            node = int(index[0])
            for below, level in itertools.pairwise(levels):
                node //= FANOUT
                level[node] = below[node * FANOUT : (node + 1) * FANOUT].sum()
            return
        # A parent reached twice is just recomputed twice, from the same children.
        node = index
        for below, level in itertools.pairwise(levels):
            node = node // FANOUT
            level[node] = below.reshape(-1, FANOUT)[node].sum(axis=1)

    def find(self, mass: np.ndarray, size: int) -> np.ndarray:
        """The leaf where each cumulative ``mass`` (in [0, total)) falls; never past ``size``."""
        mass = np.asarray(mass, dtype=np.float64)
        levels = self._levels
        top = levels[-1]
        cumulative = np.cumsum(top)
        # The first node whose cumulative sum passes the mass, and the mass left inside it.
        node = np.minimum(np.searchsorted(cumulative, mass, side="right"), len(top) - 1)
        rest = mass - (cumulative[node] - top[node])
        rows = np.arange(len(node))
        for level in levels[-2::-1]:
            children = level.reshape(-1, FANOUT)[node]
            inner = np.cumsum(children, axis=1)
            child = np.minimum((inner <= rest[:, None]).sum(axis=1), FANOUT - 1)
            rest -= inner[rows, child] - children[rows, child]
            node = node * FANOUT + child
        # Rounding can walk onto an empty leaf at the very end: clamp to the filled range.
        return np.minimum(node, size - 1)
