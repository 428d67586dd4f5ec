"""docs/UNREAL.md cannot drift: its fields, events and quoted errors are the engine's own.

The guide marks each table it makes a promise with (``<!-- fields: Model -->``, ``<!-- events:
send|receive -->``); these tests read those tables and check them against the protocol
models, and send the payloads its troubleshooting table quotes to a real engine.
"""

import enum
import re
import types
import typing
from pathlib import Path

import pytest

from clients.match_to_sample_demo import blueprint_hyperparameters
from protocol import events, inbound, outbound
from protocol.hyperparameters import Hyperparameters

GUIDE = (Path(__file__).parents[1] / "docs" / "UNREAL.md").read_text()

# The model behind each marked table (CallLearningEngine's struct holds hyperparameters too).
MODELS = {
    "CallLearningEngine": (inbound.CallLearningEngine, Hyperparameters),
    "CameraCall": (inbound.CallLearningEngine, Hyperparameters),
    "DrivingCall": (inbound.CallLearningEngine, Hyperparameters),
    "TeachingCall": (inbound.CallLearningEngine, Hyperparameters),
    "Predict": (inbound.Predict,),
    "SaveBrain": (inbound.AgentRequest,),
    "ReceivePrediction": (outbound.Prediction,),
    "ReceiveLoss": (outbound.Loss,),
    "ReceiveError": (outbound.ErrorReply,),
}
# Blueprint types, by the Python annotation's start.
BLUEPRINT_TYPES = {"str": "String", "int": "Integer", "float": "Float", "bool": "Boolean"}
RECEIVED = {getattr(events, name) for name in dir(events) if name.startswith("RECEIVE_")}


def marked_tables(kind: str) -> dict[str, list[list[str]]]:
    """Each ``<!-- kind: name -->`` table's body rows, as lists of cells."""
    tables = {}
    for match in re.finditer(rf"<!-- {kind}: (\w+) -->\n((?:\|.*\n)+)", GUIDE):
        rows = [
            [cell.strip() for cell in line.strip().strip("|").split("|")]
            for line in match.group(2).splitlines()[2:]  # past the header and its rule
        ]
        tables[match.group(1)] = rows
    return tables


def unquoted(cell: str) -> str:
    assert cell.startswith("`") and cell.endswith("`"), cell
    return cell.strip("`")


def annotation_of(models: tuple, key: str) -> str:
    for model in models:
        for wire, field in zip(model.wire_keys(), model.model_fields.values(), strict=True):
            if wire == key:
                annotation = _unwrapped(field.annotation)
                if isinstance(annotation, type) and issubclass(annotation, enum.Enum):
                    return "str"  # an enum's values, as text
                return str(getattr(annotation, "__name__", annotation))
    raise AssertionError(f"{key} is not a key of {[m.__name__ for m in models]}")


def _unwrapped(annotation):
    """``X`` of ``X | None`` and of ``Annotated[X, ...]``: what a blueprint field holds."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType) and len(args) == 1:
        annotation = args[0]
    if typing.get_origin(annotation) is typing.Annotated:
        annotation = typing.get_args(annotation)[0]
    return annotation


def test_every_marked_field_table_is_checked() -> None:
    assert set(marked_tables("fields")) == set(MODELS)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_every_field_in_the_guide_is_a_key_of_its_payload_with_its_blueprint_type(name) -> None:
    for row in marked_tables("fields")[name]:
        key, kind = unquoted(row[0]), row[1]
        assert "_" not in key, f"{key}: the plugin would trim it at the underscore"
        annotation = annotation_of(MODELS[name], key)
        expected = next(
            (bp for py, bp in BLUEPRINT_TYPES.items() if annotation.startswith(py)), "Array"
        )
        if "bytes" in annotation and kind == "Array of Byte":
            continue  # an image observation: the struct's binary field
        if "tuple[float" in annotation and kind == "Array of Float":
            continue  # Observations as numbers, where its type also takes a digit string
        if expected == "Array":
            assert kind.startswith("Array"), (key, annotation, kind)
        else:
            assert kind == expected, (key, annotation, kind)


def test_the_struct_has_every_required_field_and_nothing_the_engine_would_warn_of() -> None:
    keys = {unquoted(row[0]) for row in marked_tables("fields")["CallLearningEngine"]}
    model = inbound.CallLearningEngine
    required = {
        wire
        for wire, field in zip(model.wire_keys(), model.model_fields.values(), strict=True)
        if field.is_required()
    }
    assert required <= keys, required - keys
    assert keys <= set(model.wire_keys()) | set(Hyperparameters.wire_keys())


def test_the_struct_values_for_match_to_sample_are_what_the_demo_sends() -> None:
    sent = blueprint_hyperparameters().to_wire()
    for row in marked_tables("fields")["CallLearningEngine"]:
        key = unquoted(row[0])
        if key in sent:
            assert float(row[3]) == float(sent[key]), (key, row[3], sent[key])


def test_the_guide_binds_and_emits_only_real_events() -> None:
    tables = marked_tables("events")
    received = {unquoted(row[0]) for row in tables["receive"]}
    sent = {unquoted(row[0]) for row in tables["send"]}
    assert received <= RECEIVED and sent <= set(events.INBOUND_EVENTS)
    # A blueprint needs at least these bound: the answer, the log, the loss and the errors.
    assert {"ReceivePrediction", "ReceiveLoss", "ReceiveLog", "ReceiveError"} <= received
    # And any event named anywhere in the guide exists.
    named = set(re.findall(r"`((?:Receive|Call|Get|Save|Load|Reset|Delete)[A-Z]\w*)`", GUIDE))
    assert named <= RECEIVED | set(events.INBOUND_EVENTS), named


# What the troubleshooting table quotes, and a payload that earns each.
def bad_calls(agent: str) -> dict[str, dict]:
    good = {
        "Agent": agent,
        "LastAction": 0,
        "ActionSelected": 1,
        "Reward": 0,
        "Observations": "1011",
        "PreviousObservations": "1011",
        "MaxActions": 8,
    }
    return {
        "ActionSelected: is required: the action just taken, 1..MaxActions 8": {
            k: v for k, v in good.items() if k != "ActionSelected"
        },
        "Observations: must be a string of digits": {**good, "Observations": "10 1"},
        "ActionSelected: 9 is above MaxActions 8": {**good, "ActionSelected": 9},
    }


async def test_the_errors_the_guide_quotes_are_what_the_engine_answers(rec, agent) -> None:
    quoted = set(re.findall(r"`ReceiveError`: `([^`]+)`", GUIDE))
    calls = bad_calls(agent)
    assert quoted == set(calls)
    missing = "ActionSelected: is required: the action just taken, 1..MaxActions 8"
    await rec.learn({**calls[missing], "ActionSelected": 1})
    for text, payload in calls.items():
        field, problem = text.split(": ", 1)
        error = await rec.refused("CallLearningEngine", payload, field)
        said = next(e["Problem"] for e in error["Errors"] if e["Field"] == field)
        assert said.startswith(problem), (text, said)
