"""Fuzz every event of a real engine with Hypothesis, beside a control brain that must not notice.

Random and malformed emits: any JSON value (NaN and infinities as numbers and as strings,
huge numbers and strings, deep nesting), binary attachments, JSON strings that are not JSON,
payloads one field away from valid, several payloads in one emit, unknown event names, with
an ack and without. Meanwhile a control brain trains on a fixed script, in lockstep, and a
twin on a second engine trains on the same script with no fuzzer: at the end both must have
the same counters and give the same answers. The fuzzer aims at a brain of its own (its
messages may be valid, and train or reset that one), never at the control brain; a refused
CallLearningEngine must leave that brain's Step as it was. Prints events sent, answered,
refused, crashes.

    python benchmarks/fuzz.py --examples 2000

``--memory`` instead floods an engine with what costs it memory and prints its growth (RSS of
the engine's process, from /proc, before and after, in MiB): 300 calls each with one
60,000-character unknown key, from one connection and from 300 connections at once, and 50
connects each with a 1 MB auth key and a wrong token.

    python benchmarks/fuzz.py --memory
"""

import argparse
import asyncio
import json
import math
import random
import string
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import socketio  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from clients.client import EngineClient  # noqa: E402
from clients.embedded import EmbeddedEngine  # noqa: E402
from protocol import events  # noqa: E402

ACK_TIMEOUT_S = 10.0
CONTROL_STEPS = 60
CONTROL = "control-3f9c1e7a"  # the brain beside the fuzzer, never named by it
PROBES = ["0000", "1011", "0110", "1111"]

NASTY_STRINGS = ["NaN", "nan", "Infinity", "-Infinity", "inf", "1e400", "-0", "0x1F", "", " "]
NASTY_STRINGS += ["٣", "1_000", "true", "null", "{", '{"Agent": ', "[1,2", "\x00", "🎮"]
scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**80), max_value=2**80)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=40)
    | st.sampled_from(NASTY_STRINGS)
)
json_values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=24), inner),
    max_leaves=24,
)
deep = st.integers(50, 400).map(lambda depth: _nest(depth))
huge = st.sampled_from([10**300, 2**1000, -(2**64)]) | st.integers(10_000, 120_000).map(
    lambda n: "9" * n
)
attachments = st.binary(max_size=300)
anything = json_values | deep | huge | attachments | json_values.map(json.dumps)

VALID = {
    "LastAction": 0,
    "ActionSelected": 1,
    "Reward": 0.0,
    "Observations": "1011",
    "PreviousObservations": "1011",
    "MaxActions": 8,
    "BatchSize": 8,
    "BufferSize": 64,
    "Epochs": 1,
}


def _nest(depth: int) -> list:
    value: list = []
    for _ in range(depth):
        value = [value]
    return value


def near_valid(agent: str) -> st.SearchStrategy:
    """A valid CallLearningEngine with one key changed, dropped or renamed."""
    keys = st.sampled_from(sorted(VALID))

    def change(args):
        key, value, how, name = args
        payload = {"Agent": agent, **VALID}
        if how == "replace":
            payload[key] = value
        elif how == "drop":
            del payload[key]
        else:
            payload[name] = payload.pop(key)
        return payload

    how = st.sampled_from(["replace", "drop", "rename"])
    return st.tuples(keys, anything, how, st.text(max_size=30)).map(change)


FUZZED = "fuzzed"  # the brain the fuzzer's messages name


def emission(agent: str = FUZZED) -> st.SearchStrategy:
    """(event, payloads, with an ack)."""
    # "*" is python-socketio's catch-all name (a client's event of that name once went
    # unanswered): always among the names tried.
    names = st.sampled_from([*events.INBOUND_EVENTS, "*"]) | st.text(max_size=30)
    payload = anything | near_valid(agent) | st.just({"Agent": agent})
    payloads = st.lists(payload, min_size=0, max_size=3).map(tuple)
    return st.tuples(names, payloads, st.booleans())


class Tally:
    def __init__(self):
        self.sent = self.answered = self.refused = self.unanswered = 0


async def send(url: str, batch: list, tally: Tally) -> None:
    """One connection sends a batch; every acked known event must be answered."""
    client = socketio.AsyncClient(reconnection=False)
    errors: asyncio.Queue = asyncio.Queue()
    client.on("ReceiveError", errors.put_nowait)
    await client.connect(url, transports=["websocket"], wait_timeout=ACK_TIMEOUT_S)
    try:
        step = await fuzzed_step(client)
        for event, payloads, with_ack in batch:
            if event in ("connect", "disconnect", "connect_error", "message"):
                with_ack = False  # names only Socket.IO raises: ignored, never answered
            tally.sent += 1
            if not with_ack:
                await client.emit(event, payloads)
                continue
            try:
                ack = await client.call(event, payloads, timeout=ACK_TIMEOUT_S)
            except socketio.exceptions.TimeoutError:
                tally.unanswered += 1
                raise AssertionError(f"no answer to {event!r} {payloads!r:.200}") from None
            assert isinstance(ack, dict), ack
            tally.answered += 1
            if "Errors" in ack:
                tally.refused += 1
                assert set(ack) == {"Event", "Message", "Errors"}, ack
                assert ack["Errors"] and all(e["Field"] and e["Problem"] for e in ack["Errors"])
                if event == events.CALL_LEARNING_ENGINE:
                    await stored_nothing(client, step)
            step = await fuzzed_step(client)
    finally:
        await client.disconnect()


async def fuzzed_step(client: socketio.AsyncClient) -> int | None:
    """The fuzzer's brain's Step (None before it exists)."""
    status = await client.call("GetStatus", {"Agent": FUZZED}, timeout=ACK_TIMEOUT_S)
    brains = status.get("Brains") or []
    return brains[0]["Step"] if brains else None


async def stored_nothing(client: socketio.AsyncClient, before: int | None) -> None:
    after = await fuzzed_step(client)
    assert after == before, f"a refused CallLearningEngine moved Step from {before} to {after}"


def script(step: int) -> dict:
    """The control brain's transitions: the same on both engines."""
    lights = f"{step % 2}{(step // 2) % 2}{(step // 4) % 2}1"
    return {
        "last_action": step % 8,
        "action_selected": step % 8 + 1,
        "reward": float(step % 3 == 0),
        "observations": lights,
        "previous_observations": "1011",
        "max_actions": 8,
        "batch_size": 8,
        "buffer_size": 64,
        "epochs": 2,
    }


async def train(url: str, agent: str, steps: range) -> None:
    async with EngineClient(url, reconnection=False) as client:
        for step in steps:
            prediction = await client.call_learning_engine(agent=agent, **script(step))
            await client.wait_for_training(prediction)


async def measure(url: str, agent: str) -> dict:
    async with EngineClient(url, reconnection=False) as client:
        [brain] = (await client.status(agent)).brains
        answers = [
            (await client.predict(obs, agent=agent, last_action=1)).q_values for obs in PROBES
        ]
    return {
        "counters": (brain.step, brain.model_version, brain.buffer_fill, brain.train_step),
        "answers": answers,
    }


def fuzz(fuzzed: EmbeddedEngine, twin: EmbeddedEngine, examples: int, control: str) -> Tally:
    """Fuzz ``fuzzed`` with ``examples`` batches while ``control`` trains on both engines."""
    tally = Tally()
    trained = [0]
    every = max(1, examples // CONTROL_STEPS)

    @settings(
        max_examples=examples,
        deadline=None,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(st.lists(emission(), min_size=1, max_size=6))
    def one(batch: list) -> None:
        asyncio.run(send(fuzzed.url, batch, tally))
        if tally.sent // every > trained[0] and trained[0] < CONTROL_STEPS:
            asyncio.run(train(fuzzed.url, control, range(trained[0], trained[0] + 1)))
            trained[0] += 1

    one()
    asyncio.run(train(fuzzed.url, control, range(trained[0], CONTROL_STEPS)))
    asyncio.run(train(twin.url, control, range(CONTROL_STEPS)))
    beside, alone = (
        asyncio.run(measure(fuzzed.url, control)),
        asyncio.run(measure(twin.url, control)),
    )
    assert beside["counters"] == alone["counters"], (beside, alone)
    for q_beside, q_alone in zip(beside["answers"], alone["answers"], strict=True):
        close = zip(q_beside, q_alone, strict=True)
        assert all(math.isclose(a, b, rel_tol=1e-5, abs_tol=1e-6) for a, b in close)
    return tally


# -- memory floods ------------------------------------------------------------------------------

FLOOD_CALLS, FLOOD_KEY_CHARACTERS = 300, 60_000
AUTH_CONNECTS, AUTH_KEY_CHARACTERS = 50, 1_000_000
SETTLE_S = 3.0  # after a flood, for the engine to finish with what it was sent


def rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as status:
        kib = next(int(line.split()[1]) for line in status if line.startswith("VmRSS:"))
    return kib / 1024


def random_key(characters: int) -> str:
    return "".join(random.choices(string.ascii_letters, k=characters))


async def _connected(url: str, **connect) -> socketio.AsyncClient:
    client = socketio.AsyncClient(reconnection=False)
    await client.connect(url, transports=["websocket"], wait_timeout=ACK_TIMEOUT_S, **connect)
    return client


async def unknown_keys(url: str, connections: int) -> None:
    """FLOOD_CALLS valid calls, each with one long unknown key, over ``connections``."""

    async def calls(count: int) -> None:
        client = await _connected(url)
        for _ in range(count):
            payload = {"Agent": FUZZED, **VALID, random_key(FLOOD_KEY_CHARACTERS): 1}
            ack = await client.call(events.CALL_LEARNING_ENGINE, payload, timeout=60)
            assert "Errors" not in ack, ack
        await client.disconnect()

    each = FLOOD_CALLS // connections
    await asyncio.gather(*(calls(each) for _ in range(connections)))


async def auth_keys(url: str) -> None:
    """AUTH_CONNECTS connects, each with a 1 MB auth key beside a wrong token: all refused."""
    for _ in range(AUTH_CONNECTS):
        auth = {"Token": "wrong", random_key(AUTH_KEY_CHARACTERS): 1}
        try:
            client = await _connected(url, auth=auth)
        except socketio.exceptions.ConnectionError:
            continue
        await client.disconnect()
        raise AssertionError("a connect with a wrong token was let in")


def memory() -> None:
    cases = [
        ("unknown keys, 1 connection", [], lambda url: unknown_keys(url, 1)),
        ("unknown keys, 300 connections at once", [], lambda url: unknown_keys(url, 300)),
        ("auth keys, wrong token", ["--token", "right-token"], auth_keys),
    ]
    for name, flags, flood in cases:
        with EmbeddedEngine(flags) as engine:
            if not flags:  # warm: one brain made, its trainer's answers flowing
                asyncio.run(train(engine.url, FUZZED, range(1)))
            before = rss_mib(engine.process.pid)
            asyncio.run(flood(engine.url))
            time.sleep(SETTLE_S)
            after = rss_mib(engine.process.pid)
            failures = engine.failures()
        print(
            f"memory: {name}: engine RSS {before:.1f} -> {after:.1f} MiB "
            f"({after - before:+.1f} MiB); internal errors: {len(failures)}",
            flush=True,
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=2000, help="Hypothesis examples (batches)")
    parser.add_argument(
        "--memory", action="store_true", help="the memory floods instead of Hypothesis"
    )
    args = parser.parse_args()
    if args.memory:
        memory()
        return
    started = time.monotonic()
    with EmbeddedEngine() as fuzzed, EmbeddedEngine() as twin:
        tally = fuzz(fuzzed, twin, args.examples, CONTROL)
        alive = fuzzed.process.poll() is None
        failures = fuzzed.failures()
    print(
        f"fuzz: {args.examples} examples, {tally.sent} events sent, {tally.answered} acked "
        f"events answered ({tally.refused} refused with ReceiveError), {tally.unanswered} "
        f"unanswered, engine alive: {alive}, crashes and internal errors: {len(failures)}; "
        f"the control brain equal to its twin; {time.monotonic() - started:.0f} s"
    )
    for line in failures[:10]:
        print("  ", line.rstrip())


if __name__ == "__main__":
    main()
