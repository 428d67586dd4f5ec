"""Who may connect: the token, web origins, warnings about an exposed engine, and TLS."""

import asyncio
import os
import shutil
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import aiohttp
import pytest
import socketio
from harness import (
    Recorder,
    free_port,
    logged,
    run_cli,
    stop_cleanly,
    transition,
    unique_agent,
)
from needs import needs_chromium
from test_observability import CHROMIUM, CHROMIUM_ARGS

from clients.client import EngineClient
from clients.embedded import EmbeddedEngine
from server.serving.app import JOIN_WITHIN_S

TOKEN = "correct-horse-battery"


@pytest.fixture(scope="module")
def guarded():
    """An engine whose token comes from the environment, as the docs advise."""
    os.environ["NEUROSTUDIO_TOKEN"] = TOKEN
    try:
        engine = EmbeddedEngine()
        engine.start()
    finally:
        del os.environ["NEUROSTUDIO_TOKEN"]
    yield engine
    stop_cleanly(engine)  # exit 0, and no failure in its log


async def refused_with(url: str, **connect) -> str:
    """Connect a raw client that must be refused; the reason it was given."""
    client = socketio.AsyncClient(reconnection=False)
    reasons = []
    client.on("connect_error", lambda data: reasons.append(data))
    with pytest.raises(socketio.exceptions.ConnectionError):
        await client.connect(url, wait_timeout=10, **connect)
    assert not client.connected
    [error] = reasons  # python-socketio's form of the connect error: message and data
    assert error["data"] == {"Message": error["message"]}, error
    return error["message"]


async def test_without_the_token_a_client_is_refused_with_a_reason_it_can_show(guarded) -> None:
    missing = await refused_with(guarded.url)
    assert "needs a token" in missing and '{"Token": "..."}' in missing, missing
    wrong = await refused_with(guarded.url, auth={"Token": "not-the-token"})
    assert wrong == "the token does not match this engine's"
    number = await refused_with(guarded.url, auth={"Token": 12345678})
    assert number == wrong
    await logged(guarded, "refused a client")
    assert TOKEN not in "".join(guarded.output)  # never logged


async def test_with_the_token_a_game_plays_as_usual(guarded) -> None:
    agent = unique_agent("guarded")
    async with EngineClient(guarded.url, token=TOKEN, reconnection=False) as client:
        prediction = await client.call_learning_engine(
            agent=agent,
            last_action=0,
            action_selected=1,
            reward=0.0,
            observations="1011",
            previous_observations="1011",
            max_actions=8,
        )
        assert prediction.agent == agent
    # The key is matched like every payload key, and a header does as well as auth.
    rec = await Recorder(guarded.url).connect(auth={"token": TOKEN})
    await rec.learn(transition(agent))
    await rec.disconnect()
    rec = await Recorder(guarded.url).connect(headers={"Authorization": f"Bearer {TOKEN}"})
    assert (await rec.brain(agent))["Step"] == 2
    await rec.disconnect()


def test_the_token_set_from_the_environment_is_not_in_the_process_list(guarded) -> None:
    command_line = Path(f"/proc/{guarded.process.pid}/cmdline").read_bytes()
    assert TOKEN.encode() not in command_line
    assert any("clients need its token" in line for line in guarded.output)


def test_a_token_too_short_to_be_a_secret_is_refused_at_start() -> None:
    done = run_cli("--token", "abc")
    assert done.returncode == 2 and "token" in done.stderr and "8 characters" in done.stderr


def test_listening_beyond_this_machine_without_a_token_warns() -> None:
    engine = EmbeddedEngine(["--host", "0.0.0.0", "--cors-origin", "*"])
    engine.start()
    stop_cleanly(engine)
    said = "".join(engine.output)
    assert "listening on 0.0.0.0 without a token" in said and "--token" in said
    assert "--cors-origin '*'" in said


# -- origins --------------------------------------------------------------------------------


def handshake(url: str, origin: str) -> int:
    """The HTTP status of a polling handshake as a browser page from ``origin`` makes it."""
    request = urllib.request.Request(
        url + "/socket.io/?EIO=4&transport=polling", headers={"Origin": origin}
    )
    try:
        with urllib.request.urlopen(request, timeout=10) as response:
            return response.status
    except urllib.error.HTTPError as error:
        return error.code


@pytest.fixture(scope="module")
def with_origin():
    engine = EmbeddedEngine(["--cors-origin", "https://game.example.com"])
    engine.start()
    yield engine
    stop_cleanly(engine)


async def test_web_pages_connect_from_the_engine_itself_localhost_and_named_origins(
    with_origin,
) -> None:
    url = with_origin.url
    own = url  # http://127.0.0.1:PORT: the pages the engine serves
    assert handshake(url, own) == 200
    assert handshake(url, "http://localhost:5173") == 200  # a game's dev server
    assert handshake(url, "https://game.example.com") == 200  # --cors-origin
    assert handshake(url, "https://evil.example.net") == 400
    assert handshake(url, "https://game.example.com.evil.example.net") == 400
    refusal = await logged(with_origin, "https://evil.example.net tried to connect and was refused")
    assert "--cors-origin https://evil.example.net" in refusal


# -- the names the engine answers for (DNS rebinding) ---------------------------------------

POLLING = "/socket.io/?EIO=4&transport=polling"
WEBSOCKET = "/socket.io/?EIO=4&transport=websocket"


async def answer(url: str, path: str, **headers: str) -> tuple[int, str]:
    """The status and body of a GET of ``path`` with these headers (Host among them)."""
    get = {"headers": headers, "allow_redirects": False}
    async with aiohttp.ClientSession() as session, session.get(url + path, **get) as response:
        return response.status, await response.text()


async def websocket_status(url: str, **headers: str) -> int:
    """The HTTP status of a websocket handshake with these headers (101: it opened)."""
    async with aiohttp.ClientSession() as session:
        try:
            async with session.ws_connect(url + WEBSOCKET, headers=headers):
                return 101
        except aiohttp.WSServerHandshakeError as error:
            return error.status


@pytest.fixture(scope="module")
def named():
    """An engine that a name other than its address reaches too (--allowed-host)."""
    engine = EmbeddedEngine(["--allowed-host", "Engine.Example.com"])
    engine.start()
    yield engine
    stop_cleanly(engine)


def port_of(engine: EmbeddedEngine) -> int:
    return int(engine.url.rsplit(":", 1)[1])


async def test_a_rebinding_page_is_refused_on_the_socketio_handshake_and_the_pages(named) -> None:
    """A page on rebind.example whose name re-resolves to 127.0.0.1: for the browser the
    engine is that page's own origin, so Host and Origin match; the Host is not the engine's."""
    rebound = f"rebind.example:{port_of(named)}"
    page = {"Host": rebound, "Origin": f"http://{rebound}"}
    status, body = await answer(named.url, POLLING, **page)
    assert status == 421, body
    assert f"does not answer for the host '{rebound}'" in body
    assert "start it with --allowed-host rebind.example" in body
    assert await websocket_status(named.url, **page) == 421
    for transport in ("polling", "websocket"):  # and python-socketio's own client
        async with aiohttp.ClientSession() as session:  # its own is left open by a refusal
            client = socketio.AsyncClient(reconnection=False, http_session=session)
            with pytest.raises(socketio.exceptions.ConnectionError):
                await client.connect(named.url, headers=page, transports=[transport])
            assert not client.connected
    # A same-origin GET carries no Origin at all: the Host alone refuses it.
    assert (await answer(named.url, POLLING, Host=rebound))[0] == 421
    for path in ("/", "/play/match-to-sample", "/static/dashboard/index.html"):
        status, body = await answer(named.url, path, Host=rebound)
        assert status == 421 and "--allowed-host rebind.example" in body, (path, status)
    # Without --trust-proxy, a header the page may set itself changes nothing.
    spoofed = {**page, "X-Forwarded-Host": f"localhost:{port_of(named)}"}
    assert (await answer(named.url, POLLING, **spoofed))[0] == 421
    line = await logged(named, f"for the host '{rebound}'")
    assert "start the engine with --allowed-host rebind.example" in line
    # Said once for the name, whatever the port: the next refusal is another name's.
    assert (await answer(named.url, "/", Host="rebind.example:1"))[0] == 421
    assert (await answer(named.url, "/", Host="other.example"))[0] == 421
    await logged(named, "for the host 'other.example'")
    assert sum("for the host 'rebind.example" in line for line in named.output) == 1


async def test_a_flood_of_made_up_hosts_is_refused_with_a_bounded_log(named) -> None:
    from server.serving.access import SAID_AT_MOST

    for n in range(SAID_AT_MOST + 20):
        status, body = await answer(named.url, "/", Host=f"flood-{n}.example")
        assert status == 421 and f"flood-{n}.example" in body
    # Output is in order: once this origin's refusal is in, every host refusal before it is.
    assert (await answer(named.url, POLLING, Origin="https://marker.example"))[0] == 400
    await logged(named, "https://marker.example tried to connect")
    refused = [line for line in named.output if "refused a request from" in line]
    assert len(refused) == SAID_AT_MOST, len(refused)


@pytest.mark.parametrize("transport", ["polling", "websocket"])
async def test_loopback_names_and_allowed_hosts_connect(named, transport) -> None:
    port = port_of(named)
    for host in (f"localhost:{port}", f"127.0.0.2:{port}", f"[::1]:{port}", "localhost"):
        assert (await answer(named.url, POLLING, Host=host))[0] == 200, host
    # A page the engine serves under its other name: Host and Origin are that name.
    other = f"engine.example.com:{port}"
    page = {"Host": other, "Origin": f"http://{other}"}
    assert (await answer(named.url, "/", **page))[0] == 200
    rec = await Recorder(named.url).connect(headers=page, transports=[transport])
    await rec.status()  # answered: the connection is in
    await rec.disconnect()
    # The same page on another port is another origin, though its Host is accepted.
    elsewhere = {"Host": other, "Origin": "http://engine.example.com:5173"}
    assert (await answer(named.url, POLLING, **elsewhere))[0] == 400


def test_an_allowed_host_with_a_scheme_or_a_port_is_refused_at_start() -> None:
    done = run_cli("--allowed-host", "http://engine.example.com:3000")
    assert done.returncode == 2
    assert "--allowed-host 'http://engine.example.com:3000'" in done.stderr
    assert "without scheme, port or path" in done.stderr


async def test_listening_on_every_address_any_ip_is_a_host_and_a_name_must_be_listed() -> None:
    engine = EmbeddedEngine(["--host", "0.0.0.0", "--token", TOKEN])
    engine.start()
    try:
        url = f"http://127.0.0.1:{port_of(engine)}"
        # An address in a page's URL cannot be rebound: this machine's, whichever it is.
        assert (await answer(url, POLLING, Host=f"192.0.2.7:{port_of(engine)}"))[0] == 200
        assert (await answer(url, POLLING, Host="[2001:db8::7]"))[0] == 200
        assert (await answer(url, POLLING, Host="rebind.example"))[0] == 421
    finally:
        stop_cleanly(engine)


# -- behind a reverse proxy -----------------------------------------------------------------


@pytest.fixture(scope="module")
def proxied():
    """An engine behind a proxy that serves it as https://engine.example.com."""
    engine = EmbeddedEngine(["--trust-proxy", "--allowed-host", "engine.example.com"])
    engine.start()
    yield engine
    stop_cleanly(engine)


# What nginx sends on (docs/SECURITY.md): its upstream's address as Host, and what the browser
# asked for in X-Forwarded-Host and -Proto.
FORWARDED = {"X-Forwarded-Host": "engine.example.com", "X-Forwarded-Proto": "https"}


async def test_behind_a_trusted_proxy_the_pages_origin_is_the_proxys(proxied) -> None:
    port = port_of(proxied)
    page = {"Host": f"127.0.0.1:{port}", **FORWARDED, "Origin": "https://engine.example.com"}
    assert (await answer(proxied.url, POLLING, **page))[0] == 200
    rec = await Recorder(proxied.url).connect(headers=page, transports=["websocket"])
    await rec.learn(transition(unique_agent("proxied")))
    await rec.disconnect()
    stranger = {**page, "Origin": "https://elsewhere.example.com"}
    assert (await answer(proxied.url, POLLING, **stranger))[0] == 400
    # The name the proxy was asked for is checked, not the proxy's own Host.
    rebound = {**page, "X-Forwarded-Host": "rebind.example", "Origin": "https://rebind.example"}
    status, body = await answer(proxied.url, POLLING, **rebound)
    assert status == 421 and "--allowed-host rebind.example" in body
    # A proxy that appends keeps the client's own value in front: the last one is the proxy's.
    smuggled = {**rebound, "X-Forwarded-Host": "engine.example.com, rebind.example"}
    assert (await answer(proxied.url, POLLING, **smuggled))[0] == 421


async def test_without_trust_proxy_forwarded_headers_are_ignored(named) -> None:
    """The same request as a trusted proxy's, to an engine that trusts none: its own origin is
    the Host it was sent, so the page of the proxy's name is another site's."""
    port = port_of(named)
    page = {"Host": f"127.0.0.1:{port}", **FORWARDED, "Origin": "https://engine.example.com"}
    assert (await answer(named.url, POLLING, **page))[0] == 400
    await logged(named, "https://engine.example.com tried to connect and was refused")


# -- TLS ------------------------------------------------------------------------------------


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
async def test_with_a_certificate_the_engine_serves_https_and_wss(tmp_path) -> None:
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1"]
        + ["-subj", "/CN=127.0.0.1", "-keyout", str(key), "-out", str(cert)],
        check=True,
        capture_output=True,
        timeout=60,
    )
    engine = EmbeddedEngine(["--certfile", str(cert), "--keyfile", str(key)])
    engine.start()
    try:
        assert engine.url.startswith("https://127.0.0.1:")
        # A self-signed certificate: this client is told not to check it.
        rec = await Recorder(engine.url, ssl_verify=False).connect(transports=["websocket"])
        await rec.learn(transition(unique_agent("tls")))
        await rec.disconnect()
    finally:
        stop_cleanly(engine)


def test_a_certificate_without_its_key_is_refused_at_start() -> None:
    done = run_cli("--certfile", "cert.pem")
    assert done.returncode == 2 and "--certfile and --keyfile go together" in done.stderr


# -- the engine's own pages -----------------------------------------------------------------


@needs_chromium()
async def test_the_engines_pages_take_the_token_from_their_address_or_ask_for_it(guarded) -> None:
    from playwright.async_api import async_playwright

    async with async_playwright() as playwright:
        browser = await playwright.chromium.launch(
            executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True
        )
        try:
            # The fragment, which never reaches the server.
            page = await browser.new_page()
            await page.goto(f"{guarded.url}/#token={TOKEN}")
            await page.wait_for_function(
                "document.getElementById('connection').textContent === 'connected'"
            )
            assert "token" not in page.url  # taken off the address once read
            # No token: the page shows the refusal and asks; the answer connects it.
            page = await browser.new_page()
            asked = []

            async def answer(dialog) -> None:
                asked.append(dialog.message)
                await dialog.accept(TOKEN)

            page.on("dialog", answer)
            await page.goto(f"{guarded.url}/play/match-to-sample?stepMs=0&explore=40&exploit=2")
            state = await page.wait_for_function(
                "window.matchToSample.phase === 'done' && window.matchToSample", timeout=120_000
            )
            assert (await state.json_value())["step"] == 42
            assert len(asked) == 1 and "needs a token" in asked[0], asked
        finally:
            await browser.close()


# -- legacy and reconnecting clients --------------------------------------------------------


async def test_a_socketio_2_client_that_never_joins_is_told_to_upgrade() -> None:
    """What the Unreal plugin 1.5.5 and older do: open Engine.IO 4, and never send CONNECT."""
    import engineio

    engine = EmbeddedEngine()
    engine.start()
    legacy = engineio.AsyncClient()
    try:
        await legacy.connect(engine.url, transports=["websocket"], engineio_path="socket.io")
        line = await logged(engine, "never joined Socket.IO's namespace", timeout=20)
        assert "Unreal SocketIO Client plugin 1.5.5 and older" in line and "1.6.0" in line
        # A client that joins is not warned of.
        rec = await Recorder(engine.url).connect()
        await rec.status()
        await asyncio.sleep(JOIN_WITHIN_S + 1)  # a warning for it would be in by now
        await rec.disconnect()
        warned = [line for line in engine.output if "never joined" in line]
        assert len(warned) == 1, warned
    finally:
        await legacy.disconnect()
        stop_cleanly(engine)


async def test_a_game_that_connects_before_the_engine_is_up_gets_in_and_survives_a_restart(
    tmp_path,
) -> None:
    """As the Unreal plugin does by default: auto-connect at Begin Play, whether or not the
    engine is up yet, and keep reconnecting (its default delay is a few seconds)."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    args = ["--port", str(port), "--state-dir", str(tmp_path)]
    game = Recorder(url, reconnection=True, reconnection_delay=0.5, reconnection_delay_max=2)
    joined = asyncio.create_task(game.sio.connect(url, wait_timeout=10, retry=True))
    await asyncio.sleep(1)  # the game is trying while nothing listens
    assert not joined.done()
    engine = EmbeddedEngine(args)
    await asyncio.to_thread(engine.start)
    try:
        await asyncio.wait_for(joined, 30)
        agent = unique_agent("early-game")
        await game.learn(transition(agent))
        await game.trainers_running()  # so that the stop below can save the brain
        await asyncio.to_thread(stop_cleanly, engine)
        await asyncio.wait_for(game.disconnected.wait(), 10)
        engine = EmbeddedEngine(args)
        await asyncio.to_thread(engine.start)
        deadline = time.monotonic() + 30
        while not game.connected:
            assert time.monotonic() < deadline, "the game did not reconnect"
            await asyncio.sleep(0.05)
        ack = await game.learn(transition(agent))  # reconnected: it says where it starts
        assert ack["Step"] == 2  # its brain came back from the stop's checkpoint (fresh: 1)
    finally:
        await game.disconnect()
        stop_cleanly(engine)
