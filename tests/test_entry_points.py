"""Every runnable entry point, run as a user would, on a tiny budget (smoke tests)."""

import re
import subprocess
import sys
from pathlib import Path

import pytest
from harness import free_port

from clients.client import SyncEngineClient
from clients.gym_bridge import BRIDGE_SETTINGS, ZOO_SETTINGS
from clients.match_to_sample import VARIANTS

ROOT = Path(__file__).resolve().parents[1]


def run(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    result = subprocess.run(
        [sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )
    assert result.returncode == 0, result.stdout + result.stderr
    return result


def test_my_game_example_learns_to_open_the_gate(engine_url) -> None:
    out = run("examples/my_game.py", engine_url, "0").stdout  # seed 0: the same game each time
    assert "[engine info] new brain 'Guard'" in out
    earned = int(out.split("the guard earned ")[1].split()[0])
    # Seeds 0 (three runs), 1 and 2 all earned 100 of 100. A guard that has not learned picks
    # at random and earns about 50 (without the example's wait for training: 46, 56 and 45
    # for seeds 0, 1, 2); 90 or more at random has odds below 1e-16.
    assert earned >= 90, out


def test_the_continuous_example_learns_to_stop_the_cart_on_its_target(engine_url) -> None:
    out = run("examples/reach_target.py", engine_url, "0").stdout
    assert "[engine info] new brain 'Cart'" in out and "1 continuous (-2..2)" in out
    stopped = int(out.split("target in ")[1].split()[0])
    # Seed 0 stopped 20 of 20 times. An untrained cart (its policy's means near 0: it barely
    # moves) stops within 0.05 of a random target about 1 time in 20.
    assert stopped >= 16, out


def test_match_to_sample_command_against_a_running_engine(engine_url) -> None:
    out = run(
        "-m",
        "clients.match_to_sample_demo",
        "--url",
        engine_url,
        "--explore",
        "70",
        "--exploit",
        "6",
        "--display",
        "--verbose",
        "--first-seed",
        "7",
    ).stdout
    assert out.count("explore ") >= 70 and out.count("exploit ") >= 6
    assert "round 1: loss" in out  # --verbose prints the loss of every round
    assert "seed 7: explore" in out and "of optimal" in out


def test_match_to_sample_command_with_an_embedded_engine() -> None:
    out = run(
        "-m",
        "clients.match_to_sample_demo",
        "--embedded",
        "--seeds",
        "2",
        "--explore",
        "40",
        "--exploit",
        "4",
    ).stdout
    assert "seed 0:" in out and "seed 1:" in out
    assert "mean exploitation reward rate" in out


def test_match_to_sample_command_says_when_no_engine_is_there() -> None:
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "clients.match_to_sample_demo",
            "--url",
            f"http://127.0.0.1:{free_port()}",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 1
    assert "cannot reach the engine" in result.stdout and "--embedded" in result.stdout


def test_match_to_sample_benchmark_smoke() -> None:
    out = run(
        "benchmarks/match_to_sample.py",
        "--seeds",
        "2",
        "--explore",
        "70",
        "--budgets",
        "40",
        "70",
        "--tabular-seeds",
        "5",
        "--encodings",
        "--set",
        "NSteps=2",
    ).stdout
    assert "# The bar: 70 explorations" in out
    assert "engine defaults, NSteps=2:" in out
    assert "# Success rate against the exploration budget" in out
    # One summary for the bar, two per budget (engine, tabular), 2 x 3 encodings, 2 profiles.
    assert out.count("seeds >= 14/15") == 1 + 2 * 2 + 2 * 3 + 2
    assert "NeuroStudio's learner, its encodings" in out


def test_demonstrations_benchmark_smoke() -> None:
    out = run(
        "benchmarks/demonstrations.py",
        *("--seeds", "1", "--moves", "0", "16", "--budgets", "0", "50"),
        *("--gym", "--episodes", "0", "1", "--gym-steps", "600", "--eval-every", "300"),
        *("--eval-episodes", "1"),
        timeout=400,
    ).stdout
    assert "# match-to-sample: K teacher moves" in out
    rows = [line.split(" | ") for line in out.splitlines() if re.match(r" +\d+ \| ", line)]
    assert [(row[0].strip(), row[1].strip()) for row in rows] == [("0", "-"), ("16", "0/1")]
    assert re.match(r"[01]/1", rows[1][2].strip()) and rows[1][3].strip() in ("50", "> 50")
    assert "# CartPole-v1: expert episodes sent first" in out
    variants = [
        line.split(" | ")[:4] for line in out.splitlines() if line.startswith(("dqn |", "ppo |"))
    ]
    assert variants == [
        ["dqn", "0", "0", "none"],
        ["dqn", "1", "500", "DQfD"],
        ["ppo", "0", "0", "none"],
        ["ppo", "1", "500", "pure BC"],
        ["ppo", "1", "500", "BC, then PPO"],
        ["ppo", "1", "500", "BC + decaying term"],
    ]


def test_match_to_sample_brains_bar_smoke() -> None:
    out = run(
        "benchmarks/match_to_sample.py", "--brains-bar", "A", "B", "--seeds", "1", "--explore", "40"
    ).stdout
    # Every variant under both labels, one brain each, and the count over all of them.
    assert "# The bar at 40 explorations, engine defaults" in out
    [count] = [line for line in out.splitlines() if "brains >= 14/15" in line]
    assert re.match(r"[0-8]/8 brains >= 14/15 \(\d+%\): ", count)
    assert all(f"{v}/{label} " in count for v in VARIANTS for label in "AB")


@pytest.mark.parametrize(
    "script",
    [
        ["benchmarks/worker_choice.py", "--calls", "30", "--repeats", "1"],
        ["benchmarks/answer_latency.py", "--calls", "30", "--repeats", "1", "--port", "PORT"],
        ["benchmarks/load.py", "--games", "1", "3", "--seconds", "0.5", "--port", "PORT"],
    ],
    ids=["worker_choice", "answer_latency", "load"],
)
def test_speed_benchmarks_smoke(script) -> None:
    args = [str(free_port()) if a == "PORT" else a for a in script]
    out = run(*args).stdout
    assert "p50" in out and "p99" in out
    assert len([line for line in out.splitlines() if line.count("|") >= 4]) >= 3


def test_gateway_cost_benchmark_prints_cpu_and_round_trips_beside_the_bare_server() -> None:
    port = str(free_port())
    out = run("benchmarks/gateway_cost.py", "--slices", "1", "--seconds", "0.5", "--port", port)
    rows = [line.split("|") for line in out.stdout.splitlines() if line.count("|") == 6]
    assert "p50 ms" in rows[0][5]
    figures = {(r[0].strip(), r[1].strip()): [float(v) for v in r[2:]] for r in rows[1:]}
    assert len(figures) == 6  # two events x the bare server and the engine's two answers
    for (event, server), (cpu, ratio, calls, p50, p50_ratio) in figures.items():
        assert cpu > 0 and calls > 0 and p50 > 0, (event, server)
        if server == "bare server":
            assert ratio == p50_ratio == 1.0


def test_tabular_baseline_table() -> None:
    out = run("-m", "clients.tabular").stdout
    assert "304" in out and "1200" in out


def test_gym_bridge_command_writes_its_curve(engine_url, tmp_path) -> None:
    out = run(
        "-m",
        "clients.gym_bridge",
        "CartPole-v1",
        "--steps",
        "300",
        "--eval-every",
        "150",
        "--eval-episodes",
        "2",
        "--url",
        engine_url,
        "--out",
        str(tmp_path),
        "--set",
        "NoisyNets=true",
        "--set",
        "Nodes=32",
    )
    assert "CartPole-v1 seed 0: 300 steps" in out.stdout
    assert "300/300 steps" in out.stderr  # the progress bar
    rows = (tmp_path / "CartPole-v1-seed0.csv").read_text().splitlines()
    assert rows[0] == "step,mean_return,std_return,wall_s"
    assert [row.split(",")[0] for row in rows[1:]] == ["150", "300"]
    assert (tmp_path / "CartPole-v1-seed0.png").read_bytes()[:4] == b"\x89PNG"
    engine = SyncEngineClient(engine_url)
    try:
        [brain] = engine.status("gym-CartPole-v1-s0").brains
    finally:
        engine.close()
    # --set lands on top of the zoo's settings, which stay, as do the bridge's own.
    assert brain.hyperparameters.noisy_nets and brain.hyperparameters.nodes == 32
    assert brain.hyperparameters.target_update == ZOO_SETTINGS["CartPole-v1"]["TargetUpdate"]
    assert brain.hyperparameters.n_steps == BRIDGE_SETTINGS["NSteps"] == 3
    assert not brain.hyperparameters.n_step_cut


def test_gym_vs_sb3_benchmark_smoke() -> None:
    out = run(
        "benchmarks/gym_vs_sb3.py",
        "--env",
        "CartPole-v1",
        "--seeds",
        "1",
        "--steps",
        "400",
        "--eval-every",
        "200",
        "--eval-episodes",
        "1",
        "--set",
        "Activation=relu",
    ).stdout
    assert "CartPole-v1 sb3    seed 0" in out and "CartPole-v1 engine seed 0" in out
    assert "# CartPole-v1, 400 steps, 1 seeds, threshold 475, engine Activation=relu" in out


def test_gym_vs_sb3_sends_its_overrides_to_the_engine() -> None:
    # A value the engine refuses shows that --set reaches it.
    args = ["--learners", "engine", "--steps", "10", "--set", "Activation=sigmoid"]
    result = subprocess.run(
        [sys.executable, "benchmarks/gym_vs_sb3.py", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert result.returncode != 0
    assert "Activation" in result.stderr and "sigmoid" in result.stderr


def test_gym_bridge_trains_an_image_task_as_png_frames(engine_url, tmp_path) -> None:
    args = ["MinAtar/Breakout-v1", "--steps", "200", "--eval-every", "100", "--eval-episodes", "1"]
    small = ["--set", "BatchSize=8", "--set", "Epochs=1", "--set", "BufferSize=500"]
    out = run(
        "-m", "clients.gym_bridge", *args, "--url", engine_url, "--out", str(tmp_path),
        "--obs-format", "png", *small,
    )  # fmt: skip
    assert "MinAtar/Breakout-v1 seed 0: 200 steps" in out.stdout
    assert "200/200 steps" in out.stderr
    rows = (tmp_path / "MinAtar-Breakout-v1-seed0.csv").read_text().splitlines()
    assert [row.split(",")[0] for row in rows[1:]] == ["100", "200"]
    engine = SyncEngineClient(engine_url)
    try:
        [brain] = engine.status("gym-MinAtar-Breakout-v1-s0").brains
    finally:
        engine.close()
    # MinAtar's 10 x 10 x 4 booleans, sent as 0/255 PNG planes... as RGBA (4 channels).
    assert brain.observation_frame == [10, 10, 4] and brain.step >= 199


def test_pixels_vs_sb3_smoke() -> None:
    args = ["--seeds", "1", "--steps", "400", "--eval-every", "200", "--eval-episodes", "1"]
    out = run("benchmarks/pixels_vs_sb3.py", *args, "--jobs", "2", timeout=400).stdout
    for task in ("MinAtar/Breakout-v1", "MinAtar/SpaceInvaders-v1"):
        assert f"{task} sb3    seed 0" in out and f"{task} engine seed 0" in out, out


def test_image_decode_benchmark_smoke() -> None:
    out = run("benchmarks/image_decode.py", "--calls", "20", "--parallel-calls", "40").stdout
    assert "PNG" in out and "JPEG" in out and "frombuffer" in out, out


def test_pixels_png_smoke() -> None:
    args = ["--steps", "300", "--calls", "20", "--eval-every", "300", "--eval-episodes", "1"]
    out = run("benchmarks/pixels_png.py", *args, timeout=400).stdout
    assert "call with a png frame (round trip)" in out and "greedy return" in out, out


def test_memory_benchmark_smoke() -> None:
    out = run("benchmarks/memory.py", "--transitions", "400", "--width", "16", "--capacity", "1000")
    assert "the formula gives 155 bytes per transition" in out.stdout
    assert out.stdout.count("learner |") == 4 and out.stdout.count("engine  |") == 4


def test_memory_benchmark_smoke_for_an_image_brain() -> None:
    out = run("benchmarks/memory.py", "--image", "20", "--transitions", "400", "--capacity", "500")
    assert "20 x 20 gray frames, FrameStack 4" in out.stdout
    assert "the formula gives 499 bytes per transition" in out.stdout  # 400 + 8 + 91
    assert out.stdout.count("learner |") == 4 and out.stdout.count("engine  |") == 4


def test_answer_latency_smoke_for_an_image_brain() -> None:
    out = run("benchmarks/answer_latency.py", "--image", "--calls", "20", "--repeats", "1")
    assert "84x84x4" in out.stdout and "84x84x4 CNN, numpy" in out.stdout, out.stdout


def test_levers_benchmark_smoke() -> None:
    out = run("benchmarks/levers.py", "--calls", "50", "--seconds", "0.5", "--only", "inside")
    assert "NumPy snapshot" in out.stdout and "2 x 256 network" in out.stdout


def test_fairness_benchmark_smoke() -> None:
    out = run("benchmarks/fairness.py", "--quick").stdout
    for heading in ("## 1.", "## 2.", "## 3.", "## 4."):
        assert heading in out, out
    assert "exit code 0" in out and "median time from trainer death" in out
    assert len([line for line in out.splitlines() if line.count("|") >= 5]) >= 12


def test_startup_benchmark_smoke() -> None:
    out = run("benchmarks/startup.py", "--runs", "1").stdout
    for row in ("start to 'listening'", "start to a first ReceiveLoss", "SIGTERM to exit"):
        assert f"| {row} |" in out, out
    assert "exit codes after SIGTERM: [0]" in out, out


def test_ipc_benchmark_smoke() -> None:
    out = run("benchmarks/ipc.py", "--messages", "300", "--repeats", "1").stdout
    for end in ("transport", "reader", "connection"):
        assert f"| {end} |" in out, out


def test_trainer_throughput_benchmark_smoke() -> None:
    out = run(
        "benchmarks/trainer_throughput.py",
        *("--cases", "1", "8", "--game", "none", "--slices", "1", "--seconds", "0.2"),
    ).stdout
    for row in ("CartPole, Trainer | 1 |", "defaults (2 x 64, Epochs 10), Trainer | 8 |"):
        [line] = [line for line in out.splitlines() if row in line]
        assert re.search(r"\| \d+\.\d\dx \| none \|$", line), line


def test_checkpoints_benchmark_smoke() -> None:
    out = run(
        "benchmarks/checkpoints.py",
        *("--transitions", "600", "--calls", "50", "--repeats", "1", "--large-mib", "8"),
    ).stdout
    for row in ("| autosave every 1 s |", "| autosave off |"):
        assert row in out, out
    saved = int(re.search(r"SaveBrain: .* buffer ([\d,]+) transitions", out)[1].replace(",", ""))
    resumed = int(re.search(r"after a restart: .* buffer ([\d,]+)", out)[1].replace(",", ""))
    assert saved >= 600 and "exit code 0" in out, out
    # The 50 calls before SIGTERM, which the stop saved, and the first call after the restart.
    assert resumed == saved + 50 + 1, out
    assert "a 8 MiB buffer: written" in out, out


def test_suite_benchmark_smoke() -> None:
    out = run("benchmarks/suite.py", "--quick", timeout=400).stdout
    table = out.split("\n\n")[-1]
    for task in ("cone", "random", "period", "green-moves", "CartPole-v1", "Acrobot-v1"):
        assert task in table, out
    assert "| LunarLander-v3 |" in table and "limit" in table, out
