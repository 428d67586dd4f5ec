"""server/replay.py: the ring buffer of transitions."""

import numpy as np
import pytest

from server.replay import ReplayBuffer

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
    batch = buffer.sample(32, np.random.default_rng(0))
    assert batch.obs.shape == (32, WIDTH) and batch.next_obs.shape == (32, WIDTH)
    for name in ("last_action", "action", "reward", "done"):
        assert getattr(batch, name).shape == (32,), name
    assert batch.obs.dtype == np.float32 and batch.reward.dtype == np.float32
    assert batch.done.dtype == np.bool_ and batch.action.dtype == np.int32


def test_sample_draws_only_stored_transitions_whole() -> None:
    buffer = ReplayBuffer(100, WIDTH)
    for k in range(1, 6):  # 5 of 100 slots used; the zeroed rest must never be drawn
        add(buffer, k)
    batch = buffer.sample(2000, np.random.default_rng(1))
    ks = batch.obs[:, 0].astype(int)
    assert set(ks) == {1, 2, 3, 4, 5}  # all drawn (uniformly enough), nothing else
    # Each sampled row is one transition, its fields together.
    assert np.all(batch.next_obs[:, 0] == -ks)
    assert np.all(batch.action == ks % 7 + 1) and np.all(batch.reward == ks / 2)
    assert np.all(batch.done == (ks % 2 == 0))


def test_sample_returns_copies() -> None:
    buffer = ReplayBuffer(4, WIDTH)
    add(buffer, 1)
    batch = buffer.sample(3, np.random.default_rng(0))
    batch.obs[:] = 99
    assert stored(buffer) == [1]


def test_sample_of_an_empty_buffer_is_an_error() -> None:
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(4, WIDTH).sample(1, np.random.default_rng(0))


@pytest.mark.parametrize(("capacity", "width"), [(0, 3), (4, 0), (-1, 1)])
def test_invalid_sizes_are_refused(capacity, width) -> None:
    with pytest.raises(ValueError, match="Invalid replay buffer"):
        ReplayBuffer(capacity, width)


def test_shrink_before_wrapping_keeps_the_newest() -> None:
    buffer = ReplayBuffer(10, WIDTH)
    for k in range(6):
        add(buffer, k)
    buffer.resize(4)
    assert buffer.capacity == 4 and len(buffer) == 4
    assert stored(buffer) == [2, 3, 4, 5]
    add(buffer, 6)  # the ring goes on from the oldest kept
    assert stored(buffer) == [6, 3, 4, 5]


def test_shrink_after_wrapping_keeps_the_newest_in_order() -> None:
    buffer = ReplayBuffer(5, WIDTH)
    for k in range(8):  # 0..7 into 5 slots: holds 3..7, ring [5, 6, 7, 3, 4]
        add(buffer, k)
    assert stored(buffer) == [5, 6, 7, 3, 4]
    buffer.resize(3)
    assert stored(buffer) == [5, 6, 7]
    add(buffer, 8)
    assert stored(buffer) == [8, 6, 7]


def test_grow_after_wrapping_keeps_everything_oldest_first() -> None:
    buffer = ReplayBuffer(4, WIDTH)
    for k in range(6):  # holds 2..5, ring [4, 5, 2, 3]
        add(buffer, k)
    buffer.resize(8)
    assert buffer.capacity == 8 and stored(buffer) == [2, 3, 4, 5]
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


def test_bytes_per_transition() -> None:
    # obs and next_obs float32 (4 bytes each per input), two int32 actions, a float32 reward,
    # one bool: 8 * width + 13, as the module says.
    assert ReplayBuffer.bytes_per_transition(1) == 21
    assert ReplayBuffer.bytes_per_transition(4) == 45
    assert ReplayBuffer.bytes_per_transition(100) == 813
