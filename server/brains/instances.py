"""What a brain remembers of each NPC that drives it (protocol 1.2, "Several NPCs on one brain").

Any number of NPCs, on one connection or several, may drive one brain; a call's ``Instance``
(absent: its connection's id) says which. Each has its own episode: the observation it last
sent, the features that encoded it, an image brain's frame stack, its n-step chain, the action
the brain last proposed to it, and its episode's return. Two NPCs' steps are never paired into
one transition. A brain holds at most ``MaxInstances`` of them; past it, the one unheard from
longest is forgotten (its n-step chain stored first, bootstrapping from where it stops).
"""

import collections
import random
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from protocol.inbound import Observation
from server.common.frames import FrameHistory
from server.learning.dqn.nstep import NStepAccumulator


@dataclass
class Trajectory:
    """One NPC's episode in progress, as its brain remembers it between calls."""

    # Its number in the transitions it sends (an on-policy learner's trajectories): random,
    # so the NPCs of gateways that share one learner never take each other's.
    number: int = 0
    named: bool = True  # the game named it; else it is a connection's, and ends with it
    last_observations: Observation | None = None  # None: its next call starts an episode
    features: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    history: FrameHistory | None = None  # an image brain's stack
    nstep: NStepAccumulator = field(default_factory=NStepAccumulator)
    answered: int | None = None  # the policy's action in its last answer, if any
    # Its last answer's continuous values, as sent, and the policy's unclipped sample behind
    # them (server/common/continuous.py): what the transition learns from if they are played.
    answered_values: tuple[float, ...] | None = None
    proposed: tuple[float, ...] | None = None
    # A PPO brain's: the log probability its policy gave the whole of its last answer, and
    # the LastAction of the state it answered (the state is its features and that action).
    proposed_log_prob: float | None = None
    answered_with: int | None = None
    episode_return: float = 0.0
    episode_length: int = 0

    def forget_episode(self) -> None:
        """The network changed under it: nothing it remembers fits the new one."""
        self.nstep.clear()
        self.history = None
        self.answered = None
        self.answered_values = self.proposed = self.proposed_log_prob = None
        self.answered_with = None


class Instances:
    """A brain's trajectories by instance name, the least recently heard from first."""

    def __init__(self, most: int):
        self.most = most
        self._by_name: collections.OrderedDict[str, Trajectory] = collections.OrderedDict()

    def __len__(self) -> int:
        return len(self._by_name)

    def __iter__(self) -> Iterator[Trajectory]:
        return iter(list(self._by_name.values()))

    def items(self) -> list[tuple[str, Trajectory]]:
        return list(self._by_name.items())

    def find(self, name: str) -> Trajectory | None:
        """``name``'s trajectory if it has one, touching nothing."""
        return self._by_name.get(name)

    def take(self, name: str, named: bool = True) -> tuple[Trajectory, list[Trajectory]]:
        """``name``'s trajectory (a new one on its first call), now the most recent, and the
        ones forgotten to make room for it."""
        trajectory = self._by_name.pop(name, None)
        if trajectory is None:
            trajectory = Trajectory(random.getrandbits(62), named=named)
        self._by_name[name] = trajectory
        forgotten = []
        while len(self._by_name) > self.most:
            forgotten.append(self._by_name.popitem(last=False)[1])
        return trajectory, forgotten

    def pop(self, name: str) -> Trajectory | None:
        return self._by_name.pop(name, None)

    def clear(self) -> None:
        self._by_name.clear()
