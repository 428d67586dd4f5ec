"""One connection's pace: events per second, events in flight, and a client that never reads."""

import asyncio
import json
import urllib.error
import urllib.request

import pytest
from harness import Recorder, TrainerGate, logged, stop_cleanly, transition, unique_agent

from clients.embedded import EmbeddedEngine
from server.serving.pacing import TELL_EVERY_S, ConnectionPace


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_a_burst_of_the_rate_is_let_in_then_events_wait_for_the_bucket_to_refill() -> None:
    clock = Clock()
    pace = ConnectionPace(per_second=10, in_flight=100, clock=clock)
    for _ in range(10):
        assert pace.admit() is None
        pace.done()
    refusal = pace.admit()
    assert refusal is not None and "10 events a second" in refusal
    assert "MaxEventsPerSecond" in refusal
    clock.now += 0.25  # a quarter of a second: room for two and a half
    assert pace.admit() is None and pace.admit() is None and pace.admit() is not None
    assert pace.refused == 2


def test_events_in_flight_are_bounded_and_a_refusal_is_told_once_a_second() -> None:
    clock = Clock()
    pace = ConnectionPace(per_second=1000, in_flight=2, clock=clock)
    assert pace.admit() is None and pace.admit() is None
    refusal = pace.admit()
    assert refusal is not None and "MaxCallsInFlight" in refusal
    pace.done()
    assert pace.admit() is None
    assert pace.tell_now() and not pace.tell_now()
    clock.now += TELL_EVERY_S
    assert pace.tell_now()


@pytest.fixture(scope="module")
def paced():
    engine = EmbeddedEngine(["--max-events-per-second", "50"])
    engine.start()
    yield engine
    stop_cleanly(engine)


async def served_again(rec: Recorder, timeout: float = 30.0) -> dict:
    """The first GetStatus the connection's bucket lets in again (a refusal names the pace)."""
    deadline = asyncio.get_running_loop().time() + timeout
    while True:
        ack = await rec.call("GetStatus", {})
        if "Errors" not in ack:
            assert await rec.next("ReceiveStatus") == ack
            return ack
        assert ack["Errors"][0]["Field"] == "(connection)", ack
        assert asyncio.get_running_loop().time() < deadline, "the connection was not served again"
        await asyncio.sleep(0.05)


async def test_a_flood_is_refused_naming_the_limit_and_the_connection_stays_usable(paced) -> None:
    rec = await Recorder(paced.url).connect()
    agent = unique_agent("flood")
    flood = 300  # a connection's bucket starts full: a burst of 50 is let in at once
    for _ in range(flood):  # as fast as the socket takes them, without waiting for answers
        await rec.sio.emit("CallLearningEngine", transition(agent))
    error = await rec.next("ReceiveError")
    assert error["Event"] == "CallLearningEngine"
    assert error["Errors"][0]["Field"] == "(connection)"
    assert "50 events a second" in error["Errors"][0]["Problem"]
    status = await served_again(rec)  # the same connection is served once the bucket refills
    [brain] = [b for b in status["Brains"] if b["Agent"] == agent]
    # What came in is exactly what was answered: each event let in got its prediction, the
    # others nothing (a refused event stores nothing). At least the burst was let in, and
    # not all: a flood the bucket let through whole would not be paced.
    answered = rec.pending("ReceivePrediction")
    assert len(answered) == brain["Step"], (len(answered), brain)
    assert sorted(a["Step"] for a in answered) == list(range(1, brain["Step"] + 1))
    assert 50 <= brain["Step"] < flood, brain
    # Refusals (of the flood and of served_again's tries) are told at most once a second
    # (ConnectionPace's tests, with a clock), not once per refused event.
    told = 1 + len(rec.pending("ReceiveError"))
    assert told < flood - brain["Step"], (told, brain)
    await rec.disconnect()


async def test_a_second_event_while_one_is_in_flight_is_refused(tmp_path, monkeypatch) -> None:
    gate = TrainerGate(tmp_path, monkeypatch)  # the trainer waits at its start until let go
    engine = EmbeddedEngine(["--max-calls-in-flight", "1"])
    engine.start()
    try:
        await gate.held()
        rec = await Recorder(engine.url).connect()
        agent = unique_agent("busy")
        await rec.learn(transition(agent))
        # SaveBrain waits for the training process to write it, and that one is held: the
        # next event arrives while it is in flight, however fast the machine.
        # The trainer, once let go, imports torch first: seconds on a busy machine.
        saving = asyncio.create_task(rec.call("SaveBrain", {"Agent": agent}, timeout=120))
        await asyncio.sleep(0)  # sent first
        refused = await rec.call("GetStatus", {})
        assert refused["Errors"][0]["Field"] == "(connection)", refused
        assert "MaxCallsInFlight" in refused["Errors"][0]["Problem"]
        assert not saving.done()
        gate.open()
        saved = await saving
        assert "Errors" not in saved, saved
        await rec.disconnect()
    finally:
        stop_cleanly(engine)


# -- a client that does not read ------------------------------------------------------------


def polling(url: str, sid: str | None = None, body: str | None = None) -> str:
    """One Engine.IO long-polling request: GET (read) or POST (send)."""
    address = f"{url}/socket.io/?EIO=4&transport=polling" + (f"&sid={sid}" if sid else "")
    request = urllib.request.Request(address, data=body.encode() if body else None)
    with urllib.request.urlopen(request, timeout=10) as response:
        return response.read().decode()


async def test_a_client_that_never_reads_is_cut_off_and_the_others_go_on() -> None:
    engine = EmbeddedEngine(["--max-queued-packets", "32", "--max-events-per-second", "100000"])
    engine.start()
    try:
        url = engine.url
        handshake = await asyncio.to_thread(polling, url)
        sid = json.loads(handshake[1:])["sid"]
        await asyncio.to_thread(polling, url, sid, "40")  # join the namespace
        agent = unique_agent("deaf")
        event = "42" + json.dumps(["CallLearningEngine", transition(agent)])
        # It sends, and never polls for what the engine answers: they pile up. (Engine.IO
        # takes at most 16 packets in one POST.)
        for _ in range(30):
            try:
                await asyncio.to_thread(polling, url, sid, "\x1e".join([event] * 10))
            except urllib.error.HTTPError:
                break  # cut off
        line = await logged(engine, "does not read")
        assert "MaxQueuedPackets" in line and "disconnecting it" in line
        rec = await Recorder(url).connect()
        status = await rec.status()
        assert status["Connections"] == 1, status  # only this one: the deaf client is gone
        await rec.learn(transition(unique_agent("other")))
        await rec.disconnect()
    finally:
        stop_cleanly(engine)
