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

_ACTIVATIONS = {"elu": nn.ELU, "relu": nn.ReLU, "tanh": nn.Tanh}


class DuelingHead(nn.Module):
    """Q = V + A - mean(A) from one hidden representation (Wang et al., 2016)."""

    def __init__(self, width: int, actions: int):
        super().__init__()
        self.value = nn.Linear(width, 1)
        self.advantage = nn.Linear(width, actions)

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        advantage = self.advantage(hidden)
        return self.value(hidden) + advantage - advantage.mean(dim=1, keepdim=True)

    def folded(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The single linear layer this head equals: Q is linear in the hidden units."""
        weight = self.advantage.weight - self.advantage.weight.mean(dim=0) + self.value.weight
        bias = self.advantage.bias - self.advantage.bias.mean() + self.value.bias
        return weight, bias


def build_q_network(
    input_width: int,
    nodes: int,
    layers: int,
    actions: int,
    activation: str = "relu",
    dueling: bool = False,
) -> nn.Sequential:
    """MLP: input -> ``layers`` x (Linear(nodes), activation) -> Linear(actions) or dueling."""
    modules: list[nn.Module] = []
    width = input_width
    for _ in range(layers):
        modules += [nn.Linear(width, nodes), _ACTIVATIONS[activation]()]
        width = nodes
    modules.append(DuelingHead(width, actions) if dueling else nn.Linear(width, actions))
    return nn.Sequential(*modules)


class TensorBatch(NamedTuple):
    """A sampled batch on the network's device; ``action`` is 0-based here.

    ``weight``: each transition's importance weight (ones for uniform sampling).
    """

    state: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_state: torch.Tensor
    done: torch.Tensor
    weight: torch.Tensor
    steps: torch.Tensor | None = None  # n of an n-step return; None: all one-step


def td_targets(
    net: nn.Module,
    batch: TensorBatch,
    gamma: float,
    target_net: nn.Module | None = None,
    double: bool = False,
) -> torch.Tensor:
    """y = r + gamma^n * Q_target(s', a*), with no bootstrap where the episode ended.

    a* = argmax Q_target(s', .) for DQN; a* = argmax Q_online(s', .) for Double DQN (van
    Hasselt et al., 2016), which removes the max's overestimation. Without a target network
    the online network values s' (its weights as the round starts).
    """
    evaluator = target_net if target_net is not None else net
    with torch.no_grad():
        next_q_all = evaluator(batch.next_state)
        if double:
            best = net(batch.next_state).argmax(dim=1, keepdim=True)
            next_q = next_q_all.gather(1, best).squeeze(1)
        else:
            next_q = next_q_all.max(dim=1).values
        discount = gamma if batch.steps is None else gamma**batch.steps
        return batch.reward + discount * next_q * (1.0 - batch.done)


class TrainingDiverged(ArithmeticError):
    """A loss was not finite (rewards far too large?): that step was not applied."""


def train_round(
    net: nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: TensorBatch,
    gamma: float,
    epochs: int,
    stopping: Callable[[], bool] = lambda: False,
    *,
    target_net: nn.Module | None = None,
    double: bool = False,
    huber: bool = False,
    grad_clip: float = 0.0,
) -> tuple[float, np.ndarray]:
    """One NeuroStudio training round: targets once, then ``epochs`` steps of weighted MSE.

    Returns the mean loss and the TD errors Q(s, a) - y before the first step (the new
    priorities of prioritized replay). ``stopping`` is checked between epochs, so an engine
    that is shutting down does not wait for the rest of a long round.
    """
    targets = td_targets(net, batch, gamma, target_net, double)
    total = 0.0
    done = 0
    td_error = np.zeros(0, dtype=np.float32)
    for _ in range(epochs):
        if done and stopping():
            break
        q_taken = net(batch.state).gather(1, batch.action.unsqueeze(1)).squeeze(1)
        if done == 0:
            td_error = (q_taken - targets).detach().cpu().numpy()
        if huber:
            per_item = nn.functional.smooth_l1_loss(q_taken, targets, reduction="none")
        else:
            per_item = (q_taken - targets) ** 2
        loss = (batch.weight * per_item).mean()
        if not torch.isfinite(loss):
            raise TrainingDiverged(
                f"loss {loss.item()} is not finite; keep rewards within about -1e6..1e6"
            )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if grad_clip > 0:
            nn.utils.clip_grad_norm_(net.parameters(), grad_clip)
        optimizer.step()
        total += loss.item()
        done += 1
    return total / done, td_error


class Weights(NamedTuple):
    """A consistent snapshot of a network's parameters, as (in, out) matrices and biases."""

    matrices: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activation: str = "relu"


def snapshot(net: nn.Sequential) -> Weights:
    """Copy the weights out of torch, for predictions that never touch a training network."""
    activation = next(
        (name for name, kind in _ACTIVATIONS.items() for m in net if isinstance(m, kind)), "relu"
    )
    with torch.no_grad():
        layers = [
            m.folded() if isinstance(m, DuelingHead) else (m.weight, m.bias)
            for m in net
            if isinstance(m, nn.Linear | DuelingHead)
        ]
        return Weights(
            tuple(w.detach().cpu().numpy().T.copy() for w, _ in layers),
            tuple(b.detach().cpu().numpy().copy() for _, b in layers),
            activation,
        )


def q_values(weights: Weights, states: np.ndarray) -> np.ndarray:
    """Forward pass in NumPy: about 5 us for one state, against about 30 us in PyTorch."""
    x = states
    last = len(weights.matrices) - 1
    activate = _NUMPY_ACTIVATIONS[weights.activation]
    for i, (w, b) in enumerate(zip(weights.matrices, weights.biases, strict=True)):
        x = x @ w + b
        if i < last:
            x = activate(x)
    return x


_NUMPY_ACTIVATIONS = {
    "relu": lambda x: np.maximum(x, 0.0, out=x),
    "elu": lambda x: np.where(x > 0.0, x, np.expm1(np.minimum(x, 0.0))),
    "tanh": lambda x: np.tanh(x, out=x),
}


def polyak(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target <- tau * online + (1 - tau) * target, parameter by parameter."""
    with torch.no_grad():
        for t, o in zip(target.parameters(), online.parameters(), strict=True):
            t.mul_(1.0 - tau).add_(o, alpha=tau)
