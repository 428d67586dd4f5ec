"""The learning suite: what a game gets from the engine's defaults, task by task, in one table.

Every task is played as a game would play it: NeuroStudio's keys and the task's own gamma,
sizes and network, nothing of the engine's options, and the game's own exploration.

- match-to-sample, on each world variant (clients/match_to_sample.py, "World variants"):
  blueprint-style messages (every hyperparameter, every call), 304 random explorations, then
  30 steps driven by the engine's predictions; the bar is >= 14 of 15 rewards. Also the share
  of seeds meeting it at 150 and 200 explorations, against the information limit (the share
  of seeds whose explorations hold a rewarded example for both states of the green light).
- CartPole-v1, Acrobot-v1, LunarLander-v3: the client explores epsilon-greedily by itself
  (1.0 to 0.05 over its first 10k steps), sends Done and Truncated, and evaluates greedily
  through Predict (5 episodes every --eval-every steps); hyperparameters as a game would send
  them (clients/gym_bridge.py, GAME_SETTINGS).

    python benchmarks/suite.py                      # everything (over an hour on 2 cores)
    python benchmarks/suite.py --tasks CartPole-v1 match-to-sample
    python benchmarks/suite.py --quick              # a smoke run: every task, tiny budgets
    python benchmarks/suite.py --set TargetUpdate=100   # one engine key on every brain

One engine per task, seeds one after another (Gym) or all at once (match-to-sample, a brain
each). Prints, per task: seeds meeting the bar, the median steps to it, the median wall time.
"""

import argparse
import asyncio
import random
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from match_to_sample import SUCCESS, engine_seeds  # noqa: E402 (benchmarks/match_to_sample.py)

from clients.client import EngineClient  # noqa: E402
from clients.embedded import EmbeddedEngine  # noqa: E402
from clients.gym_bridge import ClientExploration, add_set_option, train_gym  # noqa: E402
from clients.match_to_sample import (  # noqa: E402
    VARIANTS,
    MatchToSampleWorld,
    random_action,
)
from clients.match_to_sample_demo import EXPLORE_STEPS  # noqa: E402

CURVE_BUDGETS = (150, 200)  # besides EXPLORE_STEPS


@dataclass(frozen=True)
class GymTask:
    env_id: str
    steps: int
    threshold: float
    seeds_needed: int  # of 5


GYM_TASKS = {
    t.env_id: t
    for t in (
        GymTask("CartPole-v1", 50_000, 475.0, 5),
        GymTask("Acrobot-v1", 100_000, -100.0, 5),
        GymTask("LunarLander-v3", 200_000, 200.0, 4),
    )
}
MATCH_TO_SAMPLE = "match-to-sample"


@dataclass
class Row:
    task: str
    met: int
    seeds: int
    needed: int
    steps: list[int | None]
    wall_s: list[float]
    note: str = ""

    def line(self) -> str:
        reached = [s for s in self.steps if s is not None]
        median = f"{statistics.median(reached):,.0f}" if reached else "-"
        verdict = "MET" if self.met >= self.needed else "not met"
        return (
            f"| {self.task} | {self.met}/{self.seeds} (needs {self.needed}) {verdict} | "
            f"{median} | {statistics.median(self.wall_s):.0f} s | {self.note} |"
        )


def information_limit(seed: int, explore: int, variant: str) -> bool:
    """Whether this seed's random explorations hold a rewarded example for both states of
    the green light: what any learner needs to have seen (the seeds' own exploration RNG)."""
    world = MatchToSampleWorld(seed, variant)
    rng = random.Random(f"explore-{seed}")  # as clients/match_to_sample_demo.py draws
    seen = set()
    for _ in range(explore):
        green = world.green
        step = world.step(random_action(rng))
        if step.reward > 0:
            seen.add(green)
    return seen == {True, False}


def match_to_sample_rows(args: argparse.Namespace, overrides: dict) -> list[Row]:
    rows = []
    seeds = range(args.mts_seeds)
    budgets = (args.explore,) if args.quick else (*CURVE_BUDGETS, args.explore)
    for variant in args.variants:
        started = time.perf_counter()
        with EmbeddedEngine() as engine:
            curve = {
                b: asyncio.run(engine_seeds(engine.url, seeds, b, "suite", overrides, variant))
                for b in budgets
            }
        wall = time.perf_counter() - started
        bar = curve[args.explore]
        shares = []
        for budget in budgets:
            ours = sum(r >= SUCCESS for r in curve[budget]) / len(seeds)
            limit = sum(information_limit(s, budget, variant) for s in range(100)) / 100
            shares.append(f"{budget}: {ours:.0%} (limit {limit:.0%})")
        rows.append(
            Row(
                f"{MATCH_TO_SAMPLE} ({variant})",
                sum(r >= SUCCESS for r in bar),
                len(seeds),
                -(-9 * len(seeds) // 10),
                [args.explore] * sum(r >= SUCCESS for r in bar),
                [wall],
                f"rewards per seed {bar}; seeds at the bar by budget: {', '.join(shares)}",
            )
        )
        print(rows[-1].line(), flush=True)
    return rows


async def gym_seed(url: str, task: GymTask, seed: int, args, overrides: dict):
    async with EngineClient(url, timeout=300) as engine:
        return await train_gym(
            engine,
            task.env_id,
            steps=args.steps or task.steps,
            seed=seed,
            eval_every=args.eval_every,
            eval_episodes=args.eval_episodes,
            overrides=overrides,
            lag=args.lag,
            client_exploration=ClientExploration(steps=min(10_000, (args.steps or 10**9) // 2)),
        )


def gym_row(task: GymTask, args: argparse.Namespace, overrides: dict) -> Row:
    steps, walls, finals = [], [], []
    for seed in range(args.gym_seeds):
        with EmbeddedEngine() as engine:
            result = asyncio.run(gym_seed(engine.url, task, seed, args, overrides))
        steps.append(result.first_step_reaching(task.threshold))
        walls.append(result.training_s)
        finals.append(result.final_return)
        print(
            f"  {task.env_id} seed {seed}: reached {task.threshold:g} at {steps[-1]}, best "
            f"{max(p.mean_return for p in result.curve):.1f}, final {finals[-1]:.1f}, "
            f"{walls[-1]:.0f} s",
            flush=True,
        )
    needed = task.seeds_needed if args.gym_seeds == 5 else args.gym_seeds
    row = Row(
        task.env_id,
        sum(s is not None for s in steps),
        args.gym_seeds,
        needed,
        steps,
        walls,
        f"steps to {task.threshold:g} per seed {steps}; final {[round(f, 1) for f in finals]}",
    )
    print(row.line(), flush=True)
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--tasks", nargs="+", default=[MATCH_TO_SAMPLE, *GYM_TASKS], help="which tasks"
    )
    parser.add_argument("--variants", nargs="+", default=sorted(VARIANTS), choices=VARIANTS)
    parser.add_argument("--mts-seeds", type=int, default=10)
    parser.add_argument("--explore", type=int, default=EXPLORE_STEPS)
    parser.add_argument("--gym-seeds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=0, help="every Gym task's budget (0: its own)")
    parser.add_argument("--eval-every", type=int, default=2500)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--lag", type=int, default=2, help="the bridge's --lag (rounds behind)")
    parser.add_argument("--quick", action="store_true", help="a smoke run: tiny budgets")
    add_set_option(parser, "an engine key on top of every brain's, for ablations")
    args = parser.parse_args()
    if args.quick:
        args.mts_seeds, args.explore, args.gym_seeds = 2, 70, 1
        args.steps, args.eval_every, args.eval_episodes = 600, 300, 1
    overrides = dict(args.overrides)
    unknown = set(args.tasks) - {MATCH_TO_SAMPLE, *GYM_TASKS}
    if unknown:
        parser.error(f"unknown tasks {sorted(unknown)}: {[MATCH_TO_SAMPLE, *GYM_TASKS]}")
    changed = ", ".join(f"{k}={v}" for k, v in overrides.items()) or "none"
    print(f"suite.py: the engine's defaults; keys set on top: {changed}")
    print("| task | seeds at the bar | median steps to it | median wall per seed | notes |")
    print("| --- | --- | --- | --- | --- |")
    rows = []
    if MATCH_TO_SAMPLE in args.tasks:
        rows += match_to_sample_rows(args, overrides)
    for name in args.tasks:
        if name in GYM_TASKS:
            rows.append(gym_row(GYM_TASKS[name], args, overrides))
    print("\n" + "\n".join(row.line() for row in rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
