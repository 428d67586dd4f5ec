"""Experience replay: a fixed-capacity NumPy ring of transitions.

Observations are stored as encoded features (float32), actions as ints; the action part of
the state is encoded at sample time, so a transition costs 8 * width + 13 bytes. The
arrays are allocated zeroed at full capacity; the OS maps their pages on first write, so
resident memory grows with the transitions stored, not with the capacity.
"""

import threading
from typing import NamedTuple

import numpy as np


class Batch(NamedTuple):
    """Transitions (s, a, r, s', done) with s = (obs, last_action) and s' = (next_obs, action)."""

    obs: np.ndarray
    last_action: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    done: np.ndarray


class ReplayBuffer:
    """Ring buffer; the oldest transition is overwritten once full. Safe across two threads."""

    def __init__(self, capacity: int, obs_width: int):
        if capacity < 1 or obs_width < 1:
            raise ValueError(f"Invalid replay buffer: capacity {capacity}, width {obs_width}")
        self.capacity = capacity
        self.obs_width = obs_width
        self._lock = threading.Lock()
        self._arrays = _allocate(capacity, obs_width)
        self._next = 0  # where the next transition goes
        self._size = 0

    def __len__(self) -> int:
        return self._size

    @staticmethod
    def bytes_per_transition(obs_width: int) -> int:
        return sum(a.itemsize * (a.size or 1) for a in _allocate(1, obs_width))

    def add(
        self,
        obs: np.ndarray,
        last_action: int,
        action: int,
        reward: float,
        next_obs: np.ndarray,
        done: bool,
    ) -> None:
        with self._lock:
            i = self._next
            a = self._arrays
            a.obs[i], a.last_action[i], a.action[i] = obs, last_action, action
            a.reward[i], a.next_obs[i], a.done[i] = reward, next_obs, done
            self._next = (i + 1) % self.capacity
            self._size = min(self._size + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """``batch_size`` transitions drawn uniformly, with replacement (copies)."""
        with self._lock:
            if self._size == 0:
                raise ValueError("cannot sample from an empty replay buffer")
            idx = rng.integers(0, self._size, size=batch_size)
            return Batch(*(array[idx] for array in self._arrays))

    def resize(self, capacity: int) -> None:
        """Change capacity, keeping the newest transitions that fit."""
        with self._lock:
            keep = min(self._size, capacity)
            order = (np.arange(self._size - keep, self._size) + self._next - self._size) % max(
                self.capacity, 1
            )
            fresh = _allocate(capacity, self.obs_width)
            for old, new in zip(self._arrays, fresh, strict=True):
                new[:keep] = old[order]
            self._arrays, self.capacity = fresh, capacity
            self._size, self._next = keep, keep % capacity


def _allocate(capacity: int, width: int) -> Batch:
    return Batch(
        obs=np.zeros((capacity, width), dtype=np.float32),
        last_action=np.zeros(capacity, dtype=np.int32),
        action=np.zeros(capacity, dtype=np.int32),
        reward=np.zeros(capacity, dtype=np.float32),
        next_obs=np.zeros((capacity, width), dtype=np.float32),
        done=np.zeros(capacity, dtype=np.bool_),
    )
