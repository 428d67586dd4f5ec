"""Each algorithm's learner, by the ``Algorithm`` a brain's hyperparameters name.

What every algorithm shares is the training process around its learner (``trainer``: the fair
queue, rounds in slices, checkpoints, weights for the serving process, metrics); what is its
own is a package of its own (``dqn``, ``ppo``) with a learner class that speaks the trainer's
interface (``server/learning/dqn/learner.Learner``'s methods). A third algorithm is a new
package and a row here, and its keys in ``protocol/hyperparameters.py``. The classes are
imported when asked for: they bring torch, which only a training process loads.
"""

import importlib
from typing import Any

from protocol.hyperparameters import Algorithm

LEARNERS = {
    Algorithm.DQN: "server.learning.dqn.learner:Learner",
    Algorithm.PPO: "server.learning.ppo.learner:PPOLearner",
}


def learner_class(algorithm: Algorithm) -> Any:
    """The learner class of ``algorithm`` (its module imported now)."""
    module, name = LEARNERS[algorithm].split(":")
    return getattr(importlib.import_module(module), name)
