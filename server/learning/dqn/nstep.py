"""n-step returns: one-step transitions in, n-step transitions out.

A chain holds consecutive one-step transitions of one episode; once it holds n of them, its
first becomes an n-step transition: the discounted sum of the n rewards, bootstrapping from
the state n actions later. When the episode ends (Done: no bootstrap; Truncated: bootstrap),
every transition left is stored with the rewards it has. A transition that does not continue
the chain (another NPC on the same agent name, a game that jumped) first ends the chain as if
truncated.

Under a game's own exploration the rewards that follow a random action are not those of the
policy being learned, and an n-step return across them values the explorer (match-to-sample
after 304 random moves: 2 of 20 seeds at the bar with 3-step returns uncut, 19 of 20 cut, as
with one step). So a transition whose action departs from the engine's answer can cut the
chain, as Watkins's Q(lambda) does: the transitions before it bootstrap from the state where
the game departed, and the departing transition starts a new chain (its own first reward is
still its own).
"""

import collections

import numpy as np

from server.common.messages import Transition


class NStepAccumulator:
    def __init__(self):
        self._chain: collections.deque[Transition] = collections.deque()

    def __len__(self) -> int:
        return len(self._chain)

    def push(
        self, transition: Transition, n: int, gamma: float, ends: bool, cut: bool = False
    ) -> list[Transition]:
        """The transitions to store once ``transition`` joins the chain of the last ``n``;
        ``cut``: the chain so far ends at ``transition``'s state (its action was not the
        policy's), bootstrapping from there."""
        if n == 1 and not self._chain:
            return [transition]
        chain, stored = self._chain, []
        if chain and (
            cut
            or transition.last_action != chain[-1].action
            or not np.array_equal(transition.obs, chain[-1].next_obs)
        ):
            stored += self.flush(gamma)
        chain.append(transition)
        if ends:
            stored += self.flush(gamma)
        else:
            while len(chain) >= n:
                stored.append(_n_step(list(chain)[:n], gamma))
                chain.popleft()
        return stored

    def flush(self, gamma: float) -> list[Transition]:
        """Everything in the chain, with the rewards it has: for an episode's end, or a change
        of n (the partial sums bootstrap from where the chain stops)."""
        chain = list(self._chain)
        self._chain.clear()
        return [_n_step(chain[i:], gamma) for i in range(len(chain))]

    def clear(self) -> None:
        self._chain.clear()


def _n_step(chain: list[Transition], gamma: float) -> Transition:
    first, last = chain[0], chain[-1]
    reward = sum(gamma**k * t.reward for k, t in enumerate(chain))
    return Transition(
        first.obs,
        first.last_action,
        first.action,
        reward,
        last.next_obs,
        last.done,
        next_last_action=last.action,
        steps=len(chain),
    )
