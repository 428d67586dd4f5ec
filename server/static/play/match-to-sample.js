// The match-to-sample game in the browser: the world of match-to-sample-world.js drawn on a
// canvas, played against the engine through the vendored Socket.IO client, as
// clients/match_to_sample_demo.py plays it in Python:
//
// * explore: `explore` uniformly random actions, each transition sent with CallLearningEngine
//   and every hyperparameter, as NeuroStudio's blueprint sent them; then
// * exploit: `exploit` actions chosen by the engine (Predict for the state the NPC is in),
//   each transition still sent, so it goes on learning.
//
// Lockstep, as the demo's: after each exploration transition the page waits for the training
// rounds that transition scheduled (its answer's ModelVersion + PendingRounds, reached through
// ReceiveLoss), and before each exploitation move for those of the move before, so at
// stepMs=0 the NPC has the training a slower game would have given it. The engine never
// waits; the page does.
//
// * teach (with teach=1, first): the player moves the NPC with the keyboard for as many
//   moves as they like (1, 2, 3: a bowl; C: the cone; with Shift it jumps there), each move
//   sent with Demonstration true (protocol 1.2); Enter hands the NPC over to the engine.
//
// Query parameters: teach (0; 1 = the player teaches first), explore (304; 50 after
// teaching), exploit (30), seed (2), stepMs (150: the least time a step takes, so it can be
// watched; 0 = as fast as the engine answers), agent (browser-match-to-sample-<seed>). Its
// state is window.matchToSample, for tests and curious people: phase is "teach", "explore",
// "exploit", "done", or "error" (then error says why).
// Plain ES2017, no build step, no dependencies but the vendored client.
"use strict";

(function () {
  const Rules = window.MatchToSampleRules;
  const ANSWER_TIMEOUT_MS = 30000; // no answer to a request in this time: the engine is stuck
  const TRAINING_TIMEOUT_MS = 60000; // as the Python client's wait_for_training times out
  // No ReceiveLoss for this long (a failed round sends none, nor one a reset dropped): ask
  // GetStatus instead, as the Python client's wait_for_training does.
  const SILENCE_MS = 500;
  // Seed 2 by default: its 304 random moves earn rewards with the green light on and off, so
  // the NPC can learn both. Seed 0's earn 3, all with it off: no learner can know what to do
  // when it is on (tests/test_browser_game.py, SEED), and the first game a newcomer sees
  // should be one that can be learnt. Any seed can be asked for.
  const DEFAULTS = { explore: 304, exploit: 30, seed: 2, stepMs: 150, teach: 0 };
  // After a teacher's moves far fewer explorations do (benchmarks/demonstrations.py:
  // 16 moves, then 50 explorations, docs/LEARNING.md).
  const EXPLORE_AFTER_TEACHING = 50;
  // The keys a teacher plays with (KeyboardEvent.code): a place each; Shift jumps.
  const TEACH_KEYS = {
    Digit1: "Bowl1", Digit2: "Bowl2", Digit3: "Bowl3", KeyC: "Cone",
    Numpad1: "Bowl1", Numpad2: "Bowl2", Numpad3: "Bowl3",
  };
  const MAX_STEPS = 1000000;
  // protocol/inbound.py's AgentName; tests/test_browser_game.py checks that the two agree.
  const AGENT_NAME = /^[A-Za-z0-9 _.\-]{1,64}$/;

  const state = {
    phase: "explore",
    step: 0,
    exploreRewards: 0,
    exploitRewards: 0,
    optimalExploitRewards: 0,
    teach: 0,
    demonstrations: 0, // moves the player sent as demonstrations
    teachRewards: 0, // and the rewards they earned
    observations: "", // what the NPC sees now (the lights)
    explore: DEFAULTS.explore,
    exploit: DEFAULTS.exploit,
    seed: DEFAULTS.seed,
    stepMs: DEFAULTS.stepMs,
    agent: "",
    modelVersion: 0,
    losses: [], // [ModelVersion, Loss] of each round of this agent
    rewards: [], // [step, rewards so far]
    finalLine: "",
    error: "",
  };
  window.matchToSample = state;

  // -- parameters -----------------------------------------------------------------------------

  class BadParameter extends Error {}

  function wholeNumber(query, name, low, high) {
    if (!query.has(name)) return DEFAULTS[name];
    const text = query.get(name);
    const value = Number(text);
    if (!/^\d+$/.test(text) || value < low || value > high) {
      throw new BadParameter(
        `${name} must be a whole number from ${low} to ${high}, not "${text}" ` +
          `(leave it out for ${DEFAULTS[name]})`
      );
    }
    return value;
  }

  function readParameters(search) {
    const query = new URLSearchParams(search);
    const known = ["teach", "explore", "exploit", "seed", "stepMs", "agent"];
    for (const name of query.keys()) {
      if (known.indexOf(name) < 0) {
        throw new BadParameter(
          `unknown parameter "${name}": this page takes ${known.join(", ")} (names are case-sensitive)`
        );
      }
      if (query.getAll(name).length > 1) {
        throw new BadParameter(`${name} is given ${query.getAll(name).length} times: give it once`);
      }
    }
    const teach = wholeNumber(query, "teach", 0, 1);
    if (teach && !query.has("explore")) DEFAULTS.explore = EXPLORE_AFTER_TEACHING;
    const params = {
      teach,
      // At least one random step without a teacher: the first prediction needs a brain, and
      // a brain needs one (a teacher's first move makes it).
      explore: wholeNumber(query, "explore", teach ? 0 : 1, MAX_STEPS),
      exploit: wholeNumber(query, "exploit", 0, MAX_STEPS),
      seed: wholeNumber(query, "seed", 0, 4294967295),
      stepMs: wholeNumber(query, "stepMs", 0, 10000),
    };
    params.agent = query.has("agent") ? query.get("agent") : `browser-match-to-sample-${params.seed}`;
    if (!AGENT_NAME.test(params.agent)) {
      throw new BadParameter(
        `agent must be 1 to 64 characters of A-Z a-z 0-9 space _ . -, not "${params.agent}"`
      );
    }
    return params;
  }

  // -- what the page shows --------------------------------------------------------------------

  function show(id, text, className) {
    const element = document.getElementById(id);
    element.textContent = text;
    element.className = className || "";
  }

  function fail(message) {
    state.phase = "error";
    state.error = message;
    show("status", message, "error");
    showResult();
    scene.dirty = true;
  }

  // Python's "{:.0%}": 100 x the fraction, rounded to the nearest whole number, ties to even.
  function percent(fraction) {
    const value = fraction * 100;
    const floor = Math.floor(value);
    const rounded = value - floor === 0.5 && floor % 2 === 0 ? floor : Math.round(value);
    return `${rounded}%`;
  }

  function phaseLine(name, rewards, steps) {
    const fraction = steps ? rewards / (Rules.OPTIMAL_REWARD_RATE * steps) : 0;
    return `${name} ${rewards}/${steps} rewards (${percent(fraction)} of optimal)`;
  }

  function showResult() {
    const taught = state.teach
      ? `demonstrations sent ${state.demonstrations} (rewards ${state.teachRewards}) · `
      : "";
    let text =
      taught +
      `phase ${state.phase} · step ${state.step} of ${state.explore + state.exploit} · ` +
      `explore rewards ${state.exploreRewards} · exploit rewards ${state.exploitRewards} ` +
      `(optimal ${state.optimalExploitRewards})`;
    if (state.finalLine) text += `\n${state.finalLine}`;
    show("result", text);
  }

  function say(text, className) {
    show("said", text, className);
  }

  // -- the engine -----------------------------------------------------------------------------

  class ConnectionLost extends Error {}

  class Refused extends Error {
    constructor(reply) {
      const problems = (reply.Errors || []).map((e) => `${e.Field}: ${e.Problem}`).join("; ");
      super(`${reply.Event} refused: ${problems || reply.Message}`);
      this.reply = reply;
    }
  }

  // The engine's refusal while it stops (docs/PROTOCOL.md): not the game's fault.
  function stopping(reply) {
    const engine = (reply.Errors || []).some((e) => e.Field === "(engine)");
    return engine && String(reply.Message).includes("the engine is stopping");
  }

  // Rejected at every disconnect, then replaced: a request races it, so an answer lost with
  // the connection does not leave the game waiting for ever.
  function deferred() {
    let reject;
    const promise = new Promise((resolve, rejectIt) => {
      reject = rejectIt;
    });
    promise.catch(() => {}); // nobody may be racing it when it rejects
    return { promise, reject };
  }

  // Connected once the parameters are known to be good.
  const socket = io({ transports: ["websocket"], autoConnect: false, auth: engineToken.auth });
  let dropped = deferred();
  let engineInfo = null;
  let connections = 0; // connects so far: a reconnect restarts the wait for training
  const infoArrived = new Promise((resolve) => {
    socket.on("ReceiveEngineInfo", (info) => {
      engineInfo = info;
      resolve(info);
    });
  });

  socket.on("connect", () => {
    connections += 1;
    show("connection", "connected", "ok");
  });
  socket.on("disconnect", (reason) => {
    dropped.reject(new ConnectionLost(reason));
    dropped = deferred();
    show("connection", `connection lost (${reason}): trying again…`, "warn");
  });
  socket.on("connect_error", (error) => {
    if (engineToken.refused(socket, error)) {
      show("connection", `refused: ${error.data.Message}`, "error");
      return;
    }
    show("connection", "cannot reach the engine: trying again…", "warn");
  });
  socket.on("ReceiveError", (reply) => say(new Refused(reply).message, "error"));
  socket.on("ReceiveLog", (entry) => {
    if (entry.Agent && entry.Agent !== state.agent) return;
    say(`engine ${entry.Level}: ${entry.Message}`, entry.Level === "info" ? "" : "warn");
    if (entry.Level === "warning") {
      training.warned = true;
      heard();
    }
  });
  socket.on("ReceiveLoss", (loss) => {
    if (loss.Agent !== state.agent) return;
    training.version = Math.max(training.version, loss.ModelVersion);
    state.modelVersion = training.version;
    state.losses.push([loss.ModelVersion, loss.Loss]);
    scene.dirty = true; // the round count it shows
    scene.chartsDirty = true;
    heard();
  });

  function connected() {
    if (socket.connected) return Promise.resolve();
    return new Promise((resolve) => socket.once("connect", resolve));
  }

  // One request, answered by its ack. A connection lost on the way: wait until the client is
  // back (Socket.IO reconnects by itself) and ask again. For a CallLearningEngine that the
  // engine had already stored, the engine then holds that transition twice.
  async function request(event, payload) {
    for (;;) {
      if (!socket.connected) {
        show("status", "connection to the engine lost: waiting for it to come back…", "warn");
        await connected();
      }
      const lost = dropped.promise;
      let answer;
      try {
        answer = await Promise.race([
          socket.timeout(ANSWER_TIMEOUT_MS).emitWithAck(event, payload),
          lost,
        ]);
      } catch (error) {
        if (error instanceof ConnectionLost) continue;
        if (!socket.connected) continue; // the client gave up on the ack as it disconnected
        throw new Error(`${event}: no answer from the engine within ${ANSWER_TIMEOUT_MS / 1000} s`);
      }
      if (answer && answer.Errors && answer.Event) {
        if (!stopping(answer)) throw new Refused(answer);
        // Nothing was stored: the engine saves and goes; ask again once it is back.
        show("status", "the engine is stopping: waiting for it to come back…", "warn");
        await lost.catch(() => {});
        continue;
      }
      if (answer && typeof answer.ModelVersion === "number" && answer.Agent === state.agent) {
        training.version = Math.max(training.version, answer.ModelVersion);
      }
      return answer;
    }
  }

  // -- lockstep -------------------------------------------------------------------------------

  const training = { version: 0, warned: false, waiters: [] };

  function heard() {
    const waiters = training.waiters;
    training.waiters = [];
    for (const wake of waiters) wake(true);
  }

  function sleep(ms) {
    return new Promise((resolve) => setTimeout(() => resolve(false), ms));
  }

  // Wait until the rounds pending at `answer` are done: clients/client.py's wait_for_training.
  async function waitForTraining(answer) {
    const target = answer.ModelVersion + answer.PendingRounds;
    let deadline = performance.now() + TRAINING_TIMEOUT_MS;
    let connection = connections;
    while (training.version < target) {
      if (connection !== connections) {
        // Back after a lost connection: its time does not count against training.
        connection = connections;
        deadline = performance.now() + TRAINING_TIMEOUT_MS;
      }
      if (performance.now() > deadline) {
        throw new Error(
          `training of ${state.agent} did not catch up in ${TRAINING_TIMEOUT_MS / 1000} s ` +
            `(round ${training.version} of ${target})`
        );
      }
      const woken = await Promise.race([
        new Promise((resolve) => training.waiters.push(resolve)),
        sleep(SILENCE_MS),
      ]);
      if (woken && !training.warned) continue;
      // Silence, or a warning: a round that failed or was dropped never sends ReceiveLoss.
      training.warned = false;
      const brain = await brainStatus();
      // No brain (an engine that came back without it) has nothing pending either.
      if (!brain || brain.PendingRounds <= 0) return;
    }
  }

  // This agent's entry of GetStatus, or null when the engine holds no brain of that name
  // (GetStatus naming it would be refused then).
  async function brainStatus() {
    const status = await request("GetStatus", {});
    const brain = status.Brains.filter((b) => b.Agent === state.agent)[0];
    if (brain) return brain;
    return status.SavedBrains.indexOf(state.agent) >= 0 ? { Step: 1, PendingRounds: 0 } : null;
  }

  // -- the game -------------------------------------------------------------------------------

  async function startAfresh() {
    const brain = await brainStatus();
    if (brain && brain.Step > 0) {
      await request("ResetBrain", { Agent: state.agent });
      say(
        `${state.agent} had learned before: reset it, so that this game learns from scratch ` +
          "(agent=... names another brain)"
      );
    }
    training.version = 0;
  }

  async function play(params) {
    Object.assign(state, params);
    state.optimalExploitRewards = Math.floor(params.exploit * Rules.OPTIMAL_REWARD_RATE);
    state.rewards = [[0, 0]];
    showResult();
    show("status", "waiting for the engine…");
    await connected();
    const info = engineInfo || (await infoArrived);
    // The engine's own defaults (its ReceiveEngineInfo), with this world's action space and
    // NeuroStudio's observation divisor: what blueprint_hyperparameters() gives the demo.
    const hyperparameters = Object.assign({}, info.Defaults, {
      MaxActions: Rules.ACTIONS,
      ObsReducer: Rules.OBS_REDUCER,
    });
    await startAfresh();
    const world = new Rules.World(params.seed);
    const explorer = Rules.seededRandom(`explore-${params.seed}`);
    scene.place(world);
    state.observations = world.observations;
    // After teaching, the exploitation's first wait is for the rounds the last move asked for.
    let answer = params.teach ? await teach(world, hyperparameters, params.stepMs) : null;
    const total = params.explore + params.exploit;
    for (let i = 0; i < total; i++) {
      const phase = i < params.explore ? "explore" : "exploit";
      state.phase = phase;
      let action;
      if (phase === "explore") {
        action = Rules.randomAction(explorer);
      } else {
        await waitForTraining(answer);
        answer = await request("Predict", {
          Agent: state.agent,
          Observations: world.observations,
          LastAction: world.lastAction,
        });
        action = answer.Action;
      }
      const started = performance.now();
      const result = world.step(action);
      state.observations = result.observations;
      if (result.reward > 0) state[`${phase}Rewards`] += 1;
      state.step = i + 1;
      state.rewards.push([state.step, state.exploreRewards + state.exploitRewards]);
      scene.move(result, params.stepMs);
      answer = await request(
        "CallLearningEngine",
        Object.assign(
          {
            Agent: state.agent,
            LastAction: result.lastAction,
            ActionSelected: action,
            Reward: result.reward,
            Observations: result.observations,
            PreviousObservations: result.previousObservations,
          },
          hyperparameters
        )
      );
      show(
        "status",
        `${phase} step ${i + 1 - (phase === "explore" ? 0 : params.explore)} of ` +
          `${phase === "explore" ? params.explore : params.exploit}: ` +
          `${phase === "explore" ? "chose at random" : "the engine chose"} ` +
          `${Rules.describe(action)} with the green light ` +
          `${result.previousObservations[0] === "1" ? "on" : "off"}, reward ${result.reward} · ` +
          `training round ${training.version}`
      );
      if (phase === "explore") await waitForTraining(answer);
      showResult();
      scene.chartsDirty = true;
      const left = params.stepMs - (performance.now() - started);
      if (left > 0) await sleep(left);
    }
    state.phase = "done";
    const taught = params.teach
      ? `taught ${state.demonstrations} moves (${state.teachRewards} rewards), then `
      : "";
    state.finalLine =
      `seed ${params.seed}: ${taught}` +
      `${phaseLine("explore", state.exploreRewards, params.explore)}, ` +
      phaseLine("exploit", state.exploitRewards, params.exploit);
    show("status", `done: ${total} steps, every transition sent`, "ok");
    showResult();
    scene.dirty = true;
  }

  // -- teaching -------------------------------------------------------------------------------

  // The next key the teacher pressed: an action (1..8), or "hand over" for Enter.
  const pressed = [];
  let wakeTeacher = null;
  document.addEventListener("keydown", (event) => {
    // A held key repeats: one move per press. Ctrl, Alt and Meta are the browser's.
    if (state.phase !== "teach" || event.repeat || event.ctrlKey || event.altKey || event.metaKey) {
      return;
    }
    let key = null;
    if (event.code === "Enter" || event.code === "NumpadEnter") key = "hand over";
    else if (TEACH_KEYS[event.code]) {
      const location = Rules.LOCATIONS.indexOf(TEACH_KEYS[event.code]);
      key = location * 2 + (event.shiftKey ? 2 : 1); // ACTION_SPACE's numbering
    }
    if (key === null) return;
    event.preventDefault();
    pressed.push(key);
    if (wakeTeacher) wakeTeacher();
  });

  async function nextKey() {
    while (!pressed.length) await new Promise((resolve) => (wakeTeacher = resolve));
    wakeTeacher = null;
    return pressed.shift();
  }

  // The player's moves, each a demonstration, until Enter (after one at least); the last
  // move's answer.
  async function teach(world, hyperparameters, stepMs) {
    state.phase = "teach";
    scene.dirty = true;
    const prompt =
      "teach: 1, 2, 3 walk to a bowl, C to the cone, with Shift the NPC jumps there; " +
      "Enter hands it over to the engine";
    show("status", prompt);
    let answer = null;
    for (;;) {
      const key = await nextKey();
      if (key === "hand over") {
        if (answer) return answer;
        show("status", `show at least one move first. ${prompt}`, "warn");
        continue;
      }
      const result = world.step(key);
      state.observations = result.observations;
      if (result.reward > 0) state.teachRewards += 1;
      scene.move(result, stepMs);
      answer = await request(
        "CallLearningEngine",
        Object.assign(
          {
            Agent: state.agent,
            LastAction: result.lastAction,
            ActionSelected: key,
            Reward: result.reward,
            Observations: result.observations,
            PreviousObservations: result.previousObservations,
            Demonstration: true,
          },
          hyperparameters
        )
      );
      state.demonstrations += 1;
      showResult();
      show(
        "status",
        `you showed ${Rules.describe(key)} with the green light ` +
          `${result.previousObservations[0] === "1" ? "on" : "off"}, reward ${result.reward} · ` +
          `${state.demonstrations} demonstrations sent. ${prompt}`
      );
      await waitForTraining(answer);
    }
  }

  // -- drawing --------------------------------------------------------------------------------

  const canvas = document.getElementById("world");
  const WIDTH = canvas.width;
  const FLOOR_Y = 300; // where the NPC's feet and the bowls stand
  const WALL_BOTTOM = 215;
  const START_X = 60;
  const PLACES = { Bowl1: 230, Bowl2: 420, Bowl3: 610, Cone: 830 };
  const STAND_OFF = 52; // the NPC stands this far to the left of a bowl or the cone
  const JUMP_HEIGHT = 70;

  const scene = {
    lightsBefore: [false, false, false],
    lightsAfter: [false, false, false],
    fromX: START_X,
    toX: START_X,
    started: 0,
    walkMs: 0,
    jumpMs: 0,
    jump: false,
    rewardAt: -Infinity,
    dirty: true,
    chartsDirty: true,
    place(world) {
      this.lightsBefore = world.lights.slice();
      this.lightsAfter = world.lights.slice();
      this.dirty = true;
    },
    move(result, stepMs) {
      const now = performance.now();
      this.fromX = this.x(now);
      this.toX = PLACES[Rules.locationOf(result.action)] - STAND_OFF;
      this.started = now;
      this.jump = Rules.bodyOf(result.action) === "Jump";
      this.walkMs = stepMs * 0.6;
      this.jumpMs = this.jump ? stepMs * 0.35 : 0;
      this.lightsBefore = observedLights(result.previousObservations);
      this.lightsAfter = observedLights(result.observations);
      this.rewardAt = result.reward > 0 ? now : -Infinity; // shown until the next move
      this.dirty = true;
    },
    x(now) {
      const t = this.walkMs ? Math.min(1, (now - this.started) / this.walkMs) : 1;
      return this.fromX + (this.toX - this.fromX) * easeInOut(t);
    },
    moving(now) {
      return now - this.started < this.walkMs + this.jumpMs || now - this.rewardAt < 900;
    },
  };

  function observedLights(observations) {
    return [0, 1, 2].map((i) => observations[i] === "1");
  }

  function easeInOut(t) {
    return t < 0.5 ? 2 * t * t : 1 - 2 * (1 - t) * (1 - t);
  }

  function frame(now) {
    if (scene.dirty || scene.moving(now)) {
      drawWorld(canvas.getContext("2d"), now);
      scene.dirty = scene.moving(now);
    }
    if (scene.chartsDirty) {
      scene.chartsDirty = false;
      drawLossChart();
      drawRewardChart();
    }
    requestAnimationFrame(frame);
  }

  function drawWorld(ctx, now) {
    const walking = scene.walkMs && now - scene.started < scene.walkMs;
    const sinceArrival = now - scene.started - scene.walkMs;
    // Until the move is over, the lights it was chosen under; then those after it.
    const lights = sinceArrival < scene.jumpMs ? scene.lightsBefore : scene.lightsAfter;
    ctx.clearRect(0, 0, WIDTH, canvas.height);
    ctx.fillStyle = "#e9e4d8";
    ctx.fillRect(0, 0, WIDTH, WALL_BOTTOM);
    ctx.fillStyle = "#c9b99a";
    ctx.fillRect(0, WALL_BOTTOM, WIDTH, canvas.height - WALL_BOTTOM);
    ctx.fillStyle = "#b3a383";
    ctx.fillRect(0, WALL_BOTTOM, WIDTH, 4);
    drawLights(ctx, lights);
    for (const name of ["Bowl1", "Bowl2", "Bowl3"]) drawBowl(ctx, PLACES[name], name);
    drawCone(ctx, PLACES.Cone);
    let lift = 0;
    if (scene.jump) {
      if (!scene.jumpMs) lift = JUMP_HEIGHT * 0.8; // no time to animate: show it in the air
      else if (sinceArrival > 0 && sinceArrival < scene.jumpMs) {
        const t = sinceArrival / scene.jumpMs;
        lift = JUMP_HEIGHT * 4 * t * (1 - t);
      }
    }
    drawNpc(ctx, scene.x(now), lift, walking ? now : 0, Math.sign(scene.toX - scene.fromX));
    const sinceReward = now - scene.rewardAt;
    if (sinceReward < 900) {
      ctx.globalAlpha = 1 - sinceReward / 900;
      ctx.fillStyle = "#1f9d55";
      ctx.font = "bold 30px system-ui, sans-serif";
      ctx.textAlign = "center";
      ctx.fillText("+1", PLACES.Bowl3, FLOOR_Y - 95 - sinceReward / 20);
      ctx.globalAlpha = 1;
    }
    drawHud(ctx);
  }

  function drawLights(ctx, lights) {
    const names = ["green light", "light 2", "light 3"];
    const on = ["#2bd576", "#ffd54a", "#ffd54a"];
    const off = ["#1f4d35", "#57524a", "#57524a"];
    ctx.fillStyle = "#3a3f4b";
    ctx.fillRect(120, 38, 380, 14);
    for (let i = 0; i < 3; i++) {
      const x = 190 + i * 120;
      const y = 95;
      ctx.strokeStyle = "#3a3f4b";
      ctx.lineWidth = 3;
      ctx.beginPath();
      ctx.moveTo(x, 52);
      ctx.lineTo(x, y - 26);
      ctx.stroke();
      if (lights[i]) {
        ctx.fillStyle = i === 0 ? "rgba(43, 213, 118, 0.25)" : "rgba(255, 213, 74, 0.25)";
        ctx.beginPath();
        ctx.arc(x, y, 44, 0, 2 * Math.PI);
        ctx.fill();
      }
      ctx.fillStyle = lights[i] ? on[i] : off[i];
      ctx.beginPath();
      ctx.arc(x, y, 26, 0, 2 * Math.PI);
      ctx.fill();
      ctx.lineWidth = 2;
      ctx.strokeStyle = "#2b2f38";
      ctx.stroke();
      ctx.fillStyle = "#40506b";
      ctx.font = "13px system-ui, sans-serif";
      ctx.textAlign = "center";
      ctx.fillText(`${names[i]}: ${lights[i] ? "on" : "off"}`, x, y + 50);
    }
    ctx.textAlign = "left";
    ctx.fillStyle = "#6b778c";
    ctx.fillText(`observations "${Rules.lightsToObservations(lights)}"`, 130, 190);
  }

  function drawBowl(ctx, x, name) {
    ctx.fillStyle = "#7a4b2a";
    ctx.beginPath();
    ctx.ellipse(x, FLOOR_Y - 18, 40, 10, 0, 0, 2 * Math.PI);
    ctx.fill();
    ctx.fillStyle = "#a0643a";
    ctx.beginPath();
    ctx.moveTo(x - 40, FLOOR_Y - 18);
    ctx.quadraticCurveTo(x, FLOOR_Y + 26, x + 40, FLOOR_Y - 18);
    ctx.closePath();
    ctx.fill();
    label(ctx, name, x);
  }

  function drawCone(ctx, x) {
    ctx.fillStyle = "#f06d1a";
    ctx.beginPath();
    ctx.moveTo(x - 30, FLOOR_Y + 2);
    ctx.lineTo(x, FLOOR_Y - 70);
    ctx.lineTo(x + 30, FLOOR_Y + 2);
    ctx.closePath();
    ctx.fill();
    ctx.fillStyle = "#fff";
    ctx.fillRect(x - 17, FLOOR_Y - 36, 34, 9);
    ctx.fillStyle = "#555";
    ctx.fillRect(x - 38, FLOOR_Y, 76, 6);
    label(ctx, "Cone", x);
  }

  function label(ctx, text, x) {
    ctx.fillStyle = "#40506b";
    ctx.font = "13px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.fillText(text, x, FLOOR_Y + 30);
  }

  function drawNpc(ctx, x, lift, walkClock, facing) {
    const feet = FLOOR_Y - lift;
    ctx.fillStyle = `rgba(0, 0, 0, ${0.25 - lift / 400})`;
    ctx.beginPath();
    ctx.ellipse(x, FLOOR_Y + 4, 20 - lift / 8, 5, 0, 0, 2 * Math.PI);
    ctx.fill();
    const swing = walkClock ? Math.sin(walkClock / 60) * 8 : 0;
    ctx.strokeStyle = "#1d2330";
    ctx.lineWidth = 5;
    ctx.lineCap = "round";
    ctx.beginPath();
    ctx.moveTo(x - 7, feet - 22);
    ctx.lineTo(x - 7 + swing, feet);
    ctx.moveTo(x + 7, feet - 22);
    ctx.lineTo(x + 7 - swing, feet);
    ctx.stroke();
    ctx.fillStyle = "#2f6fde";
    ctx.beginPath();
    ctx.ellipse(x, feet - 48, 22, 30, 0, 0, 2 * Math.PI);
    ctx.fill();
    const look = facing || 1;
    for (const dx of [-8, 8]) {
      ctx.fillStyle = "#fff";
      ctx.beginPath();
      ctx.arc(x + dx + look * 3, feet - 58, 6, 0, 2 * Math.PI);
      ctx.fill();
      ctx.fillStyle = "#1d2330";
      ctx.beginPath();
      ctx.arc(x + dx + look * 5, feet - 58, 2.5, 0, 2 * Math.PI);
      ctx.fill();
    }
  }

  function drawHud(ctx) {
    ctx.textAlign = "right";
    ctx.fillStyle = "#1d2330";
    ctx.font = "bold 16px system-ui, sans-serif";
    const inPhase =
      state.phase === "teach"
        ? `teaching: ${state.demonstrations} moves shown`
        : state.phase === "exploit"
          ? `exploit ${state.step - state.explore} of ${state.exploit}`
          : state.phase === "explore"
            ? `explore ${state.step} of ${state.explore}`
            : state.phase;
    ctx.fillText(inPhase, WIDTH - 24, 40);
    ctx.font = "13px system-ui, sans-serif";
    ctx.fillStyle = "#40506b";
    ctx.fillText(
      `rewards: ${state.exploreRewards} exploring, ${state.exploitRewards} exploiting ` +
        `(best ${state.optimalExploitRewards})`,
      WIDTH - 24,
      62
    );
    ctx.fillText(`training rounds ${training.version}`, WIDTH - 24, 82);
    ctx.textAlign = "left";
  }

  // A line chart of [x, y] points; `log` plots log10(y); `markX` draws a vertical line there.
  function chart(element, points, options) {
    const ctx = element.getContext("2d");
    const { width, height } = element;
    ctx.clearRect(0, 0, width, height);
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillStyle = "#6b778c";
    if (points.length < 2) {
      ctx.fillText(points.length ? "one point so far" : "no points yet", 8, height / 2);
      return;
    }
    const value = options.log ? (y) => Math.log10(Math.max(y, 1e-9)) : (y) => y;
    const xs = points.map((p) => p[0]);
    const ys = points.map((p) => value(p[1]));
    const x0 = Math.min.apply(null, xs);
    const x1 = Math.max(Math.max.apply(null, xs), options.xEnd || 0);
    let y0 = Math.min.apply(null, ys);
    let y1 = Math.max(Math.max.apply(null, ys), options.yEnd === undefined ? -Infinity : options.yEnd);
    if (y0 === y1) {
      y0 -= 1;
      y1 += 1;
    }
    const pad = 18;
    const px = (x) => pad + ((x - x0) / (x1 - x0 || 1)) * (width - 2 * pad);
    const py = (y) => height - pad - ((y - y0) / (y1 - y0)) * (height - 2 * pad);
    if (options.markX !== undefined && options.markX > x0 && options.markX <= x1) {
      ctx.strokeStyle = "#c1c7d0";
      ctx.lineWidth = 1;
      ctx.beginPath();
      ctx.moveTo(px(options.markX), pad / 2);
      ctx.lineTo(px(options.markX), height - pad);
      ctx.stroke();
      ctx.fillText("exploit", px(options.markX) + 3, pad);
    }
    if (options.guide) {
      ctx.setLineDash([4, 4]);
      ctx.strokeStyle = "#57d39b";
      ctx.beginPath();
      ctx.moveTo(px(options.guide[0][0]), py(options.guide[0][1]));
      ctx.lineTo(px(options.guide[1][0]), py(options.guide[1][1]));
      ctx.stroke();
      ctx.setLineDash([]);
    }
    ctx.strokeStyle = "#2f6fde";
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    points.forEach((p, i) => {
      if (i) ctx.lineTo(px(p[0]), py(value(p[1])));
      else ctx.moveTo(px(p[0]), py(value(p[1])));
    });
    ctx.stroke();
    ctx.fillStyle = "#6b778c";
    const shown = options.log ? (y) => Math.pow(10, y).toPrecision(2) : (y) => String(y);
    ctx.fillText(shown(y1), 2, 11);
    ctx.fillText(shown(y0), 2, height - 3);
    ctx.textAlign = "right";
    ctx.fillText(`${options.xName} ${Math.max.apply(null, xs)}`, width - 4, height - 3);
    ctx.textAlign = "left";
  }

  function drawLossChart() {
    chart(document.getElementById("loss"), state.losses, { log: true, xName: "round" });
  }

  function drawRewardChart() {
    const options = { xName: "step", markX: state.explore, xEnd: state.explore + state.exploit };
    if (state.step > state.explore || state.phase === "done") {
      const start = state.rewards[state.explore];
      if (start) {
        const end = [state.explore + state.exploit, start[1] + state.optimalExploitRewards];
        options.guide = [start, end];
        options.yEnd = end[1];
      }
    }
    chart(document.getElementById("rewards"), state.rewards, options);
  }

  // -- start ----------------------------------------------------------------------------------

  requestAnimationFrame(frame);
  let params;
  try {
    params = readParameters(window.location.search);
  } catch (error) {
    if (!(error instanceof BadParameter)) throw error;
    show("connection", "not connected", "warn");
    fail(error.message);
    return;
  }
  socket.connect();
  play(params).catch((error) => fail(error.message || String(error)));
})();
