"""NeuroStudio's (2019) match-to-sample example world, headless and deterministic.

Rules
-----
* **Lights.** Three lights hang on the wall: the *green* light and two others. Each is on
  with probability 1/2, independently. Only the green light matters for the reward; the
  other two are distractors that the learner has to find irrelevant.
* **Actions.** The agent has two action groups, ``Location`` (``Bowl1``, ``Bowl2``,
  ``Bowl3`` - three food bowls - and ``Cone``, which acts as the switch) and ``Body``
  (``Walk``, ``Jump``). Every combination is one action, numbered by
  :data:`ACTION_SPACE` (``1..8``; Location varies slowest, so 5 = Bowl3+Walk,
  6 = Bowl3+Jump, 7 = Cone+Walk, 8 = Cone+Jump).
* **When lights change.** Only when the agent touches the cone: every action whose
  Location is ``Cone`` (with either body) redraws all three lights from the world's
  seeded RNG *after* the move has been rewarded. No other move changes the lights.
* **Reward.** ``1.0`` exactly when the *previous* action's Location was ``Cone`` and the
  *current* action is ``Bowl3`` with ``Body == Jump`` if the green light is on, or
  ``Body == Walk`` if it is off; ``0.0`` otherwise. The lights used are the ones showing
  at that moment, i.e. those drawn at the cone touch (a Bowl3 move cannot change them).
  A first action (no previous action) is never rewarded.
* **Optimal play.** Alternate Cone, Bowl3 (correct body): a reward every second step,
  so :data:`OPTIMAL_REWARD_RATE` is 0.5 per step. A uniformly random policy earns
  1/4 * 1/8 = 1/32 per step (6.25 % of optimal).
* **Observations.** The lights as a digit string - green first, then the two other
  lights, ``'1'`` on and ``'0'`` off - followed by a constant ``'1'``, e.g. ``"1011"``.
  The trailing 1 keeps leading zeros meaningful when NeuroStudio turns the string into
  a number: it feeds ``int(observations) / OBS_REDUCER`` to its network.

World variants
--------------
NeuroStudio's description leaves some rules open ("lights periodically turn on and off"), so
the world comes in variants (:data:`VARIANTS`), each a :class:`WorldVariant`; the rules above
are ``cone``. In all of them the reward uses the lights the agent saw when it chose its move,
and a random explorer still needs a cone touch followed by the right Bowl3 move (1/64 per
step) to see a rewarded example:

* ``cone``: lights are redrawn only at a cone touch (the rules above).
* ``random``: also, after every move, with probability :data:`RANDOM_REDRAW_CHANCE`, all
  three lights are redrawn, whatever the move was.
* ``period``: also, every :data:`REDRAW_PERIOD` moves (counted from the world's start, not
  reset by cone touches), all three lights are redrawn: a clock the agent cannot see.
* ``green-moves``: which of the three lights is the green one is drawn once per world, from
  its seed, instead of always being the first digit; the agent must find which light
  matters. Lights are redrawn at a cone touch, as in ``cone``.

A redraw of any kind happens after the move has been rewarded, so the observation a move
is chosen from always shows the lights that reward it.

Why the state is (lights, last action)
--------------------------------------
Because lights only change at a cone touch, and then independently of everything before,
the next lights depend only on the current lights and the current action. The reward
depends only on the current lights, the current action and whether the last action was
the cone. So ``(lights, last action)`` is a Markov state: the task is a Markov decision
problem, which is what lets a one-step learner (tabular Q-learning or a DQN fed the
observations plus the last action) solve it. The ``random`` and ``green-moves`` variants keep
that; under ``period`` the clock is hidden, so future lights depend a little on time, but
the reward still depends only on the lights in view, the move and the last move, and the
optimal policy is the same.
"""

from __future__ import annotations

import random
from dataclasses import dataclass

from clients.actionspace import ActionSpace, define_action_space

LOCATIONS: tuple[str, ...] = ("Bowl1", "Bowl2", "Bowl3", "Cone")
BODIES: tuple[str, ...] = ("Walk", "Jump")
ACTION_SPACE: ActionSpace = define_action_space({"Location": LOCATIONS, "Body": BODIES})

# 0 is NeuroStudio's "no action yet"; real actions are ACTION_SPACE keys 1..8.
NO_ACTION = 0
OPTIMAL_REWARD_RATE = 0.5
# NeuroStudio scales int(observations) by this so the 4-digit code lands in [0, 1).
OBS_REDUCER = 10000
N_LIGHTS = 3
GREEN = 0  # index of the green light in ``lights`` and in the observation string

RANDOM_REDRAW_CHANCE = 0.1  # the ``random`` variant: a redraw after about one move in ten
REDRAW_PERIOD = 7  # the ``period`` variant: a redraw every seventh move


@dataclass(frozen=True)
class WorldVariant:
    """When lights change, and where the green light hangs (module docstring, "World variants")."""

    name: str
    redraw_chance: float = 0.0  # after each move, the chance of a redraw whatever the move
    redraw_period: int = 0  # a redraw every this many moves (0: none)
    green_moves: bool = False  # the green light's position is drawn per world


VARIANTS: dict[str, WorldVariant] = {
    v.name: v
    for v in (
        WorldVariant("cone"),
        WorldVariant("random", redraw_chance=RANDOM_REDRAW_CHANCE),
        WorldVariant("period", redraw_period=REDRAW_PERIOD),
        WorldVariant("green-moves", green_moves=True),
    )
}

CONE_WALK = ACTION_SPACE.key(Location="Cone", Body="Walk")
BOWL3_WALK = ACTION_SPACE.key(Location="Bowl3", Body="Walk")
BOWL3_JUMP = ACTION_SPACE.key(Location="Bowl3", Body="Jump")


@dataclass(frozen=True)
class StepResult:
    """What one :meth:`MatchToSampleWorld.step` did.

    ``observations`` are the lights after the move, ``previous_observations`` those before
    it, ``last_action`` the action before this one (0 if none) and ``action`` this one.
    """

    observations: str
    reward: float
    previous_observations: str
    last_action: int
    action: int


def location_of(action: int) -> str:
    """Return the Location instance of ``action`` (ValueError if it is not 1..8)."""
    return ACTION_SPACE.choice(action)["Location"]


def body_of(action: int) -> str:
    """Return the Body instance of ``action`` (ValueError if it is not 1..8)."""
    return ACTION_SPACE.choice(action)["Body"]


def lights_to_observations(lights: tuple[bool, ...]) -> str:
    """Return the observation string of ``lights``: one digit per light, then ``'1'``."""
    return "".join("1" if on else "0" for on in lights) + "1"


def random_action(rng: random.Random) -> int:
    """Return an action drawn uniformly from ``ACTION_SPACE`` with ``rng``."""
    return rng.choice(ACTION_SPACE.keys())


class MatchToSampleWorld:
    """The match-to-sample world; all randomness comes from ``random.Random(seed)``."""

    def __init__(self, seed: int | None = None, variant: str | WorldVariant = "cone") -> None:
        """Create the world and :meth:`reset` it (draw lights, no last action)."""
        self.variant = VARIANTS[variant] if isinstance(variant, str) else variant
        self._rng = random.Random(seed)
        # Drawn from a stream of its own, so that the other variants' lights stay those of
        # ``cone`` for the same seed.
        self.green_index = (
            random.Random(f"green-{seed}").randrange(N_LIGHTS)
            if (self.variant.green_moves)
            else GREEN
        )
        self.lights: tuple[bool, bool, bool] = (False, False, False)
        self.last_action: int = NO_ACTION
        self.moves = 0
        self.reset()

    @property
    def observations(self) -> str:
        """The current lights as a digit string, e.g. ``"1011"``."""
        return lights_to_observations(self.lights)

    @property
    def green(self) -> bool:
        """Whether the green light is on."""
        return self.lights[self.green_index]

    def reset(self) -> str:
        """Draw fresh lights, forget the last action and return the observations."""
        self._draw_lights()
        self.last_action = NO_ACTION
        return self.observations

    def step(self, action: int) -> StepResult:
        """Take ``action`` (1..8): reward it, then redraw the lights if it touched the cone."""
        location = location_of(action)  # validates the action before any state changes
        previous_observations = self.observations
        last_action = self.last_action
        reward = self.reward_for(action)
        self.moves += 1
        if location == "Cone" or self._redraw_anyway():
            self._draw_lights()
        self.last_action = action
        return StepResult(
            observations=self.observations,
            reward=reward,
            previous_observations=previous_observations,
            last_action=last_action,
            action=action,
        )

    def reward_for(self, action: int) -> float:
        """Return the reward ``action`` would earn now, without taking it."""
        if self.last_action == NO_ACTION or location_of(self.last_action) != "Cone":
            return 0.0
        return 1.0 if action == self._correct_bowl3() else 0.0

    def optimal_action(self) -> int:
        """Return an optimal action now: the rewarded Bowl3 after a cone touch, else Cone+Walk."""
        if self.last_action != NO_ACTION and location_of(self.last_action) == "Cone":
            return self._correct_bowl3()
        return CONE_WALK

    def _correct_bowl3(self) -> int:
        # Green on -> jump at Bowl3, green off -> walk to it.
        return BOWL3_JUMP if self.green else BOWL3_WALK

    def _redraw_anyway(self) -> bool:
        """The variant's own redraws: on its clock, or by chance (drawn only where it has one,
        so that ``cone`` draws exactly as it always has)."""
        variant = self.variant
        if variant.redraw_period and self.moves % variant.redraw_period == 0:
            return True
        return variant.redraw_chance > 0 and self._rng.random() < variant.redraw_chance

    def _draw_lights(self) -> None:
        self.lights = (
            self._rng.random() < 0.5,
            self._rng.random() < 0.5,
            self._rng.random() < 0.5,
        )


def expert_moves(
    count: int, seed: int | str, variant: str | WorldVariant = "cone"
) -> list[StepResult]:
    """``count`` moves of the optimal policy in a world of its own (``seed``): a teacher's
    demonstration. Where ``count`` allows (4 or more) its Bowl3 moves show both states of the
    green light: the first such stretch of optimal play is taken."""
    world = MatchToSampleWorld(seed, variant)
    played = [world.step(world.optimal_action()) for _ in range(count)]
    while count >= 4 and len({_green_shown(m) for m in played if m.reward}) < 2:
        played = played[1:] + [world.step(world.optimal_action())]
    return played


def _green_shown(move: StepResult) -> bool:
    return body_of(move.action) == "Jump"
