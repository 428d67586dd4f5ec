"""Train any Gymnasium environment with a discrete or continuous (Box) action space through
the engine.

    neurostudio-gym CartPole-v1 --steps 50000 --seed 0 --embedded

The environment is the game: each step is one CallLearningEngine (keys 1..n are the
environment's actions 0..n-1; a Box's values go as ContinuousAction(Selected) within its
bounds, for Algorithm ppo; observations are sent as lists of numbers, and image
observations, uint8 or boolean arrays of (H, W) or (H, W, C), as one binary frame a step:
``--obs-format raw`` or ``png``, booleans as 0/255), episodes end with
``Done`` (terminated) or ``Truncated`` (time limit), and every ``--eval-every`` steps a few
greedy episodes on a separate copy of the environment are played through ``Predict``. The
learning curve is written as CSV and, where matplotlib is installed, as a PNG plot.
Gymnasium is a dev/benchmark extra (``pip install -e ".[bench]"``), never an engine dependency.
"""

import argparse
import asyncio
import csv
import json
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clients.client import EngineClient, hyperparameter_payload
from clients.embedded import EmbeddedEngine
from protocol.outbound import Prediction

# rl-baselines3-zoo's DQN settings for these tasks, in the engine's keys and units.
# - CartPole's train_freq 256 / gradient_steps 128 is half a gradient step per environment
#   step: ReplayRatio 0.5 with Epochs 1 (a round of one step every other transition). Acrobot's
#   train_freq 4 / gradient_steps -1 is one step per environment step.
# - SB3 syncs its target network every target_update_interval environment steps, but only
#   gradient steps change the network: what shapes learning is how many gradient steps see
#   one target. TargetUpdate counts exactly those (rounds of one step). Acrobot: every 250
#   steps, one gradient step each, so 250. CartPole: 10 is shorter than a 256-step collection,
#   so every burst of 128 gradient steps starts with a fresh target and keeps it: 128.
# - SB3's exploration starts at exploration_initial_eps (1.0) and falls to
#   exploration_final_eps over exploration_fraction of the budget.
# - SB3's DQN always uses the Huber loss and clips gradients to norm 10: so do these settings.
# What differs: SB3 collects train_freq steps, then trains gradient_steps in a burst, where the
# engine trains as transitions arrive, in its own process; SB3 acts at random until
# learning_starts, the engine by its schedule (1.0 falling); and the engine keeps its own
# defaults for the rest (prioritized replay, ELU, the last action as an input), and the bridge
# adds its own choice below.
ZOO_SETTINGS: dict[str, dict[str, Any]] = {
    "CartPole-v1": {
        "LearningRate": 2.3e-3,
        "BatchSize": 64,
        "BufferSize": 100_000,
        "LearningStarts": 1000,
        "Gamma": 0.99,
        "TargetUpdate": 128,
        "Epochs": 1,
        "ReplayRatio": 0.5,
        "LossFunction": "huber",
        "GradClip": 10.0,
        "EpsilonStart": 1.0,
        "EpsilonEnd": 0.04,
        "EpsilonDecaySteps": 8_000,  # exploration_fraction 0.16 of 50k steps
        "Nodes": 256,
        "Layers": 2,
    },
    "Acrobot-v1": {
        "LearningRate": 6.3e-4,
        "BatchSize": 128,
        "BufferSize": 50_000,
        "LearningStarts": 0,
        "Gamma": 0.99,
        "TargetUpdate": 250,
        "Epochs": 1,
        "LossFunction": "huber",
        "GradClip": 10.0,
        "EpsilonStart": 1.0,
        "EpsilonEnd": 0.1,
        "EpsilonDecaySteps": 12_000,  # exploration_fraction 0.12 of 100k steps
        "Nodes": 256,
        "Layers": 2,
    },
}
ZOO_SETTINGS["LunarLander-v3"] = ZOO_SETTINGS["Acrobot-v1"]  # the zoo tunes both alike

# rl-baselines3-zoo's PPO settings (hyperparams/ppo.yml), for Algorithm ppo, with its n_envs
# as the bridge's envs (copies driven as Instances of one brain): RolloutSteps is n_steps x
# n_envs, a rollout of all of them. SB3's MlpPolicy is two 64 x 64 tanh networks and reads
# no last action. The zoo's linear schedules of the learning rate and the clip range (to 0 at
# the budget's end) have no engine key; both stay constant. LearningRateDecay's geometric
# fall, the nearest the engine has, was slower on CartPole (benchmarks/ppo_vs_sb3.py, 5
# seeds: median 25000 steps to 475 with 0.9924 per update, 17504 without; docs/LEARNING.md).
PPO_ZOO_SETTINGS: dict[str, dict[str, Any]] = {
    "CartPole-v1": {
        "envs": 8,
        "RolloutSteps": 32 * 8,
        "MiniBatchSize": 256,
        "GaeLambda": 0.8,
        "Gamma": 0.98,
        "Epochs": 20,
        "EntropyCoef": 0.0,
        "LearningRate": 0.001,
        "ClipRange": 0.2,
    },
    "LunarLander-v3": {
        "envs": 16,
        "RolloutSteps": 1024 * 16,
        "MiniBatchSize": 64,
        "GaeLambda": 0.98,
        "Gamma": 0.999,
        "Epochs": 4,
        "EntropyCoef": 0.01,
        "LearningRate": 3e-4,
    },
    # The zoo's Pendulum also uses gSDE (state-dependent exploration noise), which the
    # engine does not have: its Gaussian's deviations are state-independent, as SB3's default.
    "Pendulum-v1": {
        "envs": 4,
        "RolloutSteps": 1024 * 4,
        "MiniBatchSize": 64,
        "GaeLambda": 0.95,
        "Gamma": 0.9,
        "Epochs": 10,
        "EntropyCoef": 0.0,
        "LearningRate": 1e-3,
        "ClipRange": 0.2,
    },
}
PPO_ZOO_SETTINGS["LunarLanderContinuous-v3"] = PPO_ZOO_SETTINGS["LunarLander-v3"]
PPO_BRIDGE_SETTINGS = {
    "Algorithm": "ppo",
    "Nodes": 64,
    "Layers": 2,
    "Activation": "tanh",
    "ActionEncoding": "none",
}
# What the bridge sends for every task, under the task's own settings. 3-step returns,
# measured by benchmarks/gym_vs_sb3.py (docs/GYM.md, "Against Stable-Baselines3"): CartPole reached
# 475 in half the steps. Not an engine default (docs/LEARNING.md): under a game's
# own random exploration uncut n-step returns value the random policy, and a game that sets
# NSteps gets chains cut where it departs from the engine's answers (NStepCut).
BRIDGE_SETTINGS = {
    "EpsilonStart": 1.0,
    "EpsilonEnd": 0.05,
    "EpsilonDecaySteps": 10_000,
    "NSteps": 3,
    # As measured against SB3: the chain is not cut at the engine's own epsilon-greedy
    # answers (NStepCut is the engine's default for games that explore by themselves).
    "NStepCut": False,
    "DoubleDqn": False,  # SB3's DQN is not Double: the comparison stays like for like
}


# What a game would plausibly send for a control task of its own (issue 13's client): the
# NeuroStudio keys with the task's gamma and sizes, and nothing of the engine's options. Used
# with ClientExploration: the game explores by itself, the engine only answers greedily.
GAME_SETTINGS = {
    "Gamma": 0.99,
    "BufferSize": 50_000,
    "BatchSize": 64,
    "LearningRate": 0.001,
    "Nodes": 128,
    "Layers": 2,
    "Epochs": 1,
}


# What a game would plausibly send a PPO brain for a control task of its own: the algorithm,
# its task's gamma and network, nothing else (the engine's PPO defaults do the rest). It
# plays the answers, which are drawn from the policy: no exploration of its own.
PPO_GAME_SETTINGS = {"Algorithm": "ppo", "Gamma": 0.99, "Nodes": 64, "Layers": 2}


@dataclass(frozen=True)
class ClientExploration:
    """Epsilon-greedy on the game's side: a random action with probability epsilon, which
    falls linearly from ``start`` to ``end`` over the first ``steps`` steps; else the
    engine's answer. The engine is told only what was done (``ActionSelected``)."""

    start: float = 1.0
    end: float = 0.05
    steps: int = 10_000

    def epsilon(self, step: int) -> float:
        return self.start + (self.end - self.start) * min(1.0, step / self.steps)


@dataclass(frozen=True)
class EvalPoint:
    step: int
    mean_return: float
    std_return: float
    wall_s: float


@dataclass
class GymResult:
    env_id: str
    seed: int
    steps: int
    curve: list[EvalPoint] = field(default_factory=list)
    wall_s: float = 0.0
    eval_s: float = 0.0
    episodes: int = 0
    waited_s: float = 0.0  # what the engine's Lockstep held its answers for, in all
    answers_behind: int = 0  # answers Lockstep let go before training caught up

    @property
    def training_s(self) -> float:
        """Wall time less the greedy evaluations."""
        return self.wall_s - self.eval_s

    def first_step_reaching(self, threshold: float) -> int | None:
        return next((p.step for p in self.curve if p.mean_return >= threshold), None)

    @property
    def final_return(self) -> float:
        return self.curve[-1].mean_return if self.curve else float("nan")


def make_env(env_id: str) -> Any:
    """``gym.make``, with MinAtar's, the Arcade Learning Environment's or our Catch's ids
    registered first (each registers its Gymnasium ids only when asked)."""
    import gymnasium as gym

    if env_id not in gym.registry:
        if env_id.startswith("Catch"):
            from clients.catch import register_envs

            register_envs()
        elif env_id.startswith("MinAtar/"):
            from minatar.gym import register_envs

            register_envs()
        elif env_id.startswith("ALE/"):
            import ale_py

            gym.register_envs(ale_py)
    return gym.make(env_id)


def is_image_space(space: Any) -> bool:
    """An observation space of frames: uint8 or boolean, (H, W) or (H, W, C)."""
    shape, dtype = getattr(space, "shape", None), getattr(space, "dtype", None)
    return shape is not None and len(shape) in (2, 3) and dtype in (np.uint8, np.bool_)


def _observation(obs: Any) -> list[float] | np.ndarray:
    """What the engine is sent: an image as a uint8 frame (booleans as 0 and 255, so that the
    engine's scaling of pixels by 1/255 gives 0 and 1), anything else as its numbers."""
    array = np.asarray(obs)
    if array.ndim in (2, 3) and array.dtype == np.bool_:
        return array.astype(np.uint8) * 255
    if array.ndim in (2, 3) and array.dtype == np.uint8:
        return array
    return array.astype(np.float64).reshape(-1).tolist()


@dataclass(frozen=True)
class ActionKind:
    """How the bridge speaks an environment's action space: a Discrete space as keys
    1..MaxActions, a Box as ContinuousActions within its bounds (protocol 1.2)."""

    discrete: int  # MaxActions; 0 for a Box
    low: tuple[float, ...] = ()
    high: tuple[float, ...] = ()

    @classmethod
    def of(cls, space: Any, env_id: str) -> "ActionKind":
        import gymnasium as gym

        if isinstance(space, gym.spaces.Discrete):
            return cls(int(space.n))
        if isinstance(space, gym.spaces.Box) and len(space.shape) == 1:
            if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
                raise ValueError(f"{env_id}'s Box action space is unbounded: it needs bounds")
            return cls(0, tuple(map(float, space.low)), tuple(map(float, space.high)))
        raise ValueError(
            f"{env_id} has a {space} action space: the bridge takes Discrete and 1-D Box spaces"
        )

    @property
    def keys(self) -> dict[str, Any]:
        """The hyperparameter keys that give the brain this action space."""
        if self.discrete:
            return {"MaxActions": self.discrete}
        return {
            "MaxActions": 0,
            "ContinuousActions": len(self.low),
            "ActionLow": list(self.low),
            "ActionHigh": list(self.high),
        }

    def random(self, rng: np.random.Generator) -> int | list[float]:
        if self.discrete:
            return int(rng.integers(1, self.discrete + 1))
        return rng.uniform(self.low, self.high).tolist()

    def answered(self, prediction: Prediction) -> int | list[float]:
        return prediction.action if self.discrete else prediction.continuous_action

    def for_env(self, action: int | list[float]) -> Any:
        if self.discrete:
            return action - 1
        return np.asarray(action, np.float32)

    def played(self, action: int | list[float]) -> dict[str, Any]:
        """The call's keys that say what was played."""
        if self.discrete:
            return {"action_selected": action}
        return {"continuous_action_selected": action}

    def last(self, action: int | list[float]) -> int:
        """The LastAction that ``action`` makes: none for continuous ones."""
        return action if self.discrete else 0


@dataclass
class _EnvSlot:
    """One copy of the environment and where its episode stands."""

    env: Any
    instance: str | None  # its Instance; None: the connection's own
    action: int | list[float]  # the action it takes next
    obs: Any = None
    last_action: int = 0
    episode_start: bool = True


async def evaluate(
    engine: EngineClient,
    env: Any,
    agent: str,
    episodes: int,
    seed: int,
    obs_format: str | None = None,
) -> list:
    """Greedy episodes through Predict (no learning, no exploration). An image brain's
    frames are stacked by the engine for this connection, afresh at each LastAction 0."""
    kind = ActionKind.of(env.action_space, str(env.spec.id if env.spec else env))
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        last_action, total, finished = 0, 0.0, False
        while not finished:
            prediction = await engine.predict(
                _observation(obs), agent=agent, last_action=last_action, obs_format=obs_format
            )
            action = kind.answered(prediction)
            obs, reward, terminated, truncated, _ = env.step(kind.for_env(action))
            total += float(reward)
            last_action = kind.last(action)
            finished = terminated or truncated
        returns.append(total)
    return returns


async def train_gym(
    engine: EngineClient,
    env_id: str,
    *,
    steps: int,
    seed: int = 0,
    eval_every: int = 5_000,
    eval_episodes: int = 5,
    settings: dict[str, Any] | None = None,
    overrides: dict[str, Any] | None = None,
    agent: str | None = None,
    lockstep: bool = True,
    lag: int = 0,
    progress: Callable[[int, GymResult], None] | None = None,
    client_exploration: ClientExploration | None = None,
    obs_format: str | None = None,
    envs: int | None = None,
    algorithm: str = "dqn",
    as_game: bool = False,
    demonstrations: Path | None = None,
    stop_at: float | None = None,
) -> GymResult:
    """Train ``env_id`` for ``steps`` environment steps; evaluate greedily along the way.
    ``envs`` copies of it step together, each an Instance of the one brain (steps count all
    of theirs; None: the zoo's n_envs for a PPO task, else 1). ``algorithm`` ``ppo``: the
    zoo's PPO settings (PPO_ZOO_SETTINGS) instead of its DQN ones.

    The engine's keys are the bridge's, then ``settings`` (by default the zoo's for
    ``env_id``), then ``overrides`` on top of them. With ``client_exploration`` the client
    plays as a game would instead: it explores by itself and sends ``settings`` (by default
    GAME_SETTINGS) and ``overrides`` only; ``as_game`` sends only those too, and plays the
    engine's answers (a PPO brain's way: PPO_GAME_SETTINGS). An image environment's frames
    go one a step, ``obs_format`` ``raw`` (the default) or ``png``, the previous one only
    where an episode starts (the engine stacks them: protocol 1.1). ``demonstrations``: a
    demonstration file (``clients/demonstrations.py``) the brain is taught first, under
    the same keys; its steps do not count in ``steps``. ``stop_at``: training ends at the
    first evaluation whose mean return reaches it.
    """
    if algorithm == "ppo" and client_exploration is not None:
        raise ValueError(
            "a PPO brain learns from the actions it proposes, drawn from its policy: the "
            "client's own exploration (ClientExploration) is for a DQN brain"
        )
    if algorithm == "ppo":
        zoo = dict(PPO_ZOO_SETTINGS.get(env_id, {}))
        zoo_envs = zoo.pop("envs", 1)  # the zoo's n_envs, not an engine key
        envs, bridge = envs or zoo_envs, PPO_BRIDGE_SETTINGS
    else:
        zoo, bridge, envs = ZOO_SETTINGS.get(env_id, {}), BRIDGE_SETTINGS, envs or 1
    if envs < 1:
        raise ValueError(f"envs is {envs}: at least 1 copy of the environment")
    env, eval_env = make_env(env_id), make_env(env_id)
    kind = ActionKind.of(env.action_space, env_id)
    if not kind.discrete and algorithm != "ppo":
        raise ValueError(
            f"{env_id} has continuous actions ({env.action_space}): a DQN brain learns "
            "discrete ones only; use algorithm ppo (--algorithm ppo)"
        )
    agent = agent or f"gym-{env_id.replace('/', '-')}-s{seed}"  # agent names have no slash
    if as_game or client_exploration is not None:
        keys = dict(settings or (PPO_GAME_SETTINGS if algorithm == "ppo" else GAME_SETTINGS))
    else:
        keys = {**bridge, **(settings or zoo)}
    hp = hyperparameter_payload({**keys, **(overrides or {})}, **kind.keys)
    rng = np.random.default_rng(seed)
    if demonstrations is not None:
        await engine.send_demonstrations(demonstrations, agent=agent, hyperparameters=hp)

    def explored(step: int) -> int | None:
        """The game's own random action, when its epsilon says so (None: the engine's)."""
        if client_exploration and rng.random() < client_exploration.epsilon(step):
            return kind.random(rng)
        return None

    images = is_image_space(env.observation_space)
    result = GymResult(env_id, seed, steps)
    started = time.perf_counter()
    # N copies of the environment are N NPCs of one brain (protocol 1.2 Instance), as SB3's
    # n_envs; one copy names none, and is this connection's own.
    slots = [
        _EnvSlot(
            env if i == 0 else make_env(env_id),
            None if envs == 1 else f"env-{i}",
            kind.random(rng),
        )
        for i in range(envs)
    ]
    for i, slot in enumerate(slots):
        slot.obs, _ = slot.env.reset(seed=seed + i)

    async def advance(slot: _EnvSlot, step: int):
        """One step of one copy: sent, answered, and its next action chosen."""
        new_obs, reward, terminated, truncated, _ = slot.env.step(kind.for_env(slot.action))
        prediction = await engine.call_learning_engine(
            agent=agent,
            instance=slot.instance,
            last_action=slot.last_action,
            **kind.played(slot.action),
            reward=float(reward),
            done=bool(terminated),
            truncated=bool(truncated),
            observations=_observation(new_obs),
            # Frames go once: the engine remembers the last one within an episode.
            previous_observations=(
                _observation(slot.obs) if slot.episode_start or not images else None
            ),
            obs_format=obs_format if images else None,
            hyperparameters=hp,
        )
        slot.episode_start = False
        result.waited_s += prediction.waited_ms / 1000
        result.answers_behind += prediction.training_behind
        if terminated or truncated:
            result.episodes += 1
            slot.obs, _ = slot.env.reset()
            slot.last_action, slot.episode_start = 0, True
            # The first action of an episode: the engine's greedy choice for the start state
            # (its exploration schedule applies to CallLearningEngine answers, every step after).
            slot.action = explored(step) or kind.answered(
                await engine.predict(
                    _observation(slot.obs),
                    agent=agent,
                    instance=slot.instance,
                    obs_format=obs_format,
                )
            )
        else:
            slot.obs, slot.last_action = new_obs, kind.last(slot.action)
            slot.action = explored(step) or kind.answered(prediction)
        return prediction

    step = 0
    while step < steps:
        ticking = slots[: steps - step]  # the budget's last tick may step fewer copies
        predictions = await asyncio.gather(
            *(advance(slot, step + i + 1) for i, slot in enumerate(ticking))
        )
        before, step = step, step + len(ticking)
        if lockstep:  # until the rounds every answer of the tick saw pending are done
            newest = max(predictions, key=lambda p: p.model_version + p.pending_rounds)
            await engine.wait_for_training(newest, lag=lag)
        if step // eval_every > before // eval_every or step == steps:
            eval_started = time.perf_counter()
            returns = await evaluate(
                engine, eval_env, agent, eval_episodes, seed + 10_000, obs_format
            )
            result.eval_s += time.perf_counter() - eval_started
            std = statistics.pstdev(returns) if len(returns) > 1 else 0.0
            wall = time.perf_counter() - started
            result.curve.append(EvalPoint(step, statistics.mean(returns), std, wall))
            if stop_at is not None and result.curve[-1].mean_return >= stop_at:
                result.steps = step
                break
        if progress:
            progress(step, result)
    for slot in slots[1:]:
        slot.env.close()
    result.wall_s = time.perf_counter() - started
    env.close()
    eval_env.close()
    return result


def write_curve(result: GymResult, csv_path: Path, png_path: Path | None) -> list[Path]:
    """The learning curve as CSV, and as a PNG where matplotlib is installed."""
    written = [csv_path]
    with csv_path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["step", "mean_return", "std_return", "wall_s"])
        for p in result.curve:
            writer.writerow(
                [p.step, f"{p.mean_return:.3f}", f"{p.std_return:.3f}", f"{p.wall_s:.2f}"]
            )
    if png_path is not None:
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            print("matplotlib is not installed: no PNG written", file=sys.stderr)
            return written
        steps = [p.step for p in result.curve]
        means = np.array([p.mean_return for p in result.curve])
        stds = np.array([p.std_return for p in result.curve])
        figure, axes = plt.subplots(figsize=(7, 4))
        axes.plot(steps, means, marker="o")
        axes.fill_between(steps, means - stds, means + stds, alpha=0.2)
        axes.set_xlabel("environment steps")
        axes.set_ylabel("greedy evaluation return")
        axes.set_title(f"{result.env_id}, seed {result.seed}, through neurostudio-engine")
        axes.grid(alpha=0.3)
        figure.tight_layout()
        figure.savefig(png_path, dpi=100)
        plt.close(figure)
        written.append(png_path)
    return written


def progress_bar(total: int, out=sys.stderr) -> Callable[[int, GymResult], None]:
    """A one-line terminal progress bar: steps done, last evaluation, time."""
    started = time.perf_counter()

    def show(step: int, result: GymResult) -> None:
        if step % 200 and step != total:
            return
        done = int(30 * step / total)
        last = f"{result.curve[-1].mean_return:8.1f}" if result.curve else "       -"
        elapsed = time.perf_counter() - started
        out.write(
            f"\r[{'#' * done}{'.' * (30 - done)}] {step}/{total} steps, "
            f"last eval {last}, {elapsed:5.0f} s"
        )
        if step == total:
            out.write("\n")
        out.flush()

    return show


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="neurostudio-gym",
        description="Train a Gymnasium environment (discrete or Box actions) through the engine.",
    )
    parser.add_argument(
        "env_id",
        help="e.g. CartPole-v1, LunarLander-v3, or an image task: Catch-v0 (12 x 12 frames), "
        "Catch48-v0 (48 x 48, for --obs-format png), MinAtar/Breakout-v1 (pip install "
        "minatar), ALE/Breakout-v5 (pip install ale-py)",
    )
    parser.add_argument("--steps", type=int, default=50_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-every", type=int, default=5_000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--url", default="http://127.0.0.1:3000", help="a running engine")
    where.add_argument("--embedded", action="store_true", help="start an engine of our own")
    parser.add_argument("--out", type=Path, default=Path("."), help="folder for CSV and PNG")
    parser.add_argument("--no-lockstep", action="store_true", help="do not wait for training")
    parser.add_argument(
        "--lag",
        type=int,
        default=0,
        help="rounds training may fall behind the environment (0: strict lockstep; a few let "
        "steps and training overlap, for less wall time)",
    )
    parser.add_argument(
        "--envs",
        type=int,
        default=None,
        help="copies of the environment that step together, each an NPC (Instance) of the "
        "one brain, as SB3's n_envs; --steps counts the steps of all of them (default: the "
        "zoo's n_envs with --algorithm ppo, else 1)",
    )
    parser.add_argument(
        "--algorithm",
        choices=["dqn", "ppo"],
        default="dqn",
        help="the brain's Algorithm, with the zoo's settings for it",
    )
    parser.add_argument(
        "--demonstrations",
        type=Path,
        metavar="FILE",
        help="a demonstration file (from --record, or a game's recording) the brain is taught "
        "before it trains",
    )
    parser.add_argument(
        "--record",
        type=Path,
        metavar="FILE",
        help="no training: the task's scripted expert (CartPole-v1, LunarLander-v3) plays "
        "--record-episodes episodes into this demonstration file",
    )
    parser.add_argument("--record-episodes", type=int, default=20, metavar="N")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--obs-format",
        choices=["raw", "png"],
        default=None,
        help="how an image task's frames are sent (default raw: their uint8 bytes)",
    )
    add_set_option(
        parser,
        "an engine key on top of the bridge's and the zoo's settings, e.g. --set "
        "NoisyNets=true --set NSteps=1 (VALUE is JSON; repeat for more keys)",
    )
    return parser


def add_set_option(parser: argparse.ArgumentParser, help: str) -> None:
    """``--set KEY=VALUE`` (repeatable), collected as ``args.overrides``."""
    parser.add_argument(
        "--set",
        dest="overrides",
        metavar="KEY=VALUE",
        action="append",
        type=key_value,
        default=[],
        help=help,
    )


def key_value(text: str) -> tuple[str, Any]:
    """``--set KEY=VALUE``: VALUE as JSON, or as the bare word it is."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"{text!r} is not KEY=VALUE")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value  # a bare word, e.g. LossFunction=huber


async def _run(url: str, args: argparse.Namespace) -> GymResult:
    async with EngineClient(url, timeout=120) as engine:
        return await train_gym(
            engine,
            args.env_id,
            steps=args.steps,
            seed=args.seed,
            eval_every=args.eval_every,
            eval_episodes=args.eval_episodes,
            lockstep=not args.no_lockstep,
            lag=args.lag,
            overrides=dict(args.overrides),
            progress=None if args.quiet else progress_bar(args.steps),
            obs_format=args.obs_format,
            envs=args.envs,
            algorithm=args.algorithm,
            demonstrations=args.demonstrations,
        )


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.record is not None:
        from clients.experts import record_expert

        try:
            returns = record_expert(args.env_id, args.record, args.record_episodes, args.seed)
        except ValueError as error:
            print(error, file=sys.stderr)
            return 2
        print(
            f"{args.env_id}: {len(returns)} expert episodes (returns {min(returns):.0f}.."
            f"{max(returns):.0f}) added to {args.record}"
        )
        return 0
    if args.embedded:
        with EmbeddedEngine() as engine:
            result = asyncio.run(_run(engine.url, args))
    else:
        result = asyncio.run(_run(args.url, args))
    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.out / f"{args.env_id.replace('/', '-')}-seed{args.seed}"
    written = write_curve(result, stem.with_suffix(".csv"), stem.with_suffix(".png"))
    print(
        f"{args.env_id} seed {args.seed}: {result.steps} steps, {result.episodes} episodes, "
        f"final greedy return {result.final_return:.1f}, {result.wall_s:.0f} s; "
        f"wrote {', '.join(str(p) for p in written)}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
