"""server/trainer.py and server/scheduler.py: a training process's work, and whose is next.

The Trainer is driven in-process with scripted learners and a clock the script moves, so
fairness is checked by the time each brain's rounds take, without timing anything.
"""

import pytest

from server.learner import Round, RoundOutcome
from server.messages import (
    Add,
    BrainFailed,
    Configure,
    Create,
    Created,
    Drop,
    RoundFailed,
    Train,
    Trained,
    Untrained,
)
from server.scheduler import FairQueue
from server.trainer import Trainer
from server.weights import Snapshot


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class ScriptedLearner:
    """Stands in for a Learner: each round has ``epochs`` epochs of ``seconds`` each on the
    clock, and succeeds, fails or finds too few transitions as scripted; weights name the
    rounds done."""

    def __init__(self, clock: Clock, seconds: float, script: list[str], epochs: int = 1):
        self.clock, self.seconds, self.script, self.epochs = clock, seconds, script, epochs
        self.rounds = 0
        self.added: list = []
        self.configured: list = []

    def weights(self) -> Snapshot:
        return Snapshot(f"weights after {self.rounds} rounds")

    def add(self, transition) -> None:
        self.added.append(transition)

    def configure(self, hp) -> None:
        self.configured.append(hp)

    def start_round(self) -> Round | None:
        step = self.script.pop(0) if self.script else "ok"
        if step == "none":
            return None
        return Round(step, None, None, self.epochs, 0.0)  # the script's word as its batch

    def step_round(self, round_: Round) -> None:
        self.clock.now += self.seconds
        round_.seconds += self.seconds
        if round_.batch == "fail":
            raise ArithmeticError("loss nan is not finite")
        round_.losses.append(0.5)

    def finish_round(self, round_: Round) -> RoundOutcome:
        self.rounds += 1
        return RoundOutcome(0.5, len(round_.losses), 4, round_.seconds)


def trainer_with(**brains: tuple) -> tuple[Trainer, Clock, dict]:
    """A Trainer whose brains' Creates have been queued: name -> (seconds per epoch, script)
    or (seconds, script, epochs). A script of "boom" makes building the learner fail."""
    clock = Clock()
    learners: dict[str, ScriptedLearner] = {}

    def make(create: Create) -> ScriptedLearner:
        seconds, script, *epochs = brains[create.agent]
        if script == ["boom"]:
            raise MemoryError("Unable to allocate 4.5 PiB for an array")
        learners[create.agent] = ScriptedLearner(clock, seconds, list(script), *epochs)
        return learners[create.agent]

    trainer = Trainer(make, parse_hp=dict, clock=clock)
    for agent in brains:
        trainer.accept(Create(agent, 1, {}, 4, 0))
    return trainer, clock, learners


def run_all(trainer: Trainer) -> list:
    answers = []
    while trainer.has_work:
        answers += trainer.work()
    return answers


def test_every_train_gets_one_answer_and_adds_come_first() -> None:
    trainer, _, learners = trainer_with(a=(0.001, ["ok", "none"]))
    trainer.accept(Add("a", 1, "t1"))
    trainer.accept(Configure("a", 1, {"Gamma": 0.5}))
    trainer.accept(Train("a", 1))
    trainer.accept(Add("a", 1, "t2"))
    trainer.accept(Train("a", 1))
    answers = run_all(trainer)
    assert [type(m) for m in answers] == [Created, Trained, Untrained]
    assert learners["a"].added == ["t1", "t2"] and learners["a"].configured == [{"Gamma": 0.5}]
    # The first round's weights were left to the next answer, which brings them.
    assert answers[1].snapshot is None
    assert answers[2].snapshot == Snapshot("weights after 1 rounds")


def test_work_for_an_older_generation_or_an_unknown_brain_is_dropped() -> None:
    trainer, _, learners = trainer_with(a=(0.001, []))
    trainer.accept(Train("a", 7))
    trainer.accept(Add("a", 7, "stale"))
    trainer.accept(Train("nobody", 1))
    assert [type(m) for m in run_all(trainer)] == [Created]
    assert learners["a"].added == []


def test_a_newer_create_supersedes_everything_queued_before_it() -> None:
    builds = []
    clock = Clock()

    def make(create: Create) -> ScriptedLearner:
        builds.append(create.generation)
        return ScriptedLearner(clock, 0.001, [])

    trainer = Trainer(make, parse_hp=dict, clock=clock)
    for generation in range(1, 51):  # a game that rebuilds its brain on every call
        trainer.accept(Create("a", generation, {}, 4, 0))
        trainer.accept(Add("a", generation, "t"))
        trainer.accept(Train("a", generation))
    answers = run_all(trainer)
    assert builds == [50]  # one build, not fifty
    assert [(type(m), m.generation) for m in answers] == [(Created, 50), (Trained, 50)]


def test_brains_share_the_trainers_time_not_turns() -> None:
    trainer, clock, learners = trainer_with(heavy=(0.1, []), light=(0.001, []))
    run_all(trainer)  # the Creates
    for _ in range(200):
        trainer.accept(Train("light", 1))
    for _ in range(4):
        trainer.accept(Train("heavy", 1))
    order = [m.agent for m in run_all(trainer) if isinstance(m, Trained)]
    # While the heavy brain's first round ran (0.1 s) the light one waited; then the light
    # one caught up on about 100 of its rounds (0.1 s) before the heavy one ran again.
    between = order.index("heavy", order.index("heavy") + 1) - order.index("heavy") - 1
    assert 90 <= between <= 110, order[:120]
    assert learners["light"].rounds == 200 and learners["heavy"].rounds == 4


def test_a_round_of_heavy_epochs_lets_other_brains_in_between_them() -> None:
    # A heavy round of 10 epochs of 50 ms, beside a light brain with rounds of 1 ms due.
    trainer, _, learners = trainer_with(heavy=(0.05, [], 10), light=(0.001, []))
    run_all(trainer)
    trainer.accept(Train("heavy", 1))
    for _ in range(100):
        trainer.accept(Train("light", 1))
    order = [m.agent for m in run_all(trainer) if isinstance(m, Trained)]
    # The light brain's rounds do not wait for the heavy round's 0.5 s: 50 of them are done
    # in the time of the heavy round's first epoch, before it has ended.
    assert order.index("heavy") > 90, order
    assert learners["heavy"].rounds == 1 and learners["light"].rounds == 100


def test_a_brain_that_idles_earns_no_credit() -> None:
    trainer, _, _ = trainer_with(a=(0.01, []), b=(0.01, []))
    run_all(trainer)
    for _ in range(50):  # a trains alone for 0.5 s
        trainer.accept(Train("a", 1))
    run_all(trainer)
    for _ in range(10):
        trainer.accept(Train("a", 1))
        trainer.accept(Train("b", 1))
    order = [m.agent for m in run_all(trainer)]
    # b starts level with a, not 0.5 s behind: they alternate.
    assert order[:6] in (["a", "b"] * 3, ["b", "a"] * 3), order


def test_only_the_last_of_a_brains_back_to_back_rounds_sends_weights() -> None:
    trainer, _, _ = trainer_with(a=(0.001, []))
    for _ in range(3):
        trainer.accept(Train("a", 1))
    answers = run_all(trainer)[1:]
    assert [m.snapshot for m in answers] == [None, None, Snapshot("weights after 3 rounds")]


def test_brains_taking_turns_each_send_weights() -> None:
    trainer, _, _ = trainer_with(a=(0.001, []), b=(0.001, []))
    for agent in ("a", "b", "a", "b"):
        trainer.accept(Train(agent, 1))
    answers = [m for m in run_all(trainer) if isinstance(m, Trained)]
    assert all(m.snapshot is not None for m in answers), answers


@pytest.mark.parametrize("then", ["fail", "none"])
def test_weights_left_for_a_round_that_trains_nothing_still_arrive(then) -> None:
    trainer, _, _ = trainer_with(a=(0.001, ["ok", then]))
    trainer.accept(Train("a", 1))
    trainer.accept(Train("a", 1))
    first, second = run_all(trainer)[1:]
    assert isinstance(first, Trained) and first.snapshot is None
    assert isinstance(second, RoundFailed if then == "fail" else Untrained)
    assert second.snapshot == Snapshot("weights after 1 rounds")  # the first round's


def test_a_failed_round_answers_with_the_learners_weights_and_the_brain_goes_on() -> None:
    trainer, _, _ = trainer_with(a=(0.001, ["fail", "ok"]))
    trainer.accept(Train("a", 1))
    trainer.accept(Train("a", 1))
    failed, trained = run_all(trainer)[1:]
    assert isinstance(failed, RoundFailed) and "not finite" in failed.problem
    assert failed.snapshot == Snapshot("weights after 0 rounds")  # its steps were not kept
    assert isinstance(trained, Trained)


def test_a_learner_that_cannot_be_built_fails_its_brain_only() -> None:
    trainer, _, learners = trainer_with(big=(0.001, ["boom"]), small=(0.001, []))
    answers = run_all(trainer)
    failed = next(m for m in answers if m.agent == "big")
    assert isinstance(failed, BrainFailed)
    assert failed.problem.startswith("MemoryError: Unable to allocate")
    # Its later work is dropped; the other brain trains on.
    trainer.accept(Train("big", 1))
    trainer.accept(Add("big", 1, "t"))
    trainer.accept(Train("small", 1))
    assert [(m.agent, type(m)) for m in run_all(trainer)] == [("small", Trained)]
    # A new Create (a reset or a rebuild) tries again.
    trainer.accept(Create("big", 2, {}, 4, 0))
    assert [type(m) for m in run_all(trainer)] == [BrainFailed]


def test_drop_forgets_a_brain_at_once() -> None:
    trainer, _, _ = trainer_with(a=(0.001, []))
    run_all(trainer)
    trainer.accept(Train("a", 1))
    trainer.accept(Drop("a"))
    assert not trainer.has_work and "a" not in trainer.slots


def test_fair_queue_orders_by_time_used() -> None:
    queue = FairQueue()
    for key in ("a", "b", "c"):
        queue.ready(key)
    assert queue.pop() == "a"
    queue.charge("a", 5.0)
    queue.ready("a")
    assert [queue.pop(), queue.pop(), queue.pop()] == ["b", "c", "a"]
    assert not queue
    queue.ready("b")
    queue.charge("b", 1.0)  # charged while waiting: still there, under its new time
    assert "b" in queue and queue.pop() == "b"
    assert queue.would_go_next("x", 0.0)
