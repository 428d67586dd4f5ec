"""The Q-network, its DQN update, and a NumPy copy of its weights for fast predictions.

NeuroStudio's network: ``Layers`` hidden layers of ``Nodes`` ReLU units, a linear output per
action, Adam, mean squared error. Its training round was Keras ``fit`` on targets computed once
per sampled batch, then ``Epochs`` passes: the targets stay fixed during a round, which keeps a
round from chasing its own updates.
"""

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch
from torch import nn


def build_q_network(input_width: int, nodes: int, layers: int, actions: int) -> nn.Sequential:
    """MLP: input -> ``layers`` x (Linear(nodes), ReLU) -> Linear(actions)."""
    modules: list[nn.Module] = []
    width = input_width
    for _ in range(layers):
        modules += [nn.Linear(width, nodes), nn.ReLU()]
        width = nodes
    modules.append(nn.Linear(width, actions))
    return nn.Sequential(*modules)


class TensorBatch(NamedTuple):
    """A sampled batch on the network's device; ``action`` is 0-based here."""

    state: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_state: torch.Tensor
    done: torch.Tensor


def td_targets(net: nn.Module, batch: TensorBatch, gamma: float) -> torch.Tensor:
    """y = r + gamma * max_a' Q(s', a'), with no bootstrap where the episode ended."""
    with torch.no_grad():
        next_q = net(batch.next_state).max(dim=1).values
        return batch.reward + gamma * next_q * (1.0 - batch.done)


class TrainingDiverged(ArithmeticError):
    """A loss was not finite (rewards far too large?): that step was not applied."""


def train_round(
    net: nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: TensorBatch,
    gamma: float,
    epochs: int,
    stopping: Callable[[], bool] = lambda: False,
) -> float:
    """One NeuroStudio training round: targets once, then ``epochs`` steps. Mean loss.

    ``stopping`` is checked between epochs, so an engine that is shutting down does not wait
    for the rest of a long round.
    """
    targets = td_targets(net, batch, gamma)
    total = 0.0
    done = 0
    for _ in range(epochs):
        if done and stopping():
            break
        q_taken = net(batch.state).gather(1, batch.action.unsqueeze(1)).squeeze(1)
        loss = nn.functional.mse_loss(q_taken, targets)
        if not torch.isfinite(loss):
            raise TrainingDiverged(
                f"loss {loss.item()} is not finite; keep rewards within about -1e6..1e6"
            )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        total += loss.item()
        done += 1
    return total / done


class Weights(NamedTuple):
    """A consistent snapshot of a network's parameters, as (in, out) matrices and biases."""

    matrices: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]


def snapshot(net: nn.Sequential) -> Weights:
    """Copy the weights out of torch, for predictions that never touch a training network."""
    linears = [m for m in net if isinstance(m, nn.Linear)]
    with torch.no_grad():
        return Weights(
            tuple(m.weight.detach().cpu().numpy().T.copy() for m in linears),
            tuple(m.bias.detach().cpu().numpy().copy() for m in linears),
        )


def q_values(weights: Weights, states: np.ndarray) -> np.ndarray:
    """Forward pass in NumPy: about 5 us for one state, against about 30 us in PyTorch."""
    x = states
    last = len(weights.matrices) - 1
    for i, (w, b) in enumerate(zip(weights.matrices, weights.biases, strict=True)):
        x = x @ w + b
        if i < last:
            np.maximum(x, 0.0, out=x)
    return x
