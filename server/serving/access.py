"""Who may connect: the shared token, the names the engine answers for, the web origins, and
warnings about an exposed engine.

The engine runs beside a game on a developer's machine, and for teams on a shared box. By
default it listens on 127.0.0.1 only, takes any local client, answers only requests for its own
address, loopback names and ``--allowed-host`` names (so a page whose name re-resolves to this
machine, DNS rebinding, is refused), and lets web pages connect only from its own address and
from localhost (so a page on some other site, open in the same browser, cannot drive its
brains). ``--token`` makes every client prove it knows a secret; listening elsewhere without one
is allowed, with a warning (docs/SECURITY.md, the threat model).
"""

import hmac
import ipaddress
import logging
import re
from collections.abc import Awaitable, Callable, Mapping
from typing import Any, NamedTuple
from urllib.parse import urlsplit

from aiohttp import web

from protocol.keys import value_of

log = logging.getLogger("neurostudio.access")

LOCAL_NAMES = {"localhost", "127.0.0.1", "::1"}
WILDCARDS = {"0.0.0.0", "::", ""}  # --host values that listen on every address
DEFAULT_PORTS = {"http": 80, "https": 443}
# Hosts and origins refused are said once each, and at most this many: a flood of made-up
# names can fill neither the log nor the engine's memory.
SAID_AT_MOST = 100

# What a Host header or an --allowed-host may be: a DNS name, an IPv4 address or a bracketed
# IPv6 one, and (in a header) a port. Anything else (a user part, a path, spaces) is not a
# name a browser sends.
_HOST = re.compile(r"(?P<name>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+)(?::(?P<port>[0-9]{1,5}))?")


def token_refusal(expected: str | None, auth: Any, environ: Mapping[str, Any]) -> str | None:
    """Why a connection may not join, or None if it may. The token comes as Socket.IO's auth
    ``{"Token": ...}`` (any spelling of the key, as for every payload) or as an
    ``Authorization: Bearer ...`` header, for clients that can set headers but not auth."""
    if expected is None:
        return None
    given = None
    if isinstance(auth, dict):
        given = value_of(auth, "Token")
    if given is None:
        scheme, _, value = str(environ.get("HTTP_AUTHORIZATION", "")).partition(" ")
        given = value.strip() if scheme.lower() == "bearer" else None
    if given is None:
        return (
            'this engine needs a token: connect with auth {"Token": "..."} (or the header '
            '"Authorization: Bearer ..."), the value its --token or NEUROSTUDIO_TOKEN was given'
        )
    if not isinstance(given, str) or not hmac.compare_digest(
        given.encode("utf-8", "replace"), expected.encode()
    ):
        return "the token does not match this engine's"
    return None


def is_loopback(host: str) -> bool:
    if host in LOCAL_NAMES:
        return True
    return _is_ip(host) and ipaddress.ip_address(host).is_loopback


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False  # a name: it may resolve anywhere, and change what it resolves to
    return True


def host_name(value: str) -> str:
    """An ``--allowed-host`` as the Host check compares it: lower case, IPv6 unbracketed.
    Raises ValueError naming what is allowed."""
    match = _HOST.fullmatch(value.strip().rstrip("."))
    if match is None or match["port"] is not None:
        raise ValueError(
            f"--allowed-host {value!r}: give a host name or IP address as a page's address "
            "shows it, without scheme, port or path (such as engine.example.com or 10.0.0.5)"
        )
    return match["name"].strip("[]").lower()


class Host(NamedTuple):
    """A request's Host (or X-Forwarded-Host) header, parsed: its name and port, if any."""

    name: str
    port: int | None

    @classmethod
    def parse(cls, header: str) -> "Host | None":
        match = _HOST.fullmatch(header.strip())
        if match is None:
            return None
        port = int(match["port"]) if match["port"] else None
        return cls(match["name"].strip("[]").lower().rstrip("."), port)


class HostCheck:
    """Which ``Host`` a request may name: what stops DNS rebinding.

    A page on ``http://rebind.example:3000`` whose name is made to re-resolve to 127.0.0.1 is,
    for the browser, the same origin as the engine: it sends a matching ``Origin`` (or, on a
    plain GET, none at all) and may set any header it likes except ``Host``, which stays
    ``rebind.example:3000``. So every request, pages and Socket.IO handshake alike, must name
    a host this engine knows as its own: loopback names and addresses, the address it listens
    on, and each ``--allowed-host``. Listening on every address (0.0.0.0, ::), the machine's
    own addresses cannot all be known: any IP address is taken, since an address in the page's
    URL cannot be rebound; a DNS name must be listed. The port is not compared: what a page
    could rebind is the name, and a port other than the engine's means a proxy or a port
    forward that the machine's owner set up.

    ``X-Forwarded-Host`` and ``-Proto`` say what a reverse proxy was asked for; they are read
    only with ``--trust-proxy``, since any client (a rebound page too) may send them.
    """

    def __init__(self, listen_host: str, allowed: tuple[str, ...] = (), trust_proxy: bool = False):
        self.listen_host = listen_host.strip("[]").lower()
        self.allowed = frozenset(host_name(name) for name in allowed)
        self.trust_proxy = trust_proxy
        self._refused: set[str] = set()

    def accepts(self, host: Host | None) -> bool:
        if host is None:
            return False
        name = host.name
        if is_loopback(name) or name in self.allowed:
            return True
        if name == self.listen_host:
            return True
        return self.listen_host in WILDCARDS and _is_ip(name)

    def requested(self, request: web.BaseRequest) -> tuple[str, str | None]:
        """The scheme and the Host header the browser used: through a trusted proxy, what
        the nearest proxy says it was asked for (the last value: a proxy that appends keeps
        a client's own value in front of it)."""
        scheme, header = request.scheme, request.headers.get("Host")
        if self.trust_proxy:
            forwarded_proto = _last(request.headers.getall("X-Forwarded-Proto", ()))
            forwarded_host = _last(request.headers.getall("X-Forwarded-Host", ()))
            scheme = forwarded_proto.lower() if forwarded_proto else scheme
            header = forwarded_host or header
        return scheme, header

    def own_origin(self, request: web.BaseRequest) -> tuple[str, str, int] | None:
        """The engine's own origin as the browser saw it, or None when the request's Host is
        not one the engine answers for (the middleware refused it already)."""
        scheme, header = self.requested(request)
        host = Host.parse(header) if header is not None else None
        if not self.accepts(host):
            return None
        return scheme, host.name, host.port or DEFAULT_PORTS.get(scheme, 0)

    @web.middleware
    async def middleware(
        self, request: web.Request, handler: Callable[[web.Request], Awaitable[web.StreamResponse]]
    ) -> web.StreamResponse:
        """In front of every route: the pages, their files and /socket.io/ (python-socketio's
        aiohttp routes, both transports), so a refused Host reaches none of them."""
        _, header = self.requested(request)
        if header is None:  # HTTP/1.0 without Host: no browser sends that
            return await handler(request)
        if self.accepts(Host.parse(header)):
            return await handler(request)
        raise web.HTTPMisdirectedRequest(text=self._refusal(header, request.remote))

    def _refusal(self, header: str, peer: str | None) -> str:
        shown = header[:200]
        host = Host.parse(header)
        flag = f"--allowed-host {host.name}" if host else "--allowed-host NAME"
        said = host.name if host else shown  # once per name, whatever port it came with
        if said not in self._refused and len(self._refused) < SAID_AT_MOST:
            self._refused.add(said)
            log.warning(
                "refused a request from %s for the host %r, which is not a name of this "
                "engine (a web page whose name re-resolves to this machine, DNS rebinding, "
                "sends such a Host): if it is one, start the engine with %s",
                peer or "?",
                shown,
                flag,
            )
        return (
            f"This engine does not answer for the host {shown!r}: it answers for its own "
            "address, localhost and the names given with --allowed-host, so that a web page "
            "whose name re-resolves to this machine (DNS rebinding) cannot drive it. If "
            f"{shown!r} is a name of this engine, start it with {flag}.\n"
        )


def _last(values: Any) -> str | None:
    """The last entry of a header that proxies append to (``a, b``), or None."""
    entries = [entry.strip() for value in values for entry in value.split(",")]
    return entries[-1] if entries and entries[-1] else None


def origin_policy(extra: tuple[str, ...], hosts: HostCheck) -> str | Callable[[str, dict], bool]:
    """python-socketio's ``cors_allowed_origins``: ``*``, or a check that lets in the engine's
    own address (the origin that served the page, from a Host that ``hosts`` accepts),
    localhost on any port (a game's dev server), and each of ``extra``. Clients that are not
    browsers send no origin and are not asked."""
    if "*" in extra:
        return "*"
    allowed = {origin.rstrip("/").lower() for origin in extra}
    refused: set[str] = set()

    def allows(origin: str | None, environ: dict) -> bool:
        if origin is None:  # not a browser, or a same-origin GET: the Host check is for those
            return True
        page = _origin(origin)
        request = environ.get("aiohttp.request")
        own = hosts.own_origin(request) if request is not None else None
        if origin.lower() in allowed or (page and (page == own or is_loopback(page[1]))):
            return True
        if origin not in refused and len(refused) < SAID_AT_MOST:  # said once per origin
            refused.add(origin)
            log.warning(
                "a web page from %s tried to connect and was refused: start the engine with "
                "--cors-origin %s to let that site's pages in",
                origin[:200],
                origin[:200],
            )
        return False

    return allows


def _origin(origin: str) -> tuple[str, str, int] | None:
    """An Origin header as (scheme, host, port), the port filled in from the scheme."""
    try:
        parts = urlsplit(origin)
        port = parts.port
    except ValueError:
        return None
    if not parts.hostname:
        return None
    scheme = parts.scheme.lower()
    return scheme, parts.hostname.lower(), port or DEFAULT_PORTS.get(scheme, 0)


class EngineIoClientFaults(logging.Filter):
    """python-engineio logs some faults of a client's own as errors, with a traceback: a
    refused origin (the engine's own warning says it, with what to do: left out), a POST
    after the session ended, a malformed polling payload. They are the client's, not the
    engine's: logged as warnings, without the traceback."""

    OWN_WARNING = "is not an accepted origin"
    # "Unknown receive error": a websocket message that is not an Engine.IO packet (an unknown
    # packet type); python-engineio drops it and reads on.
    CLIENT_FAULTS = (
        "Session is disconnected",
        "Invalid session",
        "post request handler error",
        "Unknown receive error",
    )

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if self.OWN_WARNING in message:
            return False
        if record.levelno >= logging.ERROR and any(f in message for f in self.CLIENT_FAULTS):
            record.levelno, record.levelname = logging.WARNING, "WARNING"
            if record.exc_info and record.exc_info[1] is not None:
                record.msg = f"{message} (a client's fault: {record.exc_info[1]!r})"
                record.args = ()
            record.exc_info = record.exc_text = None
        return True

    @classmethod
    def install(cls) -> None:
        logger = logging.getLogger("engineio.server")
        if not any(isinstance(f, cls) for f in logger.filters):
            logger.addFilter(cls())


def exposure_warnings(
    host: str, token: str | None, cors_origin: tuple[str, ...], trust_proxy: bool = False
) -> list[str]:
    """What the engine's log says at start about who else could reach it."""
    warnings = []
    if not is_loopback(host) and token is None:
        warnings.append(
            f"listening on {host} without a token: anyone who can reach this machine's port "
            "can drive, save and delete its brains. Start it with --token (or set "
            "NEUROSTUDIO_TOKEN), or listen on 127.0.0.1 only"
        )
    if "*" in cors_origin:
        warnings.append(
            "--cors-origin '*': a web page from any site, open in a browser on a machine that "
            "reaches the engine, may connect to it" + ("" if token else ", and needs no token")
        )
    if trust_proxy and not is_loopback(host):
        warnings.append(
            f"--trust-proxy while listening on {host}: a client that reaches the port without "
            "the proxy may claim any host in X-Forwarded-Host. Listen on 127.0.0.1 behind the "
            "proxy, or firewall the port to the proxy"
        )
    return warnings
