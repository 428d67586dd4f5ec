"""The learner service on Ray (``--ray``): a Ray cluster of this machine that the tests start
in their own process, real engines joined to it, real clients. Skipped where Ray is not
installed (an optional part of the engine: ``pip install ".[ray]"``); the engine without
``--ray`` needs none of it."""

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from harness import Recorder, run_cli, steady, stop_engine, transition, unique_agent

from benchmarks import scale_out
from clients.embedded import EmbeddedEngine
from server.service.cluster import TOTALS_S, takes_connections

ray = pytest.importorskip("ray")

# A named NPC: its remembered observation outlives connections, restarts and gateways.
SMALL = {"BatchSize": 4, "Epochs": 1, "Instance": "Hero"}
LEARNER_S = 120.0  # a learner actor imports torch and warms up: seconds on a busy machine


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def ray_head():
    """A Ray cluster of this machine for the module's tests, this process its driver, with an
    auth token of its own (Ray 2.61's token authentication): ``ray_head.flags`` join it."""
    with scale_out.ray_head() as head:
        yield head


@pytest.fixture
def engines(ray_head, tmp_path):
    """``engines(*flags)``: an engine joined to the test cluster (its own cluster name unless
    the flags give one), on this test's state folder; each stopped when the test ends (but
    one the test killed), and the learner actors of their cluster names, which outlive the
    engines, ended."""
    made: list[EmbeddedEngine] = []
    name = f"t{os.getpid()}-{len(os.listdir(tmp_path))}-{unique_agent('c')[-8:]}"

    def start(*flags: str) -> EmbeddedEngine:
        chosen = () if "--cluster-name" in flags else ("--cluster-name", name)
        args = [*ray_head.flags, *chosen, "--state-dir", str(tmp_path), *flags]
        engine = EmbeddedEngine(args, timeout=LEARNER_S)
        engine.start()
        made.append(engine)
        return engine

    yield start
    # Every engine is stopped before any is judged: one that failed must not leave the
    # others running (on a cluster this module then takes down).
    codes = {id(engine): stop_engine(engine) for engine in made}
    for engine in made:
        if engine.process.returncode == -signal.SIGKILL:
            continue
        assert codes[id(engine)] == 0, "".join(engine.output[-30:])
        assert engine.failures() == [], "".join(engine.output[-30:])
    for namespace in {cluster_name(engine) for engine in made}:
        scale_out.end_actors(namespace)  # the test cluster's CPUs are few


def cluster_name(engine: EmbeddedEngine) -> str:
    return engine.args[engine.args.index("--cluster-name") + 1]


async def trained(rec: Recorder, agent: str, calls: int) -> dict:
    """``calls`` transitions, then the first ReceiveLoss: the brain's learner answers."""
    for i in range(calls):
        previous = "1011" if i == 0 else None
        await rec.learn(transition(agent, PreviousObservations=previous, **SMALL))
    return await rec.next("ReceiveLoss", timeout=LEARNER_S)


async def test_an_engine_trains_on_ray_learners_and_its_restart_resumes_the_brain(
    engines,
) -> None:
    engine = engines()
    rec = await Recorder(engine.url).connect()
    agent = unique_agent("ray")
    loss = await trained(rec, agent, calls=12)
    assert loss["ModelVersion"] >= 1 and loss["BufferFill"] >= 4
    [learner] = (await rec.status())["Trainers"]
    assert learner["Running"] and learner["Pid"] and learner["Brains"] == 1
    before = await rec.brain(agent)
    await rec.disconnect()
    assert stop_engine(engine) == 0  # its clean stop saves the brain, as without Ray
    assert any("brain '" + agent + "' saved" in line for line in engine.output)
    # No other engine uses its learner: it ended, and gave the cluster its CPU back.
    named = ray.util.list_named_actors(all_namespaces=True)
    assert not [
        a for a in named if a["namespace"] == cluster_name(engine) and "learner" in a["name"]
    ]

    again = engines("--cluster-name", cluster_name(engine))
    rec = await Recorder(again.url).connect()
    ack = await rec.learn(transition(agent, PreviousObservations=None, **SMALL))
    assert ack["Step"] == before["Step"] + 1  # resumed from its checkpoint
    assert (await rec.next("ReceiveLoss", timeout=LEARNER_S))["Agent"] == agent
    await rec.disconnect()


async def test_a_ppo_brain_with_continuous_actions_trains_on_a_ray_learner(engines) -> None:
    """A PPO brain's rollout, update and weights cross the cluster as a DQN brain's do."""
    engine = engines()
    rec = await Recorder(engine.url).connect()
    agent = unique_agent("ray-ppo")
    keys = {
        "Agent": agent,
        "Algorithm": "ppo",
        "MaxActions": 0,
        "ContinuousActions": 1,
        "ActionLow": 0,
        "ActionHigh": 10,
        "RolloutSteps": 8,
        "MiniBatchSize": 4,
        "Instance": "Hero",
    }
    answer = await rec.learn({**keys, "Reward": 0.0, "Observations": [0.0]})
    for i in range(8):
        played = answer["ContinuousAction"]
        answer = await rec.learn(
            {
                **keys,
                "ContinuousActionSelected": played,
                "Reward": -abs(played[0] - 7.0),
                "Observations": [float(i % 3)],
            }
        )
    loss = await rec.next("ReceiveLoss", timeout=LEARNER_S)
    assert loss["Agent"] == agent and loss["ModelVersion"] == 1 and loss["Epochs"] >= 2
    greedy = await rec.call("Predict", {"Agent": agent, "Observations": [1.0]})
    assert greedy["ModelVersion"] == 1 and 0.0 <= greedy["ContinuousAction"][0] <= 10.0
    assert "Action" not in greedy
    await rec.disconnect()


async def test_a_killed_learner_actor_is_restarted_and_its_brains_learn_again(
    engines, ray_head
) -> None:
    engine = engines()
    rec = await Recorder(engine.url).connect()
    agent = unique_agent("killed")
    await trained(rec, agent, calls=8)
    await rec.call("SaveBrain", {"Agent": agent})
    name = cluster_name(engine)

    # This process is a driver of the test cluster (scale_out.ray_head): Ray restarts it.
    ray.kill(ray.get_actor("learner-0", namespace=name), no_restart=False)
    # The game goes on meanwhile: every call is answered, from the weights the engine holds.
    told = None
    async with asyncio.timeout(LEARNER_S):
        while told is None:
            await rec.learn(transition(agent, PreviousObservations=None, **SMALL))
            warnings = [log for log in rec.pending("ReceiveLog") if log["Level"] == "warning"]
            told = next((w for w in warnings if "restarted" in w["Message"]), None)
            await asyncio.sleep(0.05)
    assert agent in told["Message"] and "checkpoint" in told["Message"], told
    rec.pending("ReceiveLoss")
    await rec.learn(transition(agent, PreviousObservations=None, **SMALL))
    assert (await rec.next("ReceiveLoss", timeout=LEARNER_S))["Agent"] == agent
    [learner] = (await rec.status())["Trainers"]
    assert learner["Restarts"] == 1 and learner["Running"]
    await rec.disconnect()


def logged(rec: Recorder) -> list[str]:
    return [log["Message"] for log in rec.pending("ReceiveLog")]


async def agreed_step(on_a: Recorder, on_b: Recorder, agent: str) -> int:
    """The brain's Step once both gateways show the same for a second. Each learns the
    other's transitions from the learner's totals (every sharing.TOTALS_S): the two can
    agree for a moment on a count that one's transition in flight is about to pass."""
    async with asyncio.timeout(LEARNER_S):
        since, agreed = None, None
        while True:
            step = (await on_a.brain(agent))["Step"]
            if step != (await on_b.brain(agent))["Step"]:
                since = None
            elif since is None or step != agreed:
                since, agreed = time.monotonic(), step
            elif time.monotonic() - since >= 4 * TOTALS_S:
                return step
            await asyncio.sleep(0.05)


async def test_two_gateways_of_one_cluster_name_share_a_brain_and_one_outlives_the_other(
    engines,
) -> None:
    a = engines()
    b = engines("--cluster-name", cluster_name(a))
    on_a, on_b = await Recorder(a.url).connect(), await Recorder(b.url).connect()
    agent = unique_agent("shared")
    await trained(on_a, agent, calls=12)  # A makes the brain; B's first call joins it
    await on_b.learn(transition(agent, PreviousObservations="1011", **SMALL))
    for _ in range(11):
        await on_b.learn(transition(agent, PreviousObservations=None, **SMALL))

    # Their Steps add up in the brain, and each gateway shows them.
    async with asyncio.timeout(LEARNER_S):
        while (await on_a.brain(agent))["Step"] != 24 or (await on_b.brain(agent))["Step"] != 24:
            await asyncio.sleep(0.05)

    # Rounds trained from A's transitions reach B: both answer from the same newest weights.
    for _ in range(8):
        await on_a.learn(transition(agent, PreviousObservations=None, **SMALL))
    on_a_now = await steady(on_a, agent, LEARNER_S)
    await steady(on_b, agent, LEARNER_S)
    probe = {"Agent": agent, "Observations": "0110", "LastAction": 1}
    async with asyncio.timeout(LEARNER_S):
        while True:
            from_a = await on_a.call("Predict", probe)
            from_b = await on_b.call("Predict", probe)
            versions = from_b["ModelVersion"], from_a["ModelVersion"], on_a_now["ModelVersion"]
            steps = from_b["Step"], from_a["Step"]
            if versions[0] == versions[1] >= versions[2] and steps == (32, 32):
                break
            await asyncio.sleep(0.05)
    assert from_b["QValues"] == from_a["QValues"]
    [learner] = (await on_b.status())["Trainers"]
    assert learner["Brains"] == 1

    # Their learner is killed: both gateways' clients are told, and it learns again for both
    # from the checkpoint (one gateway's restore builds it, the other's joins it).
    for rec in (on_a, on_b):
        rec.pending("ReceivePrediction")  # the Predicts' answers
    await on_a.call("SaveBrain", {"Agent": agent})
    ray.kill(ray.get_actor("learner-0", namespace=cluster_name(a)), no_restart=False)
    for rec in (on_a, on_b):  # B never saved: it restores from the checkpoint A asked for
        async with asyncio.timeout(LEARNER_S):
            while not (told := [m for m in logged(rec) if "restarted" in m]):
                await rec.learn(transition(agent, PreviousObservations=None, **SMALL))
                await asyncio.sleep(0.05)
        assert "its learner goes on from its checkpoint" in told[0], told
    for rec in (on_a, on_b):
        rec.pending("ReceiveLoss")
        async with asyncio.timeout(LEARNER_S):
            while not rec.pending("ReceiveLoss"):
                await rec.learn(transition(agent, PreviousObservations=None, **SMALL))
                await asyncio.sleep(0.05)
    from_b = await on_b.call("Predict", probe)
    on_b.pending("ReceivePrediction")
    steps = await agreed_step(on_a, on_b, agent)  # both show the brain's, whoever sent them

    # Gateway A dies; B goes on: its transitions train the brain, from where both left it.
    await on_a.disconnect()
    a.process.kill()
    assert a.stop() == -signal.SIGKILL
    on_b.pending("ReceiveLoss")
    on_b.pending("ReceivePrediction")  # the Predicts' answers
    await on_b.learn(transition(agent, PreviousObservations=None, **SMALL))
    loss = await on_b.next("ReceiveLoss", timeout=LEARNER_S)
    assert loss["Agent"] == agent and loss["ModelVersion"] > from_b["ModelVersion"]
    assert (await on_b.brain(agent))["Step"] == steps + 1
    await on_b.disconnect()


async def test_an_engine_that_places_brains_on_another_count_of_learners_is_refused(
    engines, ray_head, tmp_path
):
    first = engines()
    name = cluster_name(first)
    second = await asyncio.to_thread(
        run_cli,
        *ray_head.flags,
        *("--cluster-name", name, "--learners", "2", "--port", "0", "--state-dir", str(tmp_path)),
        timeout=LEARNER_S,
    )
    assert second.returncode == 2
    said = second.stdout + second.stderr
    assert f"--learners 2: the cluster name '{name}' has 1 learner actor(s)" in said, said


def test_an_address_where_no_cluster_listens_is_refused_at_once(tmp_path) -> None:
    address = f"127.0.0.1:{_free_port()}"
    done = run_cli("--ray", address, "--port", "0", "--state-dir", str(tmp_path), timeout=60)
    assert done.returncode == 2
    said = done.stdout + done.stderr
    assert "--ray 127.0.0.1:" in said and "cannot join the Ray cluster there" in said, said


def without_ray_tokens(**extra: str) -> dict[str, str]:
    """This process's environment without the Ray tokens it was given (the module's cluster
    sets RAY_AUTH_TOKEN_PATH here), and with ``extra``."""
    hidden = scale_out.TOKEN_VARIABLES
    return {**{k: v for k, v in os.environ.items() if k not in hidden}, **extra}


def engine_cli(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "server", "--port", "0", *args],
        capture_output=True,
        text=True,
        timeout=LEARNER_S,
        env=env,
    )


async def test_an_engine_without_the_clusters_token_is_refused_and_told_how_to_give_it(
    ray_head, tmp_path
) -> None:
    # HOME elsewhere: Ray would find a token a cluster of this machine left in ~/.ray.
    env = without_ray_tokens(HOME=str(tmp_path))
    state = ("--state-dir", str(tmp_path / "state"))
    done = await asyncio.to_thread(engine_cli, "--ray", ray_head.address, *state, env=env)
    said = done.stdout + done.stderr
    assert done.returncode == 2, said
    assert f"--ray {ray_head.address}: cannot join" in said and "--ray-token-file" in said, said

    wrong = tmp_path / "wrong"
    wrong.write_text("0" * 64)
    flags = ("--ray", ray_head.address, "--ray-token-file", str(wrong), *state)
    done = await asyncio.to_thread(engine_cli, *flags, env=env)
    said = done.stdout + done.stderr
    assert done.returncode == 2 and "--ray-token-file" in said, said


def test_a_token_file_that_cannot_be_read_is_refused_naming_the_flag(tmp_path) -> None:
    empty = tmp_path / "empty"
    empty.write_text("\n")
    for file, why in ((tmp_path / "absent", "No such file"), (empty, "is empty")):
        done = run_cli("--ray", "local", "--ray-token-file", str(file), "--port", "0")
        said = done.stdout + done.stderr
        assert done.returncode == 2 and "ray_token_file" in said and why in said, said


class Head:
    """A Ray head of its own (``ray start --head --block``, in a session of its own), that a
    test can kill and start again on the same port: a cluster's head lost and back."""

    def __init__(self, port: int, token_file: str):
        self.port, self.token_file = port, token_file
        self.process: subprocess.Popen | None = None

    def start(self) -> None:
        ray_cli = Path(sys.executable).with_name("ray")
        self.process = subprocess.Popen(
            [
                str(ray_cli),
                *("start", "--head", f"--port={self.port}", "--num-cpus=1"),
                *("--include-dashboard=false", "--block"),
            ],
            start_new_session=True,
            env=without_ray_tokens(RAY_AUTH_TOKEN_PATH=self.token_file),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        until = time.monotonic() + 60
        while not takes_connections(f"127.0.0.1:{self.port}"):
            assert time.monotonic() < until, "the Ray head did not start"
            time.sleep(0.2)

    def kill(self) -> None:
        """The head and every process of its cluster, at once."""
        if self.process is not None and self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait()


async def test_an_engine_outlives_a_lost_head_and_joins_the_cluster_again_when_it_is_back(
    tmp_path,
) -> None:
    head = Head(_free_port(), scale_out.write_token(tmp_path))
    head.start()
    address = f"127.0.0.1:{head.port}"
    args = ["--ray", address, "--ray-token-file", head.token_file, "--cluster-name", "lost-head"]
    engine = EmbeddedEngine([*args, "--state-dir", str(tmp_path)], timeout=LEARNER_S)
    try:
        engine.start()
        rec = await Recorder(engine.url).connect()
        agent = unique_agent("head")
        await trained(rec, agent, calls=8)

        head.kill()
        # Every call is answered meanwhile, and the engine says what happened.
        async with asyncio.timeout(LEARNER_S):
            while not any("cannot be reached: brains answer" in line for line in engine.output):
                await rec.learn(transition(agent, PreviousObservations=None, **SMALL))
                await asyncio.sleep(0.2)
        for _ in range(5):
            await rec.learn(transition(agent, PreviousObservations=None, **SMALL))
        assert engine.process.poll() is None

        head.start()
        told = None
        async with asyncio.timeout(LEARNER_S):
            while told is None:
                await rec.learn(transition(agent, PreviousObservations=None, **SMALL))
                logs = rec.pending("ReceiveLog")
                told = next((log for log in logs if "head was lost" in log["Message"]), None)
                await asyncio.sleep(0.2)
        assert told["Level"] == "warning" and agent in told["Message"]
        rec.pending("ReceiveLoss")
        async with asyncio.timeout(LEARNER_S):  # it learns again, on the new cluster
            while not rec.pending("ReceiveLoss"):
                await rec.learn(transition(agent, PreviousObservations=None, **SMALL))
                await asyncio.sleep(0.1)
        await rec.disconnect()
        assert stop_engine(engine) == 0, "".join(engine.output[-30:])
        assert engine.failures() == [], "".join(engine.output[-30:])
    finally:
        engine.stop()
        head.kill()


def cpu_seconds(pid: int) -> float:
    """The CPU time, user and system, that process ``pid`` has used so far (Linux's /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


SPIN_WINDOW_S = 10.0
SPIN_SHARE = 0.2  # of one core


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the CPU time in /proc")
async def test_an_engine_whose_head_is_lost_leaves_the_cluster_and_does_not_spin(
    tmp_path,
) -> None:
    # Joined to a cluster whose head is gone, Ray 2.61's driver spins: its threads that
    # forward the workers' logs and errors poll the head again at once when a poll fails,
    # which it does at once (85% of a core on two threads, for as long as the head is away).
    head = Head(_free_port(), scale_out.write_token(tmp_path))
    head.start()
    address = f"127.0.0.1:{head.port}"
    args = ["--ray", address, "--ray-token-file", head.token_file, "--cluster-name", "spin"]
    engine = EmbeddedEngine([*args, "--state-dir", str(tmp_path)], timeout=LEARNER_S)
    try:
        engine.start()
        rec = await Recorder(engine.url).connect()
        agent = unique_agent("spin")
        await trained(rec, agent, calls=8)

        head.kill()
        async with asyncio.timeout(LEARNER_S):  # it says so, and then leaves the cluster
            while not any("left the Ray cluster at" in line for line in engine.output):
                await asyncio.sleep(0.2)
        assert any("cannot be reached: brains answer" in line for line in engine.output)
        # A spin detector, not a speed test: the CPU time the engine uses over a window
        # while the head is away, not how long anything takes. Idle it uses 0.5% of a core
        # (measured), spinning 85%: the bound is 40 times the one and a quarter of the other.
        before = cpu_seconds(engine.process.pid)
        await asyncio.sleep(SPIN_WINDOW_S)
        used = cpu_seconds(engine.process.pid) - before
        assert used < SPIN_SHARE * SPIN_WINDOW_S, f"{used:.1f} s of CPU in {SPIN_WINDOW_S} s"

        await rec.learn(transition(agent, PreviousObservations=None, **SMALL))  # it answers
        await rec.disconnect()
        assert stop_engine(engine) == 0, "".join(engine.output[-30:])
        assert engine.failures() == [], "".join(engine.output[-30:])
    finally:
        engine.stop()
        head.kill()
