"""server/common/encoding.py: (observation, last action) -> network input, exact values."""

import numpy as np
import pytest

from protocol.hyperparameters import Hyperparameters
from server.common.encoding import (
    action_width,
    encode_state,
    encode_states,
    observation_features,
    observation_width,
)

DIGITS = Hyperparameters()
REDUCED = Hyperparameters(obs_encoding="reduced", obs_reducer=10000)
SCALAR = Hyperparameters(action_encoding="scalar", max_actions=4)
NO_ACTION = Hyperparameters(action_encoding="none", max_actions=4)


def test_digits_encoding_gives_one_input_per_digit() -> None:
    features = observation_features("1093", DIGITS)
    assert features.dtype == np.float32
    assert features.tolist() == [1.0, 0.0, 9.0, 3.0]
    assert observation_width("1093", DIGITS) == 4


def test_reduced_encoding_is_neurostudios_division() -> None:
    features = observation_features("1011", REDUCED)
    assert features.dtype == np.float32 and features.shape == (1,)
    assert features[0] == np.float32(0.1011)
    assert observation_width("1011", REDUCED) == 1
    assert observation_width("10110000", REDUCED) == 1
    other = Hyperparameters(obs_encoding="reduced", obs_reducer=4)
    assert observation_features("0010", other).tolist() == [2.5]  # leading zeros: int("0010")


def test_numeric_vectors_pass_through_in_either_encoding() -> None:
    for hp in (DIGITS, REDUCED):
        features = observation_features((0.5, -2.0, 3.25), hp)
        assert features.dtype == np.float32 and features.tolist() == [0.5, -2.0, 3.25]
        assert observation_width((0.5, -2.0, 3.25), hp) == 3


def test_action_widths() -> None:
    assert action_width(DIGITS) == 9  # MaxActions 8 + slot 0 for "none yet"
    assert action_width(SCALAR) == 1
    assert action_width(NO_ACTION) == 0


def test_onehot_states() -> None:
    hp = Hyperparameters(max_actions=3)
    features = np.array([[1, 0], [0, 1], [2, 2]], dtype=np.float32)
    states = encode_states(features, np.array([0, 3, 1]), hp)
    assert states.dtype == np.float32
    assert states.tolist() == [
        [1, 0, 1, 0, 0, 0],
        [0, 1, 0, 0, 0, 1],
        [2, 2, 0, 1, 0, 0],
    ]


def test_scalar_states() -> None:
    features = np.array([[1, 0], [0, 1], [3, 3]], dtype=np.float32)
    states = encode_states(features, np.array([0, 4, 1]), SCALAR)
    assert states.dtype == np.float32
    assert states.tolist() == [[1, 0, 0.0], [0, 1, 1.0], [3, 3, 0.25]]


def test_states_without_the_last_action_are_the_observations() -> None:
    features = np.array([[1, 0], [0, 1]], dtype=np.float64)
    states = encode_states(features, np.array([0, 4]), NO_ACTION)
    assert states.dtype == np.float32
    assert states.tolist() == [[1, 0], [0, 1]]


ALL_ACTION_ENCODINGS = pytest.mark.parametrize(
    "hp", [DIGITS, SCALAR, NO_ACTION], ids=["onehot", "scalar", "none"]
)


@ALL_ACTION_ENCODINGS
def test_state_width_is_observation_plus_action_width(hp) -> None:
    features = observation_features("1011", hp)[None, :]
    states = encode_states(features, np.array([2]), hp)
    assert states.shape == (1, 4 + action_width(hp))
    assert states[0, :4].tolist() == [1, 0, 1, 1]


@ALL_ACTION_ENCODINGS
@pytest.mark.parametrize("last_action", [0, 1, 4])
def test_the_single_state_path_equals_the_batch_path(hp, last_action) -> None:
    features = observation_features("1093", hp)
    one = encode_state(features, last_action, hp)
    assert one.dtype == np.float32
    np.testing.assert_array_equal(
        one, encode_states(features[None, :], np.array([last_action]), hp)
    )
