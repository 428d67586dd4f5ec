"""server/learning/dqn/qnet.py: the network, the DQN update, and the NumPy forward pass."""

import copy

import numpy as np
import pytest
import torch
from torch import nn

from server.common.weights import q_values
from server.learning.dqn import qnet


def hand_net() -> nn.Sequential:
    """0 hidden layers: Q(s) = W s + b, with weights chosen so every result is exact."""
    net = qnet.build_q_network(2, nodes=7, layers=0, actions=2)
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 2.0]]))
        net[0].bias.copy_(torch.tensor([0.5, -1.0]))
    return net


def hand_batch() -> qnet.TensorBatch:
    return qnet.TensorBatch(
        state=torch.tensor([[1.0, 0.0], [0.0, 1.0]]),
        action=torch.tensor([0, 1]),
        reward=torch.tensor([1.0, -2.0]),
        next_state=torch.tensor([[1.0, 1.0], [2.0, 3.0]]),
        done=torch.tensor([0.0, 1.0]),
        weight=torch.ones(2),
    )


def test_network_shapes() -> None:
    net = qnet.build_q_network(5, nodes=16, layers=2, actions=3)
    kinds = [type(m) for m in net]
    assert kinds == [nn.Linear, nn.ReLU, nn.Linear, nn.ReLU, nn.Linear]
    assert (net[0].in_features, net[0].out_features) == (5, 16)
    assert (net[2].in_features, net[2].out_features) == (16, 16)
    assert (net[4].in_features, net[4].out_features) == (16, 3)
    linear = qnet.build_q_network(5, nodes=16, layers=0, actions=3)
    assert len(linear) == 1 and (linear[0].in_features, linear[0].out_features) == (5, 3)


def test_td_targets_by_hand() -> None:
    # Q(s'1) = [1*1 + 0.5, 2*1 - 1] = [1.5, 1.0]: y1 = 1 + 0.5 * 1.5 = 1.75.
    # Q(s'2) = [2 + 0.5, 6 - 1] = [2.5, 5.0], but the episode ended: y2 = r2 = -2.
    targets = qnet.td_targets(hand_net(), hand_batch(), gamma=0.5)
    assert torch.equal(targets, torch.tensor([1.75, -2.0]))
    assert not targets.requires_grad


def test_td_targets_with_gamma_zero_are_the_rewards() -> None:
    targets = qnet.td_targets(hand_net(), hand_batch(), gamma=0.0)
    assert torch.equal(targets, torch.tensor([1.0, -2.0]))


def test_train_round_loss_is_the_mse_of_the_taken_actions() -> None:
    # Q(s1, a=0) = 1 + 0.5 = 1.5 against 1.75; Q(s2, a=1) = 2 - 1 = 1 against -2.
    # MSE = ((1.5 - 1.75)^2 + (1 - (-2))^2) / 2 = (0.0625 + 9) / 2 = 4.53125.
    net = hand_net()
    before = [p.detach().clone() for p in net.parameters()]
    optimizer = torch.optim.SGD(net.parameters(), lr=0.0)
    loss, td_error = qnet.train_round(net, optimizer, hand_batch(), gamma=0.5, epochs=1)
    assert loss == 4.53125
    assert td_error.tolist() == [-0.25, 3.0]  # Q(s, a) - y, the new priorities' source
    assert all(torch.equal(a, b) for a, b in zip(before, net.parameters(), strict=True))


def test_train_round_keeps_its_targets_fixed_for_all_epochs() -> None:
    """Targets once per round (NeuroStudio's fit on fixed targets), then Epochs steps."""
    net, reference = hand_net(), hand_net()
    batch = hand_batch()
    loss, _ = qnet.train_round(
        net, torch.optim.SGD(net.parameters(), lr=0.05), batch, gamma=0.5, epochs=3
    )
    # The same round written out: targets from the starting weights, three SGD steps.
    optimizer = torch.optim.SGD(reference.parameters(), lr=0.05)
    targets = torch.tensor([1.75, -2.0])
    losses = []
    for _ in range(3):
        q = reference(batch.state).gather(1, batch.action.unsqueeze(1)).squeeze(1)
        step_loss = ((q - targets) ** 2).mean()
        optimizer.zero_grad()
        step_loss.backward()
        optimizer.step()
        losses.append(step_loss.item())
    assert loss == pytest.approx(sum(losses) / 3, rel=1e-6)
    for a, b in zip(net.parameters(), reference.parameters(), strict=True):
        assert torch.allclose(a, b, atol=1e-6)


def test_train_round_reduces_the_loss_on_a_fixed_batch() -> None:
    torch.manual_seed(0)
    net = qnet.build_q_network(6, nodes=32, layers=2, actions=4)
    generator = torch.Generator().manual_seed(1)
    batch = qnet.TensorBatch(
        state=torch.rand(64, 6, generator=generator),
        action=torch.randint(0, 4, (64,), generator=generator),
        reward=torch.rand(64, generator=generator),
        next_state=torch.rand(64, 6, generator=generator),
        done=torch.ones(64),  # no bootstrap: a fixed regression target
        weight=torch.ones(64),
    )
    optimizer = torch.optim.Adam(net.parameters(), lr=0.01)
    losses = [qnet.train_round(net, optimizer, batch, gamma=0.9, epochs=5)[0] for _ in range(40)]
    assert losses[-1] < losses[0] / 5, (losses[0], losses[-1])


def test_numpy_forward_matches_torch() -> None:
    torch.manual_seed(3)
    net = qnet.build_q_network(12, nodes=48, layers=3, actions=7)
    states = np.random.default_rng(0).normal(size=(20, 12)).astype(np.float32)
    expected = net(torch.from_numpy(states)).detach().numpy()
    got = q_values(qnet.snapshot(net), states)
    assert got.shape == (20, 7)
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)


def test_numpy_forward_of_a_linear_net() -> None:
    got = q_values(qnet.snapshot(hand_net()), np.array([[1.0, 1.0]], dtype=np.float32))
    assert got.tolist() == [[1.5, 1.0]]


def test_snapshot_is_a_copy() -> None:
    net = hand_net()
    weights = qnet.snapshot(net)
    saved = copy.deepcopy(weights)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(1.0)
    for a, b in zip(weights.matrices + weights.biases, saved.matrices + saved.biases, strict=True):
        np.testing.assert_array_equal(a, b)
    assert weights.matrices[0].shape == (2, 2)  # stored as (in, out)
    assert weights.matrices[0].tolist() == [[1.0, 0.0], [0.0, 2.0]]


def test_importance_weights_scale_each_transitions_squared_error() -> None:
    # Errors -0.25 and 3 (see above); weights 1 and 0.5: (0.0625 * 1 + 9 * 0.5) / 2.
    batch = hand_batch()._replace(weight=torch.tensor([1.0, 0.5]))
    optimizer = torch.optim.SGD(hand_net().parameters(), lr=0.0)
    loss, _ = qnet.train_round(hand_net(), optimizer, batch, gamma=0.5, epochs=1)
    assert loss == pytest.approx((0.0625 + 4.5) / 2)


@pytest.mark.parametrize("activation", ["relu", "elu", "tanh"])
def test_numpy_forward_matches_torch_for_each_activation(activation) -> None:
    torch.manual_seed(4)
    net = qnet.build_q_network(6, nodes=16, layers=2, actions=3, activation=activation)
    states = np.random.default_rng(1).normal(size=(10, 6)).astype(np.float32)
    expected = net(torch.from_numpy(states)).detach().numpy()
    weights = qnet.snapshot(net)
    assert weights.activation == activation
    np.testing.assert_allclose(q_values(weights, states), expected, atol=1e-5)


@pytest.mark.parametrize("fused", [True, None], ids=["fused", "foreach"])
def test_the_direct_adam_step_and_clip_are_the_optimizers_own_bit_for_bit(fused) -> None:
    """gradient_step skips optimizer.step's and clip_grad_norm_'s machinery: the weights and
    Adam's state must be exactly what they would have made (a checkpoint holds that state)."""
    torch.manual_seed(0)
    net = qnet.build_q_network(7, 32, 2, 3)
    twin = copy.deepcopy(net)
    fast = torch.optim.Adam(net.parameters(), lr=0.01, fused=fused)
    usual = torch.optim.Adam(twin.parameters(), lr=0.01, fused=fused)
    for _ in range(5):
        x = torch.randn(16, 7)
        for network in (net, twin):
            for weight in network.parameters():
                weight.grad = None
            network(x).pow(2).mean().backward()
        qnet.clip_gradients(qnet.parameters(net), 0.5)
        qnet.adam_step(fast)
        torch.nn.utils.clip_grad_norm_(twin.parameters(), 0.5)
        usual.step()
    for mine, theirs in zip(net.parameters(), twin.parameters(), strict=True):
        assert torch.equal(mine, theirs)
    for index, state in usual.state_dict()["state"].items():
        for key, value in state.items():
            assert torch.equal(fast.state_dict()["state"][index][key], value), key
