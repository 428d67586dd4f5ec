"""Export a saved brain's greedy policy as ONNX, for inference inside a game build.

    neurostudio-export --state-dir DIR --agent NAME --out FILE.onnx
    python -m server.learning.export --state-dir DIR --agent NAME --out FILE.onnx

The file has one input, ``observations`` (float32, batch x inputs: the brain's own encoding
of an observation followed by its encoding of the last action, as docs/EXPORT.md spells out),
and two outputs: ``q_values`` (batch x MaxActions; a PPO brain's: ``logits``, its policy's) and
``action`` (int64, 1-based, as the engine answers: the most likely); a brain with
ContinuousActions has ``continuous_action`` (batch x ContinuousActions: the policy's means,
clipped and scaled into ActionLow..ActionHigh), and none of the first two if MaxActions is 0.
It is the network the engine's Predict answers with: a dueling head folded into one layer,
noisy layers as their means, a PPO brain's actor.

Why the graph is written here, layer by layer, rather than traced by ``torch.onnx.export``:
PyTorch 2.9 and later export through the dynamo exporter, which needs onnxscript and traces
torch code; the engine's answering weights are plain matrices already
(``server/common/weights.py``), so a graph of Gemm and activation nodes built with onnx's own
helpers is exactly them, needs only the ``onnx`` package, and cannot drift from what the engine
computes. The command then checks the file (onnx.checker) and runs it in onnxruntime against the
engine's own NumPy forward pass on a set of states, and says how they compare.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from protocol.hyperparameters import ActionEncoding, Algorithm, Hyperparameters, ObsEncoding
from server import ENGINE_NAME, __version__
from server.common.continuous import to_bounds
from server.common.encoding import action_width, encode_states, last_action_encoding
from server.common.weights import Weights, from_arrays, q_values
from server.storage import checkpoints, statedir

CONTINUOUS = "continuous_action"  # the output of a policy's continuous actions
OPSET = 15  # Unity Sentis reads opsets 7-15; these ops are unchanged since 13
CHECK_STATES = 256
TOLERANCE = 1e-5


def scores_name(hp: Hyperparameters) -> str:
    """The output that scores each action: a DQN's Q-values, a PPO policy's logits (softmax
    gives its probabilities; their argmax is Predict's answer)."""
    return "logits" if hp.algorithm is Algorithm.PPO else "q_values"


def build_model(weights: Weights, hp: Hyperparameters, obs_width: int) -> onnx.ModelProto:
    """The greedy policy of ``weights`` as an ONNX model. An image brain's has a second
    input, ``frames`` (float32, batch x C x H x W, pixel values 0..255: its FrameStack frames,
    channel after channel, oldest first), and ``observations`` is then its
    VectorObservations followed by the last action."""
    inputs = obs_width + action_width(hp)
    nodes, initializers, x = [], [], "observations"
    graph_inputs = [
        helper.make_tensor_value_info("observations", TensorProto.FLOAT, ["batch", inputs])
    ]
    if weights.image is not None and inputs == 0:
        graph_inputs = []  # frames alone: no VectorObservations, no last action
    if weights.image is not None:
        graph_inputs.insert(
            0, helper.make_tensor_value_info("frames", TensorProto.FLOAT, ["batch", *weights.image])
        )
        x = _convolutions(weights, nodes, initializers, joined=inputs > 0)
    last = len(weights.matrices) - 1
    hidden = zip(weights.matrices[:last], weights.biases[:last], strict=True)
    for i, (matrix, bias) in enumerate(hidden):
        initializers += [
            numpy_helper.from_array(np.asarray(matrix, np.float32), f"W{i}"),
            numpy_helper.from_array(np.asarray(bias, np.float32), f"b{i}"),
        ]
        nodes.append(helper.make_node("Gemm", [x, f"W{i}", f"b{i}"], [f"z{i}"]))
        x = f"h{i}"
        nodes.append(_activation(weights.activation, f"z{i}", x))
    outputs = _heads(weights, hp, x, nodes, initializers)
    graph = helper.make_graph(nodes, "neurostudio_policy", graph_inputs, outputs, initializers)
    model = helper.make_model(
        graph,
        producer_name=ENGINE_NAME,
        producer_version=__version__,
        opset_imports=[helper.make_opsetid("", OPSET)],
    )
    model.ir_version = 8  # what onnxruntime and game engines' runtimes (NNE, Sentis) read
    frame_shape = None
    if weights.image is not None:
        channels, height, width = weights.image
        frame_shape = (channels // hp.frame_stack, height, width)
    layout = input_layout(hp, obs_width, frame_shape)
    helper.set_model_props(model, {"neurostudio.input": json.dumps(layout)})
    return model


def _heads(weights: Weights, hp: Hyperparameters, x: str, nodes: list, initializers: list) -> list:
    """The last layer, split by what it answers: the scores of the discrete actions and the
    ``action`` they give, and a policy's continuous actions, its means clipped and scaled
    into ActionLow..ActionHigh as Predict answers them. Their graph outputs."""
    matrix, bias = (np.asarray(a, np.float32) for a in (weights.matrices[-1], weights.biases[-1]))
    discrete, outputs = hp.max_actions, []
    if discrete:
        initializers += [
            numpy_helper.from_array(matrix[:, :discrete].copy(), "W_scores"),
            numpy_helper.from_array(bias[:discrete].copy(), "b_scores"),
            numpy_helper.from_array(np.array(1, np.int64), "one"),
        ]
        nodes += [
            helper.make_node("Gemm", [x, "W_scores", "b_scores"], [scores_name(hp)]),
            helper.make_node("ArgMax", [scores_name(hp)], ["best"], axis=1, keepdims=0),
            helper.make_node("Add", ["best", "one"], ["action"]),  # keys are 1..MaxActions
        ]
        outputs += [
            helper.make_tensor_value_info(scores_name(hp), TensorProto.FLOAT, ["batch", discrete]),
            helper.make_tensor_value_info("action", TensorProto.INT64, ["batch"]),
        ]
    if hp.continuous_actions:
        low, high = (np.array(bound, np.float32) for bound in hp.bounds)
        initializers += [
            numpy_helper.from_array(matrix[:, discrete:].copy(), "W_means"),
            numpy_helper.from_array(bias[discrete:].copy(), "b_means"),
            numpy_helper.from_array(np.array(-1, np.float32), "minus_one"),
            numpy_helper.from_array(np.array(1, np.float32), "plus_one"),
            numpy_helper.from_array((high - low) / 2, "half_span"),
            numpy_helper.from_array((high + low) / 2, "middle"),
        ]
        nodes += [
            helper.make_node("Gemm", [x, "W_means", "b_means"], ["means"]),
            helper.make_node("Clip", ["means", "minus_one", "plus_one"], ["clipped"]),
            helper.make_node("Mul", ["clipped", "half_span"], ["spread"]),
            helper.make_node("Add", ["spread", "middle"], [CONTINUOUS]),
        ]
        outputs.append(
            helper.make_tensor_value_info(
                CONTINUOUS, TensorProto.FLOAT, ["batch", hp.continuous_actions]
            )
        )
    return outputs


def _convolutions(weights: Weights, nodes: list, initializers: list, joined: bool) -> str:
    """Nodes from ``frames`` through the convolutions, joined to ``observations``: the name
    of the joined row."""
    initializers.append(numpy_helper.from_array(np.array(1 / 255, np.float32), "scale"))
    nodes.append(helper.make_node("Mul", ["frames", "scale"], ["c_in"]))
    x = "c_in"
    layers = zip(weights.kernels, weights.kernel_biases, weights.strides, strict=True)
    for i, (kernel, bias, stride) in enumerate(layers):
        initializers += [
            numpy_helper.from_array(np.asarray(kernel, np.float32), f"K{i}"),
            numpy_helper.from_array(np.asarray(bias, np.float32), f"kb{i}"),
        ]
        nodes += [
            helper.make_node("Conv", [x, f"K{i}", f"kb{i}"], [f"c{i}"], strides=[stride] * 2),
            helper.make_node("Relu", [f"c{i}"], [f"r{i}"]),
        ]
        x = f"r{i}"
    nodes.append(helper.make_node("Flatten", [x], ["features"], axis=1))
    if not joined:
        return "features"
    nodes.append(helper.make_node("Concat", ["features", "observations"], ["joined"], axis=1))
    return "joined"


def _activation(name: str, x: str, out: str) -> onnx.NodeProto:
    if name == "elu":
        return helper.make_node("Elu", [x], [out], alpha=1.0)
    return helper.make_node({"relu": "Relu", "tanh": "Tanh"}[name], [x], [out])


def input_layout(hp: Hyperparameters, obs_width: int, frame_shape: tuple | None = None) -> dict:
    """How a game builds the ``observations`` row: written into the file's metadata too."""
    if hp.obs_encoding is ObsEncoding.REDUCED:
        observation = f"1 input: int(digits) / {hp.obs_reducer} (lists of numbers: as given)"
    else:
        observation = f"{obs_width} inputs: each digit as a number 0..9, or each number as given"
    last = {
        ActionEncoding.ONEHOT: f"{hp.max_actions + 1} inputs: 1 at LastAction (0 = none yet)",
        ActionEncoding.SCALAR: f"1 input: LastAction / {hp.max_actions}",
        ActionEncoding.NONE: "none",
    }[last_action_encoding(hp)]
    layout = {
        "inputs": obs_width + action_width(hp),
        "observation": observation,
        "last_action": last,
        "max_actions": hp.max_actions,
    }
    if frame_shape is not None:
        channels, height, width = frame_shape
        layout["observation"] = f"{obs_width} inputs: the VectorObservations, as given"
        layout["frames"] = (
            f"float32 [batch, {channels * hp.frame_stack}, {height}, {width}]: the last "
            f"{hp.frame_stack} frames ({channels} channel(s) each, after ObsResize and "
            "ObsGrayscale), oldest first, pixel values 0..255"
        )
    return layout


def check(model: onnx.ModelProto, weights: Weights, hp: Hyperparameters, obs_width: int):
    """onnx.checker, then onnxruntime against the engine's forward pass on random states:
    (states, actions that differ, largest Q-value difference)."""
    import onnxruntime

    onnx.checker.check_model(model, full_check=True)
    rng = np.random.default_rng(0)
    features = rng.integers(0, 10, (CHECK_STATES, obs_width)).astype(np.float32)
    if obs_width == 1 and hp.obs_encoding is ObsEncoding.REDUCED:
        features = rng.random((CHECK_STATES, 1), dtype=np.float32)
    last_actions = rng.integers(0, hp.max_actions + 1, CHECK_STATES)  # MaxActions 0: all 0
    states = encode_states(features, last_actions, hp)
    session = onnxruntime.InferenceSession(
        model.SerializeToString(), providers=["CPUExecutionProvider"]
    )
    feed = {"observations": states} if states.shape[1] else {}
    if weights.image is not None:
        frames = rng.integers(0, 256, (CHECK_STATES, *weights.image)).astype(np.float32)
        feed["frames"] = frames
        states = np.concatenate([frames.reshape(CHECK_STATES, -1), states], axis=1)
    found = dict(zip([o.name for o in session.get_outputs()], session.run(None, feed), strict=True))
    expected = q_values(weights, states)
    differing, largest = 0, 0.0
    if hp.max_actions:
        scores = expected[:, : hp.max_actions]
        differing = int(np.sum(found["action"] != np.argmax(scores, axis=1) + 1))
        largest = float(np.max(np.abs(found[scores_name(hp)] - scores)))
    if hp.continuous_actions:
        values = to_bounds(expected[:, hp.max_actions :], hp)
        largest = max(largest, float(np.max(np.abs(found[CONTINUOUS] - values) / _spans(hp))))
    return CHECK_STATES, differing, largest


def _spans(hp: Hyperparameters) -> np.ndarray:
    """Each continuous action's width: the check compares values as fractions of it."""
    low, high = hp.bounds
    return np.array(high, np.float64) - np.array(low, np.float64)


def outputs_text(hp: Hyperparameters) -> str:
    """The file's outputs, in words."""
    said = []
    if hp.max_actions:
        said.append(
            f"'{scores_name(hp)}' [batch, {hp.max_actions}] and 'action' (int64, "
            f"1..{hp.max_actions}: the most likely action)"
        )
    if hp.continuous_actions:
        said.append(
            f"'{CONTINUOUS}' [batch, {hp.continuous_actions}] (the policy's means, clipped "
            "into ActionLow..ActionHigh, as Predict answers)"
        )
    return " and ".join(said)


def export(state_dir: Path, agent: str, out: Path) -> str:
    """Write ``out`` from the agent's newest checkpoint; the check's result, in words.
    CheckpointError or ValueError if there is nothing to export or it does not check."""
    checkpoint = checkpoints.newest(checkpoints.folder_for(state_dir, agent))
    if checkpoint is None:
        raise ValueError(f"no checkpoint of brain '{agent}' in {state_dir}")
    meta = checkpoints.read_meta(checkpoint)
    hp = Hyperparameters.model_validate(meta["hyperparameters"])
    obs_width = int(meta["obs_width"])
    snapshot = from_arrays(
        checkpoints.read_tensors(checkpoint, meta, checkpoints.ANSWER), hp.activation.value
    )
    model = build_model(snapshot.greedy, hp, obs_width)
    states, differing, largest = check(model, snapshot.greedy, hp, obs_width)
    if differing or largest > TOLERANCE:
        raise ValueError(
            f"the exported model does not match the engine: {differing} of {states} actions "
            f"differ, outputs by up to {largest:.2e}"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, out)
    frame_shape = meta.get("frame_shape")
    layout = input_layout(hp, obs_width, tuple(frame_shape) if frame_shape else None)
    frames = f"input 'frames': {layout['frames']}.\n" if "frames" in layout else ""
    return (
        f"wrote {out} ({out.stat().st_size:,} bytes) from {checkpoint}: brain '{agent}', "
        f"Step {meta['step']}, ModelVersion {meta['model_version']}.\n"
        f"checked: onnx.checker passed; on {states} states onnxruntime answers as the engine "
        f"on all of them, its outputs within {largest:.1e} (tolerance "
        f"{TOLERANCE:g}).\n"
        f"{frames}input 'observations': float32 [batch, {layout['inputs']}] = the observation "
        f"({layout['observation']}) then the last action ({layout['last_action']}); outputs "
        f"{outputs_text(hp)}."
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="neurostudio-export", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument(
        "--state-dir",
        type=Path,
        default=statedir.DEFAULT_STATE_DIR,
        help="the engine's --state-dir (default: %(default)s)",
    )
    parser.add_argument("--agent", required=True, help="the brain's name")
    parser.add_argument("--out", type=Path, required=True, help="the .onnx file to write")
    args = parser.parse_args(argv)
    try:
        print(export(args.state_dir, args.agent, args.out))
    except (checkpoints.CheckpointError, ValueError) as error:
        print(f"neurostudio-export: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
