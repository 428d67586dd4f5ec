"""What a brain costs, counted before anything is allocated, and the budgets it must fit.

Each size a game sends has a limit of its own (``protocol/limits.py``), but their products do
not: at the limits a brain would have 8.4 million parameters, a replay buffer of 8 GiB and
rounds of seconds, and a few hundred such brains would take any machine. The budgets bound
the products, per brain (parameters, round cost, replay bytes) and over all brains (memory),
and a refusal says which budget, what was asked, and how much room there is.
"""

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from protocol.hyperparameters import Algorithm, Hyperparameters
from protocol.limits import Limits
from protocol.wire import FieldProblem, ProtocolError
from server.common import convspec
from server.common.encoding import action_width, stacked_shape, uses_convolutions
from server.common.frames import frame_room, rollout_frame_room
from server.learning.dqn.replay import allocated_bytes
from server.learning.shared.demos import demo_bytes

Frame = tuple[int, int, int] | None  # an image brain's frames, (C, H, W); None for an MLP

# Copies of a brain's parameters that live as long as it does: in its training process the
# network, its gradients, Adam's two moments, a target network (counted always: TargetUpdate
# can be turned on without a rebuild) and the last finite snapshot kept for recoveries; on the
# event loop the snapshot that answers, and one more on its way through the pipe.
PARAMETER_COPIES = 8
FLOAT_BYTES = 4
# The event loop keeps each transition of a vector brain that no checkpoint holds yet, as many
# as its buffer, for a training process that is lost (server/brains/brain.py's journal): its two
# observations (float32) and about this much of Python objects around them (measured with
# tracemalloc at widths 4, 32 and 256: 350 to 360 bytes). An image brain's frames wait in
# memory only until the next journal write (server/storage/wal.py), and are not counted.
JOURNAL_ENTRY_BYTES = 360


class Cost(NamedTuple):
    parameters: int
    round_cost: int  # Epochs x BatchSize x parameters (or a PPO update's unsliced start)
    replay_bytes: int  # the buffer's whole allocation
    memory_bytes: int  # what the brain counts against the engine's memory budget
    demo_bytes: int = 0  # its demonstrations' store, whole (checkpoints always hold them)


def _convolutions(hp: Hyperparameters, frame: Frame) -> tuple[int, int, int]:
    """An image brain's convolutions: (parameters, multiply-adds per state, features out)."""
    image = stacked_shape(frame, hp)
    if not uses_convolutions(hp):
        return 0, 0, math.prod(image)
    return (
        convspec.parameters(*image),
        convspec.multiply_adds(*image),
        math.prod(convspec.output_shape(*image)),
    )


def parameter_count(hp: Hyperparameters, obs_width: int, frame: Frame = None) -> int:
    """Weights and biases of the brain's network (noisy layers have a scale for each); an
    image brain's (``frame``: one frame's (C, H, W)) with its convolutions."""
    per_value = 2 if hp.noisy_nets else 1
    convolutions, features = 0, 0
    if frame is not None:
        convolutions, _, features = _convolutions(hp, frame)
    total, width = 0, features + obs_width + action_width(hp)
    for _ in range(hp.layers):
        total += (width + 1) * hp.nodes
        width = hp.nodes
    if hp.algorithm is Algorithm.PPO:  # an actor and a critic of the same shape
        outputs = hp.max_actions + hp.continuous_actions + 1  # and the critic's value
        return convolutions + 2 * total + (width + 1) * outputs + hp.continuous_actions
    outputs = hp.max_actions + (1 if hp.dueling else 0)  # a dueling head adds V(s)
    return convolutions + per_value * (total + (width + 1) * outputs)


def replay_bytes(hp: Hyperparameters, replay_room: int, obs_width: int, frame: Frame) -> int:
    """What a buffer of ``replay_room`` transitions allocates. An image brain's names each
    state by its FrameStack frames' serials, and keeps the frames once, in a ring a little
    larger than the buffer (``server/common/frames.py``)."""
    if frame is None:
        return allocated_bytes(replay_room, obs_width)
    refs = allocated_bytes(replay_room, hp.frame_stack, np.int64)
    on_policy = hp.algorithm is Algorithm.PPO  # its ring: two frames a rollout's transition
    room = rollout_frame_room(replay_room) if on_policy else frame_room(replay_room)
    return refs + room * frame_bytes(frame, obs_width)


def journal_bytes(replay_room: int, obs_width: int, frame: Frame) -> int:
    """What the event loop's journal of a brain holds at most (``JOURNAL_ENTRY_BYTES``)."""
    if frame is not None:
        return 0
    return replay_room * (JOURNAL_ENTRY_BYTES + 2 * FLOAT_BYTES * obs_width)


def frame_bytes(frame: tuple[int, int, int], obs_width: int) -> int:
    """One stored frame: its uint8 pixels, its float32 VectorObservations and its serial."""
    return math.prod(frame) + FLOAT_BYTES * obs_width + 8


def cost_of(
    hp: Hyperparameters,
    obs_width: int,
    replay_room: int,
    frame: Frame = None,
    journal: bool = True,
    demos: bool = False,
) -> Cost:
    """``replay_room``: the transitions its buffer's arrays hold (the largest BufferSize asked
    for since the buffer was made: a smaller one does not give memory back). ``journal``:
    whether the engine keeps its transitions for a lost training process (not with --ray).
    ``demos``: it holds demonstrations, or the call being checked brings its first."""
    parameters = parameter_count(hp, obs_width, frame)
    replay = replay_bytes(hp, replay_room, obs_width, frame)
    inputs = obs_width + action_width(hp)
    samples = hp.step_samples
    per_sample = parameters
    # A round's batch: its observations and states, and each layer's activations and their
    # gradients, forward and backward; a PPO brain's update holds its rollout's states too.
    batch = samples * (2 * (obs_width + inputs) + 4 * (hp.layers * hp.nodes + hp.max_actions))
    held = hp.rollout_steps if hp.algorithm is Algorithm.PPO else 0
    batch += held * 2 * inputs
    if frame is not None:
        _, multiply_adds, features = _convolutions(hp, frame)
        # Convolutions cost far more than their parameters: a round counts multiply-adds.
        per_sample = multiply_adds + parameters
        pixels = math.prod(stacked_shape(frame, hp))
        batch += samples * 2 * (3 * pixels + 4 * features)  # states, convs' activations
        batch += held * 2 * (pixels + features)  # the update's start: its rollout at once
    # A round of DemoPretrainSteps is not weighed: each of its steps is a batch, and the
    # trainer runs them a time slice at a time between other brains' work.
    round_cost = max(hp.epochs * samples, update_start(hp)) * per_sample
    # Demonstrations: a store apart, allocated by the first one and counted whole from then
    # on (as a buffer is), with their journal.
    demo_room = hp.demo_buffer_size if demos else 0
    demo = demo_bytes(demo_room, obs_width, hp.continuous_actions)
    memory = (
        replay
        + demo
        + (journal_bytes(replay_room + demo_room, obs_width, frame) if journal else 0)
        + PARAMETER_COPIES * FLOAT_BYTES * parameters
        + FLOAT_BYTES * batch
    )
    return Cost(parameters, round_cost, replay, memory, demo)


# A PPO update's start goes over its whole rollout at once (not sliced): the critic on the
# states and on the next states, the actor on the states.
ROLLOUT_PASSES = 3


def update_start(hp: Hyperparameters) -> int:
    """States a round's unsliced start computes on (a PPO update's passes over its rollout;
    a DQN round has none beyond its batch)."""
    return ROLLOUT_PASSES * hp.rollout_steps if hp.algorithm is Algorithm.PPO else 0


def check_brain(
    name: str, cost: Cost, hp: Hyperparameters, width: int, limits: Limits, frame: Frame = None
) -> None:
    """The per-brain budgets. Raises ProtocolError naming each that ``cost`` is over."""
    errors = []
    if cost.parameters > limits.max_parameters:
        fits = _largest(
            lambda n: parameter_count(_with(hp, nodes=n), width, frame),
            limits.max_nodes,
            limits.max_parameters,
        )
        room = (
            f"at Layers {hp.layers}, Nodes up to {fits} fit"
            if fits
            else "even Nodes 1 does not fit: fewer Layers, a shorter observation or fewer "
            "MaxActions" + (" (or smaller frames: ObsResize)" if frame else "")
        )
        inputs = f"{width} observation inputs"
        if frame is not None:
            _, _, features = _convolutions(hp, frame)
            inputs = f"{features:,} features of the frames and {width} numbers"
        errors.append(
            (
                "Nodes",
                f"Layers {hp.layers} x Nodes {hp.nodes} on {inputs} and "
                f"{hp.max_actions} actions is {cost.parameters:,} parameters, above this "
                f"engine's budget of {limits.max_parameters:,} per brain (--max-parameters): "
                f"{room}",
            )
        )
    elif cost.round_cost > limits.max_round_cost:
        errors.append(_round_problem(cost, hp, limits, frame))
    if cost.replay_bytes > limits.max_replay_bytes:
        fits = _largest(
            lambda n: replay_bytes(hp, n, width, frame),
            limits.max_buffer_size,
            limits.max_replay_bytes,
        )
        each = f"{width} inputs" if frame is None else f"{math.prod(frame):,}-byte frames"
        size = "observation width" if frame is None else "frame size"
        key = hp.capacity_key
        errors.append(
            (
                key,
                f"a buffer of {hp.buffer_capacity:,} transitions of {each} takes "
                f"{_bytes(cost.replay_bytes)}, above this engine's budget of "
                f"{_bytes(limits.max_replay_bytes)} per brain (--max-replay-bytes): {key} "
                f"up to {fits:,} fits at this {size}",
            )
        )
    if errors:
        raise ProtocolError(
            f"brain '{name}' would be over budget: {', '.join(f for f, _ in errors)}",
            [FieldProblem(field=field, problem=problem) for field, problem in errors],
        )


def check_engine(name: str, needed: int, others: int, count: int, limits: Limits) -> None:
    """The engine's memory budget: ``needed`` bytes for this brain, ``others`` held by the
    ``count`` other brains."""
    budget = limits.memory_budget
    if needed + others <= budget:
        return
    left = max(0, budget - others)
    raise ProtocolError.single(
        "Agent",
        f"brain '{name}' needs {_bytes(needed)}, and the engine's memory budget of "
        f"{_bytes(budget)} (--memory-budget) has {_bytes(left)} left ({count} other brains "
        "hold the rest): make it smaller (BufferSize, DemoBufferSize where it has "
        "demonstrations, Nodes, Layers) or delete brains that are no longer needed "
        "(DeleteBrain)",
    )


def _with(hp: Hyperparameters, **update: int) -> Hyperparameters:
    return hp.model_copy(update=update)


def _largest(size: Callable[[int], int], upper: int, budget: int) -> int:
    """The largest n in 1..upper with size(n) <= budget (size grows with n); 0 if none."""
    low, high = 0, upper
    while low < high:
        middle = (low + high + 1) // 2
        if size(middle) <= budget:
            low = middle
        else:
            high = middle - 1
    return low


def _bytes(count: int) -> str:
    if count < 1024:
        return f"{count} B"
    exponent = min(int(math.log(count, 1024)), 4)
    return f"{count / 1024**exponent:.1f} {('B', 'KiB', 'MiB', 'GiB', 'TiB')[exponent]}"


def _round_problem(cost: Cost, hp: Hyperparameters, limits: Limits, frame: Frame) -> tuple:
    """A round above --max-round-cost: which keys to lower, to what. The cost is the larger of
    its Epochs steps and (a PPO brain's) its update's start: each over the budget is said."""
    samples, key = hp.step_samples, hp.samples_key
    per_state = cost.round_cost // max(hp.epochs * samples, update_start(hp))
    what = "parameters" if frame is None else "multiply-adds and parameters"
    budget = limits.max_round_cost
    said, field = [], "Epochs"
    if update_start(hp) * per_state > budget:
        field = "RolloutSteps"
        fits = budget // (ROLLOUT_PASSES * per_state)
        said.append(
            f"a PPO update starts with {ROLLOUT_PASSES} passes over its RolloutSteps "
            f"{hp.rollout_steps} states x {per_state:,} {what}, "
            f"{update_start(hp) * per_state:.3g}: RolloutSteps up to {fits} fit"
            + (" (and MiniBatchSize at most that)" if fits < hp.mini_batch_size else "")
        )
    if hp.epochs * samples * per_state > budget:
        epochs = budget // (samples * per_state)
        room = (
            f"Epochs up to {epochs} at {key} {samples}"
            if epochs
            else f"{key} up to {budget // per_state} at Epochs 1"
        )
        said.append(
            f"a round of Epochs {hp.epochs} x {key} {samples} x {per_state:,} {what} costs "
            f"{hp.epochs * samples * per_state:.3g}: {room} fit"
        )
    return (
        field,
        "; ".join(said) + f"; above this engine's budget of {budget:.3g} per round "
        "(--max-round-cost)",
    )
