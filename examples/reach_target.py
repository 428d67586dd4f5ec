"""A game with a continuous action: a cart that must stop on a target, steered by speed.

The cart at x (-1..1) sees [x, target] and sets its speed, a real number in -2..2 (it moves
0.05 of it a step); it earns minus its distance to the target each of 30 steps. A PPO brain
answers each call with ContinuousAction, drawn from its policy, and the game plays it back in
ContinuousActionSelected: no exploration of the game's own.

Start the engine first (`neurostudio-engine`), then: python examples/reach_target.py [URL] [SEED]
"""

import random
import sys

from clients.client import SyncEngineClient

STEPS, SPEED, TOLERANCE = 30, 0.05, 0.05
BRAIN = {
    "algorithm": "ppo",
    "max_actions": 0,  # no discrete action: only the speed
    "continuous_actions": 1,
    "action_low": -2.0,
    "action_high": 2.0,
    "rollout_steps": 512,
    "learning_rate": 0.0003,
    "gamma": 0.9,
    "lockstep": 1,  # this loop is faster than a game: its answers wait for each update
}
url = sys.argv[1] if len(sys.argv) > 1 else "http://127.0.0.1:3000"
rng = random.Random(int(sys.argv[2]) if len(sys.argv) > 2 else None)


def moved(x: float, speed: float) -> float:
    return min(1.0, max(-1.0, x + SPEED * speed))


with SyncEngineClient(url) as engine:
    engine.on_log(lambda log: print(f"[engine {log.level}] {log.message}"))
    for _ in range(400):  # episodes of training
        x, target = rng.uniform(-1, 1), rng.uniform(-1, 1)
        # The episode's first call: nothing done yet, so it stores nothing.
        answer = engine.call_learning_engine(
            agent="Cart", reward=0.0, observations=[x, target], **BRAIN
        )
        for step in range(STEPS):
            [speed] = answer.continuous_action
            x = moved(x, speed)
            answer = engine.call_learning_engine(
                agent="Cart",
                continuous_action_selected=[speed],
                reward=-abs(target - x),
                observations=[x, target],
                truncated=step == STEPS - 1,
                **BRAIN,
            )
    stopped = 0
    for _ in range(20):  # episodes of the policy's means, through Predict: no learning
        x, target = rng.uniform(-1, 1), rng.uniform(-1, 1)
        for _ in range(STEPS):
            x = moved(x, engine.predict([x, target], agent="Cart").continuous_action[0])
        stopped += abs(target - x) < TOLERANCE
    print(f"the cart stopped within {TOLERANCE} of its target in {stopped} of 20 episodes")
