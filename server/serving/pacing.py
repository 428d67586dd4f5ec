"""One connection's pace: events per second, what each event costs, events in flight, and what
waits to be sent.

A careless or hostile client must not take the engine from the others. Each connection gets
a token bucket of ``MaxEventsPerSecond`` (a burst of as many) and at most
``MaxCallsInFlight`` events handled at once. Events that cost far more than a transition have
a bucket of their own besides (``COSTLY``): a GetStatus costs one token per brain it lists
and per saved brain's name it lists (with 1024 brains, 20-30 ms of the event loop, about
5000 times a transition's cost; ``status_cost``), a SaveBrain, LoadBrain or DeleteBrain one
token of a small allowance (each is disk work). What is
over is refused with a ReceiveError naming the event and its pace (told at most once a second,
so a flood does not earn a flood of errors) and the connection stays usable. A client that
stops reading its socket is cut off once ``MaxQueuedBytes`` (or ``MaxQueuedPackets``) wait for
it (``server/serving/app.py``, ``EngineServer``).

Every pace is one connection's: a client with N connections has N of each allowance, and the
number of connections is not bounded here (docs/SECURITY.md says what bounds it). A brain
resumed from its checkpoint by the first CallLearningEngine, Predict or GetStatus that names it
reads the disk as a LoadBrain does, but takes no LoadBrain token: finding out would mean
decoding every transition before its pace is taken; MaxEventsPerSecond bounds those.
"""

import time
from collections.abc import Callable

from protocol import events
from protocol.inbound import _as_object
from protocol.keys import value_of
from protocol.limits import Limits
from protocol.wire import ProtocolError

TELL_EVERY_S = 1.0  # at most one ReceiveError a second for events refused for the pace

# Event -> (the Limits field of its own allowance per second, what one token of it is). An
# event not named here costs one token of MaxEventsPerSecond only.
COSTLY = {
    events.GET_STATUS: ("max_status_brains_per_second", "brains listed by GetStatus"),
    events.SAVE_BRAIN: ("max_saves_per_second", "SaveBrain events"),
    events.LOAD_BRAIN: ("max_loads_per_second", "LoadBrain events"),
    events.DELETE_BRAIN: ("max_deletes_per_second", "DeleteBrain events"),
}


class Bucket:
    """``per_second`` tokens a second, a burst of as many. A cost above the burst is taken
    as the whole burst, so that the costliest event can still be had once a full second."""

    def __init__(self, per_second: int, now: float):
        self.per_second = per_second
        self.tokens = float(per_second)
        self.refill_at = now

    def has(self, cost: float, now: float) -> bool:
        """Whether ``cost`` tokens are there now (they are not taken: ``take``)."""
        self.tokens = min(self.per_second, self.tokens + (now - self.refill_at) * self.per_second)
        self.refill_at = now
        return self.tokens >= min(cost, self.per_second)

    def take(self, cost: float) -> None:
        self.tokens -= min(cost, self.per_second)


class ConnectionPace:
    """The budget of one connection."""

    def __init__(
        self,
        per_second: int,
        in_flight: int,
        clock: Callable[[], float] = time.monotonic,
        limits: Limits | None = None,
    ):
        self.per_second = per_second
        self.most_in_flight = in_flight
        self.clock = clock
        self._events = Bucket(per_second, clock())
        self._costly = {
            event: (Bucket(getattr(limits, field), clock()), field, what)
            for event, (field, what) in COSTLY.items()
            if limits is not None
        }
        self.in_flight = 0
        self.refused = 0
        self._told_at = float("-inf")

    def admit(self, event: str = "", cost: int = 1) -> str | None:
        """Take one event in, or say why not (nothing is taken then). ``cost``: the tokens it
        takes of its own allowance, if ``COSTLY`` gives it one (a GetStatus: the brains it
        lists)."""
        now = self.clock()
        costly = self._costly.get(event)
        if self.in_flight >= self.most_in_flight:
            problem = (
                f"more than {self.most_in_flight} events of this connection are being "
                "handled at once (MaxCallsInFlight): wait for answers before sending more"
            )
        elif not self._events.has(1, now):
            problem = (
                f"more than {self.per_second} events a second from this connection "
                "(MaxEventsPerSecond): this one was not handled; send fewer"
            )
        elif costly is not None and not costly[0].has(cost, now):
            bucket, field, what = costly
            problem = (
                f"more than {bucket.per_second} {what} a second from this connection "
                f"({_wire_name(field)}; this one would take {min(cost, bucket.per_second)}): "
                f"this {event} was not handled; send fewer"
            )
        else:
            self._events.take(1)
            if costly is not None:
                costly[0].take(cost)
            self.in_flight += 1
            return None
        self.refused += 1
        return problem

    def done(self) -> None:
        self.in_flight -= 1

    def tell_now(self) -> bool:
        """Whether a refusal for the pace should be sent as a ReceiveError now."""
        now = self.clock()
        if now - self._told_at < TELL_EVERY_S:
            return False
        self._told_at = now
        return True


def status_cost(payload: object, in_memory: int, saved_only: int, limits: Limits) -> int:
    """What a GetStatus takes of MaxStatusBrainsPerSecond: a token per brain it lists (every
    brain ``in_memory``, or the one its Agent names) and one per name of a brain on disk only
    (``saved_only``: SavedBrains lists every one, whatever it asks, and they have no budget).

    The payload is read as ``decode`` reads it, a JSON string included (game engines send
    strings): a string naming one Agent costs as little as an object naming it. Only costly
    events come here, so a transition is never parsed twice. A payload that ``decode`` will
    refuse costs one token: it lists nothing."""
    try:
        request = _as_object(payload, limits)
    except ProtocolError:
        return 1
    listed = 1 if value_of(request, "Agent") is not None else in_memory
    return max(1, listed + saved_only)


def _wire_name(field: str) -> str:
    """A Limits field as the protocol spells it (ReceiveEngineInfo, the docs' table)."""
    return Limits.model_fields[field].alias or field
