"""A brain's hyperparameters: the single source of every default and every range.

NeuroStudio's blueprint sent these with every CallLearningEngine; its fixed values are the
defaults. The engine, the docs (``docs/PROTOCOL.md`` tables are generated from the field
descriptions) and the error messages all read them from here.
"""

import functools
from enum import StrEnum
from typing import Any

from pydantic import Field, ValidationError

from protocol.limits import Limits
from protocol.wire import FieldProblem, ProtocolError, WireModel, protocol_error_from


class ObsEncoding(StrEnum):
    """How a digit-string observation becomes network input (numeric lists are used as given)."""

    DIGITS = "digits"  # one input per digit, its value 0..9
    REDUCED = "reduced"  # NeuroStudio's: int(Observations) / ObsReducer, one input


class ActionEncoding(StrEnum):
    """How the last action (the action part of the state) becomes network input."""

    ONEHOT = "onehot"  # MaxActions + 1 inputs, slot 0 meaning "no action yet"
    SCALAR = "scalar"  # one input, LastAction / MaxActions
    NONE = "none"  # no input: for observations that already hold the whole state (Gym tasks)


class Activation(StrEnum):
    """The hidden layers' nonlinearity. NeuroStudio's network used ReLU."""

    ELU = "elu"
    RELU = "relu"
    TANH = "tanh"


class LossFunction(StrEnum):
    """The TD regression loss."""

    MSE = "mse"  # NeuroStudio's
    HUBER = "huber"  # quadratic within 1 of the target, linear beyond (less hurt by outliers)


class Hyperparameters(WireModel):
    """Everything a game may tune per brain. Omitted keys keep the brain's current value.

    Defaults are chosen by measurement (benchmarks/match_to_sample.py and gym_vs_sb3.py, README
    "Learning defaults"): NeuroStudio's own values are the "NeuroStudio profile" the README
    lists, one message away.
    """

    obs_reducer: float = Field(
        10000.0, gt=0, description="NeuroStudio's divisor for the reduced encoding"
    )
    gamma: float = Field(0.8, ge=0, le=1, description="discount rate")
    buffer_size: int = Field(
        10000, ge=1, description="replay buffer capacity (>= BatchSize); NeuroStudio used 200"
    )
    batch_size: int = Field(
        64, ge=1, description="transitions sampled per training round; NeuroStudio used 32"
    )
    epochs: int = Field(
        10,
        ge=1,
        description="gradient steps on the sampled batch per training round; NeuroStudio used 5",
    )
    learning_rate: float = Field(0.001, gt=0, le=1, description="Adam learning rate")
    nodes: int = Field(64, ge=1, description="units in every hidden layer")
    layers: int = Field(2, ge=0, description="hidden layers")
    max_actions: int = Field(8, ge=1, description="size of the action space (keys 1..MaxActions)")
    activation: Activation = Field(
        Activation.ELU,
        description="hidden-layer nonlinearity: `elu`, `relu` (NeuroStudio's) or `tanh`",
    )
    dueling: bool = Field(
        False,
        description="dueling head: Q = V(s) + A(s, a) - mean A(s, .) (Wang et al., 2016)",
    )
    noisy_nets: bool = Field(
        False,
        description="noisy linear layers (factorised Gaussian, sigma0 0.5; Fortunato et al., "
        "2018): answers explore through the weights' noise, resampled every round; Predict "
        "answers from the mean weights",
    )
    prioritized_replay: bool = Field(
        True,
        description="sample transitions in proportion to their TD error (false: uniformly, as "
        "NeuroStudio did)",
    )
    priority_alpha: float = Field(
        0.6, ge=0, le=1, description="how strongly priorities shape sampling (0 = uniform)"
    )
    priority_beta: float = Field(
        0.4, ge=0, le=1, description="importance-weight correction of prioritized sampling"
    )
    priority_beta_rounds: int = Field(
        0,
        ge=0,
        description="rounds over which PriorityBeta rises linearly to 1 (0 = it stays)",
    )
    learning_starts: int = Field(
        0,
        ge=0,
        description="transitions a network stores before its first training round (a rebuild "
        "or reset counts again; a BatchSize sample is needed too); 0 = train at one batch",
    )
    replay_ratio: float = Field(
        0.0,
        ge=0,
        le=64,
        description="gradient steps per transition, kept to by scheduling a round of Epochs "
        "steps whenever enough have built up; 0 = one round per transition (NeuroStudio's)",
    )
    # 1, not the 3 the Gym bridge sends: after a game's own random exploration, n-step returns
    # value the random policy (match-to-sample fell to 0/10 seeds at the bar with 3).
    n_steps: int = Field(
        1,
        ge=1,
        le=100,
        description="n-step returns: transitions store the discounted sum of the next n "
        "rewards and bootstrap n steps later (cut at Done and Truncated)",
    )
    target_update: int = Field(
        0,
        ge=0,
        description="rounds between hard copies into a target network that gives the TD "
        "targets; 0 = none (targets from the online network, fixed for the round)",
    )
    tau: float = Field(
        0.0,
        ge=0,
        le=1,
        description="Polyak rate of a target network, applied after every round; above 0 it "
        "replaces TargetUpdate's hard copies",
    )
    double_dqn: bool = Field(
        False,
        description="Double DQN: the online network picks the next action, the target "
        "network (or the round's frozen copy) values it",
    )
    loss_function: LossFunction = Field(
        LossFunction.MSE,
        description="TD regression loss: `mse` (NeuroStudio's) or `huber` (linear beyond 1)",
    )
    grad_clip: float = Field(
        0.0, ge=0, description="largest gradient norm per step; 0 = no clipping"
    )
    learning_rate_decay: float = Field(
        1.0,
        gt=0,
        le=1,
        description="factor on LearningRate after every round (1 = constant)",
    )
    epsilon_start: float = Field(
        0.0,
        ge=0,
        le=1,
        description="engine-side exploration: chance that a CallLearningEngine answer is a "
        "random action, at the first transition (0 with EpsilonEnd 0 = off, as NeuroStudio)",
    )
    epsilon_end: float = Field(0.0, ge=0, le=1, description="that chance after the decay")
    epsilon_decay_steps: int = Field(
        10000, ge=1, description="transitions over which the chance falls linearly"
    )
    obs_encoding: ObsEncoding = Field(
        ObsEncoding.DIGITS,
        description="digit-string encoding: `digits` (one input per digit) or `reduced`",
    )
    action_encoding: ActionEncoding = Field(
        ActionEncoding.ONEHOT,
        description="last-action encoding: `onehot` (MaxActions+1 inputs), `scalar` (one) or "
        "`none` (left out: for observations that already hold the whole state)",
    )

    @functools.cached_property
    def wire(self) -> dict[str, Any]:
        """``to_wire()``, computed once: every call of a blueprint compares against it.
        Read it, never change it."""
        return self.to_wire()

    def model_copy(self, *, update: dict[str, Any] | None = None, deep: bool = False):
        """A copy whose ``wire`` is computed afresh (pydantic would carry the cache along)."""
        copy = super().model_copy(update=update, deep=deep)
        copy.__dict__.pop("wire", None)
        return copy


HYPERPARAMETER_KEYS = Hyperparameters.wire_keys()
DEFAULT_HYPERPARAMETERS = Hyperparameters()

# NeuroStudio's own learner (2019): send these keys to get it instead of the defaults above.
NEUROSTUDIO_PROFILE = {
    "BufferSize": 200,
    "BatchSize": 32,
    "Epochs": 5,
    "Activation": "relu",
    "PrioritizedReplay": False,
    "ObsEncoding": "reduced",
    "ActionEncoding": "scalar",
}

_MISSING = object()

_LIMITED = {
    "Layers": "max_layers",
    "Nodes": "max_nodes",
    "BufferSize": "max_buffer_size",
    "MaxActions": "max_actions",
}


def resolve_hyperparameters(
    current: Hyperparameters, given: dict[str, Any], limits: Limits
) -> Hyperparameters:
    """The brain's hyperparameters after a message: ``current`` updated by ``given`` keys.

    Raises ProtocolError naming every bad key; ``current`` is never changed.
    """
    if not given:
        return current
    current_wire = current.wire
    if all(current_wire.get(key, _MISSING) == value for key, value in given.items()):
        return current  # blueprints resend the same values on every call
    merged = {**current_wire, **given}
    try:
        resolved = Hyperparameters.model_validate(merged)
    except ValidationError as error:
        raise protocol_error_from(error, "bad hyperparameters") from None
    problems = []
    for key, limit_name in _LIMITED.items():
        value, bound = getattr(resolved, _field_name(key)), getattr(limits, limit_name)
        if value > bound:
            problems.append(
                FieldProblem(field=key, problem=f"{value} is above this engine's limit of {bound}")
            )
    if resolved.buffer_size < resolved.batch_size:
        problems.append(
            FieldProblem(
                field="BufferSize" if "BufferSize" in given else "BatchSize",
                problem=(
                    f"BufferSize {resolved.buffer_size} is smaller than BatchSize "
                    f"{resolved.batch_size}: the buffer must hold at least one batch"
                ),
            )
        )
    if problems:
        raise ProtocolError("bad hyperparameters", problems)
    return resolved


def _field_name(key: str) -> str:
    return next(n for n, f in Hyperparameters.model_fields.items() if f.alias == key)
