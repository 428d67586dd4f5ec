"""Experience replay: a fixed-capacity NumPy ring of transitions, uniform or prioritized.

Observations are stored as encoded features (float32), actions as ints; the action part of
the state is encoded at sample time, so a transition costs 8 * width + 19 bytes, plus 8 for
its priority and 8 for its sum tree leaf once prioritized sampling starts
(``bytes_per_transition``). The arrays are allocated zeroed; the OS maps their pages on first
write, so resident memory grows with the transitions stored, not with the capacity. Budgets
count the whole allocation, though (``allocated_bytes``): a buffer may fill.

Capacity changes are cheap, so a game that sends another BufferSize now and then (or on
every call) costs nothing: the arrays keep their ``room`` (the largest capacity asked for),
and the buffer holds the newest ``capacity`` transitions written into them, a window that
moves round the ring. Only a capacity above the room allocates and copies.

Prioritized replay (Schaul et al., 2016, proportional variant): a new transition gets the
largest priority seen so far, a sampled one gets |TD error| + PRIORITY_EPSILON; transition i
is drawn with probability p_i^alpha / sum p^alpha and its update weighted by
(N * P(i))^-beta / max w. On match-to-sample it is what lets a DQN learn from the one or two
rewarded transitions random exploration finds (benchmarks/match_to_sample.py).
"""

from typing import NamedTuple

import numpy as np

from server.learning.dqn import sumtree
from server.learning.dqn.sumtree import SumTree
from server.learning.shared.rows import Batch, allocate, row_bytes

PRIORITY_EPSILON = 0.01  # keeps every transition drawable once its TD error is ~0


class Sample(NamedTuple):
    """A drawn batch, where it came from, and its importance weights (ones when uniform)."""

    batch: Batch
    index: np.ndarray
    weight: np.ndarray


class ReplayBuffer:
    """Ring buffer; the oldest transition leaves once ``capacity`` are held.

    Only the trainer process touches it, from one thread: no locking.
    """

    def __init__(self, capacity: int, obs_width: int, obs_dtype: type = np.float32):
        """``obs_dtype``: float32 features; an image learner's rows are int64 frame serials
        (``server/common/frames.py``)."""
        if capacity < 1 or obs_width < 1:
            raise ValueError(f"Invalid replay buffer: capacity {capacity}, width {obs_width}")
        self.capacity = capacity
        self.obs_width = obs_width
        self.obs_dtype = obs_dtype
        self._allocate(capacity)
        self._alpha: float | None = None  # the alpha the tree holds p**alpha for
        self._max_priority = 1.0

    def _allocate(self, room: int) -> None:
        self.room = room
        self._arrays = allocate(room, self.obs_width, self.obs_dtype)
        self._priority = np.zeros(room, dtype=np.float64)
        self._tree = SumTree(room)
        self._next = 0  # where the next transition goes
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def window(self) -> np.ndarray:
        """Where the held transitions are, oldest first."""
        return (np.arange(self._size) + self._next - self._size) % self.room

    def add(
        self,
        obs: np.ndarray,
        last_action: int,
        action: int,
        reward: float,
        next_obs: np.ndarray,
        done: bool,
        next_last_action: int | None = None,
        steps: int = 1,
    ) -> None:
        i = self._next
        if self._size == self.capacity:
            self._forget((i - self.capacity) % self.room)  # the oldest leaves the window
        a = self._arrays
        a.obs[i], a.last_action[i], a.action[i] = obs, last_action, action
        a.reward[i], a.next_obs[i], a.done[i] = reward, next_obs, done
        a.next_last_action[i] = action if next_last_action is None else next_last_action
        a.steps[i] = steps
        self._priority[i] = self._max_priority
        if self._alpha is not None:
            self._tree.set(np.array([i]), np.array([self._max_priority**self._alpha]))
        self._next = (i + 1) % self.room
        self._size = min(self._size + 1, self.capacity)

    def oldest_obs(self) -> np.ndarray:
        """The oldest held transition's observation row."""
        return self._arrays.obs[(self._next - self._size) % self.room]

    def drop_oldest(self) -> None:
        """The oldest held transition leaves (its frames have: ``server/common/frames.py``)."""
        if self._size:
            self._forget((self._next - self._size) % self.room)
            self._size -= 1

    def _forget(self, index: int | np.ndarray) -> None:
        """Positions that left the window: no longer drawn."""
        if self._alpha is not None:
            index = np.atleast_1d(index)
            self._tree.set(index, np.zeros(len(index)))

    def sample(
        self,
        batch_size: int,
        rng: np.random.Generator,
        alpha: float | None = None,
        beta: float = 0.0,
    ) -> Sample:
        """``batch_size`` transitions with replacement: uniform, or prioritized with ``alpha``."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        if alpha is None:
            k = rng.integers(0, self._size, size=batch_size)
            # A full ring is the window itself, in any order: draw positions directly.
            index = k if self._size == self.room else (self._next - self._size + k) % self.room
            weight = np.ones(batch_size, dtype=np.float32)
        else:
            if alpha != self._alpha:
                self._retree(alpha)
            total = self._tree.total
            index = self._tree.find(rng.random(batch_size) * total, self.room)
            # Rounding can end a walk on a leaf outside the window: take the newest instead.
            outside = self._tree.values(index) == 0
            index[outside] = (self._next - 1) % self.room
            probability = self._tree.values(index) / total
            weight = (self._size * probability) ** -beta
            weight = (weight / weight.max()).astype(np.float32)
        return Sample(Batch(*(array[index] for array in self._arrays)), index, weight)

    def update_priorities(self, index: np.ndarray, td_error: np.ndarray) -> None:
        """After a prioritized round: sampled transitions get |TD error| + epsilon."""
        priority = np.abs(td_error).astype(np.float64) + PRIORITY_EPSILON
        self._priority[index] = priority
        self._max_priority = max(self._max_priority, float(priority.max()))
        if self._alpha is not None:
            self._tree.set(index, priority**self._alpha)

    def resize(self, capacity: int) -> None:
        """Change capacity, keeping the newest transitions that fit.

        Within the room: no copy, only the transitions that no longer fit are forgotten (cost
        in proportion to them). Above it: new arrays of exactly ``capacity``, and a copy.
        """
        if capacity < 1:
            raise ValueError(f"Invalid replay buffer capacity: {capacity}")
        if capacity <= self.room:
            dropped = self._size - capacity
            if dropped > 0:
                self._forget(self.window()[:dropped])
                self._size = capacity
            self.capacity = capacity
            return
        order = self.window()
        arrays, priority = self._arrays, self._priority
        self._allocate(capacity)
        for old, new in zip(arrays, self._arrays, strict=True):
            new[: len(order)] = old[order]
        self._priority[: len(order)] = priority[order]
        self.capacity = capacity
        self._size, self._next = len(order), len(order) % capacity
        if self._alpha is not None:
            self._retree(self._alpha)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The ring as it is, for a checkpoint: views (no copy), up to the last slot written
        unless the ring has wrapped, with where the window lies."""
        length = self.room if self._size == self.room or self._next < self._size else self._next
        arrays = {name: array[:length] for name, array in self._arrays._asdict().items()}
        arrays["priority"] = self._priority[:length]
        arrays["ring"] = np.array([self._next, self._size, self._max_priority], np.float64)
        return arrays

    def load_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Refill an empty buffer from ``to_arrays``: the ring as it was, so that sampling goes
        on as it would have; or, if it held more than this buffer's capacity, the newest that
        fit. ValueError if the arrays are not a buffer of this width."""
        try:
            ring = arrays["ring"]
            next_, size, max_priority = int(ring[0]), int(ring[1]), float(ring[2])
            length = len(arrays["reward"])
            if length <= self.room and size <= self.capacity:
                order = np.arange(length)  # slot by slot
                self._size, self._next = size, next_ % self.room
            else:
                order = (np.arange(size) + next_ - size) % max(length, 1)
                order = order[max(0, len(order) - self.capacity) :]  # oldest first, the newest
                self._size, self._next = len(order), len(order) % self.room
            for name, array in self._arrays._asdict().items():
                source = arrays[name]
                if source.shape[1:] != array.shape[1:] or len(source) != length:
                    raise ValueError(f"its {name} has shape {source.shape}")
                array[: len(order)] = source[order]
            self._priority[: len(order)] = arrays["priority"][order]
        except (KeyError, IndexError, TypeError) as error:
            raise ValueError(f"not a replay buffer: {error!r}") from None
        self._max_priority = max_priority
        if self._alpha is not None:
            self._retree(self._alpha)

    def _retree(self, alpha: float) -> None:
        """Rebuild the sum tree for ``alpha`` (first prioritized draw, or alpha changed)."""
        self._alpha = alpha
        held = self.window()
        self._tree = SumTree(self.room)
        self._tree.set(held, self._priority[held] ** alpha)


def bytes_per_transition(
    obs_width: int, prioritized: bool = True, obs_dtype: type = np.float32
) -> int:
    """Resident bytes one stored transition adds (benchmarks/memory.py measures it): its
    arrays, its priority, and with prioritized sampling its leaf of the sum tree (8 bytes
    each; the tree's inner nodes add about a thirty-second of a leaf). An image brain's frames
    come on top (``frame_bytes``)."""
    return row_bytes(obs_width, obs_dtype) + 8 + (8 if prioritized else 0)


def allocated_bytes(room: int, obs_width: int, obs_dtype: type = np.float32) -> int:
    """Bytes a buffer of ``room`` allocates, all of which it may come to use: the arrays, the
    priorities and the sum tree."""
    return room * (row_bytes(obs_width, obs_dtype) + 8) + sumtree.allocated_bytes(room)
