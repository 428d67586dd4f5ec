"""Catch, the DeepMind/bsuite game, on a 12 x 12 grid: a Gymnasium environment of raw frames.

A ball starts in a random column of the top row and falls one row a step; a paddle on the
bottom row moves left, stays or moves right (actions 0, 1, 2). When the ball reaches the
bottom row, after 11 steps, the episode ends: +1 if the paddle is under it, -1 if not, and no
reward before. The frame is the whole state (the ball falls straight down), so one frame a
step is enough: no frame stack.

    Catch-v0     a (12, 12, 1) uint8 frame, ball and paddle 255 on 0
    Catch48-v0   the same frame upscaled 4 x 4 to (48, 48, 1), for sending as a PNG
                 (``neurostudio-gym Catch48-v0 --obs-format png``)

What differs from bsuite's ``catch`` (10 rows x 5 columns, a paddle one cell wide, starting in
the middle): the grid is 12 x 12 (issue 26's game) and the paddle three cells wide. A one-cell
paddle on 12 columns would leave a random paddle 1/12 of the balls; three cells keep what a
random paddle catches where bsuite's is (1/5) and where issue 26 measured it: 3/12 = 25%,
exactly, because the paddle always covers 3 of the 12 columns and the ball's column is drawn
apart from its moves (``random_catch_rate`` checks it). The paddle starts in the middle
(columns 4-6) and reaches every column in 11 steps, so a perfect player catches every ball.

The metric is the greedy catch rate: the share of evaluation episodes caught, which is
``catch_rate`` of their mean return.
"""

from typing import Any

import gymnasium as gym
import numpy as np

ROWS = COLUMNS = 12
PADDLE_WIDTH = 3
UPSCALE = 4  # Catch48-v0: 48 x 48, the PNG game
ON = 255
LEFT, STAY, RIGHT = 0, 1, 2
EPISODE_STEPS = ROWS - 1  # the ball falls from the top row to the bottom one
IDS = {"Catch-v0": 1, "Catch48-v0": UPSCALE}  # id: how many pixels a cell is a side


class CatchEnv(gym.Env):
    """Catch on a ROWS x COLUMNS grid; ``scale`` pixels a cell a side in the observation."""

    metadata = {"render_modes": []}

    def __init__(self, scale: int = 1):
        if scale < 1:
            raise ValueError(f"scale {scale} must be >= 1: pixels a cell a side")
        self.scale = scale
        shape = (ROWS * scale, COLUMNS * scale, 1)
        self.observation_space = gym.spaces.Box(0, ON, shape, np.uint8)
        self.action_space = gym.spaces.Discrete(3)
        self._ball_row = self._ball_column = self._paddle = 0

    @property
    def ball(self) -> tuple[int, int]:
        """(row, column) of the ball."""
        return self._ball_row, self._ball_column

    @property
    def paddle(self) -> int:
        """The paddle's leftmost column (it covers PADDLE_WIDTH from there)."""
        return self._paddle

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._ball_row, self._ball_column = 0, int(self.np_random.integers(COLUMNS))
        self._paddle = (COLUMNS - PADDLE_WIDTH) // 2
        return self._frame(), {}

    def step(self, action: Any):
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not 0 (left), 1 (stay) or 2 (right)")
        if self._ball_row >= ROWS - 1:
            raise RuntimeError("the episode ended: call reset() first")
        moved = self._paddle + int(action) - STAY
        self._paddle = min(max(moved, 0), COLUMNS - PADDLE_WIDTH)
        self._ball_row += 1
        terminated = self._ball_row == ROWS - 1
        reward = 0.0
        if terminated:
            caught = self._paddle <= self._ball_column < self._paddle + PADDLE_WIDTH
            reward = 1.0 if caught else -1.0
        return self._frame(), reward, terminated, False, {}

    def _frame(self) -> np.ndarray:
        grid = np.zeros((ROWS, COLUMNS, 1), np.uint8)
        grid[ROWS - 1, self._paddle : self._paddle + PADDLE_WIDTH] = ON
        grid[self._ball_row, self._ball_column] = ON
        if self.scale == 1:
            return grid
        return np.repeat(np.repeat(grid, self.scale, axis=0), self.scale, axis=1)


def register_envs() -> None:
    """Register Catch-v0 and Catch48-v0 with Gymnasium (again is harmless)."""
    for env_id, scale in IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=CatchEnv, kwargs={"scale": scale})


def catch_rate(mean_return: float) -> float:
    """The share of episodes caught, from their mean return (each is +1 or -1)."""
    return (mean_return + 1.0) / 2.0


def random_catch_rate(episodes: int = 10_000, seed: int = 0) -> float:
    """What a paddle moving at random catches: 0.25 (3 of 12 columns), within sampling."""
    env, rng = CatchEnv(), np.random.default_rng(seed)
    caught = 0
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        terminated, reward = False, 0.0
        while not terminated:
            _, reward, terminated, _, _ = env.step(int(rng.integers(3)))
        caught += reward > 0
    return caught / episodes


if __name__ == "__main__":
    print(f"a random paddle catches {random_catch_rate():.1%} of 10,000 balls")
