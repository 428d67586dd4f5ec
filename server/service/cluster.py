"""The learner service on a Ray cluster (``--ray``): learner actors, each hosting many brains
placed by name, instead of this machine's training processes (``server/service/supervisor.py``).

The engine stays what answers: its brains answer from the weights snapshots they hold, as with
local training processes, and Ray is never on the path of an answer (an awaited actor call
costs milliseconds). To a learner go the same typed messages (``server/common/messages.py``), framed
as on the local pipes (``server/channel.encode``) and batched: one actor call carries what was
sent for that actor within FLUSH_S. Back come the answers, long-polled: each actor's
``collect`` returns this engine's answers as soon as there are some, or after POLL_S.

An actor is named (``learner-<i>``) in the Ray namespace ``--cluster-name``, and is the
cluster's, not an engine's (detached): every engine (gateway) started with that cluster name
finds the same actors, places each brain on the same one by name, and so shares its learner
with the others (``server/service/sharing.py``): the brain trains on every gateway's transitions,
and each gateway answers from the weights its rounds bring. The actors outlive the engines; a
brain no engine holds is dropped from its actor after ``sharing.ORPHAN_S``.

Ray restarts an actor whose process dies; it comes back empty, with a new incarnation, which
this side sees in its next answer and treats as the local supervisor treats a lost training
process: the brains placed on it ask for their learners again (from their checkpoint, or from
the weights they answer from), and their clients are told. Meanwhile they go on answering.
Checkpoints are written by the actors into the engines' ``--state-dir``, which must be one
folder that every node of the cluster and every gateway reach at the same path.

Ray is optional (``pip install ".[ray]"``): nothing imports it until an engine starts with
``--ray``.
"""

import asyncio
import collections
import contextlib
import logging
import os
import signal
import socket
import threading
import time
import uuid
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from protocol.outbound import TrainerStatus
from server.common.channel import FrameDecoder, encode
from server.common.messages import Stop, ToEngine, ToLearner
from server.service.sharing import ENGINE_SILENT_S, SharedBrains
from server.service.supervisor import stop_deadline

log = logging.getLogger("neurostudio.cluster")

FLUSH_S = 0.005  # how long a message may wait for the others of its actor call
POLL_S = 1.0  # how long an actor holds a collect that has nothing to return yet
RETRY_S = 1.0  # between calls to an actor that cannot be reached
CONNECT_S = 5.0  # for the cluster's head to take a connection at start
START_WARNING_S = 60.0  # a learner actor imports torch first: seconds, more on a busy node
WATCH_S = 2.0  # how often the head is looked at while a learner cannot be reached
HEAD_PATIENCE_S = 7 * 24 * 3600  # how long Ray's driver waits for a lost head (default 60 s)
RETIRE_S = 5.0  # for the learners' answer to a stopping engine's retire
TOTALS_S = 0.25  # how often a learner tells engines the counters of the brains they share
# For an actor's answer, past the wait it was asked for: a stopped actor (SIGSTOP, a node that
# hangs) must not hold a delivery, and every message queued behind it, for ever. A delivery
# or collect not answered in time is taken as lost, as when the actor dies: the brains ask
# for their learners again once it answers.
ANSWER_S = 30.0
ACTOR_NAME = "learner-{index}"
LAYOUT_NAME = "layout"


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ValueError(
            '--ray needs Ray, an optional part of the engine: pip install ".[ray]" (or ray>=2.40)'
        ) from None
    return ray


class LearnerHost:
    """A learner actor's body: a Trainer (``server/learning/trainer.py``) for many brains, shared by
    the engines of its cluster name (``server/service/sharing.py``), worked in a thread of its own
    so that the actor's event loop stays free to take deliveries and hold collects."""

    def __init__(self, device: str, threads: int):
        from protocol.hyperparameters import Hyperparameters
        from server.learning.trainer import new_trainer, warmed_up

        self.incarnation = uuid.uuid4().hex
        self._trainer = new_trainer(warmed_up(device, threads))
        self._brains = SharedBrains(self._trainer, Hyperparameters.model_validate)
        self._lock = threading.Condition()
        self._inbox: list[tuple[str, bytes]] = []
        self._inbox_bytes = 0
        self._collected: dict[str, float] = {}  # engine -> when it last collected
        self._let_go: set[str] = set()  # engines let go of for their silence, to be told
        self._answers: collections.defaultdict[str, list] = collections.defaultdict(list)
        self._events: dict[str, asyncio.Event] = {}  # an engine's collect waits on its event
        self._loop: asyncio.AbstractEventLoop | None = None
        threading.Thread(target=self._work, name="learner", daemon=True).start()

    def deliver(self, engine: str, frame: bytes) -> int:
        """Messages from ``engine``; the bytes of messages not yet taken by its trainer."""
        with self._lock:
            self._inbox.append((engine, frame))
            self._inbox_bytes += len(frame)
            self._lock.notify()
            return self._inbox_bytes

    async def collect(self, engine: str, wait_s: float) -> tuple:
        """``engine``'s answers (one frame; None if none came within ``wait_s``), with the
        actor's incarnation and process id, the bytes still waiting for its trainer, and
        whether the actor had let go of the engine's brains (it was silent too long)."""
        self._loop = asyncio.get_running_loop()
        event = self._events.setdefault(engine, asyncio.Event())
        event.clear()
        with self._lock:
            self._collected[engine] = time.monotonic()
            let_go = engine in self._let_go
            self._let_go.discard(engine)
        if not self._answers.get(engine) and not let_go:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(event.wait(), wait_s)
        with self._lock:
            answers = self._answers.pop(engine, None)
            backlog = self._inbox_bytes
        frame = encode(answers) if answers else None
        return self.incarnation, os.getpid(), frame, backlog, let_go

    async def retire(self, engine: str) -> bool:
        """Asked by an engine at the end of its stop: once what it sent is worked (its stop's
        checkpoints among it), end this actor for good (Ray does not restart it) if no other
        engine holds a brain here or was heard from within ENGINE_SILENT_S. False if it
        goes on."""
        until = time.monotonic() + RETIRE_S / 2
        while (self._inbox or self._trainer.has_work) and time.monotonic() < until:
            await asyncio.sleep(0.05)
        now = time.monotonic()
        with self._lock:
            heard = [e for e, at in self._collected.items() if now - at < ENGINE_SILENT_S]
        try:
            held = [e for b in list(self._brains.brains.values()) for e in list(b.engines)]
        except RuntimeError:  # changed meanwhile by the trainer's thread: someone uses it
            return False
        if set(heard + held) - {engine}:
            return False
        import ray

        ray.actor.exit_actor()
        return True

    def _work(self) -> None:
        trainer, brains = self._trainer, self._brains
        totals_at = 0.0
        while True:
            with self._lock:
                if not self._inbox and not trainer.has_work:
                    self._lock.wait(TOTALS_S)
                taken, self._inbox, self._inbox_bytes = self._inbox, [], 0
                collected = list(self._collected.items())
            routed: list = []  # (to which engine, what)
            try:
                for engine, at in collected:
                    brains.hear(engine, at)
                for engine, frame in taken:
                    for message in FrameDecoder().feed(frame):
                        routed += brains.accept(engine, message)
                if trainer.has_work:
                    routed += brains.answered(trainer.work())
                if time.monotonic() >= totals_at:
                    totals_at = time.monotonic() + TOTALS_S
                    routed += brains.totals()
                    let_go = brains.sweep()
                    gone = [e for e, at in collected if totals_at - at > ENGINE_SILENT_S]
                    with self._lock:
                        self._let_go |= let_go
                        for engine in gone:  # its answers will not be collected
                            self._collected.pop(engine, None)
                            self._answers.pop(engine, None)
                            self._events.pop(engine, None)
            except Exception:  # the trainer answers a brain's failure itself: this is a bug
                log.exception("the learner actor's trainer failed; it goes on")
            if routed:
                self._route(routed)

    def _route(self, routed: list) -> None:
        with self._lock:
            for engine, answer in routed:
                self._answers[engine].append(answer)
        loop = self._loop
        for engine in {engine for engine, _ in routed}:
            event = self._events.get(engine)
            if loop is not None and event is not None:
                loop.call_soon_threadsafe(event.set)


class _Layout:
    """How many learner actors a cluster name has, as its first engine made them: every
    engine of the name must place brains on the same count, or they would not share them."""

    def __init__(self, count: int):
        self._count = count

    def count(self) -> int:
        return self._count


TOKEN_HINT = (
    ". The cluster asks for its auth token: give the engine --ray-token-file FILE, a file "
    "holding what ray get-auth-token prints on the head (docs/CLUSTER.md)"
)


class RayLearners:
    """What the registry and the engine need of a learner service (as ``Trainers``), on Ray.

    ``on_answer(messages)`` gets what the learners say about this engine's brains;
    ``on_lost(index, reason)`` is called when learner ``index`` came back empty after a
    restart; ``saves_pending()`` says whether checkpoints asked for are still unanswered,
    which a stop waits for.
    """

    def __init__(
        self,
        address: str,
        namespace: str,
        count: int,
        cpus: float,
        gpus: float,
        threads: int,
        on_answer: Callable[[list[ToEngine]], None],
        on_lost: Callable[[int, str], None],
        saves_pending: Callable[[], bool],
        token_file: Path | None = None,
    ):
        self.address, self.namespace = address, namespace
        self._token_file = token_file
        self._count, self._cpus, self._gpus, self._threads = count, cpus, gpus, threads
        self._on_answer, self._on_lost, self._saves_pending = on_answer, on_lost, saves_pending
        # Unique per engine process: the learners route each brain's answers by it.
        self.engine_id = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self._actors: list[Any] = []
        self._outbox: list[list[ToLearner]] = [[] for _ in range(count)]
        # Frames made of the outbox while a delivery is under way, and their bytes: counted
        # by queued_bytes, so that back-pressure sees what waits here as well as in the actor.
        self._waiting: list[list[bytes]] = [[] for _ in range(count)]
        self._waiting_bytes = [0] * count
        self._flushing: asyncio.TimerHandle | None = None
        self._in_flight = [0] * count  # bytes of the delivery under way (one at a time)
        self._lost_deliveries = [False] * count  # since the actor last answered
        self._warned = [False] * count  # that it cannot be reached, before its first answer
        self._backlog = [0] * count  # bytes waiting in the actor, as it last said
        self._incarnations: list[str | None] = [None] * count
        self._running = [False] * count
        self._pids: list[int | None] = [None] * count
        self.restarts = [0] * count
        self._tasks: set[asyncio.Task] = set()
        self._polls: list[asyncio.Task] = []
        # Not joined to the cluster: its head was lost (_leave), or is joined again. No actor
        # call meanwhile: one would start a Ray of its own.
        self._away = False
        self._head = address  # the head's GCS address (HOST:PORT), once joined
        self._delivery_warned = [False] * count  # that deliveries are lost, since it answered
        self._heard_at: float | None = None
        self._closed = False

    # -- the Learners protocol (server/brains/lifecycle.py) ---------------------------------------

    def place(self, agent: str) -> int:
        """Which actor holds ``agent``'s learner: by name, the same for every engine."""
        return zlib.crc32(agent.encode()) % self._count

    def send(self, agent: str, messages: list[ToLearner]) -> None:
        self._outbox[self.place(agent)].extend(messages)
        if self._flushing is None and self._actors:
            self._flushing = asyncio.get_running_loop().call_later(FLUSH_S, self._flush)

    def queued_bytes(self, agent: str) -> int:
        index = self.place(agent)
        return self._in_flight[index] + self._waiting_bytes[index] + self._backlog[index]

    def running(self, index: int) -> bool:
        return self._running[index]

    # -- start, status, stop ----------------------------------------------------------------

    async def start(self) -> None:
        """Join the cluster and find (or make) the learner actors. ValueError, naming the
        address, if the cluster cannot be reached."""
        ray = _ray()
        self._join(ray)  # in the main thread, as Ray wants; before the engine listens
        await self._find_actors(ray)
        log.info(
            "learners: %d Ray actor(s) in namespace '%s' of the cluster at %s (%g CPU, %g GPU "
            "each)",
            self._count,
            self.namespace,
            self.address,
            self._cpus,
            self._gpus,
        )
        self._start_polls()
        self._spawn(self._watch_head(), "watch-ray-head")
        if any(self._outbox):
            self._flush()

    async def _find_actors(self, ray: Any) -> None:
        # Every engine of the cluster name finds the same actors (or makes them, the first):
        # they are the cluster's, not an engine's, and outlive the engines (detached).
        layout = ray.remote(num_cpus=0)(_Layout).options(
            name=LAYOUT_NAME, lifetime="detached", get_if_exists=True
        )
        try:
            count = await asyncio.wait_for(
                layout.remote(self._count).count.remote(), START_WARNING_S
            )
        except TimeoutError:
            raise ValueError(
                f"--ray {self.address}: the cluster did not make or find its layout actor in "
                f"{START_WARNING_S:.0f} s (is every node up, and reachable?)"
            ) from None
        if count != self._count:
            raise ValueError(
                f"--learners {self._count}: the cluster name '{self.namespace}' has {count} "
                f"learner actor(s), as its first engine made them, and every engine of it must "
                f"place brains on as many (give --learners {count}, or another --cluster-name)"
            )
        self._actors = [self._actor(ray, index) for index in range(self._count)]

    def _actor(self, ray: Any, index: int) -> Any:
        """Learner ``index`` of the cluster name: found, or made (by the first engine, or
        again after it ended)."""
        options = ray.remote(LearnerHost).options(
            name=ACTOR_NAME.format(index=index),
            max_restarts=-1,
            max_task_retries=0,  # a delivery lost with an actor is not delivered twice
            num_cpus=self._cpus,
            num_gpus=self._gpus,
            lifetime="detached",  # the cluster's: it outlives the engine that made it
            get_if_exists=True,
        )
        return options.remote("cuda" if self._gpus > 0 else "cpu", self._threads)

    def _start_polls(self) -> None:
        self._polls = [
            self._spawn(self._poll(index), f"poll-learner-{index}") for index in range(self._count)
        ]

    async def _watch_head(self) -> None:
        """Ray's driver cannot go on with a cluster whose head was lost: when the head's port
        stops taking connections, say so, and leave the cluster once no learner answers; once
        the port takes connections again (the head restarted), join the cluster anew and find
        the learners again; their brains then ask for their learners, from their checkpoints,
        as after a restart. Answers go on meanwhile."""
        lost_at = None
        while not self._closed:
            await asyncio.sleep(WATCH_S)
            if all(self._running) and lost_at is None:
                continue  # the learners answer: the head is there
            up = await asyncio.to_thread(takes_connections, self._head)
            if not up and lost_at is None:
                lost_at = time.monotonic()
                log.warning(
                    "the Ray cluster's head at %s cannot be reached: brains answer from their "
                    "weights, and learn again once it is back",
                    self._head,
                )
            if not up and not self._away and not any(self._running):
                await self._leave()
            elif up and lost_at is not None and not self._closed:
                try:
                    await self._rejoin()
                except Exception as error:  # not ready yet: try again at the next look
                    log.warning("could not join the Ray cluster again yet: %s", _short(error))
                    continue
                lost_at = None

    async def _leave(self) -> None:
        """Leave a cluster whose head is lost. Joined to it, Ray's driver burns two cores for
        as long as the head is away: its threads that forward the workers' logs and errors
        (``ray_print_logs``, ``ray_listen_error_messages``) poll the head again at once when
        it cannot be reached, and it fails at once (measured with Ray 2.61: 85% of a core on
        two threads for a gateway with no client, no Ray setting paces them). What is sent
        meanwhile is lost, as deliveries to the lost learners would be; their brains ask for
        learners again when the engine joins the cluster anew (_rejoin)."""
        ray = _ray()
        self._away = True
        for poll in self._polls:
            poll.cancel()
        deliveries = [t for t in self._tasks if t.get_name().startswith("deliver-")]
        for task in deliveries:
            task.cancel()
        await asyncio.gather(*self._polls, *deliveries, return_exceptions=True)
        self._running = [False] * self._count
        handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            await asyncio.to_thread(ray.shutdown)  # seconds without a head: off the loop
        finally:
            for sig, handler in handlers.items():  # Ray's, set in that thread, would end us
                signal.signal(sig, handler)
        log.info("left the Ray cluster at %s until its head is back", self._head)
        for index in range(self._count):  # what they were asked is answered: lost
            self._on_lost(index, "the Ray cluster's head was lost")

    async def _rejoin(self) -> None:
        ray = _ray()
        for poll in self._polls:
            poll.cancel()
        await asyncio.gather(*self._polls, return_exceptions=True)
        self._away = True
        handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            await asyncio.to_thread(ray.shutdown)  # at once where _leave left it already
            await asyncio.to_thread(self._join, ray)  # seconds: off the loop, which answers
            await self._find_actors(ray)
        finally:
            for sig, handler in handlers.items():  # Ray's, set in that thread, would end us
                signal.signal(sig, handler)
        log.warning("joined the Ray cluster at %s again: its learners start anew", self._head)
        self._away = False
        self._incarnations = [None] * self._count
        self._lost_deliveries = [False] * self._count
        self._in_flight = [0] * self._count  # to the old actors: never answered
        for index in range(self._count):
            # What waits was meant for the lost learners: their brains' restore supersedes it.
            self._outbox[index], self._waiting[index], self._waiting_bytes[index] = [], [], 0
            self.restarts[index] += 1
            self._on_lost(index, "the Ray cluster's head was lost, and is back")
        self._start_polls()
        self._flush()

    def _join(self, ray: Any) -> None:
        options = {
            "namespace": self.namespace,
            "include_dashboard": False,
            "log_to_driver": True,
            "configure_logging": False,
        }
        # Ray's driver ends its process a minute after it lost the cluster's head; the engine
        # goes on answering instead, and joins again when the head is back (_watch_head).
        os.environ.setdefault("RAY_gcs_rpc_server_reconnect_timeout_s", str(HEAD_PATIENCE_S))
        if self._token_file is not None:
            # Ray's token authentication (on by default from 2.61) reads RAY_AUTH_TOKEN, then
            # the file RAY_AUTH_TOKEN_PATH names, then ~/.ray/auth_token: the flag's file
            # wins. With --ray local, the cluster the engine starts takes this token too.
            os.environ["RAY_AUTH_TOKEN_PATH"] = str(self._token_file)
            os.environ.pop("RAY_AUTH_TOKEN", None)
        # Ray sets handlers of its own, which would end the engine at once; the engine's stop
        # saves its brains first.
        main = threading.current_thread() is threading.main_thread()
        signals = (signal.SIGINT, signal.SIGTERM) if main else ()
        handlers = {sig: signal.getsignal(sig) for sig in signals}
        try:
            if self.address not in ("local", "auto"):
                _reachable(self.address)  # ray.init waits minutes for an address that is not
            # "local" starts a cluster of this machine for as long as the engine, even where
            # another one runs here (Ray's default would join that one).
            ray.init(address=self.address, **options)
            self._head = ray.get_runtime_context().gcs_address
        except Exception as error:  # ConnectionError, or Ray's own, depending on the version
            raise ValueError(
                f"--ray {self.address}: cannot join the Ray cluster there ({error}). Start one "
                "(ray start --head), give its address (host:6379), or use --ray local"
                + (TOKEN_HINT if "token" in str(error).lower() else "")
            ) from None
        finally:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)

    def status(self, brains_on: Callable[[int], int]) -> list[TrainerStatus]:
        return [
            TrainerStatus(
                index=index,
                pid=self._pids[index],
                running=self._running[index],
                restarts=self.restarts[index],
                brains=brains_on(index),
            )
            for index in range(self._count)
        ]

    def ask_to_stop(self) -> None:
        """What waits goes now, the checkpoints asked for at the stop among it, and then Stop:
        each actor gives up its rounds and writes those checkpoints, as a local process."""
        if self._flushing is not None:
            self._flushing.cancel()
        for index in range(self._count):
            self._outbox[index].append(Stop())
        self._flush()

    async def wait_stopped(self, deadline: float, patience: float, limit: float) -> bool:
        """Wait for the checkpoints asked for to be answered: until ``deadline``, which each
        answer moves to ``patience`` s after it, up to ``limit`` (as ``TrainerProcess``).
        Then end the learners no other engine uses, and leave the cluster. True if every
        checkpoint asked for was answered: not while the cluster's head is lost (_leave),
        when no learner is there to write them."""
        while self._saves_pending() and not self._away:
            if time.monotonic() >= stop_deadline(deadline, self._heard_at, patience, limit):
                break
            await asyncio.sleep(0.02)
        answered = not self._saves_pending()
        self._closed = True
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        # A cluster of its own ends with it anyway; one it left has no learners to retire.
        if self.address != "local" and not self._away:
            await self._retire()
        _ray().shutdown()
        return answered

    async def _retire(self) -> None:
        """Ask each learner to end if no other engine uses it: an idle actor would keep the
        CPUs and GPUs it reserved. One that another engine still uses goes on."""
        calls = [asyncio.ensure_future(a.retire.remote(self.engine_id)) for a in self._actors]
        done = await asyncio.gather(
            *(asyncio.wait_for(call, RETIRE_S) for call in calls), return_exceptions=True
        )
        ended = sum(1 for d in done if d is not False)  # True, or the error of its exit
        if ended:
            log.info("%d learner actor(s) no other engine uses were ended", ended)

    # -- deliveries and answers -----------------------------------------------------------

    def _spawn(self, job, name: str) -> asyncio.Task:
        task = asyncio.get_running_loop().create_task(job, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    def _flush(self) -> None:
        self._flushing = None
        for index in range(self._count):
            if self._outbox[index]:
                frame = encode(self._outbox[index])
                self._outbox[index] = []
                self._waiting[index].append(frame)
                self._waiting_bytes[index] += len(frame)
            self._deliver(index)

    def _deliver(self, index: int) -> None:
        """What waits for actor ``index``, in one call; one call at a time, since Ray may
        run an async actor's calls out of order, and a brain's messages must keep theirs.
        What is sent meanwhile goes in the next call, when this one is done."""
        frames = self._waiting[index]
        if self._away:  # for the lost cluster's learners: lost, as a delivery to them
            self._waiting[index], self._waiting_bytes[index] = [], 0
            return
        if not frames or self._in_flight[index] or self._closed:
            return
        self._waiting[index], self._waiting_bytes[index] = [], 0
        frame = b"".join(frames)  # frames follow each other as on a pipe (FrameDecoder)
        self._in_flight[index] = len(frame)
        reference = self._actors[index].deliver.remote(self.engine_id, frame)
        self._spawn(self._delivered(index, reference), f"deliver-{index}")

    async def _delivered(self, index: int, reference: Any) -> None:
        ray = _ray()
        try:
            self._backlog[index] = await asyncio.wait_for(reference, ANSWER_S)
        except (ray.exceptions.RayError, TimeoutError) as error:
            # The messages are gone (their actor died, or they never reached it): its brains
            # ask for their learners again once it answers (_arrived).
            if not self._delivery_warned[index]:  # once until it answers: calls go on
                self._delivery_warned[index] = True
                log.warning("deliveries to learner %d are lost: %s", index, _short(error))
            self._lost_deliveries[index] = True
        except Exception:
            log.exception("a delivery to learner %d failed", index)
            self._lost_deliveries[index] = True
        finally:
            self._in_flight[index] = 0
        self._deliver(index)

    async def _poll(self, index: int) -> None:
        ray = _ray()
        actor = self._actors[index]
        while not self._closed:
            wait_s = POLL_S if self._running[index] else 0.0  # the first answer: at once
            try:
                answer = await self._collect(index, actor, wait_s)
            except ray.exceptions.ActorDiedError:  # for good: it retired, or was ended
                actor = self._actors[index] = self._actor(ray, index)  # made anew
                await asyncio.sleep(RETRY_S)
                continue
            except (ray.exceptions.RayError, TimeoutError) as error:
                if isinstance(error, TimeoutError):  # what that collect took with it is lost
                    self._lost_deliveries[index] = True
                if self._running[index] or not self._warned[index]:
                    self._warned[index] = True
                    log.warning(
                        "learner %d cannot be reached (%s): its brains answer from their "
                        "weights meanwhile, and learn once it answers",
                        index,
                        _short(error),
                    )
                self._running[index] = False
                await asyncio.sleep(RETRY_S)
                continue
            try:
                incarnation, self._pids[index], frame, self._backlog[index], let_go = answer
                self._arrived(index, incarnation, let_go)
                if frame is not None:
                    self._heard_at = time.monotonic()
                    self._on_answer(FrameDecoder().feed(frame))
            except Exception:  # a bug here must not end the learner's answers for good
                log.exception("could not take what learner %d answered", index)

    async def _collect(self, index: int, actor: Any, wait_s: float) -> tuple:
        """One collect, given up (TimeoutError) ANSWER_S after the wait it asked for; before
        the actor's first answer, a warning if it is slow to come, and no limit: a learner
        may wait minutes for the cluster's resources, and only this one call waits for it."""
        pending = asyncio.ensure_future(actor.collect.remote(self.engine_id, wait_s))
        if self._incarnations[index] is not None:
            return await asyncio.wait_for(pending, wait_s + ANSWER_S)
        if self._incarnations[index] is None and not self._warned[index]:
            done, _ = await asyncio.wait({pending}, timeout=START_WARNING_S)
            if not done:
                self._warned[index] = True
                log.warning(
                    "learner %d has not started after %.0f s: the cluster may lack the "
                    "resources it asks for (--learner-cpus %g, --learner-gpus %g); its brains "
                    "answer meanwhile, and learn once it starts",
                    index,
                    START_WARNING_S,
                    self._cpus,
                    self._gpus,
                )
        return await pending

    def _arrived(self, index: int, incarnation: str, let_go: bool) -> None:
        """An answer of learner ``index``: a new incarnation (Ray restarted it), messages lost
        on the way, or its letting go of this engine's brains (``let_go``: it had not heard
        from the engine for long), and its brains ask for their learners again."""
        known, self._incarnations[index] = self._incarnations[index], incarnation
        lost, self._lost_deliveries[index] = self._lost_deliveries[index], False
        self._running[index] = True
        self._delivery_warned[index] = False
        if known is None:
            log.info("learner %d ready (pid %s)", index, self._pids[index])
        if known is not None and known != incarnation:
            self.restarts[index] += 1
            log.warning("learner %d was restarted by Ray (pid %s)", index, self._pids[index])
            self._on_lost(index, "its Ray actor was restarted")
        elif let_go:
            log.warning("learner %d had let go of this engine's brains", index)
            self._on_lost(
                index, f"its Ray actor had not heard from this gateway for {ENGINE_SILENT_S:.0f} s"
            )
        elif lost:
            self._on_lost(index, "messages to its Ray actor were lost")


def _short(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0] if text else ''}"


def takes_connections(address: str) -> bool:
    """Whether HOST:PORT takes a TCP connection now."""
    try:
        _reachable(address)
    except OSError:
        return False
    return True


def _reachable(address: str) -> None:
    """Whether the head's port (HOST:PORT) takes a TCP connection; OSError if not."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise OSError("give it as HOST:PORT, auto or local")
    with socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_S):
        pass
