"""The Q-network, its DQN update, and its weights as NumPy snapshots (``server/common/weights.py``).

NeuroStudio's network: ``Layers`` hidden layers of ``Nodes`` ReLU units, a linear output per
action, Adam, mean squared error. Its training round was Keras ``fit`` on targets computed once
per sampled batch, then ``Epochs`` passes: the targets stay fixed during a round, which keeps a
round from chasing its own updates.
"""

import inspect
import math
import weakref
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from torch.optim.adam import adam as adam_update

from server.common.weights import Weights
from server.learning.dqn import handgrad
from server.learning.dqn.layers import DuelingHead, NoisyLinear
from server.learning.shared import frames

_TORCH_VERSION = tuple(int(part) for part in torch.__version__.split(".")[:2])

_ACTIVATIONS = {"elu": nn.ELU, "relu": nn.ReLU, "tanh": nn.Tanh}

# A network's noisy layers and its parameters, found once: walking a network's modules costs
# tens of microseconds each time, and a round asked for them about ten times (a sixth of a
# small network's round). A network's layers and parameters never change once it is built
# (weights are copied into them in place); a copy (deepcopy) is a network of its own here.
_NOISY_LAYERS: "weakref.WeakKeyDictionary[nn.Module, list]" = weakref.WeakKeyDictionary()
_PARAMETERS: "weakref.WeakKeyDictionary[nn.Module, list]" = weakref.WeakKeyDictionary()


def noisy_layers(net: nn.Module) -> list["NoisyLinear"]:
    layers = _NOISY_LAYERS.get(net)
    if layers is None:
        layers = _NOISY_LAYERS[net] = [m for m in net.modules() if isinstance(m, NoisyLinear)]
    return layers


def parameters(net: nn.Module) -> list[nn.Parameter]:
    found = _PARAMETERS.get(net)
    if found is None:
        found = _PARAMETERS[net] = list(net.parameters())
    return found


def reset_noise(net: nn.Module, generator: torch.Generator | None = None) -> None:
    """New noise in every noisy layer of ``net`` (nothing for a plain network), drawn from
    ``generator`` (a learner's own, so that brains sharing a process do not share noise, and
    a checkpoint can keep its state), else PyTorch's global one."""
    for module in noisy_layers(net):
        module.reset_noise(generator)


def is_noisy(net: nn.Module) -> bool:
    return bool(noisy_layers(net))


def build_q_network(
    input_width: int,
    nodes: int,
    layers: int,
    actions: int,
    activation: str = "relu",
    dueling: bool = False,
    noisy: bool = False,
) -> nn.Sequential:
    """MLP: input -> ``layers`` x (Linear(nodes), activation) -> Linear(actions) or dueling.

    With ``noisy`` every linear layer is a NoisyLinear, as in the noisy DQN of Fortunato et al.
    """
    linear = NoisyLinear if noisy else nn.Linear
    modules: list[nn.Module] = []
    width = input_width
    for _ in range(layers):
        modules += [linear(width, nodes), _ACTIVATIONS[activation]()]
        width = nodes
    modules.append(DuelingHead(width, actions, linear) if dueling else linear(width, actions))
    return nn.Sequential(*modules)


class ImageQNet(nn.Module):
    """An image brain's network: its state is the stacked frames, (C, H, W) = ``image`` as
    pixel values 0..255, then the rest (VectorObservations, the encoded last action). The
    frames are scaled to 0..1 and go through the convolutions of ``server/common/convspec.py`` (or,
    without ``convolutions``, are flattened as they are: Core ``mlp``); what they give joins
    the rest in ``head``, an MLP from ``build_q_network`` (dueling and noisy as asked)."""

    def __init__(self, image: tuple[int, int, int], convolutions: bool, rest: int, head: Callable):
        super().__init__()
        self.image = image
        self.convs, features = frames.convolutions(image, convolutions)
        self.head = head(features + rest)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.head(frames.features(self.convs, self.image, state))


def adam(net: nn.Module, learning_rate: float) -> torch.optim.Adam:
    """Adam, fused into one kernel per parameter where PyTorch has that kernel (CPU from 2.4,
    CUDA): the same update, in about 12% less time per round of a 256x256 network, batch 64,
    on a 2-core CPU than the per-tensor loop (1.96 against 2.22 ms, medians of 6 x 300
    rounds)."""
    device = next(net.parameters()).device
    fused = device.type == "cuda" or (device.type == "cpu" and _TORCH_VERSION >= (2, 4))
    return torch.optim.Adam(net.parameters(), lr=learning_rate, fused=fused or None)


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
    # 1 where the row is a demonstrated step the large-margin term applies to; None: none is
    demonstrated: torch.Tensor | None = None


def td_targets(
    net: nn.Module,
    batch: TensorBatch,
    gamma: float,
    target_net: nn.Module | None = None,
    double: bool = False,
    noise: torch.Generator | None = None,
) -> torch.Tensor:
    """y = r + gamma^n * Q_target(s', a*), with no bootstrap where the episode ended.

    a* = argmax Q_target(s', .) for DQN; a* = argmax Q_online(s', .) for Double DQN (van
    Hasselt et al., 2016), which removes the max's overestimation. Without a target network
    the online network values s' (its weights as the round starts).
    """
    evaluator = target_net if target_net is not None else net
    with torch.no_grad():
        reset_noise(evaluator, noise)  # noisy nets: the targets see noise of their own
        next_q_all = _q_values(evaluator, batch.next_state)
        if double:
            best = _q_values(net, batch.next_state).argmax(dim=1, keepdim=True)
            next_q = next_q_all.gather(1, best).squeeze(1)
        else:
            next_q = next_q_all.max(dim=1).values
        discount = gamma if batch.steps is None else gamma**batch.steps
        return batch.reward + discount * next_q * (1.0 - batch.done)


def _q_values(net: nn.Module, states: torch.Tensor) -> torch.Tensor:
    """``net(states)``; for a plain MLP without the module calls (about 5 us each, a tenth
    of a small network's targets)."""
    by_hand = handgrad.plan(net)
    if by_hand is None:
        return net(states)
    return handgrad.forward(by_hand.layers, by_hand.parameters, states)[0]


class TrainingDiverged(ArithmeticError):
    """A loss was not finite (rewards far too large?): that step was not applied."""


def gradient_step(
    net: nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: TensorBatch,
    targets: torch.Tensor,
    *,
    huber: bool = False,
    grad_clip: float = 0.0,
    td_error: bool = False,
    noise: torch.Generator | None = None,
    margin: tuple[float, float] = (0.0, 0.0),
) -> tuple[float, np.ndarray | None]:
    """One epoch of a round: a step of weighted MSE (or Huber) towards fixed ``targets``,
    plus ``margin``'s (margin, weight) large-margin term on the batch's demonstrated rows.

    Returns the loss and, with ``td_error``, the TD errors Q(s, a) - y before the step (the
    new priorities of prioritized replay). Raises TrainingDiverged, without stepping, if the
    loss is not finite.
    """
    reset_noise(net, noise)  # noisy nets: new noise for every gradient step
    supervised = batch.demonstrated is not None and margin[1] > 0
    by_hand = None if supervised else handgrad.plan(net)
    weights = list(by_hand.parameters) if by_hand is not None else parameters(net)
    if by_hand is not None:  # a plain MLP: its gradient by hand, without autograd's graph
        with torch.no_grad():
            loss, difference, grads = handgrad.loss_gradients(
                by_hand.layers, weights, batch.state, batch.action, targets, batch.weight, huber
            )
    else:
        q_all = net(batch.state)
        q_taken = q_all.gather(1, batch.action.unsqueeze(1)).squeeze(1)
        difference = (q_taken - targets).detach()
        if huber:
            per_item = nn.functional.smooth_l1_loss(q_taken, targets, reduction="none")
        else:
            per_item = (q_taken - targets) ** 2
        loss = (batch.weight * per_item).mean()
        if supervised:
            loss = loss + margin[1] * margin_loss(
                q_all, batch.action, batch.demonstrated, margin[0]
            )
    errors = difference.cpu().numpy() if td_error else None
    value = loss.item()
    if not math.isfinite(value):
        raise TrainingDiverged(f"loss {value} is not finite; keep rewards within about -1e6..1e6")
    if by_hand is not None:
        for weight, grad in zip(weights, grads, strict=True):
            weight.grad = grad
    else:
        for weight in weights:  # optimizer.zero_grad(set_to_none=True), without its machinery
            weight.grad = None
        loss.backward()
    if grad_clip > 0:
        clip_gradients(weights, grad_clip)
    adam_step(optimizer)
    return value, errors


def margin_loss(
    q_all: torch.Tensor, action: torch.Tensor, demonstrated: torch.Tensor, margin: float
) -> torch.Tensor:
    """DQfD's supervised term, max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E) with l = ``margin``
    but 0 for the demonstrated action a_E: zero once a_E leads every other action by the
    margin. Its mean over the ``demonstrated`` rows (a 0/1 mask)."""
    penalty = torch.full_like(q_all, margin)
    penalty.scatter_(1, action.unsqueeze(1), 0.0)
    best = (q_all + penalty).max(dim=1).values
    taken = q_all.gather(1, action.unsqueeze(1)).squeeze(1)
    return (demonstrated * (best - taken)).sum() / demonstrated.sum().clamp(min=1.0)


# torch.nn.utils.clip_grad_norm_'s: the gradients are scaled by max / (norm + this), at most 1.
CLIP_EPSILON = 1e-6


def clip_gradients(weights: list[torch.Tensor], max_norm: float) -> None:
    """``clip_grad_norm_(weights, max_norm)``: the same norm of the norms and the same scale,
    in three foreach operations without its checks and grouping (about 0.1 ms a step)."""
    grads = [w.grad for w in weights if w.grad is not None]
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    torch._foreach_mul_(grads, (max_norm / (total + CLIP_EPSILON)).clamp(max=1.0))


# The keyword arguments this torch's functional Adam takes (they changed between 2.1 and 2.13).
ADAM_KEYWORDS = set(inspect.signature(adam_update).parameters)


def adam_step(optimizer: torch.optim.Optimizer) -> None:
    """``optimizer.step()`` for ``adam``'s optimizer (one group, no closure), without the
    machinery around each call (hooks, profiler ranges, a compile guard, the grouping: about
    0.2 ms, a tenth of a small network's round, in benchmarks/trainer_throughput.py's
    profile): its state made as ``step`` makes it (``_init_group``), then the function
    ``step`` calls, on the same settings. Another optimizer, or a torch without
    ``_init_group``, steps as usual."""
    if not isinstance(optimizer, torch.optim.Adam) or not hasattr(optimizer, "_init_group"):
        optimizer.step()
        return
    group = optimizer.param_groups[0]
    params, grads, exp_avgs, exp_avg_sqs, max_exp_avg_sqs, steps = [], [], [], [], [], []
    with torch.no_grad():
        has_complex = optimizer._init_group(
            group, params, grads, exp_avgs, exp_avg_sqs, max_exp_avg_sqs, steps
        )
        settings = {
            "amsgrad": group["amsgrad"],
            "has_complex": has_complex,
            "beta1": group["betas"][0],
            "beta2": group["betas"][1],
            "lr": group["lr"],
            "weight_decay": group["weight_decay"],
            "eps": group["eps"],
            "maximize": group["maximize"],
            "foreach": group["foreach"],
            "capturable": group["capturable"],
            "differentiable": group["differentiable"],
            "fused": group["fused"],
            "decoupled_weight_decay": group.get("decoupled_weight_decay", False),
        }
        adam_update(
            params,
            grads,
            exp_avgs,
            exp_avg_sqs,
            max_exp_avg_sqs,
            steps,
            **{key: value for key, value in settings.items() if key in ADAM_KEYWORDS},
        )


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

    Returns the mean loss and the TD errors before the first step. ``stopping`` is checked
    between epochs, so an engine that is shutting down does not wait for the rest of a long
    round. (A trainer runs a round's epochs one at a time instead: ``server/learner.Round``.)
    """
    targets = td_targets(net, batch, gamma, target_net, double)
    losses: list[float] = []
    td_error = np.zeros(0, dtype=np.float32)
    for _ in range(epochs):
        if losses and stopping():
            break
        loss, errors = gradient_step(
            net, optimizer, batch, targets, huber=huber, grad_clip=grad_clip, td_error=not losses
        )
        td_error = td_error if errors is None else errors
        losses.append(loss)
    reset_noise(net)  # the answers until the next round explore with noise no step has used
    return sum(losses) / len(losses), td_error


def snapshot(net: nn.Module, greedy: bool = False) -> Weights:
    """Copy the weights out of torch, for predictions that never touch a training network.

    Noisy layers give their current noisy weights, or with ``greedy`` their means.
    """
    if isinstance(net, ImageQNet):
        return snapshot(net.head, greedy)._replace(**frames.kernel_weights(net.convs, net.image))
    activation = next(
        (name for name, kind in _ACTIVATIONS.items() for m in net if isinstance(m, kind)), "relu"
    )
    # Only a noisy layer answers differently in training mode: a plain network is left as it
    # is (switching modes walks every module).
    was_training = net.training
    toggles = is_noisy(net) and was_training == greedy
    if toggles:
        net.train(not greedy)
    try:
        with torch.no_grad():
            layers = [
                m.folded() if isinstance(m, DuelingHead) else (m.weight, m.bias)
                for m in net
                if isinstance(m, nn.Linear | NoisyLinear | DuelingHead)
            ]
            return Weights(
                tuple(w.detach().cpu().numpy().T.copy() for w, _ in layers),
                tuple(b.detach().cpu().numpy().copy() for _, b in layers),
                activation,
            )
    finally:
        if toggles:
            net.train(was_training)


def load_snapshot(net: nn.Sequential, weights: Weights) -> None:
    """Make ``net`` answer as ``weights`` do: the inverse of ``snapshot(net, greedy=True)``.

    For restarts and recoveries, where the snapshot is all there is. Noisy layers get the
    snapshot as their means and keep their own noise scales. A dueling head gets the folded
    layer W as its advantage stream and the mean of W's rows as its value stream, which gives
    back exactly V + A - mean A = W. Raises ValueError if the shapes differ.
    """
    if isinstance(net, ImageQNet):
        frames.load_kernels(net.convs, net.image, weights)
        return load_snapshot(net.head, weights)
    layers = [m for m in net if isinstance(m, nn.Linear | NoisyLinear | DuelingHead)]
    if len(layers) != len(weights.matrices):
        raise ValueError(f"{len(weights.matrices)} layers of weights for {len(layers)} layers")
    with torch.no_grad():
        for module, matrix, bias in zip(layers, weights.matrices, weights.biases, strict=True):
            w, b = torch.from_numpy(np.array(matrix.T)), torch.from_numpy(np.array(bias))
            if isinstance(module, DuelingHead):
                _assign(module.advantage, w, b)
                _assign(module.value, w.mean(dim=0, keepdim=True), b.mean().reshape(1))
            else:
                _assign(module, w, b)


def _assign(layer: nn.Module, weight: torch.Tensor, bias: torch.Tensor) -> None:
    noisy = isinstance(layer, NoisyLinear)
    target_w = layer.weight_mu if noisy else layer.weight
    target_b = layer.bias_mu if noisy else layer.bias
    if target_w.shape != weight.shape or target_b.shape != bias.shape:
        raise ValueError(
            f"weights of shape {tuple(weight.shape)} for a layer of {tuple(target_w.shape)}"
        )
    target_w.copy_(weight)
    target_b.copy_(bias)


def is_finite(net: nn.Module) -> bool:
    """True if every parameter is finite: a tensor's norm is finite exactly when its values
    are (or so large, above ~1e19, that its square overflows: diverged all the same). One
    foreach kernel and one check, about 5x faster than a check per tensor, which mattered in
    a round of one small step (0.74 against 0.15 ms for a MinAtar network)."""
    with torch.no_grad():
        norms = torch._foreach_norm(parameters(net))
        return bool(torch.isfinite(torch.stack(norms)).all())


def polyak(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target <- tau * online + (1 - tau) * target, parameter by parameter."""
    with torch.no_grad():
        torch._foreach_lerp_(parameters(target), parameters(online), tau)
