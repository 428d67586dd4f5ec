"""What a GetStatus costs of MaxStatusBrainsPerSecond: the payload read as decode reads it (a
JSON string naming one Agent, as Unreal sends it, costs one brain, not every brain), and the
names of saved brains it lists (SavedBrains) counted with the brains in memory."""

import asyncio
import json
from pathlib import Path

import numpy as np
from harness import Recorder, stop_cleanly, transition, unique_agent

from clients.embedded import EmbeddedEngine
from protocol.limits import Limits
from server.serving.pacing import status_cost
from server.storage import checkpoints

LIMITS = Limits()


def _saved(state_dir: Path, agent: str) -> None:
    """A brain on disk only: the engine lists its name in SavedBrains."""
    meta = {"agent": agent, "saved_at": "then"}
    answer = {"w": np.zeros(10, np.float32)}
    checkpoints.write(checkpoints.folder_for(state_dir, agent), meta, answer, answer, None)


# -- the cost function -------------------------------------------------------------------------


def test_a_json_string_naming_one_agent_costs_one_brain_like_an_object() -> None:
    assert status_cost('{"Agent":"npc1"}', 1024, 0, LIMITS) == 1
    assert status_cost({"Agent": "npc1"}, 1024, 0, LIMITS) == 1
    assert status_cost('{"agent": "npc1"}', 1024, 0, LIMITS) == 1  # any spelling decode takes


def test_a_status_of_every_brain_costs_each_brain_in_memory_and_each_saved_name() -> None:
    assert status_cost({}, 1024, 0, LIMITS) == 1024
    assert status_cost("{}", 1024, 0, LIMITS) == 1024
    assert status_cost(None, 3, 5, LIMITS) == 8  # no payload: every brain, and SavedBrains
    assert status_cost(None, 0, 0, LIMITS) == 1  # an empty engine's status is still an event


def test_saved_brains_are_counted_even_when_one_agent_is_named() -> None:
    # SavedBrains lists every name on disk whatever the GetStatus asks for.
    assert status_cost('{"Agent":"npc1"}', 1024, 500, LIMITS) == 501
    assert status_cost({"Agent": "npc1"}, 0, 7, LIMITS) == 8


def test_a_payload_decode_will_refuse_costs_one_token() -> None:
    # It lists nothing: decode answers it with a ReceiveError naming (payload).
    assert status_cost("{not json", 1024, 10, LIMITS) == 1
    assert status_cost([1, 2], 1024, 10, LIMITS) == 1
    too_big = json.dumps({"Agent": "x" * LIMITS.max_payload_bytes})
    assert status_cost(too_big, 1024, 10, LIMITS) == 1


# -- through the engine ------------------------------------------------------------------------


async def test_json_string_getstatuses_naming_one_agent_are_each_charged_one_brain(
    tmp_path: Path,
) -> None:
    engine = EmbeddedEngine(["--max-status-brains-per-second", "4", "--state-dir", str(tmp_path)])
    engine.start()
    try:
        rec = await Recorder(engine.url).connect()
        agents = [unique_agent("string") for _ in range(4)]
        for agent in agents:
            await rec.learn(transition(agent))
        # Four brains, an allowance of four: four statuses of one brain each fit at once. Were
        # each charged every brain, the first would take the whole allowance.
        payload = json.dumps({"Agent": agents[0]})
        acks = await asyncio.gather(*(rec.call("GetStatus", payload) for _ in range(4)))
        assert all("Errors" not in ack for ack in acks), acks
        assert all([b["Agent"] for b in ack["Brains"]] == [agents[0]] for ack in acks), acks
        await rec.disconnect()
    finally:
        stop_cleanly(engine)


async def test_the_saved_brains_a_getstatus_lists_are_charged_to_its_pace(tmp_path: Path) -> None:
    saved = [f"saved-{index}" for index in range(4)]
    for agent in saved:
        _saved(tmp_path, agent)
    engine = EmbeddedEngine(["--max-status-brains-per-second", "4", "--state-dir", str(tmp_path)])
    engine.start()
    try:
        rec = await Recorder(engine.url).connect()
        # No brain in memory, four names on disk: each status lists four, the whole allowance.
        first, second = await asyncio.gather(rec.call("GetStatus", {}), rec.call("GetStatus", {}))
        answered, refused = (first, second) if "Errors" in second else (second, first)
        assert "Errors" not in answered and sorted(answered["SavedBrains"]) == saved, answered
        assert "Errors" in refused, (first, second)
        problem = refused["Errors"][0]["Problem"]
        assert "MaxStatusBrainsPerSecond" in problem and "this one would take 4" in problem, problem
        await rec.disconnect()
    finally:
        stop_cleanly(engine)
