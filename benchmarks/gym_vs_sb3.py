"""The engine, driven over Socket.IO, against Stable-Baselines3 DQN on the same tasks.

Both get rl-baselines3-zoo's settings for the task (the engine's translation is
``clients.gym_bridge.ZOO_SETTINGS``), the same seeds, the same budget of environment steps and
the same greedy evaluation (``--eval-episodes`` episodes every ``--eval-every`` steps, on a
separate environment seeded alike). Printed per task: steps until the greedy return first
reaches the threshold, the final greedy return, and the training wall time (evaluation time
excluded), per seed and as medians. One run, one machine.

    python benchmarks/gym_vs_sb3.py --env CartPole-v1 --seeds 5              # 50k steps each
    python benchmarks/gym_vs_sb3.py --env LunarLander-v3   # needs pip install "gymnasium[box2d]"
    python benchmarks/gym_vs_sb3.py --env CartPole-v1 --seeds 1 --steps 2000 --eval-every 1000
    python benchmarks/gym_vs_sb3.py --env CartPole-v1 --learners engine --set Activation=relu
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
from clients.gym_bridge import add_set_option, train_gym  # noqa: E402

TASKS = {
    # rl-baselines3-zoo hyperparams/dqn.yml
    "CartPole-v1": {
        "steps": 50_000,
        "threshold": 475.0,
        "sb3": {
            "learning_rate": 2.3e-3,
            "batch_size": 64,
            "buffer_size": 100_000,
            "learning_starts": 1000,
            "gamma": 0.99,
            "target_update_interval": 10,
            "train_freq": 256,
            "gradient_steps": 128,
            "exploration_fraction": 0.16,
            "exploration_final_eps": 0.04,
            "policy_kwargs": {"net_arch": [256, 256]},
        },
    },
    "Acrobot-v1": {
        "steps": 100_000,
        "threshold": -100.0,
        "sb3": {
            "learning_rate": 6.3e-4,
            "batch_size": 128,
            "buffer_size": 50_000,
            "learning_starts": 0,
            "gamma": 0.99,
            "target_update_interval": 250,
            "train_freq": 4,
            "gradient_steps": -1,
            "exploration_fraction": 0.12,
            "exploration_final_eps": 0.1,
            "policy_kwargs": {"net_arch": [256, 256]},
        },
    },
}
# The zoo tunes LunarLander with Acrobot's settings; its threshold is the task's "solved".
TASKS["LunarLander-v3"] = {**TASKS["Acrobot-v1"], "threshold": 200.0}


def run_sb3(env_id: str, seed: int, steps: int, eval_every: int, episodes: int) -> dict:
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    eval_env = gym.make(env_id)
    curve: list[tuple[int, float]] = []
    eval_seconds = [0.0]

    def greedy_returns(model) -> float:
        returns = []
        for episode in range(episodes):
            obs, _ = eval_env.reset(seed=seed + 10_000 + episode)
            total, finished = 0.0, False
            while not finished:
                action, _ = model.predict(obs, deterministic=True)
                obs, reward, terminated, truncated, _ = eval_env.step(int(action))
                total += float(reward)
                finished = terminated or truncated
            returns.append(total)
        return statistics.mean(returns)

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % eval_every == 0 or self.num_timesteps == steps:
                started = time.perf_counter()
                curve.append((self.num_timesteps, greedy_returns(self.model)))
                eval_seconds[0] += time.perf_counter() - started
            return True

    model = DQN("MlpPolicy", gym.make(env_id), seed=seed, verbose=0, **TASKS[env_id]["sb3"])
    started = time.perf_counter()
    model.learn(total_timesteps=steps, callback=Evaluate())
    wall = time.perf_counter() - started - eval_seconds[0]
    return {"curve": curve, "wall": wall}


async def run_engine(
    url: str,
    env_id: str,
    seed: int,
    steps: int,
    eval_every: int,
    episodes: int,
    lag: int = 0,
    overrides: dict | None = None,
):
    async with EngineClient(url, timeout=120) as engine:
        result = await train_gym(
            engine,
            env_id,
            steps=steps,
            seed=seed,
            eval_every=eval_every,
            eval_episodes=episodes,
            agent=f"bench-{env_id}-{seed}",
            lag=lag,
            overrides=overrides,
        )
    curve = [(p.step, p.mean_return) for p in result.curve]
    return {"curve": curve, "wall": result.training_s}


def first_reaching(curve: list[tuple[int, float]], threshold: float) -> int | None:
    return next((step for step, value in curve if value >= threshold), None)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", choices=sorted(TASKS), nargs="+", default=["CartPole-v1"])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--steps", type=int, help="override the task's budget")
    parser.add_argument("--eval-every", type=int, default=2_500)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument(
        "--lag",
        type=int,
        default=2,
        help="rounds the engine's training may run behind the environment (0: lockstep)",
    )
    parser.add_argument(
        "--learners", nargs="+", choices=["sb3", "engine"], default=["sb3", "engine"]
    )
    add_set_option(
        parser,
        "an engine key on top of the bridge's and the zoo's settings, for ablations "
        "(e.g. --set Activation=relu); SB3 is unchanged",
    )
    args = parser.parse_args()
    overrides = dict(args.overrides)
    with EmbeddedEngine() as engine:
        for env_id in args.env:
            task = TASKS[env_id]
            steps = args.steps or task["steps"]
            rows = []
            for seed in range(args.seeds):
                budget = (env_id, seed, steps, args.eval_every, args.eval_episodes)
                for name in args.learners:
                    if name == "sb3":
                        r = run_sb3(*budget)
                    else:
                        r = asyncio.run(
                            run_engine(engine.url, *budget, lag=args.lag, overrides=overrides)
                        )
                    reached = first_reaching(r["curve"], task["threshold"])
                    rows.append((name, seed, reached, r["curve"][-1][1], r["wall"]))
                    print(
                        f"{env_id} {name:<6} seed {seed}: reached {task['threshold']:g} at "
                        f"{reached or '-'} steps, final {r['curve'][-1][1]:.1f}, "
                        f"{r['wall']:.0f} s training",
                        flush=True,
                    )
            changed = "".join(f", engine {k}={v}" for k, v in overrides.items())
            print(
                f"\n# {env_id}, {steps} steps, {args.seeds} seeds, "
                f"threshold {task['threshold']:g}{changed}"
            )
            print("learner | seeds reaching | median steps to threshold | final | wall s (medians)")
            for name in args.learners:
                mine = [row for row in rows if row[0] == name]
                reached = [row[2] for row in mine if row[2] is not None]
                median_steps = f"{statistics.median(reached):.0f}" if reached else "-"
                # Seeds that never reach count as the whole budget, for the median.
                all_steps = sorted(row[2] if row[2] is not None else steps + 1 for row in mine)
                median_all = statistics.median(all_steps)
                shown = f"{median_all:.0f}" if median_all <= steps else f"> {steps}"
                print(
                    f"{name:<7} | {len(reached)}/{len(mine)} | "
                    f"{shown} (of reaching: {median_steps}) | "
                    f"{statistics.median(row[3] for row in mine):.1f} | "
                    f"{statistics.median(row[4] for row in mine):.0f}"
                )
            print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
