"""server/brains/brain.py (the event loop's half) and server/learning/dqn/learner.py (the trainer's
half)."""

import brains
import numpy as np
import pytest
import torch
from brains import generations, learner_for

from protocol.hyperparameters import ActionEncoding, Hyperparameters, ObsEncoding
from protocol.inbound import CallLearningEngine
from protocol.wire import ProtocolError
from server.brains.brain import Brain
from server.common.encoding import observation_features
from server.common.messages import (
    Add,
    BrainFailed,
    Configure,
    Counters,
    Create,
    Created,
    RoundFailed,
    Totals,
    Train,
    Trained,
    Transition,
)
from server.learning.dqn import qnet
from server.learning.dqn.learner import Learner, WeightsDiverged

CPU = torch.device("cpu")
HP = Hyperparameters(batch_size=2, buffer_size=10, epochs=1, max_actions=4)


def call(**fields) -> CallLearningEngine:
    base = {"action_selected": 1, "reward": 0.0, "observations": "1011"}
    return CallLearningEngine(**{**base, **fields})


def brain(hp: Hyperparameters = HP, seed: int = 0) -> Brain:
    b = Brain("b", hp, 4, seed, generations())
    b.messages.clear()  # the first Create
    return b


def observe(b: Brain, previous: str | None = "1011", instance: str = "npc", **fields) -> None:
    """A validated call of NPC ``instance`` as the registry hands it over: both observations
    encoded."""
    c = call(**fields)
    old = None if previous is None else observation_features(previous, b.hp)
    b.observe(c, b.trajectory(instance)[0], old, observation_features(c.observations, b.hp))


def remembered(b: Brain, instance: str = "npc"):
    """The observation the brain remembers of NPC ``instance`` (None: its next call starts
    an episode)."""
    trajectory = b.instances.find(instance)
    return None if trajectory is None else trajectory.last_observations


def sent(b: Brain, kind: type) -> list:
    return [m for m in b.messages if isinstance(m, kind)]


def started(hp: Hyperparameters = HP, seed: int = 0, width: int = 4) -> tuple[Brain, Learner]:
    return brains.started(hp, seed, width)


def deliver(b: Brain, learner: Learner) -> None:
    """What the registry would send: the brain's transitions reach its learner."""
    for message in sent(b, Add):
        learner.add(message.transition)
    b.messages.clear()


def train(b: Brain, learner: Learner, weights: bool = True) -> Trained:
    outcome = learner.train_round()
    b.pending_rounds += 1
    return Trained("b", b.generation, *outcome, learner.weights() if weights else None)


@pytest.mark.parametrize(
    ("done", "truncated", "stored_done"),
    [(False, False, False), (True, False, True), (False, True, False)],
)
def test_done_ends_bootstrap_but_truncated_does_not(done, truncated, stored_done) -> None:
    b = brain()
    observe(b, "0000", done=done, truncated=truncated)
    [add] = sent(b, Add)
    t = add.transition.unpacked()
    assert (add.agent, add.generation) == ("b", b.generation)
    assert t.done is stored_done
    assert t.obs.tolist() == [0, 0, 0, 0] and t.next_obs.tolist() == [1, 0, 1, 1]
    # Either end of an episode forgets the last observation; otherwise it is remembered.
    assert remembered(b) == (None if done or truncated else "1011")


def test_a_call_that_starts_an_episode_stores_nothing_and_remembers() -> None:
    b = brain()
    observe(b, None, observations="0110")
    assert sent(b, Add) == [] and b.step == 0 and b.buffer_fill == 0
    assert remembered(b) == "0110"
    observe(b, "0110", observations="1111")
    assert len(sent(b, Add)) == 1 and b.step == 1


def test_predict_answers_zeros_until_the_first_weights_arrive() -> None:
    b = brain()
    p = b.predict("1011", 2)
    assert p.q_values == [0.0] * 4 and p.action == 1 and p.model_version == 0


def test_predict_uses_the_snapshot_and_the_new_state() -> None:
    b, _ = started()
    p = b.predict("1011", 2)
    assert p.agent == "b" and len(p.q_values) == 4 and 1 <= p.action <= 4
    assert p.q_values[p.action - 1] == max(p.q_values)
    assert (p.model_version, p.step) == (0, 0)
    assert b.predict("1011", 3).q_values != p.q_values  # the last action is part of the state


def test_without_the_action_encoding_the_last_action_is_not_an_input() -> None:
    hp = HP.model_copy(update={"action_encoding": ActionEncoding.NONE})
    b, learner = started(hp)
    assert learner.net(torch.zeros(1, 4)).shape == (1, 4)  # inputs: the observation alone
    assert b.predict("1011", 3).q_values == b.predict("1011", 1).q_values
    for _ in range(2):
        observe(b, reward=1.0)
    deliver(b, learner)
    b.trained(train(b, learner))
    assert b.model_version == 1 and b.predict("1011", 2).q_values == b.predict("1011", 4).q_values


def test_the_learner_builds_the_seeds_weights_and_the_brain_answers_from_them() -> None:
    b, learner = started(seed=5)
    state = torch.zeros(1, 4 + HP.max_actions + 1)
    state[0, 4] = 1.0  # observation "0000", last action 0 (one-hot slot 0)
    expected = learner.net(state).detach().numpy()[0]
    np.testing.assert_allclose(b.predict("0000", 0).q_values, expected, atol=1e-6)
    again = learner_for(Brain("b", HP, 4, 5, generations()).messages[0])
    assert all(
        torch.equal(p, q)
        for p, q in zip(learner.net.parameters(), again.net.parameters(), strict=True)
    )


def test_a_round_applies_new_weights_and_counts() -> None:
    b, learner = started()
    assert learner.train_round() is None  # nothing to do below a batch
    for _ in range(2):
        observe(b, reward=1.0)
    deliver(b, learner)
    before = b.predict("1011", 1).q_values
    result = b.trained(train(b, learner))
    assert (result.model_version, result.train_step, result.epochs) == (1, 1, 1)
    assert result.agent == "b" and result.round_ms > 0
    assert result.buffer_fill == 2 and np.isfinite(result.loss)
    assert (b.model_version, b.train_step, b.last_loss, b.pending_rounds) == (1, 1, result.loss, 0)
    assert b.predict("1011", 1).q_values != before


def brain_with_a_batch() -> tuple[Brain, Learner]:
    b, learner = started()
    for _ in range(2):
        observe(b, reward=1.0)
    deliver(b, learner)
    return b, learner


def test_a_round_without_weights_counts_and_keeps_the_answers_weights() -> None:
    b, learner = brain_with_a_batch()
    before = b.predict("1011", 1).q_values
    b.pending_rounds = 1
    b.trained(train(b, learner, weights=False))
    assert (b.model_version, b.train_step, b.pending_rounds) == (1, 1, 1)
    assert b.predict("1011", 1).q_values == before  # the next round brings the weights
    b.trained(train(b, learner))
    assert b.model_version == 2 and b.predict("1011", 1).q_values != before


def test_a_failed_round_applies_the_weights_it_brings_and_warns() -> None:
    b, learner = brain_with_a_batch()
    before = b.predict("1011", 1).q_values
    b.pending_rounds = 1
    b.trained(train(b, learner, weights=False))
    note = b.round_failed(RoundFailed("b", b.generation, "loss nan", learner.weights()))
    assert note.level == "warning" and "loss nan" in note.message
    assert b.pending_rounds == 0 and b.predict("1011", 1).q_values != before
    assert b.round_failed(RoundFailed("b", b.generation + 1, "x", learner.weights())) is None


def test_a_failed_learner_stops_training_until_a_reset() -> None:
    b, learner = brain_with_a_batch()
    note = b.brain_failed(BrainFailed("b", b.generation, "MemoryError: no room"))
    assert note.level == "warning" and "MemoryError" in note.message
    assert b.problem and not b.ready_to_train()
    answer = b.predict("1011", 1)  # it answers from its last weights
    assert answer.q_values != [0.0] * 4
    observe(b)
    assert sent(b, Add) == [] and b.step == 3  # counted, not stored
    b.reset()
    assert b.problem is not None and sent(b, Create)[-1].generation == b.generation
    assert b.failed is None


def test_check_observation_refuses_another_width() -> None:
    b = brain()
    b.check_observation("1111")
    with pytest.raises(ProtocolError) as caught:
        b.check_observation("11111")
    assert caught.value.problems[0].field == "Observations"
    assert "encodes to 5 inputs" in caught.value.problems[0].problem


def test_architecture_change_rebuilds_and_tuning_does_not() -> None:
    b, _ = started()
    first = b.generation
    for _ in range(3):
        observe(b)
    notes = b.apply(HP.model_copy(update={"gamma": 0.5}), 4)
    assert notes == [("info", "brain 'b': Gamma 0.8 -> 0.5, applied from the next round")]
    assert b.buffer_fill == 3 and b.generation == first
    assert [m.hyperparameters["Gamma"] for m in sent(b, Configure)] == [0.5]
    notes = b.apply(b.hp.model_copy(update={"layers": 1}), 4)
    assert len(notes) == 1 and notes[0].level == "warning"
    assert "rebuilt (Layers 2 -> 1)" in notes[0].message
    assert "3 transitions dropped" in notes[0].message
    assert b.buffer_fill == 0 and b.generation > first and b.snapshot is None
    assert len(learner_for(sent(b, Create)[-1]).net) == 3  # the trainer builds the new shape


def test_obs_reducer_is_a_rebuild_so_no_buffer_mixes_two_scales() -> None:
    hp = HP.model_copy(update={"obs_encoding": ObsEncoding.REDUCED})
    b, _ = started(hp, width=1)
    observe(b)
    rebuilds, _ = b.plan(hp.model_copy(update={"obs_reducer": 10.0}), 1)
    assert rebuilds
    [note] = b.apply(hp.model_copy(update={"obs_reducer": 10.0}), 1)
    assert "rebuilt (ObsReducer 10000.0 -> 10.0)" in note.message


def answered_and_taken(b: Brain, observations: str, last_action: int) -> int:
    """The brain's answer for a state, as a CallLearningEngine gets it: the action a game
    that follows the engine takes next."""
    features = observation_features(observations, b.hp)
    return b.answer(features, last_action, b.trajectory("npc")[0], "npc").action


def test_an_n_steps_change_stores_the_partial_sums_first() -> None:
    hp = HP.model_copy(update={"n_steps": 3, "gamma": 0.5})
    b, _ = started(hp)
    observe(b, "0000", observations="0001", reward=1.0)
    followed = answered_and_taken(b, "0001", 1)
    observe(b, "0001", observations="0011", reward=2.0, last_action=1, action_selected=followed)
    assert sent(b, Add) == []  # a chain of two, waiting for a third
    [note] = b.apply(hp.model_copy(update={"n_steps": 1}), 4)
    assert "NSteps 3 -> 1" in note.message
    stored = [m.transition for m in sent(b, Add)]
    assert [(t.reward, t.steps) for t in stored] == [(1.0 + 0.5 * 2.0, 2), (2.0, 1)]
    assert b.buffer_fill == 2


def test_n_step_chains_run_while_the_game_follows_the_answers() -> None:
    b, _ = started(HP.model_copy(update={"n_steps": 2, "gamma": 0.5}))
    observe(b, "0000", observations="0001", reward=1.0)
    followed = answered_and_taken(b, "0001", 1)
    observe(b, "0001", observations="0011", reward=2.0, last_action=1, action_selected=followed)
    [two_step] = [m.transition for m in sent(b, Add)]
    assert (two_step.reward, two_step.steps, two_step.next_last_action) == (2.0, 2, followed)


def test_a_game_that_departs_from_the_answer_cuts_the_chain_there() -> None:
    b, _ = started(HP.model_copy(update={"n_steps": 3, "gamma": 0.5}))
    observe(b, "0000", observations="0001", reward=1.0)
    departed = answered_and_taken(b, "0001", 1) % HP.max_actions + 1  # any other action
    observe(b, "0001", observations="0011", reward=2.0, last_action=1, action_selected=departed)
    # The first transition bootstraps from where the game departed, one step on: the reward
    # after the departure is not the policy's.
    [cut] = [m.transition for m in sent(b, Add)]
    assert (cut.reward, cut.steps, cut.next_last_action) == (1.0, 1, 1)
    assert cut.unpacked().next_obs.tolist() == observation_features("0001", b.hp).tolist()
    b.messages.clear()
    followed = answered_and_taken(b, "0011", departed)
    observe(
        b, "0011", observations="0111", reward=4.0, last_action=departed, action_selected=followed
    )
    assert sent(b, Add) == []  # the departing transition heads a chain of its own


def test_without_n_step_cut_the_chain_sums_what_the_game_did() -> None:
    b, _ = started(HP.model_copy(update={"n_steps": 2, "gamma": 0.5, "n_step_cut": False}))
    observe(b, "0000", observations="0001", reward=1.0)
    departed = answered_and_taken(b, "0001", 1) % HP.max_actions + 1
    observe(b, "0001", observations="0011", reward=2.0, last_action=1, action_selected=departed)
    [two_step] = [m.transition for m in sent(b, Add)]
    assert (two_step.reward, two_step.steps) == (2.0, 2)


def test_answers_for_an_older_generation_are_ignored() -> None:
    b, learner = brain_with_a_batch()
    old = b.generation
    stale = Trained("b", old, *learner.train_round(), learner.weights())
    b.pending_rounds = 1
    b.reset()  # what the game may do while the trainer runs a round
    assert b.trained(stale) is None
    assert b.model_version == 0 and b.last_loss is None and b.pending_rounds == 0
    assert b.snapshot is None  # the reset's fresh weights are on their way, not the stale ones


def test_reset_keeps_name_and_hyperparameters() -> None:
    b = brain(HP.model_copy(update={"gamma": 0.3}))
    observe(b)
    b.reported_unknown.add("X")
    b.reset()
    assert (b.step, b.model_version, b.train_step, b.last_loss) == (0, 0, 0, None)
    assert b.buffer_fill == 0 and remembered(b) is None
    assert b.hp.gamma == 0.3 and b.name == "b"
    assert sent(b, Create)[-1].generation == b.generation


@pytest.mark.parametrize(
    "update", [{}, {"dueling": True}, {"noisy_nets": True}, {"dueling": True, "noisy_nets": True}]
)
def test_a_restore_starts_a_learner_that_answers_as_the_brain_did(update) -> None:
    b, learner = brain_with_a_batch() if not update else started(HP.model_copy(update=update))
    if update:
        for _ in range(2):
            observe(b, reward=1.0)
        deliver(b, learner)
    b.trained(train(b, learner))
    before = b.predict("1011", 2).q_values
    note = b.restore("it was killed by SIGKILL")
    assert note.level == "warning" and "SIGKILL" in note.message and "2 transitions" in note.message
    assert b.problem is not None and b.buffer_fill == 2  # its journal: sent again
    [create] = sent(b, Create)
    again = [add for add in sent(b, Add) if add.generation == create.generation]
    assert len(again) == 2 and "2 transitions stored since were sent to it again" in note.message
    restored = learner_for(create)
    assert len(restored.buffer) == 0
    assert b.created(Created("b", create.generation, restored.weights())).level == "info"
    assert b.problem is None
    np.testing.assert_allclose(b.predict("1011", 2).q_values, before, atol=1e-5)


def test_learner_configure_resizes_and_retunes() -> None:
    _, learner = started()
    for i in range(6):
        f = np.full(4, i, np.float32)
        learner.add(Transition(f, 0, 1, 0.0, f, False))
    learner.configure(HP.model_copy(update={"buffer_size": 3, "learning_rate": 0.01}))
    assert len(learner.buffer) == 3 and learner.hp.learning_rate == 0.01
    outcome = learner.train_round()
    assert outcome.buffer_fill == 3
    assert learner.optimizer.param_groups[0]["lr"] == 0.01


def test_weights_that_become_non_finite_go_back_to_the_last_finite_ones() -> None:
    _, learner = started()
    f = np.ones(4, np.float32)
    for _ in range(2):
        learner.add(Transition(f, 0, 1, 1.0, f, False))
    good = learner.weights()
    with torch.no_grad():
        next(learner.net.parameters())[0, 0] = float("nan")  # what a wild step would leave
    with pytest.raises(WeightsDiverged):
        learner.train_round()
    assert qnet.is_finite(learner.net)
    np.testing.assert_array_equal(learner.weights().weights.matrices[0], good.weights.matrices[0])


@pytest.mark.parametrize(("learning_starts", "first_ready"), [(0, 2), (1, 2), (5, 5)])
def test_learning_starts_holds_training_back(learning_starts, first_ready) -> None:
    hp = HP.model_copy(update={"learning_starts": learning_starts})
    b = brain(hp)
    ready = []
    for _ in range(6):
        observe(b)
        ready.append(b.ready_to_train())
    # A batch (BatchSize 2) must be stored too, whatever LearningStarts says.
    assert ready.index(True) + 1 == first_ready
    assert all(ready[first_ready - 1 :])
    # A new network counts again from its first transition.
    b.apply(hp.model_copy(update={"layers": 1}), 4)
    again = []
    for _ in range(6):
        observe(b)
        again.append(b.ready_to_train())
    assert again == ready


def test_schedule_stops_at_the_backlog_and_counts_the_skipped() -> None:
    b = brain()
    for _ in range(5):
        b.schedule(max_pending=3, most_batches=1)
    assert len(sent(b, Train)) == 3 and b.pending_rounds == 3 and b.rounds_skipped == 2


def test_rounds_owed_past_the_backlog_are_folded_into_the_next_round_s_sample() -> None:
    """A game that outruns the trainer: its rounds are not dropped but drawn into the next
    round asked for, up to most_batches batches, and only the rest is skipped."""
    b = brain()
    for _ in range(2 + 5):  # 2 go, then 5 are owed: 3 fold (4 batches at most), 2 are skipped
        b.schedule(max_pending=2, most_batches=4)
    assert [t.batches for t in sent(b, Train)] == [1, 1]
    assert (b.rounds_folded, b.rounds_skipped) == (0, 2)
    b.pending_rounds -= 1  # one round answered: the next due carries the owed ones
    b.schedule(max_pending=2, most_batches=4)
    assert [t.batches for t in sent(b, Train)][-1] == 4
    assert (b.rounds_folded, b.rounds_skipped, b.pending_rounds) == (3, 2, 2)
    b.pending_rounds -= 1
    b.schedule(max_pending=2, most_batches=4)  # nothing owed now: one batch again
    assert [t.batches for t in sent(b, Train)][-1] == 1
    for _ in range(3):  # owed under a cap of 4, then a tuning makes each batch dearer
        b.schedule(max_pending=2, most_batches=4)
    b.pending_rounds -= 1
    b.schedule(max_pending=2, most_batches=2)
    assert [t.batches for t in sent(b, Train)][-1] == 2  # within the cap as it is now


def test_owed_rounds_are_asked_for_once_none_is_pending() -> None:
    b = brain()
    for _ in range(2 + 3):  # 2 go, 3 are owed (a round carrying them takes 4 batches at most)
        b.schedule(max_pending=2, most_batches=4)
    b.pay_owed(most_batches=4)
    assert len(sent(b, Train)) == 2  # rounds are pending: a new round will carry the owed
    b.pending_rounds = 0  # both answered, and no transition came since
    b.pay_owed(most_batches=2)  # a tuning made batches dearer meanwhile: 2, then the rest
    assert [t.batches for t in sent(b, Train)] == [1, 1, 2]
    assert (b.pending_rounds, b.rounds_folded) == (1, 1)
    b.pay_owed(most_batches=2)  # the rest waits for that round's answer
    assert len(sent(b, Train)) == 3
    b.pending_rounds = 0
    b.pay_owed(most_batches=2)
    b.pending_rounds = 0
    b.pay_owed(most_batches=2)  # nothing owed now
    assert [t.batches for t in sent(b, Train)] == [1, 1, 2, 1]
    assert (b.pending_rounds, b.rounds_folded, b.rounds_skipped) == (0, 1, 0)


def test_a_folded_round_draws_the_owed_rounds_batches_into_its_sample() -> None:
    b, learner = started()
    for _ in range(HP.batch_size + 1):
        observe(b)
    deliver(b, learner)
    for batches in (1, 4):
        assert len(learner.start_round(batches).batch.state) == batches * HP.batch_size
        # One step on k batches, at sqrt(k) times the rate (the square-root rule for Adam).
        rate = learner.optimizer.param_groups[0]["lr"]
        assert rate == pytest.approx(HP.learning_rate * batches**0.5)


def test_weights_lag_counts_the_rounds_whose_weights_have_not_come_yet() -> None:
    b, learner = started()
    for _ in range(HP.batch_size + 3):
        observe(b)
    deliver(b, learner)
    rounds = [train(b, learner) for _ in range(3)]
    b.trained(rounds[0]._replace(snapshot=None))
    b.trained(rounds[1]._replace(snapshot=None))
    assert b.weights_lag == 2 and b.status(0, 0, 0, False).weights_lag == 2
    b.trained(rounds[2])  # the newest weights: answers are of the newest round
    assert b.weights_lag == 0


def test_a_round_another_gateway_asked_for_brings_weights_but_leaves_its_own_pending() -> None:
    """A learner that several engines share (server/service/sharing.py) answers every round to
    each."""
    b, learner = started()
    for _ in range(3):
        observe(b)
    deliver(b, learner)
    b.pending_rounds = 1  # this engine waits for one round
    theirs = train(b, learner)._replace(asked=False)
    b.pending_rounds -= 1  # train() counted it as this engine's
    loss = b.trained(theirs)
    assert loss is not None and loss.model_version == 1
    assert b.pending_rounds == 1 and b.snapshot is theirs.snapshot
    failed = RoundFailed("b", b.generation, "loss nan", learner.weights(), asked=False)
    assert b.round_failed(failed) is None  # the engine that asked tells its clients
    assert b.pending_rounds == 1


def test_a_shared_learners_counters_count_where_they_are_ahead() -> None:
    b, _ = started()
    for _ in range(3):
        observe(b)
    assert b.step == 3
    b.totals(Totals("b", b.generation, Counters(10, 4, 4, 8, 8)))
    assert (b.step, b.model_version, b.train_step, b.buffer_fill) == (10, 4, 4, 8)
    b.totals(Totals("b", b.generation, Counters(2, 1, 1, 1, 1)))  # older: changes nothing
    assert (b.step, b.model_version, b.buffer_fill, b.stored_since_build) == (10, 4, 8, 8)
    b.totals(Totals("b", b.generation + 1, Counters(99, 99, 99, 99, 99)))  # another learner's
    assert b.step == 10
    b.reset()
    [create] = sent(b, Create)
    assert create.counters == Counters()  # a reset's learner starts from zero, for all


def test_a_rebuild_counts_the_new_network_s_rounds_from_zero() -> None:
    """ModelVersion and TrainStep are those of the weights a brain answers from: a rebuilt
    brain has none yet (it answers zeros), so they start again at 0, as after a reset, and a
    game does not read a trained ModelVersion beside untrained answers; Step goes on."""
    b, learner = started()
    for _ in range(2):
        observe(b, reward=1.0)
    deliver(b, learner)
    b.trained(train(b, learner))
    assert (b.model_version, b.train_step) == (1, 1)
    [note] = b.apply(b.hp.model_copy(update={"layers": 1}), 4)
    assert "ModelVersion and TrainStep at 0" in note.message
    assert (b.model_version, b.train_step, b.last_loss, b.step) == (0, 0, None, 2)
    assert sent(b, Create)[-1].counters.model_version == 0  # its learner counts from there
    assert b.predict("1011", 1).q_values == [0.0] * HP.max_actions
