"""server/learning/trainer.py and server/learning/scheduler.py: a training process's work, and whose
is next.

The Trainer is driven in-process with scripted learners and a clock the script moves, so
fairness is checked by the time each brain's rounds take, without timing anything. Its
checkpoints are checked with real learners (``new_trainer``), and once through an engine.
"""

import asyncio
import itertools
import random
from pathlib import Path

import numpy as np
import pytest
import torch
from harness import EVENT_TIMEOUT_S, Recorder, TrainerGate, stop_cleanly, transition, unique_agent

from clients.embedded import EmbeddedEngine
from protocol.hyperparameters import Hyperparameters
from server.common.messages import (
    Add,
    BrainFailed,
    Configure,
    Create,
    Created,
    Drop,
    Load,
    RoundFailed,
    Save,
    Saved,
    SaveFailed,
    Train,
    Trained,
    Transition,
    Untrained,
)
from server.common.weights import Snapshot
from server.learning.dqn.learner import Round, RoundOutcome
from server.learning.scheduler import FairQueue
from server.learning.trainer import (
    DROPPED,
    GROUP_SLICE_S,
    REPLACED_BY_LOAD,
    WEIGHTS_EVERY_S,
    Together,
    Trainer,
    new_trainer,
)
from server.storage import checkpoints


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

    def start_round(self, batches: int = 1) -> Round | None:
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


def test_brains_taking_turns_send_weights_once_their_last_are_older_than_the_interval() -> None:
    slow = WEIGHTS_EVERY_S * 1.5  # each round takes longer than the interval
    trainer, _, _ = trainer_with(a=(slow, []), b=(slow, []))
    for agent in ("a", "b", "a", "b"):
        trainer.accept(Train(agent, 1))
    answers = [m for m in run_all(trainer) if isinstance(m, Trained)]
    assert all(m.snapshot is not None for m in answers), answers


def test_a_brain_that_always_has_rounds_queued_still_sends_weights_every_interval() -> None:
    """A game faster than training keeps a round queued behind every round: its answers must
    still get newer weights, every WEIGHTS_EVERY_S, not only when the queue runs dry."""
    trainer, clock, _ = trainer_with(a=(WEIGHTS_EVERY_S / 4, []))
    run_all(trainer)  # its Create
    sent_at = []
    for _ in range(40):
        trainer.accept(Train("a", 1))
        trainer.accept(Train("a", 1))  # one more always waits behind the round being worked
        for answer in trainer.work():
            if answer.snapshot is not None:
                sent_at.append(clock.now)
    gaps = np.diff([0.0, *sent_at])
    assert len(sent_at) >= 8 and gaps.max() <= WEIGHTS_EVERY_S * 1.5, sent_at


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


# -- brains of one shape train as one batched step ---------------------------------------------


class ScriptedTogether:
    """Stands in for server/learning/dqn/batched.py: learners share a key by their ``shape``; a
    batched round of n costs ``seconds`` + n x ``per_member`` on the clock, and records its members
    (each learner's added transitions as they were when it ran)."""

    def __init__(self, clock: Clock, shapes: dict, seconds=0.001, per_member=0.0001):
        self.clock, self.shapes, self.seconds, self.per_member = clock, shapes, seconds, per_member
        self.groups: list[list[tuple[str, list]]] = []
        self.names: dict[int, str] = {}

    def key(self, learner) -> str | None:
        return self.shapes.get(self.names[id(learner)])

    def train(self, learners: list, batches: int) -> list:
        self.groups.append([(self.names[id(lr)], list(lr.added), batches) for lr in learners])
        self.clock.now += self.seconds + self.per_member * len(learners)
        for learner in learners:
            learner.rounds += 1
        share = (self.seconds + self.per_member * len(learners)) / len(learners)
        return [RoundOutcome(0.5, 1, 4, share) for _ in learners]


def grouped_trainer(
    shapes: dict, measured: bool = True, **kw
) -> tuple[Trainer, Clock, dict, ScriptedTogether]:
    """Brains of 1 ms rounds alone; ``measured``: as if each shape's first round had run."""
    trainer, clock, learners = trainer_with(**{name: (0.001, []) for name in shapes})
    together = ScriptedTogether(clock, shapes, **kw)
    trainer._together = Together(together.key, together.train)
    run_all(trainer)  # the Creates
    together.names = {id(learner): name for name, learner in learners.items()}
    if measured:
        trainer._member_seconds = {shape: 0.001 for shape in shapes.values() if shape}
    return trainer, clock, learners, together


def members(together: ScriptedTogether) -> list[list[str]]:
    return [sorted(name for name, _, _ in group) for group in together.groups]


def test_due_rounds_of_brains_of_one_shape_run_as_one_batched_step() -> None:
    shapes = {"first": "x", "a": "x", "b": "x", "c": "x", "other": "y", "alone": None}
    trainer, _, learners, together = grouped_trainer(shapes, measured=False)
    for agent in shapes:
        trainer.accept(Add(agent, 1, f"{agent}-t"))
        trainer.accept(Train(agent, 1))
    answers = run_all(trainer)
    # The shape's first round runs alone, measured; then the others of its shape as one.
    # "other" and "alone" have no partner.
    assert members(together) == [["a", "b", "c"]]
    trained = [m for m in answers if isinstance(m, Trained)]
    assert sorted(m.agent for m in trained) == sorted(shapes)  # every round answered once
    assert all(m.snapshot is not None for m in trained)  # no round of theirs is left queued
    # Each member's transitions queued before its round were taken before it ran.
    assert all(added == [f"{name}-t"] for name, added, _ in together.groups[0])
    assert all(learners[name].rounds == 1 for name in shapes)


def test_brains_whose_rounds_are_heavy_train_alone() -> None:
    """A batched round is not cut into slices: rounds that take more than half of
    GROUP_SLICE_S alone are never batched, so a light brain is not held up behind them."""
    shapes = {name: "big" for name in "abcd"}
    trainer, clock, learners = trainer_with(**{n: (GROUP_SLICE_S * 0.6, []) for n in shapes})
    together = ScriptedTogether(clock, shapes)
    trainer._together = Together(together.key, together.train)
    run_all(trainer)
    together.names = {id(learner): name for name, learner in learners.items()}
    for _ in range(3):
        for agent in shapes:
            trainer.accept(Train(agent, 1))
    run_all(trainer)
    assert together.groups == [] and all(learners[n].rounds == 3 for n in shapes)


def test_a_batched_rounds_time_is_shared_by_its_members_and_a_light_brain_is_not_starved():
    """64 brains of one shape with rounds always due, beside a brain of a shape of its own:
    each member is charged its share of a batched step, so every brain gets an equal share of
    the trainer's time, as without batching. The lone brain's 1 ms round goes about once for
    every 6.4 rounds of each member (a 10 ms step of 64 is 0.16 ms a member)."""
    shapes = {f"m{i}": "x" for i in range(64)} | {"lone": "y"}
    trainer, _, learners, together = grouped_trainer(shapes, seconds=0.01, per_member=0.0)
    for _ in range(20):
        for agent in shapes:
            trainer.accept(Train(agent, 1))
    order = [m.agent for m in run_all(trainer) if isinstance(m, Trained)]
    assert all(learners[name].rounds == 20 for name in shapes)
    last_member = max(i for i, agent in enumerate(order) if agent != "lone")
    lone_meanwhile = order[:last_member].count("lone")
    assert 2 <= lone_meanwhile <= 5, lone_meanwhile  # 20 / 6.4, give or take the first steps
    # Once the step's time is known, most steps are of all 64 at once.
    assert [len(group) for group in together.groups].count(64) >= 15, together.groups


def test_a_round_waits_for_the_work_queued_before_it_and_folded_rounds_go_with_their_like():
    shapes = {"a": "x", "saving": "x", "folded": "x", "folded2": "x"}
    trainer, _, _, together = grouped_trainer(shapes)
    trainer.accept(Train("a", 1))
    trainer.accept(Save("saving", 1, 1, "/nonexistent", {}, False))  # its checkpoint first
    trainer.accept(Train("saving", 1))
    trainer.accept(Train("folded", 1, 3))
    trainer.accept(Train("folded2", 1, 3))
    run_all(trainer)
    assert ["folded", "folded2"] in members(together)
    assert all(batches == 3 for name, _, batches in together.groups[0] if "folded" in name)
    assert all("saving" not in names or "a" not in names for names in members(together))


@pytest.mark.parametrize("others", [["b"], ["b", "c"]], ids=["alone", "with another"])
def test_a_brain_that_fails_as_it_would_join_fails_alone_and_the_round_still_runs(others):
    shapes = {name: "x" for name in ["a", *others]}
    trainer, _, learners, together = grouped_trainer(shapes)

    def broken(hp) -> None:
        raise MemoryError("Unable to allocate 4.5 PiB for an array")

    learners["b"].configure = broken
    trainer.accept(Train("a", 1))
    trainer.accept(Configure("b", 1, {"Gamma": 0.5}))
    trainer.accept(Train("b", 1))
    for other in others[1:]:
        trainer.accept(Train(other, 1))
    answers = run_all(trainer)
    assert [m.agent for m in answers if isinstance(m, BrainFailed)] == ["b"]
    trained = sorted(m.agent for m in answers if isinstance(m, Trained))
    assert trained == sorted(["a", *others[1:]])  # every round that was due is answered
    assert members(together) == ([["a", "c"]] if "c" in others else [])


def test_a_batched_round_takes_as_many_members_as_fit_in_its_slice() -> None:
    shapes = {f"m{i}": "x" for i in range(64)}
    # A member's round takes 10 ms: GROUP_SLICE_S fits 5 of them.
    trainer, _, _, together = grouped_trainer(shapes, seconds=0.0, per_member=0.01)
    for _ in range(3):
        for agent in shapes:
            trainer.accept(Train(agent, 1))
    run_all(trainer)
    sizes = [len(group) for group in together.groups]
    assert sizes[0] == round(GROUP_SLICE_S / 0.001)  # by the shape's first round: 1 ms
    assert max(sizes[1:]) == round(GROUP_SLICE_S / 0.01), sizes


def test_brains_trained_batched_in_a_trainer_end_as_each_would_trained_alone() -> None:
    """Real learners: eight brains of one shape in a training process's Trainer, their rounds
    batched, against the same messages in a Trainer that runs every round alone."""
    hp = Hyperparameters(batch_size=8, buffer_size=64, epochs=2, nodes=16).to_wire()
    batched, alone = new_trainer(torch.device("cpu")), new_trainer(torch.device("cpu"))
    alone._together = None
    rng = np.random.default_rng(0)
    agents = [f"b{i}" for i in range(8)]
    messages = [Create(agent, 1, hp, 4, seed) for seed, agent in enumerate(agents)]
    for _ in range(6):
        for agent in agents:
            for _ in range(4):
                obs, after = rng.random(4, np.float32), rng.random(4, np.float32)
                step = Transition(
                    obs, 0, int(rng.integers(1, 9)), float(rng.random()), after, False
                )
                messages.append(Add(agent, 1, step.packed()))
            messages.append(Train(agent, 1))
    for trainer in (batched, alone):
        for message in messages:
            trainer.accept(message)
    answers = {id(trainer): run_all(trainer) for trainer in (batched, alone)}
    assert batched._member_seconds, "no round ran batched"
    losses = {
        key: {a: [m.loss for m in found if isinstance(m, Trained) and m.agent == a] for a in agents}
        for key, found in answers.items()
    }
    for agent in agents:
        assert len(losses[id(batched)][agent]) == 5  # the first Train found 4 of a batch of 8
        assert losses[id(batched)][agent] == pytest.approx(losses[id(alone)][agent], rel=1e-4)
    for agent in agents:
        together, solo = batched.slots[agent].learner, alone.slots[agent].learner
        assert together.rounds == solo.rounds
        for a, b in zip(together.net.parameters(), solo.net.parameters(), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


# -- every Save is answered once ----------------------------------------------------------------
# The engine marks a brain as saving from its Save until it hears Saved or SaveFailed
# (server/brains/registry.py): a Save never answered kept autosave, the stop's save and every later
# SaveBrain from the brain for good.

HP = Hyperparameters(batch_size=2, buffer_size=8, epochs=1).to_wire()


def add(agent: str, generation: int) -> Add:
    f = np.ones(4, np.float32)
    return Add(agent, generation, Transition(f, 0, 1, 0.5, f, False).packed())


class Saves:
    """Save messages for brains in ``folder``, each with a request of its own."""

    def __init__(self, folder: Path):
        self.folder, self.requests = folder, itertools.count(1)

    def __call__(self, agent: str, generation: int, step: int = 0) -> Save:
        meta = {"step": step, "saved_at": "now"}
        return Save(agent, generation, next(self.requests), str(self.folder / agent), meta, True)


@pytest.mark.parametrize("built", [True, False], ids=["its-learner-built", "still-to-build"])
def test_a_save_asked_before_a_reset_is_written_by_the_learner_it_was_asked_of(
    tmp_path, built
) -> None:
    """The dashboard's Save, then its Reset: the checkpoint is of the brain as it was."""
    trainer, saves = new_trainer(torch.device("cpu")), Saves(tmp_path)
    trainer.accept(Create("a", 1, HP, 4, 0))
    if built:
        assert [type(m) for m in run_all(trainer)] == [Created]
    for _ in range(3):
        trainer.accept(add("a", 1))
    trainer.accept(Train("a", 1))  # given up: nobody waits for the old learner's rounds
    save = saves("a", 1, step=3)
    assert trainer.accept(save) == []
    assert trainer.accept(Create("a", 2, HP, 4, 0)) == []  # the reset
    answers = run_all(trainer)
    [saved] = [m for m in answers if getattr(m, "request", None) == save.request]
    assert isinstance(saved, Saved) and saved.generation == 1, saved
    assert saved.buffer_fill == 3  # the old learner's transitions
    assert checkpoints.read_meta(Path(saved.checkpoint))["step"] == 3
    # Then the new learner, and nothing more of the old one.
    assert answers[-1] == Created("a", 2, answers[-1].snapshot)
    assert [type(m) for m in answers] == [Created] * (not built) + [Saved, Created]
    assert not trainer.retired and trainer.slots["a"].generation == 2


@pytest.mark.parametrize("forget", [True, False], ids=["deleted", "evicted"])
def test_a_save_overtaken_by_a_drop_fails_and_says_why(tmp_path, forget) -> None:
    trainer, saves = new_trainer(torch.device("cpu")), Saves(tmp_path)
    trainer.accept(Create("a", 1, HP, 4, 0))
    run_all(trainer)
    first, second = saves("a", 1), saves("a", 2)
    trainer.accept(first)
    trainer.accept(Create("a", 2, HP, 4, 0))  # the first waits with the old learner
    trainer.accept(second)
    answers = trainer.accept(Drop("a", forget=forget))
    assert answers == [
        SaveFailed("a", 1, first.request, DROPPED),
        SaveFailed("a", 2, second.request, DROPPED),
    ]
    assert not trainer.has_work and run_all(trainer) == []
    assert not (tmp_path / "a").exists()  # nothing written for a brain that is gone


def test_a_save_overtaken_by_a_load_fails_and_the_load_reads_its_checkpoint(tmp_path) -> None:
    trainer, saves = new_trainer(torch.device("cpu")), Saves(tmp_path)
    trainer.accept(Create("a", 1, HP, 4, 0))
    trainer.accept(saves("a", 1))
    [_, saved] = run_all(trainer)
    trainer.accept(add("a", 1))
    late = saves("a", 1)
    trainer.accept(late)
    # Written first, the late checkpoint would rotate away the one the Load is to read.
    load = Load("a", 2, HP, 4, 0, saved.checkpoint)
    assert trainer.accept(load) == [SaveFailed("a", 1, late.request, REPLACED_BY_LOAD)]
    assert [type(m) for m in run_all(trainer)] == [Created]
    assert checkpoints.newest(tmp_path / "a") == Path(saved.checkpoint)


def test_a_learner_that_fails_to_build_fails_the_saves_behind_it(tmp_path) -> None:
    trainer, saves = new_trainer(torch.device("cpu")), Saves(tmp_path)
    trainer.accept(Load("a", 1, HP, 4, 0, str(tmp_path / "a" / "ckpt-000001")))  # not there
    save = saves("a", 1)
    trainer.accept(save)
    failed, unsaved = run_all(trainer)
    assert isinstance(failed, BrainFailed) and failed.generation == 1
    assert unsaved == SaveFailed("a", 1, save.request, f"its learner failed: {failed.problem}")


def test_every_save_is_answered_once_whatever_overtakes_it(tmp_path) -> None:
    """Random work on two brains (builds, resets, loads of good and missing checkpoints,
    drops, rounds), worked in random bits, then the stop: each Save has one answer."""
    rng = random.Random(25)
    trainer, saves = new_trainer(torch.device("cpu")), Saves(tmp_path)
    generations = itertools.count(1)
    current = {"a": 0, "b": 0}  # 0: no learner asked for yet
    asked, answers = [], []
    kinds = ["create", "load", "add", "train", "save", "drop", "evict", "work"]
    for _ in range(400):
        agent = rng.choice("ab")
        kind = rng.choices(kinds, weights=[3, 2, 10, 4, 5, 1, 1, 12])[0]
        if kind == "create":
            current[agent] = next(generations)
            message = Create(agent, current[agent], HP, 4, 0)
        elif kind == "load":
            current[agent] = next(generations)
            newest = checkpoints.newest(tmp_path / agent)
            path = newest or tmp_path / agent / "ckpt-000999"  # missing: its build fails
            message = Load(agent, current[agent], HP, 4, 0, str(path))
        elif kind in ("drop", "evict"):
            message = Drop(agent, forget=kind == "drop")
        elif kind == "work":
            answers += trainer.work() if trainer.has_work else []
            continue
        else:
            message = {"add": add, "train": Train, "save": saves}[kind](agent, current[agent])
            if kind == "save":
                asked.append(message.request)
        answers += trainer.accept(message)
    trainer.close()
    answers += run_all(trainer)
    answered = sorted(m.request for m in answers if isinstance(m, Saved | SaveFailed))
    assert answered == sorted(asked)
    written = [m for m in answers if isinstance(m, Saved)]
    assert len(written) > len(asked) / 3, (len(written), len(asked))  # most are written


async def test_a_save_then_a_reset_from_the_dashboard_leave_the_brain_saveable(
    tmp_path, recorder_factory, monkeypatch
) -> None:
    """SaveBrain and ResetBrain back to back, both in the trainer's queue before it works
    (it is held at its start until both were sent): each later SaveBrain is answered, and
    the brain is not shown unsaved for good."""
    gate = TrainerGate(tmp_path, monkeypatch)
    state = tmp_path / "state"
    engine = EmbeddedEngine(["--state-dir", str(state), "--autosave-seconds", "0"])
    engine.start()
    try:
        await gate.held()
        rec: Recorder = await recorder_factory(engine.url)
        agent = unique_agent("save-reset")
        for i in range(5):
            await rec.learn(transition(agent, PreviousObservations=None if i else "1011"))
        # Sent (not answered) before the Reset is: one connection's events are handled in
        # the order they arrive, so the Save is asked of the learner before the reset's.
        save = asyncio.get_running_loop().create_future()
        await rec.sio.emit("SaveBrain", {"Agent": agent}, callback=save.set_result)
        reset = await rec.call("ResetBrain", {"Agent": agent})
        assert "Errors" not in reset, reset
        gate.open()
        await rec.trainers_running()
        first = await asyncio.wait_for(save, EVENT_TIMEOUT_S)
        assert "Errors" not in first and "saved to" in first["Message"], first
        written = Path(first["Message"].split("saved to ")[1].split(" (")[0])
        assert checkpoints.read_meta(written)["step"] == 5  # the brain before its reset
        again = await rec.call("SaveBrain", {"Agent": agent})
        assert "Errors" not in again and "saved to" in again["Message"], again
        brain = await rec.brain(agent)
        assert (brain["Step"], brain["Unsaved"]) == (0, False), brain
    finally:
        stop_cleanly(engine)
