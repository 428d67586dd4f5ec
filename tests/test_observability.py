"""Watching brains train: TensorBoard event files (--logdir) and the dashboard at /, the latter
in headless Chromium (Debian's package, driven by Playwright: no browser is downloaded)."""

import asyncio
import importlib.resources
from pathlib import Path

import pytest
from harness import Recorder, stop_cleanly, transition, unique_agent
from needs import CHROMIUM, needs_chromium

from clients.embedded import EmbeddedEngine
from server.brains.metrics import Tally, TensorBoard, scalars
from server.storage import checkpoints

# As the machine's own probe runs it: no sandbox (root), no GPU, and none of the background
# traffic this closed network would refuse.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def test_a_tally_takes_a_window_of_means_and_episodes() -> None:
    tally = Tally()
    assert tally.take("a", 0, 0, 0, 0.0) is None  # nothing happened
    for reward in [1.0, 0.0, 2.0]:
        tally.transition(reward)
    tally.episode(2, 1.0, 2)
    tally.answered(0.5)
    tally.answered(1.5)
    tally.round(0.2, 3.0)
    second = tally.take("a", 3, 1, 40, 0.1)
    assert (second.reward, second.max_q, second.loss, second.round_ms) == (1.0, 1.0, 0.2, 3.0)
    assert second.episodes == [(2, 1.0, 2)]
    tags = {tag: value for tag, value, _ in scalars(second, 1.0)}
    assert tags["episode/return"] == 1.0 and tags["rounds_per_s"] == 1.0
    assert tags["buffer_fill"] == 40 and tags["epsilon"] == pytest.approx(0.1)
    assert tally.take("a", 3, 1, 40, 0.1) is None  # a fresh window


async def play(rec: Recorder, agent: str, calls: int, episode: int = 10, epochs: int = 1) -> None:
    for i in range(calls):
        payload = transition(agent, BatchSize=8, Epochs=epochs, Reward=float(i % 3))
        payload["Done"] = i % episode == episode - 1
        if i:  # the first says where it starts; after each Done a call starts the next
            del payload["PreviousObservations"]
        await rec.learn(payload)


def test_a_run_is_named_by_its_agent_unless_a_file_system_would_merge_or_misread_it() -> None:
    taken: dict[str, str] = {}
    run_of = TensorBoard.run_of
    assert run_of("Guard", taken) == "Guard"
    assert run_of("Guard", taken) == "Guard"  # the same brain, the same run
    assert run_of("guard", taken) == checkpoints.file_key("guard")  # folds onto Guard's
    assert run_of("..", taken) == checkpoints.file_key("..")
    assert run_of(" Guard", taken) == checkpoints.file_key(" Guard")


async def test_logdir_gets_one_run_per_brain_that_tensorboard_reads(tmp_path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    engine = EmbeddedEngine(["--logdir", str(tmp_path / "runs")])
    engine.start()
    agents = [unique_agent("logged"), unique_agent("logged")]
    try:
        rec = await Recorder(engine.url).connect()
        await rec.trainers_running()  # so that both brains answer from trained weights
        for agent in agents:
            await play(rec, agent, 60)
        await rec.next("ReceiveLoss")
        await rec.disconnect()
        # The answering process writes the event files without torch (README: it never
        # imports it); its training process, a child of its own, does. Its writers open at
        # their first second: wait until one wrote.
        for _ in range(100):
            if list((tmp_path / "runs").glob("*/events.out.tfevents.*")):
                break
            await asyncio.sleep(0.1)
        assert list((tmp_path / "runs").glob("*/events.out.tfevents.*"))
        loaded = Path(f"/proc/{engine.process.pid}/maps").read_text()
        assert "libtorch" not in loaded
    finally:
        stop_cleanly(engine)  # the last second is written, and the files closed
    for agent in agents:
        events = EventAccumulator(str(tmp_path / "runs" / agent))
        events.Reload()
        tags = set(events.Tags()["scalars"])
        assert tags >= {
            "loss",
            "reward",
            "episode/return",
            "episode/length",
            "epsilon",
            "max_q",
            "buffer_fill",
            "rounds_per_s",
            "round_ms",
        }, tags
        # 60 calls in episodes of 10: the first has 10 transitions, each later one 9 (its
        # first call starts it and stores nothing); returns are their rewards' sums.
        lengths = [int(e.value) for e in events.Scalars("episode/length")]
        assert lengths[:2] == [10, 9], lengths
        assert [e.value for e in events.Scalars("episode/return")][0] == 9.0


def shown(brain: dict) -> dict[str, str]:
    """A brain's counters as the dashboard should show them, from its GetStatus entry."""
    saved = brain["SavedAt"]
    return {
        "Step": str(brain["Step"]),
        "ModelVersion": str(brain["ModelVersion"]),
        "TrainStep": str(brain["TrainStep"]),
        "LastLoss": "–" if brain["LastLoss"] is None else "(a number)",  # compared below
        "BufferFill": str(brain["BufferFill"]),
        "Demonstrations": str(brain["Demonstrations"]),
        "PendingRounds": str(brain["PendingRounds"]),
        "Clients": str(brain["Clients"]),
        "Saved": f"{saved}{' (changed since)' if brain['Unsaved'] else ''}" if saved else "not yet",
        "Memory": f"{brain['MemoryBytes'] / 2**20:.1f} MiB",
    }


async def counters_on(card) -> dict[str, str]:
    """The counters the brain's card shows, as text: what a user reads."""
    rows = {}
    for pair in await card.locator("dl.counters > div").all():
        rows[await pair.locator("dt").inner_text()] = await pair.locator("dd").inner_text()
    return rows


async def settled(rec: Recorder, agent: str) -> dict:
    """The brain's status once its rounds are done, so that its numbers stay as they are."""
    async with asyncio.timeout(30):
        while (brain := await rec.brain(agent))["PendingRounds"]:
            await asyncio.sleep(0.05)
    return brain


def loss_shown(rows: dict[str, str]) -> float | None:
    try:
        return float(rows["LastLoss"])
    except (KeyError, ValueError):  # no card yet, or "–": no loss yet
        return None


async def shows(card, brain: dict, timeout: float = 20) -> dict[str, str]:
    """Wait until the card shows ``brain``'s counters (it asks GetStatus every 2 s)."""
    expected, rows = shown(brain), {}
    try:
        async with asyncio.timeout(timeout):
            while rows != expected:
                await asyncio.sleep(0.1)
                rows = await counters_on(card)
                if loss_shown(rows) == pytest.approx(brain["LastLoss"], rel=1e-3):
                    rows["LastLoss"] = "(a number)"  # toPrecision(4): four significant digits
    except TimeoutError:
        raise AssertionError(f"the page shows {rows}, GetStatus says {expected}") from None
    return rows


@needs_chromium()
async def test_the_dashboard_shows_a_brain_train_and_saves_it(tmp_path) -> None:
    from playwright.async_api import async_playwright

    engine = EmbeddedEngine(["--state-dir", str(tmp_path)])
    engine.start()
    agent = unique_agent("watched")
    try:
        async with async_playwright() as playwright:
            browser = await playwright.chromium.launch(
                executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True
            )
            page = await browser.new_page(viewport={"width": 1100, "height": 700})
            await page.goto(engine.url + "/")
            await page.wait_for_selector("#connection.ok", timeout=20_000)
            assert await page.locator("#connection").inner_text() == "connected"
            assert await page.locator("#empty").is_visible()
            rec = await Recorder(engine.url).connect()
            await rec.trainers_running()
            await play(rec, agent, 40, epochs=2)  # so TrainStep and ModelVersion differ
            # The brain appears, with the numbers GetStatus gives ...
            card = page.locator(f"section[data-agent='{agent}']")
            await card.wait_for(timeout=20_000)
            assert not await page.locator("#empty").is_visible()
            brain = await settled(rec, agent)
            assert brain["ModelVersion"] > 0 and brain["LastLoss"] is not None, brain
            await shows(card, brain)
            assert await card.locator(".state").inner_text() == "training"
            hp = brain["Hyperparameters"]
            assert await card.locator(".hp").inner_text() == (
                f"{hp['Layers']} x {hp['Nodes']} {hp['Activation']}, {hp['MaxActions']} "
                f"actions, buffer {hp['BufferSize']}, batch {hp['BatchSize']}, "
                f"{hp['Epochs']} epochs, lr {hp['LearningRate']}, gamma {hp['Gamma']}"
            )
            # ... and its loss chart gains points, a second at a time, while it trains.
            points = f"(window.dashboard.series[{agent!r}] || {{loss: []}}).loss.length"
            await page.wait_for_function(f"{points} >= 1", timeout=20_000)
            first = await page.evaluate(points)
            await play(rec, agent, 40, epochs=2)
            for _ in range(3):  # a player's moves, counted apart (protocol 1.2)
                await rec.learn(transition(agent, BatchSize=8, Epochs=2, Demonstration=True))
            await page.wait_for_function(f"{points} > {first}", timeout=20_000)
            trained = await settled(rec, agent)
            assert trained["Step"] > brain["Step"]  # (a call after each Done stores nothing)
            assert trained["Demonstrations"] == 3
            await shows(card, trained)
            # The Save button writes a checkpoint, and the page says so and shows when.
            await card.locator("button[data-event=SaveBrain]").click()
            said = page.locator("#said")
            await said.filter(has_text="saved to").wait_for(timeout=20_000)
            saved = await rec.brain(agent)
            assert saved["SavedAt"] and not saved["Unsaved"], saved
            rows = await shows(card, saved)
            assert rows["Saved"] == saved["SavedAt"]
            assert checkpoints.newest(checkpoints.folder_for(tmp_path, agent)) is not None
            await browser.close()
            await rec.disconnect()
    finally:
        stop_cleanly(engine)


def test_the_page_and_its_files_ship_in_the_package() -> None:
    static = Path(str(importlib.resources.files("server"))) / "static"
    for name in ("dashboard/index.html", "dashboard/dashboard.js", "vendor/socket.io.min.js"):
        assert (static / name).is_file(), name
    assert (static / "vendor" / "socket.io-client.LICENSE").read_text().startswith("The MIT")


async def test_watch_dashboard_sends_a_second_of_every_brain_that_trained(rec, agent) -> None:
    watch = await rec.call("WatchDashboard", {})
    assert watch["Level"] == "info"
    await play(rec, agent, 20)
    async with asyncio.timeout(10):
        while True:
            second = await rec.next("ReceiveDashboard")
            mine = [b for b in second["Brains"] if b["Agent"] == agent]
            if mine and mine[0]["Rounds"]:
                break
    assert mine[0]["Loss"] is not None and mine[0]["Step"] > 0
