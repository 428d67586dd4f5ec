"""The official JavaScript client (socket.io-client@4, Node) against the real engine."""

import json
import subprocess
from pathlib import Path

from needs import needs_js_client

GAME = Path(__file__).parent / "js" / "game.mjs"
FRAMES = Path(__file__).parent / "js" / "frames.mjs"

pytestmark = needs_js_client()


def test_js_client_trains_predicts_and_gets_clear_errors(engine_url):
    run = subprocess.run(
        ["node", str(GAME), engine_url, "js-npc-test"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert lines[-1] == "done"
    received = [json.loads(line) for line in lines[:-1]]
    kinds = [r["event"] for r in received]

    info = next(r["payload"] for r in received if r["event"] == "ReceiveEngineInfo")
    assert info["ProtocolVersion"] == 1

    acks = [r["payload"] for r in received if r["event"] == "ack:CallLearningEngine"]
    assert len(acks) == 8
    assert [a["Step"] for a in acks] == list(range(1, 9))
    assert all(1 <= a["Action"] <= 4 and len(a["QValues"]) == 4 for a in acks)
    assert kinds.count("ReceivePrediction") == 9  # 8 calls and one Predict
    assert "ReceiveLoss" in kinds  # BatchSize 4: rounds started from the 4th transition

    predicted = next(r["payload"] for r in received if r["event"] == "ack:Predict")
    assert predicted["Agent"] == "js-npc-test" and predicted["Step"] == 8

    bad = next(r["payload"] for r in received if r["event"] == "ack:bad")
    assert bad["Event"] == "CallLearningEngine"
    assert [e["Field"] for e in bad["Errors"]] == ["ActionSelected"]
    assert any(r["event"] == "ReceiveError" for r in received)

    status = next(r["payload"] for r in received if r["event"] == "ack:GetStatus")
    assert status["Brains"][0]["Step"] == 8  # the bad call stored nothing


def test_js_client_sends_camera_frames_as_binary_and_as_base64(engine_url) -> None:
    run = subprocess.run(
        ["node", str(FRAMES), engine_url, "js-camera-test"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert lines[-1] == "done"
    answers = [json.loads(line) for line in lines[:-1]]
    acks = [r["payload"] for r in answers if r["event"] == "ack:CallLearningEngine"]
    assert [a["Step"] for a in acks] == [0, 1, 2, 3, 4]  # the first frame starts the episode
    base64 = next(r["payload"] for r in answers if r["event"] == "ack:base64")
    assert base64["Step"] == 5, base64
    short = next(r["payload"] for r in answers if r["event"] == "ack:short")
    assert [e["Field"] for e in short["Errors"]] == ["Observations"]
    assert "needs 576" in short["Errors"][0]["Problem"]
    [brain] = next(r["payload"] for r in answers if r["event"] == "ack:GetStatus")["Brains"]
    assert brain["ObservationFrame"] == [12, 16, 3] and brain["Step"] == 5


def test_js_client_passes_the_token_as_auth_and_hears_why_when_refused(tmp_path) -> None:
    from harness import stop_cleanly

    from clients.embedded import EmbeddedEngine

    token = "js-secret-token"
    engine = EmbeddedEngine(["--token", token])
    engine.start()

    def run(given: str) -> dict:
        done = subprocess.run(
            ["node", str(GAME.parent / "token.mjs"), engine.url, given],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert done.returncode == 0, done.stderr
        return json.loads(done.stdout.splitlines()[-1])

    try:
        assert run(token)["ack"]["Agent"] == "js-token"
        refused = run("-")
        assert "needs a token" in refused["refused"]
        assert refused["data"] == {"Message": refused["refused"]}
        assert run("wrong-token")["refused"] == "the token does not match this engine's"
    finally:
        stop_cleanly(engine)
