"""Bad input, as PROTOCOL.md's "Bad input" section says: every malformed, out-of-range,
oversized or non-finite payload gets a ReceiveError and an ack carrying the same error, naming
each bad field; nothing of it is stored; the connection keeps working; other brains are
undisturbed.
"""

import json
from collections.abc import Iterator

import pytest
from harness import (
    Recorder,
    fields_of,
    problem_of,
    stop_cleanly,
    transition,
    unique_agent,
)
from socketio import packet

from clients.embedded import EmbeddedEngine

BAD_CALLS = {
    # id: (payload builder for the agent, the field the error must name)
    "list": (lambda a: [1, 2, 3], "(payload)"),
    "number": (lambda a: 42, "(payload)"),
    "boolean": (lambda a: True, "(payload)"),
    "string-not-json": (lambda a: "Agent=" + a + "&Reward=1", "(payload)"),
    "json-string-of-a-list": (lambda a: "[1, 2]", "(payload)"),
    "missing-ActionSelected": (
        lambda a: {k: v for k, v in transition(a).items() if k != "ActionSelected"},
        "ActionSelected",
    ),
    "missing-Reward": (
        lambda a: {k: v for k, v in transition(a).items() if k != "Reward"},
        "Reward",
    ),
    "missing-Observations": (
        lambda a: {k: v for k, v in transition(a).items() if k != "Observations"},
        "Observations",
    ),
    "ActionSelected-0": (lambda a: transition(a, ActionSelected=0), "ActionSelected"),
    "ActionSelected-above-MaxActions": (
        lambda a: transition(a, ActionSelected=9),
        "ActionSelected",
    ),
    "ActionSelected-not-a-number": (
        lambda a: transition(a, ActionSelected="jump"),
        "ActionSelected",
    ),
    "ActionSelected-fraction": (lambda a: transition(a, ActionSelected=2.5), "ActionSelected"),
    "LastAction-above-MaxActions": (lambda a: transition(a, LastAction=9), "LastAction"),
    "LastAction-negative": (lambda a: transition(a, LastAction=-1), "LastAction"),
    "ActionSelected-above-a-new-MaxActions": (
        lambda a: transition(a, ActionSelected=6, MaxActions=5),
        "ActionSelected",
    ),
    "Reward-nan-string": (lambda a: transition(a, Reward="nan"), "Reward"),
    # Python's json writes NaN literals and integers of any length into the packet itself;
    # the engine's JSON (orjson) refuses those and falls back to the standard library's rules.
    "Reward-nan-literal-in-the-packet": (lambda a: transition(a, Reward=float("nan")), "Reward"),
    "ActionSelected-40-digits-in-the-packet": (
        lambda a: transition(a, ActionSelected=10**40),
        "ActionSelected",
    ),
    "Reward-inf-string": (lambda a: transition(a, Reward="inf"), "Reward"),
    "Reward-minus-infinity-string": (lambda a: transition(a, Reward="-Infinity"), "Reward"),
    "Reward-1e999": (
        lambda a: json.dumps(transition(a, Reward=0.0)).replace('"Reward": 0.0', '"Reward": 1e999'),
        "Reward",
    ),
    "Reward-not-a-number": (lambda a: transition(a, Reward="lots"), "Reward"),
    "Done-not-a-boolean": (lambda a: transition(a, Done="maybe"), "Done"),
    "Gamma-2": (lambda a: transition(a, Gamma=2), "Gamma"),
    "Gamma-negative": (lambda a: transition(a, Gamma=-0.1), "Gamma"),
    "LearningRate-0": (lambda a: transition(a, LearningRate=0), "LearningRate"),
    "LearningRate-nan": (lambda a: transition(a, LearningRate="nan"), "LearningRate"),
    "ObsReducer-0": (lambda a: transition(a, ObsReducer=0), "ObsReducer"),
    "ObsReducer-inf": (lambda a: transition(a, ObsReducer="inf"), "ObsReducer"),
    "BatchSize-0": (lambda a: transition(a, BatchSize=0), "BatchSize"),
    "Epochs-0": (lambda a: transition(a, Epochs=0), "Epochs"),
    "Nodes-0": (lambda a: transition(a, Nodes=0), "Nodes"),
    "Layers-negative": (lambda a: transition(a, Layers=-1), "Layers"),
    "MaxActions-0": (lambda a: transition(a, MaxActions=0), "MaxActions"),
    "BatchSize-above-BufferSize": (
        lambda a: {k: v for k, v in transition(a, BatchSize=300).items() if k != "BufferSize"},
        "BatchSize",
    ),
    "BufferSize-below-BatchSize": (lambda a: transition(a, BufferSize=16), "BufferSize"),
    "Layers-above-limit": (lambda a: transition(a, Layers=9), "Layers"),
    "Nodes-above-limit": (lambda a: transition(a, Nodes=1025), "Nodes"),
    "MaxActions-above-limit": (lambda a: transition(a, MaxActions=1025), "MaxActions"),
    "BufferSize-above-limit": (lambda a: transition(a, BufferSize=1_000_001), "BufferSize"),
    "BatchSize-above-limit": (
        lambda a: transition(a, BatchSize=4097, BufferSize=5000),
        "BatchSize",
    ),
    "Epochs-above-limit": (lambda a: transition(a, Epochs=101), "Epochs"),
    "Epochs-of-a-starving-round": (lambda a: transition(a, Epochs=10**12), "Epochs"),
    "DoubleDqn-without-a-target-network": (
        lambda a: transition(a, DoubleDqn=True, Tau=0),
        "DoubleDqn",
    ),
    "parameters-over-budget": (lambda a: transition(a, Nodes=1024, Layers=3), "Nodes"),
    "round-over-budget": (
        lambda a: transition(a, Nodes=1024, Layers=1, BatchSize=4096, BufferSize=4096, Epochs=100),
        "Epochs",
    ),
    "replay-over-budget": (
        lambda a: transition(
            a,
            Observations=[0.5] * 1024,
            PreviousObservations=[0.5] * 1024,
            BufferSize=1_000_000,
            Nodes=16,
        ),
        "BufferSize",
    ),
    "Observation-beyond-float32": (
        lambda a: transition(a, Observations=[1e300, 1.0, 0.0, 1.0]),
        "Observations",
    ),
    "reduced-observation-beyond-float32": (
        lambda a: transition(a, Observations="9" * 300, ObsEncoding="reduced", ObsReducer=1e-10),
        "Observations",
    ),
    "Reward-beyond-float32": (lambda a: transition(a, Reward=1e39), "Reward"),
    "ObsEncoding-unknown": (lambda a: transition(a, ObsEncoding="pixels"), "ObsEncoding"),
    "Observations-10a1": (lambda a: transition(a, Observations="10a1"), "Observations"),
    "Observations-empty-string": (lambda a: transition(a, Observations=""), "Observations"),
    "Observations-empty-list": (lambda a: transition(a, Observations=[]), "Observations"),
    "Observations-list-of-words": (lambda a: transition(a, Observations=["x"]), "Observations"),
    "Observations-list-with-boolean": (
        lambda a: transition(a, Observations=[1, True, 0, 1]),
        "Observations",
    ),
    "Observations-a-number": (lambda a: transition(a, Observations=1011), "Observations"),
    "Observations-above-limit": (
        lambda a: transition(a, Observations="1" * 1025, PreviousObservations="1" * 1025),
        "Observations",
    ),
    "PreviousObservations-shorter": (
        lambda a: transition(a, PreviousObservations="101"),
        "PreviousObservations",
    ),
    "PreviousObservations-other-form": (
        lambda a: transition(a, PreviousObservations=[1, 0, 1, 1]),
        "PreviousObservations",
    ),
    "Observations-width-changed-with-remembered-previous": (
        lambda a: {**transition(a, Observations="10110"), "PreviousObservations": None},
        "PreviousObservations",
    ),
    "Reward-twice": (lambda a: {**transition(a), "reward": 1.0}, "Reward"),
    "LearningRate-twice": (
        lambda a: {**transition(a), "LearningRate": 0.01, "learning_rate": 0.02},
        "LearningRate",
    ),
    "Agent-bad-characters": (lambda a: transition("npc/dog!?"), "Agent"),
    "Agent-65-characters": (lambda a: transition("a" * 65), "Agent"),
    "Agent-empty": (lambda a: transition(""), "Agent"),
    "Agent-not-a-string": (lambda a: transition(a, Agent=["dog"]), "Agent"),
}


async def settled(rec: Recorder, agent: str) -> dict:
    """A brain of ``agent`` after two calls (so the last observation is remembered)."""
    await rec.learn(transition(agent, Reward=1.0))
    await rec.learn(transition(agent, ActionSelected=2, PreviousObservations=None))
    brain = await rec.brain(agent)
    assert brain is not None and brain["Step"] == 2 and brain["BufferFill"] == 2
    rec.pending("ReceiveLog")  # the "new brain" info
    return brain


def unchanged(before: dict, after: dict | None) -> None:
    assert after is not None
    for key in ("Step", "BufferFill", "ModelVersion", "ObservationWidth", "Hyperparameters"):
        assert after[key] == before[key], key


@pytest.mark.parametrize("case", list(BAD_CALLS), ids=list(BAD_CALLS))
async def test_bad_call_is_refused_and_stores_nothing(rec, recorder_factory, case) -> None:
    build, field = BAD_CALLS[case]
    agent, bystander = unique_agent("victim"), unique_agent("bystander")
    other = await recorder_factory(rec.url)
    before = await settled(rec, agent)
    other_before = await settled(other, bystander)
    engine_before = await rec.status()

    error = await rec.refused("CallLearningEngine", build(agent), field)

    engine_after = await rec.status()
    assert engine_after["Transitions"] == engine_before["Transitions"]
    assert len(engine_after["Brains"]) == len(engine_before["Brains"])  # no brain was created
    unchanged(before, await rec.brain(agent))
    unchanged(other_before, await other.brain(bystander))
    # No prediction and no log came with the refusal.
    assert rec.pending("ReceiveLog") == [] and other.pending("ReceiveError") == []
    # The same connection keeps working, and so does the other client's.
    ack = await rec.learn(transition(agent, ActionSelected=3, PreviousObservations=None))
    assert ack["Step"] == 3
    ack = await other.learn(transition(bystander, PreviousObservations=None))
    assert ack["Step"] == 3
    assert error["Errors"], error


@pytest.mark.parametrize("named", ["BufferSize", "BatchSize"])
async def test_batch_larger_than_buffer_message_names_both(rec, agent, named) -> None:
    payload = transition(agent, BatchSize=64, BufferSize=50)
    if named == "BatchSize":  # only BatchSize sent: the brain's BufferSize stands
        await rec.learn(transition(agent, BufferSize=100))
        payload = {k: v for k, v in transition(agent, BatchSize=150).items() if k != "BufferSize"}
    before = await rec.brain(agent)
    error = await rec.refused("CallLearningEngine", payload, named)
    problem = problem_of(error, named)
    assert "BufferSize" in problem and "BatchSize" in problem, problem
    assert str(payload["BatchSize"]) in problem
    assert "at least one batch" in problem
    if before is None:
        assert await rec.brain(agent) is None
    else:
        unchanged(before, await rec.brain(agent))


async def test_limit_errors_name_the_limit(rec, agent) -> None:
    error = await rec.refused("CallLearningEngine", transition(agent, Layers=9), "Layers")
    assert "9" in problem_of(error, "Layers") and "8" in problem_of(error, "Layers")


async def test_every_bad_field_is_named_at_once(rec, agent) -> None:
    payload = transition(agent, ActionSelected=0, Reward="nan", Observations="x1")
    error = await rec.refused(
        "CallLearningEngine", payload, "ActionSelected", "Reward", "Observations"
    )
    assert "ActionSelected" in error["Message"] and "Reward" in error["Message"]


async def test_problem_shows_the_value_sent(rec, agent) -> None:
    error = await rec.refused("CallLearningEngine", transition(agent, Gamma=2.5), "Gamma")
    assert "2.5" in problem_of(error, "Gamma")


async def test_two_payloads_in_one_event_are_refused(rec, agent) -> None:
    await rec.sio.emit("CallLearningEngine", (transition(agent), transition(agent)))
    error = await rec.next("ReceiveError")
    assert error["Event"] == "CallLearningEngine"
    assert [e["Field"] for e in error["Errors"]] == ["(payload)"]
    assert await rec.brain(agent) is None


BAD_OTHER_EVENTS = [
    ("Predict", lambda a: [1], "(payload)"),
    ("Predict", lambda a: {"Agent": a, "Observations": "10a1"}, "Observations"),
    ("Predict", lambda a: {"Agent": a, "Observations": "1011", "LastAction": 9}, "LastAction"),
    ("Predict", lambda a: {"Agent": a, "Observations": "10110"}, "Observations"),
    ("Predict", lambda a: {"Agent": a}, "Observations"),
    ("Predict", lambda a: {"Agent": "bad/name", "Observations": "1011"}, "Agent"),
    ("GetStatus", lambda a: [a], "(payload)"),
    ("GetStatus", lambda a: {"Agent": "x" * 65}, "Agent"),
    ("ResetBrain", lambda a: "not json", "(payload)"),
    ("ResetBrain", lambda a: {"Agent": "bad/name"}, "Agent"),
]


@pytest.mark.parametrize(
    ("event", "build", "field"),
    BAD_OTHER_EVENTS,
    ids=[f"{event}-{i}" for i, (event, _, _) in enumerate(BAD_OTHER_EVENTS)],
)
async def test_bad_payload_of_other_events(rec, agent, event, build, field) -> None:
    before = await settled(rec, agent)
    await rec.refused(event, build(agent), field)
    assert rec.pending("ReceiveStatus") == [] and rec.pending("ReceiveLog") == []
    unchanged(before, await rec.brain(agent))
    ack = await rec.call("Predict", {"Agent": agent, "Observations": "1011"})
    assert ack["Step"] == 2


# -- limits of an engine started with small ones --------------------------------------------

MAX_PAYLOAD = 1024
KEEPERS = ("keeper-1", "keeper-2")


@pytest.fixture(scope="module")
def small_engine() -> Iterator[EmbeddedEngine]:
    engine = EmbeddedEngine(["--max-payload-bytes", str(MAX_PAYLOAD), "--max-brains", "2"])
    engine.start()
    yield engine
    stop_cleanly(engine)


@pytest.fixture
async def small(small_engine, recorder_factory) -> Recorder:
    """A client of the small engine, which holds exactly its two brains, KEEPERS."""
    rec = await recorder_factory(small_engine.url)
    for name in KEEPERS:
        if await rec.brain(name) is None:
            await rec.learn(transition(name))
    rec.pending("ReceiveLog")
    return rec


async def test_oversized_payload_is_refused(small) -> None:
    info = await small.next("ReceiveEngineInfo")
    assert info["Limits"]["MaxPayloadBytes"] == MAX_PAYLOAD
    before = await small.brain(KEEPERS[0])
    payload = transition(KEEPERS[0], PreviousObservations=None, Padding="x" * MAX_PAYLOAD)
    error = await small.refused("CallLearningEngine", payload, "(payload)")
    assert str(MAX_PAYLOAD) in error["Errors"][0]["Problem"]
    # The same size as a JSON string is refused too.
    await small.refused("CallLearningEngine", json.dumps(payload), "(payload)")
    unchanged(before, await small.brain(KEEPERS[0]))
    assert small.pending("ReceiveLog") == []  # the unknown key was never looked at
    # Just under the limit is fine.
    ack = await small.learn(transition(KEEPERS[0], PreviousObservations=None))
    assert ack["Step"] == before["Step"] + 1


async def test_too_many_brains_driven_by_clients(small) -> None:
    for keeper in KEEPERS:  # both driven by this connected client: neither may leave
        await small.learn(transition(keeper, PreviousObservations=None))
    name = unique_agent("third")
    error = await small.refused("CallLearningEngine", transition(name), "Agent")
    problem = error["Errors"][0]["Problem"]
    assert "2" in problem and "DeleteBrain" in problem and "driven" in problem
    status = await small.status()
    assert sorted(b["Agent"] for b in status["Brains"]) == sorted(KEEPERS)
    # The existing brains keep learning.
    for keeper in KEEPERS:
        before = await small.brain(keeper)
        ack = await small.learn(transition(keeper, PreviousObservations=None))
        assert ack["Step"] == before["Step"] + 1
    # Deleting one makes room for the new name.
    await small.call("DeleteBrain", {"Agent": KEEPERS[1]})
    await small.learn(transition(name))
    await small.call("DeleteBrain", {"Agent": name})
    await small.learn(transition(KEEPERS[1]))


async def test_past_max_brains_an_idle_brain_is_evicted_to_disk_and_comes_back(
    small_engine, recorder_factory
) -> None:
    # A client that has driven no brain: both keepers are idle.
    game = await recorder_factory(small_engine.url)
    before = {k: await game.brain(k) for k in KEEPERS}
    newcomer = unique_agent("newcomer")
    await game.learn(transition(newcomer))
    status = await game.status()
    resident = {b["Agent"] for b in status["Brains"]}
    assert len(resident) == 2 and newcomer in resident
    [evicted] = set(KEEPERS) - resident  # the least recently used, saved first
    assert status["SavedBrains"] == [evicted]
    # Its next call brings it back as it was (evicting the other idle keeper). This is
    # another connection than the one that drove it, so another NPC (Instance): it sends
    # the observation its transition starts from.
    ack = await game.learn(transition(evicted))
    assert ack["Step"] == before[evicted]["Step"] + 1
    logs = game.pending("ReceiveLog")
    assert any("resumed from its checkpoint" in log["Message"] for log in logs), logs
    brain = await game.brain(evicted)
    assert brain["BufferFill"] == before[evicted]["BufferFill"] + 1
    await game.call("DeleteBrain", {"Agent": newcomer})


async def test_a_saved_brain_is_not_resumed_past_max_brains_and_keeps_its_checkpoint(
    small_engine, recorder_factory
) -> None:
    game, driver = (
        await recorder_factory(small_engine.url),
        await recorder_factory(small_engine.url),
    )
    newcomer = unique_agent("newcomer")
    await game.learn(transition(newcomer))  # an idle keeper goes to disk to make room
    status = await game.status()
    [on_disk] = status["SavedBrains"]
    resident = [b["Agent"] for b in status["Brains"]]
    for agent in resident:  # now each brain in memory is driven by a connected client
        await driver.learn(transition(agent, PreviousObservations=None))
    error = await game.refused("CallLearningEngine", transition(on_disk), "Agent")
    problem = error["Errors"][0]["Problem"]
    assert f"cannot resume (its checkpoint is kept) brain '{on_disk}'" in problem, problem
    assert "--max-brains" in problem
    status = await game.status()
    assert sorted(b["Agent"] for b in status["Brains"]) == sorted(resident)
    assert status["SavedBrains"] == [on_disk]
    await driver.disconnect()
    await game.call("DeleteBrain", {"Agent": newcomer})


# -- the remembered observation is checked under the call's hyperparameters -----------------


async def test_a_remembered_observation_that_a_new_reducer_would_blow_up_is_refused(
    rec, agent
) -> None:
    reduced = {"ObsEncoding": "reduced", "ObsReducer": 100000}
    await rec.learn(transition(agent, Observations="99999", PreviousObservations="1", **reduced))
    await rec.learn(transition(agent, Observations="99999", PreviousObservations=None, **reduced))
    before = await rec.brain(agent)
    rec.pending("ReceiveLog")  # the new brain's
    # The same call with ObsReducer 1e-5 would read the remembered 99999 as 1e10: refused, and
    # the brain is neither rebuilt (ObsReducer rebuilds) nor given the transition.
    payload = {
        **transition(agent, Observations="1", **{**reduced, "ObsReducer": 1e-5}),
        "PreviousObservations": None,
    }
    error = await rec.refused("CallLearningEngine", payload, "PreviousObservations")
    assert "remembered last observation" in problem_of(error, "PreviousObservations")
    assert fields_of(error) == ["PreviousObservations"]
    unchanged(before, await rec.brain(agent))
    assert rec.pending("ReceiveLog") == []


async def test_a_remembered_observation_of_another_encoding_is_refused(rec, agent) -> None:
    await rec.learn(transition(agent, Observations="1" * 400, PreviousObservations="1" * 400))
    before = await rec.brain(agent)
    payload = {
        **transition(agent, Observations="1", ObsEncoding="reduced"),
        "PreviousObservations": None,
    }
    error = await rec.refused("CallLearningEngine", payload, "PreviousObservations")
    assert "400 digits" in problem_of(error, "PreviousObservations")
    unchanged(before, await rec.brain(agent))


# -- unknown keys are bounded ------------------------------------------------------------------


async def test_a_flood_of_long_unknown_keys_is_reported_briefly_and_then_not_at_all(
    rec, agent
) -> None:
    await rec.learn(transition(agent))
    rec.pending("ReceiveLog")
    warnings = []
    for i in range(60):
        payload = transition(agent, PreviousObservations=None, **{f"K{i:03d}" + "x" * 60000: 1})
        await rec.learn(payload)
        warnings += [w for w in rec.pending("ReceiveLog") if "unknown keys" in w["Message"]]
    # One warning per new key until the agent has been told of 32, then silence.
    assert len(warnings) == 32
    assert all(len(w["Message"]) < 400 for w in warnings), warnings[0]
    assert "60004 characters" in warnings[0]["Message"]
    assert "no more will be reported" in warnings[-1]["Message"]
    assert (await rec.brain(agent))["Step"] == 61


async def test_many_unknown_keys_in_one_payload_are_named_briefly(rec, agent) -> None:
    payload = {**transition(agent), **{f"Junk{i}": i for i in range(500)}}
    await rec.learn(payload)
    [warning] = [w for w in rec.pending("ReceiveLog") if "unknown keys" in w["Message"]]
    assert "Junk0, Junk1" in warning["Message"] and "and 490 more" in warning["Message"]
    assert len(warning["Message"]) < 400


# -- budgets: an engine of small ones ------------------------------------------------------------

BUDGETS = ["--max-parameters", "20000", "--memory-budget", "4MiB", "--max-replay-bytes", "2MiB"]


@pytest.fixture(scope="module")
def budget_engine() -> Iterator[EmbeddedEngine]:
    engine = EmbeddedEngine(BUDGETS)
    engine.start()
    yield engine
    stop_cleanly(engine)


async def test_budgets_are_reported_on_connect(budget_engine, recorder_factory) -> None:
    rec = await recorder_factory(budget_engine.url)
    limits = (await rec.next("ReceiveEngineInfo"))["Limits"]
    assert limits["MaxParameters"] == 20000
    assert limits["MemoryBudget"] == 4 * 2**20 and limits["MaxReplayBytes"] == 2 * 2**20
    assert limits["MaxRoundCost"] == 4_000_000_000 and limits["MaxEpochs"] == 100


async def test_the_largest_brain_the_parameter_budget_allows_trains(
    budget_engine, recorder_factory
) -> None:
    rec = await recorder_factory(budget_engine.url)
    agent = unique_agent("largest")
    # 4 digits + a one-hot of 9, Layers 2, MaxActions 8: Nodes 130 is 19,898 parameters,
    # Nodes 131 is 20,182.
    error = await rec.refused("CallLearningEngine", transition(agent, Nodes=131), "Nodes")
    problem = problem_of(error, "Nodes")
    assert "20,182 parameters" in problem and "20,000" in problem and "--max-parameters" in problem
    assert "Nodes up to 130 fit" in problem
    assert await rec.brain(agent) is None
    hp = {"Nodes": 130, "BatchSize": 4, "Epochs": 1}
    for i in range(5):
        await rec.learn(transition(agent, PreviousObservations="1011" if i == 0 else None, **hp))
    loss = await rec.next("ReceiveLoss")
    assert loss["Agent"] == agent
    await rec.call("DeleteBrain", {"Agent": agent})


async def test_the_engine_memory_budget_is_shared_and_delete_brain_frees_it(
    budget_engine, recorder_factory
) -> None:
    rec = await recorder_factory(budget_engine.url)
    names = [unique_agent("share") for _ in range(20)]
    made = []
    # Each about 1 MiB (its buffer, and the transitions the engine keeps for a lost training
    # process): a 4 MiB budget holds three.
    for name in names:
        ack = await rec.call("CallLearningEngine", transition(name, BufferSize=2000))
        if "Errors" in ack:
            refusal = ack
            break
        made.append(name)
    assert 2 <= len(made) < len(names)
    problem = problem_of(refusal, "Agent")
    assert "memory budget of 4.0 MiB" in problem and "left" in problem and "DeleteBrain" in problem
    status = await rec.status()
    assert status["MemoryUsed"] <= status["MemoryBudget"] == 4 * 2**20
    assert sum(b["MemoryBytes"] for b in status["Brains"]) == status["MemoryUsed"]
    # Deleting one makes room for the one refused.
    rec.pending("ReceiveLog"), rec.pending("ReceivePrediction"), rec.pending("ReceiveError")
    deleted = await rec.call("DeleteBrain", {"Agent": made[0]})
    assert "deleted" in deleted["Message"] and await rec.next("ReceiveLog") == deleted
    await rec.learn(transition(names[len(made)], BufferSize=2000))
    for name in [*made[1:], names[len(made)]]:
        await rec.call("DeleteBrain", {"Agent": name})
    assert (await rec.status())["MemoryUsed"] == 0


async def test_a_budget_that_a_change_would_break_leaves_the_brain_as_it_was(
    budget_engine, recorder_factory
) -> None:
    rec = await recorder_factory(budget_engine.url)
    agent = unique_agent("grow")
    await rec.learn(transition(agent, BufferSize=1000))
    before = await rec.brain(agent)
    await rec.refused(
        "CallLearningEngine",
        {**transition(agent, BufferSize=100_000), "PreviousObservations": None},
        "BufferSize",
    )
    unchanged(before, await rec.brain(agent))
    await rec.call("DeleteBrain", {"Agent": agent})


async def test_delete_of_an_unknown_brain_is_an_error(budget_engine, recorder_factory) -> None:
    rec = await recorder_factory(budget_engine.url)
    await rec.refused("DeleteBrain", {"Agent": unique_agent("nobody")}, "Agent")


async def test_an_unknown_event_is_refused_naming_the_events_there_are(rec) -> None:
    error = await rec.refused("CallLearningEngin", {"Agent": "typo"}, "(event)")
    problem = error["Errors"][0]["Problem"]
    assert "no event 'CallLearningEngin'" in problem and "CallLearningEngine" in problem


async def test_an_event_named_star_or_named_by_no_string_is_refused_as_unknown(rec) -> None:
    """ "*" is python-socketio's catch-all name: it reached that handler as if it were the
    event's name (found by benchmarks/fuzz.py: no answer, and an error in the log). A raw
    packet may name an event with any JSON value, or with nothing."""
    error = await rec.refused("*", {"Agent": "star"}, "(event)")
    assert "no event '*'" in error["Errors"][0]["Problem"], error
    for name in ({}, 5, None):
        await rec.sio._send_packet(packet.Packet(packet.EVENT, data=[name, {}], namespace="/"))
        error = await rec.next("ReceiveError")
        assert error["Errors"][0]["Field"] == "(event)", error
    await rec.sio._send_packet(packet.Packet(packet.EVENT, data=[], namespace="/"))
    assert (await rec.status())["Connections"] >= 1  # answered after all of them


async def test_a_refusal_quoting_what_looks_like_a_failure_is_not_one(rec, shared_engine) -> None:
    """The engine's log quotes a refused event's name: benchmarks/fuzz.py once took an event
    named " ERROR " for an internal error. An engine failure is told by the log's level, and
    a name with a line break cannot start a line of its own."""
    for name in (" ERROR ", "Traceback (most recent call last):"):
        error = await rec.refused(name, {"Agent": "quoted"}, "(event)")
        assert "no event" in error["Errors"][0]["Problem"], error
    error = await rec.call("x\nTraceback (most", {"Agent": "quoted"})
    assert error["Event"] == "x\\nTraceback (most", error  # as the log quotes it
    assert error == await rec.next("ReceiveError")
    assert (await rec.status())["Connections"] >= 1  # the log has had its lines by now
    quoted = [line for line in shared_engine.output if "refused: (event)" in line]
    assert any(" ERROR " in line for line in quoted)
    assert shared_engine.failures() == []


async def test_a_client_cannot_fake_the_connect_and_disconnect_only_socketio_raises(rec) -> None:
    before = (await rec.status())["Connections"]
    assert len(rec.pending("ReceiveEngineInfo")) == 1  # the greeting of its real connect
    await rec.sio.emit("disconnect", {"reason": "faked"})
    await rec.sio.emit("connect", {"REMOTE_ADDR": "elsewhere"})
    after = await rec.status()  # answered after both: the engine still counts this client once
    assert after["Connections"] == before
    assert rec.pending("ReceiveEngineInfo") == []  # no second "connection" was greeted


async def test_numbers_beyond_a_double_are_answered_like_any_bad_value(rec, agent) -> None:
    """orjson refuses them; read by the fallback (long integers as floats), they reach
    validation instead of making the packet unreadable, which would leave it unanswered."""
    payload = transition(agent, Reward=10**400)
    error = await rec.refused("CallLearningEngine", payload, "Reward")
    assert "finite" in error["Errors"][0]["Problem"], error
