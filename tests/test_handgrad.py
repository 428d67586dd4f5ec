"""The hand-computed DQN gradient (server/learning/dqn/handgrad.py) against autograd's, for every
network it takes, for one network and for a stack of brains."""

import pytest
import torch
from torch import nn

from server.learning.dqn import handgrad, qnet
from server.learning.dqn.layers import NoisyLinear

KINDS = [
    dict(layers=layers, activation=activation, dueling=dueling, huber=huber)
    for layers in (0, 1, 2)
    for activation in ("relu", "elu", "tanh")
    for dueling in (False, True)
    for huber in (False, True)
]


def autograd_reference(net, states, actions, targets, weights, huber):
    """What qnet.gradient_step computed before the hand path: autograd of the weighted loss."""
    q_taken = net(states).gather(1, actions.unsqueeze(1)).squeeze(1)
    if huber:
        per_item = nn.functional.smooth_l1_loss(q_taken, targets, reduction="none")
    else:
        per_item = (q_taken - targets) ** 2
    loss = (weights * per_item).mean()
    grads = torch.autograd.grad(loss, list(net.parameters()))
    return loss.detach(), (q_taken - targets).detach(), grads


def random_batch(generator, size=32, inputs=5, actions=3):
    states = torch.randn(size, inputs, generator=generator) * 2
    chosen = torch.randint(0, actions, (size,), generator=generator)
    # Targets far and near, so Huber's both branches are taken; weights as PER gives them.
    targets = torch.randn(size, generator=generator) * 3
    weights = torch.rand(size, generator=generator) + 0.5
    return states, chosen, targets, weights


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: "-".join(str(v) for v in k.values()))
def test_one_network_matches_autograd(kind):
    torch.manual_seed(1)
    generator = torch.Generator().manual_seed(2)
    net = qnet.build_q_network(
        5, nodes=16, layers=kind["layers"], actions=3,
        activation=kind["activation"], dueling=kind["dueling"],
    )  # fmt: skip
    batch = random_batch(generator)
    plan = handgrad.plan(net)
    assert plan is not None
    with torch.no_grad():
        loss, errors, grads = handgrad.loss_gradients(
            plan.layers, list(net.parameters()), *batch, kind["huber"]
        )
    want_loss, want_errors, want_grads = autograd_reference(net, *batch, kind["huber"])
    torch.testing.assert_close(loss, want_loss)
    torch.testing.assert_close(errors, want_errors)
    assert len(grads) == len(want_grads)
    for got, want in zip(grads, want_grads, strict=True):
        assert got.shape == want.shape
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dueling", [False, True])
def test_a_stack_gives_each_brain_its_own_gradient(dueling):
    torch.manual_seed(3)
    generator = torch.Generator().manual_seed(4)
    nets = [
        qnet.build_q_network(5, nodes=8, layers=2, actions=3, activation="elu", dueling=dueling)
        for _ in range(4)
    ]
    batches = [random_batch(generator) for _ in nets]
    plan = handgrad.plan(nets[0])
    stacked_params = [torch.stack(ps) for ps in zip(*(n.parameters() for n in nets), strict=True)]
    stacked_batch = [torch.stack(parts) for parts in zip(*batches, strict=True)]
    with torch.no_grad():
        losses, errors, grads = handgrad.loss_gradients(
            plan.layers, stacked_params, *stacked_batch, huber=True
        )
    assert losses.shape == (4,)
    for brain, (net, batch) in enumerate(zip(nets, batches, strict=True)):
        want_loss, want_errors, want_grads = autograd_reference(net, *batch, huber=True)
        torch.testing.assert_close(losses[brain], want_loss)
        torch.testing.assert_close(errors[brain], want_errors)
        for got, want in zip(grads, want_grads, strict=True):
            torch.testing.assert_close(got[brain], want, rtol=1e-5, atol=1e-6)


def test_gradient_step_by_hand_trains_as_autograd_did():
    """Twenty Adam steps with clipping: the hand path's weights follow autograd's."""
    torch.manual_seed(5)
    generator = torch.Generator().manual_seed(6)
    by_hand = qnet.build_q_network(5, nodes=16, layers=2, actions=3)
    by_autograd = qnet.build_q_network(5, nodes=16, layers=2, actions=3)
    by_autograd.load_state_dict(by_hand.state_dict())
    hand_optimizer, reference_optimizer = qnet.adam(by_hand, 1e-2), qnet.adam(by_autograd, 1e-2)
    for _ in range(20):
        states, chosen, targets, weights = random_batch(generator)
        batch = qnet.TensorBatch(states, chosen, targets, states, targets * 0, weights)
        loss, errors = qnet.gradient_step(
            by_hand, hand_optimizer, batch, targets, huber=True, grad_clip=1.0, td_error=True
        )
        want_loss, want_errors, grads = autograd_reference(
            by_autograd, states, chosen, targets, weights, huber=True
        )
        for weight, grad in zip(by_autograd.parameters(), grads, strict=True):
            weight.grad = grad
        nn.utils.clip_grad_norm_(list(by_autograd.parameters()), 1.0)
        reference_optimizer.step()
        assert loss == pytest.approx(want_loss.item(), rel=1e-4)
        torch.testing.assert_close(torch.from_numpy(errors), want_errors, rtol=1e-4, atol=1e-5)
    for got, want in zip(by_hand.parameters(), by_autograd.parameters(), strict=True):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)


def test_networks_it_does_not_take_keep_autograd():
    noisy = qnet.build_q_network(4, nodes=8, layers=1, actions=2, noisy=True)
    assert handgrad.plan(noisy) is None
    assert handgrad.plan(nn.Sequential(nn.Linear(4, 8), nn.Sigmoid(), nn.Linear(8, 2))) is None
    assert handgrad.plan(nn.Sequential(nn.Linear(4, 8, bias=False))) is None
    assert handgrad.plan(nn.Sequential(nn.Linear(4, 8), nn.ReLU())) is None
    assert handgrad.plan(nn.Sequential(nn.Linear(4, 4), nn.ELU(-0.5), nn.Linear(4, 2))) is None
    shared = nn.Linear(4, 4)
    assert handgrad.plan(nn.Sequential(shared, nn.ReLU(), shared)) is None
    assert isinstance(noisy[0], NoisyLinear)


def test_double_weights_give_the_network_its_own_dtype():
    """Importance weights in float64 (NumPy's default) against a float32 network, as autograd
    promoted them: the gradients stay float32."""
    net = qnet.build_q_network(5, nodes=8, layers=1, actions=3)
    states, chosen, targets, weights = random_batch(torch.Generator().manual_seed(7))
    with torch.no_grad():
        _, _, grads = handgrad.loss_gradients(
            handgrad.plan(net).layers, list(net.parameters()), states, chosen,
            targets, weights.double(), huber=False,
        )  # fmt: skip
    want = autograd_reference(net, states, chosen, targets, weights, huber=False)[2]
    for got, expected in zip(grads, want, strict=True):
        assert got.dtype == torch.float32
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
