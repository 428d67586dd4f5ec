"""Client-to-engine payloads, and the one function that turns raw payloads into them."""

import functools
import json
import math
from dataclasses import dataclass
from typing import Annotated, Any

from pydantic import Field, StringConstraints, ValidationError, field_validator

from protocol import codec
from protocol.hyperparameters import HYPERPARAMETER_KEYS, Hyperparameters, ObsEncoding
from protocol.keys import MAX_KEY_LENGTH, key_index, normalise_key, shown_key
from protocol.limits import Limits
from protocol.wire import FieldProblem, ProtocolError, WireModel, protocol_error_from

AgentName = Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9 _.\-]{1,64}$")]
DEFAULT_AGENT = "default"

# A digit string ("1011", NeuroStudio's form) or a tuple of finite numbers.
Observation = str | tuple[float, ...]

# Python floats hold integers up to ~1e308: the reduced encoding's int(digits) must fit.
MAX_REDUCED_DIGITS = 300
# Networks train in float32 (max ~3.4e38) and square their errors: far larger inputs or
# rewards overflow to infinity. Anything this large is a bug or wants scaling anyway.
MAX_MAGNITUDE = 1e9


def _parse_observation(value: Any) -> Observation:
    problem = 'must be a string of digits (like "1011") or a non-empty list of numbers'
    if isinstance(value, str):
        digits = value.strip()
        if digits and digits.isascii() and digits.isdigit():
            return digits
        raise ValueError(problem)
    if isinstance(value, (list, tuple)) and value:
        numbers = []
        for item in value:
            if isinstance(item, bool):
                raise ValueError(problem)
            try:
                number = float(item)
            except (TypeError, ValueError):
                raise ValueError(problem) from None
            if not math.isfinite(number):
                raise ValueError("every number must be finite (no NaN or infinity)")
            if abs(number) > MAX_MAGNITUDE:
                raise ValueError(
                    f"every number must be within -{MAX_MAGNITUDE:g}..{MAX_MAGNITUDE:g}"
                )
            numbers.append(number)
        return tuple(numbers)
    raise ValueError(problem)


class CallLearningEngine(WireModel):
    """One transition of NeuroStudio's CallLearningEngine blueprint (hyperparameters apart)."""

    agent: AgentName = Field(DEFAULT_AGENT, description="the brain this transition trains")
    last_action: int = Field(0, ge=0, description="action before ActionSelected; 0 = none yet")
    action_selected: int = Field(ge=1, description="the action just taken, 1..MaxActions")
    reward: float = Field(
        ge=-MAX_MAGNITUDE,
        le=MAX_MAGNITUDE,
        description="reward earned by ActionSelected (finite; best scaled to about -1..1)",
    )
    done: bool = Field(False, description="the episode ended with this action (no bootstrap)")
    truncated: bool = Field(False, description="cut by a time limit (bootstrap, then afresh)")
    observations: Observation = Field(description="what the agent observes after the action")
    previous_observations: Observation | None = Field(
        None,
        description="what it observed before; if omitted, the agent's last Observations, and "
        "after Done or Truncated (or on the first call) the call starts an episode: nothing "
        "is stored for it",
    )

    _observations = field_validator("observations", "previous_observations", mode="before")(
        lambda value: None if value is None else _parse_observation(value)
    )


class Predict(WireModel):
    """Ask for the best action in a state, without learning."""

    agent: AgentName = DEFAULT_AGENT
    observations: Observation
    last_action: int = Field(0, ge=0)

    _observations = field_validator("observations", mode="before")(_parse_observation)


class AgentRequest(WireModel):
    """SaveBrain, LoadBrain, ResetBrain and DeleteBrain: which brain."""

    agent: AgentName = DEFAULT_AGENT


class WatchRequest(WireModel):
    """WatchDashboard: no keys."""


class GetStatus(WireModel):
    """Status of the engine, or of one brain when ``Agent`` is given."""

    agent: AgentName | None = None


@dataclass(frozen=True)
class Decoded:
    """A validated payload, the hyperparameter keys it carried, and the keys nobody knows
    (each as ``shown_key`` gives it: bounded in length)."""

    message: WireModel
    hyperparameters: dict[str, Any]
    unknown_keys: tuple[str, ...]


_HYPERPARAMETER_INDEX = key_index(HYPERPARAMETER_KEYS)


@functools.cache
def _keys_of(model: type[WireModel]) -> dict[str, str]:
    return key_index(model.wire_keys())


def decode(model: type[WireModel], payload: Any, limits: Limits) -> Decoded:
    """Validate a raw event payload into ``model``. Raises ProtocolError naming each bad field.

    Accepts a dict or a JSON string holding one; keys in any of the spellings of
    ``protocol.keys``. CallLearningEngine's hyperparameter keys are returned apart, raw, for
    ``resolve_hyperparameters`` to check against the brain's current values.
    """
    payload = _as_object(payload, limits)
    index = _keys_of(model)
    takes_hyperparameters = model is CallLearningEngine
    fields: dict[str, Any] = {}
    hyperparameters: dict[str, Any] = {}
    unknown: list[str] = []
    problems: list[FieldProblem] = []
    for key, value in payload.items():
        if not isinstance(key, str) or len(key) > MAX_KEY_LENGTH:
            unknown.append(shown_key(key))
            continue
        norm = normalise_key(key)
        if norm in index:
            target, canonical = fields, index[norm]
        elif takes_hyperparameters and norm in _HYPERPARAMETER_INDEX:
            target, canonical = hyperparameters, _HYPERPARAMETER_INDEX[norm]
        else:
            unknown.append(shown_key(key))
            continue
        if canonical in target:
            problems.append(FieldProblem(field=canonical, problem="given twice (as two spellings)"))
        target[canonical] = value
    try:
        message = model.model_validate(fields)
    except ValidationError as error:
        problems.extend(protocol_error_from(error, "").problems)
    if problems:
        names = ", ".join(p.field for p in problems)
        raise ProtocolError(f"bad {model.__name__} payload: {names}", problems)
    return Decoded(message, hyperparameters, tuple(unknown))


def _as_object(payload: Any, limits: Limits) -> dict:
    if payload is None:
        return {}
    try:
        size = len(payload.encode()) if isinstance(payload, str) else codec.encoded_size(payload)
    except (TypeError, ValueError):
        raise ProtocolError.single("(payload)", "is not JSON") from None
    if size > limits.max_payload_bytes:
        raise ProtocolError.single(
            "(payload)", f"{size} bytes is above this engine's limit of {limits.max_payload_bytes}"
        )
    if isinstance(payload, str):
        try:
            payload = codec.loads(payload)
        except json.JSONDecodeError as error:
            raise ProtocolError.single(
                "(payload)", f"is a string but not a JSON object: {error.msg} at {error.pos}"
            ) from None
        except ValueError as error:
            raise ProtocolError.single("(payload)", f"is a string but not JSON: {error}") from None
    if not isinstance(payload, dict):
        raise ProtocolError.single(
            "(payload)", f"must be a JSON object (or a string holding one), not {_kind(payload)}"
        )
    return payload


def _kind(value: Any) -> str:
    return {list: "a list", int: "a number", float: "a number", bool: "a boolean"}.get(
        type(value), type(value).__name__
    )


def resolve_previous(
    call: CallLearningEngine,
    hp: Hyperparameters,
    limits: Limits,
    remembered: Observation | None,
) -> Observation | None:
    """Validate a CallLearningEngine under the hyperparameters that will apply to it, and
    return its effective old observation: the one sent, else the ``remembered`` last
    Observations of the agent. None: the call starts an episode (protocol 1.1: nothing sent,
    nothing remembered), and no transition is stored for it.

    Every check that needs the brain is here, so that nothing is changed by a call that any
    of them refuses. Raises ProtocolError naming every bad field.
    """
    problems = _action_problems(call, hp)
    problems += _observation_problems("Observations", call.observations, hp, limits)
    previous = call.previous_observations
    if previous is not None:
        problems += _observation_problems("PreviousObservations", previous, hp, limits)
        mismatch = _shape_mismatch(previous, call.observations, hp)
    elif remembered is not None:
        # The remembered observation was valid under the brain's old hyperparameters; this
        # call's may read it differently (another ObsReducer or ObsEncoding).
        checks = _observation_problems("PreviousObservations", remembered, hp, limits)
        mismatch = _shape_mismatch(remembered, call.observations, hp)
        problems += [
            FieldProblem(
                field=p.field,
                problem=f"was omitted, and the remembered last observation {p.problem}",
            )
            for p in checks
        ]
        if mismatch:
            mismatch = f"was omitted, and the remembered last observation {mismatch}"
        previous = remembered
    else:
        mismatch = None
    if mismatch:
        problems.append(FieldProblem(field="PreviousObservations", problem=mismatch))
    _raise_if(problems, call)
    return previous


def check_predict(request: Predict, hp: Hyperparameters, limits: Limits) -> None:
    """A Predict's checks that need the brain: its action key and its observation."""
    problems = _action_problems(request, hp)
    problems += _observation_problems("Observations", request.observations, hp, limits)
    _raise_if(problems, request)


def _raise_if(problems: list[FieldProblem], message: WireModel) -> None:
    if problems:
        names = ", ".join(p.field for p in problems)
        raise ProtocolError(f"bad {type(message).__name__} payload: {names}", problems)


def _action_problems(call: CallLearningEngine | Predict, hp: Hyperparameters) -> list:
    actions = [("LastAction", call.last_action)]
    if isinstance(call, CallLearningEngine):
        actions.append(("ActionSelected", call.action_selected))
    return [
        FieldProblem(
            field=key,
            problem=f"{value} is above MaxActions {hp.max_actions} (keys are 1..MaxActions)",
        )
        for key, value in actions
        if value > hp.max_actions
    ]


def _observation_problems(
    field: str, obs: Observation, hp: Hyperparameters, limits: Limits
) -> list[FieldProblem]:
    problem = _size_problem(obs, hp, limits)
    return [FieldProblem(field=field, problem=problem)] if problem else []


def _size_problem(obs: Observation, hp: Hyperparameters, limits: Limits) -> str | None:
    if len(obs) > limits.max_observation_length:
        return (
            f"has {len(obs)} entries, above this engine's limit of {limits.max_observation_length}"
        )
    if not (isinstance(obs, str) and hp.obs_encoding is ObsEncoding.REDUCED):
        return None
    if len(obs) > MAX_REDUCED_DIGITS:
        return (
            f"has {len(obs)} digits; the reduced encoding reads at most "
            f'{MAX_REDUCED_DIGITS} (use ObsEncoding "digits")'
        )
    if int(obs) / hp.obs_reducer > MAX_MAGNITUDE:
        return (
            f"int(Observations) / ObsReducer is above {MAX_MAGNITUDE:g}: "
            "raise ObsReducer (NeuroStudio used 10 to the number of digits)"
        )
    return None


def _shape_mismatch(old: Observation, new: Observation, hp: Hyperparameters) -> str | None:
    if isinstance(old, str) != isinstance(new, str):
        return "must have the same form as Observations (both digit strings or both lists)"
    if isinstance(new, str) and hp.obs_encoding is ObsEncoding.REDUCED:
        return None
    if len(old) != len(new):
        return f"has {len(old)} entries but Observations has {len(new)}: they must match"
    return None
