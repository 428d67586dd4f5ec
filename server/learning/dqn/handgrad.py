"""A plain MLP's DQN loss and its gradient, computed by hand (issue 26, "One brain").

Autograd records every operation of the forward pass and walks that graph back; for a
CartPole-sized network (2 x 128, batch 64, one CPU thread) that bookkeeping is a sixth of a
gradient step. An MLP's backward pass is a few matrix products and one kernel per activation,
so the step computes them itself: ``qnet.gradient_step`` (Huber, clip, fused Adam) took 341
against 403 us by autograd, medians of 7 alternating slices on this 2-core machine
(docs/PERFORMANCE.md has the rounds/s it gives).

One implementation for one network (states (N, inputs), parameters as ``net.parameters()``
gives them) and for a stack of brains (states (brains, N, inputs), each parameter
(brains, *shape): ``server/learning/dqn/batched.py``). Networks it takes (``plan``):
``nn.Sequential`` of ``nn.Linear``, ReLU / Tanh / ELU (alpha 0 or more) and ``layers.DuelingHead``,
ending in a linear layer or a dueling head, every linear with a bias and no parameter shared, as
``qnet.build_q_network`` builds them without noisy layers. Anything
else (noisy nets, image brains) keeps autograd. ``tests/test_handgrad.py`` checks every kind
against autograd.
"""

import weakref
from typing import NamedTuple

import torch
from torch import nn

from server.learning.dqn.layers import DuelingHead

_ACTIVATIONS = {nn.ReLU: "relu", nn.ELU: "elu", nn.Tanh: "tanh"}


class Layer(NamedTuple):
    """One step of the forward pass: ``linear`` (weight, bias indices into the parameter
    list), ``dueling`` (value weight, bias, advantage weight, bias), or an activation:
    ``relu``, ``tanh`` or ``elu`` (with its ``alpha``)."""

    kind: str
    params: tuple[int, ...] = ()
    alpha: float = 1.0


class Plan(NamedTuple):
    """A network as ``forward`` and ``loss_gradients`` take it."""

    layers: tuple[Layer, ...]
    parameters: tuple[torch.Tensor, ...]  # in net.parameters() order


# A network's plan, found once per network object (its modules never change once built).
_PLANS: "weakref.WeakKeyDictionary[nn.Module, Plan | None]" = weakref.WeakKeyDictionary()


def plan(net: nn.Module) -> Plan | None:
    """The network as the steps this module computes, or None for one it does not take."""
    if net not in _PLANS:
        _PLANS[net] = _plan(net)
    return _PLANS[net]


def _plan(net: nn.Module) -> Plan | None:
    """The plan of a network this module takes, else None (the network keeps autograd)."""
    if type(net) is not nn.Sequential:
        return None
    steps: list[Layer] = []
    parameters: list[torch.Tensor] = []
    for module in net:
        kind = type(module)
        if kind in _ACTIVATIONS:
            alpha = getattr(module, "alpha", 1.0)
            if alpha < 0:  # elu_backward from the output needs alpha >= 0
                return None
            steps.append(Layer(_ACTIVATIONS[kind], alpha=alpha))
            continue
        if kind is nn.Linear:
            linears = (module,)
        elif kind is DuelingHead and type(module.value) is type(module.advantage) is nn.Linear:
            linears = (module.value, module.advantage)  # the order DuelingHead registers them
        else:
            return None
        if any(m.bias is None for m in linears):
            return None
        first = len(parameters)
        parameters += [t for m in linears for t in (m.weight, m.bias)]
        indices = tuple(range(first, len(parameters)))
        steps.append(Layer("linear" if kind is nn.Linear else "dueling", indices))
    if not steps or steps[-1].kind in _ACTIVATIONS.values():
        return None
    if len({id(t) for t in parameters}) < len(parameters):  # tied weights: one gradient each
        return None
    return Plan(tuple(steps), tuple(parameters))


def forward(
    layers: tuple[Layer, ...], params: list[torch.Tensor], x: torch.Tensor
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Q-values of states ``x`` (N, inputs) or (brains, N, inputs), and the input of every
    layer (what the backward pass needs)."""
    inputs = []
    for layer in layers:
        inputs.append(x)
        if layer.kind == "linear":
            x = _linear(x, params[layer.params[0]], params[layer.params[1]])
        elif layer.kind == "dueling":
            value = _linear(x, params[layer.params[0]], params[layer.params[1]])
            advantage = _linear(x, params[layer.params[2]], params[layer.params[3]])
            x = value + advantage - advantage.mean(dim=-1, keepdim=True)
        elif layer.kind == "relu":
            x = torch.relu(x)
        elif layer.kind == "elu":
            x = nn.functional.elu(x, layer.alpha)
        else:
            x = torch.tanh(x)
    return x, inputs


def loss_gradients(
    layers: tuple[Layer, ...],
    params: list[torch.Tensor],
    states: torch.Tensor,
    actions: torch.Tensor,
    targets: torch.Tensor,
    weights: torch.Tensor,
    huber: bool,
) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """``qnet.gradient_step``'s loss, mean over the batch of weight x (Huber or squared
    error) of Q(s, a) against ``targets``: a scalar, or one per brain; the errors
    Q(s, a) - y; and the loss's gradient for every parameter, in ``params`` order (for a
    stack, each brain's gradient of its own loss). Call it under ``torch.no_grad()``."""
    q, inputs = forward(layers, params, states)
    chosen = actions.unsqueeze(-1)
    errors = q.gather(-1, chosen).squeeze(-1) - targets
    if huber:  # smooth_l1_loss with beta 1 (qnet's), and its derivative
        per_item = nn.functional.smooth_l1_loss(errors, torch.zeros_like(errors), reduction="none")
        slope = errors.clamp(-1.0, 1.0)
    else:
        per_item = errors * errors
        slope = 2.0 * errors
    loss = (weights * per_item).mean(dim=-1)
    d_chosen = (weights * slope * (1.0 / errors.shape[-1])).to(q.dtype)
    d_out = torch.zeros_like(q).scatter_(-1, chosen, d_chosen.unsqueeze(-1))
    return loss, errors, _backward(layers, params, inputs, q, d_out)


def _backward(
    layers: tuple[Layer, ...],
    params: list[torch.Tensor],
    inputs: list[torch.Tensor],
    out: torch.Tensor,
    d_out: torch.Tensor,
) -> list[torch.Tensor]:
    """Every parameter's gradient, from the network's output ``out`` and the loss's gradient
    there, layer by layer back from the last (an activation's is found from its output)."""
    grads: list[torch.Tensor | None] = [None] * len(params)
    d_x, y = d_out, out  # the gradient at a layer's output, and that output
    for index in range(len(layers) - 1, -1, -1):
        layer, x = layers[index], inputs[index]
        needs_input = index > 0
        if layer.kind == "linear":
            d_x = _linear_backward(layer.params, params, grads, x, d_x, needs_input)
        elif layer.kind == "dueling":  # Q = V + A - mean(A): dV = sum of dQ, dA = dQ - mean(dQ)
            d_value = d_x.sum(dim=-1, keepdim=True)
            d_advantage = d_x - d_x.mean(dim=-1, keepdim=True)
            d_x = _linear_backward(layer.params[:2], params, grads, x, d_value, needs_input)
            d_a = _linear_backward(layer.params[2:], params, grads, x, d_advantage, needs_input)
            d_x = d_x + d_a if needs_input else None
        else:
            d_x = _activation_backward(layer, d_x, y)
        y = x
    return grads


def _linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """nn.Linear: x (N, in) @ weight (out, in)^T + bias, or the same for every brain of a
    stack, x (B, N, in), weight (B, out, in), bias (B, out)."""
    if x.dim() == 2:
        return torch.addmm(bias, x, weight.t())
    return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))


def _linear_backward(
    indices: tuple[int, ...],
    params: list[torch.Tensor],
    grads: list,
    x: torch.Tensor,
    d_y: torch.Tensor,
    needs_input: bool,
) -> torch.Tensor | None:
    """y = x W^T + b: dW = dy^T x, db = sum of dy over the batch, dx = dy W."""
    weight_index, bias_index = indices
    grads[weight_index] = d_y.transpose(-2, -1) @ x
    grads[bias_index] = d_y.sum(dim=-2)
    return d_y @ params[weight_index] if needs_input else None


def _activation_backward(layer: Layer, d_y: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The gradient through an activation from its output y: the kernels autograd runs for
    these activations, one operation each (written out, ELU's was four)."""
    if layer.kind == "relu":
        return torch.ops.aten.threshold_backward(d_y, y, 0)
    if layer.kind == "elu":  # y' = 1 above 0, alpha e^x = y + alpha below
        return torch.ops.aten.elu_backward(d_y, layer.alpha, 1, 1.0, True, y)
    return torch.ops.aten.tanh_backward(d_y, y)
