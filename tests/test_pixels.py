"""Pixel observations through a real engine (protocol 1.1): frames sent as binary or base64,
stacked by the engine, learned from by a CNN, refused when they are not what they claim, and
saved, resumed and exported like any brain."""

import asyncio
import base64
import io
import json
import subprocess
import sys

import numpy as np
import onnxruntime
import pytest
from harness import problem_of, stop_cleanly, unique_agent
from PIL import Image

from clients.client import EngineClient
from clients.embedded import EmbeddedEngine

SHAPE = (6, 6, 1)


def spot(side: int) -> np.ndarray:
    """A 6 x 6 gray frame with a bright 2 x 2 spot on the left (0) or the right (1) half."""
    image = np.full(SHAPE, 30, np.uint8)
    column = 1 if side == 0 else 3
    image[2:4, column : column + 2] = 220
    return image


def raw(image: np.ndarray, agent: str, **keys) -> dict:
    """A CallLearningEngine with one raw frame, as a game sends it: no PreviousObservations."""
    return {
        "Agent": agent,
        "ObsFormat": "raw",
        "ObsShape": list(image.shape),
        "Observations": image.tobytes(),
        "LastAction": 1,
        "ActionSelected": 1,
        "Reward": 0.0,
        "MaxActions": 2,
        "BatchSize": 4,
        "BufferSize": 64,
        **keys,
    }


def png(image: np.ndarray) -> bytes:
    out = io.BytesIO()
    Image.fromarray(image[:, :, 0] if image.shape[2] == 1 else image).save(out, "PNG")
    return out.getvalue()


async def test_a_cnn_learns_where_the_spot_is_from_frames_alone(client: EngineClient) -> None:
    """The smoke test of the whole image path: a uint8 array per call from EngineClient, sent
    as binary, one frame a call; the reward says whether the action matched the spot's side.
    The greedy answer must then be right for both frames."""
    agent = unique_agent("spot")
    rng = np.random.default_rng(3)
    keys = dict(
        Gamma=0.0, BatchSize=16, BufferSize=500, Epochs=2, Layers=1, Nodes=32,
        LearningRate=0.003, ActionEncoding="none", MaxActions=2, Core="cnn",
    )  # fmt: skip
    side = int(rng.integers(2))
    first = True
    for _ in range(300):
        action = int(rng.integers(1, 3))
        reward = float(action == side + 1)
        previous = spot(side) if first else None
        side = int(rng.integers(2))
        prediction = await client.call_learning_engine(
            agent=agent, action_selected=action, reward=reward, last_action=1,
            observations=spot(side), previous_observations=previous, **keys,
        )  # fmt: skip
        await client.wait_for_training(prediction)
        first = False
    [brain] = (await client.status(agent)).brains
    assert brain.observation_frame == [6, 6, 1] and brain.step == 300
    for side in (0, 1):
        answer = await client.predict(spot(side), agent=agent)
        assert answer.action == side + 1, answer


async def test_frames_stack_within_an_episode_and_start_afresh_after_done(rec) -> None:
    agent = unique_agent("stack")
    frames = [np.full((8, 8, 1), 10 * i, np.uint8) for i in range(6)]
    first = await rec.learn(raw(frames[0], agent, FrameStack=4))
    assert first["Step"] == 0  # an episode's first frame: its first state, nothing stored
    for image in frames[1:4]:
        await rec.learn(raw(image, agent, FrameStack=4))
    await rec.learn(raw(frames[4], agent, FrameStack=4, Done=True))
    after_done = await rec.learn(raw(frames[5], agent, FrameStack=4))
    brain = await rec.brain(agent)
    assert after_done["Step"] == 4 and brain["Step"] == 4 and brain["BufferFill"] == 4
    assert brain["ObservationFrame"] == [8, 8, 1]
    # A PreviousObservations that is the last frame goes on; the fifth frame is new.
    ack = await rec.learn(
        raw(frames[1], agent, FrameStack=4, PreviousObservations=frames[5].tobytes())
    )
    assert ack["Step"] == 5


async def test_a_new_preprocessing_mid_episode_rebuilds_rather_than_refuses(rec) -> None:
    agent = unique_agent("resize")
    frame = np.random.default_rng(2).integers(0, 256, (40, 40, 1), dtype=np.uint8)
    for _ in range(3):
        await rec.learn(raw(frame, agent))
    ack = await rec.learn(raw(frame, agent, ObsResize=[20, 20]))
    assert ack["Step"] == 2  # rebuilt: the call starts the new network's first episode
    logs = [entry["Message"] for entry in rec.pending("ReceiveLog")]
    assert any("rebuilt" in message for message in logs), logs
    brain = await rec.brain(agent)
    assert brain["ObservationFrame"] == [20, 20, 1] and brain["BufferFill"] == 0


async def test_base64_frames_from_a_json_only_client_are_the_same_frames(rec) -> None:
    binary, text = unique_agent("bin"), unique_agent("b64")
    image = np.random.default_rng(0).integers(0, 256, (9, 7, 3), dtype=np.uint8)
    for _ in range(3):
        await rec.learn({**raw(image, binary), "ObsFormat": "png", "Observations": png(image)})
        encoded = base64.b64encode(png(image)).decode()
        await rec.learn({**raw(image, text), "ObsFormat": "png", "Observations": encoded})
    one, two = await rec.brain(binary), await rec.brain(text)
    assert one["ObservationFrame"] == two["ObservationFrame"] == [9, 7, 3]
    assert one["Step"] == two["Step"] == 2


async def test_the_engine_resizes_and_grays_a_render_target_as_sent(rec) -> None:
    agent = unique_agent("atari")
    frame = np.random.default_rng(1).integers(0, 256, (210, 160, 3), dtype=np.uint8)
    keys = {"ObsResize": [84, 84], "ObsGrayscale": True, "FrameStack": 4}
    await rec.learn({**raw(frame, agent, **keys), "ObsFormat": "png", "Observations": png(frame)})
    brain = await rec.brain(agent)
    assert brain["ObservationFrame"] == [84, 84, 1]
    assert brain["Hyperparameters"]["ObsResize"] == [84, 84]


def bomb() -> bytes:
    out = io.BytesIO()
    Image.new("L", (4000, 4000)).save(out, "PNG")  # 16 megapixels in about 16 KB
    return out.getvalue()


def as_png(agent: str, data: bytes | str, **keys) -> dict:
    return {**raw(spot(0), agent), "ObsFormat": "png", "Observations": data, **keys}


def without(payload: dict, *keys: str) -> dict:
    return {k: v for k, v in payload.items() if k not in keys}


# case: (the bad call for a brain mid-episode, the field named, what its problem says)
BAD_FRAMES = {
    "not an image": (lambda a: as_png(a, b"GIF89a..."), "Observations", "is not a PNG"),
    "truncated": (lambda a: as_png(a, png(spot(0))[:-30]), "Observations", "truncated"),
    "wrong shape": (
        lambda a: as_png(a, png(spot(0)), ObsShape=[6, 7]),
        "ObsShape",
        "says [6, 7]",
    ),
    "raw bytes short": (
        lambda a: {**raw(spot(0), a), "Observations": bytes(35)},
        "Observations",
        "needs 36",
    ),
    "raw without ObsShape": (
        lambda a: without(raw(spot(0), a), "ObsShape"),
        "ObsShape",
        "required",
    ),
    "binary without ObsFormat": (
        lambda a: without(raw(spot(0), a), "ObsFormat", "ObsShape"),
        "Observations",
        "is binary",
    ),
    "not base64": (lambda a: as_png(a, "not*base64"), "Observations", "not base64"),
    "decompression bomb": (
        lambda a: as_png(a, bomb(), ObsShape=None),
        "Observations",
        "--max-image-pixels",
    ),
    "size changed mid-episode": (
        lambda a: raw(np.zeros((7, 6, 1), np.uint8), a),
        "Observations",
        "may change only where an episode starts",
    ),
    "previous of another size": (
        lambda a: {**raw(spot(0), a), "PreviousObservations": bytes(30)},
        "PreviousObservations",
        "needs 36",
    ),
    # New brains beside the one mid-episode (whose frames a new size would not fit):
    "buffer of frames over budget": (
        lambda a: raw(np.zeros((84, 84, 3), np.uint8), a + "-big", BufferSize=200_000),
        "BufferSize",
        "--max-replay-bytes",
    ),
    "frame too small for convolutions": (
        lambda a: raw(np.zeros((2, 6, 1), np.uint8), a + "-thin", Core="cnn"),
        "Core",
        "too small",
    ),
}


@pytest.mark.parametrize("case", list(BAD_FRAMES), ids=list(BAD_FRAMES))
async def test_a_bad_frame_is_refused_and_stores_nothing(rec, case) -> None:
    build, field, says = BAD_FRAMES[case]
    agent = unique_agent("bad")
    for _ in range(3):  # an image brain mid-episode, with transitions stored
        await rec.learn(raw(spot(0), agent))
    before = await rec.brain(agent)
    error = await rec.refused("CallLearningEngine", build(agent), field)
    assert says in problem_of(error, field), error
    after = await rec.brain(agent)
    for key in ("Step", "BufferFill", "ObservationFrame", "Hyperparameters"):
        assert after[key] == before[key], key
    assert (await rec.learn(raw(spot(1), agent)))["Step"] == before["Step"] + 1  # still serving


async def test_predict_for_an_image_brain_takes_a_frame_and_says_what_is_missing(rec) -> None:
    agent = unique_agent("ask")
    await rec.learn(raw(spot(0), agent, FrameStack=2))
    ask = {"Agent": agent, "ObsFormat": "raw", "ObsShape": [6, 6, 1], "LastAction": 0}
    answer = await rec.call("Predict", {**ask, "Observations": spot(1).tobytes()})
    assert "Errors" not in answer and len(answer["QValues"]) == 2
    assert (await rec.next("ReceivePrediction")) == answer
    error = await rec.refused("Predict", {"Agent": agent, "Observations": "1011"}, "ObsFormat")
    assert "image brain" in problem_of(error, "ObsFormat")
    wrong = {**ask, "ObsShape": [5, 6, 1], "Observations": bytes(30)}
    error = await rec.refused("Predict", wrong, "Observations")
    assert "6 x 6 x 1" in problem_of(error, "Observations")


async def test_the_engine_info_reports_the_image_limits(rec) -> None:
    limits = (await rec.next("ReceiveEngineInfo"))["Limits"]
    assert limits["MaxImagePixels"] == 1_048_576 and limits["MaxImageBytes"] == 1_048_576


def test_an_image_brain_is_saved_resumed_and_exported(tmp_path) -> None:
    agent = unique_agent("keep")
    state = tmp_path / "state"

    live = []  # (the frames the network saw, oldest first; LastAction; Predict's answer)

    async def drive(url: str, steps: int) -> list[float]:
        async with EngineClient(url) as client:
            for step in range(steps):
                prediction = await client.call_learning_engine(
                    agent=agent, action_selected=1 + step % 2, reward=float(step % 2),
                    observations=spot(step % 2), last_action=1, MaxActions=2, BatchSize=4,
                    BufferSize=64, Epochs=1, FrameStack=2, Dueling=True,
                )  # fmt: skip
                await client.wait_for_training(prediction)
            if steps:
                await client.save(agent)
            before = (await client.predict(spot(1), agent=agent)).q_values
            if steps:  # the saved brain's answers, for the export to give again
                noise = np.random.default_rng(0).integers(0, 256, (2, *SHAPE), np.uint8)
                frames = [spot(0), spot(1), *noise]
                for first in frames:
                    for second, last in ((frames[1], 1), (frames[2], 2), (frames[3], 2)):
                        # LastAction 0 starts the connection's stack with the frame repeated.
                        answer = await client.predict(first, agent=agent, last_action=0)
                        live.append(([first, first], 0, answer))
                        answer = await client.predict(second, agent=agent, last_action=last)
                        live.append(([first, second], last, answer))
            return before

    engine = EmbeddedEngine(["--state-dir", str(state)])
    with engine:
        before = asyncio.run(drive(engine.url, 30))
    stop_cleanly(engine)
    engine = EmbeddedEngine(["--state-dir", str(state)])
    with engine:
        after = asyncio.run(drive(engine.url, 0))
        assert any("resumed from its checkpoint" in line for line in engine.output)
    stop_cleanly(engine)
    assert after == before
    # Its frames' serials go on where they stopped: the learner's ring holds frames by
    # serial, and serials counted from 0 again would overwrite frames its buffer names.
    [checkpoint] = sorted(state.glob("brains/*/ckpt-*"))[-1:]
    meta = json.loads((checkpoint / "meta.json").read_text())
    assert meta["frame_serial"] == 30  # 30 frames, the first one starting the episode
    out = tmp_path / "policy.onnx"
    export = ["--state-dir", str(state), "--agent", agent, "--out", str(out)]
    done = subprocess.run(
        [sys.executable, "-m", "server.learning.export", *export],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert "input 'frames': float32 [batch, 2, 6, 6]" in done.stdout, done.stdout
    # The file answers as the live engine did (docs/EXPORT.md's inputs: the stack channel-
    # first, oldest frame first; then the last action one-hot, 0 = none).
    session = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["frames", "observations"]
    assert len(live) == 24
    for stack, last, answer in live:
        frames = np.concatenate([f.transpose(2, 0, 1) for f in stack])[None].astype(np.float32)
        observations = np.eye(3, dtype=np.float32)[[last]]  # MaxActions 2: 3 inputs
        q, action = session.run(None, {"frames": frames, "observations": observations})
        np.testing.assert_allclose(q[0], answer.q_values, rtol=1e-4, atol=1e-5)
        assert int(action[0]) == answer.action
