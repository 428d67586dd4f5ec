"""The learning suite: what a game gets from the engine's defaults, task by task, in one table.

Every task is played as a game would play it: NeuroStudio's keys and the task's own gamma,
sizes and network, nothing of the engine's options, and the game's own exploration.

- match-to-sample, on each world variant (clients/match_to_sample.py, "World variants"):
  blueprint-style messages (every hyperparameter, every call), 304 random explorations, then
  30 steps driven by the engine's predictions; the bar is >= 14 of 15 rewards. Also the share
  of seeds meeting it at 150 and 200 explorations, against the information limit (the share
  of seeds whose explorations hold a rewarded example for both states of the green light).
  Its demo waits for every round on the client's side: the pace does not apply to it.
- CartPole-v1, Acrobot-v1, LunarLander-v3, Pendulum-v1 (continuous actions: with
  --algorithm ppo only), and the 12 x 12 catch game (clients/catch.py) as
  raw frames (catch-raw) and as 48 x 48 PNG frames (catch-png): the client explores
  epsilon-greedily by itself (1.0 to 0.05 over its first 10k steps, or half its budget where
  that is shorter), sends Done and Truncated, and evaluates greedily through Predict (every
  --eval-every steps: 5 episodes of a control task, 100 balls of catch, whose score is the
  share caught); hyperparameters as a game would send them (clients/gym_bridge.py,
  GAME_SETTINGS). Catch's bars are issue 26's: 80% raw and 70% PNG free-running, 90% and 80%
  in lockstep, within 10k steps.

Each Gym task is played at one pace or both (``--pace``), a column each:
- free: the game never waits for training and steps as fast as the engine answers (a
  headless simulation); what training cannot keep up with is folded into later rounds
  (RoundsFolded) or, past that, skipped (RoundsSkipped), and the table says how many.
- lockstep: the engine's own Lockstep key (--lockstep, 2: the most rounds a brain may have
  pending before its answer waits for training; a PPO brain's 1: each update), which any
  client gets with one key; the game does not wait on its side.

    python benchmarks/suite.py                      # everything (hours on 2 cores)
    python benchmarks/suite.py --tasks catch-raw catch-png --pace free
    python benchmarks/suite.py --quick              # a smoke run: every task, tiny budgets
    python benchmarks/suite.py --set TargetUpdate=100   # one engine key on every brain
    python benchmarks/suite.py --tasks CartPole-v1 --algorithm ppo   # PPO brains, as a game

With ``--algorithm ppo`` a Gym task's brain is a PPO brain, sent only the game's keys
(clients/gym_bridge.py, PPO_GAME_SETTINGS: Algorithm, the task's gamma and a 2 x 64 network):
the engine's PPO defaults do the rest, and the game plays the answers, drawn from the policy.

A Gym task's seeds play one after another, each on an engine of its own (per pace), whose
training process is ready before the game's first step (a smoke run shares one engine);
match-to-sample's seeds play all at once on an engine per variant, a brain each. Prints, per
task and pace: seeds meeting the bar, the median steps to it, the median wall time, and the
training rounds the game got (run, folded, skipped: GetStatus's ModelVersion, RoundsFolded
and RoundsSkipped, medians over the seeds; each seed's line has its own).
"""

import argparse
import asyncio
import random
import re
import statistics
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from match_to_sample import SUCCESS, engine_seeds  # noqa: E402 (benchmarks/match_to_sample.py)

from clients.catch import catch_rate  # noqa: E402
from clients.client import EngineClient  # noqa: E402
from clients.embedded import EmbeddedEngine  # noqa: E402
from clients.gym_bridge import ClientExploration, GymResult, add_set_option, train_gym  # noqa: E402
from clients.match_to_sample import (  # noqa: E402
    VARIANTS,
    MatchToSampleWorld,
    random_action,
)
from clients.match_to_sample_demo import EXPLORE_STEPS  # noqa: E402

CURVE_BUDGETS = (150, 200)  # besides EXPLORE_STEPS
TRAINERS_READY_S = 180.0  # torch's import on a busy 2-core machine: seconds, rarely a minute
MTS_HEADER = (
    "| task | seeds at the bar | median steps to it | median wall per seed | notes |\n"
    "| --- | --- | --- | --- | --- |"
)


Pace = Literal["free", "lockstep"]
PACES: tuple[Pace, ...] = ("free", "lockstep")
CLIENT_EXPLORATION_STEPS = 10_000  # or half a task's budget, where that is shorter


@dataclass(frozen=True)
class GymTask:
    name: str
    env_id: str
    steps: int
    bars: dict[str, float]  # by pace, on the task's score
    seeds_needed: int  # of 5
    obs_format: str | None = None  # an image task's frames: raw or png
    eval_episodes: int = 5
    catch: bool = False  # scored by the share of balls caught, not by the return
    continuous: bool = False  # continuous actions: a PPO brain's task only

    def score(self, mean_return: float) -> float:
        return catch_rate(mean_return) if self.catch else mean_return

    def shown(self, score: float) -> str:
        return f"{score:.0%}" if self.catch else f"{score:.1f}"

    def bar(self, pace: str) -> str:
        return f"{self.bars[pace]:.0%}" if self.catch else f"{self.bars[pace]:g}"

    def first_step_reaching(self, result: GymResult, bar: float) -> int | None:
        return next((p.step for p in result.curve if self.score(p.mean_return) >= bar), None)


def same_bar(bar: float) -> dict[str, float]:
    return dict.fromkeys(PACES, bar)


GYM_TASKS = {
    t.name: t
    for t in (
        GymTask("CartPole-v1", "CartPole-v1", 50_000, same_bar(475.0), 5),
        GymTask("Acrobot-v1", "Acrobot-v1", 100_000, same_bar(-100.0), 5),
        GymTask("LunarLander-v3", "LunarLander-v3", 200_000, same_bar(200.0), 4),
        GymTask("Pendulum-v1", "Pendulum-v1", 100_000, same_bar(-200.0), 5, continuous=True),
        # Issue 26's bars; 100 balls an evaluation, so that a share is a share.
        GymTask(
            "catch-raw", "Catch-v0", 10_000, {"free": 0.8, "lockstep": 0.9}, 5, "raw", 100, True
        ),
        GymTask(
            "catch-png", "Catch48-v0", 10_000, {"free": 0.7, "lockstep": 0.8}, 5, "png", 100, True
        ),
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


@dataclass
class PaceResult:
    """One task at one pace, over its seeds."""

    met: int = 0
    seeds: int = 0
    needed: int = 0
    steps: list[int | None] = field(default_factory=list)
    wall_s: list[float] = field(default_factory=list)
    finals: list[str] = field(default_factory=list)
    rounds: list[tuple[int, int, int]] = field(default_factory=list)  # run, folded, skipped

    def cells(self) -> list[str]:
        reached = [s for s in self.steps if s is not None]
        median = f"{statistics.median(reached):,.0f}" if reached else "-"
        verdict = "MET" if self.met >= self.needed else "not met"
        run, folded, skipped = (
            f"{statistics.median(r[i] for r in self.rounds):,.0f}" for i in range(3)
        )
        return [
            f"{self.met}/{self.seeds} (needs {self.needed}) {verdict}",
            median,
            f"{statistics.median(self.wall_s):.0f} s",
            f"{run} / {folded} / {skipped}",
        ]


@dataclass
class GymRow:
    task: GymTask
    paces: dict[str, PaceResult]

    def line(self) -> str:
        cells = [self.task.name]
        for pace, result in self.paces.items():
            cells += [self.task.bar(pace), *result.cells()]
        notes = "; ".join(
            f"{pace}: steps to the bar {r.steps}, final {r.finals}"
            for pace, r in self.paces.items()
        )
        return "| " + " | ".join([*cells, notes]) + " |"


def gym_header(paces: tuple[str, ...]) -> str:
    cells = ["task"]
    for pace in paces:
        label = "free-running" if pace == "free" else "lockstep"
        cells += [
            f"{label}: bar",
            "seeds at the bar",
            "median steps to it",
            "median wall per seed",
            "rounds run / folded / skipped",
        ]
    cells.append("notes")
    return "| " + " | ".join(cells) + " |\n" + "| --- " * len(cells) + "|"


async def gym_seed(url: str, task: GymTask, seed: int, pace: str, args, overrides: dict):
    """One seed at one pace: the result, and the brain's status after its last step."""
    budget = args.steps or task.steps
    # A brain's network seeds from its name: a DQN brain keeps the name its figures had.
    kind = "" if args.algorithm == "dqn" else f"{args.algorithm}-"
    agent = f"suite-{kind}{task.name}-{pace}-s{seed}"
    # Lockstep is the engine's: the game sends the key and never waits on its side.
    keys = {"Lockstep": args.lockstep, **overrides} if pace == "lockstep" else overrides
    ppo = args.algorithm == "ppo"  # it plays the answers, drawn from its policy
    exploring = ClientExploration(steps=min(CLIENT_EXPLORATION_STEPS, budget // 2))
    async with EngineClient(url, timeout=300) as engine:
        result = await train_gym(
            engine,
            task.env_id,
            steps=budget,
            seed=seed,
            eval_every=args.eval_every,
            eval_episodes=args.eval_episodes or task.eval_episodes,
            overrides=keys,
            agent=agent,
            lockstep=False,
            client_exploration=None if ppo else exploring,
            obs_format=task.obs_format,
            algorithm=args.algorithm,
            as_game=True,
            envs=1,
        )
        [brain] = (await engine.status(agent)).brains
    return result, brain


@contextmanager
def trained_engine(shared: EmbeddedEngine | None) -> Iterator[EmbeddedEngine]:
    """``shared``, or an engine of its own whose training processes are all ready. A game
    that starts before them has its first seconds' rounds skipped, which is the engine's
    start-up, not what this suite measures: a free-running catch game played all 600 steps
    of a smoke run, and had all its 522 rounds skipped, before torch had been imported."""
    if shared is not None:
        yield shared
        return
    with EmbeddedEngine() as engine:
        wait_until_trainers_ready(engine)
        yield engine


def wait_until_trainers_ready(engine: EmbeddedEngine, timeout_s: float = TRAINERS_READY_S) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        text = "".join(engine.output)
        count = re.search(r"(\d+) training process", text)
        ready = set(re.findall(r"training process (\d+) ready", text))
        if count and len(ready) >= int(count[1]):
            return
        time.sleep(0.05)
    raise RuntimeError(
        f"the engine's training processes were not ready within {timeout_s:.0f} s:\n"
        + "".join(engine.output[-20:])
    )


def gym_pace(
    task: GymTask,
    pace: str,
    args: argparse.Namespace,
    overrides: dict,
    shared: EmbeddedEngine | None,
) -> PaceResult:
    bar = task.bars[pace]
    out = PaceResult(seeds=args.gym_seeds)
    out.needed = task.seeds_needed if args.gym_seeds == 5 else args.gym_seeds
    for seed in range(args.gym_seeds):
        with trained_engine(shared) as engine:
            result, brain = asyncio.run(gym_seed(engine.url, task, seed, pace, args, overrides))
        out.steps.append(task.first_step_reaching(result, bar))
        out.wall_s.append(result.training_s)
        out.finals.append(task.shown(task.score(result.final_return)))
        out.rounds.append((brain.model_version, brain.rounds_folded, brain.rounds_skipped))
        best = max(task.score(p.mean_return) for p in result.curve)
        held = (
            f", answers held {result.waited_s:.1f} s in all, {result.answers_behind} let go "
            "behind training"
            if pace == "lockstep"
            else ""
        )
        print(
            f"  {task.name} {pace} seed {seed}: reached {task.bar(pace)} at {out.steps[-1]}, "
            f"best {task.shown(best)}, final {out.finals[-1]}, {out.wall_s[-1]:.0f} s; "
            f"{brain.step:,} transitions, rounds run {brain.model_version:,}, folded "
            f"{brain.rounds_folded:,}, skipped {brain.rounds_skipped:,}{held}",
            flush=True,
        )
    out.met = sum(s is not None for s in out.steps)
    return out


def gym_row(
    task: GymTask, args: argparse.Namespace, overrides: dict, shared: EmbeddedEngine | None
) -> GymRow:
    paces = {pace: gym_pace(task, pace, args, overrides, shared) for pace in args.paces}
    row = GymRow(task, paces)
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
    parser.add_argument(
        "--eval-episodes",
        type=int,
        default=0,
        help="greedy episodes an evaluation (0: the task's own, 5 or catch's 100)",
    )
    parser.add_argument(
        "--pace",
        choices=[*PACES, "both"],
        default="both",
        help="free: the game never waits for training; lockstep: the engine's Lockstep key "
        "holds its answers; both: a column each",
    )
    parser.add_argument(
        "--lockstep",
        type=int,
        default=None,
        help="the Lockstep key of the lockstep column: rounds a brain may have pending before "
        "its answer waits (default 2; a PPO brain 1, which holds the answers until each "
        "update is done: with 2 its game may run a rollout ahead of its update)",
    )
    parser.add_argument("--quick", action="store_true", help="a smoke run: tiny budgets")
    parser.add_argument(
        "--algorithm",
        choices=["dqn", "ppo"],
        default="dqn",
        help="the Gym tasks' brains: dqn (the game explores by itself, GAME_SETTINGS) or ppo "
        "(the game plays the answers, PPO_GAME_SETTINGS: the engine's PPO defaults)",
    )
    add_set_option(parser, "an engine key on top of every brain's, for ablations")
    args = parser.parse_args()
    args.paces = PACES if args.pace == "both" else (args.pace,)
    if args.lockstep is None:
        args.lockstep = 1 if args.algorithm == "ppo" else 2
    if args.quick:
        args.mts_seeds, args.explore, args.gym_seeds = 2, 70, 1
        args.steps, args.eval_every, args.eval_episodes = 300, 150, 10
    overrides = dict(args.overrides)
    unknown = set(args.tasks) - {MATCH_TO_SAMPLE, *GYM_TASKS}
    if unknown:
        parser.error(f"unknown tasks {sorted(unknown)}: {[MATCH_TO_SAMPLE, *GYM_TASKS]}")
    changed = ", ".join(f"{k}={v}" for k, v in overrides.items()) or "none"
    print(
        f"suite.py: the engine's defaults, Gym tasks' brains {args.algorithm}; keys set on "
        f"top: {changed}"
    )
    lines = []
    if MATCH_TO_SAMPLE in args.tasks:
        print(MTS_HEADER)
        lines += [MTS_HEADER, *(row.line() for row in match_to_sample_rows(args, overrides))]
    gym_tasks = [GYM_TASKS[name] for name in args.tasks if name in GYM_TASKS]
    if args.algorithm == "dqn":  # a DQN brain learns discrete actions only
        skipped = [t.name for t in gym_tasks if t.continuous]
        if skipped:
            print(f"(skipped for DQN brains, continuous actions: {', '.join(skipped)})")
        gym_tasks = [t for t in gym_tasks if not t.continuous]
    if gym_tasks:
        print(gym_header(args.paces))
        lines.append(gym_header(args.paces))
        # A smoke run plays every task on one engine (its brains apart by name): an engine
        # per seed, ready to train, is what keeps real runs apart, and costs seconds each.
        with EmbeddedEngine() if args.quick else nullcontext() as shared:
            if shared is not None:
                wait_until_trainers_ready(shared)
            lines += [gym_row(t, args, overrides, shared).line() for t in gym_tasks]
    print("\n" + "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
