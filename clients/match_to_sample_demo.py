"""NeuroStudio's match-to-sample example, played against the engine over Socket.IO.

The explore loop picks random actions (the blueprint's ``ChooseExploratoryAction``) and sends
every transition with every hyperparameter, as the blueprint did; the exploit loop lets the
engine's prediction drive the agent. The command prints each phase's reward rate as a
fraction of the optimal rate (a reward every second step).

``lockstep`` (on by default) makes the simulation wait, on its side, for the training rounds
its last transition scheduled, as a real-time game would by being slower than training. The
engine itself never makes an answer wait.
"""

import argparse
import asyncio
import random
import sys
from collections.abc import Callable
from dataclasses import dataclass

import socketio

from clients.client import EngineClient
from clients.embedded import EmbeddedEngine
from clients.match_to_sample import (
    ACTION_SPACE,
    OBS_REDUCER,
    OPTIMAL_REWARD_RATE,
    VARIANTS,
    MatchToSampleWorld,
    expert_moves,
    random_action,
)
from protocol.hyperparameters import DEFAULT_HYPERPARAMETERS, Hyperparameters

EXPLORE_STEPS = 304  # the NeuroStudio example's exploration iterations
EXPLOIT_STEPS = 30  # and its exploitation iterations


def blueprint_hyperparameters(base: Hyperparameters = DEFAULT_HYPERPARAMETERS) -> Hyperparameters:
    """The engine's defaults as the blueprint sends them: with this world's action space."""
    return base.model_copy(update={"max_actions": ACTION_SPACE.size, "obs_reducer": OBS_REDUCER})


@dataclass(frozen=True)
class Phase:
    steps: int
    rewards: int

    @property
    def fraction_of_optimal(self) -> float:
        return self.rewards / (OPTIMAL_REWARD_RATE * self.steps) if self.steps else 0.0


@dataclass(frozen=True)
class DemoResult:
    seed: int
    explore: Phase
    exploit: Phase


async def run_match_to_sample(
    engine: EngineClient,
    *,
    seed: int,
    explore_steps: int = EXPLORE_STEPS,
    exploit_steps: int = EXPLOIT_STEPS,
    agent: str | None = None,
    hyperparameters: Hyperparameters | None = None,
    lockstep: bool = True,
    display: bool = False,
    out: Callable[[str], None] = print,
    variant: str = "cone",
    policy_explores: bool = False,
    demonstrations: int = 0,
) -> DemoResult:
    """Play one seed: ``explore_steps`` random moves, then ``exploit_steps`` predicted ones,
    in the world ``variant`` (``clients.match_to_sample.VARIANTS``). ``policy_explores``:
    the exploration plays the engine's answers instead (a PPO brain's, drawn from its
    policy: it learns from its own actions), all but the first move. ``demonstrations``:
    first, that many moves of a teacher who plays the task perfectly, in a world of its own
    (``expert_moves``), each sent with Demonstration true."""
    agent = agent or f"MatchToSample-{seed}"
    hp = hyperparameters or blueprint_hyperparameters()
    for move in expert_moves(demonstrations, f"demo-{seed}", variant) if demonstrations else ():
        shown = await engine.call_learning_engine(
            agent=agent,
            last_action=move.last_action,
            action_selected=move.action,
            reward=move.reward,
            observations=move.observations,
            previous_observations=move.previous_observations,
            demonstration=True,
            hyperparameters=hp,
        )
        if lockstep:
            await engine.wait_for_training(shown)
    world = MatchToSampleWorld(seed, variant)
    rng = random.Random(f"explore-{seed}")
    rewards = {"explore": 0, "exploit": 0}
    prediction = None
    for i in range(explore_steps + exploit_steps):
        phase = "explore" if i < explore_steps else "exploit"
        if phase == "explore":
            explores_itself = policy_explores and prediction is not None
            action = prediction.action if explores_itself else random_action(rng)
        else:
            if lockstep and prediction is not None:
                await engine.wait_for_training(prediction)
            if lockstep or prediction is None:  # None: no exploration before
                prediction = await engine.predict(
                    world.observations, agent=agent, last_action=world.last_action
                )
            action = prediction.action
        result = world.step(action)
        rewards[phase] += int(result.reward > 0)
        prediction = await engine.call_learning_engine(
            agent=agent,
            last_action=result.last_action,
            action_selected=action,
            reward=result.reward,
            observations=result.observations,
            previous_observations=result.previous_observations,
            hyperparameters=hp,
        )
        if lockstep and phase == "explore":
            await engine.wait_for_training(prediction)
        if display:
            out(
                f"{phase} {i + 1:4d}: {ACTION_SPACE.describe(action):<11} lights "
                f"{result.previous_observations[:3]} reward {result.reward:g}"
            )
    return DemoResult(
        seed,
        Phase(explore_steps, rewards["explore"]),
        Phase(exploit_steps, rewards["exploit"]),
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="neurostudio-match-to-sample",
        description="Train NeuroStudio's match-to-sample task through the engine and print "
        "each phase's reward rate as a fraction of the optimal rate.",
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--url", default="http://127.0.0.1:3000", help="a running engine")
    where.add_argument(
        "--embedded", action="store_true", help="start an engine of our own on a free port"
    )
    parser.add_argument("--seeds", type=int, default=1, help="seeds to play (0..N-1)")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--explore", type=int, default=EXPLORE_STEPS, help="exploration steps")
    parser.add_argument("--exploit", type=int, default=EXPLOIT_STEPS, help="exploitation steps")
    parser.add_argument(
        "--demonstrations",
        type=int,
        default=0,
        metavar="K",
        help="first, K moves of a perfect teacher sent as demonstrations (try 16 with "
        "--explore 50)",
    )
    parser.add_argument(
        "--variant",
        choices=sorted(VARIANTS),
        default="cone",
        help="when the lights change (clients/match_to_sample.py, 'World variants')",
    )
    parser.add_argument(
        "--display", action="store_true", help="print every move (DisplayAgentActions)"
    )
    parser.add_argument("--verbose", action="store_true", help="print the loss of every round")
    parser.add_argument(
        "--no-lockstep",
        action="store_true",
        help="do not wait for training between steps (runs as fast as the socket allows)",
    )
    return parser


async def _play(url: str, args: argparse.Namespace) -> list[DemoResult]:
    results = []
    async with EngineClient(url) as engine:
        if args.verbose:
            engine.on_loss(
                lambda loss: print(
                    f"  {loss.agent} round {loss.model_version}: loss {loss.loss:.6f} "
                    f"({loss.epochs} epochs, buffer {loss.buffer_fill})"
                )
            )
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            r = await run_match_to_sample(
                engine,
                seed=seed,
                explore_steps=args.explore,
                exploit_steps=args.exploit,
                lockstep=not args.no_lockstep,
                display=args.display,
                variant=args.variant,
                demonstrations=args.demonstrations,
            )
            results.append(r)
            print(
                f"seed {seed}: explore {r.explore.rewards}/{r.explore.steps} rewards "
                f"({r.explore.fraction_of_optimal:.0%} of optimal), exploit "
                f"{r.exploit.rewards}/{r.exploit.steps} rewards "
                f"({r.exploit.fraction_of_optimal:.0%} of optimal)"
            )
    return results


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.embedded:
            with EmbeddedEngine() as engine:
                results = asyncio.run(_play(engine.url, args))
        else:
            results = asyncio.run(_play(args.url, args))
    except (socketio.exceptions.ConnectionError, OSError) as error:
        print(f"cannot reach the engine at {args.url}: {error} (start it, or use --embedded)")
        return 1
    if len(results) > 1:
        mean = sum(r.exploit.fraction_of_optimal for r in results) / len(results)
        print(f"mean exploitation reward rate: {mean:.0%} of optimal over {len(results)} seeds")
    return 0


if __name__ == "__main__":
    sys.exit(main())
