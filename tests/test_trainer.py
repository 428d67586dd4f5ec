"""server/trainer.py: the training process, driven through its pipes (no sockets)."""

import asyncio

import numpy as np

from protocol.hyperparameters import Hyperparameters
from server.brain import Brain
from server.learner import RoundOutcome, Snapshot, Transition
from server.trainer import Rounds, Trainer

HP = Hyperparameters(batch_size=1, buffer_size=4, epochs=1, nodes=8, layers=1)


async def test_every_train_gets_one_answer_and_brains_take_turns() -> None:
    answers: list[tuple] = []
    arrived = asyncio.Event()

    def on_message(message: tuple) -> None:
        answers.append(message)
        if len(answers) == 5:
            arrived.set()

    trainer = Trainer(on_message, "cpu", threads=1, niceness=0)
    try:
        # Everything is queued before the process starts, so it finds all of it at once.
        for name in ("a", "b"):
            brain = Brain(name, HP, 4, seed=0)
            trainer.send(brain.messages)
            f = np.ones(4, np.float32)
            trainer.send([("add", name, 1, Transition(f, 0, 1, 1.0, f, False))])
        trainer.send([("train", "a", 1), ("train", "a", 1)])
        trainer.send([("train", "b", 1)])
        # An older or newer generation, and a brain nobody created: answered, not trained.
        trainer.send([("train", "a", 99), ("train", "nobody", 1)])
        await trainer.start()
        await asyncio.wait_for(arrived.wait(), 60)
    finally:
        assert await trainer.stop(5.0) is True
    kinds = [(m[0], m[1], m[2]) for m in answers]
    # Agents take turns, one round each: a, b, nobody (no such brain), then a's second round,
    # then a's round for a generation it does not have. Unknown work is answered "none".
    assert kinds == [
        ("round", "a", 1),
        ("round", "b", 1),
        ("none", "nobody", 1),
        ("round", "a", 1),
        ("none", "a", 99),
    ]
    outcome = answers[0][3]
    assert outcome.epochs == 1 and outcome.buffer_fill == 1 and np.isfinite(outcome.loss)
    # Brains took turns, so no round was followed at once by its brain's next: all send weights.
    assert all(len(m[3].weights.matrices) == 2 for m in answers if m[0] == "round")


async def test_a_training_process_that_dies_is_noticed(caplog) -> None:
    trainer = Trainer(lambda _: None, "cpu", threads=1, niceness=0)
    await trainer.start()
    try:
        assert trainer.alive
        trainer._process.kill()
        for _ in range(100):
            if not trainer.alive:
                break
            await asyncio.sleep(0.05)
        assert not trainer.alive
        assert "ended unexpectedly" in caplog.text
        trainer.send([("train", "a", 1)])  # sending to a dead process raises nothing
    finally:
        await trainer.stop(5.0)


class ScriptedLearner:
    """Stands in for a Learner: rounds succeed or raise as scripted; weights name the round."""

    def __init__(self, script: list[str]):
        self.script = script
        self.rounds = 0

    def weights(self) -> Snapshot:
        return Snapshot(f"weights after {self.rounds} rounds")

    def train_round(self, stopping, weights: bool = True) -> RoundOutcome:
        self.rounds += 1
        if self.script.pop(0) == "fail":
            raise ArithmeticError("loss nan is not finite")
        snapshot = self.weights() if weights else Snapshot(None)
        return RoundOutcome(0.5, 1, 4, 0.001, *snapshot)


def scripted_rounds(**scripts: list[str]) -> Rounds:
    rounds = Rounds(lambda hp, width, seed: ScriptedLearner(scripts[hp]), parse_hp=str)
    for agent in scripts:
        rounds.handle(("create", agent, 1, agent, 4, 0))
    return rounds


def run_all(rounds: Rounds) -> list[tuple]:
    answers = []
    while rounds.pending:
        answers.append(rounds.run_next(lambda: False))
    return answers


def test_only_the_last_of_a_brains_back_to_back_rounds_sends_weights() -> None:
    rounds = scripted_rounds(a=["ok", "ok", "ok"])
    for _ in range(3):
        rounds.handle(("train", "a", 1))
    answers = run_all(rounds)
    assert [m[3].weights for m in answers] == [None, None, "weights after 3 rounds"]


def test_brains_taking_turns_each_send_weights() -> None:
    rounds = scripted_rounds(a=["ok", "ok"], b=["ok"])
    for agent in ("a", "a", "b"):
        rounds.handle(("train", agent, 1))
    answers = run_all(rounds)
    assert [(m[1], m[3].weights) for m in answers] == [
        ("a", "weights after 1 rounds"),
        ("b", "weights after 1 rounds"),
        ("a", "weights after 2 rounds"),
    ]


def test_a_failed_round_brings_the_weights_its_predecessor_left_to_it() -> None:
    rounds = scripted_rounds(a=["ok", "fail", "fail"])
    for _ in range(3):
        rounds.handle(("train", "a", 1))
    first, second, third = run_all(rounds)
    assert first[0] == "round" and first[3].weights is None
    assert second[:3] == ("failed", "a", 1) and second[4] == Snapshot("weights after 2 rounds")
    assert third[:3] == ("failed", "a", 1) and third[4] is None  # nothing was owed any more
