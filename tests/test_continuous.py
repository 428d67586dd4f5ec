"""Continuous actions (protocol 1.2): their keys and refusals, the policy's Gaussian, the
brain's clipped answers and what a transition learns from, and a continuous task learnt
through a real engine as a game drives it."""

import asyncio
import math

import numpy as np
import pytest
import torch
from brains import generations
from harness import Recorder, fields_of, problem_of, unique_agent
from test_ppo import refused

from protocol.hyperparameters import (
    DEFAULT_HYPERPARAMETERS,
    Hyperparameters,
    resolve_hyperparameters,
)
from protocol.inbound import CallLearningEngine
from protocol.limits import Limits
from server.brains.brain import Brain
from server.common.continuous import from_bounds, to_bounds
from server.common.messages import Add
from server.learning.ppo.learner import PPOLearner

LIMITS = Limits(memory_budget=1 << 30)
STEER = {"Algorithm": "ppo", "MaxActions": 0, "ContinuousActions": 2}


def test_continuous_actions_are_refused_by_an_algorithm_that_cannot_learn_them() -> None:
    found = refused(DEFAULT_HYPERPARAMETERS, {"ContinuousActions": 2})
    assert "Algorithm dqn learns discrete actions only" in found["ContinuousActions"]
    assert "continuous actions: ppo" in found["ContinuousActions"]


def test_bounds_of_the_wrong_length_or_order_are_refused_by_name() -> None:
    found = refused(DEFAULT_HYPERPARAMETERS, {**STEER, "ActionLow": [0, 0, 0]})
    assert list(found) == ["ActionLow"] and "ContinuousActions 2" in found["ActionLow"]
    found = refused(DEFAULT_HYPERPARAMETERS, {**STEER, "ActionLow": [0, 1], "ActionHigh": 1})
    assert "action(s) 2" in found["ActionHigh"]
    assert "no action to take" in refused(DEFAULT_HYPERPARAMETERS, {"MaxActions": 0})["MaxActions"]
    assert "has none" in refused(DEFAULT_HYPERPARAMETERS, {"ActionHigh": 5})["ActionHigh"]
    assert "must be a number" in refused(DEFAULT_HYPERPARAMETERS, {"ActionLow": "low"})["ActionLow"]


def hp_of(**keys) -> Hyperparameters:
    return resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, keys, LIMITS)


def test_one_bound_serves_every_action_and_values_map_across_them() -> None:
    hp = hp_of(**STEER, ActionLow=[0, -10], ActionHigh=[1, 10])
    assert hp.bounds == ((0.0, -10.0), (1.0, 10.0))
    assert hp_of(**STEER, ActionLow=-3).bounds == ((-3.0, -3.0), (1.0, 1.0))
    assert to_bounds(np.array([-1.0, 1.0]), hp).tolist() == [0.0, 10.0]
    assert to_bounds(np.array([0.0, 0.5]), hp).tolist() == [0.5, 5.0]
    assert to_bounds(np.array([-7.0, 3.0]), hp).tolist() == [0.0, 10.0]  # clipped
    assert from_bounds((0.25, -5.0), hp).tolist() == [-0.5, -0.5]


def test_the_policy_gives_the_gaussian_log_probability_of_both_kinds_at_once() -> None:
    hp = hp_of(Algorithm="ppo", MaxActions=3, ContinuousActions=2, Nodes=8)
    learner = PPOLearner(hp, 4, torch.device("cpu"), seed=0)
    with torch.no_grad():
        learner.net.log_std.copy_(torch.tensor([-0.5, 0.3]))
    states = torch.randn(5, 4 + 4)  # 4 observations, one-hot of 3 actions + none
    actions = torch.tensor([0, 1, 2, 1, 0])
    values = torch.randn(5, 2)
    log_prob, entropy = learner.net.policy(states, actions, values)
    out = learner.net.actor(states)
    categorical = torch.distributions.Categorical(logits=out[:, :3])
    normal = torch.distributions.Normal(out[:, 3:], learner.net.log_std.exp())
    expected = categorical.log_prob(actions) + normal.log_prob(values).sum(1)
    assert torch.allclose(log_prob, expected, atol=1e-5)
    assert torch.allclose(entropy, categorical.entropy() + normal.entropy().sum(1), atol=1e-5)
    # The answering snapshot carries the deviations, and a checkpoint brings them back.
    weights = learner.weights().weights
    assert weights.log_std.tolist() == pytest.approx([-0.5, 0.3])
    _, arrays, buffer, facts = learner.checkpoint(with_buffer=False)
    again = PPOLearner.from_checkpoint(hp, 4, torch.device("cpu"), 1, arrays, buffer, facts)
    assert torch.equal(again.net.log_std, learner.net.log_std)


def call(values, **keys) -> CallLearningEngine:
    payload = {"Reward": 0.0, "Observations": [0.5], "ContinuousActionSelected": values, **keys}
    return CallLearningEngine.model_validate(payload, context={"limits": LIMITS})


def test_a_clipped_answer_played_back_is_learnt_as_the_sample_behind_it() -> None:
    hp = hp_of(Algorithm="ppo", MaxActions=0, ContinuousActions=1, ActionLow=0, ActionHigh=4)
    brain = Brain("b", hp, 1, 0, generations())
    trajectory, _ = brain.trajectory("npc")
    features = np.array([0.5], np.float32)
    brain.observe(call(None), trajectory, None, features)  # starts its episode
    clipped = 0
    for _ in range(40):
        answer = brain.answer(features, 0, trajectory, "npc")
        [value] = answer.continuous_action
        assert 0.0 <= value <= 4.0 and answer.action is None
        proposed = trajectory.proposed
        clipped += abs(proposed[0]) > 1  # beyond the bounds: the game got the bound
        brain.messages.clear()
        brain.observe(call([value]), trajectory, features, features)
        [add] = [m for m in brain.messages if isinstance(m, Add)]
        assert add.transition.continuous == pytest.approx(proposed)
        assert add.transition.action == 0  # no discrete action
        # The answering policy's probability of it (no weights yet: mean 0, deviation 1).
        gaussian = -0.5 * proposed[0] ** 2 - 0.5 * math.log(2 * math.pi)
        assert add.transition.log_prob == pytest.approx(gaussian)
    assert clipped  # a standard deviation of 1 goes past the bounds about a third of the time
    # The game played something else (a scripted override): learnt as what it played.
    brain.answer(features, 0, trajectory, "npc")
    brain.messages.clear()
    brain.observe(call([3.0]), trajectory, features, features)
    [add] = [m for m in brain.messages if isinstance(m, Add)]
    assert add.transition.continuous == pytest.approx((0.5,))
    assert add.transition.log_prob is None  # a departure: the learner's policy stands in


# -- through a real engine ------------------------------------------------------------------

REACH = {
    "Algorithm": "ppo",
    "MaxActions": 0,
    "ContinuousActions": 1,
    "ActionLow": -2,
    "ActionHigh": 2,
    "RolloutSteps": 512,
    "MiniBatchSize": 64,
    "Epochs": 10,
    "LearningRate": 0.0003,
    "Gamma": 0.9,
    "Lockstep": 1,
}
REACH_STEPS, TOLERANCE, SPEED = 30, 0.05, 0.05


async def reach(rec: Recorder, agent: str, episodes: int, rng, instance: str) -> None:
    """A 1-D game: the NPC at x in -1..1 sees [x, target] and sets its velocity (-2..2, x
    moves 0.05 of it a step); it earns -|target - x| each of 30 steps. It plays what the
    engine answers."""
    for _ in range(episodes):
        x, target = rng.uniform(-1, 1, 2)
        keys = {"Agent": agent, "Instance": instance, **REACH}
        answer = await rec.learn({**keys, "Reward": 0.0, "Observations": [x, target]})
        for step in range(REACH_STEPS):
            [velocity] = answer["ContinuousAction"]
            assert -2 <= velocity <= 2 and "Action" not in answer
            x = float(np.clip(x + SPEED * velocity, -1, 1))
            answer = await rec.learn(
                {
                    **keys,
                    "ContinuousActionSelected": [velocity],
                    "Reward": -abs(target - x),
                    "Observations": [x, target],
                    "Truncated": step == REACH_STEPS - 1,
                }
            )


async def reached(rec: Recorder, agent: str, episodes: int, rng) -> float:
    """The share of episodes the policy's means (Predict) end within TOLERANCE of the target."""
    hits = 0
    for _ in range(episodes):
        x, target = rng.uniform(-1, 1, 2)
        for _ in range(REACH_STEPS):
            answer = await rec.call("Predict", {"Agent": agent, "Observations": [x, target]})
            x = float(np.clip(x + SPEED * answer["ContinuousAction"][0], -1, 1))
        hits += abs(target - x) < TOLERANCE
    rec.pending("ReceivePrediction")  # Predict's: not a CallLearningEngine's
    return hits / episodes


async def test_a_continuous_task_learns_to_stop_at_its_target_through_the_engine(
    rec, engine_url, recorder_factory
) -> None:
    agent = unique_agent("reach")
    rng = np.random.default_rng(0)
    await rec.learn({"Agent": agent, **REACH, "Reward": 0.0, "Observations": [0.0, 0.0]})
    untrained = await reached(rec, agent, 40, np.random.default_rng(7))
    # Two NPCs on the brain, each on a connection of its own, 200 episodes each: 12,000
    # transitions.
    other = await recorder_factory(engine_url)
    await asyncio.gather(
        *(
            reach(game, agent, 200, np.random.default_rng(i), f"npc-{i}")
            for i, game in enumerate((rec, other))
        )
    )
    brain = await rec.brain(agent)
    # The two NPCs, and the first call's, which named none (the connection's own).
    assert brain["ModelVersion"] >= 20 and brain["Instances"] == 3, brain
    trained = await reached(rec, agent, 40, rng)
    assert untrained < 0.3 and trained >= 0.8, (untrained, trained)


async def test_continuous_refusals_name_the_field_and_store_nothing(rec) -> None:
    agent = unique_agent("steer")
    keys = {"Agent": agent, **STEER, "ActionLow": [-1, 0], "ActionHigh": [1, 1]}
    first = await rec.learn({**keys, "Reward": 0.0, "Observations": [0.0, 1.0]})
    assert "Action" not in first and len(first["ContinuousAction"]) == 2
    step = (await rec.brain(agent))["Step"]
    bad = {
        "ContinuousActionSelected": [0.5],  # one of two
        "ActionSelected": 1,  # a brain of MaxActions 0 has no discrete action
    }
    move = {**keys, "Reward": 1.0, "Observations": [0.1, 1.0]}
    ack = await rec.refused("CallLearningEngine", {**move, **bad}, "ContinuousActionSelected")
    assert set(fields_of(ack)) == {"ContinuousActionSelected", "ActionSelected"}
    assert "ContinuousActions is 2" in problem_of(ack, "ContinuousActionSelected")
    assert "MaxActions 0" in problem_of(ack, "ActionSelected")
    outside = {**move, "ContinuousActionSelected": [0.0, -0.5]}
    ack = await rec.refused("CallLearningEngine", outside, "ContinuousActionSelected")
    assert "value 2 is -0.5, outside its bounds 0..1" in problem_of(ack, "ContinuousActionSelected")
    ack = await rec.refused("CallLearningEngine", move, "ContinuousActionSelected")
    assert "is required" in problem_of(ack, "ContinuousActionSelected")
    assert (await rec.brain(agent))["Step"] == step  # nothing was stored from any of them
    played = await rec.learn({**move, "ContinuousActionSelected": first["ContinuousAction"]})
    assert (await rec.brain(agent))["Step"] == step + 1 and math.isfinite(
        played["ContinuousAction"][1]
    )
    # A DQN brain is told which algorithms can.
    dqn = {"Agent": unique_agent("dqn-steer"), "ContinuousActions": 1, "ActionSelected": 1}
    ack = await rec.refused(
        "CallLearningEngine", {**dqn, "Reward": 0.0, "Observations": "1"}, "ContinuousActions"
    )
    assert "continuous actions: ppo" in problem_of(ack, "ContinuousActions")


async def test_the_bridge_drives_a_box_env_as_continuous_actions_of_several_instances(
    client, rec
) -> None:
    from clients.gym_bridge import train_gym

    agent = unique_agent("pendulum")
    small = {"RolloutSteps": 64, "MiniBatchSize": 32, "Epochs": 2}
    result = await train_gym(
        client,
        "Pendulum-v1",
        steps=128,
        eval_every=128,
        eval_episodes=1,
        agent=agent,
        algorithm="ppo",
        envs=2,
        overrides=small,
    )
    assert result.curve and math.isfinite(result.final_return)
    brain = await rec.brain(agent)
    hp = brain["Hyperparameters"]
    assert (hp["MaxActions"], hp["ContinuousActions"]) == (0, 1)
    assert (hp["ActionLow"], hp["ActionHigh"]) == ([-2.0], [2.0])  # Pendulum's torque
    assert brain["Step"] == 128 and brain["ModelVersion"] >= 1, brain
    with pytest.raises(ValueError, match="use algorithm ppo"):
        await train_gym(client, "Pendulum-v1", steps=1)


def test_the_deviations_go_into_a_checkpoint_s_answer_and_come_back() -> None:
    from server.common.weights import from_arrays, to_arrays

    hp = hp_of(Algorithm="ppo", MaxActions=0, ContinuousActions=3, Nodes=4)
    learner = PPOLearner(hp, 2, torch.device("cpu"), seed=0)
    with torch.no_grad():
        learner.net.log_std.copy_(torch.tensor([0.1, -0.2, 0.3]))
    snapshot = learner.weights()
    again = from_arrays(to_arrays(snapshot), "elu")
    assert again.weights.log_std.tolist() == pytest.approx([0.1, -0.2, 0.3])
    # A learner rebuilt from the serving process's snapshot (a lost training process)
    # explores as the lost one did.
    restored = PPOLearner(hp, 2, torch.device("cpu"), seed=5, weights=again.weights)
    assert torch.allclose(restored.net.log_std, learner.net.log_std)


def test_a_brain_turns_its_continuous_actions_off_and_its_bounds_go_with_them() -> None:
    steering = hp_of(**STEER, ActionLow=[-2, -2], ActionHigh=3)
    off = resolve_hyperparameters(steering, {"ContinuousActions": 0, "MaxActions": 4}, LIMITS)
    assert (off.action_low, off.action_high) == ((-1.0,), (1.0,))  # the defaults again
    # Sent with it, they bound nothing: refused by name.
    found = refused(steering, {"ContinuousActions": 0, "MaxActions": 4, "ActionLow": 0})
    assert "has none" in found["ActionLow"]


def test_an_empty_continuous_action_selected_starts_an_episode_as_none_does() -> None:
    assert call([]).continuous_action_selected is None


def test_the_draw_is_learnt_from_only_where_the_transition_starts_from_its_answer() -> None:
    hp = hp_of(Algorithm="ppo", MaxActions=0, ContinuousActions=1)
    brain = Brain("b", hp, 1, 0, generations())
    trajectory, _ = brain.trajectory("npc")
    here, elsewhere = np.array([0.5], np.float32), np.array([0.9], np.float32)
    brain.observe(call(None), trajectory, None, here)
    [value] = brain.answer(here, 0, trajectory, "npc").continuous_action
    brain.messages.clear()
    # The game sends another previous state than the one it was answered in: what it
    # played is learnt as played, with no probability of an answer that was not for it.
    brain.observe(call([value]), trajectory, elsewhere, here)
    [add] = [m for m in brain.messages if isinstance(m, Add)]
    assert add.transition.log_prob is None
    assert add.transition.continuous == pytest.approx(tuple(from_bounds((value,), hp)))


def test_a_ppo_image_brain_drops_what_names_frames_its_ring_has_lost() -> None:
    from server.common.messages import Frame, Transition

    hp = hp_of(Algorithm="ppo", MaxActions=2, RolloutSteps=8, MiniBatchSize=4, Core="mlp")
    learner = PPOLearner(hp, 0, torch.device("cpu"), 0, frame_shape=(1, 3, 3))
    room = learner.frames.room

    def step(serial: int) -> Transition:
        refs = np.array([serial - 1]), np.array([serial])
        return Transition(refs[0], 0, 1, 1.0, refs[1], False, instance=serial)

    for serial in range(room - 10):
        learner.add_frame(Frame("b", 1, serial, bytes([serial % 256]) * 9, b""))
    learner.add(step(room - 11))  # a busy NPC's, first in the rollout
    learner.add(step(1))  # an idle NPC's, naming frames 0 and 1: still held now
    for serial in range(room - 10, room + 10):  # ... and no longer
        learner.add_frame(Frame("b", 1, serial, bytes([serial % 256]) * 9, b""))
    for serial in range(room + 7, room + 10):
        learner.add(step(serial))
    assert len(learner.rollout) == 5
    round_ = learner.start_round()
    assert round_ is not None and len(round_.states) == 4
    # Every state's pixels are its own frame's, none read from a slot reused since.
    pixels = sorted(int(row[0]) for row in round_.states.numpy())
    assert pixels == [room - 12, room + 6, room + 7, room + 8], pixels


def test_the_answer_s_probability_is_carried_only_for_the_last_action_it_answered() -> None:
    hp = hp_of(Algorithm="ppo", MaxActions=3)
    brain = Brain("b", hp, 1, 0, generations())
    trajectory, _ = brain.trajectory("npc")
    features = np.array([0.5], np.float32)

    def played(action: int, last: int) -> CallLearningEngine:
        payload = {"Reward": 0.0, "Observations": [0.5], "ActionSelected": action}
        payload["LastAction"] = last
        return CallLearningEngine.model_validate(payload, context={"limits": LIMITS})

    brain.observe(played(2, 0), trajectory, None, features)
    carried = []
    for last in (2, 1):  # the answer was for LastAction 2: then a game that says 1
        answer = brain.answer(features, 2, trajectory, "npc")
        brain.messages.clear()
        brain.observe(played(answer.action, last), trajectory, features, features)
        [add] = [m for m in brain.messages if isinstance(m, Add)]
        carried.append(add.transition.log_prob)
    assert carried[0] == pytest.approx(math.log(1 / 3), abs=1e-6) and carried[1] is None
