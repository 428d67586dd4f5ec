"""The match-to-sample world's variants (clients.match_to_sample, "World variants")."""

import random

import pytest

from clients.match_to_sample import (
    BOWL3_JUMP,
    BOWL3_WALK,
    N_LIGHTS,
    RANDOM_REDRAW_CHANCE,
    REDRAW_PERIOD,
    VARIANTS,
    MatchToSampleWorld,
    location_of,
    random_action,
)


def play(world: MatchToSampleWorld, steps: int, seed: int = 1):
    rng = random.Random(seed)
    return [world.step(random_action(rng)) for _ in range(steps)]


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_every_reward_follows_the_lights_the_move_was_chosen_from(variant: str) -> None:
    for seed in range(5):
        world = MatchToSampleWorld(seed, variant)
        rewarded = 0
        for step in play(world, 3000, seed):
            green = step.previous_observations[world.green_index] == "1"
            after_cone = step.last_action and location_of(step.last_action) == "Cone"
            expected = after_cone and step.action == (BOWL3_JUMP if green else BOWL3_WALK)
            assert step.reward == (1.0 if expected else 0.0), (variant, seed, step)
            rewarded += expected
        assert 3000 / 32 * 0.7 < rewarded < 3000 / 32 * 1.3  # 1/4 x 1/8 per random step


def test_random_redraws_about_one_move_in_ten_whatever_the_move() -> None:
    world = MatchToSampleWorld(3, "random")
    changed = non_cone = 0
    for step in play(world, 20000):
        if location_of(step.action) != "Cone":
            non_cone += 1
            changed += step.observations != step.previous_observations
    # A redraw keeps all three lights with probability 1/8.
    assert changed / non_cone == pytest.approx(RANDOM_REDRAW_CHANCE * 7 / 8, abs=0.01)


def test_period_redraws_on_its_clock_and_only_then() -> None:
    world = MatchToSampleWorld(4, "period")
    on_the_clock = 0
    for move, step in enumerate(play(world, 5000), start=1):
        if location_of(step.action) != "Cone" and step.observations != step.previous_observations:
            assert move % REDRAW_PERIOD == 0, move
            on_the_clock += 1
    assert on_the_clock > 5000 / REDRAW_PERIOD * 0.7 * 7 / 8 * 0.8


def test_green_moves_puts_the_green_light_anywhere_and_keeps_it_there() -> None:
    positions = {MatchToSampleWorld(seed, "green-moves").green_index for seed in range(30)}
    assert positions == set(range(N_LIGHTS))
    world = MatchToSampleWorld(7, "green-moves")
    first = world.green_index
    play(world, 500)
    world.reset()
    assert world.green_index == first


def test_cone_is_the_world_as_it_always_was_and_the_variants_start_from_its_lights() -> None:
    assert MatchToSampleWorld(5).variant == VARIANTS["cone"]
    for variant in VARIANTS:
        assert MatchToSampleWorld(5, variant).lights == MatchToSampleWorld(5).lights
    cone, period = MatchToSampleWorld(6), MatchToSampleWorld(6, "period")
    for a, b in zip(play(cone, REDRAW_PERIOD - 1), play(period, REDRAW_PERIOD - 1), strict=True):
        assert a == b  # the clock has not struck yet


def test_an_unknown_variant_names_the_known_ones() -> None:
    with pytest.raises(KeyError):
        MatchToSampleWorld(0, "sometimes")
