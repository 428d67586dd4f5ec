"""The aiohttp app with python-socketio: one thin handler per event, and the lifecycle.

Handlers validate with ``protocol``, hand the model to the registry, and answer twice: the
ack's return value and the matching event, as PROTOCOL.md says. A ProtocolError becomes one
``ReceiveError``; any other failure is logged and answered the same way, and the engine goes on
serving everyone else.
"""

import asyncio
import contextlib
import gc
import logging
import signal
import ssl
import time
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING, Any

import socketio
from aiohttp import web
from socketio import packet
from socketio.msgpack_packet import MsgPackPacket

from protocol import codec, events
from protocol.hyperparameters import DEFAULT_HYPERPARAMETERS
from protocol.inbound import (
    AgentRequest,
    Answers,
    CallLearningEngine,
    GetStatus,
    LoadRequest,
    Predict,
    WatchRequest,
    answers_option,
    decode,
)
from protocol.keys import shown_key
from protocol.outbound import (
    BrainSecond,
    Dashboard,
    EngineInfo,
    ErrorReply,
    Log,
    Loss,
    Prediction,
    Status,
)
from protocol.wire import FieldProblem, ProtocolError, WireModel
from server import ENGINE_NAME, __version__
from server.brains.lifecycle import STOPPING
from server.brains.metrics import TensorBoard, scalars
from server.brains.registry import BrainRegistry, Observed
from server.service.supervisor import Trainers
from server.serving import access, dashboard
from server.serving.logthrottle import LogThrottle
from server.serving.monitor import LoopLag, engine_process
from server.serving.pacing import ConnectionPace, status_cost
from server.serving.settings import EngineSettings, usable_cores
from server.storage.statedir import check_state_dir, lock_state_dir
from server.storage.store import BrainStore

if TYPE_CHECKING:
    from server.service.cluster import RayLearners

log = logging.getLogger("neurostudio.engine")

Handler = Callable[[str, Any], Awaitable[WireModel | dict]]  # a dict: its wire form already

# A stop takes well under 5 s: aiohttp gets this long for open connections (then as long
# again to cancel their handlers), while the training processes write their last checkpoints.
# A process is killed once it has said nothing for TRAINERS_STOP_S: from the stop's start, or
# from its last answer, since each checkpoint written is one (a slow or busy disk can take
# seconds for a few), but never later than STOP_LIMIT_S after the start (about the 10 s
# docker gives a container before its SIGKILL).
SHUTDOWN_TIMEOUT_S = 1.0
TRAINERS_STOP_S = 4.0
STOP_LIMIT_S = 9.0
# Except a stop that comes while a training process is still starting and brains wait for it:
# it must import torch and warm up before it can write what arrived meanwhile (about 5 s on a
# slow 2-core machine), and waiting costs nothing else, since it trains nothing yet.
STARTING_TRAINERS_STOP_S = 10.0
# A stop refuses the events that change a brain (what it would acknowledge no checkpoint
# would hold), then lets those already being handled finish, for at most this long, before
# it asks for the last checkpoints. Predict and GetStatus go on being answered.
CHANGES_A_BRAIN = frozenset(
    {
        events.CALL_LEARNING_ENGINE,
        events.SAVE_BRAIN,
        events.LOAD_BRAIN,
        events.RESET_BRAIN,
        events.DELETE_BRAIN,
    }
)
HANDLERS_DONE_S = 2.0


class _RefusesMalformed:
    """A packet class whose decode raises MalformedPacket for what no Socket.IO client sends:
    bad JSON or msgpack, a bad id or attachment count, an event or ack whose data is not a
    list (python-socketio would index it, and fail with a traceback)."""

    _CARRY_LISTS = (packet.EVENT, packet.ACK, packet.BINARY_EVENT, packet.BINARY_ACK)

    def decode(self, encoded_packet: Any) -> int:
        try:
            attachments = super().decode(encoded_packet)
        except (ValueError, KeyError, TypeError) as error:  # msgpack's: a dict without keys
            raise MalformedPacket(str(error) or type(error).__name__) from None
        if self.packet_type in self._CARRY_LISTS and not isinstance(self.data, list | None):
            raise MalformedPacket(
                f"an event's data must be a list, [name, payload, ...], not "
                f"{type(self.data).__name__}"
            )
        return attachments

    def add_attachment(self, attachment: Any) -> bool:
        try:
            return super().add_attachment(attachment)
        except ValueError as error:
            raise MalformedPacket(str(error)) from None


class EnginePacket(_RefusesMalformed, socketio.packet.Packet):
    """Socket.IO packets with orjson (``protocol/codec.py``), and never binary: the engine
    sends no bytes, so encoding skips python-socketio's walk of every payload looking for
    them. A client's binary packets still decode as before.
    """

    json = codec
    uses_binary_events = False


class EngineMsgPackPacket(_RefusesMalformed, MsgPackPacket):
    """``--serializer msgpack``'s packets, refusing what is not one as the JSON ones do."""


class MalformedPacket(ValueError):
    """What a client sent is not a Socket.IO packet: the client's fault, not the engine's."""


# What python-socketio raises, after a packet decoded, for a packet no client should send.
SOCKETIO_CLIENT_FAULTS = frozenset(
    {"Unexpected binary packet", "Unexpected CONNECT_ERROR packet.", "Unknown packet type."}
)


# A Socket.IO 2 client (the Unreal SocketIO Client plugin 1.5.5 and older) opens an Engine.IO 4
# connection but never sends the CONNECT packet that joins a namespace, so nothing it emits is
# ever handled. Not joined this long after opening: it is told in the log what to upgrade.
JOIN_WITHIN_S = 3.0


class SizedQueue(asyncio.Queue):
    """Engine.IO's queue of what waits to be sent to one client, which also counts its bytes:
    a count of packets let a client that does not read hold 10000 GetStatus answers of 1 MB."""

    def __init__(self, *args: Any, **options: Any):
        super().__init__(*args, **options)
        self.bytes = 0

    def _put(self, item: Any) -> None:  # asyncio.Queue's own hooks, under put and get
        self.bytes += _packet_bytes(item)
        super()._put(item)

    def _get(self) -> Any:
        item = super()._get()
        self.bytes -= _packet_bytes(item)
        return item


def _packet_bytes(item: Any) -> int:
    data = getattr(item, "data", None)  # an Engine.IO packet's encoded Socket.IO packet
    return len(data) if isinstance(data, str | bytes) else 0


class _WholeBody:
    """A request body whose ``read(n)`` returns all ``n`` bytes (aiohttp's ``read(n)`` returns
    at most ``n``). A client that ends the request early raises ``IncompleteReadError``,
    which python-engineio logs as the client's fault."""

    def __init__(self, content: Any):
        self._content = content

    async def read(self, length: int = -1) -> bytes:
        if length < 0:
            return await self._content.read()
        return await self._content.readexactly(length)


def _whole_body(environ: dict) -> dict:
    environ["wsgi.input"] = _WholeBody(environ["wsgi.input"])
    return environ


class EngineServer(socketio.AsyncServer):
    """python-socketio's server, which also notices connections that never join, and cuts
    off a client that does not read what it is sent (``Limits.max_queued_bytes`` and
    ``max_queued_packets``)."""

    def __init__(self, *args: Any, max_queued_packets: int, max_queued_bytes: int, **options: Any):
        super().__init__(*args, **options)
        self.max_queued_packets = max_queued_packets
        self.max_queued_bytes = max_queued_bytes
        self.eio.create_queue = SizedQueue  # each Engine.IO socket's queue (engineio 4)
        # python-engineio's aiohttp driver reads a polling POST with StreamReader.read(n),
        # which gives what has arrived so far, not n bytes: a payload of a few hundred kB came
        # cut, and failed in the handler (tests/test_transports.py). This server's own copy of
        # the driver's table reads the whole body; the module's table is left as it is.
        translate = self.eio._async["translate_request"]
        self.eio._async = {
            **self.eio._async,
            "translate_request": lambda request: _whole_body(translate(request)),
        }
        self._cut: set[str] = set()  # Engine.IO sids being disconnected for not reading
        self._malformed_log = LogThrottle("this address")
        self._faked: set[str] = set()  # Engine.IO sids told of an event only Socket.IO raises

    async def _handle_eio_message(self, eio_sid, data):
        """A packet that is not Socket.IO (JSON cut short, an unknown type) ends its client's
        connection with a warning, as Socket.IO's reference server closes on a parse error:
        python-socketio would log each as an engine error, with a traceback, and go on."""
        try:
            await super()._handle_eio_message(eio_sid, data)
        except ValueError as error:
            if not isinstance(error, MalformedPacket) and str(error) not in SOCKETIO_CLIENT_FAULTS:
                raise
            peer = _peer(self.environ.get(eio_sid) or {})
            self._malformed_log.warning(
                log,
                peer,
                "a client from %s sent what is not a Socket.IO packet (%s): disconnecting it",
                peer,
                shown_key(str(error)),
            )
            self._binary_packet.pop(eio_sid, None)
            await self._end(eio_sid)

    async def _send_packet(self, eio_sid, pkt):  # python-socketio's hooks: acks ...
        if not await self._cut_if_not_reading(eio_sid):
            await super()._send_packet(eio_sid, pkt)

    async def _send_eio_packet(self, eio_sid, eio_pkt):  # ... and emitted events
        if not await self._cut_if_not_reading(eio_sid):
            await super()._send_eio_packet(eio_sid, eio_pkt)

    async def emit_to(self, sid: str, event: str, data: Any) -> None:
        """``emit(event, data, to=sid)``, sent at once: python-socketio's emit makes a task per
        recipient and waits for it, which was a third of an answer's event (and let the
        client's writer send the event and the ack apart). A client gone is sent nothing."""
        eio_sid = self.manager.eio_sid_from_sid(sid, "/")
        if eio_sid is not None:
            event_packet = self.packet_class(packet.EVENT, namespace="/", data=[event, data])
            await self._send_packet(eio_sid, event_packet)

    async def _cut_if_not_reading(self, eio_sid: str) -> bool:
        """True if the client has MaxQueuedBytes or MaxQueuedPackets waiting: it is then
        disconnected."""
        socket = self.eio.sockets.get(eio_sid)
        if socket is None:
            return False
        queued = getattr(socket.queue, "bytes", 0)
        packets = socket.queue.qsize()
        if queued < self.max_queued_bytes and packets < self.max_queued_packets:
            return False
        if eio_sid not in self._cut:
            self._cut.add(eio_sid)
            limit = "MaxQueuedBytes" if queued >= self.max_queued_bytes else "MaxQueuedPackets"
            log.warning(
                "a client from %s has %d packets (%d bytes) waiting that it does not read "
                "(%s): disconnecting it",
                _peer(self.environ.get(eio_sid) or {}),
                packets,
                queued,
                limit,
            )
            await self._end(eio_sid)
        return True

    async def _end(self, eio_sid: str) -> None:
        """End a client's connection at once, dropping what waits to be sent to it.
        python-engineio's own disconnect waits until its queue has been read, which a client
        that does not read never does: the emit that cut it (the training notices' publisher,
        say) would wait for ever, and its queue stay in memory."""
        socket = self.eio.sockets.get(eio_sid)
        if socket is None:
            return
        while not socket.queue.empty():
            socket.queue.get_nowait()
            socket.queue.task_done()
        await socket.close(wait=False, reason=self.eio.reason.SERVER_DISCONNECT)  # sends CLOSE
        self.eio.sockets.pop(eio_sid, None)

    async def _handle_eio_disconnect(self, eio_sid, reason):  # python-socketio's own hook
        self._cut.discard(eio_sid)
        self._faked.discard(eio_sid)
        await super()._handle_eio_disconnect(eio_sid, reason)

    async def _handle_event(self, eio_sid, namespace, id, data):  # python-socketio's own hook
        if not data:
            return  # an event packet with no name (``42[]``): nothing to answer
        # python-socketio would run the engine's own connect and disconnect handlers for a
        # client's event of that name: a client could fake a disconnect, or a new
        # connection with an environ of its choosing. Only Socket.IO raises them.
        if isinstance(data[0], str) and data[0] in self.reserved_events:
            if eio_sid not in self._faked:  # said once per connection
                self._faked.add(eio_sid)
                log.warning(
                    "a client sent an event named %r, which only Socket.IO raises: ignored",
                    data[0],
                )
            return

        await super()._handle_event(eio_sid, namespace, id, data)

    def _get_event_handler(self, event, namespace, args):  # python-socketio's own hook
        # An event named "*" would reach the catch-all handler as if it were the event's
        # name, without it (and a name that is not a string cannot be looked up): both go to
        # the catch-all with their name, and are refused as unknown events.
        if event == "*" or not isinstance(event, str):
            return self.handlers.get(namespace, {}).get("*"), (event, *args)
        return super()._get_event_handler(event, namespace, args)

    async def _handle_eio_connect(self, eio_sid, environ):  # python-socketio's own hook
        await super()._handle_eio_connect(eio_sid, environ)
        asyncio.get_running_loop().call_later(JOIN_WITHIN_S, self._check_joined, eio_sid, environ)

    def _check_joined(self, eio_sid: str, environ: dict) -> None:
        if eio_sid not in self.eio.sockets or self.manager.sid_from_eio_sid(eio_sid, "/"):
            return  # gone, or joined
        peer = _peer(environ)
        log.warning(
            "a client from %s opened a connection %.0f s ago but never joined Socket.IO's "
            "namespace, so the engine cannot hear it. This is what Socket.IO 2 clients do, "
            "such as the Unreal SocketIO Client plugin 1.5.5 and older: update the plugin to "
            "1.6.0 or newer (or the client to Socket.IO 3 or 4)",
            peer,
            JOIN_WITHIN_S,
        )


def _peer(environ: dict) -> str:
    """The address a client connected from, for the log."""
    # python-engineio's aiohttp driver writes REMOTE_ADDR as 127.0.0.1 for every client.
    request = environ.get("aiohttp.request")
    return (request.remote if request else None) or environ.get("REMOTE_ADDR") or "?"


def _room(agent: str) -> str:
    return f"agent:{agent}"


DASHBOARD = "dashboard"  # the room of the connections that watch (WatchDashboard)
METRICS_S = 1.0


class Engine:
    """The engine's parts and their wiring. ``app`` is what aiohttp serves."""

    def __init__(self, settings: EngineSettings):
        self.settings = settings
        self.limits = settings.effective_limits()
        self.device = _resolve_device(settings.device)
        self.started = time.monotonic()
        access.EngineIoClientFaults.install()
        self.hosts = access.HostCheck(settings.host, settings.allowed_host, settings.trust_proxy)
        self.sio = EngineServer(
            max_queued_packets=self.limits.max_queued_packets,
            max_queued_bytes=self.limits.max_queued_bytes,
            async_mode="aiohttp",
            cors_allowed_origins=access.origin_policy(settings.cors_origin, self.hosts),
            serializer=EnginePacket if settings.serializer == "json" else EngineMsgPackPacket,
            max_http_buffer_size=self.limits.transport_buffer_bytes(),
        )
        self.app = web.Application(middlewares=[self.hosts.middleware])  # before every route
        self.sio.attach(self.app)
        dashboard.add_routes(self.app)
        self.trainers = self._learner_service(settings)
        check_state_dir(settings.state_dir)
        # One writer per folder, held until _stopped: gateways of one Ray cluster name share
        # it, since their brains' learners write it (--ray local's cluster ends with this engine).
        # Taken at once; serve() awaits an earlier engine's training processes before _start.
        cluster = settings.cluster_name if settings.ray not in (None, "local") else None
        self.state_lock = lock_state_dir(settings.state_dir, cluster)
        self.registry = BrainRegistry(
            self.limits,
            self.trainers,
            settings.seed,
            settings.trainer_queue_bytes,
            notify=lambda agent, payload: self._notices.put_nowait((agent, payload)),
            store=BrainStore(
                settings.state_dir,
                with_buffer=not settings.no_save_buffer,
                max_bytes=settings.max_state_bytes,
                evict=settings.evict_saved_brains,
            ),
            driven=lambda agent: any(agent in agents for agents in self._agents_of.values()),
            journal=settings.ray is None,
            # Written at each autosave tick: without one, no entry waits in memory for it.
            journal_to_disk=settings.ray is None and settings.autosave_seconds > 0,
        )
        self._agents_of: dict[str, set[str]] = {}  # connected sid -> agents it drives
        self._paces: dict[str, ConnectionPace] = {}  # connected sid -> its events' budget
        self._acks_only: set[str] = set()  # connected with Answers "ack"
        # Lines about clients' faults, bounded per connection and per address (refused
        # connects): a flood of refusals is answered every time but not logged every time.
        self._client_log = LogThrottle("this client")
        self._address_log = LogThrottle("this address")
        self._notices: asyncio.Queue[tuple[str, WireModel]] = asyncio.Queue()
        self._publisher: asyncio.Task | None = None
        self.loop_lag = LoopLag()
        self._monitor: asyncio.Task | None = None
        self._autosave: asyncio.Task | None = None
        self._metrics: asyncio.Task | None = None
        self.tensorboard = TensorBoard(settings.logdir) if settings.logdir else None
        self._stopping_since = 0.0
        self.stopping = False  # set when the stop begins: CHANGES_A_BRAIN are refused
        self._changing = 0  # handlers of CHANGES_A_BRAIN events under way
        self._changes_done = asyncio.Event()  # set each time the last of them ends
        self._trainers_stop_s = TRAINERS_STOP_S
        self.app.on_startup.append(self._start)
        self.app.on_shutdown.append(self._stop)
        self.app.on_cleanup.append(self._stopped)
        self.sio.on("connect", self._connect)
        self.sio.on("disconnect", self._disconnect)
        for event, handler in {
            events.CALL_LEARNING_ENGINE: self._call_learning_engine,
            events.PREDICT: self._predict,
            events.GET_STATUS: self._get_status,
            events.RESET_BRAIN: self._reset_brain,
            events.DELETE_BRAIN: self._delete_brain,
            events.SAVE_BRAIN: self._save_brain,
            events.LOAD_BRAIN: self._load_brain,
            events.WATCH_DASHBOARD: self._watch_dashboard,
        }.items():
            self.sio.on(event, self._guarded(event, handler))
        self.sio.on("*", self._unknown_event)

    # -- lifecycle ------------------------------------------------------------------------

    def _learner_service(self, settings: EngineSettings) -> "Trainers | RayLearners":
        """This machine's training processes; or with --ray, a Ray cluster's learners."""

        def on_answer(messages):
            self.registry.trainer_answered(messages)

        def on_lost(index, reason):
            self.registry.trainer_lost(index, reason)

        if settings.ray is None:
            options = (settings.torch_threads, settings.trainer_niceness)
            count = settings.trainer_count()
            log.info(
                "%d training process%s (--trainers %s; %d CPU cores)",
                count,
                "" if count == 1 else "es",
                settings.trainers,
                usable_cores(),
            )
            return Trainers(
                count,
                self.device,
                *options,
                on_answer,
                on_lost,
                state_dir=settings.state_dir,
            )
        from server.service.cluster import RayLearners

        return RayLearners(
            settings.ray,
            settings.cluster_name,
            settings.learners,
            settings.learner_cpus,
            settings.learner_gpus,
            settings.torch_threads,
            on_answer,
            on_lost,
            saves_pending=lambda: bool(self.registry.store.pending),
            token_file=settings.ray_token_file,
        )

    async def _start(self, _app: web.Application) -> None:
        await self.trainers.start()
        # Everything imported and built so far (pydantic, NumPy, the sockets: many thousands
        # of objects) lives as long as the engine. Frozen, the garbage collector stops walking
        # it, and a full collection under load takes a few ms instead of 60-90 (benchmarks/load.py).
        gc.collect()
        gc.freeze()
        self._publisher = asyncio.create_task(self._publish(), name="publisher")
        self._monitor = asyncio.create_task(self.loop_lag.run(), name="loop-lag")
        if self.settings.autosave_seconds > 0:
            self._autosave = asyncio.create_task(self._autosaves(), name="autosave")
        self._metrics = asyncio.create_task(self._seconds(), name="metrics")
        await asyncio.to_thread(self.registry.store.scan)
        log.info(
            "brains are kept in %s (%d saved; autosave %s)",
            self.settings.state_dir,
            len(self.registry.store.known),
            f"every {self.settings.autosave_seconds:g} s" if self._autosave else "off",
        )

    async def begin_stop(self) -> None:
        """The stop's first half, while the connections still deliver events (before
        aiohttp's shutdown stops reading them): what would change a brain is refused from
        now on (CHANGES_A_BRAIN), the calls under way finish, every brain that changed is
        saved, and this waits for those checkpoints (as long as the training processes are
        given to stop). So nothing acknowledged is left out of them, and a game that calls
        meanwhile is told why nothing is stored."""
        if self.stopping:
            return
        self._stopping_since = time.monotonic()
        self.stopping = True
        self.registry.holds.release_all()  # no answer waits for rounds the stop gives up
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(HANDLERS_DONE_S):
                while self._changing:
                    self._changes_done.clear()
                    await self._changes_done.wait()
        starting = not all(t.running for t in self.trainers.status(lambda _: 0))
        waiting = starting and bool(self.registry.lives.unsaved())  # brains it must write first
        self._trainers_stop_s = STARTING_TRAINERS_STOP_S if waiting else TRAINERS_STOP_S
        saving = await self.registry.lives.stop()  # a call still under way stores nothing
        self.trainers.ask_to_stop()  # after the Saves: each process writes them, then stops
        log.info("stopping: %d brains to save", saving)
        written = [pending.done for pending in self.registry.store.pending.values()]
        if written:
            remaining = self._stopping_since + self._trainers_stop_s - time.monotonic()
            await asyncio.wait(written, timeout=max(0.0, remaining))

    async def _stop(self, _app: web.Application) -> None:
        await self.begin_stop()  # done already where serve() runs the engine
        # Connections are not disconnected one by one: a Socket.IO disconnect tells clients
        # not to reconnect, and games should find the engine again when it restarts. aiohttp
        # drops them when its shutdown timeout ends.
        await self.sio.shutdown()
        tasks = [
            task for task in (self._publisher, self._monitor, self._autosave, self._metrics) if task
        ]
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        gc.unfreeze()  # an engine that stops takes its start-up objects' exemption with it

    async def _stopped(self, _app: web.Application) -> None:
        if self.tensorboard is not None:
            self._take_seconds()  # the last one
            self.tensorboard.close()
        deadline = self._stopping_since + self._trainers_stop_s
        limit = self._stopping_since + max(STOP_LIMIT_S, self._trainers_stop_s)
        if not await self.trainers.wait_stopped(deadline, TRAINERS_STOP_S, limit):
            log.warning(
                "a training process was still writing or training %.1f s after the stop "
                "began: killed it (a checkpoint it was writing is not used; its brain's "
                "previous one stays)",
                time.monotonic() - self._stopping_since,
            )
        unsaved = self.registry.lives.unsaved()
        if unsaved:
            log.warning(
                "not saved at this stop: %s (what they learnt since their last checkpoint "
                "is lost, as after a crash)",
                ", ".join(unsaved),
            )
        self.state_lock.release()  # nothing writes the folder any more: the next engine may

    async def _seconds(self) -> None:
        """Once a second: every brain's second for TensorBoard and the dashboards watching."""
        while True:
            await asyncio.sleep(METRICS_S)
            try:
                seconds = self._take_seconds()
                if seconds:
                    payload = Dashboard(
                        uptime_s=round(time.monotonic() - self.started, 3), brains=seconds
                    )
                    await self.sio.emit(events.RECEIVE_DASHBOARD, payload.to_wire(), room=DASHBOARD)
            except Exception:  # one bad second must not end them
                log.exception("could not report a second of training")

    def _take_seconds(self) -> list[BrainSecond]:
        seconds = [s for brain in self.registry.brains.values() if (s := brain.second())]
        if self.tensorboard is not None:
            for second in seconds:
                self.tensorboard.add(second.agent, scalars(second, METRICS_S))
        return seconds

    async def _watch_dashboard(self, sid: str, payload: Any) -> WireModel:
        decode(WatchRequest, payload, self.limits)
        await self.sio.enter_room(sid, DASHBOARD)
        return Log(level="info", message="this connection receives ReceiveDashboard every second")

    async def _autosaves(self) -> None:
        while True:
            await asyncio.sleep(self.settings.autosave_seconds)
            try:
                # The journals first, in worker threads (the loop goes on answering): they
                # need no training process, so what came before it is up is kept too.
                await self.registry.lives.flush_journals()
            except Exception:  # one bad round of writes must not end the autosave
                log.exception("journal flush failed")
            try:
                self.registry.lives.autosave()
            except Exception:  # one bad round of saves must not end the autosave
                log.exception("autosave failed")

    # -- connections ----------------------------------------------------------------------

    @property
    def connections(self) -> int:
        return len(self._agents_of)

    async def _connect(self, sid: str, environ: dict, auth: Any = None) -> None:
        peer = _peer(environ)
        refusal = access.token_refusal(self.settings.token, auth, environ)
        try:
            answers = answers_option(auth, environ.get("QUERY_STRING", ""))
        except ProtocolError as error:
            refusal = refusal or f"{error.problems[0].field} {error.problems[0].problem}"
        if refusal is not None:
            self._address_log.warning(log, peer, "refused a client from %s: %s", peer, refusal)
            # The client's connect error: its message, and data {"Message": ...} (PROTOCOL.md).
            raise socketio.exceptions.ConnectionRefusedError(refusal, {"Message": refusal})
        self._agents_of[sid] = set()
        if answers is Answers.ACK:
            self._acks_only.add(sid)
        self._paces[sid] = ConnectionPace(
            self.limits.max_events_per_second, self.limits.max_calls_in_flight, limits=self.limits
        )
        log.info("client %s connected from %s (%d connected)", sid, peer, self.connections)
        await self.sio.emit_to(sid, events.RECEIVE_ENGINE_INFO, self.engine_info().to_wire())

    async def _disconnect(self, sid: str, reason: Any = None) -> None:
        agents = self._agents_of.pop(sid, set())
        self._paces.pop(sid, None)
        self._acks_only.discard(sid)
        self._client_log.forget(sid, log)
        self.registry.forget_stream(sid)
        log.info(
            "client %s disconnected (%s); its brains stay: %s",
            sid,
            reason,
            ", ".join(sorted(agents)) or "none",
        )

    def engine_info(self) -> EngineInfo:
        return EngineInfo(
            engine=ENGINE_NAME,
            version=__version__,
            protocol_version=events.PROTOCOL_VERSION,
            device=self.device,
            defaults=DEFAULT_HYPERPARAMETERS,
            limits=self.limits,
            transport_buffer_bytes=self.limits.transport_buffer_bytes(),
        )

    # -- events ---------------------------------------------------------------------------

    async def _unknown_event(self, event: Any, sid: str, *args: Any) -> dict:
        """Any other event name: refused like a bad payload, naming the events there are."""
        shown = shown_key(event)

        async def refuse(_sid: str, _payload: Any) -> WireModel:
            raise ProtocolError.single(
                "(event)",
                f"the engine has no event '{shown}': it takes " + ", ".join(events.INBOUND_EVENTS),
            )

        return await self._guarded(shown, refuse)(sid, *args[:1])

    def _guarded(self, event: str, handler: Handler):
        async def handle(sid: str, *args: Any) -> dict:
            pace = self._paces.get(sid)
            refusal = pace.admit(event, self._cost(event, args)) if pace else None
            if refusal is not None:
                reply = ErrorReply(
                    event=event,
                    message=f"{event} refused: {refusal}",
                    errors=[FieldProblem(field="(connection)", problem=refusal)],
                )
                if pace.tell_now():
                    self._client_log.warning(
                        log, sid, "%s from %s refused: %s", event, sid, refusal
                    )
                    return await self._emit_answer(sid, events.RECEIVE_ERROR, reply)
                return reply.to_wire()
            changes = event in CHANGES_A_BRAIN
            if changes:
                self._changing += 1
            try:
                if len(args) > 1:
                    raise ProtocolError.single("(payload)", f"send one payload, not {len(args)}")
                if changes and self.stopping:
                    raise ProtocolError.single("(engine)", STOPPING)
                answer = await handler(sid, args[0] if args else None)
                return answer if isinstance(answer, dict) else answer.to_wire()
            except ProtocolError as error:
                reply = ErrorReply(event=event, message=error.message, errors=error.problems)
                self._client_log.warning(
                    log, sid, "%s from %s refused: %s", event, sid, error.message
                )
            except Exception:
                log.exception("%s from %s failed inside the engine", event, sid)
                reply = ErrorReply(
                    event=event,
                    message="internal engine error (logged by the engine); nothing was stored",
                    errors=[FieldProblem(field="(engine)", problem="internal error")],
                )
            finally:
                if pace is not None:
                    pace.done()
                if changes:
                    self._changing -= 1
                    if not self._changing:
                        self._changes_done.set()
            return await self._emit_answer(sid, events.RECEIVE_ERROR, reply)

        return handle

    def _cost(self, event: str, args: tuple) -> int:
        """What an event takes of its own allowance (``server/pacing.COSTLY``): a GetStatus,
        one token per brain and per saved brain's name it lists (``status_cost``)."""
        if event != events.GET_STATUS:
            return 1
        brains = self.registry.brains
        return status_cost(
            args[0] if args else None,
            len(brains),
            len(self.registry.store.known - brains.keys()),  # its SavedBrains
            self.limits,
        )

    async def _call_learning_engine(self, sid: str, payload: Any) -> dict:
        observed = await self.registry.observe(
            decode(CallLearningEngine, payload, self.limits), sid
        )
        agent = observed.prediction.agent
        agents = self._agents_of.get(sid)
        if agents is not None and agent not in agents:  # None: it has just disconnected
            agents.add(agent)
            await self.sio.enter_room(sid, _room(agent))
        if self.settings.verbose:
            log.info("%s", _verbose_line(observed.prediction))
        return await self._answer(sid, observed)

    async def _predict(self, sid: str, payload: Any) -> dict:
        observed = await self.registry.predict(decode(Predict, payload, self.limits), sid)
        return await self._answer(sid, observed)

    async def _tell(self, sid: str, logs: list[Log]) -> None:
        for entry in logs:
            await self.sio.emit_to(sid, events.RECEIVE_LOG, entry.to_wire())

    async def _answer(self, sid: str, observed: Observed) -> dict:
        await self._tell(sid, observed.logs)
        return await self._emit_answer(sid, events.RECEIVE_PREDICTION, observed.prediction)

    async def _emit_answer(self, sid: str, event: str, answer: WireModel) -> dict:
        """An answer as an event too, unless the connection asked for acks alone; its wire
        form, for the ack (made once for both)."""
        wire = answer.to_wire()
        if sid not in self._acks_only:
            await self.sio.emit_to(sid, event, wire)
        return wire

    async def _get_status(self, sid: str, payload: Any) -> dict:
        decoded = decode(GetStatus, payload, self.limits)
        request = decoded.message
        clients: dict[str, int] = {}
        for agents in self._agents_of.values():
            for agent in agents:
                clients[agent] = clients.get(agent, 0) + 1
        status = Status(
            engine=ENGINE_NAME,
            version=__version__,
            uptime_s=round(time.monotonic() - self.started, 3),
            connections=self.connections,
            transitions=self.registry.transitions,
            train_rounds=self.registry.lives.train_rounds,
            loop_lag_ms=self.loop_lag.worst_ms(),
            trainer_restarts=sum(self.trainers.restarts),
            memory_used=self.registry.lives.memory_used,
            memory_budget=self.limits.memory_budget,
            process=engine_process(),
            trainers=self.trainers.status(self.registry.brains_on),
            state_dir=str(self.settings.state_dir),
            saved_brains=sorted(self.registry.store.known - self.registry.brains.keys()),
            brains=await self.registry.status(request.agent, clients),
        )
        await self._tell(sid, self.registry.unknown_keys(request.agent, decoded.unknown_keys))
        # Its wire form made once for ack and event: with 1024 brains, encoding it is most of
        # a GetStatus's cost.
        wire = status.to_wire()
        await self.sio.emit_to(sid, events.RECEIVE_STATUS, wire)
        return wire

    async def _reset_brain(self, sid: str, payload: Any) -> WireModel:
        return await self._agent_event(sid, payload, self.registry.lives.reset)

    async def _delete_brain(self, sid: str, payload: Any) -> WireModel:
        decoded = decode(AgentRequest, payload, self.limits)
        agent = decoded.message.agent
        unknown = self.registry.unknown_keys(agent, decoded.unknown_keys)
        entry = await self.registry.lives.delete(agent)
        self.registry.holds.settle()  # answers held for a deleted brain go now
        if self.tensorboard is not None:
            self.tensorboard.forget(agent)
        for agents in self._agents_of.values():
            agents.discard(agent)
        await self.sio.close_room(_room(agent))
        await self._tell(sid, [entry, *unknown])
        return entry

    async def _save_brain(self, sid: str, payload: Any) -> WireModel:
        return await self._agent_event(sid, payload, self.registry.lives.save)

    async def _load_brain(self, sid: str, payload: Any) -> WireModel:
        return await self._agent_event(
            sid, payload, lambda m: self.registry.lives.load(m.agent, m.checkpoint), LoadRequest
        )

    async def _agent_event(
        self, sid: str, payload: Any, act, model: type[AgentRequest] = AgentRequest
    ) -> WireModel:
        """An event on one brain that answers with a ReceiveLog; ``act`` takes the agent's
        name (or, given a ``model`` of its own, the decoded request)."""
        decoded = decode(model, payload, self.limits)
        request = decoded.message
        entry = await (act(request) if model is not AgentRequest else act(request.agent))
        self.registry.holds.settle()  # a reset or load leaves no round pending to wait for
        await self._tell(
            sid, [entry, *self.registry.unknown_keys(entry.agent, decoded.unknown_keys)]
        )
        return entry

    # -- what training says ----------------------------------------------------------------

    async def _publish(self) -> None:
        """Tell each agent's clients what the registry heard from training, in order."""
        while True:
            agent, payload = await self._notices.get()
            try:
                event = events.RECEIVE_LOSS if isinstance(payload, Loss) else events.RECEIVE_LOG
                if isinstance(payload, Loss) and self.settings.verbose:
                    log.info(
                        "%s round %d: loss %.6f (%d epochs, buffer %d, %.2f ms)",
                        agent,
                        payload.model_version,
                        payload.loss,
                        payload.epochs,
                        payload.buffer_fill,
                        payload.round_ms,
                    )
                await self.sio.emit(event, payload.to_wire(), room=_room(agent))
            except Exception:  # one bad report must not end the publisher
                log.exception("could not tell the clients of brain '%s' of training", agent)


def _resolve_device(name: str) -> str:
    """The training device, checked here so that a wrong one stops the engine at once. The
    engine's own process answers with NumPy: it imports torch only to check a CUDA device
    (about a second), so that the port opens sooner."""
    kind, _, number = name.partition(":")
    if kind == "cpu" and not number:
        return "cpu"
    if kind != "cuda" or not (number == "" or number.isdigit()):
        raise ValueError(f"--device {name!r}: only cpu, cuda and cuda:N are supported")
    import torch

    if not torch.cuda.is_available():
        raise ValueError(f"--device {name}: CUDA is not available here (use --device cpu)")
    if number and int(number) >= torch.cuda.device_count():
        raise ValueError(f"--device {name}: this machine has {torch.cuda.device_count()} GPU(s)")
    return name


async def serve(settings: EngineSettings, stop: asyncio.Event) -> None:
    """Run the engine until ``stop`` is set. Prints the address once it is listening."""
    engine = Engine(settings)
    # Before the engine writes its folder, starts its training processes or listens; awaited
    # (up to 30 s after a kill -9 of the previous engine), so a SIGINT or SIGTERM stops it.
    if not await engine.state_lock.earlier_trainers_ended(stop):
        log.info("stopped while waiting for the previous engine's training process")
        return
    runner = web.AppRunner(
        engine.app, handle_signals=False, shutdown_timeout=SHUTDOWN_TIMEOUT_S, access_log=None
    )
    await runner.setup()
    tls = _tls_context(settings)
    site = web.TCPSite(runner, settings.host, settings.port, ssl_context=tls)
    await site.start()
    port = runner.addresses[0][1] if runner.addresses else settings.port
    engine.state_lock.listening(port)  # for the refusal of a second engine on its folder
    for warning in access.exposure_warnings(
        settings.host, settings.token, settings.cors_origin, settings.trust_proxy
    ):
        log.warning("%s", warning)
    log.info(
        "%s %s listening on %s://%s:%d (device %s%s)",
        ENGINE_NAME,
        __version__,
        "https" if tls else "http",
        settings.host,
        port,
        engine.device,
        "; clients need its token" if settings.token else "",
    )
    try:
        await stop.wait()
    finally:
        log.info("stopping")
        await engine.begin_stop()
        await runner.cleanup()
        log.info("stopped")


def _tls_context(settings: EngineSettings) -> ssl.SSLContext | None:
    """https and wss with --certfile and --keyfile; None for plain http."""
    if settings.certfile is None:
        return None
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    try:
        context.load_cert_chain(settings.certfile, settings.keyfile)
    except (OSError, ssl.SSLError) as error:
        raise ValueError(f"--certfile/--keyfile: cannot load them: {error}") from None
    return context


def run(settings: EngineSettings) -> int:
    """Serve until SIGINT or SIGTERM; exit code 0 on a clean stop."""

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        log.info("event loop: %s", type(loop).__module__.split(".")[0])
        await serve(settings, stop)

    try:
        with asyncio.Runner(loop_factory=_loop_factory(settings.event_loop)) as runner:
            runner.run(main())
    except ValueError as error:
        log.error("%s", error)
        return 2
    except OSError as error:
        log.error("cannot listen on %s:%d: %s", settings.host, settings.port, error)
        return 1
    return 0


def _loop_factory(choice: str) -> Callable[[], asyncio.AbstractEventLoop] | None:
    """uvloop's loop for ``auto`` where it is installed (benchmarks/levers.py measures it)."""
    if choice == "asyncio":
        return None
    try:
        import uvloop
    except ImportError:
        if choice == "uvloop":
            raise ValueError("--event-loop uvloop: uvloop is not installed") from None
        return None
    return uvloop.new_event_loop


def _verbose_line(p: Prediction) -> str:
    """A CallLearningEngine's answer as --verbose logs it, as NeuroStudio's verbose log did."""
    said = [f"{p.agent} step {p.step}:"]
    if p.action is not None:
        values = p.q_values or p.probabilities  # a PPO brain's: its policy's
        said.append(f"predict {p.action} ({'q' if p.q_values else 'p'} max {max(values):.4f})")
    if p.continuous_action is not None:
        said.append("continuous [" + ", ".join(f"{v:.4g}" for v in p.continuous_action) + "]")
    return " ".join(said) + f" (model v{p.model_version})"
