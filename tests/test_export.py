"""neurostudio-export: a saved brain as ONNX, checked by the command and against Predict."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import pytest
from harness import Recorder, steady, stop_cleanly, transition, unique_agent

from clients.embedded import EmbeddedEngine

ROOT = Path(__file__).resolve().parent.parent
OBSERVATIONS = ["0000", "0110", "1011", "1111", "2963", "9000"]


def encoded(observation: str, last_action: int, max_actions: int) -> np.ndarray:
    """The input row as docs/EXPORT.md tells a game to build it (digits, one-hot action)."""
    row = [float(d) for d in observation] + [0.0] * (max_actions + 1)
    row[len(observation) + last_action] = 1.0
    return np.array([row], np.float32)


PPO = {"Algorithm": "ppo", "RolloutSteps": 16, "MiniBatchSize": 8}


@pytest.mark.parametrize(
    "options", [{}, {"Dueling": True, "Activation": "relu"}, {"NoisyNets": True}, PPO]
)
async def test_an_exported_brain_answers_as_predict_does(tmp_path, options) -> None:
    engine = EmbeddedEngine(["--state-dir", str(tmp_path / "state")])
    engine.start()
    agent = unique_agent("shipped")
    try:
        rec = await Recorder(engine.url).connect()
        await rec.trainers_running()  # SaveBrain below waits for the trainer to write
        for i in range(30):
            payload = transition(agent, ActionSelected=i % 8 + 1, Reward=float(i % 2), BatchSize=8)
            if options is PPO:  # its own keys, not the DQN's
                payload = {k: v for k, v in payload.items() if k not in ("BatchSize", "BufferSize")}
            await rec.learn({**payload, **options, "PreviousObservations": OBSERVATIONS[i % 6]})
        # Its training done, the rounds it owed too: nothing changes it after the save.
        await steady(rec, agent, timeout=120)
        await rec.call("SaveBrain", {"Agent": agent})
        answers = {
            (obs, last): await rec.call(
                "Predict", {"Agent": agent, "Observations": obs, "LastAction": last}
            )
            for obs in OBSERVATIONS
            for last in (0, 3, 8)
        }
        await rec.disconnect()
    finally:
        stop_cleanly(engine)
    out = tmp_path / "guard.onnx"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "server.learning.export",
            "--state-dir",
            str(tmp_path / "state"),
            "--agent",
            agent,
            "--out",
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert "onnx.checker passed" in done.stdout and "on all of them" in done.stdout
    model = onnx.load(out)
    assert [i.name for i in model.graph.input] == ["observations"]
    scores = "logits" if options is PPO else "q_values"
    assert [o.name for o in model.graph.output] == [scores, "action"]
    session = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    for (obs, last), answer in answers.items():
        q, action = session.run(None, {"observations": encoded(obs, last, 8)})
        assert int(action[0]) == answer["Action"]  # the most likely action, as Predict's
        if options is PPO:  # the policy's probabilities are the logits' softmax
            p = np.exp(q[0] - q[0].max())
            np.testing.assert_allclose(p / p.sum(), answer["Probabilities"], atol=1e-5)
        else:
            np.testing.assert_allclose(q[0], answer["QValues"], atol=1e-5)


STEERING = {
    "Algorithm": "ppo",
    "MaxActions": 2,
    "ContinuousActions": 2,
    "ActionLow": [-30, 0],
    "ActionHigh": [30, 1],
    "RolloutSteps": 16,
    "MiniBatchSize": 8,
}


async def test_an_exported_continuous_policy_answers_as_predict_does(tmp_path) -> None:
    """Steering (degrees) and throttle beside two discrete actions (horn, none): the file's
    continuous_action is Predict's ContinuousAction, its action Predict's Action."""
    engine = EmbeddedEngine(["--state-dir", str(tmp_path / "state")])
    engine.start()
    agent = unique_agent("driver")
    try:
        rec = await Recorder(engine.url).connect()
        await rec.trainers_running()
        answer = None
        for i in range(40):
            played = answer["ContinuousAction"] if answer else [0.0, 0.5]
            payload = {
                "Agent": agent,
                **STEERING,
                "ActionSelected": i % 2 + 1,
                "ContinuousActionSelected": played,
                "Reward": float(i % 3),
                "Observations": [i % 5, 1.0],
                "PreviousObservations": [(i + 1) % 5, 0.0],
            }
            answer = await rec.learn(payload)
        await steady(rec, agent, timeout=120)
        await rec.call("SaveBrain", {"Agent": agent})
        probes = [[float(a), float(b)] for a in range(5) for b in (0.0, 1.0)]
        answers = [
            await rec.call("Predict", {"Agent": agent, "Observations": obs, "LastAction": last})
            for obs in probes
            for last in (0, 2)
        ]
        await rec.disconnect()
    finally:
        stop_cleanly(engine)
    assert answers[0]["ModelVersion"] >= 2, answers[0]  # trained, not its first weights
    out = tmp_path / "driver.onnx"
    from server.learning.export import export

    said = export(tmp_path / "state", agent, out)
    assert "on all of them" in said and "'continuous_action' [batch, 2]" in said
    model = onnx.load(out)
    assert [o.name for o in model.graph.output] == ["logits", "action", "continuous_action"]
    session = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    rows = [(obs, last) for obs in probes for last in (0, 2)]
    for (obs, last), answer in zip(rows, answers, strict=True):
        onehot = [0.0, 0.0, 0.0]
        onehot[last] = 1.0
        _, action, values = session.run(
            None, {"observations": np.array([obs + onehot], np.float32)}
        )
        assert int(action[0]) == answer["Action"]
        np.testing.assert_allclose(values[0], answer["ContinuousAction"], atol=1e-4)
        assert -30 <= values[0][0] <= 30 and 0 <= values[0][1] <= 1


# neurostudio-export, and the engine's own command line (the standalone program's way to it).
@pytest.mark.parametrize(
    "command", [["server.learning.export"], ["server", "export"]], ids=" ".join
)
def test_export_of_a_brain_that_was_never_saved_says_so(tmp_path, command) -> None:
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            *command,
            "--state-dir",
            str(tmp_path),
            "--agent",
            "x",
            "--out",
            str(tmp_path / "x.onnx"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 1 and "no checkpoint of brain 'x'" in done.stderr
    assert "Traceback" not in done.stderr
