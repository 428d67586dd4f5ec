"""An image brain's convolutions in torch, as every algorithm's network has them: the Nature
DQN's for frames of 36 pixels a side or more, one small layer for small grids
(``server/common/convspec.py``, which the serving process's NumPy forward pass reads too), or
none (Core ``mlp``: the frames flattened as they are).

A state is its stacked frames, (C, H, W) as pixel values 0..255, then the rest of it
(VectorObservations, the encoded last action): ``features`` scales the frames to 0..1, passes
them through the convolutions and joins what they give to the rest.
"""

import math

import numpy as np
import torch
from torch import nn

from server.common import convspec


def convolutions(image: tuple[int, int, int], convolve: bool) -> tuple[nn.Sequential, int]:
    """The convolutions for stacked frames of shape ``image`` (none unless ``convolve``), and
    how many features they give."""
    channels, height, width = image
    layers: list[nn.Module] = []
    if not convolve:
        return nn.Sequential(), math.prod(image)
    for layer in convspec.conv_layers(height, width):
        layers += [nn.Conv2d(channels, layer.filters, layer.kernel, layer.stride), nn.ReLU()]
        channels = layer.filters
    return nn.Sequential(*layers), math.prod(convspec.output_shape(*image))


def features(convs: nn.Sequential, image: tuple[int, int, int], state: torch.Tensor):
    """A batch of states' frames through ``convs``, joined to the rest of each state."""
    size = math.prod(image)
    pixels = state[:, :size] * (1.0 / 255.0)
    if len(convs):
        pixels = convs(pixels.reshape(-1, *image)).flatten(1)
    return torch.cat([pixels, state[:, size:]], dim=1)


def kernel_weights(convs: nn.Sequential, image: tuple[int, int, int]) -> dict:
    """The convolutions as ``server/common/weights.Weights`` fields (a snapshot's)."""
    layers = [m for m in convs if isinstance(m, nn.Conv2d)]
    with torch.no_grad():
        return {
            "kernels": tuple(m.weight.detach().cpu().numpy().copy() for m in layers),
            "kernel_biases": tuple(m.bias.detach().cpu().numpy().copy() for m in layers),
            "strides": tuple(int(m.stride[0]) for m in layers),
            "image": tuple(image),
        }


def load_kernels(convs: nn.Sequential, image: tuple[int, int, int], weights) -> None:
    """Make ``convs`` those of a snapshot's ``weights``. ValueError if they do not fit."""
    layers = [m for m in convs if isinstance(m, nn.Conv2d)]
    if len(layers) != len(weights.kernels) or tuple(image) != weights.image:
        raise ValueError(
            f"weights for frames {weights.image} with {len(weights.kernels)} convolutions, "
            f"for a network of frames {image} with {len(layers)}"
        )
    for module, kernel in zip(layers, weights.kernels, strict=True):
        if tuple(module.weight.shape) != tuple(np.shape(kernel)):
            raise ValueError(f"a kernel of {np.shape(kernel)} for a layer of {module.weight.shape}")
    with torch.no_grad():
        for module, kernel, bias in zip(
            layers, weights.kernels, weights.kernel_biases, strict=True
        ):
            module.weight.copy_(torch.from_numpy(np.array(kernel)))
            module.bias.copy_(torch.from_numpy(np.array(bias)))
