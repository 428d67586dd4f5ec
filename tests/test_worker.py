"""server/worker.py: bounded per-brain backlogs and the training thread."""

import threading

import torch

from protocol.hyperparameters import Hyperparameters
from protocol.inbound import CallLearningEngine
from server.brain import Brain
from server.worker import TrainingWorker

HP = Hyperparameters(batch_size=1, buffer_size=4, epochs=1, nodes=8, layers=1)


def ready_brain(name: str) -> Brain:
    brain = Brain(name, HP, 4, torch.device("cpu"), seed=0)
    brain.observe(
        CallLearningEngine(
            action_selected=1, reward=1.0, observations="1011", previous_observations="1011"
        ),
        HP,
    )
    return brain


def test_backlog_is_bounded_and_the_rest_counted_as_skipped() -> None:
    worker = TrainingWorker(lambda brain, result: None, max_pending_rounds=3)  # not started
    brain = ready_brain("a")
    for _ in range(10):
        worker.schedule(brain)
    assert brain.pending_rounds == 3 and brain.rounds_skipped == 7
    worker.forget(brain)
    assert brain.pending_rounds == 0
    assert worker.stop(1.0) is True  # never started: nothing to wait for


def test_thread_runs_every_due_round_and_reports_it() -> None:
    done = threading.Event()
    results = []

    def on_round(brain, result) -> None:
        results.append((brain.name, result.model_version))
        if len(results) == 4:
            done.set()

    worker = TrainingWorker(on_round, max_pending_rounds=8)
    worker.start()
    try:
        a, b = ready_brain("a"), ready_brain("b")
        for _ in range(2):
            worker.schedule(a)
            worker.schedule(b)
        assert done.wait(10), results
    finally:
        assert worker.stop(5.0) is True
    assert sorted(results) == [("a", 1), ("a", 2), ("b", 1), ("b", 2)]
    assert worker.rounds == 4
    assert a.pending_rounds == 0 and b.pending_rounds == 0
