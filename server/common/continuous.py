"""Continuous actions (protocol 1.2): between the game's units and the policy's.

A policy acts in a normalised space, -1..1 across each action's ActionLow..ActionHigh, so
that its first Gaussian (mean 0, standard deviation 1) spans the bounds whatever units the game
uses (a steering angle in degrees, a throttle in 0..1). A sample is clipped into the bounds
for the game, not squashed through tanh: the learner keeps the unclipped sample's exact
Gaussian probability (as Stable-Baselines3's PPO does), and an action the game played at a
bound of its own (a full-throttle override) still has a finite probability to learn from,
where tanh's inverse would be infinite there.
"""

import functools
import math

import numpy as np

from protocol.hyperparameters import Hyperparameters
from protocol.inbound import continuous_tolerance

# Where a policy's log standard deviations are held, in the serving process and the learner
# alike: from nearly none to e^2 (3.7 times the bounds' width, in the policy's -1..1), so that
# a runaway update cannot make a draw infinite.
LOG_STD_RANGE = (-20.0, 2.0)
HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)  # of a Gaussian's log density, per dimension


@functools.lru_cache(maxsize=256)
def _arrays(low: tuple[float, ...], high: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    return np.array(low, np.float64), np.array(high, np.float64)


def to_bounds(normalised: np.ndarray, hp: Hyperparameters) -> np.ndarray:
    """Policy values (any real numbers) as the game's: clipped to -1..1, then scaled to
    ActionLow..ActionHigh."""
    low, high = _arrays(*hp.bounds)
    clipped = np.clip(np.asarray(normalised, np.float64), -1.0, 1.0)
    return np.clip(low + (clipped + 1.0) * 0.5 * (high - low), low, high)


def from_bounds(values: tuple[float, ...], hp: Hyperparameters) -> np.ndarray:
    """The game's values (within its bounds) in the policy's -1..1."""
    low, high = _arrays(*hp.bounds)
    return np.clip(2.0 * (np.asarray(values, np.float64) - low) / (high - low) - 1.0, -1.0, 1.0)


def same_values(
    played: tuple[float, ...], answered: tuple[float, ...], hp: Hyperparameters
) -> bool:
    """Whether the values a game played are those it was answered (within a float32 copy's
    rounding)."""
    low, high = hp.bounds
    return all(
        abs(p - a) <= continuous_tolerance(a, lo, hi)
        for p, a, lo, hi in zip(played, answered, low, high, strict=True)
    )
