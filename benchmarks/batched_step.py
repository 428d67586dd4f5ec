"""Issue 26's "Many brains": N CartPole-sized brains trained as one batched step
(``server/batched.train_together``) against N separate ``Learner.train_round`` calls and
against a bare PyTorch loop of the same update, in one run, alternating, one thread.

A brain: 4 observations + the one-hot last action, 2 x 128, 2 actions, BatchSize 64, Epochs 1,
the default hyperparameters otherwise (Double DQN, Huber, GradClip, Polyak, prioritized replay),
its buffer filled with random transitions. Each slice trains every brain ``--rounds`` rounds;
the table gives each way's median aggregate rounds/s over ``--slices`` slices.

  python benchmarks/batched_step.py                     # 64 brains, about two minutes
  python benchmarks/batched_step.py --brains 2 --slices 1 --rounds 1 --fill 100   # smoke test
"""

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402

from protocol.hyperparameters import Hyperparameters  # noqa: E402
from server.common.messages import Transition  # noqa: E402
from server.learning.dqn import batched, qnet  # noqa: E402
from server.learning.dqn.learner import Learner  # noqa: E402

OBS_WIDTH = 4  # CartPole's


def cartpole_hyperparameters(fill: int, **keys) -> Hyperparameters:
    return Hyperparameters(
        nodes=128,
        layers=2,
        max_actions=2,
        batch_size=64,
        epochs=1,
        buffer_size=max(fill, 64),
        **keys,
    )


def filled_learner(hp: Hyperparameters, seed: int, fill: int) -> Learner:
    learner = Learner(hp, OBS_WIDTH, torch.device("cpu"), seed)
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(fill + 1, OBS_WIDTH)).astype(np.float32)
    actions = rng.integers(1, hp.max_actions + 1, size=fill + 1)
    for t in range(fill):
        learner.add(
            Transition(
                obs[t],
                int(actions[t - 1]) if t else 0,
                int(actions[t]),
                1.0,
                obs[t + 1],
                bool(rng.random() < 0.05),
            )
        )
    return learner


class BareLoop:
    """The same update with nothing around it: one fixed batch per brain, its own network,
    target network and fused Adam; Double DQN targets, Huber, clip, Polyak."""

    def __init__(self, hp: Hyperparameters, learners: list[Learner]):
        self.hp = hp
        self.nets = [learner.net for learner in learners]
        self.targets = [learner.target_net for learner in learners]
        self.optimizers = [qnet.adam(net, hp.learning_rate) for net in self.nets]
        self.batches = [learner._sample()[0] for learner in learners]

    def round(self) -> None:
        hp = self.hp
        for net, target, optimizer, b in zip(
            self.nets, self.targets, self.optimizers, self.batches, strict=True
        ):
            with torch.no_grad():
                best = net(b.next_state).argmax(dim=1, keepdim=True)
                next_q = target(b.next_state).gather(1, best).squeeze(1)
                y = b.reward + hp.gamma * next_q * (1.0 - b.done)
            q = net(b.state).gather(1, b.action.unsqueeze(1)).squeeze(1)
            loss = (b.weight * nn.functional.smooth_l1_loss(q, y, reduction="none")).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), hp.grad_clip)
            optimizer.step()
            qnet.polyak(target, net, hp.tau)


def rounds_per_second(train_all: Callable[[], object], brains: int, rounds: int) -> float:
    started = time.perf_counter()
    for _ in range(rounds):
        train_all()
    return brains * rounds / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--brains", type=int, default=64)
    parser.add_argument("--slices", type=int, default=7, help="slices of each way, alternating")
    parser.add_argument("--rounds", type=int, default=10, help="rounds of every brain a slice")
    parser.add_argument("--fill", type=int, default=10000, help="transitions in each buffer")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--activation", default=None, help="Activation (default: the default)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    keys = {"activation": args.activation} if args.activation else {}
    hp = cartpole_hyperparameters(args.fill, **keys)
    seeds = range(args.seed, args.seed + args.brains)
    # Two sets of brains, so each way trains its own from the same start.
    solo = [filled_learner(hp, s, args.fill) for s in seeds]
    grouped = [filled_learner(hp, s, args.fill) for s in seeds]
    bare = BareLoop(hp, [filled_learner(hp, s, 64) for s in seeds])
    ways: dict[str, Callable[[], object]] = {
        "separate train_round": lambda: [learner.train_round() for learner in solo],
        "bare PyTorch loop": bare.round,
        "train_together": lambda: batched.train_together(grouped),
    }
    for train_all in ways.values():  # warm-up: lazy set-up, the optimizers' first state
        train_all()
    measured: dict[str, list[float]] = {name: [] for name in ways}
    for _ in range(args.slices):
        for name, train_all in ways.items():
            measured[name].append(rounds_per_second(train_all, args.brains, args.rounds))
    medians = {name: statistics.median(values) for name, values in measured.items()}
    base = medians["separate train_round"]
    print(
        f"{args.brains} brains, 2 x 128 {hp.activation.value}, batch 64, Epochs 1, defaults; torch "
        f"{torch.__version__}, 1 thread; medians of {args.slices} slices x {args.rounds} rounds"
    )
    print("| way | rounds/s (all brains) | x separate train_round | slices |")
    print("| --- | --- | --- | --- |")
    for name, value in medians.items():
        spread = ", ".join(f"{v:.0f}" for v in measured[name])
        print(f"| {name} | {value:.0f} | {value / base:.2f} | {spread} |")


if __name__ == "__main__":
    main()
