"""Learning from demonstrations (protocol 1.2): how much a teacher's moves save.

Prints one table per task (one run, one machine, one engine per table):

1. match-to-sample: K moves of a perfect teacher (K = 0, 4, 8, 16; their Bowl3 moves show
   both states of the green light), sent with Demonstration true, then the usual random
   explorations and 30 exploitation steps (clients/match_to_sample_demo.py, lockstep): per
   exploration budget, the seeds that earn >= 14 of 15 rewards, and the fewest explorations
   at which 9 of 10 seeds do. Blueprint-style messages: every hyperparameter, every call.
2. CartPole-v1 (--gym): 5 and 20 episodes of a scripted expert (clients/experts.py, recorded
   into a demonstration file as ``neurostudio-gym --record`` does, from seeds of their own),
   sent before training with ``--demonstrations``; then the bridge's DQN training (its zoo
   settings, lockstep): the steps until a greedy evaluation reaches 475, against none.

    python benchmarks/demonstrations.py                      # match-to-sample (minutes)
    python benchmarks/demonstrations.py --gym --seeds 5      # and CartPole (an hour)
    python benchmarks/demonstrations.py --set DemoPretrainSteps=0 --moves 16 --budgets 0 50
"""

import argparse
import asyncio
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
CARTPOLE = "CartPole-v1"
CARTPOLE_BAR = 475.0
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


async def cartpole_seed(url: str, seed: int, demos: Path | None, args, overrides: dict) -> int:
    async with EngineClient(url, timeout=300) as engine:
        result = await train_gym(
            engine,
            CARTPOLE,
            steps=args.gym_steps,
            seed=seed,
            eval_every=args.eval_every,
            overrides=overrides,
            agent=f"cartpole-{demos.stem if demos else 'none'}-s{seed}",
            demonstrations=demos,
        )
    return result.first_step_reaching(CARTPOLE_BAR)


def gym_table(args: argparse.Namespace, overrides: dict) -> None:
    seeds = range(args.seeds)
    print(
        f"# {CARTPOLE}: expert episodes sent first, then the bridge's DQN (lockstep, "
        f"{args.gym_steps} steps); steps until a greedy evaluation reaches {CARTPOLE_BAR:g}"
    )
    print("expert episodes | demonstrations | seeds at 475 | median steps | per seed")
    with tempfile.TemporaryDirectory() as folder, EmbeddedEngine() as engine:
        baseline = None
        for episodes in args.episodes:
            demos, count = None, 0
            if episodes:
                demos = Path(folder) / f"expert{episodes}.jsonl"
                returns = record_expert(CARTPOLE, demos, episodes, seed=EXPERT_SEED)
                count = sum(1 for _ in demos.open()) - 1
                assert min(returns) >= CARTPOLE_BAR, returns
            steps = [
                asyncio.run(cartpole_seed(engine.url, seed, demos, args, overrides))
                for seed in seeds
            ]
            reached = [s for s in steps if s is not None]
            # A seed that never reached the bar counts as past the budget.
            median = statistics.median(s if s is not None else args.gym_steps + 1 for s in steps)
            baseline = median if not episodes else baseline
            ratio = f" ({median / baseline:.2f}x of none)" if episodes and baseline else ""
            shown = ", ".join("-" if s is None else str(s) for s in steps)
            print(
                f"{episodes:15d} | {count:14d} | {len(reached)}/{len(steps)} | "
                f"{median:>12g}{ratio} | {shown}"
            )
    print()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--moves", type=int, nargs="+", default=[0, 4, 8, 16])
    parser.add_argument("--budgets", type=int, nargs="+", default=[0, 25, 50, 100, 200, 304])
    parser.add_argument("--gym", action="store_true", help=f"also {CARTPOLE}")
    parser.add_argument("--no-match", action="store_true", help="leave match-to-sample out")
    parser.add_argument("--episodes", type=int, nargs="+", default=[0, 5, 20])
    parser.add_argument("--gym-steps", type=int, default=50_000)
    parser.add_argument("--eval-every", type=int, default=2_500)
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
