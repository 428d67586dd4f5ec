"""My own game, in about 40 lines: a guard who should open the gate when the bell rings.

Start the engine first (`neurostudio-engine`), then: python examples/my_game.py [URL] [SEED]
"""

import random
import sys

from clients.client import SyncEngineClient

WAIT, OPEN_GATE = 1, 2  # action keys 1..MaxActions
url = sys.argv[1] if len(sys.argv) > 1 else "http://127.0.0.1:3000"
rng = random.Random(int(sys.argv[2]) if len(sys.argv) > 2 else None)  # a seed: the same game

with SyncEngineClient(url) as engine:
    engine.on_log(lambda log: print(f"[engine {log.level}] {log.message}"))
    bell, last_action, rewards, prediction = "0", 0, 0, None
    for step in range(400):
        exploring = step < 300  # random actions first, then the engine's choice
        action = rng.choice([WAIT, OPEN_GATE]) if exploring else prediction.action
        reward = 1.0 if (action == OPEN_GATE) == (bell == "1") else 0.0
        rewards += reward if not exploring else 0
        new_bell = rng.choice("01")
        prediction = engine.call_learning_engine(
            agent="Guard",
            last_action=last_action,
            action_selected=action,
            reward=reward,
            observations=new_bell,
            previous_observations=bell,
            max_actions=2,
            gamma=0.0,
            batch_size=16,
            buffer_size=1000,
        )
        # A game at 60 frames a second gives training time between calls; this loop is faster,
        # so it waits for each call's round ("lockstep") and learns as the game would.
        engine.wait_for_training(prediction, timeout=60)
        bell, last_action = new_bell, action
    print(f"the guard earned {rewards:.0f} of 100 possible rewards after learning")
