"""A brain's hyperparameters: the single source of every default, range, limit and effect.

NeuroStudio's blueprint sent these with every CallLearningEngine; its fixed values are the
defaults. The engine, the docs (``docs/PROTOCOL.md`` tables are generated from the field
descriptions) and the error messages all read them from here. Each field declares what a
change of it does to a running brain (``Change``) and, where an engine flag bounds it, which
limit (``protocol.limits.Limits``).
"""

from enum import StrEnum
from typing import Any, NamedTuple

from pydantic import Field, ValidationError, field_validator

from protocol.limits import Limits, flag_of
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


class Core(StrEnum):
    """What reads the observation before the dense layers (protocol 1.1)."""

    AUTO = "auto"  # a CNN for images, an MLP otherwise
    MLP = "mlp"  # dense layers only (an image is flattened: small grids only)
    CNN = "cnn"  # convolutions over the frames (images only)


class LossFunction(StrEnum):
    """The TD regression loss."""

    MSE = "mse"  # NeuroStudio's
    HUBER = "huber"  # quadratic within 1 of the target, linear beyond (less hurt by outliers)


class Algorithm(StrEnum):
    """How a brain learns (protocol 1.2); each has its own keys (``OWNED_KEYS``)."""

    DQN = "dqn"  # Q-learning from a replay buffer: NeuroStudio's, every v1 brain
    PPO = "ppo"  # proximal policy optimisation: on-policy, from rollouts of its own answers


# The algorithms whose policies can take real-valued actions (protocol 1.2, "Continuous
# actions"): a brain of another refuses ContinuousActions, naming these.
CONTINUOUS_ALGORITHMS = (Algorithm.PPO,)
MAX_CONTINUOUS_ACTIONS = 64
# A bound's magnitude, as observations' (protocol/inbound.py): float32 arithmetic stays finite.
MAX_BOUND = 1e9


class Change(StrEnum):
    """What a change of a hyperparameter does to a running brain."""

    TUNE = "tune"  # taken from the brain's next round; weights and buffer stay
    REBUILD = "rebuild"  # what the network sees or is changes: fresh weights, empty buffer


def _field(
    default: Any,
    *,
    change: Change = Change.TUNE,
    limit: str | None = None,
    owner: Algorithm | None = None,
    **kw,
) -> Any:
    """A hyperparameter: pydantic's Field, plus its Change, the Limits field bounding it, and
    the algorithm that owns it (None: every algorithm's)."""
    extra: dict[str, Any] = {"change": change.value}
    if limit is not None:
        extra["limit"] = limit
    if owner is not None:
        extra["owner"] = owner.value
        kw["description"] = f"{owner.value.upper()}: {kw['description']}"
    return Field(default, json_schema_extra=extra, **kw)


DQN, PPO = Algorithm.DQN, Algorithm.PPO


REBUILD = Change.REBUILD


class Hyperparameters(WireModel):
    """Everything a game may tune per brain. Omitted keys keep the brain's current value.

    Defaults are chosen by measurement (benchmarks/match_to_sample.py and gym_vs_sb3.py,
    docs/LEARNING.md): NeuroStudio's own values are the "NeuroStudio profile" that page
    lists, one message away.
    """

    algorithm: Algorithm = _field(
        Algorithm.DQN,
        change=REBUILD,
        description="how the brain learns: `dqn` (Q-learning from replay, every v1 brain) or "
        "`ppo` (proximal policy optimisation from rollouts); each owns its keys (marked DQN: "
        "or PPO:), and a key of the other is refused (at its default it is ignored, and "
        "said so once)",
    )
    # A rebuild: a buffer must never mix transitions of two input scales.
    obs_reducer: float = _field(
        10000.0, change=REBUILD, gt=0, description="NeuroStudio's divisor for the reduced encoding"
    )
    gamma: float = _field(0.8, ge=0, le=1, description="discount rate")
    buffer_size: int = _field(
        10000,
        owner=DQN,
        limit="max_buffer_size",
        ge=1,
        description="replay buffer capacity (>= BatchSize); NeuroStudio used 200",
    )
    batch_size: int = _field(
        64,
        owner=DQN,
        limit="max_batch_size",
        ge=1,
        description="transitions sampled per training round; NeuroStudio used 32",
    )
    epochs: int = _field(
        10,
        limit="max_epochs",
        ge=1,
        description="DQN: gradient steps on the sampled batch per training round (NeuroStudio "
        "used 5); PPO: passes over each rollout, in minibatches of MiniBatchSize",
    )
    learning_rate: float = _field(0.001, gt=0, le=1, description="Adam learning rate")
    nodes: int = _field(
        64, change=REBUILD, limit="max_nodes", ge=1, description="units in every hidden layer"
    )
    layers: int = _field(2, change=REBUILD, limit="max_layers", ge=0, description="hidden layers")
    max_actions: int = _field(
        8,
        change=REBUILD,
        limit="max_actions",
        ge=0,
        description="size of the action space (keys 1..MaxActions); 0: none, for an agent "
        "with ContinuousActions alone",
    )
    continuous_actions: int = _field(
        0,
        change=REBUILD,
        ge=0,
        le=MAX_CONTINUOUS_ACTIONS,
        description="real-valued actions, beside the discrete ones or instead of them "
        "(MaxActions 0): answers carry ContinuousAction, calls ContinuousActionSelected. "
        "Algorithms that learn them: " + ", ".join(f"`{a.value}`" for a in CONTINUOUS_ALGORITHMS),
    )
    action_low: tuple[float, ...] = _field(
        (-1.0,),
        change=REBUILD,
        description="lower bound of the continuous actions: one number for all of them, or a "
        "list of ContinuousActions numbers",
    )
    action_high: tuple[float, ...] = _field(
        (1.0,),
        change=REBUILD,
        description="upper bound of the continuous actions, above ActionLow: one number or a "
        "list of ContinuousActions numbers",
    )

    @field_validator("action_low", "action_high", mode="before")
    @classmethod
    def _bounds(cls, value: Any) -> Any:
        values = value if isinstance(value, (list, tuple)) else [value]
        if not values or len(values) > MAX_CONTINUOUS_ACTIONS:
            raise ValueError(f"must be a number or a list of 1 to {MAX_CONTINUOUS_ACTIONS} numbers")
        for item in values:
            if isinstance(item, bool) or not isinstance(item, (int, float)):
                raise ValueError("must be a number or a list of numbers")
            if not -MAX_BOUND <= item <= MAX_BOUND:  # NaN fails this too
                raise ValueError(
                    f"every bound must be finite, within -{MAX_BOUND:g}..{MAX_BOUND:g}"
                )
        return tuple(float(item) for item in values)

    activation: Activation = _field(
        Activation.ELU,
        change=REBUILD,
        description="hidden-layer nonlinearity: `elu`, `relu` (NeuroStudio's) or `tanh`",
    )
    dueling: bool = _field(
        False,
        owner=DQN,
        change=REBUILD,
        description="dueling head: Q = V(s) + A(s, a) - mean A(s, .) (Wang et al., 2016)",
    )
    noisy_nets: bool = _field(
        False,
        owner=DQN,
        change=REBUILD,
        description="noisy linear layers (factorised Gaussian, sigma0 0.5; Fortunato et al., "
        "2018): answers explore through the weights' noise, resampled every round; Predict "
        "answers from the mean weights",
    )
    prioritized_replay: bool = _field(
        True,
        owner=DQN,
        description="sample transitions in proportion to their TD error (false: uniformly, as "
        "NeuroStudio did)",
    )
    priority_alpha: float = _field(
        0.6,
        owner=DQN,
        ge=0,
        le=1,
        description="how strongly priorities shape sampling (0 = uniform)",
    )
    priority_beta: float = _field(
        0.4,
        owner=DQN,
        ge=0,
        le=1,
        description="importance-weight correction of prioritized sampling",
    )
    priority_beta_rounds: int = _field(
        0,
        owner=DQN,
        ge=0,
        description="rounds over which PriorityBeta rises linearly to 1 (0 = it stays)",
    )
    learning_starts: int = _field(
        0,
        owner=DQN,
        ge=0,
        description="transitions a network stores before its first training round (a rebuild "
        "or reset counts again; a BatchSize sample is needed too); 0 = train at one batch",
    )
    replay_ratio: float = _field(
        0.0,
        owner=DQN,
        ge=0,
        le=64,
        description="gradient steps per transition, kept to by scheduling a round of Epochs "
        "steps whenever enough have built up; 0 = one round per transition (NeuroStudio's)",
    )
    lockstep: int = _field(
        0,
        ge=0,
        le=1024,
        description="the most training rounds this brain may have pending before a "
        "CallLearningEngine's answer waits for training to catch up (at most LockstepWaitMs; "
        "the answer's WaitedMs and TrainingBehind say how it went): for simulations faster "
        "than real time and clients that cannot wait for ReceiveLoss. 0 = answers never wait "
        "(a real-time game)",
    )
    # 1 (docs/LEARNING.md): 2 with NStepCut took CartPole under a game's own
    # exploration from a median 25000 steps to 475 down to 17500, but cost match-to-sample
    # seeds, and a transition would no longer be stored when it arrives. Uncut, n-step
    # returns value a game's random exploration (match-to-sample: 2/20 seeds with 3).
    n_steps: int = _field(
        1,
        owner=DQN,
        ge=1,
        le=100,
        description="n-step returns: transitions store the discounted sum of the next n "
        "rewards and bootstrap n steps later (cut at Done and Truncated; a change stores the "
        "partial sums so far, bootstrapped, and the new n applies from the next transition)",
    )
    n_step_cut: bool = _field(
        True,
        owner=DQN,
        description="end an n-step chain where the game's ActionSelected departs from the "
        "engine's answer for that state (Watkins's cut), so returns stay the learned "
        "policy's under the game's own exploration; false: sum whatever the game did",
    )
    target_update: int = _field(
        0,
        owner=DQN,
        ge=0,
        description="rounds between hard copies into a target network that gives the TD "
        "targets (above 0 it replaces Tau's soft updates); 0 = none, unless Tau asks for one",
    )
    tau: float = _field(
        0.005,
        owner=DQN,
        ge=0,
        le=1,
        description="Polyak rate of a target network per gradient step (a round of n epochs "
        "moves it 1 - (1 - Tau)^n of the way, after the round), unless TargetUpdate asks for "
        "hard copies; 0 with TargetUpdate 0 = no target network (targets from the online "
        "network, fixed for the round)",
    )
    double_dqn: bool = _field(
        True,
        owner=DQN,
        description="Double DQN: the online network picks the next action, the target "
        "network values it (needs TargetUpdate or Tau)",
    )
    loss_function: LossFunction = _field(
        LossFunction.HUBER,
        owner=DQN,
        description="TD regression loss: `mse` (NeuroStudio's) or `huber` (linear beyond 1)",
    )
    grad_clip: float = _field(
        10.0, owner=DQN, ge=0, description="largest gradient norm per step; 0 = no clipping"
    )
    # Learning from demonstrations (protocol 1.2). DQN: DQfD (Hester et al., 2018), whose
    # values these start from, but for the pre-training (theirs is 750,000 steps on Atari).
    # PPO: behavioural cloning first, then a cloning term whose weight decays per update.
    # Not bounded by --max-buffer-size (a brain that never sees a demonstration allocates
    # nothing for them): the memory budget counts the store once the first one comes.
    demo_buffer_size: int = _field(
        10000,
        ge=1,
        le=1_000_000,
        description="demonstrations kept, apart from the replay buffer or rollout: the agent's "
        "own transitions never push one out (beyond this many, the oldest demonstration "
        "leaves)",
    )
    demo_pretrain_steps: int = _field(
        500,
        ge=0,
        le=100000,
        description="gradient steps on the demonstrations alone (DQN: their TD and margin "
        "terms; PPO: behavioural cloning, MiniBatchSize each), as one round when the brain's "
        "first own transition arrives after them (0 = none)",
    )
    demo_weight: float = _field(
        1.0,
        ge=0,
        le=100,
        description="weight of the supervised term on demonstrations in the loss (DQN: the "
        "large margin, in its pre-training too; PPO: cloning's negative log-likelihood after "
        "its pre-training, times DemoDecay per update); 0 = none",
    )
    demo_fraction: float = _field(
        0.25,
        owner=DQN,
        ge=0,
        le=1,
        description="share of each round's sample drawn from the demonstrations while the "
        "brain has its own transitions too (before it has: all of it)",
    )
    demo_margin: float = _field(
        0.8,
        owner=DQN,
        ge=0,
        le=100,
        description="the large-margin term's margin: on a demonstrated state, every other "
        "action's value is pushed this far below the demonstrated one's",
    )
    demo_n_steps: int = _field(
        10,
        owner=DQN,
        ge=1,
        le=100,
        description="each demonstrated step is also learnt as an n-step return of this many "
        "demonstrated rewards (1 = one-step only)",
    )
    # 0.99 (docs/LEARNING.md): kept training on CartPole after 5 expert episodes, the cloned
    # policy's last and lowest evaluations were 500 and 500 with it, 477 and 359 with 0.9,
    # 422 and 299 without the term; 1 held as well, but never fades for reinforcement.
    demo_decay: float = _field(
        0.99,
        owner=PPO,
        ge=0,
        le=1,
        description="factor on DemoWeight at every update (the first weighs DemoWeight x "
        "DemoDecay): the cloning term fades as reinforcement takes over (1 = it stays, 0 = "
        "the pre-training alone)",
    )
    learning_rate_decay: float = _field(
        1.0,
        gt=0,
        le=1,
        description="factor on LearningRate after every round (1 = constant)",
    )
    epsilon_start: float = _field(
        0.0,
        owner=DQN,
        ge=0,
        le=1,
        description="engine-side exploration: chance that a CallLearningEngine answer is a "
        "random action, at the first transition (0 with EpsilonEnd 0 = off, as NeuroStudio)",
    )
    epsilon_end: float = _field(
        0.0, owner=DQN, ge=0, le=1, description="that chance after the decay"
    )
    epsilon_decay_steps: int = _field(
        10000, owner=DQN, ge=1, description="transitions over which the chance falls linearly"
    )
    obs_encoding: ObsEncoding = _field(
        ObsEncoding.DIGITS,
        change=REBUILD,
        description="digit-string encoding: `digits` (one input per digit) or `reduced`",
    )
    core: Core = _field(
        Core.AUTO,
        change=REBUILD,
        description="`auto` (a CNN for image observations, an MLP otherwise), `mlp` or `cnn`: "
        "the Nature DQN convolutions for frames of 36 pixels a side or more, one 3 x 3 layer "
        "of 16 for smaller grids (MinAtar's 10 x 10), then Layers x Nodes dense units that also "
        "take VectorObservations and the last action",
    )
    obs_resize: tuple[int, int] | None = _field(
        None,
        change=REBUILD,
        description="[H, W] the engine resizes image frames to (bilinear), as Atari agents "
        "see 84 x 84; absent: frames as sent",
    )

    @field_validator("obs_resize", mode="before")
    @classmethod
    def _resize(cls, value: Any) -> Any:
        if value is None:
            return None
        if not isinstance(value, (list, tuple)) or len(value) != 2:
            raise ValueError("must be [height, width]")
        return value

    @field_validator("obs_resize")
    @classmethod
    def _resize_sides(cls, value: tuple[int, int] | None) -> tuple[int, int] | None:
        if value is not None and min(value) < 1:
            raise ValueError("must be [height, width], each >= 1")
        return value

    obs_grayscale: bool = _field(
        False, change=REBUILD, description="the engine turns colour frames to one gray channel"
    )
    frame_stack: int = _field(
        1,
        change=REBUILD,
        ge=1,
        le=16,
        description="the agent's last frames the network sees at once (Atari agents use 4); "
        "Done or Truncated starts a new stack, filled with the episode's first frame",
    )
    # PPO's own (Schulman et al., 2017). Defaults: Stable-Baselines3's PPO defaults, the
    # most used starting point, but for RolloutSteps: 512 against SB3's 2048 took the suite's
    # CartPole from a median 30000 steps to 475 down to 7500 (free-running; lockstep 25000 to
    # 5000) and its catch game from 7500 to 5000 steps to 80% (docs/LEARNING.md).
    rollout_steps: int = _field(
        512,
        owner=PPO,
        limit="max_buffer_size",
        ge=2,
        description="transitions (of all the brain's instances) collected between updates",
    )
    mini_batch_size: int = _field(
        64,
        owner=PPO,
        limit="max_batch_size",
        ge=1,
        description="transitions per gradient step of an update (<= RolloutSteps)",
    )
    gae_lambda: float = _field(
        0.95, owner=PPO, ge=0, le=1, description="GAE's lambda: 1 = Monte Carlo, 0 = one step"
    )
    clip_range: float = _field(
        0.2, owner=PPO, gt=0, le=1, description="the surrogate's clip of the probability ratio"
    )
    entropy_coef: float = _field(
        0.0, owner=PPO, ge=0, le=1, description="weight of the entropy bonus in the loss"
    )
    value_coef: float = _field(
        0.5, owner=PPO, ge=0, le=10, description="weight of the value loss in the loss"
    )
    max_grad_norm: float = _field(
        0.5, owner=PPO, ge=0, description="largest gradient norm per step; 0 = no clipping"
    )
    action_encoding: ActionEncoding = _field(
        ActionEncoding.ONEHOT,
        change=REBUILD,
        description="last-action encoding: `onehot` (MaxActions+1 inputs), `scalar` (one) or "
        "`none` (left out: for observations that already hold the whole state)",
    )

    def to_message(self) -> dict:
        """The keys a client sends to give a brain these values: every key of its algorithm
        and the shared ones (the other algorithm's would be refused, protocol 1.2)."""
        return {
            key: value
            for key, value in self.to_wire().items()
            if owner_of(_ALIASES[key]) in (None, self.algorithm)
        }

    # What the engine counts, whatever the algorithm: a learner's memory and a round's work.
    @property
    def buffer_capacity(self) -> int:
        """Transitions the learner holds: the replay buffer, or a PPO brain's rollout."""
        return self.rollout_steps if self.algorithm is Algorithm.PPO else self.buffer_size

    @property
    def capacity_key(self) -> str:
        return "RolloutSteps" if self.algorithm is Algorithm.PPO else "BufferSize"

    @property
    def step_samples(self) -> int:
        """Transitions one gradient step computes on: a batch, or a PPO brain's minibatch
        (its update takes RolloutSteps / MiniBatchSize of them a pass, a time slice at a
        time between the other brains' work, so a step is what the round budget weighs)."""
        return self.mini_batch_size if self.algorithm is Algorithm.PPO else self.batch_size

    @property
    def samples_key(self) -> str:
        return "MiniBatchSize" if self.algorithm is Algorithm.PPO else "BatchSize"

    @property
    def bounds(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(low, high) of each continuous action: ActionLow and ActionHigh, a single number
        given for all of them repeated."""
        n = self.continuous_actions
        return tuple(_each(self.action_low, n)), tuple(_each(self.action_high, n))


def _each(bound: tuple[float, ...], n: int) -> tuple[float, ...]:
    return bound * n if len(bound) == 1 else bound


HYPERPARAMETER_KEYS = Hyperparameters.wire_keys()
DEFAULT_HYPERPARAMETERS = Hyperparameters()
_FIELDS = Hyperparameters.model_fields


def change_of(name: str) -> Change:
    """What changing field ``name`` (snake_case) does to a running brain."""
    return Change(_FIELDS[name].json_schema_extra["change"])


def limit_of(name: str) -> str | None:
    """The Limits field that bounds field ``name``, if any."""
    return _FIELDS[name].json_schema_extra.get("limit")


REBUILD_KEYS = [f.alias for n, f in _FIELDS.items() if change_of(n) is Change.REBUILD]


def owner_of(name: str) -> Algorithm | None:
    """The algorithm that owns field ``name`` (snake_case); None: every algorithm's."""
    owner = _FIELDS[name].json_schema_extra.get("owner")
    return None if owner is None else Algorithm(owner)


# Each algorithm's own keys, as sent (PascalCase): a brain of another refuses them.
OWNED_KEYS = {
    algorithm: frozenset(f.alias for n, f in _FIELDS.items() if owner_of(n) is algorithm)
    for algorithm in Algorithm
}
_ALIASES = {f.alias: n for n, f in _FIELDS.items()} | {n: n for n in _FIELDS}


def changes(old: Hyperparameters, new: Hyperparameters) -> dict[Change, list[str]]:
    """What differs between ``old`` and ``new``, as "Key old -> new" lines by Change."""
    found: dict[Change, list[str]] = {Change.REBUILD: [], Change.TUNE: []}
    for name, field in _FIELDS.items():
        before, after = getattr(old, name), getattr(new, name)
        if before != after:
            found[change_of(name)].append(f"{field.alias} {before} -> {after}")
    return found


# NeuroStudio's own learner (2019): send these keys to get it instead of the defaults above.
NEUROSTUDIO_PROFILE = {
    "BufferSize": 200,
    "BatchSize": 32,
    "Epochs": 5,
    "Activation": "relu",
    "PrioritizedReplay": False,
    "ObsEncoding": "reduced",
    "ActionEncoding": "scalar",
    # The target network, Double DQN, Huber loss and clipping are the engine's (issue 13's
    # suite chose them); NeuroStudio fitted the online network's own targets with MSE.
    "Tau": 0.0,
    "TargetUpdate": 0,
    "DoubleDqn": False,
    "LossFunction": "mse",
    "GradClip": 0.0,
}


def resolve_hyperparameters(
    current: Hyperparameters, given: dict[str, Any], limits: Limits
) -> Hyperparameters:
    """The brain's hyperparameters after a message: ``current`` updated by ``given`` keys.

    Every check of hyperparameters alone is here: ranges, the engine's limits, and the rules
    between keys. Raises ProtocolError naming every bad key; ``current`` is never changed.
    """
    if not given:
        return current
    try:
        resolved = Hyperparameters.model_validate({**current.to_wire(), **given})
    except ValidationError as error:
        raise protocol_error_from(error, "bad hyperparameters") from None
    problems = _owned_by_another(resolved, given)
    if resolved.algorithm is not current.algorithm:
        # A new algorithm starts from its own defaults: none of the old one's keys lingers.
        owned = [n for n in _FIELDS if owner_of(n) not in (None, resolved.algorithm)]
        resolved = resolved.model_copy(
            update={n: getattr(DEFAULT_HYPERPARAMETERS, n) for n in owned}
        )
    if resolved.continuous_actions == 0:
        # Bounds of continuous actions no longer there: they go, unless this message sent
        # them (then they are refused: they bound nothing).
        sent = {_ALIASES.get(key) for key in given}
        stale = [n for n in ("action_low", "action_high") if n not in sent]
        resolved = resolved.model_copy(
            update={n: getattr(DEFAULT_HYPERPARAMETERS, n) for n in stale}
        )
    for excess in _above_limits(resolved, limits):
        problem = f"{excess.value} is above this engine's limit of {excess.bound}"
        if excess.unit:
            problem += f" {excess.unit} ({excess.flag})"
        problems.append(FieldProblem(field=excess.key, problem=problem))
    if problem := _batch_problem(resolved):
        if resolved.algorithm is Algorithm.PPO:
            field = "RolloutSteps" if "RolloutSteps" in given else "MiniBatchSize"
        else:
            field = "BufferSize" if "BufferSize" in given else "BatchSize"
        problems.append(FieldProblem(field=field, problem=problem))
    problems += _action_problems(resolved)
    # Asked for in this message with no target network: say so. (Where DoubleDqn is the
    # default and a game turns the target network off, it is plain DQN, as documented.) A
    # rule about what a message asks, so a brain's stored values never meet it: a brain made
    # with Tau 0 is stored with DoubleDqn true (stored_hyperparameters, issue 25).
    if (
        "DoubleDqn" in given
        and resolved.double_dqn
        and not (resolved.target_update or resolved.tau)
    ):
        problems.append(
            FieldProblem(
                field="DoubleDqn",
                problem="needs a target network (TargetUpdate > 0 or Tau > 0): without one "
                "the same weights pick and value the next action, which is plain DQN",
            )
        )
    if problems:
        raise ProtocolError("bad hyperparameters", problems)
    return resolved


class OverLimits(ProtocolError):
    """A checkpoint's hyperparameters, valid, above limits this engine was started with: a
    limit lowered since the brain was trained. The checkpoint is whole and is kept; it loads
    under the flag values in ``needed`` (flag -> the least value that loads it)."""

    def __init__(self, message: str, problems: list[FieldProblem], needed: dict[str, int]):
        super().__init__(message, problems)
        self.needed = needed


class NewerCheckpoint(OverLimits):
    """A checkpoint's hyperparameters with keys this engine does not know: written by a newer
    engine version, with hyperparameters added since. The checkpoint is whole and is kept; an
    engine version that knows the keys (an upgrade) loads it. ``unknown``: those keys.

    An OverLimits with nothing ``needed`` (no flag of this engine loads it), because that is
    the refusal the registry already makes of a whole checkpoint it cannot load as started:
    refuse the call, keep the checkpoint. A caller that must tell the two apart catches this
    class first."""

    def __init__(self, message: str, problems: list[FieldProblem], unknown: list[str]):
        super().__init__(message, problems, needed={})
        self.unknown = unknown


def stored_hyperparameters(values: Any, limits: Limits) -> Hyperparameters:
    """The hyperparameters a checkpoint's brain was trained with, from the
    ``Hyperparameters.to_wire()`` it wrote: equal to the brain's, whatever a client sent.

    Not a client's message (``resolve_hyperparameters``): its rules about what a message asks
    are not applied again, since the values are what they resolved to. Checked for what any
    brain's values are: the model's types and ranges and the rules between keys, else
    ProtocolError (no brain this engine makes: damage); then this engine's limits, else
    OverLimits (the checkpoint is whole: a limit was lowered since). Keys a checkpoint lacks,
    written before they existed, take their defaults, as on every resume before; keys it has
    that this engine lacks, written by a newer version, are NewerCheckpoint (whole: kept).
    """
    if unknown := _unknown_keys(values):
        raise _newer(unknown)
    try:
        hp = Hyperparameters.model_validate(values)
    except ValidationError as error:
        raise _not_valid(protocol_error_from(error, "").problems) from None
    if problem := _batch_problem(hp):
        field = "RolloutSteps" if hp.algorithm is Algorithm.PPO else "BufferSize"
        raise _not_valid([FieldProblem(field=field, problem=problem)])
    if problems := _action_problems(hp):
        raise _not_valid(problems)
    excesses = _above_limits(hp, limits)
    if not excesses:
        return hp
    problems = [
        FieldProblem(
            field=e.key,
            problem=f"the brain was trained with {e.value}{e.said_unit}, above this engine's "
            f"limit of {e.bound}{e.said_unit} ({e.flag}); the checkpoint is kept, and loads "
            f"with {e.flag} {e.needed} or more",
        )
        for e in excesses
    ]
    trained = ", ".join(f"{e.key} {e.value}{e.said_unit} ({e.flag} is {e.bound})" for e in excesses)
    needed = {e.flag: e.needed for e in excesses}  # one value of hyperparameters per limit
    flags = " ".join(f"{flag} {value}" for flag, value in needed.items())
    raise OverLimits(
        f"its checkpoint was trained above this engine's limits: {trained}. The checkpoint is "
        f"kept: restart the engine with {flags} (or more) to load it, or DeleteBrain to start "
        "this brain afresh",
        problems,
        needed,
    )


# What model_validate takes as a key: the wire's PascalCase, and (populate_by_name) the
# field's own name.
_KNOWN_KEYS = frozenset(HYPERPARAMETER_KEYS) | frozenset(_FIELDS)


def _unknown_keys(values: Any) -> list[str]:
    """The keys of ``values`` that name no hyperparameter of this engine. Checked before any
    value: a newer engine may also have widened a known key's range or added to its choices,
    so with an unknown key present no other problem proves damage."""
    if not isinstance(values, dict):
        return []  # not hyperparameters at all: model_validate names that as damage
    return [str(key) for key in values if key not in _KNOWN_KEYS]


def _newer(unknown: list[str]) -> NewerCheckpoint:
    keys = ", ".join(unknown)
    problems = [
        FieldProblem(
            field=key,
            problem="a hyperparameter this engine version does not know, written by a newer "
            "one; the checkpoint is kept, and an engine version that knows it loads it",
        )
        for key in unknown
    ]
    return NewerCheckpoint(
        f"its checkpoint was written by a newer engine version: its hyperparameters hold "
        f"{keys}, which this engine version does not know. The checkpoint is kept: upgrade the "
        f"engine to a version that knows {keys} to load it, or DeleteBrain to start this brain "
        "afresh",
        problems,
        unknown,
    )


def _not_valid(problems: list[FieldProblem]) -> ProtocolError:
    said = "; ".join(f"{p.field}: {p.problem}" for p in problems)
    return ProtocolError(f"its hyperparameters are not valid: {said}", problems)


class _Excess(NamedTuple):
    """A value above one of this engine's limits."""

    key: str  # the wire key
    value: str  # as said: "50000", "84 x 84"
    bound: int  # the limit's value now
    flag: str  # the flag that sets it
    needed: int  # the least value of that flag that allows this one
    unit: str = ""  # what the limit counts, where the value is not that count

    @property
    def said_unit(self) -> str:
        return f" {self.unit}" if self.unit else ""


def _above_limits(hp: Hyperparameters, limits: Limits) -> list[_Excess]:
    """The one test of hyperparameters against this engine's limits: each value above one."""
    found = []
    for name, field in _FIELDS.items():
        limit = limit_of(name)
        if limit is None or owner_of(name) not in (None, hp.algorithm):
            continue  # another algorithm's key: the brain does not use it
        value = getattr(hp, name)
        if limit is not None and value > (bound := getattr(limits, limit)):
            found.append(_Excess(field.alias, str(value), bound, flag_of(limit), value))
    if hp.obs_resize is not None:
        height, width = hp.obs_resize
        if height * width > limits.max_image_pixels:
            flag = flag_of("max_image_pixels")
            pixels = height * width
            found.append(
                _Excess(
                    "ObsResize",
                    f"{height} x {width}",
                    limits.max_image_pixels,
                    flag,
                    pixels,
                    "pixels",
                )
            )
    return found


def foreign_keys(hp: Hyperparameters, given: dict[str, Any]) -> list[str]:
    """The keys of ``given`` that belong to an algorithm other than ``hp``'s."""
    return [
        key
        for key in given
        if key in _ALIASES and owner_of(_ALIASES[key]) not in (None, hp.algorithm)
    ]


def _owned_by_another(hp: Hyperparameters, given: dict[str, Any]) -> list[FieldProblem]:
    """A key of an algorithm other than the brain's, with a value of its own: refused, never
    silently ignored (protocol 1.2). At its default it asks for nothing (a client that
    echoes ReceiveEngineInfo's Defaults sends every key): it is let through, and the
    registry says once that it is ignored. ``hp``: ``given`` applied, nothing reset yet."""
    problems = []
    for key in foreign_keys(hp, given):
        name = _ALIASES[key]
        owner = owner_of(name)
        if getattr(hp, name) != getattr(DEFAULT_HYPERPARAMETERS, name):
            problems.append(
                FieldProblem(
                    field=key,
                    problem=f"is a key of Algorithm {owner.value}, and this brain's Algorithm "
                    f"is {hp.algorithm.value}: leave it out (or send Algorithm {owner.value})",
                )
            )
    return problems


def _batch_problem(hp: Hyperparameters) -> str | None:
    """A rule between keys that every brain keeps (a client's call or a checkpoint's)."""
    if hp.algorithm is Algorithm.PPO:
        if hp.mini_batch_size <= hp.rollout_steps:
            return None
        return (
            f"MiniBatchSize {hp.mini_batch_size} is larger than RolloutSteps "
            f"{hp.rollout_steps}: a rollout must hold at least one minibatch"
        )
    if hp.buffer_size >= hp.batch_size:
        return None
    return (
        f"BufferSize {hp.buffer_size} is smaller than BatchSize {hp.batch_size}: the buffer "
        "must hold at least one batch"
    )


def _action_problems(hp: Hyperparameters) -> list[FieldProblem]:
    """The rules of the action space that every brain keeps (a client's call or a
    checkpoint's): some action, continuous ones only where the algorithm learns them, and
    bounds that fit them."""
    n = hp.continuous_actions
    if n == 0:
        if hp.max_actions == 0:
            return [
                FieldProblem(
                    field="MaxActions",
                    problem="is 0 and ContinuousActions is 0: the agent has no action to take "
                    "(MaxActions >= 1, or ContinuousActions for real-valued actions)",
                )
            ]
        return [
            FieldProblem(
                field=key,
                problem="bounds continuous actions, and this brain has none (ContinuousActions "
                "0): leave it out, or send ContinuousActions",
            )
            for key, name in (("ActionLow", "action_low"), ("ActionHigh", "action_high"))
            if getattr(hp, name) != getattr(DEFAULT_HYPERPARAMETERS, name)
        ]
    if hp.algorithm not in CONTINUOUS_ALGORITHMS:
        can = ", ".join(a.value for a in CONTINUOUS_ALGORITHMS)
        return [
            FieldProblem(
                field="ContinuousActions",
                problem=f"Algorithm {hp.algorithm.value} learns discrete actions only "
                f"(MaxActions); the algorithms that learn continuous actions: {can} (send "
                "Algorithm with it)",
            )
        ]
    problems = [
        FieldProblem(
            field=key,
            problem=f"has {len(bound)} numbers; it takes one (for every action) or "
            f"ContinuousActions {n}",
        )
        for key, bound in (("ActionLow", hp.action_low), ("ActionHigh", hp.action_high))
        if len(bound) not in (1, n)
    ]
    if problems:
        return problems
    low, high = hp.bounds
    below = [i + 1 for i in range(n) if not low[i] < high[i]]
    if below:
        return [
            FieldProblem(
                field="ActionHigh",
                problem=f"must be above ActionLow for every continuous action; it is not for "
                f"action(s) {', '.join(map(str, below[:8]))} (1-based)",
            )
        ]
    return []
