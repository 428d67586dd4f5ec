"""A network's weights as NumPy arrays, and the forward pass that answers from them.

The event loop answers every call from such a snapshot, never from a training network: no
lock, no torch, no waiting for a round (``benchmarks/levers.py``: about 11 us against 27 us
for PyTorch's ``inference_mode``). The trainer makes snapshots (``server/learning/dqn/qnet.py``) and
sends them over the pipe as plain arrays.
"""

from typing import NamedTuple

import numpy as np

from server.common import convspec


class Weights(NamedTuple):
    """A consistent snapshot of a network's parameters, as (in, out) matrices and biases.

    A dueling head is folded into one linear layer (Q is linear in the last hidden units). An
    image brain's state starts with its stacked frames, (C, H, W) = ``image``, as pixel values
    0..255: they are scaled to 0..1, go through the convolutions (``kernels``, none for Core
    ``mlp``), and join the rest of the state (VectorObservations, the last action).
    """

    matrices: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activation: str = "relu"
    kernels: tuple[np.ndarray, ...] = ()  # (filters, channels, k, k)
    kernel_biases: tuple[np.ndarray, ...] = ()
    strides: tuple[int, ...] = ()
    image: tuple[int, int, int] | None = None
    # A policy with continuous actions: the log standard deviation of each (its outputs
    # after the discrete logits are their means), state-independent.
    log_std: np.ndarray | None = None

    def is_finite(self) -> bool:
        arrays = (*self.matrices, *self.biases, *self.kernels, *self.kernel_biases)
        if self.log_std is not None:
            arrays += (self.log_std,)
        return all(np.isfinite(a).all() for a in arrays)


class Snapshot(NamedTuple):
    """What answers act on, and, for noisy nets, the means that Predict answers from."""

    weights: Weights
    greedy_weights: Weights | None = None

    @property
    def greedy(self) -> Weights:
        return self.greedy_weights or self.weights


def q_values(weights: Weights, states: np.ndarray) -> np.ndarray:
    """Forward pass in NumPy: about 5 us for one state, against about 30 us in PyTorch (image
    brains: ``benchmarks/answer_latency.py --image``)."""
    x = states
    if weights.image is not None:
        channels, height, width = weights.image
        size = channels * height * width
        pixels = states[:, :size] * np.float32(1 / 255)
        if weights.kernels:
            pixels = pixels.reshape(len(states), channels, height, width)
            pixels = convspec.forward(
                pixels, weights.kernels, weights.kernel_biases, weights.strides
            )
        x = np.concatenate([pixels, states[:, size:]], axis=1)
    last = len(weights.matrices) - 1
    activate = _NUMPY_ACTIVATIONS[weights.activation]
    for i, (w, b) in enumerate(zip(weights.matrices, weights.biases, strict=True)):
        x = x @ w + b
        if i < last:
            x = activate(x)
    return x


def _elu(x: np.ndarray) -> np.ndarray:
    """ELU in place: max(x, 0) + expm1(min(x, 0)), the same numbers as np.where's form with
    one temporary instead of three (about 1 us of an answer's 18 us)."""
    negative = np.minimum(x, 0.0)
    np.expm1(negative, out=negative)
    np.maximum(x, 0.0, out=x)
    x += negative
    return x


_NUMPY_ACTIVATIONS = {
    "relu": lambda x: np.maximum(x, 0.0, out=x),
    "elu": _elu,
    "tanh": lambda x: np.tanh(x, out=x),
}


def to_arrays(snapshot: Snapshot) -> dict[str, np.ndarray]:
    """A snapshot as named arrays (for a checkpoint's answer.safetensors)."""
    arrays = {}
    for part, weights in (("weights", snapshot.weights), ("greedy", snapshot.greedy_weights)):
        if weights is None:
            continue
        for i, (matrix, bias) in enumerate(zip(weights.matrices, weights.biases, strict=True)):
            arrays[f"{part}.{i}.matrix"] = matrix
            arrays[f"{part}.{i}.bias"] = bias
        convs = zip(weights.kernels, weights.kernel_biases, weights.strides, strict=True)
        for i, (kernel, bias, stride) in enumerate(convs):
            arrays[f"{part}.conv{i}.kernel"] = kernel
            arrays[f"{part}.conv{i}.bias"] = bias
            arrays[f"{part}.conv{i}.stride"] = np.array([stride], np.int64)
        if weights.image is not None:
            arrays[f"{part}.image"] = np.array(weights.image, np.int64)
        if weights.log_std is not None:
            arrays[f"{part}.log_std"] = weights.log_std
    return arrays


def from_arrays(arrays: dict[str, np.ndarray], activation: str) -> Snapshot:
    """The inverse of ``to_arrays``. ValueError if the arrays do not make a network."""
    parts = {}
    for part in ("weights", "greedy"):
        layers = sum(1 for key in arrays if key.startswith(f"{part}.") and key.endswith(".matrix"))
        if not layers:
            continue
        try:
            matrices = tuple(
                np.asarray(arrays[f"{part}.{i}.matrix"], np.float32) for i in range(layers)
            )
            biases = tuple(
                np.asarray(arrays[f"{part}.{i}.bias"], np.float32) for i in range(layers)
            )
        except KeyError as missing:
            raise ValueError(f"no {missing} among the weights") from None
        for i in range(1, layers):
            if matrices[i].shape[0] != matrices[i - 1].shape[1]:
                raise ValueError(f"layer {i} of the weights does not follow layer {i - 1}")
        log_std = arrays.get(f"{part}.log_std")
        if log_std is not None:
            log_std = np.asarray(log_std, np.float32)
        parts[part] = Weights(matrices, biases, activation, *_convs_from(arrays, part), log_std)
    if "weights" not in parts or activation not in _NUMPY_ACTIVATIONS:
        raise ValueError("the arrays hold no weights to answer with")
    return Snapshot(parts["weights"], parts.get("greedy"))


def _convs_from(arrays: dict[str, np.ndarray], part: str) -> tuple:
    """An image brain's convolutions and frame shape among ``to_arrays``'s (none: an MLP)."""
    count = sum(1 for key in arrays if key.startswith(f"{part}.conv") and key.endswith(".kernel"))
    try:
        kernels = tuple(
            np.asarray(arrays[f"{part}.conv{i}.kernel"], np.float32) for i in range(count)
        )
        biases = tuple(np.asarray(arrays[f"{part}.conv{i}.bias"], np.float32) for i in range(count))
        strides = tuple(int(arrays[f"{part}.conv{i}.stride"][0]) for i in range(count))
    except KeyError as missing:
        raise ValueError(f"no {missing} among the weights") from None
    image = arrays.get(f"{part}.image")
    if image is not None:
        image = tuple(int(side) for side in image)
        if len(image) != 3:
            raise ValueError(f"the weights' image shape {image} is not (C, H, W)")
    return kernels, biases, strides, image
