"""Learning from demonstrations (protocol 1.2): how much a teacher's moves save.

Prints one table per task (one run, one machine, one engine per table):

1. match-to-sample: K moves of a perfect teacher (K = 0, 4, 8, 16; their Bowl3 moves show
   both states of the green light), sent with Demonstration true, then the usual random
   explorations and 30 exploitation steps (clients/match_to_sample_demo.py, lockstep): per
   exploration budget, the seeds that earn >= 14 of 15 rewards, and the fewest explorations
   at which 9 of 10 seeds do. Blueprint-style messages: every hyperparameter, every call.
2. CartPole-v1 or LunarLander-v3 (--gym, --env): 5 and 20 episodes of a scripted expert
   (clients/experts.py, recorded into a demonstration file as ``neurostudio-gym --record``
   does, from seeds of their own), sent before training with ``--demonstrations``; then the
   bridge's training (its zoo settings, lockstep): the steps until a greedy evaluation reaches
   the task's bar (475; LunarLander 200), against none. For
   DQN, DQfD; for PPO, pure behavioural cloning (the cloned policy before any reinforcement),
   cloning then PPO (DemoDecay 0), and cloning with the decaying term during PPO (defaults).

    python benchmarks/demonstrations.py                      # match-to-sample (minutes)
    python benchmarks/demonstrations.py --gym --seeds 5 --no-match   # CartPole (an hour)
    python benchmarks/demonstrations.py --set DemoPretrainSteps=0 --moves 16 --budgets 0 50
"""

import argparse
import asyncio
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from clients.client import EngineClient  # noqa: E402
from clients.embedded import EmbeddedEngine  # noqa: E402
from clients.experts import record_expert  # noqa: E402
from clients.gym_bridge import add_set_option, train_gym  # noqa: E402
from clients.match_to_sample_demo import (  # noqa: E402
    blueprint_hyperparameters,
    run_match_to_sample,
)
from protocol.hyperparameters import Hyperparameters  # noqa: E402

SUCCESS = 14  # of the 15 rewards 30 exploitation steps can earn
BAR = 0.9  # of the seeds
# The Gym tasks with a scripted expert (clients/experts.py), and the bar each is measured at.
BARS = {"CartPole-v1": 475.0, "LunarLander-v3": 200.0}
EXPERT_SEED = 1000  # the expert's episodes: seeds no training or evaluation plays


async def match_seeds(url: str, seeds: range, moves: int, explore: int, overrides: dict) -> list:
    """Exploitation rewards per seed, each seed a brain of its own, all at once."""
    hp = Hyperparameters.model_validate({**blueprint_hyperparameters().to_wire(), **overrides})
    async with EngineClient(url, timeout=300) as engine:
        results = await asyncio.gather(
            *(
                run_match_to_sample(
                    engine,
                    seed=seed,
                    explore_steps=explore,
                    agent=f"demo-k{moves}-e{explore}-s{seed}",
                    hyperparameters=hp,
                    demonstrations=moves,
                )
                for seed in seeds
            )
        )
    return [r.exploit.rewards for r in results]


def match_table(args: argparse.Namespace, overrides: dict) -> None:
    seeds = range(args.seeds)
    print(
        f"# match-to-sample: K teacher moves, then random explorations; seeds of {len(seeds)} "
        f"earning >= {SUCCESS}/15 in 30 exploitation steps"
    )
    print("K moves | " + " | ".join(f"{b:>4} expl." for b in args.budgets) + " | 9/10 from")
    with EmbeddedEngine() as engine:
        for moves in args.moves:
            cells, reached = [], None
            for budget in args.budgets:
                if not moves and not budget:  # nothing shown, nothing explored: no brain
                    cells.append("-")
                    continue
                rewards = asyncio.run(match_seeds(engine.url, seeds, moves, budget, overrides))
                ok = sum(r >= SUCCESS for r in rewards)
                cells.append(f"{ok:>2}/{len(rewards)}")
                if reached is None and ok >= BAR * len(rewards):
                    reached = budget
            first = f"{reached}" if reached is not None else f"> {max(args.budgets)}"
            print(f"{moves:7d} | " + " | ".join(f"{c:>10}" for c in cells) + f" | {first}")
    print()


# The rows of the Gym table: (label, algorithm, expert episodes, keys on top, steps).
# "pure BC": the cloned policy as it is, one own step after the demonstrations (the step
# that starts the cloning), evaluated before any reinforcement.
def gym_rows(args: argparse.Namespace) -> list[tuple[str, str, int, dict, int | None]]:
    rows = []
    for algorithm in args.algorithms:
        for episodes in args.episodes:
            if algorithm == "dqn" or not episodes:
                label = "none" if not episodes else "DQfD"
                rows.append((label, algorithm, episodes, {}, None))
                continue
            rows.append(("pure BC", algorithm, episodes, {}, 1))
            rows.append(("BC, then PPO", algorithm, episodes, {"DemoDecay": 0}, None))
            rows.append(("BC + decaying term", algorithm, episodes, {}, None))
    return rows


async def gym_seed(url: str, seed: int, row, demos: Path | None, args, overrides) -> tuple:
    label, algorithm, _, keys, steps = row
    task, variant = args.env.split("-")[0].lower(), re.sub("[^a-z]", "", label.lower())
    async with EngineClient(url, timeout=300) as engine:
        result = await train_gym(
            engine,
            args.env,
            steps=steps or args.gym_steps,
            seed=seed,
            eval_every=args.eval_every,
            eval_episodes=args.eval_episodes,
            overrides={**overrides, **keys},  # the row's own keys are what it measures
            agent=f"{task}-{algorithm}-{variant}-{demos.stem if demos else 'none'}-s{seed}",
            demonstrations=demos,
            algorithm=algorithm,
            stop_at=None if args.keep_training else BARS[args.env],
        )
    first = result.first_step_reaching(BARS[args.env])
    after = [p.mean_return for p in result.curve if first is not None and p.step >= first]
    return first, result.final_return, result.wall_s, min(after, default=float("nan"))


def gym_table(args: argparse.Namespace, overrides: dict) -> None:
    seeds = range(args.seeds)
    until = (
        f"all {args.gym_steps} steps"
        if args.keep_training
        else f"up to {args.gym_steps} "
        f"steps, stopped at the first greedy evaluation reaching {BARS[args.env]:g}"
    )
    print(
        f"# {args.env}: expert episodes sent first, then the bridge's training (its zoo "
        f"settings, lockstep, {until}; evaluations of {args.eval_episodes} greedy episodes "
        f"every {args.eval_every} steps); seeds {seeds.start}-{seeds.stop - 1}"
    )
    print(
        "algorithm | expert episodes | demonstrations | variant | seeds at the bar | median "
        "steps (x of none) | median last return | median lowest return from the bar on | "
        "median wall s | steps per seed"
    )
    with tempfile.TemporaryDirectory() as folder, EmbeddedEngine() as engine:
        files, baselines = {}, {}
        for row in gym_rows(args):
            label, algorithm, episodes, _, _ = row
            if episodes and episodes not in files:
                path = Path(folder) / f"expert{episodes}.jsonl"
                returns = record_expert(args.env, path, episodes, seed=EXPERT_SEED)
                print(
                    f"(expert: {episodes} episodes, returns {min(returns):.0f}..{max(returns):.0f})"
                )
                files[episodes] = path
            demos = files.get(episodes)
            count = sum(1 for _ in demos.open()) - 1 if demos else 0
            runs = [
                asyncio.run(gym_seed(engine.url, seed, row, demos, args, overrides))
                for seed in seeds
            ]
            steps = [r[0] for r in runs]
            # A seed that never reached the bar counts as past the budget.
            median = statistics.median(s if s is not None else args.gym_steps + 1 for s in steps)
            if not episodes:
                baselines[algorithm] = median
            base = baselines.get(algorithm)
            ratio = f" ({median / base:.2f}x)" if episodes and base else ""
            reached = sum(s is not None for s in steps)
            last = statistics.median(r[1] for r in runs)
            wall = statistics.median(r[2] for r in runs)
            lowest = statistics.median(r[3] for r in runs)
            shown = ", ".join("-" if s is None else str(s) for s in steps)
            print(
                f"{algorithm} | {episodes} | {count} | {label} | {reached}/{len(steps)} | "
                f"{median:g}{ratio} | {last:.0f} | {lowest:.0f} | {wall:.0f} | {shown}"
            )
    print()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--moves", type=int, nargs="+", default=[0, 4, 8, 16])
    parser.add_argument("--budgets", type=int, nargs="+", default=[0, 25, 50, 100, 200, 304])
    parser.add_argument("--gym", action="store_true", help="also a Gym task (--env)")
    parser.add_argument("--env", choices=sorted(BARS), default="CartPole-v1")
    parser.add_argument("--no-match", action="store_true", help="leave match-to-sample out")
    parser.add_argument("--episodes", type=int, nargs="+", default=[0, 5, 20])
    parser.add_argument("--gym-steps", type=int, default=50_000)
    parser.add_argument("--eval-every", type=int, default=2_500)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument(
        "--keep-training",
        action="store_true",
        help="train every --gym-steps step (no stop at the bar): whether what was reached lasts",
    )
    parser.add_argument("--algorithms", nargs="+", choices=["dqn", "ppo"], default=["dqn", "ppo"])
    add_set_option(parser, "an engine key on top of every brain's, for ablations")
    args = parser.parse_args()
    overrides = dict(args.overrides)
    started = time.perf_counter()
    if overrides:
        print(f"(every brain also sent {overrides})\n")
    if not args.no_match:
        match_table(args, overrides)
    if args.gym:
        gym_table(args, overrides)
    print(f"(wall time {time.perf_counter() - started:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
