"""PPO (protocol 1.2 ``Algorithm`` ppo): its keys and refusals, its advantages by hand, its
learner in-process, and a PPO brain through a real engine as a game drives it."""

import numpy as np
import pytest
import torch
from harness import Recorder, problem_of, steady, stop_cleanly, transition, unique_agent

# engines: the fixture of engines restarted on one state folder, used here as a parameter.
from test_persistence import engines  # noqa: F401

from protocol.hyperparameters import (
    DEFAULT_HYPERPARAMETERS,
    Algorithm,
    Hyperparameters,
    resolve_hyperparameters,
)
from protocol.limits import Limits
from protocol.wire import ProtocolError
from server.common.encoding import encode_state
from server.common.messages import Transition
from server.common.rounds import WeightsDiverged
from server.common.weights import q_values
from server.learning.algorithms import learner_class
from server.learning.ppo.learner import PPOLearner, advantages, continuations

LIMITS = Limits(memory_budget=1 << 30)
PPO = {"Algorithm": "ppo"}


def refused(current: Hyperparameters, given: dict) -> dict[str, str]:
    with pytest.raises(ProtocolError) as caught:
        resolve_hyperparameters(current, given, LIMITS)
    return {p.field: p.problem for p in caught.value.problems}


def test_a_key_of_another_algorithm_is_refused_by_name() -> None:
    found = refused(DEFAULT_HYPERPARAMETERS, {"ClipRange": 0.1, "Gamma": 0.9})
    assert list(found) == ["ClipRange"] and "Algorithm ppo" in found["ClipRange"]
    ppo = resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, PPO, LIMITS)
    found = refused(ppo, {"BufferSize": 100, "Tau": 0.1, "GaeLambda": 0.9})
    assert sorted(found) == ["BufferSize", "Tau"] and "Algorithm dqn" in found["Tau"]
    assert refused(ppo, {"MiniBatchSize": 300, "RolloutSteps": 256}) == {
        "RolloutSteps": "MiniBatchSize 300 is larger than RolloutSteps 256: a rollout must "
        "hold at least one minibatch"
    }
    assert "'dqn' or 'ppo'" in refused(ppo, {"Algorithm": "sac"})["Algorithm"]


def test_a_key_of_another_algorithm_at_its_default_asks_for_nothing_and_passes() -> None:
    # A client that echoes ReceiveEngineInfo's Defaults sends every key of both algorithms.
    echoed = DEFAULT_HYPERPARAMETERS.to_wire()
    assert resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, echoed, LIMITS).algorithm == "dqn"
    ppo = resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, {**echoed, **PPO}, LIMITS)
    assert ppo.algorithm is Algorithm.PPO


def test_a_new_algorithm_starts_from_its_own_defaults() -> None:
    explorer = resolve_hyperparameters(
        DEFAULT_HYPERPARAMETERS, {"EpsilonStart": 1.0, "NSteps": 3, "Gamma": 0.95}, LIMITS
    )
    ppo = resolve_hyperparameters(explorer, PPO, LIMITS)
    assert ppo.algorithm is Algorithm.PPO and ppo.gamma == 0.95  # shared keys stay
    assert (ppo.epsilon_start, ppo.n_steps) == (0.0, 1)  # the DQN's exploration does not


def test_gae_by_hand() -> None:
    # Two instances interleaved: A (0, 2) continues into 2; B (1, 3) is cut by Done at 1.
    rewards = np.array([1.0, 2.0, 3.0, 4.0], np.float32)
    values = np.array([0.5, 0.1, 0.2, 0.3], np.float32)
    next_values = np.array([0.2, 9.0, 0.7, 0.4], np.float32)
    done = np.array([0, 1, 0, 0], np.float32)
    follows = np.array([2, -1, -1, -1])
    gamma, lam = 0.9, 0.8
    found = advantages(rewards, values, next_values, done, follows, gamma, lam)
    d = rewards + gamma * next_values * (1 - done) - values
    assert found == pytest.approx([d[0] + gamma * lam * d[2], d[1], d[2], d[3]])


def test_a_trajectory_continues_only_within_its_instance_and_episode() -> None:
    obs = np.array([[0], [5], [1], [6], [2], [9]], np.float32)
    next_obs = np.array([[1], [6], [2], [7], [3], [9]], np.float32)
    instances = np.array([1, 2, 1, 2, 1, 2])
    ends = np.array([False, False, True, False, False, False])
    # 0 -> 2 (A); 1 -> 3 (B); 2 ended its episode; 3's next is 7 but B's next starts at 9.
    assert continuations(instances, obs, next_obs, ends).tolist() == [2, 3, -1, -1, -1, -1]


def contextual(learner: PPOLearner, hp: Hyperparameters, rng, steps: int) -> float:
    """A two-state bandit played by the learner's own policy: action 1 pays in state 0,
    action 2 in state 1. The policy's mean probability of the paying action after."""
    for _ in range(steps):
        state = int(rng.integers(2))
        obs = np.array([state, 1 - state], np.float32)
        logits = q_values(learner.weights().weights, encode_state(obs, 0, hp))[0]
        p = np.exp(logits - logits.max())
        action = int(rng.choice(2, p=p / p.sum())) + 1
        reward = 1.0 if action == state + 1 else 0.0
        learner.add(Transition(obs, 0, action, reward, obs, True, instance=1))
        if len(learner.rollout) >= hp.rollout_steps:
            learner.train_round()
    paying = []
    for state in (0, 1):
        obs = np.array([state, 1 - state], np.float32)
        logits = q_values(learner.weights().weights, encode_state(obs, 0, hp))[0]
        p = np.exp(logits - logits.max())
        paying.append((p / p.sum())[state])
    return float(np.mean(paying))


def test_the_learner_learns_a_contextual_bandit_and_comes_back_from_its_checkpoint() -> None:
    hp = Hyperparameters(
        algorithm="ppo",
        max_actions=2,
        action_encoding="none",
        rollout_steps=64,
        mini_batch_size=16,
        epochs=4,
        learning_rate=3e-3,
        nodes=16,
    )
    assert learner_class(hp.algorithm) is PPOLearner
    learner = PPOLearner(hp, 2, torch.device("cpu"), seed=1)
    rng = np.random.default_rng(0)
    before = contextual(learner, hp, rng, 0)
    after = contextual(learner, hp, rng, 1280)
    assert before == pytest.approx(0.5, abs=0.05) and after > 0.9, (before, after)
    answer, arrays, buffer, facts = learner.checkpoint(with_buffer=True)
    again = PPOLearner.from_checkpoint(hp, 2, torch.device("cpu"), 7, arrays, buffer, facts)
    for mine, theirs in zip(learner.net.parameters(), again.net.parameters(), strict=True):
        assert torch.equal(mine, theirs)
    assert again.rounds == learner.rounds and buffer is None


# -- through a real engine ------------------------------------------------------------------

BANDIT = {
    "Algorithm": "ppo",
    "MaxActions": 2,
    "ActionEncoding": "none",
    "RolloutSteps": 64,
    "MiniBatchSize": 16,
    "Epochs": 4,
    "LearningRate": 0.003,
    "Nodes": 16,
    "Lockstep": 1,
}


async def play_bandit(rec: Recorder, agent: str, calls: int, rng) -> list[dict]:
    """A game that plays what the engine proposes: state 1 (observation "10") pays action 1,
    state 2 ("01") action 2; each call a one-step episode."""
    answers, state = [], int(rng.integers(2))
    action = 1
    for _ in range(calls):
        reward = 1.0 if action == state + 1 else 0.0
        observations = "10" if state == 0 else "01"
        nxt = int(rng.integers(2))
        payload = {
            "Agent": agent,
            "ActionSelected": action,
            "Reward": reward,
            "Done": True,
            "PreviousObservations": observations,
            "Observations": "10" if nxt == 0 else "01",
            **BANDIT,
        }
        answer = await rec.learn(payload)
        answers.append(answer)
        state, action = nxt, answer["Action"]
    return answers


async def test_a_ppo_brain_learns_from_its_own_answers_through_the_engine(rec) -> None:
    agent = unique_agent("ppo")
    answers = await play_bandit(rec, agent, 640, np.random.default_rng(0))
    first = answers[0]
    assert first["QValues"] == [] and first["Probabilities"] == pytest.approx([0.5, 0.5], abs=0.1)
    assert any(a["Explored"] for a in answers)  # drawn from the policy, not its argmax
    brain = await rec.brain(agent)
    assert brain["ModelVersion"] >= 8 and brain["Hyperparameters"]["Algorithm"] == "ppo"
    for observations, paying in (("10", 0), ("01", 1)):
        greedy = await rec.call("Predict", {"Agent": agent, "Observations": observations})
        assert greedy["Action"] == paying + 1 and greedy["Probabilities"][paying] > 0.8, greedy


def ppo_call(agent: str, **keys) -> dict:
    """A PPO brain's call: harness.transition's without its DQN keys (BufferSize, BatchSize)."""
    payload = transition(
        agent, **{**BANDIT, "Observations": "10", "PreviousObservations": "01", **keys}
    )
    return {k: v for k, v in payload.items() if k not in ("BufferSize", "BatchSize")}


async def test_a_dqn_key_sent_to_a_ppo_brain_is_refused_and_stores_nothing(rec) -> None:
    agent = unique_agent("ppo-refuses")
    await rec.learn(ppo_call(agent, ActionSelected=1))
    step = (await rec.brain(agent))["Step"]
    ack = await rec.refused("CallLearningEngine", ppo_call(agent, Tau=0.01), "Tau")
    assert "Algorithm dqn" in problem_of(ack, "Tau")
    assert (await rec.brain(agent))["Step"] == step
    # A blueprint that sends NeuroStudio's BufferSize to a PPO brain is told the same.
    payload = {**ppo_call(agent), "BufferSize": 200}
    ack = await rec.refused("CallLearningEngine", payload, "BufferSize")
    assert "Algorithm dqn" in problem_of(ack, "BufferSize")
    # At its default it asks for nothing: taken, and said once to be ignored.
    rec.pending("ReceiveLog")
    for _ in range(2):
        await rec.learn({**ppo_call(agent), "BufferSize": 10000})
    [note] = [log for log in rec.pending("ReceiveLog") if "ignores" in log["Message"]]
    assert "ignores BufferSize" in note["Message"]


async def test_a_game_that_plays_another_action_is_told_once_how_ppo_takes_it(rec) -> None:
    agent = unique_agent("ppo-departs")
    answer = await rec.learn(ppo_call(agent, ActionSelected=1, Done=False))
    rec.pending("ReceiveLog")
    other = 2 if answer["Action"] == 1 else 1
    calls = {"Done": False, "PreviousObservations": None}
    for _ in range(2):
        answer = await rec.learn(ppo_call(agent, ActionSelected=other, **calls))
        other = 2 if answer["Action"] == 1 else 1
    [note] = [log for log in rec.pending("ReceiveLog") if "(PPO) proposed" in log["Message"]]
    assert "as if its policy had drawn it" in note["Message"] and note["Agent"] == agent


async def test_a_ppo_brain_resumes_after_a_restart_and_predicts_as_before(
    engines,  # noqa: F811
) -> None:
    engine, rec = await engines()
    await rec.trainers_running()
    agent = unique_agent("ppo-kept")
    await play_bandit(rec, agent, 200, np.random.default_rng(1))
    trained = await steady(rec, agent, timeout=60)
    assert trained["ModelVersion"] >= 3
    probes = [{"Agent": agent, "Observations": obs} for obs in ("10", "01")]
    before = [await rec.call("Predict", probe) for probe in probes]
    assert "Errors" not in await rec.call("SaveBrain", {"Agent": agent})
    stop_cleanly(engine)

    engine, rec = await engines()
    after = [await rec.call("Predict", probe) for probe in probes]  # resumes it
    for was, now in zip(before, after, strict=True):
        assert now["Probabilities"] == pytest.approx(was["Probabilities"], abs=1e-6)
        assert (now["Action"], now["ModelVersion"]) == (was["Action"], was["ModelVersion"])
    rec.pending("ReceivePrediction")  # Predict's
    # It goes on learning: its actor, critic and Adam's state came back.
    await play_bandit(rec, agent, 70, np.random.default_rng(2))
    assert (await steady(rec, agent, timeout=60))["ModelVersion"] > trained["ModelVersion"]


def frame_of(state: int) -> bytes:
    """A 6 x 6 gray frame: its left half lit in state 0, its right half in state 1."""
    pixels = np.zeros((6, 6), np.uint8)
    lit = slice(0, 3) if state == 0 else slice(3, 6)
    pixels[:, lit] = 255
    return pixels.tobytes()


async def test_a_ppo_brain_learns_from_camera_frames_through_the_cnn_core(rec) -> None:
    """The bandit of the test above, seen as frames: the state is which half is lit."""
    agent = unique_agent("ppo-eyes")
    rng = np.random.default_rng(3)
    keys = {**BANDIT, "ObsFormat": "raw", "ObsShape": [6, 6], "Agent": agent}
    state, action = int(rng.integers(2)), 1
    for _ in range(768):
        nxt = int(rng.integers(2))
        answer = await rec.learn(
            {
                **keys,
                "ActionSelected": action,
                "Reward": 1.0 if action == state + 1 else 0.0,
                "Done": True,
                "PreviousObservations": frame_of(state),
                "Observations": frame_of(nxt),
            }
        )
        state, action = nxt, answer["Action"]
    brain = await rec.brain(agent)
    assert brain["ObservationFrame"] == [6, 6, 1] and brain["ModelVersion"] >= 8, brain
    for state in (0, 1):
        probe = {"Agent": agent, "ObsFormat": "raw", "ObsShape": [6, 6]}
        greedy = await rec.call("Predict", {**probe, "Observations": frame_of(state)})
        assert greedy["Action"] == state + 1 and greedy["Probabilities"][state] > 0.8, greedy


def test_a_diverged_update_puts_back_both_networks() -> None:
    hp = Hyperparameters(algorithm="ppo", max_actions=2, rollout_steps=8, mini_batch_size=4)
    learner = PPOLearner(hp, 2, torch.device("cpu"), seed=0)
    before = {k: v.clone() for k, v in learner.net.state_dict().items()}
    obs = np.array([1.0, 0.0], np.float32)
    for _ in range(8):
        learner.add(Transition(obs, 0, 1, 1.0, obs, False, instance=1))
    with torch.no_grad():
        learner.net.critic[0].weight.fill_(float("nan"))  # as a round gone wrong would leave it
    with pytest.raises(WeightsDiverged):
        learner.train_round()
    for key, value in learner.net.state_dict().items():
        assert torch.equal(value, before[key]), key  # critic too, not only the actor
    assert np.isfinite(learner.weights().weights.matrices[0]).all()


async def test_lockstep_1_holds_the_answer_that_fills_a_rollout_until_its_update(rec) -> None:
    agent = unique_agent("ppo-lockstep")
    keys = {"RolloutSteps": 16, "MiniBatchSize": 8, "Lockstep": 1}
    answers = []
    for i in range(16):
        payload = ppo_call(agent, ActionSelected=1 + i % 2, **keys)
        answers.append(await rec.learn(payload))
    assert [a["ModelVersion"] for a in answers[:15]] == [0] * 15
    filled = answers[15]  # its transition filled the rollout: answered from the update's policy
    assert filled["ModelVersion"] == 1 and filled["WaitedMs"] > 0, filled


async def test_the_bridge_refuses_client_exploration_for_ppo(client) -> None:
    from clients.gym_bridge import ClientExploration, train_gym

    with pytest.raises(ValueError, match="learns from the actions it proposes"):
        await train_gym(
            client,
            "CartPole-v1",
            steps=1,
            algorithm="ppo",
            client_exploration=ClientExploration(steps=1),
        )
