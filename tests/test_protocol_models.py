"""protocol/: key normalisation, decode, hyperparameter resolution, transition checks."""

import json

import pytest
from harness import load_fixture

from protocol.hyperparameters import (
    DEFAULT_HYPERPARAMETERS,
    HYPERPARAMETER_KEYS,
    NEUROSTUDIO_PROFILE,
    REBUILD_KEYS,
    ActionEncoding,
    Change,
    Hyperparameters,
    ObsEncoding,
    changes,
    resolve_hyperparameters,
)
from protocol.inbound import (
    AgentRequest,
    CallLearningEngine,
    GetStatus,
    Predict,
    check_predict,
    decode,
    resolve_previous,
)
from protocol.keys import MAX_KEY_LENGTH, key_index, normalise_key, shown_key
from protocol.limits import Limits
from protocol.outbound import ErrorReply, Prediction
from protocol.wire import FieldProblem, ProtocolError

LIMITS = Limits()
HEX32 = "9F3C0123456789ABCDEF0123456789AB"
FIXTURE_HP = {
    "Gamma": 0.8,
    "BufferSize": 200,
    "BatchSize": 32,
    "Epochs": 5,
    "LearningRate": 0.001,
    "Nodes": 64,
    "Layers": 2,
    "MaxActions": 8,
    "ObsReducer": 10000,
}


def problems(error: ProtocolError) -> dict[str, str]:
    return {p.field: p.problem for p in error.problems}


# -- keys -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "key",
    [
        "LearningRate",
        "learningRate",
        "learningrate",
        "LEARNINGRATE",
        "learning_rate",
        "Learning Rate",
        " LearningRate ",
        "Learning_Rate",
        f"LearningRate_7_{HEX32}",
        f"LearningRate_32_{HEX32.lower()}",
        f"learning_rate_7_{HEX32}",
    ],
)
def test_every_spelling_normalises_to_one_key(key) -> None:
    assert len(HEX32) == 32
    assert normalise_key(key) == "learningrate"


def test_only_a_real_unreal_suffix_is_stripped() -> None:
    assert normalise_key("Nodes_35_" + "0" * 31) == "nodes350" + "0" * 30  # 31 hex: kept
    assert normalise_key("Nodes_x_" + "0" * 32) != "nodes"
    assert normalise_key("Nodes_35_" + "G" * 32) != "nodes"
    assert normalise_key("Nodes_35_" + "A" * 32) == "nodes"


def test_key_index_maps_to_canonical_spelling() -> None:
    index = key_index(["LearningRate", "MaxActions"])
    assert index == {"learningrate": "LearningRate", "maxactions": "MaxActions"}


# -- decode -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("fixture", "agent", "reward", "obs"),
    [
        ("call_blueprint.json", "NPC_Dog", 0.0, "1011"),
        ("call_unreal_untrimmed.json", "default", 1.0, "1101"),
        ("call_as_json_string.json", "NPC_Dog", 0.0, "1011"),
    ],
)
def test_decode_each_fixture(fixture, agent, reward, obs) -> None:
    decoded = decode(CallLearningEngine, load_fixture(fixture), LIMITS)
    call = decoded.message
    assert isinstance(call, CallLearningEngine)
    assert call.agent == agent
    assert (call.last_action, call.action_selected, call.reward) == (7, 4, reward)
    assert (call.observations, call.previous_observations) == (obs, obs)
    assert (call.done, call.truncated) == (False, False)
    assert decoded.unknown_keys == ()
    assert set(decoded.hyperparameters) == set(FIXTURE_HP)
    hp = resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, decoded.hyperparameters, LIMITS)
    for key, value in FIXTURE_HP.items():
        assert hp.to_wire()[key] == value, key


def test_fixture_values_stay_raw_until_resolved() -> None:
    """The JSON-string fixture's hyperparameters are strings until resolve converts them."""
    decoded = decode(CallLearningEngine, load_fixture("call_as_json_string.json"), LIMITS)
    assert decoded.hyperparameters["Gamma"] == "0.8"
    hp = resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, decoded.hyperparameters, LIMITS)
    assert hp.gamma == 0.8 and hp.buffer_size == 200 and isinstance(hp.buffer_size, int)


def test_decode_json_string_payload() -> None:
    payload = json.dumps({"Agent": "a", "ActionSelected": 2, "Reward": -1, "Observations": [1, 2]})
    call = decode(CallLearningEngine, payload, LIMITS).message
    assert call.agent == "a" and call.action_selected == 2 and call.reward == -1.0
    assert call.observations == (1.0, 2.0)
    assert call.previous_observations is None


def test_decode_strings_for_numbers_and_booleans() -> None:
    payload = {
        "ActionSelected": "3",
        "Reward": "-0.5",
        "Done": "true",
        "Truncated": "false",
        "Observations": " 0101 ",
    }
    call = decode(CallLearningEngine, payload, LIMITS).message
    assert (call.action_selected, call.reward, call.done, call.truncated) == (3, -0.5, True, False)
    assert call.observations == "0101"  # surrounding spaces dropped
    assert call.agent == "default" and call.last_action == 0


def test_decode_reports_unknown_keys_and_splits_hyperparameters() -> None:
    payload = {
        "ActionSelected": 1,
        "Reward": 0,
        "Observations": "1",
        "Curiosity": 1,
        "learning_rate": "0.01",
    }
    decoded = decode(CallLearningEngine, payload, LIMITS)
    assert decoded.unknown_keys == ("Curiosity",)
    assert decoded.hyperparameters == {"LearningRate": "0.01"}


def test_hyperparameters_are_unknown_keys_of_other_events() -> None:
    decoded = decode(Predict, {"Observations": "1", "LearningRate": 0.1}, LIMITS)
    assert decoded.unknown_keys == ("LearningRate",) and decoded.hyperparameters == {}


@pytest.mark.parametrize(
    ("payload", "kind"),
    [([1, 2], "a list"), (5, "a number"), (2.5, "a number"), (True, "a boolean")],
)
def test_decode_refuses_payloads_that_are_not_objects(payload, kind) -> None:
    with pytest.raises(ProtocolError) as caught:
        decode(CallLearningEngine, payload, LIMITS)
    assert problems(caught.value) == {
        "(payload)": f"must be a JSON object (or a string holding one), not {kind}"
    }


def test_decode_refuses_a_string_that_is_not_json() -> None:
    with pytest.raises(ProtocolError) as caught:
        decode(CallLearningEngine, "{Reward: 1}", LIMITS)
    assert list(problems(caught.value)) == ["(payload)"]
    assert "not a JSON object" in problems(caught.value)["(payload)"]


def test_decode_refuses_what_cannot_be_json() -> None:
    with pytest.raises(ProtocolError) as caught:
        decode(CallLearningEngine, {"Reward": object()}, LIMITS)
    assert problems(caught.value) == {"(payload)": "is not JSON"}


def test_decode_payload_size_limit() -> None:
    limits = Limits(max_payload_bytes=256)
    payload = {"ActionSelected": 1, "Reward": 0, "Observations": "1" * 180}
    decode(CallLearningEngine, payload, limits)  # under the limit
    payload["Observations"] = "1" * 300
    for form in (payload, json.dumps(payload)):
        with pytest.raises(ProtocolError) as caught:
            decode(CallLearningEngine, form, limits)
        problem = problems(caught.value)["(payload)"]
        assert "above this engine's limit of 256" in problem


def test_decode_none_is_an_empty_object() -> None:
    assert decode(GetStatus, None, LIMITS).message.agent is None
    assert decode(AgentRequest, None, LIMITS).message.agent == "default"


def test_field_problems_name_the_key_and_the_value() -> None:
    payload = {"ActionSelected": 0, "Reward": "nan", "Observations": "10a1", "Agent": "a/b"}
    with pytest.raises(ProtocolError) as caught:
        decode(CallLearningEngine, payload, LIMITS)
    found = problems(caught.value)
    assert set(found) == {"ActionSelected", "Reward", "Observations", "Agent"}
    assert (
        "(got 0)" in found["ActionSelected"]
        and "greater than or equal to 1" in found["ActionSelected"]
    )
    assert "finite" in found["Reward"] and "'nan'" in found["Reward"]
    assert found["Observations"].startswith("must be a string of digits")
    assert "'10a1'" in found["Observations"]
    assert "'a/b'" in found["Agent"]
    for field in found:
        assert field in caught.value.message
    assert all(isinstance(p, FieldProblem) for p in caught.value.problems)


def test_missing_fields_are_named_without_a_value() -> None:
    with pytest.raises(ProtocolError) as caught:
        decode(CallLearningEngine, {}, LIMITS)
    found = problems(caught.value)
    assert set(found) == {"Reward", "Observations"}
    assert all(p == "Field required" for p in found.values())
    # ActionSelected is the brain's to require: a brain of MaxActions 0 has none.
    without = decode(CallLearningEngine, {"Reward": 0, "Observations": "1"}, LIMITS).message
    found = refused(without)
    assert found == {"ActionSelected": "is required: the action just taken, 1..MaxActions 8"}


def test_long_values_are_cut_in_problems() -> None:
    with pytest.raises(ProtocolError) as caught:
        decode(
            CallLearningEngine,
            {"ActionSelected": 1, "Reward": "x" * 500, "Observations": "1"},
            LIMITS,
        )
    assert len(problems(caught.value)["Reward"]) < 200
    assert "..." in problems(caught.value)["Reward"]


def test_same_key_in_two_spellings_is_refused() -> None:
    payload = {"ActionSelected": 1, "Reward": 0, "reward": 1, "Observations": "1"}
    with pytest.raises(ProtocolError) as caught:
        decode(CallLearningEngine, payload, LIMITS)
    assert problems(caught.value) == {"Reward": "given twice (as two spellings)"}
    payload = {"ActionSelected": 1, "Reward": 0, "Observations": "1", "Nodes": 4, "nodes": 4}
    with pytest.raises(ProtocolError) as caught:
        decode(CallLearningEngine, payload, LIMITS)
    assert list(problems(caught.value)) == ["Nodes"]


@pytest.mark.parametrize(
    "obs", ["", " ", "10a1", "1.5", "-1", "١٢", [], ["x"], [1, None], [True], [float("nan")], 7]
)
def test_bad_observations(obs) -> None:
    with pytest.raises(ProtocolError) as caught:
        decode(CallLearningEngine, {"ActionSelected": 1, "Reward": 0, "Observations": obs}, LIMITS)
    assert list(problems(caught.value)) == ["Observations"]


@pytest.mark.parametrize(
    ("obs", "parsed"),
    [("1011", "1011"), ("0", "0"), ([0.5, -2, "3"], (0.5, -2.0, 3.0)), ((1,), (1.0,))],
)
def test_good_observations(obs, parsed) -> None:
    payload = {"ActionSelected": 1, "Reward": 0, "Observations": obs}
    assert decode(CallLearningEngine, payload, LIMITS).message.observations == parsed


@pytest.mark.parametrize("agent", ["NPC_Dog", "a", "x" * 64, "Dog 2.v-1"])
def test_good_agent_names(agent) -> None:
    assert decode(AgentRequest, {"Agent": agent}, LIMITS).message.agent == agent


@pytest.mark.parametrize("agent", ["", "x" * 65, "a/b", "dög", "a\n", 5])
def test_bad_agent_names(agent) -> None:
    with pytest.raises(ProtocolError) as caught:
        decode(AgentRequest, {"Agent": agent}, LIMITS)
    assert list(problems(caught.value)) == ["Agent"]


# -- hyperparameters --------------------------------------------------------------------------


def test_hyperparameter_keys_and_defaults() -> None:
    assert set(HYPERPARAMETER_KEYS) == {
        "Algorithm",
        "RolloutSteps",
        "MiniBatchSize",
        "GaeLambda",
        "ClipRange",
        "EntropyCoef",
        "ValueCoef",
        "MaxGradNorm",
        "Lockstep",
        "ObsReducer",
        "Gamma",
        "BufferSize",
        "BatchSize",
        "Epochs",
        "LearningRate",
        "Nodes",
        "Layers",
        "MaxActions",
        "ContinuousActions",
        "ActionLow",
        "ActionHigh",
        "ObsEncoding",
        "ActionEncoding",
        "Activation",
        "PrioritizedReplay",
        "PriorityAlpha",
        "PriorityBeta",
        "PriorityBetaRounds",
        "NSteps",
        "NStepCut",
        "ReplayRatio",
        "LearningStarts",
        "Dueling",
        "NoisyNets",
        "TargetUpdate",
        "Tau",
        "DoubleDqn",
        "LossFunction",
        "GradClip",
        "DemoBufferSize",
        "DemoPretrainSteps",
        "DemoWeight",
        "DemoFraction",
        "DemoMargin",
        "DemoNSteps",
        "DemoDecay",
        "LearningRateDecay",
        "EpsilonStart",
        "EpsilonEnd",
        "EpsilonDecaySteps",
        "Core",
        "ObsResize",
        "ObsGrayscale",
        "FrameStack",
    }
    hp = DEFAULT_HYPERPARAMETERS
    assert (hp.core, hp.obs_resize, hp.obs_grayscale, hp.frame_stack) == ("auto", None, False, 1)
    assert (hp.gamma, hp.buffer_size, hp.batch_size, hp.epochs) == (0.8, 10000, 64, 10)
    assert (hp.learning_rate, hp.nodes, hp.layers, hp.max_actions) == (0.001, 64, 2, 8)
    assert hp.obs_reducer == 10000
    assert (hp.demo_buffer_size, hp.demo_pretrain_steps, hp.demo_weight) == (10000, 500, 1.0)
    assert (hp.demo_fraction, hp.demo_margin, hp.demo_n_steps, hp.demo_decay) == (
        0.25,
        0.8,
        10,
        0.99,
    )
    assert (hp.obs_encoding, hp.action_encoding) == (ObsEncoding.DIGITS, ActionEncoding.ONEHOT)
    assert (hp.activation, hp.prioritized_replay) == ("elu", True)
    assert (hp.priority_alpha, hp.priority_beta) == (0.6, 0.4)


def test_neurostudio_profile_is_neurostudios_learner() -> None:
    hp = resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, NEUROSTUDIO_PROFILE, LIMITS)
    assert (hp.buffer_size, hp.batch_size, hp.epochs, hp.learning_rate) == (200, 32, 5, 0.001)
    assert (hp.activation, hp.prioritized_replay) == ("relu", False)
    assert (hp.obs_encoding, hp.action_encoding) == ("reduced", "scalar")
    assert (hp.n_steps, hp.tau, hp.target_update, hp.loss_function) == (1, 0.0, 0, "mse")


def test_resolve_merges_given_keys_over_current_values() -> None:
    current = Hyperparameters(gamma=0.5, nodes=16, layers=1)
    resolved = resolve_hyperparameters(current, {"Nodes": "32", "LearningRate": 0.01}, LIMITS)
    assert (resolved.nodes, resolved.learning_rate) == (32, 0.01)
    assert (resolved.gamma, resolved.layers) == (0.5, 1)  # omitted keys keep current values
    assert current.nodes == 16  # never changed
    assert resolve_hyperparameters(current, {}, LIMITS) is current


def test_resolve_encodings() -> None:
    resolved = resolve_hyperparameters(
        DEFAULT_HYPERPARAMETERS, {"ObsEncoding": "reduced", "ActionEncoding": "scalar"}, LIMITS
    )
    assert resolved.obs_encoding is ObsEncoding.REDUCED
    assert resolved.action_encoding is ActionEncoding.SCALAR


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("Gamma", 2),
        ("Gamma", -0.01),
        ("Gamma", "nan"),
        ("LearningRate", 0),
        ("LearningRate", 1.5),
        ("LearningRate", "inf"),
        ("ObsReducer", 0),
        ("ObsReducer", -1),
        ("BufferSize", 0),
        ("BatchSize", 0),
        ("Epochs", 0),
        ("Nodes", 0),
        ("Layers", -1),
        ("MaxActions", 0),
        ("Epochs", 2.5),
        ("Nodes", "many"),
        ("ObsEncoding", "pixels"),
    ],
)
def test_resolve_refuses_out_of_range_values(key, value) -> None:
    with pytest.raises(ProtocolError) as caught:
        resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, {key: value}, LIMITS)
    assert list(problems(caught.value)) == [key]


@pytest.mark.parametrize(
    ("key", "value", "bound"),
    [
        ("Layers", 9, 8),
        ("Nodes", 1025, 1024),
        ("BufferSize", 10**6 + 1, 10**6),
        ("BatchSize", 4097, 4096),
        ("Epochs", 101, 100),
    ],
)
def test_resolve_enforces_the_limits(key, value, bound) -> None:
    with pytest.raises(ProtocolError) as caught:
        resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, {key: value}, LIMITS)
    assert problems(caught.value) == {key: f"{value} is above this engine's limit of {bound}"}


def test_resolve_enforces_max_actions_limit_of_the_engine() -> None:
    limits = Limits(max_actions=4)
    with pytest.raises(ProtocolError) as caught:
        resolve_hyperparameters(Hyperparameters(max_actions=4), {"MaxActions": 5}, limits)
    assert problems(caught.value) == {"MaxActions": "5 is above this engine's limit of 4"}
    # The engine's defaults (MaxActions 8) are above this limit too: refused when omitted.
    with pytest.raises(ProtocolError):
        resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, {"Gamma": 0.5}, limits)


def test_resolve_batch_larger_than_buffer() -> None:
    with pytest.raises(ProtocolError) as caught:
        resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, {"BufferSize": 16}, LIMITS)
    assert problems(caught.value) == {
        "BufferSize": "BufferSize 16 is smaller than BatchSize 64: "
        "the buffer must hold at least one batch"
    }
    small = Hyperparameters(buffer_size=1000)
    with pytest.raises(ProtocolError) as caught:
        resolve_hyperparameters(small, {"BatchSize": 1001}, LIMITS)
    assert problems(caught.value) == {
        "BatchSize": "BufferSize 1000 is smaller than BatchSize 1001: "
        "the buffer must hold at least one batch"
    }
    ok = resolve_hyperparameters(small, {"BatchSize": 1000}, LIMITS)
    assert ok.batch_size == ok.buffer_size == 1000


def test_resolve_names_every_bad_key_at_once() -> None:
    with pytest.raises(ProtocolError) as caught:
        resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, {"Layers": 9, "Nodes": 2000}, LIMITS)
    assert set(problems(caught.value)) == {"Layers", "Nodes"}


# -- resolve_previous: the checks that need the brain -------------------------------------


def call(**fields) -> CallLearningEngine:
    base = {"ActionSelected": 1, "Reward": 0, "Observations": "1011"}
    return decode(CallLearningEngine, {**base, **fields}, LIMITS).message


def refused(message, hp=DEFAULT_HYPERPARAMETERS, limits=LIMITS, remembered=None) -> dict:
    with pytest.raises(ProtocolError) as caught:
        if isinstance(message, Predict):
            check_predict(message, hp, limits)
        else:
            resolve_previous(message, hp, limits, remembered)
    return problems(caught.value)


def test_resolve_previous_of_a_good_call() -> None:
    hp = DEFAULT_HYPERPARAMETERS
    assert resolve_previous(call(PreviousObservations="0000"), hp, LIMITS, None) == "0000"
    sent = call(LastAction=8, ActionSelected=8, PreviousObservations="0000")
    assert resolve_previous(sent, hp, LIMITS, "1111") == "0000"  # what was sent wins
    assert resolve_previous(call(), hp, LIMITS, remembered="1111") == "1111"


def test_without_a_previous_observation_nor_a_remembered_one_an_episode_starts() -> None:
    assert resolve_previous(call(), DEFAULT_HYPERPARAMETERS, LIMITS, None) is None


def test_resolve_previous_action_keys() -> None:
    found = refused(call(ActionSelected=9, LastAction=10, PreviousObservations="0000"))
    assert found == {
        "LastAction": "10 is above MaxActions 8 (keys are 1..MaxActions)",
        "ActionSelected": "9 is above MaxActions 8 (keys are 1..MaxActions)",
    }
    small = Hyperparameters(max_actions=3, batch_size=2)
    assert list(refused(call(ActionSelected=4, PreviousObservations="0000"), small)) == [
        "ActionSelected"
    ]
    continuous = Hyperparameters(algorithm="ppo", max_actions=0, continuous_actions=1)
    assert refused(call(LastAction=2), continuous) == {
        "LastAction": "must be 0 or left out: this brain has no discrete actions (MaxActions 0)",
        "ActionSelected": "must be left out: this brain has no discrete actions (MaxActions 0)",
    }


def test_resolve_previous_observations() -> None:
    assert refused(call(PreviousObservations="101")) == {
        "PreviousObservations": "has 3 entries but Observations has 4: they must match"
    }
    assert "same form" in refused(call(PreviousObservations=[1, 0, 1, 1]))["PreviousObservations"]
    found = refused(call(), remembered="10110")
    assert found["PreviousObservations"].startswith("was omitted, and the remembered")
    # The reduced encoding reads any number of digits as one input.
    reduced = Hyperparameters(obs_encoding="reduced")
    assert resolve_previous(call(PreviousObservations="1"), reduced, LIMITS, None) == "1"


def test_the_remembered_observation_is_checked_under_the_new_hyperparameters() -> None:
    # Valid when it was remembered (digits), out of range read with this call's reducer.
    reduced = Hyperparameters(obs_encoding="reduced", obs_reducer=1e-5)
    found = refused(call(Observations="1"), reduced, remembered="9" * 30)
    assert list(found) == ["PreviousObservations"]
    assert found["PreviousObservations"].startswith("was omitted, and the remembered last")
    assert "raise ObsReducer" in found["PreviousObservations"]


def test_resolve_previous_observation_length_limit() -> None:
    limits = Limits(max_observation_length=4)
    message = call(Observations="10110", PreviousObservations="10110")
    found = refused(message, limits=limits)
    assert set(found) == {"Observations", "PreviousObservations"}
    assert "above this engine's limit of 4" in found["Observations"]


def test_resolve_previous_reduced_digit_limit() -> None:
    # A huge ObsReducer keeps int(digits) / ObsReducer in range: only the length is wrong.
    reduced = Hyperparameters(obs_encoding="reduced", obs_reducer=1e300)
    digits = "1" * 301
    found = refused(call(Observations=digits, PreviousObservations="1"), reduced)
    assert list(found) == ["Observations"] and "at most 300" in found["Observations"]
    resolve_previous(call(Observations="1" * 300, PreviousObservations="1"), reduced, LIMITS, None)


def test_resolve_previous_reduced_value_limit() -> None:
    reduced = Hyperparameters(obs_encoding="reduced", obs_reducer=10)
    found = refused(call(Observations="9" * 11, PreviousObservations="1"), reduced)
    assert list(found) == ["Observations"] and "raise ObsReducer" in found["Observations"]
    resolve_previous(call(Observations="9" * 10, PreviousObservations="1"), reduced, LIMITS, None)


def test_check_predict() -> None:
    predict = decode(Predict, {"Observations": "1011", "LastAction": 9}, LIMITS).message
    assert list(refused(predict)) == ["LastAction"]
    ok = decode(Predict, {"Observations": "1011"}, LIMITS).message
    check_predict(ok, DEFAULT_HYPERPARAMETERS, LIMITS)  # no old state needed


# -- outbound ---------------------------------------------------------------------------------


def test_outbound_models_speak_pascal_case_and_refuse_non_finite() -> None:
    prediction = Prediction(agent="a", action=1, q_values=[0.5], model_version=0, step=1)
    assert prediction.to_wire() == {
        "Agent": "a",
        "Instance": "",
        "Probabilities": [],
        "Action": 1,
        "QValues": [0.5],
        "Explored": False,
        "ModelVersion": 0,
        "Step": 1,
        "PendingRounds": 0,
        "WaitedMs": 0.0,
        "TrainingBehind": False,
    }
    reply = ErrorReply(event="E", message="m", errors=[FieldProblem(field="F", problem="p")])
    assert reply.to_wire() == {
        "Event": "E",
        "Message": "m",
        "Errors": [{"Field": "F", "Problem": "p"}],
    }
    with pytest.raises(ValueError):
        Prediction(agent="a", action=1, q_values=[float("nan")], model_version=0, step=1)


def test_each_hyperparameter_declares_what_a_change_does() -> None:
    assert set(REBUILD_KEYS) == {
        "Algorithm",
        "ObsReducer",
        "Nodes",
        "Layers",
        "MaxActions",
        "ContinuousActions",
        "ActionLow",
        "ActionHigh",
        "Activation",
        "Dueling",
        "NoisyNets",
        "ObsEncoding",
        "ActionEncoding",
        "Core",
        "ObsResize",
        "ObsGrayscale",
        "FrameStack",
    }
    old = Hyperparameters()
    new = old.model_copy(update={"nodes": 32, "gamma": 0.5, "n_steps": 3})
    assert changes(old, new) == {
        Change.REBUILD: ["Nodes 64 -> 32"],
        Change.TUNE: ["Gamma 0.8 -> 0.5", "NSteps 1 -> 3"],
    }
    assert changes(old, old) == {Change.REBUILD: [], Change.TUNE: []}


def test_double_dqn_asked_for_needs_a_target_network() -> None:
    no_target = {"Tau": 0.0, "TargetUpdate": 0}
    with pytest.raises(ProtocolError) as caught:
        resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, {"DoubleDqn": True, **no_target}, LIMITS)
    assert "target network" in problems(caught.value)["DoubleDqn"]
    for target in ({"TargetUpdate": 100}, {"Tau": 0.01}, {}):  # {}: the default Tau
        hp = resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, {"DoubleDqn": True, **target}, LIMITS)
        assert hp.double_dqn


def test_a_game_that_turns_the_target_network_off_keeps_the_default_double_dqn_harmless() -> None:
    # DoubleDqn is on by default; without a target network it is plain DQN, not an error.
    hp = resolve_hyperparameters(DEFAULT_HYPERPARAMETERS, {"Tau": 0.0}, LIMITS)
    assert hp.double_dqn and hp.tau == 0 and hp.target_update == 0


def test_unknown_keys_of_any_length_are_cut_and_never_normalised() -> None:
    long = "x" * 65000
    decoded = decode(
        CallLearningEngine, {**call_payload(), long: 1}, Limits(max_payload_bytes=10**6)
    )
    [shown] = decoded.unknown_keys
    assert len(shown) < 100 and "65000 characters" in shown
    assert shown_key("Short") == "Short"
    assert shown_key("x\nTraceback\x00\u2028 é") == "x\\nTraceback\\x00\\u2028 é"
    assert normalise_key.cache_info().maxsize * MAX_KEY_LENGTH < 10**6  # the cache is bounded


def call_payload() -> dict:
    return {"ActionSelected": 1, "Reward": 0, "Observations": "1011"}
