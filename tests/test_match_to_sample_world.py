"""Tests that pin the rules of the match-to-sample world (clients.match_to_sample)."""

import random

import pytest

from clients.match_to_sample import (
    ACTION_SPACE,
    BOWL3_JUMP,
    BOWL3_WALK,
    CONE_WALK,
    OBS_REDUCER,
    OPTIMAL_REWARD_RATE,
    MatchToSampleWorld,
    StepResult,
    location_of,
    random_action,
)

CONE_JUMP = ACTION_SPACE.key(Location="Cone", Body="Jump")
NON_CONE_ACTIONS = [a for a in ACTION_SPACE if location_of(a) != "Cone"]


def world_after_cone(green: bool, seed: int = 0) -> MatchToSampleWorld:
    """Return a world whose last action was the cone and whose green light is ``green``."""
    world = MatchToSampleWorld(seed)
    for _ in range(1000):
        world.step(CONE_WALK)
        if world.green == green:
            return world
    raise RuntimeError("green light never reached the wanted state")


def test_action_space_has_eight_actions() -> None:
    assert len(ACTION_SPACE) == 8
    assert ACTION_SPACE.group_names == ("Location", "Body")
    assert ACTION_SPACE.describe(BOWL3_WALK) == "Bowl3+Walk"
    assert ACTION_SPACE.describe(BOWL3_JUMP) == "Bowl3+Jump"
    assert ACTION_SPACE.describe(CONE_WALK) == "Cone+Walk"
    assert OPTIMAL_REWARD_RATE == 0.5


@pytest.mark.parametrize(("green", "rewarded"), [(True, BOWL3_JUMP), (False, BOWL3_WALK)])
def test_reward_exactly_on_cone_then_bowl3_with_correct_body(green: bool, rewarded: int) -> None:
    for action in ACTION_SPACE:
        world = world_after_cone(green)
        result = world.step(action)
        assert result.reward == (1.0 if action == rewarded else 0.0), ACTION_SPACE.describe(action)


@pytest.mark.parametrize("green", [True, False])
def test_cone_jump_counts_as_cone_touch_too(green: bool) -> None:
    world = MatchToSampleWorld(3)
    for _ in range(1000):
        world.step(CONE_JUMP)
        if world.green == green:
            break
    assert world.step(BOWL3_JUMP if green else BOWL3_WALK).reward == 1.0


@pytest.mark.parametrize("green", [True, False])
def test_no_reward_for_wrong_body_or_wrong_bowl(green: bool) -> None:
    wrong = [BOWL3_WALK if green else BOWL3_JUMP]
    wrong += [
        ACTION_SPACE.key(Location=b, Body=body)
        for b in ("Bowl1", "Bowl2")
        for body in ("Walk", "Jump")
    ]
    for action in wrong:
        assert world_after_cone(green).step(action).reward == 0.0


@pytest.mark.parametrize("previous", NON_CONE_ACTIONS)
def test_no_reward_for_bowl3_not_preceded_by_cone(previous: int) -> None:
    world = MatchToSampleWorld(5)
    world.step(previous)
    assert world.step(BOWL3_WALK if not world.green else BOWL3_JUMP).reward == 0.0


def test_second_bowl3_in_a_row_earns_nothing() -> None:
    # The cone must be touched again before the next reward.
    world = world_after_cone(True)
    assert world.step(BOWL3_JUMP).reward == 1.0
    assert world.step(BOWL3_JUMP).reward == 0.0


def test_first_action_after_reset_is_never_rewarded() -> None:
    for seed in range(20):
        world = MatchToSampleWorld(seed)
        assert world.last_action == 0
        correct = BOWL3_JUMP if world.green else BOWL3_WALK
        assert world.step(correct).reward == 0.0


def test_lights_change_only_on_cone_moves() -> None:
    world = MatchToSampleWorld(11)
    rng = random.Random(1)
    cone_changes = 0
    for _ in range(2000):
        before = world.lights
        action = random_action(rng)
        result = world.step(action)
        if location_of(action) != "Cone":
            assert world.lights == before
            assert result.observations == result.previous_observations
        elif world.lights != before:
            cone_changes += 1
    # A redraw keeps all three lights with probability 1/8, so most cone touches change them.
    assert cone_changes > 300


def test_cone_touch_redraws_lights_from_the_seeded_rng() -> None:
    draws = set()
    world = MatchToSampleWorld(2)
    for _ in range(200):
        draws.add(world.step(CONE_WALK).observations)
    assert len(draws) == 8  # all 2**3 light patterns show up


def test_observation_format_and_trailing_one() -> None:
    world = MatchToSampleWorld(4)
    seen = set()
    for _ in range(300):
        obs = world.step(CONE_JUMP).observations
        assert len(obs) == 4
        assert set(obs) <= {"0", "1"}
        assert obs[-1] == "1"
        assert obs[0] == ("1" if world.green else "0")
        assert obs[:3] == "".join("1" if on else "0" for on in world.lights)
        assert 0 < int(obs) / OBS_REDUCER < 1
        seen.add(obs)
    assert "0001" in seen and "1111" in seen
    assert OBS_REDUCER == 10000


def test_step_result_fields() -> None:
    world = MatchToSampleWorld(9)
    start = world.reset()
    first = world.step(BOWL3_WALK)
    assert isinstance(first, StepResult)
    assert first.previous_observations == start
    assert first.last_action == 0
    assert first.action == BOWL3_WALK
    second = world.step(CONE_WALK)
    assert second.last_action == BOWL3_WALK
    assert second.previous_observations == first.observations
    assert second.observations == world.observations
    assert world.last_action == CONE_WALK


def test_reset_forgets_last_action_and_returns_observations() -> None:
    world = MatchToSampleWorld(1)
    world.step(CONE_WALK)
    obs = world.reset()
    assert world.last_action == 0
    assert obs == world.observations
    assert len(world.lights) == 3 and all(isinstance(on, bool) for on in world.lights)


def test_determinism_under_a_seed() -> None:
    def trace(seed: int) -> list[StepResult]:
        world = MatchToSampleWorld(seed)
        rng = random.Random(99)
        return [world.reset()] + [world.step(random_action(rng)) for _ in range(500)]

    assert trace(7) == trace(7)
    assert trace(7) != trace(8)


def test_green_is_on_about_half_the_time() -> None:
    world = MatchToSampleWorld(123)
    touches = 4000
    greens = 0
    others = [0, 0]
    for _ in range(touches):
        world.step(CONE_WALK)
        greens += world.lights[0]
        others[0] += world.lights[1]
        others[1] += world.lights[2]
    for count in [greens, *others]:
        assert 0.45 < count / touches < 0.55


def test_optimal_policy_from_non_cone_state_earns_15_in_30() -> None:
    for seed in range(10):
        world = MatchToSampleWorld(seed)
        world.step(ACTION_SPACE.key(Location="Bowl1", Body="Jump"))
        rewards = sum(world.step(world.optimal_action()).reward for _ in range(30))
        assert rewards == 15


def test_optimal_policy_from_cone_state_earns_15_in_30() -> None:
    for seed in range(10):
        world = MatchToSampleWorld(seed)
        world.step(CONE_JUMP)
        assert world.optimal_action() in (BOWL3_WALK, BOWL3_JUMP)
        rewards = sum(world.step(world.optimal_action()).reward for _ in range(30))
        assert rewards == 15


def test_optimal_action_after_reset_is_the_cone() -> None:
    assert MatchToSampleWorld(0).optimal_action() == CONE_WALK


@pytest.mark.parametrize("bad", [0, 9, -3, True, 2.0])
def test_invalid_action_raises_and_leaves_world_unchanged(bad: object) -> None:
    world = MatchToSampleWorld(0)
    world.step(CONE_WALK)
    lights, last = world.lights, world.last_action
    with pytest.raises(ValueError):
        world.step(bad)  # type: ignore[arg-type]
    assert (world.lights, world.last_action) == (lights, last)


def test_random_action_covers_all_keys_and_is_seeded() -> None:
    def draws(seed: int) -> list[int]:
        rng = random.Random(seed)
        return [random_action(rng) for _ in range(400)]

    assert set(draws(0)) == set(ACTION_SPACE.keys())
    assert draws(0) == draws(0)
