"""Tests for clients.actionspace: key numbering, round trips and input validation."""

import itertools

import pytest

from clients.actionspace import ActionSpace, define_action_space

MATCH_GROUPS = {"Location": ("Bowl1", "Bowl2", "Bowl3", "Cone"), "Body": ("Walk", "Jump")}


def test_match_to_sample_space_has_eight_keys_in_product_order() -> None:
    space = define_action_space(MATCH_GROUPS)
    assert len(space) == 8
    assert space.size == 8
    assert space.keys() == range(1, 9)
    assert space.group_names == ("Location", "Body")
    # First group varies slowest.
    assert [space.describe(k) for k in space] == [
        "Bowl1+Walk",
        "Bowl1+Jump",
        "Bowl2+Walk",
        "Bowl2+Jump",
        "Bowl3+Walk",
        "Bowl3+Jump",
        "Cone+Walk",
        "Cone+Jump",
    ]


def test_key_and_choice_for_named_combinations() -> None:
    space = define_action_space(MATCH_GROUPS)
    assert space.key(Location="Cone", Body="Jump") == 8
    assert space.key(Body="Walk", Location="Bowl1") == 1  # keyword order does not matter
    assert space.choice(6) == {"Location": "Bowl3", "Body": "Jump"}
    assert space.describe(8) == "Cone+Jump"


def test_three_group_space_has_twelve_keys_and_round_trips() -> None:
    groups = {"Where": ("A", "B", "C"), "How": ("Fast", "Slow"), "Say": ("Yes", "No")}
    space = define_action_space(groups)
    assert len(space) == 12
    expected = list(itertools.product(*groups.values()))
    for key, combo in zip(space.keys(), expected, strict=True):
        choice = space.choice(key)
        assert tuple(choice.values()) == combo
        assert space.key(**choice) == key
    assert space.describe(12) == "C+Slow+No"


def test_single_group_and_single_instance_shapes() -> None:
    assert len(define_action_space({"Only": ("x",)})) == 1
    space = define_action_space({"G": ("a", "b", "c")})
    assert [space.key(G=name) for name in ("a", "b", "c")] == [1, 2, 3]
    assert len(define_action_space({"A": ("x",), "B": ("p", "q")})) == 2


def test_space_is_frozen_and_compares_by_groups() -> None:
    space = define_action_space(MATCH_GROUPS)
    assert space == define_action_space(dict(MATCH_GROUPS))
    with pytest.raises(AttributeError):
        space.groups = ()  # type: ignore[misc]


@pytest.mark.parametrize(
    "groups",
    [
        {},
        {"Body": ()},
        {"Body": ("Walk", "Walk")},
        {"Body": "Walk"},
        {"Body": ("Walk", "")},
    ],
)
def test_define_rejects_bad_groups(groups: dict) -> None:
    with pytest.raises(ValueError):
        define_action_space(groups)


def test_direct_construction_is_validated_too() -> None:
    with pytest.raises(ValueError, match="duplicate action group"):
        ActionSpace((("A", ("x",)), ("A", ("y",))))
    with pytest.raises(ValueError, match="at least one action group"):
        ActionSpace(())


def test_key_rejects_missing_unknown_group_or_instance() -> None:
    space = define_action_space(MATCH_GROUPS)
    with pytest.raises(ValueError, match="missing"):
        space.key(Location="Cone")
    with pytest.raises(ValueError, match="unknown action group"):
        space.key(Location="Cone", Body="Jump", Arm="Up")
    with pytest.raises(ValueError, match="unknown instance"):
        space.key(Location="Bowl4", Body="Jump")


@pytest.mark.parametrize("bad_key", [0, 9, -1, True, 1.0, "1"])
def test_choice_and_describe_reject_keys_outside_range(bad_key: object) -> None:
    space = define_action_space(MATCH_GROUPS)
    with pytest.raises(ValueError):
        space.choice(bad_key)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        space.describe(bad_key)  # type: ignore[arg-type]


def test_instances_lookup() -> None:
    space = define_action_space(MATCH_GROUPS)
    assert space.instances("Body") == ("Walk", "Jump")
    with pytest.raises(ValueError):
        space.instances("Arm")


def test_space_iterates_over_and_contains_its_keys() -> None:
    space = define_action_space(MATCH_GROUPS)
    assert list(space) == list(range(1, 9))
    assert 1 in space and 8 in space
    assert 0 not in space and 9 not in space and True not in space and 1.0 not in space
