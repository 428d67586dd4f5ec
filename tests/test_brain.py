"""server/brain.py (the event loop's half) and server/learner.py (the trainer's half)."""

import numpy as np
import pytest
import torch

from protocol.hyperparameters import Hyperparameters
from protocol.inbound import CallLearningEngine
from protocol.wire import ProtocolError
from server.brain import Brain
from server.learner import Learner, Transition

CPU = torch.device("cpu")
HP = Hyperparameters(batch_size=2, buffer_size=10, epochs=1, max_actions=4)


def call(**fields) -> CallLearningEngine:
    base = {"action_selected": 1, "reward": 0.0, "observations": "1011"}
    return CallLearningEngine(**{**base, **fields})


def brain(hp: Hyperparameters = HP) -> Brain:
    b = Brain("b", hp, 4, seed=0)
    b.messages.clear()  # the "create" of the first generation
    return b


def sent(b: Brain, kind: str) -> list[tuple]:
    """The messages of ``kind`` for the trainer; transitions unpacked, as the learner sees them."""
    return [(*m[:3], m[3].unpacked()) if kind == "add" else m for m in b.messages if m[0] == kind]


def learner_of(b: Brain, hp: Hyperparameters = HP) -> Learner:
    """The learner the trainer builds from the brain's latest "create"."""
    _, _, generation, wire_hp, width, seed = sent(b, "create")[-1]
    return Learner(Hyperparameters.model_validate(wire_hp), width, CPU, seed)


@pytest.mark.parametrize(
    ("done", "truncated", "stored_done"),
    [(False, False, False), (True, False, True), (False, True, False)],
)
def test_done_ends_bootstrap_but_truncated_does_not(done, truncated, stored_done) -> None:
    b = brain()
    b.observe(call(previous_observations="0000", done=done, truncated=truncated), HP)
    [(_, agent, generation, t)] = sent(b, "add")
    assert (agent, generation) == ("b", 1)
    assert t.done is stored_done
    assert t.obs.tolist() == [0, 0, 0, 0] and t.next_obs.tolist() == [1, 0, 1, 1]
    # Either end of an episode forgets the last observation; otherwise it is remembered.
    assert b.last_observations == (None if done or truncated else "1011")


def test_an_omitted_previous_observation_is_the_remembered_one() -> None:
    b = brain()
    b.observe(call(previous_observations="0000", observations="0110"), HP)
    b.observe(call(observations="1111", last_action=1, action_selected=3, reward=2.0), HP)
    t = sent(b, "add")[1][3]
    assert t.obs.tolist() == [0, 1, 1, 0] and t.next_obs.tolist() == [1, 1, 1, 1]
    assert (t.last_action, t.action, t.reward) == (1, 3, 2.0)
    assert b.step == 2 and b.buffer_fill == 2


def test_predict_uses_the_snapshot_and_the_new_state() -> None:
    b = brain()
    p = b.predict("1011", 2)
    assert p.agent == "b" and len(p.q_values) == 4 and 1 <= p.action <= 4
    assert p.q_values[p.action - 1] == max(p.q_values)
    assert (p.model_version, p.step) == (0, 0)
    assert b.predict("1011", 3).q_values != p.q_values  # the last action is part of the state


def test_without_the_action_encoding_the_last_action_is_not_an_input() -> None:
    hp = Hyperparameters.model_validate({**HP.wire, "ActionEncoding": "none"})
    b = brain(hp)
    learner = learner_of(Brain("b", hp, 4, seed=0))
    assert learner.net(torch.zeros(1, 4)).shape == (1, 4)  # inputs: the observation alone
    assert b.predict("1011", 3).q_values == b.predict("1011", 1).q_values
    for _ in range(2):
        b.observe(call(previous_observations="1011", reward=1.0), hp)
    for _, _, _, transition in sent(b, "add"):
        learner.add(transition)
    b.pending_rounds = 1
    b.round_done(b.generation, learner.train_round())
    assert b.model_version == 1 and b.predict("1011", 2).q_values == b.predict("1011", 4).q_values


def test_the_trainer_starts_from_the_brains_initial_weights() -> None:
    b = Brain("b", HP, 4, seed=5)
    learner = learner_of(b)
    state = torch.zeros(1, 4 + HP.max_actions + 1)
    state[0, 4] = 1.0  # observation "0000", last action 0 (one-hot slot 0)
    expected = learner.net(state).detach().numpy()[0]
    np.testing.assert_allclose(b.predict("0000", 0).q_values, expected, atol=1e-6)


def test_a_round_applies_new_weights_and_counts() -> None:
    b = brain()
    learner = learner_of(Brain("b", HP, 4, seed=0))
    assert learner.train_round() is None  # nothing to do below a batch
    for _ in range(2):
        b.observe(call(previous_observations="1011", reward=1.0), HP)
    for _, _, _, transition in sent(b, "add"):
        learner.add(transition)
    before = b.predict("1011", 1).q_values
    b.pending_rounds = 1
    result = b.round_done(b.generation, learner.train_round())
    assert (result.model_version, result.train_step, result.epochs) == (1, 1, 1)
    assert result.agent == "b" and result.round_ms > 0
    assert result.buffer_fill == 2 and np.isfinite(result.loss)
    assert (b.model_version, b.train_step, b.last_loss, b.pending_rounds) == (1, 1, result.loss, 0)
    assert b.predict("1011", 1).q_values != before


def brain_with_a_batch() -> tuple[Brain, Learner]:
    """A brain that has stored one batch, and the learner holding it."""
    b = brain()
    learner = learner_of(Brain("b", HP, 4, seed=0))
    for _ in range(2):
        b.observe(call(previous_observations="1011", reward=1.0), HP)
    for _, _, _, transition in sent(b, "add"):
        learner.add(transition)
    return b, learner


def test_a_round_without_weights_counts_and_keeps_the_answers_weights() -> None:
    b, learner = brain_with_a_batch()
    before = b.predict("1011", 1).q_values
    b.pending_rounds = 2
    b.round_done(b.generation, learner.train_round(weights=False))
    assert (b.model_version, b.train_step, b.pending_rounds) == (1, 1, 1)
    assert b.predict("1011", 1).q_values == before  # the next round brings the weights
    b.round_done(b.generation, learner.train_round())
    assert b.model_version == 2 and b.predict("1011", 1).q_values != before


def test_a_failed_round_applies_the_weights_it_was_owed() -> None:
    b, learner = brain_with_a_batch()
    before = b.predict("1011", 1).q_values
    b.pending_rounds = 2
    b.round_done(b.generation, learner.train_round(weights=False))
    assert b.round_failed(b.generation, learner.weights())
    assert b.pending_rounds == 0 and b.predict("1011", 1).q_values != before
    assert not b.round_failed(b.generation + 1, learner.weights())  # another generation's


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
    assert b.buffer_fill == 4 and b.generation == 1
    assert [m[3]["Gamma"] for m in sent(b, "configure")] == [0.5]
    notes = b.observe(call(previous_observations="1011"), b.hp.model_copy(update={"layers": 1}))
    assert len(notes) == 1 and notes[0].level == "warning"
    assert "rebuilt (Layers 2 -> 1)" in notes[0].message
    assert "4 transitions dropped" in notes[0].message
    assert b.buffer_fill == 1 and b.generation == 2
    assert len(learner_of(b).net) == 3  # the trainer is told to build the new shape


def test_answers_for_an_older_generation_are_ignored() -> None:
    b = brain()
    b.observe(call(previous_observations="1011"), HP)
    b.pending_rounds = 1
    old = b.generation
    b.reset()  # what the game may do while the trainer runs a round
    fresh = b.weights
    learner = learner_of(b)
    learner.add(Transition(np.ones(4, np.float32), 0, 1, 1.0, np.ones(4, np.float32), False))
    learner.add(Transition(np.ones(4, np.float32), 0, 1, 1.0, np.ones(4, np.float32), False))
    assert b.round_done(old, learner.train_round()) is None
    assert b.round_failed(old) is False
    assert b.model_version == 0 and b.last_loss is None and b.pending_rounds == 0
    assert b.weights is fresh  # the reset's fresh weights, not the stale round's


def test_reset_keeps_name_and_hyperparameters() -> None:
    b = brain(HP.model_copy(update={"gamma": 0.3}))
    b.observe(call(previous_observations="1011"), b.hp)
    b.reported_unknown.add("X")
    b.reset()
    assert (b.step, b.model_version, b.train_step, b.last_loss) == (0, 0, 0, None)
    assert b.buffer_fill == 0 and b.last_observations is None
    assert b.hp.gamma == 0.3 and b.name == "b"
    assert sent(b, "create")[-1][2] == b.generation == 2


def test_learner_configure_resizes_and_retunes() -> None:
    learner = learner_of(Brain("b", HP, 4, seed=0))
    for i in range(6):
        f = np.full(4, i, np.float32)
        learner.add(Transition(f, 0, 1, 0.0, f, False))
    learner.configure(HP.model_copy(update={"buffer_size": 3, "learning_rate": 0.01}))
    assert len(learner.buffer) == 3 and learner.hp.learning_rate == 0.01
    outcome = learner.train_round()
    assert outcome.buffer_fill == 3
    assert learner.optimizer.param_groups[0]["lr"] == 0.01


@pytest.mark.parametrize(("learning_starts", "first_ready"), [(0, 2), (1, 2), (5, 5)])
def test_learning_starts_holds_training_back(learning_starts, first_ready) -> None:
    hp = HP.model_copy(update={"learning_starts": learning_starts})
    b = brain(hp)
    ready = []
    for _ in range(6):
        b.observe(call(previous_observations="1011"), hp)
        ready.append(b.ready_to_train())
    # A batch (BatchSize 2) must be stored too, whatever LearningStarts says.
    assert ready.index(True) + 1 == first_ready
    assert all(ready[first_ready - 1 :])
    # A new network counts again from its first transition.
    rebuilt = hp.model_copy(update={"layers": 1})
    again = []
    for _ in range(6):
        b.observe(call(previous_observations="1011"), rebuilt)
        again.append(b.ready_to_train())
    assert again == ready
