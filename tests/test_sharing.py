"""server/service/sharing.py: one learner that several engines (gateways) share, driven in-process
with a real Trainer and real learners, two engine names and a clock the test moves."""

import asyncio
from pathlib import Path

import numpy as np
import pytest
import torch

from protocol.hyperparameters import DEFAULT_HYPERPARAMETERS
from server.common.messages import (
    Add,
    BrainFailed,
    Counters,
    Create,
    Created,
    Drop,
    Load,
    Save,
    Saved,
    SaveFailed,
    Stop,
    Totals,
    Train,
    Trained,
    Transition,
)
from server.learning.trainer import new_trainer
from server.service import sharing
from server.service.sharing import SharedBrains

HP = DEFAULT_HYPERPARAMETERS.model_copy(update={"batch_size": 4, "epochs": 1}).to_wire()
WIDTH = 4


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def brains(clock) -> SharedBrains:
    from protocol.hyperparameters import Hyperparameters

    return SharedBrains(new_trainer(torch.device("cpu")), Hyperparameters.model_validate, clock)


def create(generation: int, agent: str = "Guard", **changes) -> Create:
    hp = {**HP, **changes.pop("hp", {})}
    return Create(agent, generation, hp, changes.pop("obs_width", WIDTH), 7, **changes)


def add(generation: int, agent: str = "Guard") -> Add:
    obs = np.arange(WIDTH, dtype=np.float32)
    return Add(agent, generation, Transition(obs, 1, 2, 1.0, obs + 1, False).packed())


def drain(brains: SharedBrains) -> list:
    """Work the trainer until it is idle; every answer, routed."""
    routed = []
    while brains.trainer.has_work:
        routed += brains.answered(brains.trainer.work())
    return routed


def to(routed: list, engine: str, kind: type) -> list:
    return [answer for whom, answer in routed if whom == engine and isinstance(answer, kind)]


def joined(brains: SharedBrains) -> None:
    """Engine A made 'Guard' (its generation 5) and engine B joined it (its generation 9)."""
    assert brains.accept("A", create(5)) == []
    [created] = to(drain(brains), "A", Created)
    assert created.generation == 5
    [(whom, joined)] = brains.accept("B", create(9))
    assert whom == "B" and isinstance(joined, Created) and joined.generation == 9


def test_a_second_engine_joins_the_learner_and_both_hear_every_round(brains) -> None:
    joined(brains)
    for _ in range(3):
        brains.accept("A", add(5))
        brains.accept("B", add(9))
    drain(brains)
    assert len(brains.trainer.slots) == 1  # one learner for both
    assert len(brains.trainer.slots["Guard"].learner.buffer) == 6

    brains.accept("A", Train("Guard", 5))
    routed = drain(brains)
    [mine], [theirs] = to(routed, "A", Trained), to(routed, "B", Trained)
    assert (mine.generation, mine.asked) == (5, True)
    assert (theirs.generation, theirs.asked) == (9, False)
    assert theirs.snapshot is not None  # B answers from the round's weights

    totals = {whom: t.counters for whom, t in brains.totals() if isinstance(t, Totals)}
    assert (
        totals["A"]
        == totals["B"]
        == Counters(step=6, model_version=1, train_step=1, buffer_fill=6, stored=6)
    )
    assert brains.totals() == []  # told once, until they change again


def test_every_engine_of_a_shared_brain_counts_the_demonstrations_any_of_them_stored(
    brains,
) -> None:
    joined(brains)
    shown = add(5)
    brains.accept("A", shown._replace(transition=shown.transition._replace(demonstration=True)))
    brains.accept("B", add(9))
    drain(brains)
    assert len(brains.trainer.slots["Guard"].learner.demos) == 1
    totals = {whom: t.counters for whom, t in brains.totals() if isinstance(t, Totals)}
    assert totals["A"] == totals["B"] == Counters(2, 0, 0, 1, 2, demonstrations=1)


def test_a_joiner_goes_on_from_the_counters_its_creator_brought(brains) -> None:
    brains.accept("A", create(1, counters=Counters(40, 12, 12, 30, 30)))
    drain(brains)
    [(_, joined)] = brains.accept("B", create(2))
    assert joined.counters == Counters(40, 12, 12, 30, 30)


def test_a_joiner_that_acknowledged_more_steps_raises_the_brains_step_for_every_engine(
    brains,
) -> None:
    # After a learner is lost, each gateway restores the brain with the Step it acknowledged,
    # and which one rebuilds it is a race: the one that counted more must not stay ahead of
    # the others for ever (each engine shows the larger of its own and the learner's count).
    brains.accept("A", create(1, counters=Counters(32, 5, 5, 24, 24)))
    drain(brains)
    [(_, joined)] = brains.accept("B", create(2, counters=Counters(36, 5, 5, 24, 24)))
    assert joined.counters.step == 36
    told = {whom: t.counters.step for whom, t in brains.totals() if isinstance(t, Totals)}
    assert told == {"A": 36}  # B knows it already
    brains.accept("A", add(1))
    told = {whom: t.counters.step for whom, t in brains.totals() if isinstance(t, Totals)}
    assert told == {"A": 37, "B": 37}


def test_an_engine_that_asks_for_another_network_rebuilds_it_and_the_others_are_told(
    brains,
) -> None:
    joined(brains)
    told = brains.accept("B", create(10, hp={"Layers": 3}))
    [(whom, failed)] = told
    assert whom == "A" and isinstance(failed, BrainFailed) and failed.generation == 5
    assert "rebuilt through another gateway" in failed.problem and "Layers" in failed.problem
    [created] = to(drain(brains), "B", Created)
    assert created.generation == 10
    assert brains.accept("A", add(5)) == [] and brains.brains["Guard"].counters.step == 0
    brains.accept("A", create(6, hp={"Layers": 3}))  # A's next call of that shape joins
    assert brains.brains["Guard"].engines == {"B": 10, "A": 6}


def test_a_reset_through_one_engine_is_a_new_learner_for_all(brains) -> None:
    joined(brains)
    [(whom, failed)] = brains.accept("A", create(6))  # A holds it, asks for fresh weights
    assert whom == "B" and "a reset" in failed.problem
    assert brains.brains["Guard"].engines == {"A": 6}


def test_a_restore_of_an_engine_that_holds_the_brain_joins_instead_of_rebuilding(
    brains, tmp_path
) -> None:
    joined(brains)
    weights = brains.trainer.slots["Guard"].learner.weights().greedy
    assert brains.accept("A", create(6, weights=weights))[0][1].generation == 6
    [(_, again)] = brains.accept("B", Load("Guard", 11, HP, WIDTH, 7, str(tmp_path)))
    assert isinstance(again, Created) and again.generation == 11  # not read: it is live
    assert brains.brains["Guard"].engines == {"A": 6, "B": 11}


def test_image_brains_are_not_shared(brains) -> None:
    brains.accept("A", create(1, obs_width=0, frame_shape=(1, 8, 8)))
    [(whom, refused)] = brains.accept("B", create(2, obs_width=0, frame_shape=(1, 8, 8)))
    assert whom == "B" and isinstance(refused, BrainFailed)
    assert "image brains are not shared" in refused.problem
    assert brains.brains["Guard"].engines == {"A": 1}


def test_saves_are_answered_to_the_engine_that_asked_in_its_own_numbers(brains, tmp_path) -> None:
    joined(brains)
    for engine, generation in (("A", 5), ("B", 9)):
        brains.accept(engine, Save("Guard", generation, 1, str(tmp_path), {}, True))
    saved = [(whom, a) for whom, a in drain(brains) if isinstance(a, Saved)]
    assert sorted((whom, a.request, a.generation) for whom, a in saved) == [
        ("A", 1, 5),
        ("B", 1, 9),
    ]
    [(whom, stale)] = brains.accept("B", Save("Guard", 8, 2, str(tmp_path), {}, True))
    assert whom == "B" and isinstance(stale, SaveFailed) and stale.request == 2


def test_a_silent_engine_is_let_go_of_and_a_brain_nobody_holds_is_dropped_later(
    brains, clock
) -> None:
    joined(brains)
    clock.now += sharing.ENGINE_SILENT_S / 2
    brains.hear("B")
    clock.now += sharing.ENGINE_SILENT_S / 2 + 1
    assert brains.sweep() == {"A"}
    assert brains.brains["Guard"].engines == {"B": 9}
    brains.accept("B", Stop())
    assert brains.brains["Guard"].engines == {}
    clock.now += sharing.ORPHAN_S - 1
    brains.sweep()
    assert "Guard" in brains.trainer.slots  # a gateway that restarts finds it
    clock.now += 2
    brains.sweep()
    assert brains.brains == {} and brains.trainer.slots == {}


def test_a_stopping_engine_that_held_a_brain_alone_gives_up_its_rounds_but_saves_it(
    brains, tmp_path
) -> None:
    brains.accept("A", create(1))
    drain(brains)
    for _ in range(4):
        brains.accept("A", add(1))
    for _ in range(3):
        brains.accept("A", Train("Guard", 1))
    brains.accept("A", Save("Guard", 1, 3, str(tmp_path), {}, True))
    brains.accept("A", Train("Guard", 1))
    brains.accept("A", Stop())
    routed = drain(brains)
    assert to(routed, "A", Trained) == []
    [saved] = to(routed, "A", Saved)
    assert saved.request == 3 and saved.buffer_fill == 4


def test_an_eviction_lets_go_while_a_delete_drops_the_learner_for_every_engine(brains) -> None:
    joined(brains)
    assert brains.accept("A", Drop("Guard", forget=False)) == []
    assert brains.brains["Guard"].engines == {"B": 9}
    brains.accept("A", create(6))  # its next call brings it back: it joins again
    [(whom, failed)] = brains.accept("A", Drop("Guard"))
    assert whom == "B" and "deleted" in failed.problem
    assert brains.brains == {} and brains.trainer.slots == {}


async def test_a_learner_actor_tells_an_engine_it_had_let_go_of_once_it_collects_again() -> None:
    """The actor's body (server/cluster.LearnerHost) is plain Python: no Ray needed here."""
    from server.common.channel import FrameDecoder, encode
    from server.service.cluster import LearnerHost

    host = LearnerHost("cpu", 1)
    host.deliver("A", encode([create(1)]))
    incarnation, _, frame, _, let_go = await host.collect("A", 30.0)
    [created] = FrameDecoder().feed(frame)
    assert isinstance(created, Created) and not let_go
    host._brains.heard["A"] -= sharing.ENGINE_SILENT_S + 1  # as if A had been silent since
    host._collected["A"] -= sharing.ENGINE_SILENT_S + 1
    async with asyncio.timeout(30):  # the actor's next look lets go of it
        while host._brains.brains["Guard"].engines:
            await asyncio.sleep(0.02)
    again = await host.collect("A", 5.0)
    assert again[0] == incarnation and again[4] is True  # told, once
    assert (await host.collect("A", 0.0))[4] is False


def test_checkpoints_asked_of_a_learner_that_goes_fail_for_whoever_asked(brains, tmp_path) -> None:
    joined(brains)
    brains.accept("B", Save("Guard", 9, 4, str(tmp_path), {}, True))  # queued, not yet written
    routed = brains.accept("A", Drop("Guard"))
    [failed] = to(routed, "B", SaveFailed)
    assert (failed.request, failed.generation) == (4, 9)
    assert to(routed, "B", BrainFailed)


def answers_to_save(routed: list, engine: str, request: int) -> list:
    return [a for a in to(routed, engine, Saved | SaveFailed) if a.request == request]


def test_checkpoints_asked_before_a_reset_are_written_by_the_old_learner_and_said_saved(
    brains, tmp_path
) -> None:
    # The dashboard's Save, then Reset, through either gateway: the trainer writes each Save
    # with the learner it was asked of before it builds the new one, so each gateway must
    # hear that it was saved, once, and not a failure while its checkpoint is on disk.
    joined(brains)
    brains.accept("A", Save("Guard", 5, 1, str(tmp_path / "a"), {}, True))
    brains.accept("B", Save("Guard", 9, 2, str(tmp_path / "b"), {}, True))
    routed = brains.accept("A", create(6))  # A resets it
    routed += drain(brains)
    [a_saved] = answers_to_save(routed, "A", 1)
    [b_saved] = answers_to_save(routed, "B", 2)
    for saved, generation in ((a_saved, 5), (b_saved, 9)):
        assert isinstance(saved, Saved) and saved.generation == generation
        assert Path(saved.checkpoint).exists()
    assert to(routed, "B", BrainFailed)  # B is told of the reset as well
    [created] = to(routed, "A", Created)
    assert created.generation == 6


def test_checkpoints_overtaken_by_a_load_or_a_delete_fail_once_for_whoever_asked(
    brains, tmp_path
) -> None:
    joined(brains)
    brains.accept("A", Save("Guard", 5, 1, str(tmp_path), {}, True))
    # B loads another network's checkpoint: the trainer fails A's save, since a newer
    # checkpoint would rotate away the one the Load reads.
    load = Load("Guard", 10, {**HP, "Layers": 3}, WIDTH, 7, str(tmp_path / "ckpt-1"))
    routed = brains.accept("B", load)
    brains.accept("B", Save("Guard", 10, 2, str(tmp_path), {}, True))
    routed += brains.accept("B", Drop("Guard"))
    routed += drain(brains)
    [a_failed] = answers_to_save(routed, "A", 1)
    assert isinstance(a_failed, SaveFailed) and a_failed.generation == 5
    assert "checkpoint" in a_failed.problem
    [b_failed] = answers_to_save(routed, "B", 2)
    assert isinstance(b_failed, SaveFailed) and "deleted" in b_failed.problem
    assert brains.trainer.slots == {} and brains._saves == {}


def test_a_brain_let_go_of_before_its_learner_was_built_is_built_for_whoever_comes_back(
    brains, clock
) -> None:
    # A gateway that made a brain stops (or is let go of for its silence) before the actor
    # built its learner: the build goes ahead without its rounds, so a gateway that comes
    # back (or another one) hears Created, rather than waiting for it for ever.
    brains.accept("A", create(1))
    for _ in range(4):
        brains.accept("A", add(1))
    brains.accept("A", Train("Guard", 1))
    brains.accept("A", Stop())
    routed = drain(brains)
    assert to(routed, "A", Created) == [] and to(routed, "A", Trained) == []
    assert brains.brains["Guard"].counters.model_version == 0  # its round was given up
    [(whom, created)] = brains.accept("B", create(2))
    assert whom == "B" and isinstance(created, Created) and created.generation == 2
    assert created.counters.step == 4


def test_an_engine_that_joins_a_learner_whose_builder_left_hears_created(brains) -> None:
    brains.accept("A", create(1))
    brains.accept("A", Drop("Guard", forget=False))  # evicted before its learner was built
    assert brains.accept("B", create(2)) == []  # it hears Created once it is built
    [created] = to(drain(brains), "B", Created)
    assert created.generation == 2


def test_a_checkpoint_asked_of_a_learner_that_fails_to_build_fails_once(brains, tmp_path) -> None:
    brains.accept("A", Load("Guard", 1, HP, WIDTH, 7, str(tmp_path / "ckpt-9")))  # not there
    brains.accept("A", Save("Guard", 1, 3, str(tmp_path), {}, True))
    routed = drain(brains)
    assert to(routed, "A", BrainFailed)
    [failed] = answers_to_save(routed, "A", 3)
    assert isinstance(failed, SaveFailed) and "failed" in failed.problem
    assert brains._saves == {}
