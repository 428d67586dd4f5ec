"""Transitions as columns of NumPy arrays: the layout the DQN's replay ring and the
demonstration store (``demos.py``) both keep, and the batches they are drawn as."""

from typing import NamedTuple

import numpy as np


class Batch(NamedTuple):
    """Transitions (s, a, r, s', done): s = (obs, last_action), s' = (next_obs, next_last_action).

    For one-step transitions next_last_action is the action; an n-step transition sums
    ``steps`` discounted rewards and bootstraps from the state ``steps`` actions later.
    """

    obs: np.ndarray
    last_action: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    done: np.ndarray
    next_last_action: np.ndarray
    steps: np.ndarray


def allocate(capacity: int, width: int, obs_dtype: type = np.float32) -> Batch:
    """Zeroed columns for ``capacity`` transitions of observations ``width`` wide
    (``obs_dtype``: float32 features, or an image learner's int64 frame serials)."""
    return Batch(
        obs=np.zeros((capacity, width), dtype=obs_dtype),
        last_action=np.zeros(capacity, dtype=np.int32),
        action=np.zeros(capacity, dtype=np.int32),
        reward=np.zeros(capacity, dtype=np.float32),
        next_obs=np.zeros((capacity, width), dtype=obs_dtype),
        done=np.zeros(capacity, dtype=np.bool_),
        next_last_action=np.zeros(capacity, dtype=np.int32),
        steps=np.zeros(capacity, dtype=np.int16),
    )


def row_bytes(width: int, obs_dtype: type = np.float32) -> int:
    """The bytes one transition takes in those columns."""
    return sum(a.itemsize * (a.size or 1) for a in allocate(1, width, obs_dtype))
