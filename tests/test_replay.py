"""server/learning/dqn/replay.py: the ring buffer of transitions."""

import numpy as np
import pytest

from server.learning.dqn.replay import ReplayBuffer, allocated_bytes, bytes_per_transition

WIDTH = 3


def add(buffer: ReplayBuffer, k: int) -> None:
    """Transition number ``k``: every field derived from k, so rows can be told apart."""
    buffer.add(
        np.full(WIDTH, k, dtype=np.float32),
        k % 5,
        k % 7 + 1,
        float(k) / 2,
        np.full(WIDTH, -k, dtype=np.float32),
        k % 2 == 0,
    )


def stored(buffer: ReplayBuffer) -> list[int]:
    """The transition numbers in storage order (slot 0 first), checked field by field."""
    a = buffer._arrays
    ks = [int(a.obs[i, 0]) for i in range(len(buffer))]
    for i, k in enumerate(ks):
        assert np.all(a.obs[i] == k) and np.all(a.next_obs[i] == -k)
        assert (a.last_action[i], a.action[i]) == (k % 5, k % 7 + 1)
        assert a.reward[i] == k / 2 and a.done[i] == (k % 2 == 0)
    return ks


def test_add_until_full_then_overwrite_the_oldest() -> None:
    buffer = ReplayBuffer(4, WIDTH)
    assert len(buffer) == 0
    for k in range(3):
        add(buffer, k)
    assert len(buffer) == 3 and stored(buffer) == [0, 1, 2]
    add(buffer, 3)
    assert len(buffer) == 4 and stored(buffer) == [0, 1, 2, 3]
    add(buffer, 4)  # wraps: slot 0 (the oldest, 0) is overwritten
    assert len(buffer) == 4 and stored(buffer) == [4, 1, 2, 3]
    for k in range(5, 11):
        add(buffer, k)
    assert stored(buffer) == [8, 9, 10, 7]  # the newest four, ring order


def test_sample_shapes_and_dtypes() -> None:
    buffer = ReplayBuffer(10, WIDTH)
    for k in range(6):
        add(buffer, k)
    batch = buffer.sample(32, np.random.default_rng(0)).batch
    assert batch.obs.shape == (32, WIDTH) and batch.next_obs.shape == (32, WIDTH)
    for name in ("last_action", "action", "reward", "done"):
        assert getattr(batch, name).shape == (32,), name
    assert batch.obs.dtype == np.float32 and batch.reward.dtype == np.float32
    assert batch.done.dtype == np.bool_ and batch.action.dtype == np.int32


def test_sample_draws_only_stored_transitions_whole() -> None:
    buffer = ReplayBuffer(100, WIDTH)
    for k in range(1, 6):  # 5 of 100 slots used; the zeroed rest must never be drawn
        add(buffer, k)
    batch = buffer.sample(2000, np.random.default_rng(1)).batch
    ks = batch.obs[:, 0].astype(int)
    assert set(ks) == {1, 2, 3, 4, 5}  # all drawn (uniformly enough), nothing else
    # Each sampled row is one transition, its fields together.
    assert np.all(batch.next_obs[:, 0] == -ks)
    assert np.all(batch.action == ks % 7 + 1) and np.all(batch.reward == ks / 2)
    assert np.all(batch.done == (ks % 2 == 0))


def test_sample_returns_copies() -> None:
    buffer = ReplayBuffer(4, WIDTH)
    add(buffer, 1)
    batch = buffer.sample(3, np.random.default_rng(0)).batch
    batch.obs[:] = 99
    assert stored(buffer) == [1]


def test_sample_of_an_empty_buffer_is_an_error() -> None:
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(4, WIDTH).sample(1, np.random.default_rng(0))


@pytest.mark.parametrize(("capacity", "width"), [(0, 3), (4, 0), (-1, 1)])
def test_invalid_sizes_are_refused(capacity, width) -> None:
    with pytest.raises(ValueError, match="Invalid replay buffer"):
        ReplayBuffer(capacity, width)


def held(buffer: ReplayBuffer) -> list[int]:
    """The transition numbers the buffer holds, oldest first."""
    return [int(buffer._arrays.obs[i, 0]) for i in buffer.window()]


def test_shrink_before_wrapping_keeps_the_newest_without_a_copy() -> None:
    buffer = ReplayBuffer(10, WIDTH)
    arrays = buffer._arrays
    for k in range(6):
        add(buffer, k)
    buffer.resize(4)
    assert buffer.capacity == 4 and len(buffer) == 4 and buffer.room == 10
    assert buffer._arrays is arrays  # nothing reallocated, nothing copied
    assert held(buffer) == [2, 3, 4, 5]
    add(buffer, 6)  # the window moves on: the oldest held leaves
    assert held(buffer) == [3, 4, 5, 6]


def test_shrink_after_wrapping_keeps_the_newest_in_order() -> None:
    buffer = ReplayBuffer(5, WIDTH)
    for k in range(8):  # 0..7 into 5 slots: holds 3..7, ring [5, 6, 7, 3, 4]
        add(buffer, k)
    assert stored(buffer) == [5, 6, 7, 3, 4]
    buffer.resize(3)
    assert held(buffer) == [5, 6, 7]
    add(buffer, 8)
    assert held(buffer) == [6, 7, 8]


def test_a_buffer_size_sent_back_and_forth_costs_no_copies() -> None:
    buffer = ReplayBuffer(8, WIDTH)
    for k in range(8):
        add(buffer, k)
    arrays = buffer._arrays
    for _ in range(100):
        buffer.resize(7)
        buffer.resize(8)
    assert buffer._arrays is arrays and buffer.capacity == 8
    assert held(buffer) == [1, 2, 3, 4, 5, 6, 7]  # what a shrink dropped stays dropped
    add(buffer, 8)
    assert held(buffer) == [1, 2, 3, 4, 5, 6, 7, 8]


def test_grow_after_wrapping_keeps_everything_oldest_first() -> None:
    buffer = ReplayBuffer(4, WIDTH)
    for k in range(6):  # holds 2..5, ring [4, 5, 2, 3]
        add(buffer, k)
    buffer.resize(8)
    assert buffer.capacity == 8 == buffer.room and stored(buffer) == [2, 3, 4, 5]
    for k in range(6, 11):
        add(buffer, k)
    assert len(buffer) == 8 and stored(buffer) == [10, 3, 4, 5, 6, 7, 8, 9]


def test_resize_of_a_partly_filled_buffer_to_a_larger_one() -> None:
    buffer = ReplayBuffer(4, WIDTH)
    add(buffer, 1)
    buffer.resize(6)
    assert stored(buffer) == [1]
    add(buffer, 2)
    assert stored(buffer) == [1, 2]


@pytest.mark.parametrize("alpha", [None, 0.6])
def test_after_a_shrink_only_held_transitions_are_drawn(alpha) -> None:
    buffer = ReplayBuffer(10, WIDTH)
    for k in range(10):
        add(buffer, k)
    if alpha is not None:
        buffer.sample(4, np.random.default_rng(0), alpha=alpha)  # the tree exists before
    buffer.resize(3)
    add(buffer, 10)
    drawn = buffer.sample(5000, np.random.default_rng(1), alpha=alpha)
    assert set(drawn.batch.obs[:, 0].astype(int).tolist()) == {8, 9, 10}


def test_allocated_bytes_counts_what_a_buffer_may_come_to_use() -> None:
    # 8 * 4 + 19 bytes per transition, a float64 priority, and a sum tree of float64 nodes:
    # leaves in whole blocks of 32, and above them one node a block (and more levels past
    # 1024 blocks).
    assert allocated_bytes(5, 4) == 5 * (51 + 8) + 8 * (32 + 1)
    assert allocated_bytes(1, 1) == 27 + 8 + 8 * (32 + 1)
    assert allocated_bytes(10_000, 1) == 10_000 * 35 + 8 * (10_016 + 313)
    assert allocated_bytes(40_000, 1) == 40_000 * 35 + 8 * (40_000 + 1_280 + 40)


def test_bytes_per_transition() -> None:
    # obs and next_obs float32 (4 bytes each per input), three int32 actions (last, taken,
    # next last), a float32 reward, one bool, an int16 step count: 8 * width + 19; then a
    # float64 priority, and for prioritized sampling its leaf of the sum tree.
    assert bytes_per_transition(1, prioritized=False) == 27 + 8
    assert bytes_per_transition(4, prioritized=False) == 51 + 8
    assert bytes_per_transition(100) == 819 + 8 + 8


# -- prioritized replay ---------------------------------------------------------------------


def test_sum_tree_sums_and_finds_by_cumulative_mass() -> None:
    from server.learning.dqn.sumtree import SumTree

    tree = SumTree(5)
    tree.set(np.arange(5), np.array([1.0, 0.0, 3.0, 2.0, 4.0]))
    assert tree.total == 10.0
    # Cumulative: [0,1) -> 0, [1,4) -> 2, [4,6) -> 3, [6,10) -> 4; leaf 1 has no mass.
    found = tree.find(np.array([0.0, 0.99, 1.0, 3.99, 4.0, 5.5, 6.0, 9.99]), size=5)
    assert found.tolist() == [0, 0, 2, 2, 3, 3, 4, 4]
    tree.set(np.array([4, 4]), np.array([9.0, 0.5]))  # a repeated index keeps its last value
    assert tree.total == 6.5


def test_a_leaf_set_alone_keeps_every_sum_as_a_batch_set_does() -> None:
    from server.learning.dqn.sumtree import SumTree

    rng = np.random.default_rng(0)
    one_by_one, batched = SumTree(1000), SumTree(1000)
    index, value = rng.integers(0, 1000, 300), rng.random(300)
    for i, v in zip(index, value, strict=True):
        one_by_one.set(np.array([i]), np.array([v]))
    batched.set(index, value)
    for single, batch in zip(one_by_one._levels, batched._levels, strict=True):
        np.testing.assert_allclose(single, batch)
    mass = rng.random(64) * batched.total
    assert one_by_one.find(mass, 1000).tolist() == batched.find(mass, 1000).tolist()


@pytest.mark.parametrize("capacity", [1, 31, 32, 33, 1000, 40_000])
def test_a_sum_tree_of_any_size_finds_what_a_cumulative_sum_does(capacity) -> None:
    """Against the plain definition: the first leaf whose running sum passes the mass, over
    trees of one level, of two, and of three (40,000 leaves: blocks of blocks)."""
    from server.learning.dqn.sumtree import SumTree

    rng = np.random.default_rng(capacity)
    tree = SumTree(capacity)
    priorities = rng.random(capacity) * (rng.random(capacity) > 0.2)  # some have no mass
    tree.set(np.arange(capacity), priorities)
    changed = rng.integers(0, capacity, 64)
    priorities[changed] = rng.random(64)
    tree.set(changed, priorities[changed])
    tree.set(changed[:1], np.array([2.5]))
    priorities[changed[0]] = 2.5
    assert tree.total == pytest.approx(priorities.sum())
    mass = rng.random(500) * priorities.sum() * (1 - 1e-9)
    expected = np.searchsorted(np.cumsum(priorities), mass, side="right")
    assert tree.find(mass, capacity).tolist() == expected.tolist()
    assert (tree.values(tree.find(mass, capacity)) > 0).all()


def test_prioritized_sampling_follows_priority_to_the_alpha() -> None:
    buffer = ReplayBuffer(4, 1)
    for i in range(4):
        buffer.add(np.array([i], np.float32), 0, 1, 0.0, np.array([i], np.float32), False)
    # Priorities |td| + 0.01: 0.99 + 0.01 = 1, 3.99 + 0.01 = 4 ... with alpha 0.5: sqrt.
    buffer.update_priorities(np.arange(4), np.array([0.99, 3.99, 8.99, 15.99]))
    drawn = buffer.sample(40_000, np.random.default_rng(0), alpha=0.5, beta=1.0)
    shares = np.bincount(drawn.index, minlength=4) / 40_000
    expected = np.sqrt([1, 4, 9, 16]) / np.sqrt([1, 4, 9, 16]).sum()  # [0.1, 0.2, 0.3, 0.4]
    np.testing.assert_allclose(shares, expected, atol=0.01)
    # Importance weights (N * P)^-beta / max: P = 0.1 -> 2.5^-1 = 0.4 is the max (1).
    by_index = {int(i): float(w) for i, w in zip(drawn.index, drawn.weight, strict=True)}
    np.testing.assert_allclose([by_index[i] for i in range(4)], [1.0, 0.5, 1 / 3, 0.25], rtol=1e-5)
    # Each batch row is the transition its index names.
    assert np.array_equal(drawn.batch.obs[:, 0], drawn.index.astype(np.float32))


def test_new_transitions_get_the_largest_priority_so_far() -> None:
    buffer = ReplayBuffer(3, 1)
    buffer.add(np.zeros(1, np.float32), 0, 1, 0.0, np.zeros(1, np.float32), False)
    buffer.update_priorities(np.array([0]), np.array([6.99]))  # priority 7
    buffer.add(np.ones(1, np.float32), 0, 1, 0.0, np.ones(1, np.float32), False)
    drawn = buffer.sample(20_000, np.random.default_rng(1), alpha=1.0)
    assert abs(np.mean(drawn.index == 1) - 0.5) < 0.02  # both at priority 7


def test_uniform_sampling_has_unit_weights() -> None:
    buffer = ReplayBuffer(3, 1)
    buffer.add(np.zeros(1, np.float32), 0, 1, 0.0, np.zeros(1, np.float32), False)
    drawn = buffer.sample(8, np.random.default_rng(2))
    assert drawn.weight.tolist() == [1.0] * 8
