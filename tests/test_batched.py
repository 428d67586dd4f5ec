"""server/learning/dqn/batched.py: brains of one shape trained as one batched step, each as if
alone.

Every check trains the same learners twice from one start (``copy.deepcopy``): once through
``train_together``, once through each learner's own ``train_round``, and compares everything a
round leaves: weights, target weights, Adam's moments and step counts, the learning rate,
priorities, the rng, rounds and the outcomes.
"""

import copy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from protocol.hyperparameters import Hyperparameters
from server.common.messages import Transition
from server.learning.dqn import batched, qnet
from server.learning.dqn.learner import Learner, RoundOutcome, WeightsDiverged

WIDTH = 3
TOLERANCE = {"rtol": 1e-4, "atol": 1e-6}
SMALL = {"nodes": 16, "batch_size": 8, "buffer_size": 64, "epochs": 1, "max_actions": 3}


@pytest.fixture(autouse=True)
def one_thread():
    """One PyTorch thread, as a training process runs: with two on a busy 2-core machine each
    tiny fused Adam waits on its OpenMP barrier (~28 ms a step here instead of ~0.1)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def learner(seed: int, transitions: int = 48, reward_scale: float = 1.0, **keys) -> Learner:
    """A learner of ``SMALL`` (and ``keys``) with its own random transitions from ``seed``."""
    made = Learner(Hyperparameters(**{**SMALL, **keys}), WIDTH, torch.device("cpu"), seed)
    rng = np.random.default_rng(1000 + seed)
    actions = made.hp.max_actions
    for _ in range(transitions):
        made.add(
            Transition(
                rng.normal(size=WIDTH).astype(np.float32),
                int(rng.integers(0, actions + 1)),
                int(rng.integers(1, actions + 1)),
                float(rng.normal()) * reward_scale,
                rng.normal(size=WIDTH).astype(np.float32),
                bool(rng.random() < 0.2),
            )
        )
    return made


def assert_same(grouped: Learner, alone: Learner) -> None:
    """Everything a round leaves in a learner, equal within float tolerance."""
    nets = [(grouped.net, alone.net)]
    assert (grouped.target_net is None) == (alone.target_net is None)
    if alone.target_net is not None:
        nets.append((grouped.target_net, alone.target_net))
    for mine, theirs in nets:
        for (name, a), (_, b) in zip(
            mine.state_dict().items(), theirs.state_dict().items(), strict=True
        ):
            np.testing.assert_allclose(a.numpy(), b.numpy(), **TOLERANCE, err_msg=name)
    for a, b in zip(grouped.net.parameters(), alone.net.parameters(), strict=True):
        state_a, state_b = grouped.optimizer.state[a], alone.optimizer.state[b]
        assert state_a.keys() == state_b.keys()
        for key in state_b:
            assert state_a[key].dtype == state_b[key].dtype, key
            np.testing.assert_allclose(state_a[key], state_b[key], **TOLERANCE, err_msg=key)
    assert grouped.optimizer.param_groups[0]["lr"] == alone.optimizer.param_groups[0]["lr"]
    np.testing.assert_allclose(grouped.buffer._priority, alone.buffer._priority, **TOLERANCE)
    assert grouped.buffer._max_priority == pytest.approx(alone.buffer._max_priority, rel=1e-4)
    assert grouped.rounds == alone.rounds
    assert grouped.rng.bit_generator.state == alone.rng.bit_generator.state


def assert_same_outcome(grouped, alone) -> None:
    if isinstance(alone, Exception):
        assert type(grouped) is type(alone), grouped
        return
    assert isinstance(grouped, RoundOutcome), grouped
    assert grouped.loss == pytest.approx(alone.loss, rel=1e-4, abs=1e-6)
    assert (grouped.epochs, grouped.buffer_fill) == (alone.epochs, alone.buffer_fill)


def solo_round(made: Learner):
    try:
        return made.train_round()
    except (qnet.TrainingDiverged, WeightsDiverged) as failure:
        return failure


def train_both(learners: list[Learner], rounds: int) -> list[Learner]:
    """Train ``learners`` ``rounds`` rounds together and deep copies of them alone, checking
    every round's outcomes; the copies, trained alone, are returned."""
    alone = copy.deepcopy(learners)
    for _ in range(rounds):
        outcomes = batched.train_together(learners)
        for grouped, solo in zip(outcomes, [solo_round(m) for m in alone], strict=True):
            assert_same_outcome(grouped, solo)
    return alone


MIXES = {
    "defaults": {},  # Double DQN, Huber, GradClip 10, Polyak, prioritized replay
    "plain DQN, no target network": {"tau": 0.0, "target_update": 0, "double_dqn": False},
    "no target network, Double DQN asked": {"tau": 0.0, "target_update": 0},
    "TargetUpdate hard copies": {"target_update": 2},
    "target network without Double DQN": {"double_dqn": False, "tau": 0.1},
    "MSE": {"loss_function": "mse"},
    "a gradient clip that binds": {"grad_clip": 0.05},
    "no gradient clip": {"grad_clip": 0.0},
    "uniform replay": {"prioritized_replay": False},
    "prioritized, annealed beta": {"priority_alpha": 0.9, "priority_beta_rounds": 3},
    "learning-rate decay": {"learning_rate_decay": 0.7, "learning_rate": 0.01},
    "Epochs 3": {"epochs": 3},
    "dueling": {"dueling": True},
    "relu": {"activation": "relu"},
    "tanh, no hidden layers": {"activation": "tanh", "layers": 0},
}


@pytest.mark.parametrize("keys", MIXES.values(), ids=MIXES.keys())
def test_a_group_trains_each_brain_as_it_would_train_alone(keys) -> None:
    learners = [learner(seed, **keys) for seed in range(3)]
    alone = train_both(learners, rounds=5)
    for grouped, solo in zip(learners, alone, strict=True):
        assert_same(grouped, solo)


def test_brains_of_one_shape_with_their_own_tuning_train_as_one_group() -> None:
    """What may differ inside a group: learning rate and decay, Gamma, GradClip, Tau against
    hard copies, prioritized or uniform replay, n-step transitions' steps."""
    tunings = [
        {"learning_rate": 0.01, "gamma": 0.99, "grad_clip": 0.05},
        {"learning_rate_decay": 0.8, "tau": 0.5, "prioritized_replay": False},
        {"target_update": 3, "gamma": 0.5, "grad_clip": 0.0},
        {"priority_alpha": 0.3, "tau": 0.01},
    ]
    learners = [learner(seed, **keys) for seed, keys in enumerate(tunings)]
    assert len({batched.group_key(m) for m in learners}) == 1
    alone = train_both(learners, rounds=6)
    for grouped, solo in zip(learners, alone, strict=True):
        assert_same(grouped, solo)


def test_after_a_group_each_brain_goes_on_alone_and_through_a_checkpoint() -> None:
    learners = [learner(seed) for seed in range(2)]
    alone = train_both(learners, rounds=2)
    for grouped, solo in zip(learners, alone, strict=True):
        assert_same_outcome(grouped.train_round(), solo.train_round())
        assert_same(grouped, solo)
        _, arrays, buffer, facts = grouped.checkpoint(with_buffer=True)
        restored = Learner.from_checkpoint(
            grouped.hp, WIDTH, torch.device("cpu"), 0, arrays, buffer, facts
        )
        assert_same_outcome(restored.train_round(), solo.train_round())
        assert_same(restored, solo)
    alone_again = train_both(learners, rounds=2)  # and back into a group
    for grouped, solo in zip(learners, alone_again, strict=True):
        assert_same(grouped, solo)


def test_a_group_of_folded_rounds_trains_as_start_round_of_that_many_batches() -> None:
    learners = [learner(seed, epochs=2) for seed in range(3)]
    alone = copy.deepcopy(learners)
    for _ in range(3):
        outcomes = batched.train_together(learners, batches=3)
        for grouped, solo in zip(outcomes, alone, strict=True):
            round_ = solo.start_round(batches=3)
            while not round_.finished:
                solo.step_round(round_)
            assert_same_outcome(grouped, solo.finish_round(round_))
    for grouped, solo in zip(learners, alone, strict=True):
        assert_same(grouped, solo)


def test_a_brain_with_too_few_transitions_sits_the_round_out_untouched() -> None:
    learners = [learner(0), learner(1, transitions=SMALL["batch_size"] - 1), learner(2)]
    before = copy.deepcopy(learners[1])
    outcomes = batched.train_together(learners)
    assert outcomes[1] is None
    assert_same(learners[1], before)
    assert all(isinstance(outcomes[i], RoundOutcome) for i in (0, 2))
    assert outcomes[0].seconds == outcomes[2].seconds > 0  # the group's time, split evenly


def poison_moments(made: Learner) -> None:
    """Adam's first moment infinite: the next step makes the weights infinite while its loss
    was finite, so the round ends in WeightsDiverged (at finish_round, or with more epochs at
    the next epoch's loss)."""
    with torch.no_grad():
        made.optimizer.state[next(made.net.parameters())]["exp_avg"].fill_(float("inf"))


DIVERGENCES = {
    "a loss that is not finite": ({}, lambda made: None, 1e38, qnet.TrainingDiverged),
    "weights that become infinite": ({}, poison_moments, 1.0, WeightsDiverged),
    "weights infinite in the middle of a round": (
        {"epochs": 3},
        poison_moments,
        1.0,
        WeightsDiverged,
    ),
}


@pytest.mark.parametrize(
    "keys, poison, reward_scale, failure", DIVERGENCES.values(), ids=DIVERGENCES.keys()
)
def test_a_brain_that_diverges_in_a_group_fails_alone(keys, poison, reward_scale, failure) -> None:
    """It gets the exception its solo round raises and is put back as that round puts it
    back; the others' rounds go on as if it had never been there."""
    learners = [learner(seed, **keys) for seed in range(4)]
    learners[2] = learner(2, reward_scale=reward_scale, **keys)
    alone = train_both(learners, rounds=1)
    for made in (learners[2], alone[2]):
        poison(made)
    solo = [solo_round(m) for m in alone]
    outcomes = batched.train_together(learners)
    assert isinstance(solo[2], failure) and isinstance(outcomes[2], failure), outcomes[2]
    for i, (grouped, alone_one) in enumerate(zip(learners, alone, strict=True)):
        assert_same_outcome(outcomes[i], solo[i])
        assert_same(grouped, alone_one)
    assert qnet.is_finite(learners[2].net)


def test_a_group_where_every_brain_diverges_fails_them_all() -> None:
    learners = [learner(seed, reward_scale=1e38) for seed in range(2)]
    alone = copy.deepcopy(learners)
    outcomes = batched.train_together(learners)
    assert all(isinstance(o, qnet.TrainingDiverged) for o in outcomes)
    for grouped, solo in zip(learners, alone, strict=True):
        assert isinstance(solo_round(solo), qnet.TrainingDiverged)
        assert_same(grouped, solo)


BASE = {**SMALL}
APART = {
    "Nodes": {"nodes": 8},
    "Layers": {"layers": 1},
    "MaxActions": {"max_actions": 4},
    "Activation": {"activation": "relu"},
    "Dueling": {"dueling": True},
    "Epochs": {"epochs": 2},
    "BatchSize": {"batch_size": 4},
    "LossFunction": {"loss_function": "mse"},
    "DoubleDqn": {"double_dqn": False},
    "no target network": {"tau": 0.0},
    "ActionEncoding": {"action_encoding": "scalar"},
}


@pytest.mark.parametrize("keys", APART.values(), ids=APART.keys())
def test_group_key_keeps_apart_what_cannot_share_a_step(keys) -> None:
    base, other = learner(0), learner(1, **keys)
    assert batched.group_key(base) is not None and batched.group_key(other) is not None
    assert batched.group_key(base) != batched.group_key(other)
    with pytest.raises(ValueError, match="one group_key"):
        batched.train_together([base, other])


def test_group_key_joins_what_may_differ_and_refuses_what_it_cannot_batch() -> None:
    tuned = learner(1, learning_rate=0.1, gamma=0.3, grad_clip=0.0, tau=0.2, n_steps=3)
    assert batched.group_key(learner(0)) == batched.group_key(tuned)
    assert batched.group_key(learner(0, target_update=5)) == batched.group_key(learner(0))
    # Without a target network Double DQN is plain DQN: one group.
    plain = {"tau": 0.0, "target_update": 0}
    assert batched.group_key(learner(0, **plain, double_dqn=False)) == batched.group_key(
        learner(1, **plain)
    )
    assert batched.group_key(learner(0, noisy_nets=True)) is None
    image = Learner(Hyperparameters(**SMALL), 0, torch.device("cpu"), 0, frame_shape=(1, 4, 4))
    assert batched.group_key(image) is None
    assert batched.group_key(Learner(Hyperparameters(**SMALL), WIDTH + 1, "cpu", 0)) != (
        batched.group_key(learner(0))
    )


def test_group_key_follows_new_tuning_once_it_was_asked_for() -> None:
    base, other = learner(0), learner(1)
    assert batched.group_key(base) == batched.group_key(other)
    other.configure(Hyperparameters(**{**SMALL, "epochs": 2}))  # a game's Configure
    assert batched.group_key(base) != batched.group_key(other)
    with pytest.raises(ValueError, match="one group_key"):
        batched.train_together([base, other])
    other.configure(Hyperparameters(**SMALL))
    assert batched.group_key(base) == batched.group_key(other)


def test_the_batched_parameters_are_the_networks_own_in_their_order() -> None:
    for keys in ({}, {"dueling": True}, {"layers": 0}):
        made = learner(0, **keys)
        for net in (made.net, made.target_net):
            assert all(
                a is b for a, b in zip(batched._parameters(net), net.parameters(), strict=True)
            )


def test_the_batched_step_benchmark_prints_its_table() -> None:
    """benchmarks/batched_step.py on a tiny budget: its three ways, each with a rate."""
    out = subprocess.run(
        [sys.executable, "benchmarks/batched_step.py", "--brains", "2", "--slices", "1"]
        + ["--rounds", "1", "--fill", "70"],
        cwd=Path(__file__).resolve().parents[1],
        capture_output=True,
        text=True,
        timeout=240,
        check=True,
    ).stdout
    for way in ("separate train_round", "bare PyTorch loop", "train_together"):
        assert f"| {way} |" in out, out
