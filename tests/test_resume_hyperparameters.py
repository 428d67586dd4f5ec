"""A brain resumes under the hyperparameters it was trained with (issue 25): what a checkpoint
holds comes back equal, whatever rules a client's message met on the way in; a limit lowered
since is a refusal that keeps the checkpoint, and so is a key a newer engine version wrote; only
values no brain has are damage."""

import json

import annotated_types
import pytest
from harness import Recorder, stop_engine, transition, unique_agent
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

# engines: the fixture of engines restarted on one state folder, used here as a parameter.
from test_persistence import PROBE, SMALL, engines  # noqa: F401

from protocol.hyperparameters import (
    DEFAULT_HYPERPARAMETERS,
    NEUROSTUDIO_PROFILE,
    Algorithm,
    Hyperparameters,
    NewerCheckpoint,
    OverLimits,
    limit_of,
    owner_of,
    resolve_hyperparameters,
    stored_hyperparameters,
)
from protocol.limits import Limits
from protocol.wire import ProtocolError
from server.storage import checkpoints

LIMITS = Limits()
ROUND_S = 60.0
FIELDS = Hyperparameters.model_fields


def made(given: dict, limits: Limits = LIMITS) -> Hyperparameters:
    """A brain's hyperparameters as a client's first message makes them."""
    return resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, given, limits)


def written(hp: Hyperparameters) -> dict:
    """What a checkpoint holds of them: ``to_wire()`` through JSON (server/brains/brain.py's
    meta)."""
    return json.loads(json.dumps(hp.to_wire()))


# -- what a checkpoint holds comes back equal ---------------------------------------------------


def test_a_brain_made_with_tau_0_is_stored_with_double_dqn_and_resumes_so() -> None:
    hp = made({"Tau": 0.0})
    assert (hp.tau, hp.target_update, hp.double_dqn) == (0.0, 0, True)  # plain DQN, documented
    # Resent as a client's message, those values meet the rule about what a message asks:
    # what today's resume did, moving the checkpoint aside.
    with pytest.raises(ProtocolError) as refused:
        resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, hp.to_message(), LIMITS)
    assert [p.field for p in refused.value.problems] == ["DoubleDqn"]
    assert stored_hyperparameters(written(hp), LIMITS) == hp


@pytest.mark.parametrize(
    "given",
    [
        {"Tau": 0.0},
        {"Tau": 0.0, "TargetUpdate": 0},
        {"DoubleDqn": True, "TargetUpdate": 100, "Tau": 0.0},  # hard copies: then none asked
        NEUROSTUDIO_PROFILE,
        {"ObsResize": [84, 84], "ObsGrayscale": True, "FrameStack": 4, "Core": "cnn"},
        {"BufferSize": 32, "BatchSize": 32},  # the buffer holds exactly one batch
        {"BufferSize": LIMITS.max_buffer_size, "Layers": LIMITS.max_layers},
    ],
    ids=repr,
)
def test_what_a_client_made_comes_back_equal(given: dict) -> None:
    hp = made(given)
    assert stored_hyperparameters(written(hp), LIMITS) == hp


@pytest.mark.parametrize("algorithm", list(Algorithm))
def test_every_limited_value_at_its_limit_comes_back_equal(algorithm: Algorithm) -> None:
    at_limits = {
        field.alias: getattr(LIMITS, limit)
        for name, field in FIELDS.items()
        if (limit := limit_of(name)) and owner_of(name) in (None, algorithm)
    }
    hp = made({"Algorithm": algorithm.value, **at_limits})
    assert stored_hyperparameters(written(hp), LIMITS) == hp


def _candidates(name: str) -> list:
    """Values a client may send for field ``name``: its default and its bounds (from the
    model's own metadata, so a new field is covered without this test changing)."""
    field = FIELDS[name]
    default = field.default
    if isinstance(default, bool):
        return [True, False]
    if name == "obs_resize":
        return [None, [1, 1], [10, 10], [84, 84]]
    if hasattr(field.annotation, "__members__"):  # an enum
        return [member.value for member in field.annotation]
    values = [default]
    for bound in field.metadata:
        if isinstance(bound, annotated_types.Ge):
            values.append(bound.ge)
        elif isinstance(bound, annotated_types.Le):
            values.append(bound.le)
        elif isinstance(bound, annotated_types.Gt):
            values.append(bound.gt + (1 if isinstance(default, int) else 1e-6))
    if limit := limit_of(name):
        values.append(getattr(LIMITS, limit))
    values.append(default * 3 if default else 7)
    return values


MESSAGE = st.fixed_dictionaries(
    {}, optional={field.alias: st.sampled_from(_candidates(name)) for name, field in FIELDS.items()}
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(st.lists(MESSAGE, min_size=1, max_size=3))
def test_whatever_messages_made_a_brain_its_checkpoint_gives_it_back(messages: list) -> None:
    """Every Hyperparameters the client path can arrive at, over a few messages, round-trips:
    the rules about what a message asks are never applied to what they resolved to."""
    hp = DEFAULT_HYPERPARAMETERS
    accepted = 0
    for message in messages:
        try:
            hp = resolve_hyperparameters(hp, message, LIMITS)
        except ProtocolError:
            continue  # refused: the brain keeps its values, as the engine does
        accepted += 1
    assume(accepted)
    assert stored_hyperparameters(written(hp), LIMITS) == hp


def test_a_checkpoint_older_than_a_key_takes_that_keys_default() -> None:
    hp = made({"Tau": 0.0})
    older = {key: value for key, value in written(hp).items() if key != "NStepCut"}
    assert stored_hyperparameters(older, LIMITS) == hp  # NStepCut's default, as before


# -- a limit lowered since: refused, the checkpoint kept --------------------------------------


@pytest.mark.parametrize(
    "name", [name for name in FIELDS if limit_of(name)], ids=lambda name: FIELDS[name].alias
)
def test_a_value_above_a_lowered_limit_names_the_flag_and_the_value_that_loads_it(
    name: str,
) -> None:
    limit = limit_of(name)
    trained_with = getattr(LIMITS, limit)
    algorithm = {"Algorithm": (owner_of(name) or Algorithm.DQN).value}
    if name == "mini_batch_size":  # a rollout holds at least a minibatch
        algorithm["RolloutSteps"] = LIMITS.max_buffer_size
    hp = made({**algorithm, FIELDS[name].alias: trained_with})
    lowered = Limits(**{limit: trained_with - 1})
    with pytest.raises(OverLimits) as caught:
        stored_hyperparameters(written(hp), lowered)
    flag = "--" + limit.replace("_", "-")
    error = caught.value
    key = FIELDS[name].alias
    assert key in [p.field for p in error.problems]
    said = error.message
    assert f"{key} {trained_with} ({flag} is {getattr(lowered, limit)})" in said, said
    assert "checkpoint is kept" in said and f"{flag} {trained_with}" in said, said
    assert error.needed[flag] == trained_with
    # The client's own message of that value is still a plain refusal of what it asked.
    with pytest.raises(ProtocolError) as client:
        made({**algorithm, key: trained_with}, lowered)
    assert not isinstance(client.value, OverLimits)


def test_an_image_size_above_a_lowered_pixel_limit_names_the_pixels_that_load_it() -> None:
    hp = made({"ObsResize": [84, 84]})
    with pytest.raises(OverLimits) as caught:
        stored_hyperparameters(written(hp), Limits(max_image_pixels=4096))
    said = caught.value.message
    assert "ObsResize 84 x 84 pixels (--max-image-pixels is 4096)" in said, said
    assert "--max-image-pixels 7056" in said, said
    assert caught.value.needed == {"--max-image-pixels": 7056}


def test_every_value_above_its_limit_is_named_at_once() -> None:
    hp = made({"BufferSize": 5000, "Layers": 6})
    with pytest.raises(OverLimits) as caught:
        stored_hyperparameters(written(hp), Limits(max_buffer_size=1000, max_layers=4))
    assert {p.field for p in caught.value.problems} == {"BufferSize", "Layers"}
    assert caught.value.needed == {"--max-buffer-size": 5000, "--max-layers": 6}


# -- a newer engine's checkpoint: refused, the checkpoint kept --------------------------------


def test_a_key_a_newer_engine_wrote_is_refused_naming_it_and_keeping_the_checkpoint() -> None:
    """Fails before this change: the unknown key failed validation, a plain ProtocolError,
    which the registry takes for damage and moves the checkpoint aside."""
    values = {**written(made({"Tau": 0.0})), "Wisdom": 3}
    with pytest.raises(NewerCheckpoint) as caught:
        stored_hyperparameters(values, LIMITS)
    error = caught.value
    assert isinstance(error, OverLimits)  # the registry's "refuse, keep the checkpoint"
    assert error.unknown == ["Wisdom"] and error.needed == {}
    assert [p.field for p in error.problems] == ["Wisdom"]
    said = error.message
    assert "Wisdom" in said and "newer engine version" in said, said
    assert "checkpoint is kept" in said and "upgrade the engine" in said, said


def test_every_unknown_key_is_named_and_the_other_values_are_not_called_damage() -> None:
    # A newer engine may have widened a known key's range too: not damage either.
    values = {**written(made({})), "Wisdom": 3, "Gamma": 1.5, "CuriosityBonus": 0.1}
    with pytest.raises(NewerCheckpoint) as caught:
        stored_hyperparameters(values, LIMITS)
    assert caught.value.unknown == ["Wisdom", "CuriosityBonus"]
    assert "Wisdom, CuriosityBonus" in caught.value.message


def test_a_known_key_by_its_python_name_is_not_unknown() -> None:
    values = {key: value for key, value in written(made({})).items() if key != "Gamma"}
    assert stored_hyperparameters({**values, "gamma": 0.5}, LIMITS).gamma == 0.5


# -- damage: values no brain of this engine has ------------------------------------------------


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"Gamma": "high"}, "Gamma"),  # a wrong type
        ({"Gamma": 1.5}, "Gamma"),  # out of the model's own range
        ({"BatchSize": 0}, "BatchSize"),
        ({"Activation": "sigmoid"}, "Activation"),
        ({"ObsResize": [84]}, "ObsResize"),
        ({"Tau": float("nan")}, "Tau"),
        ({"BufferSize": 16, "BatchSize": 32}, "BufferSize"),  # a rule between keys
    ],
    ids=repr,
)
def test_values_no_brain_has_are_damage_naming_the_field(change: dict, field: str) -> None:
    values = {**written(made({"Tau": 0.0})), **change}
    with pytest.raises(ProtocolError) as caught:
        stored_hyperparameters(values, LIMITS)
    assert not isinstance(caught.value, OverLimits)
    assert field in [p.field for p in caught.value.problems]
    assert field in caught.value.message  # what the registry's "moved aside" note says


def test_damage_is_damage_even_where_a_limit_was_lowered_too() -> None:
    values = {**written(made({"BufferSize": 5000})), "Gamma": -1}
    with pytest.raises(ProtocolError) as caught:
        stored_hyperparameters(values, Limits(max_buffer_size=1000))
    assert not isinstance(caught.value, OverLimits)


@pytest.mark.parametrize("values", [None, [], "Tau 0", 3])
def test_hyperparameters_that_are_not_an_object_are_damage(values) -> None:
    with pytest.raises(ProtocolError) as caught:
        stored_hyperparameters(values, LIMITS)
    assert not isinstance(caught.value, OverLimits)


# -- end to end: a real engine restarted on one state folder ----------------------------------


async def trained(rec: Recorder, agent: str, calls: int, **keys) -> dict:
    """``calls`` transitions of the harness's small brain with ``keys``, in lockstep with its
    rounds (so none is left running at a save); the last ack."""
    for i in range(calls):
        previous = "1011" if i == 0 else None
        ack = await rec.learn(transition(agent, PreviousObservations=previous, **SMALL, **keys))
        if ack["PendingRounds"]:
            # Generous: the first round waits for the training process to start, on a machine
            # shared with other test runs.
            await rec.next("ReceiveLoss", timeout=ROUND_S)
    return ack


async def test_a_brain_made_with_tau_0_resumes_after_a_restart(
    engines,  # noqa: F811
    tmp_path,
) -> None:
    """Fails on the registry before issue 25: the resume resent the stored values as a
    client's message, DoubleDqn's rule fired and the checkpoint was moved aside."""
    engine, rec = await engines("--autosave-seconds", "0")
    agent = unique_agent("plaindqn")
    await trained(rec, agent, 6, Tau=0.0)
    reply = await rec.call("SaveBrain", {"Agent": agent})
    assert "Errors" not in reply, reply
    answer = await rec.call("Predict", {"Agent": agent, **PROBE})
    assert answer["ModelVersion"] > 0, answer  # trained as plain DQN
    assert stop_engine(engine) == 0
    checkpoint = checkpoints.newest(checkpoints.folder_for(tmp_path, agent))
    assert checkpoints.read_meta(checkpoint)["hyperparameters"]["DoubleDqn"] is True

    engine, rec = await engines()
    again = await rec.call("Predict", {"Agent": agent, **PROBE})  # its first use resumes it
    assert "Errors" not in again, again
    assert (again["Step"], again["ModelVersion"]) == (answer["Step"], answer["ModelVersion"])
    assert again["QValues"] == pytest.approx(answer["QValues"], abs=1e-6)
    rec.pending("ReceivePrediction")  # Predict's
    ack = await rec.learn(transition(agent, PreviousObservations=None, Tau=0.0, **SMALL))
    assert ack["Step"] == answer["Step"] + 1 == 7  # it goes on from the six before
    logs = [log["Message"] for log in rec.pending("ReceiveLog")]
    assert any("resumed from its checkpoint" in m for m in logs), logs
    assert not any("moved aside" in m for m in logs), logs
    assert checkpoint.exists()


async def test_a_limit_lowered_since_refuses_the_brain_and_keeps_its_checkpoint(
    engines,  # noqa: F811
    tmp_path,
) -> None:
    """BufferSize 200 (the harness's) trained, then an engine started with --max-buffer-size
    100: the brain is refused, naming the flag and the value that loads it, and the checkpoint
    stays; the engine started as before resumes it. Fails before issue 25: moved aside."""
    engine, rec = await engines("--autosave-seconds", "0")
    agent = unique_agent("bigbuffer")
    before = await trained(rec, agent, 6)
    reply = await rec.call("SaveBrain", {"Agent": agent})
    assert "Errors" not in reply, reply
    assert stop_engine(engine) == 0
    checkpoint = checkpoints.newest(checkpoints.folder_for(tmp_path, agent))

    engine, rec = await engines("--max-buffer-size", "100")
    # A Predict carries no hyperparameters: only the checkpoint's can be above the limit.
    error = await rec.refused("Predict", {"Agent": agent, **PROBE})
    said = " ".join([error["Message"], *(e["Problem"] for e in error["Errors"])])
    assert "--max-buffer-size 200" in said and "kept" in said, said
    assert checkpoint.exists()
    assert not list(checkpoint.parent.glob("ckpt-*.aside-*"))
    assert stop_engine(engine) == 0

    engine, rec = await engines()
    again = await rec.call("Predict", {"Agent": agent, **PROBE})
    assert "Errors" not in again, again
    assert again["Step"] == before["Step"]


async def test_a_checkpoint_of_a_newer_engine_is_refused_and_kept(
    engines,  # noqa: F811
    tmp_path,
) -> None:
    """A checkpoint whose hyperparameters hold a key this engine does not know, as a newer
    engine version writes it: a call to the brain is refused naming the key and the upgrade,
    and the checkpoint stays, untouched. Fails before this change: moved aside as damage."""
    engine, rec = await engines("--autosave-seconds", "0")
    agent = unique_agent("newer")
    await trained(rec, agent, 6)
    reply = await rec.call("SaveBrain", {"Agent": agent})
    assert "Errors" not in reply, reply
    assert stop_engine(engine) == 0
    checkpoint = checkpoints.newest(checkpoints.folder_for(tmp_path, agent))
    meta_file = checkpoint / checkpoints.META
    # meta.json carries no checksum of itself (it holds the other files' sizes and CRC-32s):
    # a newer engine writes just this, its files unchanged.
    meta = json.loads(meta_file.read_text())
    meta["hyperparameters"]["Wisdom"] = 3
    meta_file.write_text(json.dumps(meta))
    written_by_newer = meta_file.read_bytes()

    engine, rec = await engines()
    error = await rec.refused("Predict", {"Agent": agent, **PROBE})  # its first use resumes it
    said = " ".join([error["Message"], *(e["Problem"] for e in error["Errors"])])
    assert "Wisdom" in said and "newer engine version" in said, said
    assert "checkpoint is kept" in said and "upgrade the engine" in said, said
    logs = [log["Message"] for log in rec.pending("ReceiveLog")]
    assert not any("moved aside" in m for m in logs), logs
    assert checkpoints.newest(checkpoints.folder_for(tmp_path, agent)) == checkpoint
    assert meta_file.read_bytes() == written_by_newer
    assert not list(checkpoint.parent.glob("ckpt-*.aside-*"))
