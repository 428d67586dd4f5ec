"""Scripted experts that play Gymnasium tasks well, for demonstration files.

    neurostudio-gym CartPole-v1 --record cartpole.jsonl --record-episodes 20

Each plays from the environment's observation alone, so its episodes are demonstrations a
brain can imitate; none is learnt. They stand in for a person at the keyboard, for
benchmarks (benchmarks/demonstrations.py) and for trying the feature.
"""

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from clients.demonstrations import DemonstrationWriter

Expert = Callable[[Any, np.ndarray], Any]  # (env, observation) -> the env's action


def cartpole(env: Any, obs: np.ndarray) -> int:
    """Push the cart under the pole: towards where the pole leans and is falling (500 of 500
    on seeds 0-9)."""
    return int(obs[2] + 0.1 * obs[3] > 0)


def lunar_lander(env: Any, obs: np.ndarray) -> int:
    """Gymnasium's own heuristic lander (about 250 points a landing)."""
    from gymnasium.envs.box2d.lunar_lander import heuristic

    return int(heuristic(env.unwrapped, obs))


EXPERTS: dict[str, Expert] = {"CartPole-v1": cartpole, "LunarLander-v3": lunar_lander}


def record_expert(
    env_id: str, path: str | Path, episodes: int, seed: int = 0, expert: Expert | None = None
) -> list[float]:
    """Play ``episodes`` episodes of ``env_id`` with its expert (``EXPERTS``, or ``expert``)
    and write every step into the demonstration file ``path``, as the bridge would send it.
    Returns each episode's return."""
    from clients.gym_bridge import ActionKind, _observation, make_env

    play = expert or EXPERTS.get(env_id)
    if play is None:
        raise ValueError(f"no scripted expert for {env_id}: there are for {sorted(EXPERTS)}")
    env = make_env(env_id)
    kind = ActionKind.of(env.action_space, env_id)
    returns = []
    with DemonstrationWriter(path, hyperparameters=kind.keys) as writer:
        for episode in range(episodes):
            obs, _ = env.reset(seed=seed + episode)
            last_action, total, finished = 0, 0.0, False
            while not finished:
                action = play(env, obs)
                new_obs, reward, terminated, truncated, _ = env.step(action)
                played = int(action) + 1 if kind.discrete else [float(v) for v in action]
                writer.write(
                    {
                        "LastAction": last_action,
                        **(
                            {"ActionSelected": played}
                            if kind.discrete
                            else {"ContinuousActionSelected": played}
                        ),
                        "Reward": float(reward),
                        "Done": bool(terminated),
                        "Truncated": bool(truncated),
                        "Observations": _observation(new_obs),
                        "PreviousObservations": _observation(obs),
                    }
                )
                obs, last_action = new_obs, kind.last(played)
                total += float(reward)
                finished = terminated or truncated
            returns.append(total)
    env.close()
    return returns
