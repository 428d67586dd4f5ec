"""Answers held until their brain's training caught up: the Lockstep key (protocol 1.2).

A simulation that runs faster than its brain trains outpaces training, and a blueprint or a
browser game cannot wait for ReceiveLoss the way a Python script can. With Lockstep N, a
CallLearningEngine's answer waits while its brain has more than N rounds pending, for at most
LockstepWaitMs: the game then runs at the pace training keeps. The wait is bounded because a
training process may be restarting, or the brain's round may be long; the answer says how
long it waited (WaitedMs) and whether training was still behind when it went
(TrainingBehind). Without the key, answers never wait: a real-time game must not.
"""

import asyncio
import time
from collections.abc import Mapping

from server.brains.brain import Brain


class Holds:
    """The answers being held, each until its brain has at most so many rounds pending."""

    def __init__(self, brains: Mapping[str, Brain]):
        self._brains = brains  # the engine's brains in memory: one that left releases its holds
        self._held: list[tuple[Brain, int, asyncio.Future]] = []

    async def until_caught_up(self, brain: Brain, most_pending: int, bound_s: float) -> float:
        """Wait until ``brain`` has at most ``most_pending`` rounds pending, it stops training,
        or ``bound_s`` passed; the seconds waited."""
        if not self.behind(brain, most_pending):
            return 0.0
        started = time.monotonic()
        held = (brain, most_pending, asyncio.get_running_loop().create_future())
        self._held.append(held)
        try:
            await asyncio.wait_for(held[2], bound_s)
        except TimeoutError:
            pass
        finally:
            self._held.remove(held)
        return time.monotonic() - started

    def settle(self) -> None:
        """Training answered (or a training process was lost): release what it caught up."""
        for brain, most_pending, done in self._held:
            if not done.done() and not self.behind(brain, most_pending):
                done.set_result(None)

    def release_all(self) -> None:
        """The engine stops: nothing more will be trained for these answers."""
        for _, _, done in self._held:
            if not done.done():
                done.set_result(None)

    def behind(self, brain: Brain, most_pending: int) -> bool:
        """Whether an answer of ``brain`` is still held: it has more rounds pending than
        ``most_pending`` (a PPO brain: as many, since its one pending round is the update the
        next answers should come from), trains, and is the engine's brain of its name (not
        deleted, evicted or replaced meanwhile)."""
        return (
            brain.pending_rounds > most_pending - brain.held_behind_update
            and brain.failed is None
            and self._brains.get(brain.name) is brain
        )
