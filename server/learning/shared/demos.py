"""Demonstrations kept apart from what the agent learns from on its own, for either algorithm.

Hester et al., "Deep Q-learning from Demonstrations" (AAAI 2018) keep an expert's transitions
for good, sample them beside the agent's own, and learn from each both its one-step and its
n-step return, plus a large-margin term (``qnet.margin_loss``); a PPO brain clones them
(``server/learning/ppo/learner.py``). This store is that memory: a ring of its own, so the
agent's transitions never push a demonstration out (only a newer demonstration does, beyond
its capacity). It keeps the continuous actions' values too (in the policy's -1..1).

Each demonstrated step is stored once, one-step, as it arrives. Its n-step return is built when
it is drawn, by following each row's link to the demonstration that came next in the same
episode (the same instance, starting where it ended): a demonstration whose successor has not
arrived yet, or left the ring, bootstraps sooner, from fewer steps. Links only point forward in
time, and the ring overwrites its oldest row, so no link ever points at a reused row.
"""

from typing import Any, NamedTuple

import numpy as np

from protocol.hyperparameters import Hyperparameters
from server.common.messages import Transition
from server.learning.shared.rows import Batch, allocate, row_bytes

NO_SUCCESSOR = -1


class Shown(NamedTuple):
    """Demonstrated steps for imitation: the states and what the teacher did in them."""

    obs: np.ndarray
    last_action: np.ndarray
    action: np.ndarray
    continuous: np.ndarray  # (n, ContinuousActions)


class Drawn(NamedTuple):
    """Demonstrations as drawn: their one-step transitions, and from the same states and
    actions their n-step returns (``steps`` rewards summed, bootstrapped after them)."""

    one_step: Batch
    n_step: Batch


class DemoStore:
    """Only the trainer process touches it, from one thread."""

    def __init__(self, capacity: int, obs_width: int, continuous: int = 0):
        self.capacity = capacity
        self.obs_width = obs_width
        self._rows = allocate(capacity, obs_width)
        self._continuous = np.zeros((capacity, continuous), np.float32)
        self._truncated = np.zeros(capacity, np.bool_)
        self._successor = np.full(capacity, NO_SUCCESSOR, np.int64)
        self._newest_of: dict[int, int] = {}  # each instance's episode in progress: its row
        self._next = 0
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def window(self) -> np.ndarray:
        """Where the held demonstrations are, oldest first."""
        return (np.arange(self._size) + self._next - self._size) % self.capacity

    def add(self, t: Transition) -> None:
        """A one-step demonstration (unpacked: its observations arrays)."""
        i = self._next
        if self._size == self.capacity:  # the oldest leaves; nothing links to it
            self._newest_of = {k: v for k, v in self._newest_of.items() if v != i}
        r = self._rows
        r.obs[i], r.last_action[i], r.action[i], r.reward[i] = (
            t.obs,
            t.last_action,
            t.action,
            t.reward,
        )
        r.next_obs[i], r.done[i], r.steps[i] = t.next_obs, t.done, 1
        r.next_last_action[i] = t.action if t.next_last_action is None else t.next_last_action
        self._truncated[i] = t.truncated
        self._continuous[i] = t.continuous
        self._successor[i] = NO_SUCCESSOR
        before = self._newest_of.pop(t.instance, None)
        if before is not None and self._continues(before, i):
            self._successor[before] = i
        if not (t.done or t.truncated):
            self._newest_of[t.instance] = i
        self._next = (i + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)

    def _continues(self, before: int, row: int) -> bool:
        r = self._rows
        return bool(
            r.next_last_action[before] == r.last_action[row]
            and np.array_equal(r.next_obs[before], r.obs[row])
        )

    def _draw(self, count: int, rng: np.random.Generator) -> np.ndarray:
        k = rng.integers(0, self._size, size=count)
        return (self._next - self._size + k) % self.capacity

    def shown(self, count: int, rng: np.random.Generator) -> Shown:
        """``count`` demonstrated steps drawn uniformly with replacement, for imitation."""
        index, r = self._draw(count, rng), self._rows
        return Shown(r.obs[index], r.last_action[index], r.action[index], self._continuous[index])

    def sample(self, count: int, rng: np.random.Generator, gamma: float, n: int) -> Drawn:
        """``count`` demonstrations drawn uniformly with replacement, with n-step returns."""
        index = self._draw(count, rng)
        r = self._rows
        one_step = Batch(*(array[index] for array in r))
        reward = r.reward[index].astype(np.float64)
        last, steps = index.copy(), np.ones(count, np.int64)
        for j in range(1, n):
            successor = self._successor[last]
            going = (successor != NO_SUCCESSOR) & ~r.done[last] & ~self._truncated[last]
            if not going.any():
                break
            last = np.where(going, successor, last)
            reward += np.where(going, gamma**j * r.reward[last], 0.0)
            steps += going
        n_step = Batch(
            one_step.obs,
            one_step.last_action,
            one_step.action,
            reward.astype(np.float32),
            r.next_obs[last],
            r.done[last],
            r.next_last_action[last],
            steps.astype(np.int16),
        )
        return Drawn(one_step, n_step)

    def resized(self, capacity: int) -> "DemoStore":
        """A store of ``capacity`` holding the newest demonstrations that fit."""
        made = DemoStore(capacity, self.obs_width, self._continuous.shape[1])
        made.load_arrays(self.to_arrays())
        return made

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The demonstrations oldest first, each link as a position in that order: for a
        checkpoint (episodes in progress start afresh when it is loaded)."""
        order = self.window()
        position = np.full(self.capacity, NO_SUCCESSOR, np.int64)
        position[order] = np.arange(len(order))
        successor = self._successor[order]
        arrays = {name: array[order] for name, array in self._rows._asdict().items()}
        arrays["truncated"] = self._truncated[order]
        arrays["continuous"] = self._continuous[order]
        arrays["successor"] = np.where(successor == NO_SUCCESSOR, NO_SUCCESSOR, position[successor])
        return arrays

    def load_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Refill an empty store from ``to_arrays``: the newest that fit. ValueError if they
        are not demonstrations of this width."""
        try:
            length = len(arrays["reward"])
            keep = min(length, self.capacity)
            first = length - keep
            for name, array in self._rows._asdict().items():
                source = arrays[name]
                if source.shape[1:] != array.shape[1:] or len(source) != length:
                    raise ValueError(f"its {name} has shape {source.shape}")
                array[:keep] = source[first:]
            self._truncated[:keep] = arrays["truncated"][first:]
            continuous = arrays.get("continuous", np.zeros((length, 0), np.float32))
            if continuous.shape != (length, self._continuous.shape[1]):
                raise ValueError(f"its continuous values have shape {continuous.shape}")
            self._continuous[:keep] = continuous[first:]
            successor = arrays["successor"][first:].astype(np.int64) - first
            self._successor[:keep] = np.where(successor < 0, NO_SUCCESSOR, successor)
            if keep and self._successor[:keep].max() >= keep:
                raise ValueError("a link points past the demonstrations")
        except (KeyError, IndexError, TypeError) as error:
            raise ValueError(f"not demonstrations: {error!r}") from None
        self._size, self._next = keep, keep % self.capacity


def demo_bytes(capacity: int, obs_width: int, continuous: int = 0) -> int:
    """What a store of ``capacity`` allocates: its rows, its truncation flags and links, and
    its continuous values."""
    return capacity * (row_bytes(obs_width) + 9 + 4 * continuous)


# A checkpoint's learner arrays hold a store's as "demos.<name>" (server/storage/checkpoints.py).
_PREFIX = "demos."


class Demonstrations:
    """A learner's demonstrations, and whether its pre-training on them is due: what both
    learners keep of them, in one place. The store is made by the first demonstration."""

    def __init__(self, obs_width: int):
        self.obs_width = obs_width
        self.store: DemoStore | None = None
        # Due at the learner's first own transition after demonstrations; ``pretrained``:
        # that transition came, so the chance has been taken or has passed.
        self.pretrain_due = False
        self.pretrained = False

    def __len__(self) -> int:
        return len(self.store) if self.store is not None else 0

    def take(self, transition: Transition, hp: Hyperparameters) -> bool:
        """Keep ``transition`` if it is a demonstration (True); else it is the learner's
        own, and the first of those makes the pre-training due if demonstrations came first."""
        if transition.demonstration:
            if self.store is None:
                self.store = DemoStore(hp.demo_buffer_size, self.obs_width, hp.continuous_actions)
            self.store.add(transition)
            return True
        if not self.pretrained:
            self.pretrained = True
            self.pretrain_due = self.store is not None and hp.demo_pretrain_steps > 0
        return False

    def configure(self, hp: Hyperparameters) -> None:
        if self.store is not None and hp.demo_buffer_size != self.store.capacity:
            self.store = self.store.resized(hp.demo_buffer_size)

    def pretraining(self, hp: Hyperparameters) -> bool:
        """Whether the learner's next round is its pre-training (then no longer due)."""
        if not (self.pretrain_due and hp.demo_pretrain_steps):
            return False
        self.pretrain_due = False
        return True

    def checkpoint(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """The arrays a learner's checkpoint holds of them (always: with or without its
        buffer, for a person's time went into them) and the facts for its meta.json."""
        arrays = {}
        if self.store is not None:
            arrays = {_PREFIX + name: a for name, a in self.store.to_arrays().items()}
        facts = {
            "demonstrations": len(self),
            "pretrained": self.pretrained,
            "pretrain_due": self.pretrain_due,
        }
        return arrays, facts

    @classmethod
    def from_checkpoint(
        cls,
        hp: Hyperparameters,
        obs_width: int,
        arrays: dict[str, np.ndarray],
        facts: dict[str, Any],
    ) -> "Demonstrations":
        """What a checkpoint holds (older ones: none, and no pre-training due). ValueError if
        its arrays do not fit a brain of ``obs_width`` and ``hp``'s continuous actions."""
        made = cls(obs_width)
        held = {k[len(_PREFIX) :]: v for k, v in arrays.items() if k.startswith(_PREFIX)}
        if held:
            made.store = DemoStore(hp.demo_buffer_size, obs_width, hp.continuous_actions)
            made.store.load_arrays(held)
        made.pretrained = bool(facts.get("pretrained", True))
        made.pretrain_due = bool(facts.get("pretrain_due", False))
        return made
