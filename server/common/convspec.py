"""The convolutions of an image brain, without torch: their shapes, their cost, and the NumPy
forward pass that answers on the event loop.

Two stacks, chosen by the frame's size. Frames of ``NATURE_MIN_SIDE`` pixels a side or more
get the Nature DQN's three layers (Mnih et al., 2015: 32 8x8 stride 4, 64 4x4 stride 2, 64
3x3 stride 1); smaller grids get MinAtar's one layer of 16 3x3 filters, stride 1 (Young and
Tian, 2019), because the Nature stack's first stride would leave a 10 x 10 grid nothing to see.
Every layer is unpadded and followed by a ReLU. The trainer builds the same layers in torch
(``server/learning/dqn/qnet.py``), and the budgets count them from here
(``server/brains/budget.py``).
"""

from typing import NamedTuple

import numpy as np

NATURE_MIN_SIDE = 36  # the smallest side the Nature stack leaves at least 1 x 1 of
SMALL_MIN_SIDE = 3  # the small stack's one 3 x 3 filter


class ConvLayer(NamedTuple):
    filters: int
    kernel: int
    stride: int


NATURE = (ConvLayer(32, 8, 4), ConvLayer(64, 4, 2), ConvLayer(64, 3, 1))
SMALL = (ConvLayer(16, 3, 1),)


def conv_layers(height: int, width: int) -> tuple[ConvLayer, ...]:
    """The stack for frames of ``height`` x ``width``. ValueError if even the small one does
    not fit."""
    side = min(height, width)
    if side >= NATURE_MIN_SIDE:
        return NATURE
    if side >= SMALL_MIN_SIDE:
        return SMALL
    raise ValueError(
        f"a {height} x {width} frame is too small for convolutions (at least "
        f"{SMALL_MIN_SIDE} x {SMALL_MIN_SIDE}): use Core 'mlp'"
    )


def output_shape(channels: int, height: int, width: int) -> tuple[int, int, int]:
    """(C, H, W) after the stack for such frames."""
    for layer in conv_layers(height, width):
        channels = layer.filters
        height = (height - layer.kernel) // layer.stride + 1
        width = (width - layer.kernel) // layer.stride + 1
    return channels, height, width


def parameters(channels: int, height: int, width: int) -> int:
    """Weights and biases of the stack."""
    total = 0
    for layer in conv_layers(height, width):
        total += (channels * layer.kernel**2 + 1) * layer.filters
        channels = layer.filters
    return total


def multiply_adds(channels: int, height: int, width: int) -> int:
    """Multiply-adds of one forward pass through the stack."""
    total = 0
    for layer in conv_layers(height, width):
        height = (height - layer.kernel) // layer.stride + 1
        width = (width - layer.kernel) // layer.stride + 1
        total += height * width * layer.filters * channels * layer.kernel**2
        channels = layer.filters
    return total


def forward(
    x: np.ndarray, kernels: tuple[np.ndarray, ...], biases: tuple[np.ndarray, ...], strides
) -> np.ndarray:
    """The stack on ``x`` (N, C, H, W) float32, with ReLUs; returns (N, C' * H' * W'), flattened
    in torch's order. Each layer is one matrix product over the image's patches (im2col)."""
    for kernel, bias, stride in zip(kernels, biases, strides, strict=True):
        filters, channels, size, _ = kernel.shape
        n, _, height, width = x.shape
        out_h, out_w = (height - size) // stride + 1, (width - size) // stride + 1
        s = x.strides
        patches = np.lib.stride_tricks.as_strided(
            x,
            shape=(n, out_h, out_w, channels, size, size),
            strides=(s[0], s[2] * stride, s[3] * stride, s[1], s[2], s[3]),
            writeable=False,
        ).reshape(n * out_h * out_w, channels * size * size)
        y = patches @ kernel.reshape(filters, -1).T + bias
        np.maximum(y, 0.0, out=y)
        x = np.ascontiguousarray(y.reshape(n, out_h, out_w, filters).transpose(0, 3, 1, 2))
    return x.reshape(x.shape[0], -1)
