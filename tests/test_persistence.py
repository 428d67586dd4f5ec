"""Brains that last, on real engine processes sharing a state folder: kill -9 and resume, a
clean stop, damaged and foreign checkpoints, a restarted trainer, autosave."""

import asyncio
import json
import os
import signal
from pathlib import Path

import pytest
from harness import (
    Recorder,
    TrainerGate,
    engine_failures,
    steady,
    stop_engine,
    transition,
    unique_agent,
)

from clients.embedded import EmbeddedEngine
from server.storage import checkpoints

# A named NPC: its remembered observation outlives connections, restarts and gateways.
SMALL = {"BatchSize": 4, "Epochs": 1, "Instance": "Hero"}
PROBE = {"Observations": "0110", "LastAction": 2}
RESTART_S = 60.0


@pytest.fixture
async def engines(tmp_path, recorder_factory):
    """``await engines(*flags)``: an engine on this test's state folder, and a client of it.
    Each is stopped (cleanly, or it was killed) when the test ends."""
    made: list[EmbeddedEngine] = []

    async def start(*flags: str) -> tuple[EmbeddedEngine, Recorder]:
        engine = EmbeddedEngine(["--state-dir", str(tmp_path), *flags])
        engine.start()
        made.append(engine)
        return engine, await recorder_factory(engine.url)

    yield start
    for engine in made:
        killed = engine.process.poll() == -signal.SIGKILL
        code = stop_engine(engine)  # also what a killed one leaves open
        assert killed or code == 0, "".join(engine.output[-20:])
        unexpected = [line for line in engine_failures(engine) if "lost: it was killed" not in line]
        assert unexpected == []


async def trained(rec: Recorder, agent: str, calls: int = 12) -> dict:
    """``calls`` transitions in lockstep, so no round is left running; the brain's status."""
    for i in range(calls):
        previous = "1011" if i == 0 else None
        ack = await rec.learn(transition(agent, PreviousObservations=previous, **SMALL))
        if ack["PendingRounds"]:
            await rec.next("ReceiveLoss")
    return await rec.brain(agent)


async def all_saved(rec: Recorder, agent: str, timeout: float = 30) -> dict:
    """Wait until a checkpoint holds everything the brain has (an autosave's); its status."""
    async with asyncio.timeout(timeout):
        while True:
            brain = await rec.brain(agent)
            if not brain["Unsaved"]:
                return brain
            await asyncio.sleep(0.05)


async def kill_trainer(rec: Recorder, until: str) -> None:
    """SIGKILL the engine's training process; wait for the brain's log line with ``until``."""
    [pid] = [t["Pid"] for t in (await rec.status())["Trainers"]]
    rec.pending("ReceiveLog")
    os.kill(pid, signal.SIGKILL)
    async with asyncio.timeout(RESTART_S):
        while not any(until in log["Message"] for log in rec.pending("ReceiveLog")):
            await asyncio.sleep(0.05)


def kill(engine: EmbeddedEngine) -> None:
    engine.process.send_signal(signal.SIGKILL)
    engine.process.wait()


async def test_after_kill_9_a_restart_resumes_from_the_last_autosave(engines) -> None:
    engine, rec = await engines("--autosave-seconds", "1")
    agent = unique_agent("durable")
    before = await trained(rec, agent)
    brain = await all_saved(rec, agent)
    assert brain["SavedAt"] and brain["Step"] == before["Step"]
    answer = await rec.call("Predict", {"Agent": agent, **PROBE})
    kill(engine)  # no clean stop: only what autosave wrote survives

    engine, rec = await engines()
    assert agent in (await rec.status())["SavedBrains"]
    again = await rec.call("Predict", {"Agent": agent, **PROBE})  # its first use resumes it
    assert again["Action"] == answer["Action"]
    assert again["QValues"] == pytest.approx(answer["QValues"], abs=1e-6)
    assert (again["Step"], again["ModelVersion"]) == (answer["Step"], answer["ModelVersion"])
    [resumed] = rec.pending("ReceiveLog")
    assert "resumed from its checkpoint" in resumed["Message"]
    # It goes on learning: its buffer came back with it.
    status = await rec.brain(agent)
    assert status["BufferFill"] == before["BufferFill"]
    rec.pending("ReceivePrediction")  # Predict's
    await rec.learn(transition(agent, PreviousObservations=None, **SMALL))
    assert (await rec.next("ReceiveLoss"))["ModelVersion"] == before["ModelVersion"] + 1


async def test_kill_9_after_calls_since_the_last_save_resumes_exactly_at_that_save(
    engines,
) -> None:
    """The crash promise (docs/BRAINS.md): what came after the last checkpoint is lost, and
    nothing else. Autosave is off, so the last checkpoint is the SaveBrain's, at Step 12."""
    engine, rec = await engines("--autosave-seconds", "0")
    agent = unique_agent("crashed")
    saved = await trained(rec, agent)
    reply = await rec.call("SaveBrain", {"Agent": agent})
    assert "Errors" not in reply, reply
    answer = await rec.call("Predict", {"Agent": agent, **PROBE})
    assert rec.pending("ReceivePrediction") == [answer]
    after = await trained(rec, agent, calls=5)  # learnt after the save, lost by the kill
    assert (saved["Step"], after["Step"]) == (12, 17) and after["Unsaved"], after
    assert after["ModelVersion"] > saved["ModelVersion"]
    kill(engine)

    engine, rec = await engines()
    again = await rec.call("Predict", {"Agent": agent, **PROBE})  # its first use resumes it
    assert (again["Step"], again["ModelVersion"]) == (saved["Step"], saved["ModelVersion"])
    assert again["QValues"] == answer["QValues"] and again["Action"] == answer["Action"]
    status = await rec.brain(agent)
    assert (status["BufferFill"], status["Unsaved"]) == (saved["BufferFill"], False), status
    rec.pending("ReceivePrediction")  # Predict's
    ack = await rec.learn(transition(agent, PreviousObservations=None, **SMALL))
    assert ack["Step"] == saved["Step"] + 1  # the observation remembered at the save


async def test_kill_9_between_autosaves_resumes_at_the_newest_checkpoint(engines, tmp_path) -> None:
    engine, rec = await engines("--autosave-seconds", "1")
    agent = unique_agent("between")
    await trained(rec, agent)
    await all_saved(rec, agent)
    for _ in range(3):  # calls with an autosave due while they run, or not
        await trained(rec, agent, calls=3)
    sent = (await rec.brain(agent))["Step"]
    kill(engine)
    newest = checkpoints.newest(checkpoints.folder_for(tmp_path, agent))
    on_disk = checkpoints.read_meta(newest)["step"]
    assert 12 <= on_disk <= sent == 21

    engine, rec = await engines()
    again = await rec.call("Predict", {"Agent": agent, **PROBE})
    assert again["Step"] == on_disk  # exactly the newest checkpoint: no more, no less


async def test_a_clean_stop_saves_every_brain_that_changed(engines) -> None:
    engine, rec = await engines("--autosave-seconds", "0")
    agents = [unique_agent("stopping") for _ in range(3)]
    steps = {}
    for k, agent in enumerate(agents):
        steps[agent] = (await trained(rec, agent, calls=5 + k))["Step"]
    for agent in agents:
        assert (await rec.brain(agent))["SavedAt"] is None  # no autosave
    assert stop_engine(engine) == 0
    stopped = "".join(engine.output[-20:])
    assert "stopping: 3 brains to save" in stopped

    engine, rec = await engines()
    assert sorted((await rec.status())["SavedBrains"]) == sorted(agents), stopped
    for agent in agents:
        ack = await rec.learn(transition(agent, PreviousObservations=None, **SMALL))
        assert ack["Step"] == steps[agent] + 1  # the remembered observation came back too


async def test_a_clean_stop_refuses_new_calls_and_loses_none_it_acknowledged(
    engines, tmp_path, monkeypatch
) -> None:
    # A game streams on while the engine stops, with a SaveBrain in flight and its training
    # process still starting (held at the gate, so the stop's saves take as long as the test
    # needs): the stop's checkpoint must hold every call acknowledged, and the calls that
    # come during the stop are refused, saying so, not acknowledged and lost.
    gate = TrainerGate(tmp_path, monkeypatch)
    engine, rec = await engines("--autosave-seconds", "0")
    await gate.held()
    agent = unique_agent("streaming")
    for i in range(6):
        acked = (await rec.learn(transition(agent, PreviousObservations="1011" if i else None)))[
            "Step"
        ]
    saving = asyncio.create_task(rec.call("SaveBrain", {"Agent": agent}))
    engine.process.send_signal(signal.SIGTERM)
    async with asyncio.timeout(30):
        while "Errors" not in (ack := await rec.call("CallLearningEngine", transition(agent))):
            acked = ack["Step"]
    assert [e["Field"] for e in ack["Errors"]] == ["(engine)"], ack
    assert "the engine is stopping: nothing of this call was stored" in ack["Message"]
    gate.open()
    await asyncio.gather(saving, return_exceptions=True)
    assert engine.process.wait(30) == 0, "".join(engine.output[-20:])

    engine, rec = await engines()
    ack = await rec.learn(transition(agent))  # a new connection: it says where it starts
    assert ack["Step"] == acked + 1, "".join(engine.output[-20:])


async def test_a_damaged_checkpoint_is_moved_aside_and_the_brain_starts_afresh(
    engines, tmp_path
) -> None:
    engine, rec = await engines()
    agent, other = unique_agent("damaged"), unique_agent("intact")
    await trained(rec, agent, calls=6)
    await trained(rec, other, calls=6)
    for name in (agent, other):
        await rec.call("SaveBrain", {"Agent": name})
    assert stop_engine(engine) == 0
    checkpoint = checkpoints.newest(checkpoints.folder_for(tmp_path, agent))
    answer = checkpoint / checkpoints.ANSWER
    answer.write_bytes(answer.read_bytes()[:-10])  # truncated

    engine, rec = await engines()  # one bad file never keeps the engine from starting
    ack = await rec.learn(transition(agent))
    assert ack["Step"] == 1  # afresh
    [warning] = [log for log in rec.pending("ReceiveLog") if log["Level"] == "warning"]
    assert "did not read" in warning["Message"] and "moved aside" in warning["Message"]
    assert not checkpoint.exists() and list(checkpoint.parent.glob("ckpt-*.aside-*"))
    assert (await rec.learn(transition(other)))["Step"] == 7  # the other one resumed


async def test_a_learner_that_does_not_read_falls_back_to_the_answering_weights(
    engines, tmp_path
) -> None:
    engine, rec = await engines()
    agent = unique_agent("halfdamaged")
    await trained(rec, agent, calls=8)
    await rec.call("SaveBrain", {"Agent": agent})
    answer = await rec.call("Predict", {"Agent": agent, **PROBE})
    assert stop_engine(engine) == 0
    checkpoint = checkpoints.newest(checkpoints.folder_for(tmp_path, agent))
    buffer = checkpoint / checkpoints.BUFFER
    data = bytearray(buffer.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size: only the trainer's read finds it
    buffer.write_bytes(bytes(data))

    engine, rec = await engines()
    # A call that drives the brain (so its client hears of it), in the state PROBE names.
    again = await rec.learn(transition(agent, Observations="0110", ActionSelected=2))
    assert again["QValues"] == pytest.approx(answer["QValues"], abs=1e-6)
    async with asyncio.timeout(30):
        while True:
            warnings = [w for w in rec.pending("ReceiveLog") if w["Level"] == "warning"]
            if warnings:
                break
            await asyncio.sleep(0.05)
    said = warnings[0]["Message"]
    assert "did not read" in said and "holds only the 1 transitions stored since" in said, said
    brain = await rec.brain(agent)
    assert brain["Step"] == 9 and brain["BufferFill"] == 1  # the checkpoint's buffer is lost
    assert list(checkpoint.parent.glob("ckpt-*.aside-*"))


async def test_a_checkpoint_of_another_format_is_refused_and_kept(engines, tmp_path) -> None:
    engine, rec = await engines()
    agent = unique_agent("foreign")
    await trained(rec, agent, calls=3)
    await rec.call("SaveBrain", {"Agent": agent})
    assert stop_engine(engine) == 0
    checkpoint = checkpoints.newest(checkpoints.folder_for(tmp_path, agent))
    meta = json.loads((checkpoint / checkpoints.META).read_text())
    (checkpoint / checkpoints.META).write_text(json.dumps({**meta, "format": 2}))

    engine, rec = await engines()
    error = await rec.refused("CallLearningEngine", transition(agent), "Agent")
    assert "format 2" in error["Errors"][0]["Problem"]
    assert checkpoint.exists()  # not ours to move: a newer engine may read it
    await rec.learn(transition(unique_agent("bystander")))  # the engine serves the rest


async def test_a_restarted_trainer_gets_its_brains_back_from_their_checkpoints(engines) -> None:
    engine, rec = await engines("--autosave-seconds", "0")
    agent = unique_agent("restored")
    before = await trained(rec, agent, calls=10)
    await rec.call("SaveBrain", {"Agent": agent})
    await kill_trainer(rec, until="trains again")
    brain = await rec.brain(agent)
    assert brain["Training"] and brain["BufferFill"] == before["BufferFill"]  # not lost


async def test_a_restore_whose_checkpoint_went_meanwhile_goes_on_from_the_weights(
    engines, tmp_path
) -> None:
    # As a --ray gateway finds when another rotated the checkpoint away: the read fails, but
    # nothing proves the brain's checkpoints damaged. It must learn again, not stay loading.
    engine, rec = await engines("--autosave-seconds", "0")
    agent = unique_agent("gone")
    await trained(rec, agent, calls=10)
    await rec.call("SaveBrain", {"Agent": agent})
    checkpoint = checkpoints.newest(checkpoints.folder_for(tmp_path, agent))
    for file in checkpoint.iterdir():
        file.unlink()
    checkpoint.rmdir()
    await kill_trainer(rec, until="did not read")
    rec.pending("ReceiveLoss")
    for _ in range(4):
        await rec.learn(transition(agent, PreviousObservations=None, **SMALL))
    assert (await rec.next("ReceiveLoss", timeout=RESTART_S))["Agent"] == agent
    assert not list(checkpoint.parent.glob("*.aside-*"))


async def test_after_a_training_process_restart_its_counters_are_those_of_its_weights(
    engines,
) -> None:
    engine, rec = await engines("--autosave-seconds", "0")
    agent = unique_agent("versions")
    await trained(rec, agent, calls=10)
    await rec.call("SaveBrain", {"Agent": agent})
    saved = await rec.brain(agent)
    answer = await rec.call("Predict", {"Agent": agent, **PROBE})
    rec.pending("ReceivePrediction")
    await trained(rec, agent, calls=6)  # rounds the checkpoint does not hold
    assert (await rec.brain(agent))["ModelVersion"] > saved["ModelVersion"]
    await kill_trainer(rec, until="trains again")
    brain = await rec.brain(agent)
    assert (brain["ModelVersion"], brain["TrainStep"]) == (
        saved["ModelVersion"],
        saved["TrainStep"],
    )
    again = await rec.call("Predict", {"Agent": agent, **PROBE})
    assert again["QValues"] == pytest.approx(answer["QValues"], abs=1e-5)
    assert brain["Step"] == 16  # what it was sent stays counted


async def test_a_stray_rebuild_keeps_the_trained_network_for_loadbrain(engines, tmp_path) -> None:
    # One call of another width rebuilds a brain; the next save must not delete the trained
    # network: LoadBrain with Checkpoint "previous-build" brings it back.
    engine, rec = await engines("--autosave-seconds", "0")
    agent = unique_agent("stray")
    error = await rec.refused("LoadBrain", {"Agent": agent, "Checkpoint": "oldest"}, "Checkpoint")
    assert "newest" in error["Errors"][0]["Problem"], error
    trained_one = await trained(rec, agent, calls=10)
    await rec.call("SaveBrain", {"Agent": agent})
    answer = await rec.call("Predict", {"Agent": agent, **PROBE})
    rec.pending("ReceivePrediction")
    refused = await rec.refused(
        "LoadBrain", {"Agent": agent, "Checkpoint": "previous-build"}, "Checkpoint"
    )
    assert "no checkpoint of an earlier network" in refused["Message"], refused
    await rec.learn(transition(agent, Observations="10110", PreviousObservations="01101"))
    await rec.call("SaveBrain", {"Agent": agent})  # of the rebuilt, width-5 network
    loaded = await rec.call("LoadBrain", {"Agent": agent, "Checkpoint": "previous-build"})
    assert "resumed from its checkpoint" in loaded["Message"], loaded
    brain = await rec.brain(agent)
    assert brain["ObservationWidth"] == 4 and brain["Step"] == trained_one["Step"]
    again = await rec.call("Predict", {"Agent": agent, **PROBE})
    assert again["QValues"] == pytest.approx(answer["QValues"], abs=1e-6)
    # It stays the brain across a restart, though no call came since: the stop saves it,
    # where the newest checkpoint on disk was the rebuilt network's.
    assert stop_engine(engine) == 0
    engine, rec = await engines("--autosave-seconds", "0")
    again = await rec.call("Predict", {"Agent": agent, **PROBE})  # resumes it
    assert again.get("QValues") == pytest.approx(answer["QValues"], abs=1e-6), again
    brain = await rec.brain(agent)
    assert brain["ObservationWidth"] == 4 and brain["Step"] == trained_one["Step"]
    # A reset now numbers its network past the rebuilt one's, so nothing of that one (its
    # checkpoint is still on disk) is taken for the reset brain's.
    await rec.call("ResetBrain", {"Agent": agent})
    await rec.call("SaveBrain", {"Agent": agent})
    metas = [checkpoints.read_meta(c) for c in tmp_path.glob("brains/*/ckpt-*[0-9]")]
    newest = max(metas, key=lambda meta: meta["saved_at"])
    assert newest["builds"] == 3, metas  # past 1 (trained) and 2 (rebuilt), though it was 1


@pytest.mark.parametrize("saved_first", [True, False], ids=["after-a-save", "never-saved"])
async def test_a_killed_training_process_loses_no_acknowledged_transition(
    engines, tmp_path, saved_first
) -> None:
    # Its buffer dies with it: the restored learner (from the checkpoint, or from the weights
    # the brain answers with) is sent again every transition no checkpoint holds.
    engine, rec = await engines("--autosave-seconds", "0")
    agent = unique_agent("journal")
    await trained(rec, agent, calls=10)
    if saved_first:
        await rec.call("SaveBrain", {"Agent": agent})
    for _ in range(7):  # acknowledged, in no checkpoint
        await rec.learn(transition(agent, PreviousObservations=None, **SMALL))
    before = await steady(rec, agent, RESTART_S)
    await kill_trainer(rec, until="trains again")
    brain = await rec.brain(agent)
    assert brain["BufferFill"] == before["BufferFill"] == before["Step"] == 17
    await rec.call("SaveBrain", {"Agent": agent})  # what the new learner holds, on disk
    checkpoint = checkpoints.newest(checkpoints.folder_for(tmp_path, agent))
    meta = json.loads((checkpoint / checkpoints.META).read_text())
    assert meta["learner"]["buffer_fill"] == 17


async def test_reset_keeps_the_checkpoint_until_the_next_save(engines, tmp_path) -> None:
    engine, rec = await engines()
    agent = unique_agent("reset")
    await trained(rec, agent, calls=5)
    await rec.call("SaveBrain", {"Agent": agent})
    await rec.call("ResetBrain", {"Agent": agent})
    assert (await rec.brain(agent))["Step"] == 0
    loaded = await rec.call("LoadBrain", {"Agent": agent})  # the checkpoint is still there
    assert "checkpoint" in loaded["Message"] and (await rec.brain(agent))["Step"] == 5
    await rec.call("DeleteBrain", {"Agent": agent})
    assert not checkpoints.folder_for(tmp_path, agent).exists()
    assert await rec.brain(agent) is None


def test_agent_names_map_to_their_own_folders(tmp_path) -> None:
    folders = {checkpoints.folder_for(tmp_path, n) for n in ("Guard", "guard", "GUARD")}
    assert len(folders) == 3 and all(f.parent == Path(tmp_path) / "brains" for f in folders)
