"""Helpers of the brain and learner tests: brains as the registry makes them, learners as a
training process builds them, without processes or sockets."""

from collections.abc import Callable

import torch

from protocol.hyperparameters import Hyperparameters
from server.brains.brain import Brain
from server.common.messages import Create, Created
from server.learning.dqn.learner import Learner


def generations() -> Callable[[], int]:
    """Generations as the registry gives them: 1, 2, 3, ..."""
    count = iter(range(1, 1_000_000))
    return lambda: next(count)


def learner_for(create: Create) -> Learner:
    """The learner a training process builds from a Create."""
    hp = Hyperparameters.model_validate(create.hyperparameters)
    return Learner(hp, create.obs_width, torch.device("cpu"), create.seed, create.weights)


def started(hp: Hyperparameters, seed: int = 0, width: int = 4) -> tuple[Brain, Learner]:
    """A brain whose learner exists, answering from the learner's first weights."""
    brain = Brain("b", hp, width, seed, generations())
    [create] = [m for m in brain.messages if isinstance(m, Create)]
    learner = learner_for(create)
    brain.created(Created("b", create.generation, learner.weights()))
    brain.messages.clear()
    return brain, learner
