"""The 12 x 12 catch game (clients/catch.py): its rules without an engine, the PNG variant as
the engine decodes it, and a Catch brain driven through a real engine by the Gym bridge."""

import numpy as np
import pytest
from harness import unique_agent

from clients.catch import (
    COLUMNS,
    EPISODE_STEPS,
    LEFT,
    PADDLE_WIDTH,
    RIGHT,
    ROWS,
    STAY,
    UPSCALE,
    CatchEnv,
    catch_rate,
    random_catch_rate,
)
from clients.client import EngineClient, image_payload
from clients.gym_bridge import ClientExploration, _observation, is_image_space, make_env, train_gym
from protocol.inbound import ObsFormat
from protocol.limits import Limits
from server.brains.images import Preprocessing, decode


def ball_and_paddle(frame: np.ndarray) -> tuple[tuple[int, int], list[int]]:
    """What a player sees in a 12 x 12 frame: the ball's (row, column) above the bottom row,
    and the columns the paddle lights on it."""
    lit = frame[:, :, 0] == 255
    [rows, columns] = np.nonzero(lit[: ROWS - 1])
    assert len(rows) == 1, "one ball above the bottom row"
    return (int(rows[0]), int(columns[0])), [int(c) for c in np.nonzero(lit[ROWS - 1])[0]]


def reset_with_ball_in(env: CatchEnv, column: int) -> np.ndarray:
    """The first frame of the first seed whose ball starts in ``column``."""
    for seed in range(1_000):
        frame, _ = env.reset(seed=seed)
        if env.ball[1] == column:
            return frame
    raise AssertionError(f"no seed below 1000 starts the ball in column {column}")


def play(env: CatchEnv, frame: np.ndarray, policy) -> tuple[list[float], list[np.ndarray]]:
    """The rest of an episode from ``frame``: the rewards and the frames after each step."""
    rewards, frames, terminated = [], [], False
    while not terminated:
        frame, reward, terminated, truncated, _ = env.step(policy(frame))
        assert not truncated
        rewards.append(reward)
        frames.append(frame)
    return rewards, frames


def toward_the_ball(frame: np.ndarray) -> int:
    """The perfect player: keep the paddle's middle under the ball's column."""
    (_, column), paddle = ball_and_paddle(frame)
    middle = paddle[PADDLE_WIDTH // 2]
    return LEFT if column < middle else RIGHT if column > middle else STAY


def test_a_frame_shows_the_ball_in_the_top_row_and_the_paddle_in_the_middle() -> None:
    env = CatchEnv()
    frame, _ = env.reset(seed=4)
    assert frame.shape == (12, 12, 1) and frame.dtype == np.uint8
    assert env.observation_space.contains(frame) and is_image_space(env.observation_space)
    (row, column), paddle = ball_and_paddle(frame)
    assert row == 0 and column == env.ball[1]
    assert paddle == [4, 5, 6] and int(frame.sum()) == 4 * 255  # ball and paddle, nothing else
    assert env.action_space.n == 3


@pytest.mark.parametrize("column", range(COLUMNS))
def test_every_ball_is_caught_by_the_perfect_player_in_eleven_steps(column) -> None:
    env = CatchEnv()
    rewards, _ = play(env, reset_with_ball_in(env, column), toward_the_ball)
    assert len(rewards) == EPISODE_STEPS == 11
    assert rewards == [0.0] * 10 + [1.0]
    assert env.ball == (ROWS - 1, column) and env.paddle <= column < env.paddle + PADDLE_WIDTH


def test_a_miss_costs_one_and_the_ball_falls_a_row_a_step() -> None:
    env = CatchEnv()
    # Away from the ball, to the right wall.
    rewards, frames = play(env, reset_with_ball_in(env, 0), lambda frame: RIGHT)
    assert rewards == [0.0] * 10 + [-1.0]
    assert [ball_and_paddle(f)[0][0] for f in frames[:-1]] == list(range(1, ROWS - 1))
    assert env.paddle == COLUMNS - PADDLE_WIDTH  # stopped at the wall, still on the grid
    with pytest.raises(RuntimeError, match="reset"):
        env.step(STAY)


def test_the_paddle_stops_at_the_left_wall_and_bad_actions_are_refused() -> None:
    env = CatchEnv()
    env.reset(seed=1)
    for _ in range(6):
        env.step(LEFT)
    assert env.paddle == 0
    with pytest.raises(ValueError, match="0 \\(left\\), 1 \\(stay\\) or 2 \\(right\\)"):
        env.step(3)


def test_a_random_paddle_catches_a_quarter_of_the_balls() -> None:
    # 3 of 12 columns: sampling error over 4,000 balls is about 0.7 points.
    assert random_catch_rate(4_000, seed=0) == pytest.approx(0.25, abs=0.025)
    assert catch_rate(-1.0) == 0.0 and catch_rate(0.6) == pytest.approx(0.8)


def test_the_png_variant_is_the_raw_frame_upscaled_as_the_engine_decodes_it() -> None:
    raw, big = make_env("Catch-v0"), make_env("Catch48-v0")
    raw_frame, _ = raw.reset(seed=7)
    big_frame, _ = big.reset(seed=7)
    for action in (LEFT, LEFT, STAY, RIGHT):
        raw_frame, *_ = raw.step(action)
        big_frame, *_ = big.step(action)
    assert big_frame.shape == (48, 48, 1) and big_frame.dtype == np.uint8
    upscaled = np.repeat(np.repeat(raw_frame, UPSCALE, axis=0), UPSCALE, axis=1)
    assert np.array_equal(big_frame, upscaled)
    # What the bridge sends with --obs-format png, decoded by the engine (channels first).
    sent, shape = image_payload(_observation(big_frame), "png")
    assert sent[:4] == b"\x89PNG" and shape == [48, 48, 1]
    seen = decode(sent, "Observations", ObsFormat.PNG, None, Preprocessing(None, False), Limits())
    assert np.array_equal(seen, upscaled.transpose(2, 0, 1))


@pytest.mark.parametrize("env_id, obs_format", [("Catch-v0", "raw"), ("Catch48-v0", "png")])
async def test_the_bridge_drives_a_catch_brain_through_the_engine(
    client: EngineClient, env_id: str, obs_format: str
) -> None:
    agent = unique_agent("catch")
    small = {"BatchSize": 8, "BufferSize": 500, "Nodes": 32, "Layers": 1, "Epochs": 1}
    result = await train_gym(
        client,
        env_id,
        steps=220,
        eval_every=110,
        eval_episodes=3,
        overrides={**small, "Lockstep": 2},
        agent=agent,
        lockstep=False,
        client_exploration=ClientExploration(steps=100),
        obs_format=obs_format,
    )
    assert result.episodes == 220 // EPISODE_STEPS
    assert [p.step for p in result.curve] == [110, 220]
    assert all(-1.0 <= p.mean_return <= 1.0 for p in result.curve), result.curve
    [brain] = (await client.status(agent)).brains
    side = 12 if obs_format == "raw" else 48
    # A transition a step (an episode's first frame goes as its PreviousObservations), trained.
    assert brain.observation_frame == [side, side, 1] and brain.step == 220
    assert brain.model_version > 0 and brain.training and brain.problem is None
    assert brain.hyperparameters.lockstep == 2


async def test_the_bridge_drives_copies_of_an_env_as_instances_of_one_brain(
    client: EngineClient,
) -> None:
    agent = unique_agent("catch-envs")
    small = {"BatchSize": 8, "BufferSize": 500, "Nodes": 32, "Layers": 1, "Epochs": 1}
    steps = 100  # 34, 33 and 33 steps of the three copies: 3 episodes each
    result = await train_gym(
        client,
        "Catch-v0",
        steps=steps,
        eval_every=50,
        eval_episodes=1,
        overrides=small,
        agent=agent,
        lockstep=False,
        client_exploration=ClientExploration(steps=50),
        envs=3,
    )
    assert result.episodes == 3 * (33 // EPISODE_STEPS)
    assert [p.step for p in result.curve] == [51, 100]  # the tick that passes each 50
    [brain] = (await client.status(agent)).brains
    # Every step a transition (each copy's episodes start with a PreviousObservations), from
    # three NPCs the brain keeps apart (tests/test_instances.py: that their frames do not mix).
    assert brain.step == steps and brain.instances == 3
