"""Client-to-engine payloads, and the one function that turns raw payloads into them."""

import binascii
import functools
import json
import math
import operator
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from pydantic import (
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic.alias_generators import to_pascal

from protocol import codec
from protocol.hyperparameters import HYPERPARAMETER_KEYS, Hyperparameters, ObsEncoding
from protocol.keys import (
    MAX_KEY_LENGTH,
    auth_problem,
    key_index,
    normalise_key,
    shown_key,
    value_of,
)
from protocol.limits import Limits
from protocol.wire import (
    FieldProblem,
    ProtocolError,
    WireModel,
    named_string,
    protocol_error_from,
)

AgentName = named_string(
    r"^[A-Za-z0-9 _.\-]{1,64}$", "1-64 letters, digits, spaces, '_', '.' or '-'"
)
DEFAULT_AGENT = "default"
# Which NPC of a brain a call is about (protocol 1.2): printable text, so a game can name its
# NPCs as it likes ("Guard 3", "car#2"); absent, the connection's id.
InstanceName = named_string(
    r"^[^\x00-\x1f\x7f]{1,64}$", "1-64 characters, none of them a control character"
)
INSTANCE_HELP = (
    "which NPC of the brain this is (1-64 printable characters); absent: the connection's id. "
    "Each instance has its own remembered observation, episode and frame stack"
)

# A digit string ("1011", NeuroStudio's form) or a tuple of finite numbers; with ObsFormat,
# an image's bytes (protocol 1.1), decoded into a frame by the engine (server/brains/images.py).
Observation = str | tuple[float, ...] | bytes

MAX_IMAGE_CHANNELS = 16  # raw frames: RGB(A), or the planes of a MinAtar-style grid


class ObsFormat(StrEnum):
    """What an image observation's bytes are (protocol 1.1)."""

    PNG = "png"
    JPEG = "jpeg"
    RAW = "raw"  # uint8 in C order, of shape ObsShape


# Python floats hold integers up to ~1e308: the reduced encoding's int(digits) must fit.
MAX_REDUCED_DIGITS = 300
# Networks train in float32 (max ~3.4e38) and square their errors: far larger inputs or
# rewards overflow to infinity. Anything this large is a bug or wants scaling anyway.
MAX_MAGNITUDE = 1e9


def _parse_observation(value: Any, info: ValidationInfo) -> Observation:
    obs_format = info.data.get("obs_format")
    if obs_format is not None:
        return _image_bytes(value, obs_format, info.context["limits"])
    if isinstance(value, (bytes, bytearray, memoryview)):
        raise ValueError(
            "is binary: send ObsFormat (png, jpeg or raw) to say what image it is, or send a "
            "string of digits or a list of numbers"
        )
    return _parse_numbers(value)


def _image_bytes(value: Any, obs_format: "ObsFormat", limits: Limits) -> bytes:
    """An image observation's bytes: a binary attachment, or a base64 string of them."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        data = bytes(value)
    elif isinstance(value, str):
        try:
            data = binascii.a2b_base64(value, strict_mode=True)
        except (binascii.Error, ValueError):
            raise ValueError(
                f"is a string but not base64: with ObsFormat {obs_format.value!r} send the "
                "image's bytes as a binary attachment, or as base64 from a JSON-only client"
            ) from None
    else:
        raise ValueError(
            f"must be the image's bytes (a binary attachment) or a base64 string of them, as "
            f"ObsFormat {obs_format.value!r} says"
        )
    if not data:
        raise ValueError("is empty: an image needs its bytes")
    if len(data) > limits.max_image_bytes:
        raise ValueError(
            f"{len(data)} bytes of image, above this engine's limit of {limits.max_image_bytes} "
            "(--max-image-bytes)"
        )
    return data


def _parse_numbers(value: Any) -> Observation:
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


def _parse_vector(value: Any) -> tuple[float, ...] | None:
    if value is None:
        return None
    if isinstance(value, (list, tuple)) and not value:
        return ()
    numbers = _parse_numbers(value)
    if isinstance(numbers, str):  # a digit string: each digit a number, as observations
        return tuple(float(d) for d in numbers)
    return numbers


def _parse_values(value: Any) -> tuple[float, ...]:
    """Continuous action values: a list of finite numbers, or one number for one action."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value]
    if isinstance(value, str) or not isinstance(value, (list, tuple)):
        raise ValueError("must be a list of numbers, one per continuous action")
    numbers = _parse_numbers(value)
    assert isinstance(numbers, tuple)  # a list gives numbers, never digits
    return numbers


class ImageFields(WireModel):
    """The keys of protocol 1.1's pixel observations that travel with each message."""

    obs_format: ObsFormat | None = Field(
        None,
        description="`png`, `jpeg` or `raw`: Observations is an image (a binary attachment, "
        "or base64 text); absent: digits or numbers, as in protocol 1",
    )
    obs_shape: tuple[int, ...] | None = Field(
        None,
        description="[H, W] or [H, W, C] of the image as sent: required for `raw` (uint8 in C "
        "order), checked against a decoded PNG or JPEG",
    )
    vector_observations: tuple[float, ...] | None = Field(
        None,
        description="numbers beside an image (speed, health, a bearing), joined to what the "
        "convolutions see; their count is part of the brain's shape",
    )

    _vector = field_validator("vector_observations", mode="before")(_parse_vector)

    @field_validator("obs_shape")
    @classmethod
    def _shape(cls, shape: tuple[int, ...] | None) -> tuple[int, ...] | None:
        if shape is None:
            return None
        if len(shape) not in (2, 3) or min(shape) < 1:
            raise ValueError("must be [height, width] or [height, width, channels], each >= 1")
        if len(shape) == 3 and shape[2] > MAX_IMAGE_CHANNELS:
            raise ValueError(f"has {shape[2]} channels; at most {MAX_IMAGE_CHANNELS}")
        return shape

    @model_validator(mode="after")
    def _image(self, info: ValidationInfo) -> "ImageFields":
        if self.obs_format is None:
            if self.obs_shape is not None or self.vector_observations is not None:
                key = "ObsShape" if self.obs_shape is not None else "VectorObservations"
                raise ProtocolError.single(
                    key, "needs ObsFormat (png, jpeg or raw): it describes an image observation"
                )
            return self
        limits: Limits = info.context["limits"]
        vector = self.vector_observations or ()
        if len(vector) > limits.max_observation_length:
            raise ProtocolError.single(
                "VectorObservations",
                f"has {len(vector)} numbers, above this engine's limit of "
                f"{limits.max_observation_length}",
            )
        if self.obs_format is ObsFormat.RAW and self.obs_shape is None:
            raise ProtocolError.single(
                "ObsShape",
                "is required with ObsFormat 'raw': [height, width] or [height, width, "
                "channels] of the uint8 bytes",
            )
        if self.obs_shape is not None:
            height, width = self.obs_shape[:2]
            if height * width > limits.max_image_pixels:
                raise ProtocolError.single(
                    "ObsShape",
                    f"{height} x {width} = {height * width} pixels, above this engine's limit "
                    f"of {limits.max_image_pixels} (--max-image-pixels)",
                )
        if self.obs_format is ObsFormat.RAW:
            size = math.prod(self.obs_shape)
            for key in ("observations", "previous_observations"):
                data = getattr(self, key, None)
                if data is not None and len(data) != size:
                    raise ProtocolError.single(
                        to_pascal(key),
                        f"has {len(data)} bytes but ObsShape {list(self.obs_shape)} needs {size} "
                        "(uint8, one byte per value)",
                    )
        return self


class CallLearningEngine(ImageFields):
    """One transition of NeuroStudio's CallLearningEngine blueprint (hyperparameters apart).
    The image keys come first: the observations are read by what ObsFormat says."""

    agent: AgentName = Field(DEFAULT_AGENT, description="the brain this transition trains")
    instance: InstanceName | None = Field(None, description=INSTANCE_HELP)
    last_action: int = Field(0, ge=0, description="action before ActionSelected; 0 = none yet")
    action_selected: int | None = Field(
        None,
        ge=1,
        description="the action just taken, 1..MaxActions (required unless MaxActions is 0: "
        "then left out)",
    )
    continuous_action_selected: tuple[float, ...] | None = Field(
        None,
        description="the values the agent used for its ContinuousActions, within ActionLow.."
        "ActionHigh: required where the call stores a transition (a call that starts an "
        "episode may leave it out)",
    )
    reward: float = Field(
        ge=-MAX_MAGNITUDE,
        le=MAX_MAGNITUDE,
        description="reward earned by ActionSelected (finite; best scaled to about -1..1)",
    )
    done: bool = Field(False, description="the episode ended with this action (no bootstrap)")
    truncated: bool = Field(False, description="cut by a time limit (bootstrap, then afresh)")
    demonstration: bool = Field(
        False,
        description="a person or a scripted expert played ActionSelected, not the engine: the "
        "transition is kept apart and imitated (a brain of vector observations; refused by "
        "an image brain)",
    )
    observations: Observation = Field(description="what the agent observes after the action")
    previous_observations: Observation | None = Field(
        None,
        description="what it observed before; if omitted, the agent's last Observations, and "
        "after Done or Truncated (or on the first call) the call starts an episode: nothing "
        "is stored for it",
    )

    previous_vector_observations: tuple[float, ...] | None = Field(
        None,
        description="VectorObservations of the state before, where PreviousObservations is an "
        "image that starts an episode; otherwise the engine remembers them",
    )

    _observations = field_validator("observations", "previous_observations", mode="before")(
        lambda value, info: None if value is None else _parse_observation(value, info)
    )
    _previous_vector = field_validator("previous_vector_observations", mode="before")(_parse_vector)
    # Empty: none yet (a blueprint's struct always sends its array, empty on an episode's
    # first call).
    _continuous = field_validator("continuous_action_selected", mode="before")(
        lambda value: None if value is None or value in ([], ()) else _parse_values(value)
    )


class Predict(ImageFields):
    """Ask for the best action in a state, without learning."""

    agent: AgentName = DEFAULT_AGENT
    instance: InstanceName | None = Field(
        None,
        description="whose frame stack an image brain's Predict goes on; absent: the "
        "connection's id",
    )
    observations: Observation
    last_action: int = Field(0, ge=0)

    _observations = field_validator("observations", mode="before")(
        lambda value, info: _parse_observation(value, info)
    )


class AgentRequest(WireModel):
    """SaveBrain, LoadBrain, ResetBrain and DeleteBrain: which brain."""

    agent: AgentName = DEFAULT_AGENT


class Checkpoint(StrEnum):
    """Which of a brain's checkpoints LoadBrain reads (an extension of protocol 1)."""

    NEWEST = "newest"
    # The newest of the network the brain had before its last rebuild or ResetBrain: a stray
    # call of another width rebuilds a brain, and its next save must not lose the trained one.
    PREVIOUS_BUILD = "previous-build"


class LoadRequest(AgentRequest):
    """LoadBrain: which brain, and which of its checkpoints (the newest unless told)."""

    checkpoint: Checkpoint = Checkpoint.NEWEST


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


class Answers(StrEnum):
    """How a connection gets the answers to its calls (its connect option ``Answers``)."""

    EVENT = "event"  # the ack and the event (ReceivePrediction, ReceiveError): the default
    ACK = "ack"  # the ack alone: less for both sides to send and read, for clients using acks


ANSWERS_KEY = "Answers"
MAX_QUERY_CHARACTERS = 4096  # of a connect URL's query: Engine.IO's own keys and ours


def answers_option(auth: Any, query_string: str) -> Answers:
    """The connection's ``Answers``: from Socket.IO's auth ``{"Answers": "ack"}`` (any
    spelling of the key) or the URL's query ``answers=ack``. ProtocolError if not one of them."""
    given = None
    if (problem := auth_problem(auth)) is not None:
        raise ProtocolError.single("(auth)", problem)
    if isinstance(auth, dict):
        given = value_of(auth, ANSWERS_KEY)
    if given is None:
        query = urllib.parse.parse_qsl(query_string[:MAX_QUERY_CHARACTERS])
        given = next((v for k, v in reversed(query) if normalise_key(k) == "answers"), None)
    if given is None:
        return Answers.EVENT
    try:
        return Answers(str(given).strip().lower())
    except ValueError:
        raise ProtocolError.single(
            ANSWERS_KEY,
            f"is {shown_key(given)!r}; it takes {', '.join(repr(a.value) for a in Answers)}",
        ) from None


def decode(model: type[WireModel], payload: Any, limits: Limits) -> Decoded:
    """Validate a raw event payload into ``model``. Raises ProtocolError naming each bad field.

    Accepts a dict or a JSON string holding one; keys in any of the spellings of
    ``protocol.keys``. CallLearningEngine's hyperparameter keys are returned apart, raw, for
    ``resolve_hyperparameters`` to check against the brain's current values.
    """
    payload = _as_object(payload, limits)
    plan = _plan_of(model, tuple(payload))
    fields = dict(zip(plan.field_names, plan.fields(payload), strict=True))
    given = plan.hyperparameters(payload)
    hyperparameters = dict(zip(plan.hyperparameter_names, given, strict=True))
    problems = list(plan.problems)
    try:
        message = model.model_validate(fields, context={"limits": limits})
    except ValidationError as error:
        problems.extend(protocol_error_from(error, "").problems)
    if problems:
        names = ", ".join(p.field for p in problems)
        raise ProtocolError(f"bad {model.__name__} payload: {names}", problems)
    return Decoded(message, hyperparameters, plan.unknown)


@dataclass(frozen=True)
class _KeyPlan:
    """Where the keys of a payload go: the canonical names of the model's fields and of the
    hyperparameters, each with a getter of their values from the payload (in that order);
    the unknown keys as warnings show them; keys given twice."""

    field_names: tuple[str, ...]
    fields: Callable[[dict], tuple]
    hyperparameter_names: tuple[str, ...]
    hyperparameters: Callable[[dict], tuple]
    unknown: tuple[str, ...]
    problems: tuple[FieldProblem, ...]


# A game sends the same keys in the same order on every call (a blueprint: some 40 of them),
# so their plan is made once. Only ordinary key sets are kept, so the cache stays small
# whatever clients send: 256 plans of at most 64 keys of at most MAX_KEY_LENGTH characters,
# the oldest going first.
_PLANS_KEPT, _PLAN_KEYS = 256, 64
_plans: dict[tuple, _KeyPlan] = {}


def _plan_of(model: type[WireModel], keys: tuple) -> _KeyPlan:
    plan = _plans.get((model, keys))
    if plan is None:
        plan = _plan(model, keys)
        if len(keys) <= _PLAN_KEYS and all(
            isinstance(k, str) and len(k) <= MAX_KEY_LENGTH for k in keys
        ):
            if len(_plans) >= _PLANS_KEPT:
                del _plans[next(iter(_plans))]
            _plans[(model, keys)] = plan
    return plan


def _getter(keys: list) -> Callable[[dict], tuple]:
    """The values of ``keys`` of a dict, as a tuple (operator.itemgetter, in C)."""
    if len(keys) == 1:
        key = keys[0]
        return lambda payload: (payload[key],)
    return operator.itemgetter(*keys) if keys else lambda payload: ()


def _plan(model: type[WireModel], keys: tuple) -> _KeyPlan:
    index = _keys_of(model)
    takes_hyperparameters = model is CallLearningEngine
    routes: dict[str, list[tuple[Any, str]]] = {"fields": [], "hyperparameters": []}
    seen: dict[str, set[str]] = {"fields": set(), "hyperparameters": set()}
    unknown: list[str] = []
    problems: list[FieldProblem] = []
    for key in keys:
        if not isinstance(key, str) or len(key) > MAX_KEY_LENGTH:  # never kept in a plan
            unknown.append(shown_key(key))
            continue
        norm = normalise_key(key)
        if norm in index:
            target, canonical = "fields", index[norm]
        elif takes_hyperparameters and norm in _HYPERPARAMETER_INDEX:
            target, canonical = "hyperparameters", _HYPERPARAMETER_INDEX[norm]
        else:
            unknown.append(shown_key(key))
            continue
        if canonical in seen[target]:
            problems.append(FieldProblem(field=canonical, problem="given twice (as two spellings)"))
        seen[target].add(canonical)
        routes[target].append((key, canonical))
    fields, hyperparameters = routes["fields"], routes["hyperparameters"]
    return _KeyPlan(
        tuple(canonical for _, canonical in fields),
        _getter([key for key, _ in fields]),
        tuple(canonical for _, canonical in hyperparameters),
        _getter([key for key, _ in hyperparameters]),
        tuple(unknown),
        tuple(problems),
    )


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
    problems = action_problems(call, hp)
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
    problems += continuous_problems(call, hp, stores=previous is not None)
    raise_if(problems, call)
    return previous


def check_predict(request: Predict, hp: Hyperparameters, limits: Limits) -> None:
    """A Predict's checks that need the brain: its action key and its observation."""
    problems = action_problems(request, hp)
    problems += _observation_problems("Observations", request.observations, hp, limits)
    raise_if(problems, request)


def raise_if(problems: list[FieldProblem], message: WireModel) -> None:
    if problems:
        names = ", ".join(p.field for p in problems)
        raise ProtocolError(f"bad {type(message).__name__} payload: {names}", problems)


def action_problems(call: CallLearningEngine | Predict, hp: Hyperparameters) -> list:
    """The discrete action keys of a call, against MaxActions."""
    actions = [("LastAction", call.last_action)]
    problems = []
    if isinstance(call, CallLearningEngine):
        if call.action_selected is not None:
            actions.append(("ActionSelected", call.action_selected))
        elif hp.max_actions:
            problems.append(
                FieldProblem(
                    field="ActionSelected",
                    problem=f"is required: the action just taken, 1..MaxActions {hp.max_actions}",
                )
            )
    for key, value in actions:
        if not hp.max_actions and value:
            problem = "must be left out: this brain has no discrete actions (MaxActions 0)"
            if key == "LastAction":
                problem = "must be 0 or left out: this brain has no discrete actions (MaxActions 0)"
            problems.append(FieldProblem(field=key, problem=problem))
        elif value > hp.max_actions:
            problem = f"{value} is above MaxActions {hp.max_actions} (keys are 1..MaxActions)"
            problems.append(FieldProblem(field=key, problem=problem))
    return problems


def continuous_tolerance(value: float, low: float, high: float) -> float:
    """How far a value the game reports may be from one the engine sent, or from a bound,
    and still be that value: a game's float32 copy of an answer is not bit-exact."""
    return 1e-5 * (high - low) + 1e-6 * abs(value)


def continuous_problems(call: CallLearningEngine, hp: Hyperparameters, stores: bool) -> list:
    """ContinuousActionSelected against ContinuousActions and the bounds; ``stores``: the
    call stores a transition, so it must say what the agent did."""
    values, n = call.continuous_action_selected, hp.continuous_actions
    field = "ContinuousActionSelected"
    if values is None:
        if n and stores:
            problem = f"is required: the {n} values the agent used, within ActionLow..ActionHigh"
            return [FieldProblem(field=field, problem=problem)]
        return []
    if not n:
        problem = "must be left out: this brain has no continuous actions (ContinuousActions 0)"
        return [FieldProblem(field=field, problem=problem)]
    if len(values) != n:
        problem = f"has {len(values)} values; ContinuousActions is {n}"
        return [FieldProblem(field=field, problem=problem)]
    for i, (value, low, high) in enumerate(zip(values, *hp.bounds, strict=True)):
        slack = continuous_tolerance(value, low, high)
        if not low - slack <= value <= high + slack:
            problem = (
                f"value {i + 1} is {value:g}, outside its bounds {low:g}..{high:g} "
                "(ActionLow..ActionHigh)"
            )
            return [FieldProblem(field=field, problem=problem)]
    return []


def image_demonstration_problems(call: CallLearningEngine) -> list:
    """Demonstration on a call of camera frames: not learnt from yet (vector observations
    are), so refused rather than ignored."""
    if not call.demonstration:
        return []
    problem = (
        "is learnt from vector observations; this brain's are images (ObsFormat): send the "
        "call without Demonstration, or teach a brain of numbers"
    )
    return [FieldProblem(field="Demonstration", problem=problem)]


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
