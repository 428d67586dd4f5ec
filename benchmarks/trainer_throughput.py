"""Training rounds per second of the engine's learner against a bare PyTorch loop of the same
update, measured in the same run (issue 26, "How it is shown").

The bare loop is the floor: the same network, the same update (a Double DQN target from a
target network, Huber loss, Adam fused as ``server/qnet.adam`` makes it, gradient clipping,
Polyak averaging), on uniform samples drawn from tensors allocated once, one transition
written into them per round, nothing shipped anywhere. The engine does the same round with
what a game needs besides (prioritized replay and its sum tree, states encoded from the
stored rows, the loss read back for ``ReceiveLoss``, a finiteness check, the weights
snapshot the serving process answers from), at three depths:

Learner            ``server/learner.Learner`` in this process: per round one ``add``,
                   ``train_round``, then ``weights()``, as the trainer ships them.
Trainer            ``server/trainer.new_trainer`` in this process, driven with its messages
                   only (``server/common/messages.py``): a Create per brain, Adds to fill the
                   buffers, then per tick one Add and one Train for every brain, and ``work()``
                   until it is idle; the rounds are the Trained answers. What the Trainer does
                   inside (a round a brain, or brains of one shape batched) is what is measured.
training process   ``server/trainer.trainer_main`` in a process of its own, over the pipes of
                   ``server/common/channel.py``, as the engine starts it (niceness 0 here): per
                   round an Add and a Train, at most 2 rounds pending (the lockstep of issue 26's
                   table); rounds are the Trained answers that come back.

Cases: one CartPole-sized brain (4 numbers, 2 x 128, 2 actions, BatchSize 64, Epochs 1: the
keys of ``clients/gym_bridge.GAME_SETTINGS``, the engine's defaults otherwise), 8 and 64 such
brains on one Trainer against as many bare loops stepped one after another, and one
MinAtar-sized image brain (10 x 10 frames of 4 channels, its one 3 x 3 convolution of
``server/common/convspec.py``, 1 x 128, 6 actions, BatchSize 32) against a bare loop of the same
CNN; and, for what a game that tunes nothing gets, 1 and 8 brains of the engine's defaults (2 x 64,
8 actions, Epochs 10: ten gradient steps a round) and of 2 x 256 with Epochs 1.
Each case runs without (``none``) and with (``busy``) the game beside it: ``busy`` is a second
process spinning ``while True: pass`` for the whole measurement, standing in for a game that
runs as fast as it can (on a 2-core machine it leaves this process one core, as a game would);
it is not a real game, nor a Socket.IO client of a real engine.

Every figure is rounds per second: bare and engine in alternating slices, the median of each
over the slices, and their ratio (engine / bare). PyTorch runs on one thread
(``torch.set_num_threads(1)``, the training process's ``--torch-threads`` default).

    python benchmarks/trainer_throughput.py                 # under 10 minutes
    python benchmarks/trainer_throughput.py --quick         # under 2 minutes
    python benchmarks/trainer_throughput.py --profile 2000  # where a Learner round's time goes
"""

import argparse
import copy
import cProfile
import gc
import io
import multiprocessing as mp
import os
import pstats
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402

from clients.client import hyperparameter_payload  # noqa: E402
from clients.gym_bridge import GAME_SETTINGS  # noqa: E402
from protocol.hyperparameters import Hyperparameters  # noqa: E402
from server.common import convspec  # noqa: E402
from server.common.channel import BlockingEnd  # noqa: E402
from server.common.encoding import action_width  # noqa: E402
from server.common.messages import Add, Create, Frame, Stop, Train, Trained, Transition  # noqa: E402
from server.learning.dqn.learner import Learner  # noqa: E402
from server.learning.trainer import new_trainer, trainer_main  # noqa: E402

CARTPOLE = hyperparameter_payload(GAME_SETTINGS, MaxActions=2)
CARTPOLE_OBS = 4
MINATAR = hyperparameter_payload(
    Core="cnn",
    Layers=1,
    Nodes=128,
    MaxActions=6,  # MinAtar's full action set
    ActionEncoding="none",  # the state is the frame alone, as in MinAtar's DQN
    FrameStack=1,
    BatchSize=32,
    BufferSize=100_000,
    Epochs=1,
    Gamma=0.99,
)
# The engine's defaults (NeuroStudio's Epochs 10 among them) on a brain of 8 actions, and a
# larger network: what a game that sends no tuning gets, for the PERFORMANCE.md paragraph.
DEFAULTS = hyperparameter_payload(MaxActions=8)
WIDE = hyperparameter_payload(GAME_SETTINGS, MaxActions=8, Nodes=256)
MINATAR_FRAME = (4, 10, 10)  # (C, H, W): Breakout's 4 object channels
FILL = 2_000  # transitions stored before the first measured round
MAX_PENDING = 2  # the training process's rounds in flight (issue 26's lockstep)
_ACTIVATIONS = {"elu": nn.ELU, "relu": nn.ReLU, "tanh": nn.Tanh}


# -- the game's data ----------------------------------------------------------------------------


class Game:
    """A game's stream of transitions for one brain: CartPole-like numbers, or 0/1 object
    frames (each new frame sent once, transitions naming frames by serial)."""

    def __init__(self, seed: int, frame_shape: tuple[int, int, int] | None, actions: int):
        self.rng = np.random.default_rng(seed)
        self.frame_shape = frame_shape
        self.actions = actions
        self.serial = 0
        self.obs = self._observation()

    def _observation(self) -> np.ndarray:
        if self.frame_shape is None:
            return self.rng.normal(size=CARTPOLE_OBS).astype(np.float32)
        return (self.rng.random(self.frame_shape) < 0.1).astype(np.uint8)

    def step(self) -> tuple[np.ndarray | None, Transition]:
        """The next frame (None for a brain of numbers) and the transition into it."""
        action = int(self.rng.integers(1, self.actions + 1))
        new = self._observation()
        done = bool(self.rng.random() < 0.05)
        if self.frame_shape is None:
            transition = Transition(self.obs, 0, action, 1.0, new, done)
            self.obs = new
            return None, transition
        old, self.serial = self.serial, self.serial + 1
        refs = (np.array([old], np.int64), np.array([self.serial], np.int64))
        return new, Transition(refs[0], 0, action, 1.0, refs[1], done)

    def first_frame(self, agent: str, generation: int) -> Frame:
        return Frame(agent, generation, 0, self.obs.tobytes(), b"")

    def messages(self, agent: str, generation: int) -> list:
        """What the engine sends the trainer for one call of the game: its frame, its Add."""
        frame, transition = self.step()
        add = Add(agent, generation, transition.packed())
        if frame is None:
            return [add]
        return [Frame(agent, generation, self.serial, frame.tobytes(), b""), add]


# -- the floor: a bare PyTorch loop --------------------------------------------------------------


def bare_network(hp: Hyperparameters, frame_shape: tuple[int, int, int] | None) -> nn.Module:
    """The engine's network in plain layers: (the convolutions,) Layers x Nodes, the output."""
    layers: list[nn.Module] = []
    if frame_shape is None:
        width = CARTPOLE_OBS + action_width(hp)
    else:
        channels = frame_shape[0]
        for conv in convspec.conv_layers(*frame_shape[1:]):
            layers += [nn.Conv2d(channels, conv.filters, conv.kernel, conv.stride), nn.ReLU()]
            channels = conv.filters
        layers.append(nn.Flatten())
        width = int(np.prod(convspec.output_shape(*frame_shape)))
    for _ in range(hp.layers):
        layers += [nn.Linear(width, hp.nodes), _ACTIVATIONS[hp.activation.value]()]
        width = hp.nodes
    layers.append(nn.Linear(width, hp.max_actions))
    return nn.Sequential(*layers)


class BareLoop:
    """The floor for one brain: a preallocated buffer of FILL rows, sampled uniformly."""

    def __init__(self, hp: Hyperparameters, frame_shape: tuple | None, seed: int):
        torch.manual_seed(seed)
        self.hp = hp
        self.net = bare_network(hp, frame_shape)
        self.target = copy.deepcopy(self.net)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=hp.learning_rate, fused=True)
        self.parameters = list(self.net.parameters())  # listed once: the floor walks no modules
        self.target_parameters = list(self.target.parameters())
        shape = (CARTPOLE_OBS + action_width(hp),) if frame_shape is None else frame_shape
        self.generator = torch.Generator().manual_seed(seed)
        self.state = torch.rand((FILL, *shape), generator=self.generator)
        self.next_state = torch.rand((FILL, *shape), generator=self.generator)
        self.action = torch.randint(hp.max_actions, (FILL,), generator=self.generator)
        self.reward = torch.ones(FILL)
        self.done = (torch.rand(FILL, generator=self.generator) < 0.05).float()
        self.incoming = self.state[0].clone()  # the game's new transition, one a round
        self.row = 0

    def tick(self) -> int:
        hp, net = self.hp, self.net
        self.row = (self.row + 1) % FILL
        self.state[self.row] = self.incoming
        index = torch.randint(FILL, (hp.batch_size,), generator=self.generator)
        state, next_state = self.state[index], self.next_state[index]
        with torch.no_grad():
            best = net(next_state).argmax(dim=1, keepdim=True)
            next_q = self.target(next_state).gather(1, best).squeeze(1)
            targets = self.reward[index] + hp.gamma * next_q * (1.0 - self.done[index])
        for _ in range(hp.epochs):  # a round: its targets fixed, Epochs steps towards them
            q_taken = net(state).gather(1, self.action[index].unsqueeze(1)).squeeze(1)
            loss = nn.functional.smooth_l1_loss(q_taken, targets)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(self.parameters, hp.grad_clip)
            self.optimizer.step()
        with torch.no_grad():
            tau = 1.0 - (1.0 - hp.tau) ** hp.epochs
            torch._foreach_lerp_(self.target_parameters, self.parameters, tau)
        return 1


class BareLoops:
    """N separate bare loops, stepped one after another."""

    def __init__(self, hp: Hyperparameters, frame_shape: tuple | None, brains: int):
        self.loops = [BareLoop(hp, frame_shape, seed) for seed in range(brains)]

    def tick(self) -> int:
        return sum(loop.tick() for loop in self.loops)


# -- the engine, at three depths ------------------------------------------------------------------


class LearnerSide:
    """One ``Learner`` in this process: add, train_round, weights(), per round."""

    def __init__(self, hp: Hyperparameters, frame_shape: tuple | None, brains: int = 1):
        obs_width = 0 if frame_shape else CARTPOLE_OBS
        self.learner = Learner(hp, obs_width, torch.device("cpu"), 0, frame_shape=frame_shape)
        self.game = Game(0, frame_shape, hp.max_actions)
        if frame_shape is not None:
            self.learner.add_frame(self.game.first_frame("a", 0))
        for _ in range(FILL):
            self._store()

    def _store(self) -> None:
        for message in self.game.messages("a", 0):
            if isinstance(message, Frame):
                self.learner.add_frame(message)
            else:
                self.learner.add(message.transition)

    def tick(self) -> int:
        self._store()
        self.learner.train_round()
        self.learner.weights()
        return 1


class TrainerSide:
    """A ``Trainer`` in this process with ``brains`` brains, driven by messages alone."""

    def __init__(self, hp: Hyperparameters, frame_shape: tuple | None, brains: int):
        self.trainer = new_trainer(torch.device("cpu"))
        self.games = {f"brain-{i}": Game(i, frame_shape, hp.max_actions) for i in range(brains)}
        for generation, (agent, game) in enumerate(self.games.items(), 1):
            obs_width = 0 if frame_shape else CARTPOLE_OBS
            self._accept(
                Create(agent, generation, hp.to_wire(), obs_width, generation, None, frame_shape)
            )
            if frame_shape is not None:
                self._accept(game.first_frame(agent, generation))
            for _ in range(FILL):
                self._accept(*game.messages(agent, generation))
        self.generations = {agent: g for g, agent in enumerate(self.games, 1)}
        self._drain()

    def _accept(self, *messages) -> None:
        for message in messages:
            self.trainer.accept(message)

    def _drain(self) -> int:
        trained = 0
        while self.trainer.has_work:
            trained += sum(isinstance(a, Trained) for a in self.trainer.work())
        return trained

    def tick(self) -> int:
        for agent, game in self.games.items():
            generation = self.generations[agent]
            self._accept(*game.messages(agent, generation), Train(agent, generation))
        return self._drain()


class ProcessSide:
    """The training process, started as the engine starts it, over its pipes."""

    def __init__(self, hp: Hyperparameters, frame_shape: tuple | None, brains: int = 1):
        context = mp.get_context("spawn")
        child_inbox, inbox = context.Pipe(duplex=False)
        outbox, child_outbox = context.Pipe(duplex=False)
        self.process = context.Process(
            target=trainer_main, args=(child_inbox, child_outbox, "cpu", 1, 0), daemon=True
        )
        self.process.start()
        child_inbox.close()
        child_outbox.close()
        self._pipes = (inbox, outbox)  # kept open: their descriptors are the channel's
        self.channel = BlockingEnd(outbox.fileno(), inbox.fileno())
        self.channel.receive(None)  # Ready
        self.game = Game(0, frame_shape, hp.max_actions)
        obs_width = 0 if frame_shape else CARTPOLE_OBS
        sent = [Create("a", 1, hp.to_wire(), obs_width, 0, None, frame_shape)]
        if frame_shape is not None:
            sent.append(self.game.first_frame("a", 1))
        for _ in range(FILL):
            sent += self.game.messages("a", 1)
        self.channel.send([*sent, Train("a", 1)])
        self.pending = 1
        while self.pending:
            self.pending -= self._answered()

    def _answered(self) -> int:
        return sum(isinstance(m, Trained) for m in self.channel.receive(None))

    def tick(self) -> int:
        sent = []
        while self.pending < MAX_PENDING:
            sent += [*self.game.messages("a", 1), Train("a", 1)]
            self.pending += 1
        self.channel.send(sent)
        done = self._answered()
        self.pending -= done
        return done

    def close(self) -> None:
        while self.pending:
            self.pending -= self._answered()
        self.channel.send([Stop()])
        self.process.join(30)
        if self.process.is_alive():
            self.process.kill()


# -- measuring -----------------------------------------------------------------------------------


@contextmanager
def beside(game: str) -> Iterator[None]:
    """The game beside the measurement: nothing, or a process spinning on the other core."""
    if game == "none":
        yield
        return
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.2)  # it is running before the first slice
        yield
    finally:
        spinner.kill()
        spinner.wait()


def rate(tick: Callable[[], int], seconds: float) -> float:
    """Rounds per second over a slice of at least ``seconds`` (whole ticks)."""
    started, rounds = time.perf_counter(), 0
    while True:
        rounds += tick()
        elapsed = time.perf_counter() - started
        if elapsed >= seconds:
            return rounds / elapsed


def compare(bare, engine, slices: int, seconds: float) -> tuple[float, float]:
    """Median rounds/s of each over alternating slices, each warmed up first."""
    rate(bare.tick, seconds / 4)
    rate(engine.tick, seconds / 4)
    bare_rates, engine_rates = [], []
    for _ in range(slices):
        bare_rates.append(rate(bare.tick, seconds))
        engine_rates.append(rate(engine.tick, seconds))
    return statistics.median(bare_rates), statistics.median(engine_rates)


@dataclass(frozen=True)
class Case:
    name: str
    brains: int
    keys: dict
    frame_shape: tuple[int, int, int] | None
    engine: type  # LearnerSide, TrainerSide or ProcessSide

    @property
    def hp(self) -> Hyperparameters:
        return Hyperparameters.model_validate(self.keys)


CASES = [
    Case("CartPole, Learner", 1, CARTPOLE, None, LearnerSide),
    Case("CartPole, Trainer", 1, CARTPOLE, None, TrainerSide),
    Case("CartPole, training process", 1, CARTPOLE, None, ProcessSide),
    Case("CartPole, Trainer", 8, CARTPOLE, None, TrainerSide),
    Case("CartPole, Trainer", 64, CARTPOLE, None, TrainerSide),
    Case("MinAtar image, Learner", 1, MINATAR, MINATAR_FRAME, LearnerSide),
    Case("MinAtar image, Trainer", 1, MINATAR, MINATAR_FRAME, TrainerSide),
    Case("defaults (2 x 64, Epochs 10), Trainer", 1, DEFAULTS, None, TrainerSide),
    Case("defaults (2 x 64, Epochs 10), Trainer", 8, DEFAULTS, None, TrainerSide),
    Case("2 x 256, Epochs 1, Trainer", 1, WIDE, None, TrainerSide),
    Case("2 x 256, Epochs 1, Trainer", 8, WIDE, None, TrainerSide),
]


def run_case(case: Case, games: list[str], slices: int, seconds: float) -> list[str]:
    hp = case.hp
    bare = BareLoops(hp, case.frame_shape, case.brains)
    engine = case.engine(hp, case.frame_shape, case.brains)
    gc.collect()
    gc.freeze()  # as the training process does: rounds without long collections
    rows = []
    try:
        for game in games:
            with beside(game):
                bare_rate, engine_rate = compare(bare, engine, slices, seconds)
            rows.append(
                f"| {case.name} | {case.brains} | {bare_rate:,.0f} | {engine_rate:,.0f} | "
                f"{engine_rate / bare_rate:.2f}x | {game} |"
            )
            print(rows[-1], flush=True)
    finally:
        if isinstance(engine, ProcessSide):
            engine.close()
        gc.unfreeze()
    return rows


def profile(rounds: int) -> None:
    """cProfile of a CartPole Learner's rounds (add, train_round, weights): the top costs."""
    side = LearnerSide(Hyperparameters.model_validate(CARTPOLE), None)
    for _ in range(200):
        side.tick()
    profiler = cProfile.Profile()
    started = time.perf_counter()
    profiler.enable()
    for _ in range(rounds):
        side.tick()
    profiler.disable()
    per_round = (time.perf_counter() - started) / rounds * 1e3
    text = io.StringIO()
    stats = pstats.Stats(profiler, stream=text)
    stats.sort_stats("cumulative").print_stats(45)
    stats.sort_stats("tottime").print_stats(25)
    print(f"{rounds} Learner rounds under cProfile, {per_round:.2f} ms a round (profiled)")
    print(text.getvalue())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a smoke run: under 2 minutes")
    parser.add_argument("--slices", type=int, help="alternating slices per side (default 7)")
    parser.add_argument("--seconds", type=float, help="seconds per slice (default 1.5)")
    parser.add_argument(
        "--game",
        choices=["none", "busy"],
        action="append",
        help="what runs beside (default: both, in turn)",
    )
    parser.add_argument("--cases", type=int, nargs="*", help="indexes into the cases (0-10)")
    parser.add_argument(
        "--profile",
        type=int,
        metavar="ROUNDS",
        help="instead: cProfile of ROUNDS Learner rounds of one CartPole brain",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    if args.profile:
        profile(args.profile)
        return 0
    slices = args.slices or (3 if args.quick else 7)
    seconds = args.seconds or (0.6 if args.quick else 1.5)
    games = args.game or ["none", "busy"]
    cases = [CASES[i] for i in args.cases] if args.cases is not None else CASES
    print(
        f"engine at {_commit()}; {slices} alternating slices of {seconds} s a side; torch "
        f"{torch.__version__}, 1 thread; {os.cpu_count()} cores, load average "
        f"{os.getloadavg()[0]:.2f} at the start"
    )
    print("| case | brains | bare rounds/s | engine rounds/s | engine / bare | beside |")
    print("| --- | --- | --- | --- | --- | --- |")
    for case in cases:
        run_case(case, games, slices, seconds)
    print(f"load average {os.getloadavg()[0]:.2f} at the end (other work on the machine counts)")
    return 0


def _commit() -> str:
    """The checkout measured: its commit, and "-dirty" with uncommitted changes."""
    described = subprocess.run(
        ["git", "describe", "--always", "--dirty"],
        cwd=Path(__file__).resolve().parents[1],
        capture_output=True,
        text=True,
    )
    return described.stdout.strip() or "an unknown commit"


if __name__ == "__main__":
    sys.exit(main())
