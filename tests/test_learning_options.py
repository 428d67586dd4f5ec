"""The optional learning keys: each one's arithmetic pinned on a tiny hand-computed case."""

import numpy as np
import pytest
import torch
from brains import generations, started
from torch import nn

from protocol.hyperparameters import DEFAULT_HYPERPARAMETERS, Hyperparameters
from protocol.inbound import CallLearningEngine
from server.brains.brain import Brain
from server.common.encoding import observation_features
from server.common.messages import Transition
from server.common.weights import q_values
from server.learning.dqn import layers, qnet
from server.learning.dqn.learner import Learner
from server.learning.dqn.nstep import NStepAccumulator

CPU = torch.device("cpu")


def linear_net(weight: list[list[float]], bias: list[float]) -> nn.Sequential:
    net = qnet.build_q_network(2, nodes=1, layers=0, actions=2)
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor(weight))
        net[0].bias.copy_(torch.tensor(bias))
    return net


def one_transition(reward: float = 1.0, done: float = 0.0) -> qnet.TensorBatch:
    return qnet.TensorBatch(
        state=torch.tensor([[1.0, 0.0]]),
        action=torch.tensor([0]),
        reward=torch.tensor([reward]),
        next_state=torch.tensor([[1.0, 1.0]]),
        done=torch.tensor([done]),
        weight=torch.ones(1),
    )


def test_double_dqn_picks_with_the_online_net_and_values_with_the_target() -> None:
    online = linear_net([[1.0, 0.0], [0.0, 3.0]], [0.0, 0.0])  # Q_online(s') = [1, 3]
    target = linear_net([[5.0, 0.0], [0.0, 2.0]], [0.0, 0.0])  # Q_target(s') = [5, 2]
    batch = one_transition(reward=1.0)
    # DQN with a target network: 1 + 0.5 * max(5, 2) = 3.5.
    assert qnet.td_targets(online, batch, 0.5, target).item() == 3.5
    # Double DQN: the online net picks action 2 (3 > 1), the target values it at 2: 1 + 1 = 2.
    assert qnet.td_targets(online, batch, 0.5, target, double=True).item() == 2.0
    # Double without a target network: picked and valued by the online net: 1 + 1.5 = 2.5.
    assert qnet.td_targets(online, batch, 0.5, None, double=True).item() == 2.5
    # And no bootstrap at all after Done.
    assert qnet.td_targets(online, one_transition(1.0, 1.0), 0.5, target, True).item() == 1.0


def test_polyak_update() -> None:
    target = linear_net([[0.0, 0.0], [0.0, 0.0]], [1.0, 1.0])
    online = linear_net([[4.0, 0.0], [0.0, 4.0]], [5.0, -3.0])
    qnet.polyak(target, online, tau=0.25)
    assert target[0].weight.tolist() == [[1.0, 0.0], [0.0, 1.0]]
    assert target[0].bias.tolist() == [2.0, 0.0]  # 0.75 * 1 + 0.25 * 5, 0.75 * 1 - 0.75


def test_huber_loss_is_linear_beyond_one() -> None:
    # Q(s, a=0) = 1 against the target 1 + 0 (gamma 0): error 0 -> loss 0; reward 4 -> error 3.
    net = linear_net([[1.0, 0.0], [0.0, 1.0]], [0.0, 0.0])
    sgd = torch.optim.SGD(net.parameters(), lr=0.0)
    batch = one_transition(reward=4.0)
    huber, _ = qnet.train_round(net, sgd, batch, 0.0, 1, huber=True)
    mse, _ = qnet.train_round(net, sgd, batch, 0.0, 1)
    assert (huber, mse) == (2.5, 9.0)  # |3| - 0.5, and 3 squared


def test_gradient_clipping_bounds_the_step() -> None:
    net = linear_net([[1.0, 0.0], [0.0, 1.0]], [0.0, 0.0])
    before = [p.detach().clone() for p in net.parameters()]
    sgd = torch.optim.SGD(net.parameters(), lr=1.0)
    qnet.train_round(net, sgd, one_transition(reward=101.0), 0.0, 1, grad_clip=0.5)
    moved = torch.sqrt(
        sum(((p - b) ** 2).sum() for p, b in zip(net.parameters(), before, strict=True))
    )
    assert moved.item() == pytest.approx(0.5, rel=1e-5)  # lr 1 x a gradient clipped to norm 0.5


def learner(**changes) -> Learner:
    hp = Hyperparameters(
        **{"batch_size": 1, "buffer_size": 4, "epochs": 1, "nodes": 4, "layers": 1, **changes}
    )
    made = Learner(hp, 2, CPU, seed=0)
    f = np.ones(2, np.float32)
    made.add(Transition(f, 0, 1, 1.0, f, False))
    return made


def same(a: nn.Module, b: nn.Module) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters(), strict=True))


def test_a_hard_target_update_every_n_rounds() -> None:
    made = learner(target_update=3)
    start = [p.detach().clone() for p in made.target_net.parameters()]
    for _ in range(2):
        made.train_round()
    assert all(torch.equal(p, s) for p, s in zip(made.target_net.parameters(), start, strict=True))
    assert not same(made.target_net, made.net)
    made.train_round()  # the third round copies the online network
    assert same(made.target_net, made.net)


def test_tau_moves_the_target_a_little_every_round() -> None:
    made = learner(tau=0.5)
    before = [p.detach().clone() for p in made.target_net.parameters()]
    made.train_round()
    for t, b, o in zip(made.target_net.parameters(), before, made.net.parameters(), strict=True):
        torch.testing.assert_close(t, 0.5 * b + 0.5 * o)


def test_tau_is_per_gradient_step_so_a_round_of_three_epochs_moves_it_three_steps() -> None:
    made = learner(tau=0.5, epochs=3)
    before = [p.detach().clone() for p in made.target_net.parameters()]
    made.train_round()
    for t, b, o in zip(made.target_net.parameters(), before, made.net.parameters(), strict=True):
        torch.testing.assert_close(t, 0.125 * b + 0.875 * o)  # (1 - 0.5)^3 of the old left


def test_target_update_wins_over_tau() -> None:
    made = learner(tau=0.5, target_update=2)
    start = [p.detach().clone() for p in made.target_net.parameters()]
    made.train_round()  # no soft step: the target waits for its hard copy
    assert all(torch.equal(p, s) for p, s in zip(made.target_net.parameters(), start, strict=True))
    made.train_round()
    assert same(made.target_net, made.net)


def test_a_target_network_by_default_none_when_turned_off_and_one_when_asked_later() -> None:
    assert learner().target_net is not None  # the default Tau
    made = learner(tau=0.0)
    assert made.target_net is None
    made.configure(made.hp.model_copy(update={"target_update": 10}))
    assert made.target_net is not None and same(made.target_net, made.net)
    made.configure(made.hp.model_copy(update={"target_update": 0}))
    assert made.target_net is None


def test_learning_rate_decays_every_round() -> None:
    made = learner(learning_rate=0.1, learning_rate_decay=0.5)
    rates = []
    for _ in range(3):
        made.train_round()
        rates.append(made.optimizer.param_groups[0]["lr"])
    assert rates == [0.1, 0.05, 0.025]


def test_epsilon_schedule_is_linear_then_flat() -> None:
    hp = DEFAULT_HYPERPARAMETERS.model_copy(
        update={"epsilon_start": 1.0, "epsilon_end": 0.1, "epsilon_decay_steps": 10}
    )
    brain = Brain("e", hp, 4, 0, generations())
    seen = []
    for step in (0, 5, 10, 50):
        brain.step = step
        seen.append(round(brain.epsilon(), 6))
    assert seen == [1.0, 0.55, 0.1, 0.1]
    assert Brain("off", DEFAULT_HYPERPARAMETERS, 4, 0, generations()).epsilon() == 0.0


def test_explored_answers_are_random_and_say_so() -> None:
    hp = DEFAULT_HYPERPARAMETERS.model_copy(update={"epsilon_start": 1.0, "epsilon_end": 1.0})
    brain, _ = started(hp)
    call = CallLearningEngine(action_selected=1, reward=0.0, observations="1011")
    features = observation_features("1011", hp)
    brain.observe(call, brain.trajectory("npc")[0], features, features)
    greedy = brain.predict("1011", 1)
    answers = [brain.explore(greedy) for _ in range(200)]
    assert all(a.explored for a in answers)
    assert {a.action for a in answers} == set(range(1, hp.max_actions + 1))
    assert all(a.q_values == greedy.q_values for a in answers)  # the net's values, unchanged
    calm = Brain("c", DEFAULT_HYPERPARAMETERS, 4, 0, generations())
    assert calm.explore(greedy) is greedy and not greedy.explored


def test_dueling_aggregation_and_its_folded_numpy_forward() -> None:
    head = layers.DuelingHead(2, 3)
    with torch.no_grad():
        head.value.weight.copy_(torch.tensor([[1.0, 0.0]]))
        head.value.bias.copy_(torch.tensor([0.5]))
        head.advantage.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 1.0], [2.0, 2.0]]))
        head.advantage.bias.copy_(torch.tensor([0.0, 0.0, -3.0]))
    hidden = torch.tensor([[1.0, 2.0]])
    # V = 1 + 0.5 = 1.5; A = [1, 2, 6 - 3 = 3], mean 2: Q = 1.5 + [-1, 0, 1].
    assert head(hidden).tolist() == [[0.5, 1.5, 2.5]]
    net = qnet.build_q_network(4, nodes=8, layers=2, actions=3, activation="elu", dueling=True)
    states = np.random.default_rng(2).normal(size=(6, 4)).astype(np.float32)
    expected = net(torch.from_numpy(states)).detach().numpy()
    np.testing.assert_allclose(q_values(qnet.snapshot(net), states), expected, atol=1e-5)


def test_priority_beta_anneals_to_one() -> None:
    made = learner(priority_beta=0.4, priority_beta_rounds=4)
    betas = []
    for _ in range(6):
        betas.append(round(made.priority_beta(), 6))
        made.train_round()
    assert betas == [0.4, 0.55, 0.7, 0.85, 1.0, 1.0]
    assert learner().priority_beta() == DEFAULT_HYPERPARAMETERS.priority_beta  # no annealing


def step(chain: NStepAccumulator, t: int, reward: float, n: int, done=False, truncated=False):
    """Transition t: observation [t] -> [t + 1], action t + 1 after action t."""
    obs, next_obs = np.array([t], np.float32), np.array([t + 1], np.float32)
    transition = Transition(obs, t, t + 1, reward, next_obs, done)
    return chain.push(transition, n, gamma=0.5, ends=done or truncated)


def summary(t: Transition) -> tuple:
    return (t.obs[0], t.action, t.reward, t.next_obs[0], t.next_last_action, t.steps, t.done)


def test_n_step_returns_are_cut_at_done() -> None:
    chain = NStepAccumulator()
    assert step(chain, 0, 1.0, n=2) == []  # one reward is not yet two
    # s0 --a1--> (r 1) s1 --a2--> (r 2) s2: R = 1 + 0.5 * 2, bootstrap from (s2, a2), 2 steps.
    assert [summary(t) for t in step(chain, 1, 2.0, n=2)] == [(0, 1, 2.0, 2, 2, 2, False)]
    # Done at the third: the last two are stored with the rewards they have, no bootstrap.
    assert [summary(t) for t in step(chain, 2, 4.0, n=2, done=True)] == [
        (1, 2, 2.0 + 0.5 * 4.0, 3, 3, 2, True),
        (2, 3, 4.0, 3, 3, 1, True),
    ]
    assert len(chain) == 0


def test_n_step_returns_bootstrap_after_truncated_and_start_afresh() -> None:
    chain = NStepAccumulator()
    step(chain, 0, 1.0, n=3)
    stored = step(chain, 1, 1.0, n=3, truncated=True)
    assert [summary(t) for t in stored] == [
        (0, 1, 1.5, 2, 2, 2, False),  # truncated: still bootstrapped, gamma^2 later
        (1, 2, 1.0, 2, 2, 1, False),
    ]
    assert step(chain, 5, 1.0, n=3) == []  # a new chain


def test_a_transition_that_breaks_the_chain_ends_it() -> None:
    chain = NStepAccumulator()
    step(chain, 0, 1.0, n=3)
    stored = step(chain, 7, 0.0, n=3)  # not the state the chain reached
    assert [summary(t) for t in stored] == [(0, 1, 1.0, 1, 1, 1, False)]


def test_one_step_transitions_pass_straight_through() -> None:
    chain = NStepAccumulator()
    [stored] = step(chain, 0, 1.0, n=1)
    assert summary(stored) == (0, 1, 1.0, 1, None, 1, False) and len(chain) == 0


def test_n_step_targets_discount_by_gamma_to_the_n() -> None:
    net = linear_net([[1.0, 0.0], [0.0, 3.0]], [0.0, 0.0])  # max Q(s') = 3
    batch = one_transition(reward=1.0)._replace(steps=torch.tensor([3.0]))
    assert qnet.td_targets(net, batch, 0.5).item() == 1.0 + 0.125 * 3.0


@pytest.mark.parametrize(
    ("ratio", "epochs", "expected"),
    [
        (0.0, 5, [1, 1, 1, 1]),
        (0.5, 1, [0, 1, 0, 1]),
        (4.0, 2, [2, 2, 2, 2]),
        (0.75, 1, [0, 1, 1, 1]),
    ],
)
def test_replay_ratio_schedules_rounds_to_keep_gradient_steps_per_transition(
    ratio, epochs, expected
) -> None:
    hp = DEFAULT_HYPERPARAMETERS.model_copy(update={"replay_ratio": ratio, "epochs": epochs})
    brain = Brain("r", hp, 4, 0, generations())
    assert [brain.rounds_due() for _ in range(4)] == expected


def test_noisy_linear_is_its_means_plus_factorised_noise() -> None:
    layer = layers.NoisyLinear(2, 2)
    with torch.no_grad():
        layer.weight_mu.copy_(torch.tensor([[1.0, 2.0], [3.0, 4.0]]))
        layer.weight_sigma.fill_(0.5)
        layer.bias_mu.copy_(torch.tensor([0.0, 1.0]))
        layer.bias_sigma.fill_(0.25)
        layer.eps_in.copy_(torch.tensor([1.0, -2.0]))
        layer.eps_out.copy_(torch.tensor([2.0, 0.0]))
    # weight = mu + 0.5 * outer([2, 0], [1, -2]) = mu + [[1, -2], [0, 0]];
    # bias = mu + 0.25 * [2, 0].
    assert layer.weight.tolist() == [[2.0, 0.0], [3.0, 4.0]]
    assert layer.bias.tolist() == [0.5, 1.0]
    assert layer(torch.tensor([[1.0, 1.0]])).tolist() == [[2.5, 8.0]]
    layer.eval()  # greedy: the means alone
    assert layer(torch.tensor([[1.0, 1.0]])).tolist() == [[3.0, 8.0]]


def test_noise_is_resampled_with_the_signed_square_root() -> None:
    torch.manual_seed(0)
    layer = layers.NoisyLinear(3, 2)
    before = layer.weight.detach().clone()
    torch.manual_seed(1)
    z = torch.randn(3)
    torch.manual_seed(1)
    layer.reset_noise()
    torch.testing.assert_close(layer.eps_in, z.sign() * z.abs().sqrt())
    assert not torch.equal(layer.weight, before)
    noise = layer.weight - layer.weight_mu
    torch.testing.assert_close(noise, layer.weight_sigma * torch.outer(layer.eps_out, layer.eps_in))


@pytest.mark.parametrize("dueling", [False, True])
def test_noisy_snapshots_act_with_the_noise_and_predict_with_the_means(dueling) -> None:
    net = qnet.build_q_network(4, 8, 2, 3, "elu", dueling=dueling, noisy=True)
    assert qnet.is_noisy(net)
    states = torch.from_numpy(np.random.default_rng(3).normal(size=(5, 4)).astype(np.float32))
    noisy = net(states).detach().numpy()
    acting = q_values(qnet.snapshot(net), states.numpy())
    greedy = q_values(qnet.snapshot(net, greedy=True), states.numpy())
    np.testing.assert_allclose(acting, noisy, atol=1e-5)
    assert net.training  # a greedy snapshot leaves the network as it found it
    net.eval()
    np.testing.assert_allclose(greedy, net(states).detach().numpy(), atol=1e-5)
    assert not np.allclose(acting, greedy)


def test_a_noisy_round_learns_the_noise_scale_and_resamples_the_noise() -> None:
    made = learner(noisy_nets=True)
    layer = made.net[0]
    sigma, eps = layer.weight_sigma.detach().clone(), layer.eps_in.clone()
    made.train_round()
    assert not torch.equal(layer.weight_sigma, sigma)  # sigma is trained
    assert not torch.equal(layer.eps_in, eps)  # and the noise is new
    snapshot = made.weights()
    assert snapshot.greedy_weights is not None
    assert not np.allclose(snapshot.weights.matrices[0], snapshot.greedy_weights.matrices[0])
    assert learner().weights().greedy_weights is None  # plain networks send one set


def test_a_noisy_brain_explores_through_noise_and_predicts_greedily() -> None:
    hp = Hyperparameters(noisy_nets=True, max_actions=4)
    b, _ = started(hp)
    features = np.array([1, 0, 1, 1], np.float32)
    acting = b.predict_features(features, 0)
    greedy = b.predict("1011", 0)
    assert acting.q_values != greedy.q_values
    plain, _ = started(Hyperparameters(max_actions=4))
    assert plain.predict_features(features, 0) == plain.predict("1011", 0)
