"""State encodings: (observation, last action) -> network input.

NeuroStudio fed its network ``int(Observations) / ObsReducer`` and the last action. Turning a
digit string into one number packs every light into one input at magnitudes 0.1, 0.01, ...,
which a small MLP separates badly; ``digits`` gives each digit an input of its own. The
default is chosen by measurement (``benchmarks/match_to_sample.py --encodings``, figures in
docs/LEARNING.md).
"""

import numpy as np

from protocol.hyperparameters import ActionEncoding, Core, Hyperparameters, ObsEncoding
from protocol.inbound import Observation


def observation_width(obs: Observation, hp: Hyperparameters) -> int:
    """Network inputs that encode one observation."""
    if isinstance(obs, str) and hp.obs_encoding is ObsEncoding.REDUCED:
        return 1
    return len(obs)


def observation_features(obs: Observation, hp: Hyperparameters) -> np.ndarray:
    """The observation part of the state, as float32 (numeric lists pass through)."""
    if not isinstance(obs, str):
        return np.asarray(obs, dtype=np.float32)
    if hp.obs_encoding is ObsEncoding.REDUCED:
        return np.array([int(obs) / hp.obs_reducer], dtype=np.float32)
    return np.frombuffer(obs.encode("ascii"), dtype=np.uint8).astype(np.float32) - ord("0")


def last_action_encoding(hp: Hyperparameters) -> ActionEncoding:
    """How the state holds the last discrete action: as ActionEncoding says, or not at all
    for an agent that has none (MaxActions 0: its actions are continuous)."""
    return hp.action_encoding if hp.max_actions else ActionEncoding.NONE


def action_width(hp: Hyperparameters) -> int:
    """Network inputs that encode the last action."""
    encoding = last_action_encoding(hp)
    if encoding is ActionEncoding.ONEHOT:
        return hp.max_actions + 1
    return 1 if encoding is ActionEncoding.SCALAR else 0


def encode_states(
    features: np.ndarray, last_actions: np.ndarray, hp: Hyperparameters
) -> np.ndarray:
    """Batch of states: observation features (n, W) joined with the encoded last actions (n,)."""
    n = features.shape[0]
    encoding = last_action_encoding(hp)
    if encoding is ActionEncoding.NONE:
        return np.ascontiguousarray(features.reshape(n, -1), dtype=np.float32)
    if encoding is ActionEncoding.ONEHOT:
        actions = np.zeros((n, hp.max_actions + 1), dtype=np.float32)
        actions[np.arange(n), last_actions] = 1.0
    else:
        actions = (last_actions.astype(np.float32) / hp.max_actions).reshape(n, 1)
    return np.concatenate([features.reshape(n, -1), actions], axis=1)


def encode_state(features: np.ndarray, last_action: int, hp: Hyperparameters) -> np.ndarray:
    """One state as a (1, inputs) batch: ``encode_states`` for a single row, about 3x faster,
    which matters on the path of every answer."""
    width = features.shape[0]
    encoding = last_action_encoding(hp)
    if encoding is ActionEncoding.NONE:
        return features.astype(np.float32).reshape(1, width)
    if encoding is ActionEncoding.ONEHOT:
        state = np.zeros((1, width + hp.max_actions + 1), dtype=np.float32)
        state[0, width + last_action] = 1.0
    else:
        state = np.empty((1, width + 1), dtype=np.float32)
        state[0, width] = last_action / hp.max_actions
    state[0, :width] = features
    return state


def stacked_shape(frame_shape: tuple[int, int, int], hp: Hyperparameters) -> tuple[int, int, int]:
    """(C, H, W) of what an image brain's network sees: FrameStack frames, channel by channel."""
    channels, height, width = frame_shape
    return channels * hp.frame_stack, height, width


def uses_convolutions(hp: Hyperparameters) -> bool:
    """Whether an image brain's frames go through convolutions (Core ``auto`` or ``cnn``)."""
    return hp.core is not Core.MLP
