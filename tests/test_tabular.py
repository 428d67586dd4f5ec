"""Tests for the tabular Q-learning baseline (clients.tabular)."""

import pytest

from clients.match_to_sample import BOWL3_JUMP, CONE_WALK
from clients.tabular import (
    TabularQAgent,
    TabularResult,
    mean_fraction_of_optimal,
    run_tabular,
)


def test_update_arithmetic_on_hand_computed_case() -> None:
    agent = TabularQAgent(n_actions=3, gamma=0.8, alpha=0.5, seed=0)
    s, s2 = ("1011", 7), ("1011", 2)
    # Unvisited next state: target = 1 + 0.8 * 0 = 1; Q = 0 + 0.5 * (1 - 0) = 0.5.
    assert agent.update(s2, 2, 1.0, ("0001", 0)) == pytest.approx(0.5)
    # target = 0 + 0.8 * max(0, 0.5, 0) = 0.4; Q = 0 + 0.5 * 0.4 = 0.2.
    assert agent.update(s, 1, 0.0, s2) == pytest.approx(0.2)
    # Again: target still 0.4; Q = 0.2 + 0.5 * (0.4 - 0.2) = 0.3.
    assert agent.update(s, 1, 0.0, s2) == pytest.approx(0.3)
    assert agent.q_values(s) == pytest.approx((0.3, 0.0, 0.0))
    assert agent.q_values(s2) == pytest.approx((0.0, 0.5, 0.0))
    assert agent.q_values(("unseen", 0)) == (0.0, 0.0, 0.0)


def test_update_bootstraps_from_own_row_on_self_transition() -> None:
    agent = TabularQAgent(n_actions=2, gamma=0.5, alpha=1.0)
    s = ("x", 1)
    assert agent.update(s, 1, 1.0, s) == pytest.approx(1.0)  # 1 + 0.5 * 0
    assert agent.update(s, 1, 1.0, s) == pytest.approx(1.5)  # 1 + 0.5 * 1.0


def test_best_action_is_greedy_and_breaks_ties_at_random() -> None:
    agent = TabularQAgent(n_actions=8, seed=1)
    state = ("1111", CONE_WALK)
    # Unvisited: all actions tie, so the seeded RNG spreads choices over all of them.
    assert {agent.best_action(state) for _ in range(300)} == set(range(1, 9))
    agent.update(state, BOWL3_JUMP, 1.0, ("0101", BOWL3_JUMP))
    assert all(agent.best_action(state) == BOWL3_JUMP for _ in range(50))


def test_best_action_tie_breaking_is_seeded() -> None:
    def picks(seed: int) -> list[int]:
        agent = TabularQAgent(n_actions=8, seed=seed)
        return [agent.best_action(("0001", 0)) for _ in range(50)]

    assert picks(3) == picks(3)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"n_actions": 0},
        {"n_actions": 2.0},
        {"n_actions": 4, "gamma": 1.5},
        {"n_actions": 4, "alpha": 0},
    ],
)
def test_agent_rejects_bad_parameters(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        TabularQAgent(**kwargs)


def test_update_rejects_action_out_of_range() -> None:
    agent = TabularQAgent(n_actions=8)
    for bad in (0, 9):
        with pytest.raises(ValueError):
            agent.update(("0001", 0), bad, 0.0, ("0001", bad))


def test_run_tabular_seed_0_gives_its_pinned_result() -> None:
    # Pinned, so a change to the world, the agent's update or the seeding shows up here (the
    # old bounds held for any result). Seed 0 earns 6 of the 15 rewards its 30 steps allow.
    assert run_tabular(seed=0) == TabularResult(
        explore_rewards=11, exploit_rewards=6, exploit_steps=30, explore_steps=304
    )
    assert run_tabular(seed=0).fraction_of_optimal == pytest.approx(6 / 15)


def test_run_tabular_is_deterministic_under_a_seed() -> None:
    assert run_tabular(seed=4, explore_steps=200) == run_tabular(seed=4, explore_steps=200)


def test_run_tabular_rejects_bad_budgets() -> None:
    with pytest.raises(ValueError):
        run_tabular(seed=0, explore_steps=-1)
    with pytest.raises(ValueError):
        run_tabular(seed=0, exploit_steps=0)


def test_fraction_of_optimal_property() -> None:
    assert TabularResult(3, 9, 30, 100).fraction_of_optimal == pytest.approx(0.6)


def test_more_exploration_clearly_beats_less() -> None:
    seeds = range(20)
    short = mean_fraction_of_optimal(50, seeds)
    long = mean_fraction_of_optimal(1200, seeds)
    # Measured over seeds 0..99: about 11 % at 50 and 84 % at 1200.
    assert long > 0.6
    assert short < 0.3
    assert long > short + 0.4
