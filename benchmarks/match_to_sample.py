"""The match-to-sample bar: does the engine learn NeuroStudio's example within 304 explorations?

Prints three tables (one run, one machine, one engine):
  1. the bar: per seed, rewards in the 30 exploitation steps after 304 random explorations,
     with the engine's defaults and blueprint-style messages (every hyperparameter, every call);
  2. the success rate (seeds earning >= 14 of 15 rewards) and the mean fraction of the optimal
     rate against the exploration budget, for the engine and the tabular Q-learning baseline;
  3. with --encodings: the same bar for each observation x action encoding, and for
     NeuroStudio's own learner (NEUROSTUDIO_PROFILE) with its encodings and with ours.

    python benchmarks/match_to_sample.py              # the README's figures (about 3 minutes)
    python benchmarks/match_to_sample.py --seeds 2 --explore 70 --budgets 70 --tabular-seeds 5
    python benchmarks/match_to_sample.py --no-curve --set NSteps=3   # one option, ablated
    python benchmarks/match_to_sample.py --brains-bar A B --seeds 20   # the 160-brain bar
    python benchmarks/match_to_sample.py --ppo    # the curve for a PPO brain beside the DQN's

A brain seeds its network from its agent name, so ``--brains-bar`` plays the bar on every world
variant under each set of names it is given, and prints the count over all of them.
"""

import argparse
import asyncio
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from clients.client import EngineClient  # noqa: E402
from clients.embedded import EmbeddedEngine  # noqa: E402
from clients.gym_bridge import add_set_option  # noqa: E402
from clients.match_to_sample import VARIANTS  # noqa: E402
from clients.match_to_sample_demo import (  # noqa: E402
    EXPLOIT_STEPS,
    EXPLORE_STEPS,
    blueprint_hyperparameters,
    run_match_to_sample,
)
from clients.tabular import run_tabular  # noqa: E402
from protocol.hyperparameters import (  # noqa: E402
    NEUROSTUDIO_PROFILE,
    ActionEncoding,
    Algorithm,
    Hyperparameters,
    ObsEncoding,
)

SUCCESS = 14  # of the 15 rewards 30 exploitation steps can earn
# A PPO brain for the curve's short budgets (--ppo): the blueprint's keys with Algorithm ppo,
# an update every 32 moves, one minibatch of them, and a little entropy bonus; it explores by
# playing its own answers (drawn from its policy), since it learns on-policy.
PPO_CHANGES = {
    "algorithm": Algorithm.PPO,
    "rollout_steps": 32,
    "mini_batch_size": 32,
    "epochs": 10,
    "learning_rate": 0.003,
    "entropy_coef": 0.01,
}


async def engine_seeds(
    url: str,
    seeds: range,
    explore: int,
    label: str,
    overrides: dict,
    variant: str = "cone",
    policy_explores: bool = False,
    **hp_changes,
) -> list[int]:
    """Exploitation rewards per seed; the seeds play at once, each with a brain of its own.

    ``overrides`` are wire keys (``--set``) on top of the blueprint's values and ``hp_changes``.
    """
    changed = blueprint_hyperparameters().model_copy(update=hp_changes)
    hp = Hyperparameters.model_validate({**changed.to_wire(), **overrides})
    async with EngineClient(url, timeout=120) as engine:
        results = await asyncio.gather(
            *(
                run_match_to_sample(
                    engine,
                    seed=seed,
                    explore_steps=explore,
                    agent=f"{label}-{variant}-e{explore}-s{seed}",
                    hyperparameters=hp,
                    variant=variant,
                    policy_explores=policy_explores,
                )
                for seed in seeds
            )
        )
    return [r.exploit.rewards for r in results]


def tabular_seeds(seeds: range, explore: int) -> list[int]:
    return [run_tabular(seed, explore_steps=explore).exploit_rewards for seed in seeds]


def summary(rewards: list[int]) -> str:
    ok = sum(r >= SUCCESS for r in rewards)
    mean = statistics.mean(rewards) / (EXPLOIT_STEPS / 2)
    return f"{ok:2d}/{len(rewards)} seeds >= {SUCCESS}/15, mean {mean:4.0%} of optimal"


def keys_set(overrides: dict) -> str:
    """``--set`` keys as the tables name them after "engine defaults"."""
    return "".join(f", {k}={v}" for k, v in overrides.items())


def brains_bar(args: argparse.Namespace, overrides: dict, seeds: range, started: float) -> int:
    """The bar on every variant under every label: seeds at it, per variant and label."""
    passed, played, parts = 0, 0, []
    with EmbeddedEngine() as engine:
        for variant in sorted(VARIANTS):
            for label in args.brains_bar:
                rewards = asyncio.run(
                    engine_seeds(engine.url, seeds, args.explore, label, overrides, variant)
                )
                ok = sum(r >= SUCCESS for r in rewards)
                passed, played = passed + ok, played + len(rewards)
                parts.append(f"{variant}/{label} {ok}/{len(rewards)}")
    print(f"# The bar at {args.explore} explorations, engine defaults{keys_set(overrides)}")
    print(f"{passed}/{played} brains >= {SUCCESS}/15 ({passed / played:.0%}): {', '.join(parts)}")
    print(f"\n(wall time {time.perf_counter() - started:.0f} s)")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument(
        "--explore", type=int, default=EXPLORE_STEPS, help="the bar's exploration budget"
    )
    parser.add_argument("--budgets", type=int, nargs="+", default=[50, 100, 150, 200, 304])
    parser.add_argument("--no-curve", action="store_true", help="only the bar at 304")
    parser.add_argument("--encodings", action="store_true", help="also compare the encodings")
    parser.add_argument(
        "--ppo",
        action="store_true",
        help="the curve also for a PPO brain that explores by playing its own answers, and "
        "for one that learns from the game's random exploration",
    )
    parser.add_argument("--tabular-seeds", type=int, default=100)
    parser.add_argument(
        "--variant",
        choices=sorted(VARIANTS),
        default="cone",
        help="the world's variant (clients/match_to_sample.py, 'World variants')",
    )
    parser.add_argument(
        "--brains-bar",
        nargs="+",
        metavar="LABEL",
        help="only the bar at --explore, on every variant, under each label's agent names",
    )
    add_set_option(parser, "an engine key on top of every brain's, for ablations")
    args = parser.parse_args()
    overrides = dict(args.overrides)
    seeds = range(args.seeds)
    started = time.perf_counter()
    if args.brains_bar:
        return brains_bar(args, overrides, seeds, started)
    with EmbeddedEngine() as engine:
        bar = asyncio.run(
            engine_seeds(engine.url, seeds, args.explore, "bar", overrides, args.variant)
        )
        print(
            f"# The bar: {args.explore} explorations, then {EXPLOIT_STEPS} exploitation steps, "
            f"world variant {args.variant}"
        )
        print("seed | exploitation rewards (of 15)")
        for seed, rewards in zip(seeds, bar, strict=True):
            print(f"{seed:4d} | {rewards}")
        print(f"engine defaults{keys_set(overrides)}: {summary(bar)}")
        passed = sum(r >= SUCCESS for r in bar) >= 0.9 * len(bar)
        print(f"bar (>= 90% of seeds at >= {SUCCESS}/15): {'MET' if passed else 'NOT MET'}\n")

        if not args.no_curve:
            print("# Success rate against the exploration budget")
            ppo_column = (
                f" | PPO, its own exploration ({args.seeds} seeds) | PPO, the game's random "
                f"exploration ({args.seeds} seeds)"
                if args.ppo
                else ""
            )
            print(
                f"explorations | engine ({args.seeds} seeds) | tabular ({args.tabular_seeds} "
                f"seeds){ppo_column}"
            )
            for budget in args.budgets:
                ours = bar if budget == args.explore else None
                ours = ours or asyncio.run(
                    engine_seeds(engine.url, seeds, budget, "curve", overrides, args.variant)
                )
                theirs = tabular_seeds(range(args.tabular_seeds), budget)
                row = f"{budget:12d} | {summary(ours)} | {summary(theirs)}"
                for own in (True, False) if args.ppo else ():
                    # The game's random moves are all departures from the policy's answers.
                    ppo = asyncio.run(
                        engine_seeds(
                            engine.url,
                            seeds,
                            budget,
                            "ppo" if own else "ppo-random",
                            overrides,
                            args.variant,
                            policy_explores=own,
                            **PPO_CHANGES,
                        )
                    )
                    row += f" | {summary(ppo)}"
                print(row)
            print()

        if args.encodings:
            print(f"# Encodings, {args.explore} explorations, {args.seeds} seeds")
            for obs in ObsEncoding:
                for action in ActionEncoding:
                    rewards = asyncio.run(
                        engine_seeds(
                            engine.url,
                            seeds,
                            args.explore,
                            f"enc-{obs}-{action}",
                            overrides,
                            args.variant,
                            obs_encoding=obs,
                            action_encoding=action,
                        )
                    )
                    print(f"ObsEncoding {obs:<8} ActionEncoding {action:<7}: {summary(rewards)}")
            neurostudio = Hyperparameters.model_validate(NEUROSTUDIO_PROFILE)
            profile = {name: getattr(neurostudio, name) for name in neurostudio.model_fields_set}
            ours = {"obs_encoding": ObsEncoding.DIGITS, "action_encoding": ActionEncoding.ONEHOT}
            for name, label, changes in (
                ("ns-own", "NeuroStudio's learner, its encodings", profile),
                ("ns-ours", "NeuroStudio's learner, our encodings", {**profile, **ours}),
            ):
                rewards = asyncio.run(
                    engine_seeds(
                        engine.url, seeds, args.explore, name, overrides, args.variant, **changes
                    )
                )
                print(f"{label:<41}: {summary(rewards)}")
    print(f"\n(wall time {time.perf_counter() - started:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
