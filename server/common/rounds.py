"""What every algorithm's learner tells its training process of a round (an update)."""

from typing import NamedTuple


class RoundOutcome(NamedTuple):
    """What one training round did."""

    loss: float
    epochs: int  # gradient steps
    buffer_fill: int  # what its buffer (a replay buffer, a rollout) holds after it
    seconds: float


class WeightsDiverged(ArithmeticError):
    """A round left non-finite weights; the learner went back to its last finite ones."""
