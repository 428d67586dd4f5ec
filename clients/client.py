"""The Python client of the learning engine: what a Python game or simulation imports.

    async with EngineClient("http://127.0.0.1:3000") as engine:
        prediction = await engine.call_learning_engine(
            agent="NPC", last_action=0, action_selected=3, reward=0.0,
            observations="1011", previous_observations="1011", max_actions=8,
        )
        print(prediction.action)

Every answer comes back typed with the ``protocol`` models; an engine refusal raises
``EngineError`` carrying the ``ReceiveError`` payload. Reconnection is on by default, as in
the Unreal SocketIO Client plugin: brains live in the engine, not in the connection.
"""

import asyncio
import contextlib
import copy
import threading
from collections.abc import Callable, Coroutine, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pydantic
import socketio

from clients.demonstrations import DemonstrationWriter, read_demonstrations
from protocol import events
from protocol.hyperparameters import HYPERPARAMETER_KEYS, Hyperparameters
from protocol.inbound import ANSWERS_KEY, DEFAULT_AGENT, Answers
from protocol.keys import key_index, normalise_key
from protocol.outbound import EngineInfo, ErrorReply, Log, Loss, Prediction, Status

T = TypeVar("T")
DEFAULT_URL = "http://127.0.0.1:3000"
_HYPERPARAMETER_INDEX = key_index(HYPERPARAMETER_KEYS)


def from_engine(model: type[T], data: Any) -> T:
    """``data`` from the engine as ``model``, leaving out keys this library does not know: a
    newer engine adds keys (a hyperparameter in EngineInfo's Defaults, a field of an answer),
    and an older client must keep working with it. Anything else wrong still raises."""
    try:
        return model.model_validate(data)
    except pydantic.ValidationError as error:
        extra = [e["loc"] for e in error.errors() if e["type"] == "extra_forbidden"]
        if not extra or len(extra) != error.error_count():
            raise
    known = copy.deepcopy(data)
    for *parents, key in extra:
        holder = known
        for step in parents:
            holder = holder[step]
        del holder[key]
    return model.model_validate(known)


Observation = str | list[float] | np.ndarray  # digits, numbers, or a uint8 image


def image_payload(image: np.ndarray, obs_format: str = "raw") -> tuple[bytes, list[int]]:
    """A uint8 image ((H, W) or (H, W, C)) as Observations bytes and its ObsShape: ``raw``
    (its bytes in C order) or ``png`` (1, 3 or 4 channels)."""
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"an image is uint8 (H, W) or (H, W, C), not {image.dtype} {image.shape}")
    if obs_format == "raw":
        return np.ascontiguousarray(image).tobytes(), list(image.shape)
    if obs_format == "png":
        import io

        from PIL import Image

        pixels = image[:, :, 0] if image.ndim == 3 and image.shape[2] == 1 else image
        encoded = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(pixels)).save(encoded, "PNG", compress_level=1)
        return encoded.getvalue(), list(image.shape)
    raise ValueError(f"obs_format must be 'raw' or 'png' for an array, not {obs_format!r}")


def observation_keys(
    observations: Observation,
    previous: Observation | None = None,
    vector: list[float] | None = None,
    obs_format: str | None = None,
) -> dict[str, Any]:
    """The payload keys of an observation (and the one before): digits and numbers as they
    are, a NumPy uint8 array as an image sent as binary (protocol 1.1), another array as its
    numbers. ``obs_format`` ``png`` sends arrays as PNG instead of raw bytes."""
    keys: dict[str, Any] = {}
    if isinstance(observations, np.ndarray) and observations.dtype == np.uint8:
        obs_format = obs_format or "raw"
        keys["Observations"], keys["ObsShape"] = image_payload(observations, obs_format)
        keys["ObsFormat"] = obs_format
        if previous is not None:
            keys["PreviousObservations"], _ = image_payload(np.asarray(previous), obs_format)
        if vector is not None:
            keys["VectorObservations"] = [float(x) for x in vector]
        return keys
    keys["Observations"] = _numbers(observations)
    if previous is not None:
        keys["PreviousObservations"] = _numbers(previous)
    return keys


def _numbers(observation: Observation) -> str | list[float]:
    if isinstance(observation, np.ndarray):
        return observation.astype(np.float64).reshape(-1).tolist()
    return observation


class EngineError(Exception):
    """The engine refused a request; ``reply`` names each bad field."""

    def __init__(self, reply: ErrorReply):
        problems = "; ".join(f"{p.field}: {p.problem}" for p in reply.errors)
        super().__init__(f"{reply.event} refused: {problems or reply.message}")
        self.reply = reply


def hyperparameter_payload(
    hyperparameters: Hyperparameters | dict[str, Any] | None = None, **more: Any
) -> dict[str, Any]:
    """PascalCase hyperparameter keys from a model, a dict, or keyword arguments in any case."""
    given = hyperparameters.to_message() if isinstance(hyperparameters, Hyperparameters) else {}
    if isinstance(hyperparameters, dict):
        given = dict(hyperparameters)
    given.update(more)
    payload = {}
    for key, value in given.items():
        canonical = _HYPERPARAMETER_INDEX.get(normalise_key(key))
        if canonical is None:
            raise TypeError(f"{key!r} is not a hyperparameter (known: {HYPERPARAMETER_KEYS})")
        payload[canonical] = value.value if hasattr(value, "value") else value
    return payload


class EngineClient:
    """Async client for the whole protocol. Use ``async with`` or connect()/disconnect()."""

    def __init__(
        self,
        url: str = DEFAULT_URL,
        *,
        token: str | None = None,
        reconnection: bool = True,
        transports: list[str] | None = None,
        timeout: float = 30.0,
        serializer: str = "json",
        record: str | Path | None = None,
    ):
        """``serializer``: ``json``, or ``msgpack`` for an engine started with
        ``--serializer msgpack`` (both sides must choose the same). ``record``: a
        demonstration file (``clients/demonstrations.py``) that every CallLearningEngine of
        this client goes into, each sent as a demonstration, until it disconnects."""
        if serializer not in ("json", "msgpack"):
            raise ValueError(f"serializer must be 'json' or 'msgpack', not {serializer!r}")
        self.url = url
        self.token = token
        self.transports = transports
        self.timeout = timeout
        self.engine_info: EngineInfo | None = None
        self._sio = socketio.AsyncClient(
            reconnection=reconnection,
            serializer="default" if serializer == "json" else "msgpack",
        )
        self._info_received = asyncio.Event()
        self._versions: dict[str, int] = {}  # newest ModelVersion seen per agent
        self._trained = asyncio.Condition()
        self._warned: set[str] = set()  # agents with a ReceiveLog warning since the last look
        self._loss_handlers: list[Callable[[Loss], Any]] = []
        self._log_handlers: list[Callable[[Log], Any]] = []
        self._error_handlers: list[Callable[[ErrorReply], Any]] = []
        self._record_to = record
        self.recorder: DemonstrationWriter | None = None  # while recording
        self._sio.on(events.RECEIVE_ENGINE_INFO, self._on_engine_info)
        self._sio.on(events.RECEIVE_LOSS, self._on_loss)
        self._sio.on(events.RECEIVE_LOG, self._on_log)
        # Its answers come as acks alone (the connect option Answers "ack"): the engine sends
        # no ReceivePrediction or ReceiveError events, so _call tells the error handlers.

    # -- connection -----------------------------------------------------------------------

    async def connect(self) -> "EngineClient":
        auth = {ANSWERS_KEY: Answers.ACK.value}
        if self.token:
            auth["Token"] = self.token
        await self._sio.connect(
            self.url, auth=auth, transports=self.transports, wait_timeout=self.timeout
        )
        await asyncio.wait_for(self._info_received.wait(), self.timeout)
        if self._record_to is not None and self.recorder is None:
            self.recorder = DemonstrationWriter(self._record_to)
        return self

    async def disconnect(self) -> None:
        await self._sio.disconnect()
        if self._record_to is not None and self.recorder is not None:
            self.recorder.close()
            self.recorder = None

    @contextlib.contextmanager
    def recording(self, path: str | Path, agent: str = "") -> Iterator[DemonstrationWriter]:
        """``with engine.recording("guard.jsonl"):`` every CallLearningEngine inside goes to
        the engine as a demonstration (a person or a script plays) and into that file (added
        to, if it is one already), for ``send_demonstrations`` to teach a brain later."""
        if self.recorder is not None:
            raise RuntimeError(f"already recording into {self.recorder.path}")
        self.recorder = DemonstrationWriter(path, agent)
        try:
            yield self.recorder
        finally:
            self.recorder.close()
            self.recorder = None

    async def send_demonstrations(
        self,
        path: str | Path,
        *,
        agent: str = DEFAULT_AGENT,
        hyperparameters: Hyperparameters | dict[str, Any] | None = None,
        **more_hyperparameters: Any,
    ) -> int:
        """Teach brain ``agent`` a demonstration file: each transition, checked first (the
        whole file: DemonstrationFileError names a bad line, and nothing is sent), goes as a
        CallLearningEngine with Demonstration true and these hyperparameters. Returns how many
        were sent; EngineError if the engine refuses one (those before it are stored)."""
        keys = hyperparameter_payload(hyperparameters, **more_hyperparameters)
        payloads = read_demonstrations(path)
        for payload in payloads:
            message = {**payload, "Agent": agent, "Demonstration": True, **keys}
            self._seen(await self._call(events.CALL_LEARNING_ENGINE, message, Prediction))
        return len(payloads)

    async def __aenter__(self) -> "EngineClient":
        return await self.connect()

    async def __aexit__(self, *exc: object) -> None:
        await self.disconnect()

    @property
    def connected(self) -> bool:
        return self._sio.connected

    # -- handlers -------------------------------------------------------------------------

    def on_loss(self, handler: Callable[[Loss], Any]) -> None:
        """Call ``handler(Loss)`` after each training round of an agent this client drives."""
        self._loss_handlers.append(handler)

    def on_log(self, handler: Callable[[Log], Any]) -> None:
        self._log_handlers.append(handler)

    def on_error(self, handler: Callable[[ErrorReply], Any]) -> None:
        self._error_handlers.append(handler)

    # -- requests -------------------------------------------------------------------------

    async def call_learning_engine(
        self,
        *,
        action_selected: int | None = None,
        reward: float,
        observations: Observation,
        continuous_action_selected: list[float] | np.ndarray | None = None,
        agent: str = DEFAULT_AGENT,
        instance: str | None = None,
        last_action: int = 0,
        previous_observations: Observation | None = None,
        done: bool = False,
        truncated: bool = False,
        vector_observations: list[float] | None = None,
        obs_format: str | None = None,
        demonstration: bool = False,
        hyperparameters: Hyperparameters | dict[str, Any] | None = None,
        **more_hyperparameters: Any,
    ) -> Prediction:
        """Send one transition (and any hyperparameters); returns the next action's prediction.
        A uint8 array is an image frame (``observation_keys``): send one per call, and
        ``previous_observations`` only on an episode's first call. ``instance``: which NPC of
        the brain this is (protocol 1.2), so several share it; None: this connection's own.
        A brain with ContinuousActions takes the values played in
        ``continuous_action_selected`` (and no ``action_selected`` if MaxActions is 0).
        ``demonstration``: a person or a script chose the action (protocol 1.2); so is every
        call while ``recording``, which also writes it down."""
        payload = {
            "Agent": agent,
            **({"Instance": instance} if instance is not None else {}),
            "LastAction": last_action,
            **({"ActionSelected": action_selected} if action_selected is not None else {}),
            **(
                {"ContinuousActionSelected": [float(v) for v in continuous_action_selected]}
                if continuous_action_selected is not None
                else {}
            ),
            "Reward": reward,
            "Done": done,
            "Truncated": truncated,
            **observation_keys(
                observations, previous_observations, vector_observations, obs_format
            ),
        }
        if demonstration or self.recorder is not None:
            payload["Demonstration"] = True
        keys = hyperparameter_payload(hyperparameters, **more_hyperparameters)
        answer = self._seen(
            await self._call(events.CALL_LEARNING_ENGINE, {**payload, **keys}, Prediction)
        )
        if self.recorder is not None:  # what the engine took: a refused call is not kept
            self.recorder.write(payload)
        return answer

    async def predict(
        self,
        observations: Observation,
        *,
        agent: str = DEFAULT_AGENT,
        instance: str | None = None,
        last_action: int = 0,
        vector_observations: list[float] | None = None,
        obs_format: str | None = None,
    ) -> Prediction:
        """The greedy answer, without learning. For an image brain each ``instance`` (None:
        this connection) keeps a frame stack of its own, started afresh by ``last_action`` 0."""
        payload = {
            "Agent": agent,
            **({"Instance": instance} if instance is not None else {}),
            "LastAction": last_action,
            **observation_keys(observations, None, vector_observations, obs_format),
        }
        return self._seen(await self._call(events.PREDICT, payload, Prediction))

    async def status(self, agent: str | None = None) -> Status:
        return await self._call(events.GET_STATUS, {"Agent": agent} if agent else {}, Status)

    async def reset(self, agent: str = DEFAULT_AGENT) -> Log:
        return await self._call(events.RESET_BRAIN, {"Agent": agent}, Log)

    async def save(self, agent: str = DEFAULT_AGENT) -> Log:
        """SaveBrain: answered once the checkpoint is written."""
        return await self._call(events.SAVE_BRAIN, {"Agent": agent}, Log)

    async def load(self, agent: str = DEFAULT_AGENT) -> Log:
        return await self._call(events.LOAD_BRAIN, {"Agent": agent}, Log)

    async def delete(self, agent: str = DEFAULT_AGENT) -> Log:
        return await self._call(events.DELETE_BRAIN, {"Agent": agent}, Log)

    async def wait_for_training(
        self, prediction: Prediction, timeout: float | None = None, lag: int = 0
    ) -> None:
        """Wait until at most ``lag`` of the rounds pending at ``prediction`` are unfinished.

        For simulations that run faster than real time and want each step to see the
        training a slower game would have given it ("lockstep"). The engine's answers do not
        wait for training unless the brain sends ``Lockstep`` (the engine's own lockstep, for
        clients that cannot wait like this); this waits on the client's side, for
        ``ReceiveLoss`` events. With ``lag`` n the simulation may run up to n rounds ahead of
        training, so its steps and the rounds overlap; keep n below the engine's
        --max-pending-rounds, past which rounds are folded into later ones.
        """
        target = prediction.model_version + prediction.pending_rounds - lag
        deadline = asyncio.get_running_loop().time() + (timeout or self.timeout)
        agent = prediction.agent
        async with self._trained:
            while self._versions.get(agent, 0) < target:
                left = deadline - asyncio.get_running_loop().time()
                if left <= 0:
                    raise TimeoutError(f"training of '{agent}' did not catch up")
                try:
                    await asyncio.wait_for(self._trained.wait(), min(left, 0.5))
                    if agent not in self._warned:
                        continue
                except TimeoutError:
                    pass
                # Silence, or a warning: a round that failed (ReceiveLog) or was dropped by a
                # reset or a rebuild never sends ReceiveLoss. Ask the engine directly.
                self._warned.discard(agent)
                brains = (await self.status(agent)).brains
                if brains and brains[0].pending_rounds <= lag:
                    return

    # -- internals ------------------------------------------------------------------------

    async def _call(self, event: str, payload: dict, model: type[T]) -> T:
        reply = await self._sio.call(event, payload, timeout=self.timeout)
        if isinstance(reply, dict) and "Errors" in reply and "Event" in reply:
            error = from_engine(ErrorReply, reply)
            for handler in self._error_handlers:
                await _maybe_await(handler(error))
            raise EngineError(error)
        return from_engine(model, reply)

    def _seen(self, prediction: Prediction) -> Prediction:
        agent = prediction.agent
        self._versions[agent] = max(self._versions.get(agent, 0), prediction.model_version)
        return prediction

    async def _on_engine_info(self, data: dict) -> None:
        self.engine_info = from_engine(EngineInfo, data)
        self._info_received.set()

    async def _on_loss(self, data: dict) -> None:
        loss = from_engine(Loss, data)
        async with self._trained:
            self._versions[loss.agent] = max(self._versions.get(loss.agent, 0), loss.model_version)
            self._trained.notify_all()
        for handler in self._loss_handlers:
            await _maybe_await(handler(loss))

    async def _on_log(self, data: dict) -> None:
        entry = from_engine(Log, data)
        if entry.level == "warning" and entry.agent:
            async with self._trained:
                self._warned.add(entry.agent)
                self._trained.notify_all()
        for handler in self._log_handlers:
            await _maybe_await(handler(entry))


async def _maybe_await(value: Any) -> None:
    if asyncio.iscoroutine(value):
        await value


class SyncEngineClient:
    """Blocking wrapper for scripts: the async client on an event loop in a thread of its own.

    ``SyncEngineClient(url).call_learning_engine(...)`` takes the same arguments as the async
    method and returns its result; handlers run on the client's thread.
    """

    def __init__(self, url: str = DEFAULT_URL, **options: Any):
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._thread.start()
        self._client: EngineClient = self._run(self._make(url, options))
        self._run(self._client.connect())

    async def _make(self, url: str, options: dict) -> EngineClient:
        return EngineClient(url, **options)

    def _run(self, coroutine: Coroutine[Any, Any, T]) -> T:
        return asyncio.run_coroutine_threadsafe(coroutine, self._loop).result()

    def __getattr__(self, name: str) -> Any:
        attribute = getattr(self._client, name)
        if not asyncio.iscoroutinefunction(attribute):
            return attribute
        return lambda *args, **kwargs: self._run(attribute(*args, **kwargs))

    def close(self) -> None:
        self._run(self._client.disconnect())
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5)
        self._loop.close()

    def __enter__(self) -> "SyncEngineClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
