"""The match-to-sample game at /play/match-to-sample, in headless Chromium (Debian's package,
driven by Playwright, as the dashboard's test does): its rules against the Python world's, its
parameters, a whole game that learns, and a game that outlives its engine's restart.

``SAVE_SCREENSHOT=1`` also writes docs/browser-game.png, the page at the end of the game."""

import asyncio
import importlib.resources
import itertools
import os
import re
import tomllib
import typing
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager
from pathlib import Path, PurePosixPath

import pytest
from harness import Recorder, free_port, stop_cleanly
from needs import needs_chromium
from test_observability import CHROMIUM, CHROMIUM_ARGS

from clients.embedded import EmbeddedEngine
from clients.match_to_sample import (
    ACTION_SPACE,
    NO_ACTION,
    OBS_REDUCER,
    OPTIMAL_REWARD_RATE,
    MatchToSampleWorld,
    lights_to_observations,
)
from clients.match_to_sample_demo import Phase
from protocol.inbound import AgentName

ROOT = Path(__file__).parent.parent
PAGE = "/play/match-to-sample"
GAME_FILES = ("match-to-sample.html", "match-to-sample.js", "match-to-sample-world.js")
# Seed 2's random exploration is rewarded 15 times, with the green light on and off; the page
# then earned 15 of 15 exploitation rewards in every run measured (8 runs under 5 agent names,
# so 5 initial weights). Seed 0's exploration is rewarded 3 times, all with the green light
# off: it never shows what to do when the green light is on, and earns 2-6 of 15 (the same
# happens to a Python demo seed whose exploration is as poor). A random policy earns about 1,
# a net that never trained (the page without its lockstep) 0-1 on most seeds.
SEED = 2
LEARNED = 12  # of 15; below the measured 15 for other hardware's numerics
chromium = needs_chromium()


@pytest.fixture(scope="module")
def engine() -> Iterator[EmbeddedEngine]:
    engine = EmbeddedEngine()
    engine.start()
    yield engine
    stop_cleanly(engine)


@asynccontextmanager
async def browser_page() -> AsyncIterator:
    """A fresh Chromium page; fails the test if its scripts throw."""
    from playwright.async_api import async_playwright

    errors: list[str] = []
    async with async_playwright() as playwright:
        browser = await playwright.chromium.launch(
            executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True
        )
        page = await browser.new_page(viewport={"width": 1000, "height": 860})
        page.on("pageerror", lambda error: errors.append(str(error)))
        yield page
        await browser.close()
    assert errors == []


async def game_state(page) -> dict:
    return await page.evaluate("window.matchToSample")


async def until_over(page, timeout_ms: int) -> dict:
    await page.wait_for_function(
        "['done', 'error'].includes(window.matchToSample.phase)", timeout=timeout_ms
    )
    return await game_state(page)


def demo_line(seed: int, explore: Phase, exploit: Phase) -> str:
    """The Python demo's line for a seed (clients/match_to_sample_demo.py's _play)."""
    return (
        f"seed {seed}: explore {explore.rewards}/{explore.steps} rewards "
        f"({explore.fraction_of_optimal:.0%} of optimal), exploit "
        f"{exploit.rewards}/{exploit.steps} rewards ({exploit.fraction_of_optimal:.0%} of optimal)"
    )


def test_the_game_and_its_files_ship_in_the_package() -> None:
    static = Path(str(importlib.resources.files("server"))) / "static"
    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-data"
    ]["server"]
    for name in (*GAME_FILES, "match-to-sample.css"):
        assert (static / "play" / name).is_file(), name
        shipped = PurePosixPath("static", "play", name)
        assert any(shipped.match(p) for p in patterns), (name, patterns)
    # Everything the page loads is the engine's own: no CDN, no file that is not there.
    html = (static / "play" / "match-to-sample.html").read_text()
    loads = re.findall(r'(?:src|href)="(/static/[^"]+)"', html)
    assert "/static/vendor/socket.io.min.js" in loads, loads
    for path in loads:
        assert (static / path.removeprefix("/static/")).is_file(), path
    assert not re.search(r'(?:src|href)="(?:https?:)?//', html)


def test_the_page_checks_agent_names_as_the_protocol_does() -> None:
    pattern = typing.get_args(AgentName)[1].pattern
    script = Path(str(importlib.resources.files("server"))) / "static/play/match-to-sample.js"
    assert f"/{pattern}/" in script.read_text(), "the page's AGENT_NAME is not the protocol's"


@chromium
async def test_the_page_follows_the_python_worlds_rules(engine) -> None:
    actions = ACTION_SPACE.keys()
    every_lights = itertools.product((False, True), repeat=3)
    cases = list(itertools.product(every_lights, (NO_ACTION, *actions), actions))
    expected = []
    for lights, last, action in cases:
        world = MatchToSampleWorld(seed=0)
        world.lights, world.last_action = lights, last
        expected.append(world.reward_for(action))
    async with browser_page() as page:
        await page.goto(engine.url + PAGE + "?explore=-3")  # the rules, and no game
        js = await page.evaluate(
            """(cases) => {
              const R = window.MatchToSampleRules;
              const rewards = cases.map(([lights, last, action]) => {
                const world = new R.World(0);
                world.lights = lights;
                world.lastAction = last;
                return world.rewardFor(action);
              });
              // Only a cone touch changes the lights.
              const world = new R.World(7);
              const random = R.seededRandom("rules");
              let kept = true;
              for (let i = 0; i < 2000; i++) {
                const before = world.observations;
                const step = world.step(R.randomAction(random));
                const cone = R.locationOf(step.action) === "Cone";
                kept = kept && step.previousObservations === before;
                if (!cone) kept = kept && world.observations === before;
              }
              return {
                rewards, kept,
                names: [1, 2, 3, 4, 5, 6, 7, 8].map(R.describe),
                observations: [[true, false, true], [false, false, false]].map(
                  R.lightsToObservations),
                constants: [R.ACTIONS, R.OBS_REDUCER, R.OPTIMAL_REWARD_RATE, R.NO_ACTION],
              };
            }""",
            cases,
        )
    assert js["rewards"] == expected
    assert js["kept"]
    assert js["names"] == [ACTION_SPACE.describe(k) for k in actions]
    assert js["observations"] == [
        lights_to_observations((True, False, True)),
        lights_to_observations((False, False, False)),
    ]
    assert js["constants"] == [ACTION_SPACE.size, OBS_REDUCER, OPTIMAL_REWARD_RATE, NO_ACTION]


@chromium
async def test_a_bad_parameter_is_named_and_nothing_is_sent(engine) -> None:
    rec = await Recorder(engine.url).connect()
    before = (await rec.status())["Transitions"]
    bad = {
        "explore=-3": ('explore must be a whole number from 1 to 1000000, not "-3"',),
        "stepMs=fast": ("stepMs must be a whole number", '"fast"'),
        "exploit=2.5": ("exploit must be a whole number", '"2.5"'),
        "agent=no/slash": ("agent must be 1 to 64 characters", '"no/slash"'),
        "speed=1": ('unknown parameter "speed"', "stepMs"),
        "seed=1&seed=2": ("seed is given 2 times",),
    }
    async with browser_page() as page:
        for query, said in bad.items():
            await page.goto(f"{engine.url}{PAGE}?{query}")
            state = await until_over(page, 20_000)
            assert state["phase"] == "error", (query, state)
            status = await page.inner_text("#status")
            for words in said:
                assert words in status, (query, status)
            assert await page.get_attribute("#status", "class") == "error"
            assert await page.inner_text("#connection") == "not connected"
    assert (await rec.status())["Transitions"] == before  # no game reached the engine
    await rec.disconnect()


@chromium
async def test_the_npc_learns_in_the_browser(engine) -> None:
    agent = f"browser-match-to-sample-{SEED}"
    async with browser_page() as page:
        await page.goto(f"{engine.url}{PAGE}?stepMs=0&seed={SEED}")
        await page.locator("a[href='/']").first.wait_for()  # the pointer to the dashboard
        state = await until_over(page, 240_000)
        assert state["phase"] == "done", state["error"]
        result = await page.inner_text("#result")
        if os.environ.get("SAVE_SCREENSHOT") == "1":
            await page.screenshot(path=str(ROOT / "docs" / "browser-game.png"), full_page=True)
    explore, exploit = state["explore"], state["exploit"]
    assert (explore, exploit, state["agent"]) == (304, 30, agent)
    assert state["step"] == explore + exploit
    assert state["optimalExploitRewards"] == 15
    assert state["exploitRewards"] >= LEARNED, state
    assert state["losses"], "no ReceiveLoss drawn"
    line = demo_line(
        SEED, Phase(explore, state["exploreRewards"]), Phase(exploit, state["exploitRewards"])
    )
    assert state["finalLine"] == line
    assert line in result and f"exploit rewards {state['exploitRewards']}" in result, result
    rec = await Recorder(engine.url).connect()
    brain = await rec.brain(agent)
    await rec.disconnect()
    assert brain is not None and brain["Step"] == explore + exploit
    # Lockstep: every round the exploration scheduled (one per transition from the BatchSize-th
    # on) was done before the first exploitation move. Without it (measured: the page with its
    # waits taken out, seeds 0-4) 0 to 113 of the 271 rounds were done by the end.
    batch = brain["Hyperparameters"]["BatchSize"]
    assert brain["ModelVersion"] >= explore - batch + 1, brain
    assert brain["Hyperparameters"]["MaxActions"] == ACTION_SPACE.size
    assert brain["Hyperparameters"]["ObsReducer"] == OBS_REDUCER


@chromium
async def test_an_engine_refusal_is_shown() -> None:
    # The page sends the engine's default BufferSize, 10000: above this engine's limit.
    engine = EmbeddedEngine(["--max-buffer-size", "5000"])
    engine.start()
    try:
        async with browser_page() as page:
            await page.goto(f"{engine.url}{PAGE}?stepMs=0")
            state = await until_over(page, 30_000)
            assert state["phase"] == "error" and state["step"] == 1, state
            said = "CallLearningEngine refused: BufferSize: 10000 is above this engine's limit"
            assert said in state["error"]
            assert said in await page.inner_text("#status")
            assert said in await page.inner_text("#said")  # the ReceiveError itself
    finally:
        stop_cleanly(engine)


@chromium
async def test_the_game_waits_out_a_lost_engine_and_goes_on(tmp_path) -> None:
    port = free_port()
    args = ["--port", str(port), "--state-dir", str(tmp_path)]
    first = EmbeddedEngine(args)
    first.start()
    second = None
    try:
        async with browser_page() as page:
            await page.goto(f"{first.url}{PAGE}?stepMs=100&explore=30&exploit=4&agent=survivor")
            await page.wait_for_function("window.matchToSample.step >= 3", timeout=30_000)
            await asyncio.to_thread(stop_cleanly, first)
            # The game says so while it waits (its connection line moves on to "cannot reach
            # the engine" at the first retry, which a slow stop may already have passed).
            await page.wait_for_function(
                "document.getElementById('status').textContent"
                ".includes('connection to the engine lost')",
                timeout=20_000,
            )
            assert (await game_state(page))["phase"] == "explore"
            second = EmbeddedEngine(args)
            await asyncio.to_thread(second.start)
            state = await until_over(page, 60_000)  # Socket.IO retries with up to 5 s back-off
            assert state["phase"] == "done", state["error"]
            assert state["step"] == 34
            assert await page.inner_text("#connection") == "connected"
    finally:
        first.stop()
        if second is not None:
            stop_cleanly(second)


# A teacher's moves, then the few explorations they save (benchmarks/demonstrations.py: after
# 16 of them 50 explorations teach the NPC, where without them it takes about 304).
TAUGHT_MOVES = 16


@chromium
async def test_a_player_teaches_the_npc_with_the_keyboard_and_hands_it_over(engine) -> None:
    agent = "browser-taught"
    async with browser_page() as page:
        await page.goto(f"{engine.url}{PAGE}?teach=1&stepMs=0&seed={SEED}&agent={agent}")
        await page.wait_for_function("window.matchToSample.phase === 'teach'", timeout=30_000)
        await page.keyboard.press("Enter")  # nothing shown yet: it asks for a move first
        await page.wait_for_function(
            "document.getElementById('status').textContent.includes('at least one move')",
            timeout=10_000,
        )
        # The scripted player plays as a person who knows the task: the cone, then Bowl3,
        # jumping there when the green light (the observation's first digit) is on.
        for move in range(TAUGHT_MOVES):
            state = await game_state(page)
            if move % 2 == 0:
                key = "c"
            else:
                key = "Shift+Digit3" if state["observations"][0] == "1" else "Digit3"
            await page.keyboard.press(key)
            await page.wait_for_function(
                f"window.matchToSample.demonstrations === {move + 1}", timeout=30_000
            )
        taught = await game_state(page)
        assert taught["phase"] == "teach" and taught["teachRewards"] == TAUGHT_MOVES // 2
        await page.keyboard.press("Enter")
        state = await until_over(page, 240_000)
        assert state["phase"] == "done", state["error"]
        result = await page.inner_text("#result")
    assert (state["explore"], state["exploit"]) == (50, 30)  # the default after teaching
    assert state["step"] == 80 and state["demonstrations"] == TAUGHT_MOVES
    assert f"demonstrations sent {TAUGHT_MOVES} (rewards {TAUGHT_MOVES // 2})" in result
    assert state["finalLine"].startswith(f"seed {SEED}: taught {TAUGHT_MOVES} moves (8 rewards)")
    assert state["exploitRewards"] >= LEARNED, state
    rec = await Recorder(engine.url).connect()
    brain = await rec.brain(agent)
    await rec.disconnect()
    assert (brain["Demonstrations"], brain["Step"]) == (TAUGHT_MOVES, TAUGHT_MOVES + 80)


@chromium
async def test_a_teacher_may_hand_over_straight_to_the_engines_moves(engine) -> None:
    async with browser_page() as page:
        await page.goto(f"{engine.url}{PAGE}?teach=1&explore=0&exploit=4&stepMs=0&agent=handed")
        await page.wait_for_function("window.matchToSample.phase === 'teach'", timeout=30_000)
        await page.keyboard.down("KeyC")
        await page.keyboard.down("KeyC")  # held: the key repeats, and that is no new move
        await page.keyboard.up("KeyC")
        await page.keyboard.press("Control+KeyC")  # the browser's, not a move
        await page.keyboard.press("Shift+Digit3")
        await page.wait_for_function("window.matchToSample.demonstrations === 2", timeout=30_000)
        await page.keyboard.press("NumpadEnter")
        state = await until_over(page, 60_000)
    assert state["phase"] == "done", state["error"]
    assert (state["demonstrations"], state["step"], state["explore"]) == (2, 4, 0)
