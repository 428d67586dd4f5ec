"""Several NPCs on one brain (protocol 1.2 ``Instance``): each has its own remembered
observation, episode, frame stack and n-step chain, on one connection or several, so their
steps are never paired into one transition. In-process first (the stored transitions, as the
learner gets them), then through a real engine, as a game sees it."""

import numpy as np
import pytest
from harness import Recorder, problem_of, transition, unique_agent
from test_registry import LIMITS, Recorded

from protocol.inbound import CallLearningEngine, decode
from protocol.limits import Limits
from server.brains.registry import BrainRegistry
from server.common.messages import Add
from server.storage.store import BrainStore


def registry_of(tmp_path, limits: Limits = LIMITS) -> tuple[BrainRegistry, Recorded]:
    learners = Recorded()
    store = BrainStore(tmp_path, with_buffer=True)
    return BrainRegistry(limits, learners, 0, 1 << 20, lambda *_: None, store), learners


async def step(registry, learners, observations: str, stream: str = "c1", **keys) -> list:
    """One call that omits PreviousObservations; the (old, new) pairs it stored."""
    call = {"Agent": "Crowd", "ActionSelected": 1, "Reward": 0.0, **keys}
    learners.sent.clear()
    observed = await registry.observe(
        decode(CallLearningEngine, {**call, "Observations": observations}, registry.limits),
        stream,
    )
    pairs = []
    for add in (m for m in learners.sent if isinstance(m, Add)):
        t = add.transition.unpacked()
        pairs.append(
            ("".join(str(int(x)) for x in t.obs), "".join(str(int(x)) for x in t.next_obs))
        )
    return pairs, observed.prediction


async def test_interleaved_npcs_of_one_connection_each_pair_their_own_observations(
    tmp_path,
) -> None:
    registry, learners = registry_of(tmp_path)
    assert (await step(registry, learners, "0001", Instance="A"))[0] == []  # its episode starts
    assert (await step(registry, learners, "1000", Instance="B"))[0] == []  # so does B's
    pairs, answer = await step(registry, learners, "0011", Instance="A")
    assert pairs == [("0001", "0011")] and answer.instance == "A"
    pairs, answer = await step(registry, learners, "1100", Instance="B")
    assert pairs == [("1000", "1100")] and answer.instance == "B"


async def test_connections_that_name_no_instance_are_npcs_of_their_own(tmp_path) -> None:
    registry, learners = registry_of(tmp_path)
    await step(registry, learners, "0001", stream="first")
    assert (await step(registry, learners, "1000", stream="second"))[0] == []
    assert (await step(registry, learners, "0011", stream="first"))[0] == [("0001", "0011")]
    pairs, answer = await step(registry, learners, "1100", stream="second")
    assert pairs == [("1000", "1100")] and answer.instance == "second"


async def test_an_npc_whose_connection_went_stores_its_n_step_chain_then_starts_afresh(
    tmp_path,
) -> None:
    registry, learners = registry_of(tmp_path)
    keys = {"NSteps": 3, "Gamma": 0.5}
    await step(registry, learners, "0001", stream="gone", **keys)
    assert (await step(registry, learners, "0011", stream="gone", Reward=1.0, **keys))[0] == []
    learners.sent.clear()
    registry.forget_stream("gone")
    [add] = [m for m in learners.sent if isinstance(m, Add)]  # the chain, bootstrapping on
    t = add.transition.unpacked()
    assert t.reward == 1.0 and not t.done and t.obs.tolist() == [0, 0, 0, 1]
    assert (await step(registry, learners, "0111", stream="gone", **keys))[0] == []


async def test_past_max_instances_the_npc_unheard_from_longest_is_forgotten_and_told(
    tmp_path,
) -> None:
    limits = LIMITS.model_copy(update={"max_instances": 2})
    registry, learners = registry_of(tmp_path, limits)
    await step(registry, learners, "0001", Instance="A")
    await step(registry, learners, "0010", Instance="B")
    await step(registry, learners, "0100", Instance="C")  # A is forgotten
    assert len(registry.brains["Crowd"].instances) == 2
    assert (await step(registry, learners, "0011", Instance="A"))[0] == []  # starts afresh
    assert (await step(registry, learners, "0110", Instance="C"))[0] == [("0100", "0110")]


async def test_image_npcs_keep_frame_stacks_of_their_own(tmp_path) -> None:
    registry, learners = registry_of(tmp_path)
    frame = {"ObsFormat": "raw", "ObsShape": [4, 4], "FrameStack": 2}

    async def image_step(instance: str, value: int) -> int:
        pixels = bytes([value] * 16)
        payload = {"Agent": "Eyes", "ActionSelected": 1, "Reward": 0.0, "Instance": instance}
        decoded = decode(CallLearningEngine, {**payload, **frame, "Observations": pixels}, LIMITS)
        return (await registry.observe(decoded, "c1")).prediction.step

    assert await image_step("A", 10) == 0
    assert await image_step("B", 200) == 0  # B's first frame starts its own stack
    assert await image_step("A", 20) == 1
    stack_a = registry.brains["Eyes"].instances.find("A").history
    stack_b = registry.brains["Eyes"].instances.find("B").history
    assert stack_a.newest.pixels.max() == 20 and stack_b.newest.pixels.max() == 200
    assert not np.array_equal(stack_a.state(), stack_b.state())


# -- through a real engine ------------------------------------------------------------------


async def test_npcs_on_one_connection_get_answers_named_for_them_and_keep_apart(rec) -> None:
    agent = unique_agent("crowd")
    first = {"PreviousObservations": None}
    for npc, observations in (("Guard 1", "0001"), ("Guard 2", "1000")):
        answer = await rec.learn(
            transition(agent, Instance=npc, Observations=observations, **first)
        )
        assert (answer["Instance"], answer["Step"]) == (npc, 0)  # two episodes start
    answer = await rec.learn(transition(agent, Instance="Guard 1", Observations="0011", **first))
    assert (answer["Instance"], answer["Step"]) == ("Guard 1", 1)
    assert (await rec.brain(agent))["BufferFill"] == 1


async def test_a_remembered_npc_survives_save_and_load(rec) -> None:
    agent = unique_agent("kept")
    await rec.learn(transition(agent, Instance="Scout", Observations="0110"))
    assert "Errors" not in await rec.call("SaveBrain", {"Agent": agent})
    assert "Errors" not in await rec.call("LoadBrain", {"Agent": agent})
    omitted = {"PreviousObservations": None, "Observations": "0111"}
    assert (await rec.learn(transition(agent, Instance="Scout", **omitted)))["Step"] == 2
    assert (await rec.learn(transition(agent, Instance="New", **omitted)))["Step"] == 2


@pytest.mark.parametrize(("instance", "why"), [("", "1-64"), ("a" * 65, "1-64"), ("x\ny", "1-64")])
async def test_a_bad_instance_is_refused_by_name_and_stores_nothing(
    rec: Recorder, instance: str, why: str
) -> None:
    agent = unique_agent("bad")
    await rec.learn(transition(agent, Instance="Ok"))
    ack = await rec.refused("CallLearningEngine", transition(agent, Instance=instance), "Instance")
    assert why in problem_of(ack, "Instance")
    assert (await rec.brain(agent))["Step"] == 1


async def test_only_the_npcs_a_game_named_go_into_a_checkpoint(tmp_path) -> None:
    registry, learners = registry_of(tmp_path)
    await step(registry, learners, "0001", stream="c1")  # the connection's own NPC
    await step(registry, learners, "0010", stream="c1", Instance="Named")
    saved = registry.brains["Crowd"].loop_state()["instances"]
    assert saved == {"Named": "0010"}


@pytest.mark.parametrize("saved", [["0001"], {"A": None}, {"A": "12a"}, {"A": [1, "x"]}])
def test_a_checkpoint_whose_npcs_do_not_read_is_refused_whole(saved) -> None:
    from server.brains.brain import _saved_instances

    with pytest.raises(ValueError):
        _saved_instances(saved)
    assert _saved_instances({"A": [1, 2.5], "B": "0110"}) == [("A", (1.0, 2.5)), ("B", "0110")]
