"""Both Engine.IO transports carry payloads up to the engine's limit whole. Browsers and the
official JS client start on HTTP long polling, where each emit is the body of a POST, and a
camera frame sent raw or a long observation makes that body hundreds of kilobytes."""

import asyncio
import json
import random
from collections.abc import Iterator

import aiohttp
import pytest
import socketio
from harness import EVENT_TIMEOUT_S, logged, stop_cleanly, transition, unique_agent

from clients.embedded import EmbeddedEngine
from protocol import events


@pytest.fixture(scope="module")
def engine() -> Iterator[EmbeddedEngine]:
    engine = EmbeddedEngine()
    engine.start()
    yield engine
    stop_cleanly(engine)  # exit 0, and no failure in its log


def large_key(characters: int) -> str:
    # Characters beyond the BMP: 4 bytes each in UTF-8, so a body of this many characters is
    # four times as many bytes, arriving in many reads.
    return "".join(chr(random.randint(0x1F300, 0x1F5FF)) for _ in range(characters))


@pytest.mark.parametrize("transport", ["polling", "websocket"])
async def test_a_payload_of_hundreds_of_kilobytes_arrives_whole(engine, transport) -> None:
    client = socketio.AsyncClient(reconnection=False)
    await client.connect(engine.url, transports=[transport], wait_timeout=EVENT_TIMEOUT_S)
    agent = unique_agent("large")
    try:
        for step in range(1, 6):
            payload = transition(agent, **{large_key(60_000): 1})  # about 240 kB of JSON
            ack = await client.call(events.CALL_LEARNING_ENGINE, payload, timeout=EVENT_TIMEOUT_S)
            assert "Errors" not in ack, ack
            assert ack["Agent"] == agent and ack["Step"] == step
    finally:
        await client.disconnect()


@pytest.mark.parametrize(
    "garbage",
    [
        '42["CallLearningEngine",{"Agent": ',
        '42{"Agent": "x"}',
        "42true",
        '49["CallLearningEngine"]',
        '9["CallLearningEngine"]',
    ],
    ids=["json-cut-short", "data-a-dict", "data-a-bool", "unknown-socketio-type", "not-engineio"],
)
async def test_what_is_not_a_socketio_packet_ends_that_connection_and_no_other(
    engine, garbage
) -> None:
    bystander = socketio.AsyncClient(reconnection=False)
    await bystander.connect(engine.url, transports=["websocket"], wait_timeout=EVENT_TIMEOUT_S)
    url = engine.url.replace("http", "ws", 1) + "/socket.io/?EIO=4&transport=websocket"
    async with aiohttp.ClientSession() as session, session.ws_connect(url) as raw:
        assert (await raw.receive_str()).startswith("0{")  # Engine.IO's open
        await raw.send_str("40")  # join the namespace: the engine's info, and joined
        joined = {(await raw.receive_str())[:3] for _ in range(2)}
        assert joined == {"40{", "42["}, joined
        await raw.send_str(garbage)
        if garbage.startswith("4"):  # an Engine.IO message, not Socket.IO: the engine ends it
            async with asyncio.timeout(EVENT_TIMEOUT_S):
                while (message := await raw.receive()).type == aiohttp.WSMsgType.TEXT:
                    if message.data == "1":  # Engine.IO's close
                        break
            assert message.data == "1", message
            said = await logged(engine, "sent what is not a Socket.IO packet")
            assert "disconnecting it" in said
        else:  # not Engine.IO: python-engineio's own error, the client's fault
            await logged(engine, "WARNING engineio.server: Unknown receive error (a client's fault")
    agent = unique_agent("bystander")
    ack = await bystander.call(
        events.CALL_LEARNING_ENGINE, transition(agent), timeout=EVENT_TIMEOUT_S
    )
    assert ack["Agent"] == agent and ack["Step"] == 1
    await bystander.disconnect()


async def test_cutting_a_client_that_does_not_read_holds_up_nobody(tmp_path) -> None:
    """A long-polling client drives a brain and never reads: the training notices for that
    brain pile up in its queue until the engine cuts it. The cut must not wait for that queue
    to empty (it never would): the notices go on to the game that does read."""
    engine = EmbeddedEngine(["--max-queued-packets", "16", "--state-dir", str(tmp_path)])
    engine.start()
    try:
        agent = unique_agent("shared")
        small = {"BatchSize": 4, "Epochs": 1}
        polling = f"{engine.url}/socket.io/?EIO=4&transport=polling"
        async with aiohttp.ClientSession() as session:
            async with session.get(polling) as opened:  # Engine.IO's open
                sid = json.loads((await opened.text())[1:])["sid"]
            deaf = f"{polling}&sid={sid}"
            event = "42" + json.dumps(["CallLearningEngine", transition(agent, **small)])
            for body in ("40", event):  # join, and drive the brain: its notices come here too
                async with session.post(deaf, data=body) as sent:
                    assert sent.status == 200
            reader = socketio.AsyncClient(reconnection=False)
            losses: list[dict] = []
            reader.on("ReceiveLoss", losses.append)
            await reader.connect(engine.url, transports=["websocket"])
            async with asyncio.timeout(120):  # rounds, each one notice for both clients
                while not any("does not read" in line for line in engine.output):
                    await reader.call(
                        events.CALL_LEARNING_ENGINE, transition(agent, **small), timeout=30
                    )
                    await asyncio.sleep(0.02)
            seen = len(losses)
            async with asyncio.timeout(60):  # the reader still hears of new rounds
                while len(losses) < seen + 3:
                    ack = await reader.call(
                        events.CALL_LEARNING_ENGINE, transition(agent, **small), timeout=30
                    )
                    assert "Errors" not in ack, ack
                    await asyncio.sleep(0.05)
            await reader.disconnect()
    finally:
        stop_cleanly(engine)


@pytest.mark.parametrize("garbage", [b"\xc1", b"\x93\x01\x02\x03"], ids=["not-msgpack", "a-list"])
async def test_msgpack_that_is_not_a_packet_ends_that_connection(tmp_path, garbage) -> None:
    engine = EmbeddedEngine(["--serializer", "msgpack", "--state-dir", str(tmp_path)])
    engine.start()
    try:
        url = engine.url.replace("http", "ws", 1) + "/socket.io/?EIO=4&transport=websocket"
        async with aiohttp.ClientSession() as session, session.ws_connect(url) as raw:
            assert (await raw.receive_str()).startswith("0{")  # Engine.IO's open
            await raw.send_bytes(garbage)  # a binary Engine.IO message: msgpack's packets
            async with asyncio.timeout(EVENT_TIMEOUT_S):
                while (message := await raw.receive()).type != aiohttp.WSMsgType.TEXT:
                    pass
            assert message.data == "1", message  # Engine.IO's close
        said = await logged(engine, "sent what is not a Socket.IO packet")
        assert "disconnecting it" in said
    finally:
        stop_cleanly(engine)  # and no failure in its log
