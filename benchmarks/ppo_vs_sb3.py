"""The engine's PPO, driven over Socket.IO through the Gym bridge, against Stable-Baselines3's PPO.

Both get rl-baselines3-zoo's PPO settings for the task (the engine's translation is
``clients.gym_bridge.PPO_ZOO_SETTINGS``: its n_envs copies of the environment are Instances of
one brain, RolloutSteps is n_steps x n_envs), the same seeds, the same budget of environment
steps (all copies together) and the same greedy evaluation (``--eval-episodes`` episodes each
time ``--eval-every`` steps have passed, on a separate environment seeded alike). Printed per
task: the seeds reaching the threshold, the median steps to it, the final greedy return and
the training wall time (evaluation excluded), per seed and as medians. One run, one machine:
the engine, its training process and the bridge (or SB3) share its cores.

    python benchmarks/ppo_vs_sb3.py --env CartPole-v1 --seeds 5           # 100k steps each
    python benchmarks/ppo_vs_sb3.py --env CartPole-v1 --seeds 1 --steps 20000
    python benchmarks/ppo_vs_sb3.py --env LunarLander-v3   # pip install "gymnasium[box2d]"

    python benchmarks/ppo_vs_sb3.py --env Pendulum-v1 --seeds 5           # continuous actions

Pendulum-v1 and LunarLanderContinuous-v3 have continuous actions (ContinuousActions, protocol
1.2). The zoo tunes SB3's Pendulum with gSDE (state-dependent exploration noise); the engine's
Gaussian has state-independent deviations (SB3's default), and SB3 runs here as the zoo says.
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
from clients.gym_bridge import PPO_ZOO_SETTINGS, add_set_option, train_gym  # noqa: E402

# rl-baselines3-zoo hyperparams/ppo.yml, and each task's threshold ("solved").
TASKS = {
    "CartPole-v1": {
        "steps": 100_000,
        "threshold": 475.0,
        "n_envs": 8,
        "sb3": {
            "n_steps": 32,
            "batch_size": 256,
            "gae_lambda": 0.8,
            "gamma": 0.98,
            "n_epochs": 20,
            "ent_coef": 0.0,
            "learning_rate": ("linear", 0.001),
            "clip_range": ("linear", 0.2),
        },
    },
    "LunarLander-v3": {
        "steps": 1_000_000,
        "threshold": 200.0,
        "n_envs": 16,
        "sb3": {
            "n_steps": 1024,
            "batch_size": 64,
            "gae_lambda": 0.98,
            "gamma": 0.999,
            "n_epochs": 4,
            "ent_coef": 0.01,
        },
    },
}
TASKS["Pendulum-v1"] = {
    "steps": 100_000,
    "threshold": -200.0,
    "n_envs": 4,
    "sb3": {
        "n_steps": 1024,
        "gae_lambda": 0.95,
        "gamma": 0.9,
        "n_epochs": 10,
        "ent_coef": 0.0,
        "learning_rate": 1e-3,
        "clip_range": 0.2,
        "use_sde": True,
        "sde_sample_freq": 4,
    },
}
TASKS["LunarLanderContinuous-v3"] = {**TASKS["LunarLander-v3"]}
for _task, _settings in PPO_ZOO_SETTINGS.items():  # one source of the zoo's n_envs
    assert TASKS[_task]["n_envs"] == _settings["envs"], _task


def _schedules(settings: dict) -> dict:
    """The zoo's ``lin_x``: from x at the start to 0 at the end (SB3 passes progress 1 -> 0)."""
    made = {}
    for key, value in settings.items():
        if isinstance(value, tuple) and value[0] == "linear":
            made[key] = lambda progress, start=value[1]: progress * start
        else:
            made[key] = value
    return made


def run_sb3(env_id: str, seed: int, steps: int, eval_every: int, episodes: int) -> dict:
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    torch.set_num_threads(1)
    task = TASKS[env_id]
    eval_env = gym.make(env_id)
    boxed = isinstance(eval_env.action_space, gym.spaces.Box)
    curve: list[tuple[int, float]] = []
    eval_seconds = [0.0]

    def greedy_returns(model) -> float:
        returns = []
        for episode in range(episodes):
            obs, _ = eval_env.reset(seed=seed + 10_000 + episode)
            total, finished = 0.0, False
            while not finished:
                action, _ = model.predict(obs, deterministic=True)
                obs, reward, terminated, truncated, _ = eval_env.step(
                    action if boxed else int(action)
                )
                total += float(reward)
                finished = terminated or truncated
            returns.append(total)
        return statistics.mean(returns)

    class Evaluate(BaseCallback):
        """Each time eval_every steps have passed (all envs' steps), as the bridge does."""

        def _on_step(self) -> bool:
            done = self.num_timesteps
            if done // eval_every > (done - task["n_envs"]) // eval_every or done >= steps:
                started = time.perf_counter()
                curve.append((done, greedy_returns(self.model)))
                eval_seconds[0] += time.perf_counter() - started
            return True

    env = make_vec_env(env_id, n_envs=task["n_envs"], seed=seed)
    model = PPO("MlpPolicy", env, seed=seed, verbose=0, **_schedules(task["sb3"]))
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
    overrides: dict | None = None,
) -> dict:
    async with EngineClient(url, timeout=120) as engine:
        result = await train_gym(
            engine,
            env_id,
            steps=steps,
            seed=seed,
            eval_every=eval_every,
            eval_episodes=episodes,
            agent=f"ppo-{env_id}-{seed}",
            overrides=overrides,
            algorithm="ppo",
        )
    curve = [(p.step, p.mean_return) for p in result.curve]
    return {"curve": curve, "wall": result.training_s, "waited": result.waited_s}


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
        "--learners", nargs="+", choices=["sb3", "engine"], default=["sb3", "engine"]
    )
    add_set_option(
        parser,
        "an engine key on top of the zoo's PPO settings, for ablations (e.g. --set "
        "EntropyCoef=0.01); SB3 is unchanged",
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
                        r = asyncio.run(run_engine(engine.url, *budget, overrides=overrides))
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
                f"\n# {env_id}, {steps} steps, {args.seeds} seeds, {task['n_envs']} envs, "
                f"threshold {task['threshold']:g}{changed}"
            )
            print("learner | seeds reaching | median steps to threshold | final | wall s (medians)")
            walls = {}
            for name in args.learners:
                mine = [row for row in rows if row[0] == name]
                reached = [row[2] for row in mine if row[2] is not None]
                # Seeds that never reach count as past the budget, for the median.
                all_steps = sorted(row[2] if row[2] is not None else steps + 1 for row in mine)
                median_all = statistics.median(all_steps)
                shown = f"{median_all:.0f}" if median_all <= steps else f"> {steps}"
                walls[name] = statistics.median(row[4] for row in mine)
                print(
                    f"{name:<7} | {len(reached)}/{len(mine)} | {shown} | "
                    f"{statistics.median(row[3] for row in mine):.1f} | {walls[name]:.0f}"
                )
            if len(walls) == 2:
                print(f"wall time, engine / SB3 (medians): {walls['engine'] / walls['sb3']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
