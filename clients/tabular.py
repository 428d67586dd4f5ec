"""Tabular one-step Q-learning on the match-to-sample world: NeuroStudio's baseline.

NeuroStudio compared its DQN against plain tabular Q-learning on the same world
(:mod:`clients.match_to_sample`). The table is keyed by the Markov state
``(observations, last action)``; with 8 light patterns, 9 last-action values (0 = none)
and 8 actions it has at most 576 entries, and nothing is shared between them, so the
two irrelevant lights multiply the data the learner needs by four.

:func:`run_tabular` explores with uniformly random actions, learning from every
transition, then acts greedily for ``exploit_steps`` while still learning (as
NeuroStudio's loops did), and scores the greedy phase against the optimal rate.

Measured with ``python -m clients.tabular`` (:func:`mean_fraction_of_optimal` over seeds
0..99, exploit_steps=30, gamma=0.8, alpha=0.5, i.e. mean exploit rewards / 15):

    explore steps   mean fraction of optimal
    -------------   ------------------------
               50   11.3 %
              100   16.9 %
              150   22.5 %
              200   28.9 %
              304   42.0 %   (per-seed spread: 13 % .. 80 %, sd 16 points)
             1200   83.9 %   (per-seed spread: 60 % .. 100 %, sd 9 points)

A uniformly random policy scores 6.25 %. The 1200 figure matches the expected ballpark
(about 80 %); the 304 figure is far above the expected "about 9 %". The gap is not the
learning rate (alpha=0.1 gives 42.5 % / 91.4 %) nor learning during exploitation (off:
40.5 % / 83.4 %). A table keyed by the observations alone, without the last action, does
score 8.9 % at 304, but then only 14.3 % at 1200, because without the last action the task
is no longer Markov; no variant tried reproduced both reported numbers. The 42 % follows
from the rules: 304 random steps touch the cone about 76 times, spread over 16 post-cone
states (8 light patterns x 2 cone actions), so each is seen about 4.75 times and its one
rewarded action (of 8) has been tried in only about 1 - (7/8)**4.75 = 47 % of them.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Hashable, Iterable
from dataclasses import dataclass

from clients.match_to_sample import (
    ACTION_SPACE,
    OPTIMAL_REWARD_RATE,
    MatchToSampleWorld,
    random_action,
)

State = Hashable  # in this module: (observations string, last action)


class TabularQAgent:
    """One-step Q-learning over a table ``state -> [Q(state, a) for a in 1..n_actions]``.

    Unvisited states read as all-zero rows. Actions are keys ``1..n_actions``.
    """

    def __init__(
        self, n_actions: int, gamma: float = 0.8, alpha: float = 0.5, seed: int | str | None = None
    ) -> None:
        """Create an empty table; ``seed`` seeds the RNG that breaks ties."""
        if isinstance(n_actions, bool) or not isinstance(n_actions, int) or n_actions < 1:
            raise ValueError(f"n_actions must be an int >= 1, got {n_actions!r}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {alpha!r}")
        self.n_actions = n_actions
        self.gamma = gamma
        self.alpha = alpha
        self._rng = random.Random(seed)
        self._table: dict[State, list[float]] = {}

    def q_values(self, state: State) -> tuple[float, ...]:
        """Return ``Q(state, a)`` for actions ``1..n_actions`` (zeros if unvisited)."""
        row = self._table.get(state)
        return tuple(row) if row is not None else (0.0,) * self.n_actions

    def update(self, state: State, action: int, reward: float, next_state: State) -> float:
        """Apply ``Q(s,a) += alpha * (r + gamma * max_a' Q(s',a') - Q(s,a))``; return new Q."""
        index = self._index(action)
        # The task never ends, so every transition bootstraps from the next state.
        target = reward + self.gamma * max(self.q_values(next_state))
        row = self._table.setdefault(state, [0.0] * self.n_actions)
        row[index] += self.alpha * (target - row[index])
        return row[index]

    def best_action(self, state: State) -> int:
        """Return a greedy action for ``state``, breaking ties at random (seeded)."""
        values = self.q_values(state)
        best = max(values)
        # Random tie-breaking matters: unvisited states are all zeros, and always picking
        # action 1 there would make the greedy phase systematically worse than chance.
        tied = [i + 1 for i, value in enumerate(values) if value == best]
        return self._rng.choice(tied)

    def _index(self, action: int) -> int:
        if (
            isinstance(action, bool)
            or not isinstance(action, int)
            or not 1 <= action <= self.n_actions
        ):
            raise ValueError(f"action must be an int in 1..{self.n_actions}, got {action!r}")
        return action - 1


@dataclass(frozen=True)
class TabularResult:
    """Reward counts of one :func:`run_tabular` run."""

    explore_rewards: int
    exploit_rewards: int
    exploit_steps: int
    explore_steps: int

    @property
    def fraction_of_optimal(self) -> float:
        """Exploit rewards over what the optimal policy earns in as many steps."""
        return self.exploit_rewards / (OPTIMAL_REWARD_RATE * self.exploit_steps)


def run_tabular(
    seed: int,
    explore_steps: int = 304,
    exploit_steps: int = 30,
    gamma: float = 0.8,
    alpha: float = 0.5,
) -> TabularResult:
    """Explore randomly for ``explore_steps``, then act greedily for ``exploit_steps``.

    The world is seeded with ``seed``; the exploration and tie-breaking RNGs are derived
    from ``seed`` but separate from the world's, so changing the policy never changes
    which lights get drawn at the n-th cone touch.
    """
    if isinstance(explore_steps, bool) or not isinstance(explore_steps, int) or explore_steps < 0:
        raise ValueError(f"explore_steps must be an int >= 0, got {explore_steps!r}")
    if isinstance(exploit_steps, bool) or not isinstance(exploit_steps, int) or exploit_steps < 1:
        raise ValueError(f"exploit_steps must be an int >= 1, got {exploit_steps!r}")
    world = MatchToSampleWorld(seed)
    # String seeds are hashed deterministically (sha512) by random.Random, across runs.
    explore_rng = random.Random(f"tabular-explore-{seed}")
    agent = TabularQAgent(len(ACTION_SPACE), gamma, alpha, seed=f"tabular-agent-{seed}")
    explore_rewards = _run_phase(world, agent, explore_steps, lambda _: random_action(explore_rng))
    exploit_rewards = _run_phase(world, agent, exploit_steps, agent.best_action)
    return TabularResult(explore_rewards, exploit_rewards, exploit_steps, explore_steps)


def mean_fraction_of_optimal(
    explore_steps: int,
    seeds: Iterable[int] = range(100),
    exploit_steps: int = 30,
    gamma: float = 0.8,
    alpha: float = 0.5,
) -> float:
    """Return the mean :attr:`TabularResult.fraction_of_optimal` of ``run_tabular`` over seeds."""
    fractions = [
        run_tabular(seed, explore_steps, exploit_steps, gamma, alpha).fraction_of_optimal
        for seed in seeds
    ]
    if not fractions:
        raise ValueError("seeds must contain at least one seed, got none")
    return sum(fractions) / len(fractions)


def _run_phase(
    world: MatchToSampleWorld, agent: TabularQAgent, steps: int, policy: Callable[[State], int]
) -> int:
    """Run ``steps`` steps choosing actions with ``policy(state)``, learning from each."""
    rewards = 0
    for _ in range(steps):
        state = (world.observations, world.last_action)
        result = world.step(policy(state))
        agent.update(state, result.action, result.reward, (result.observations, result.action))
        rewards += int(result.reward)
    return rewards


if __name__ == "__main__":
    for budget in (50, 100, 150, 200, 304, 1200):
        print(f"{budget:>17}   {mean_fraction_of_optimal(budget):.1%}")
