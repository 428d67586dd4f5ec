"""server/trainer.py: the training process, driven through its pipes (no sockets)."""

import asyncio

import numpy as np

from protocol.hyperparameters import Hyperparameters
from server.brain import Brain
from server.learner import Transition
from server.trainer import Trainer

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
    # a's first round was followed by its second, already due: only the second's weights
    # travel. b's only round sends its own.
    assert outcome.weights is None
    assert len(answers[3][3].weights.matrices) == 2
    assert len(answers[1][3].weights.matrices) == 2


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
