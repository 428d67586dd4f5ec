"""server/brain.py: one agent's learner, driven directly (no sockets, no worker thread)."""

import numpy as np
import pytest
import torch

from protocol.hyperparameters import Hyperparameters
from protocol.inbound import CallLearningEngine
from protocol.wire import ProtocolError
from server import qnet
from server.brain import Brain

CPU = torch.device("cpu")
HP = Hyperparameters(batch_size=2, buffer_size=10, epochs=1, max_actions=4)


def call(**fields) -> CallLearningEngine:
    base = {"action_selected": 1, "reward": 0.0, "observations": "1011"}
    return CallLearningEngine(**{**base, **fields})


def brain(hp: Hyperparameters = HP) -> Brain:
    return Brain("b", hp, 4, CPU, seed=0)


@pytest.mark.parametrize(
    ("done", "truncated", "stored_done"),
    [(False, False, False), (True, False, True), (False, True, False)],
)
def test_done_ends_bootstrap_but_truncated_does_not(done, truncated, stored_done) -> None:
    b = brain()
    b.observe(call(previous_observations="0000", done=done, truncated=truncated), HP)
    assert bool(b.learner.buffer._arrays.done[0]) is stored_done
    assert b.learner.buffer._arrays.obs[0].tolist() == [0, 0, 0, 0]
    assert b.learner.buffer._arrays.next_obs[0].tolist() == [1, 0, 1, 1]
    # Either end of an episode forgets the last observation; otherwise it is remembered.
    assert b.last_observations == (None if done or truncated else "1011")


def test_an_omitted_previous_observation_is_the_remembered_one() -> None:
    b = brain()
    b.observe(call(previous_observations="0000", observations="0110"), HP)
    b.observe(call(observations="1111", last_action=1, action_selected=3, reward=2.0), HP)
    a = b.learner.buffer._arrays
    assert a.obs[1].tolist() == [0, 1, 1, 0] and a.next_obs[1].tolist() == [1, 1, 1, 1]
    assert (a.last_action[1], a.action[1], a.reward[1]) == (1, 3, 2.0)
    assert b.step == 2


def test_predict_uses_the_snapshot_and_the_new_state() -> None:
    b = brain()
    p = b.predict("1011", 2)
    assert p.agent == "b" and len(p.q_values) == 4 and 1 <= p.action <= 4
    assert p.q_values[p.action - 1] == max(p.q_values)
    assert (p.model_version, p.step) == (0, 0)
    assert b.predict("1011", 3).q_values != p.q_values  # the last action is part of the state


def test_train_round_publishes_new_weights_and_counts() -> None:
    b = brain()
    assert b.train_round() is None  # nothing to do below a batch
    for _ in range(2):
        b.observe(call(previous_observations="1011", reward=1.0), HP)
    before = b.predict("1011", 1).q_values
    result = b.train_round()
    assert result is not None
    assert (result.model_version, result.train_step, result.epochs) == (1, 1, 1)
    assert result.buffer_fill == 2 and np.isfinite(result.loss)
    assert b.last_loss == result.loss and b.model_version == 1
    assert b.predict("1011", 1).q_values != before


def test_check_observation_refuses_another_width() -> None:
    b = brain()
    b.check_observation("1111")
    with pytest.raises(ProtocolError) as caught:
        b.check_observation("11111")
    assert caught.value.problems[0].field == "Observations"
    assert "encodes to 5 inputs" in caught.value.problems[0].problem


def test_architecture_change_rebuilds_and_tuning_does_not() -> None:
    b = brain()
    for _ in range(3):
        b.observe(call(previous_observations="1011"), HP)
    notes = b.observe(call(previous_observations="1011"), HP.model_copy(update={"gamma": 0.5}))
    assert notes == [("info", "brain 'b': Gamma 0.8 -> 0.5, applied from the next round")]
    assert len(b.learner.buffer) == 4
    notes = b.observe(call(previous_observations="1011"), b.hp.model_copy(update={"layers": 1}))
    assert len(notes) == 1 and notes[0].level == "warning"
    assert "rebuilt (Layers 2 -> 1)" in notes[0].message
    assert "4 transitions dropped" in notes[0].message
    assert len(b.learner.buffer) == 1 and len(b.learner.net) == 3


def test_a_round_running_across_a_reset_is_thrown_away(monkeypatch) -> None:
    b = brain()
    for _ in range(2):
        b.observe(call(previous_observations="1011"), HP)
    real_round = qnet.train_round
    fresh = []

    def reset_midway(*args, **kwargs):
        loss = real_round(*args, **kwargs)
        b.reset()  # what the event loop may do while the worker trains
        fresh.append(b.weights)
        return loss

    monkeypatch.setattr(qnet, "train_round", reset_midway)
    assert b.train_round() is None
    assert b.model_version == 0 and b.last_loss is None
    assert b.weights is fresh[0]  # the reset's fresh weights, not the round's


def test_reset_keeps_name_and_hyperparameters() -> None:
    b = brain(HP.model_copy(update={"gamma": 0.3}))
    b.observe(call(previous_observations="1011"), b.hp)
    b.reported_unknown.add("X")
    b.reset()
    assert (b.step, b.model_version, b.train_step, b.last_loss) == (0, 0, 0, None)
    assert len(b.learner.buffer) == 0 and b.last_observations is None
    assert b.hp.gamma == 0.3 and b.name == "b"
