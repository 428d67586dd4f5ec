// The engine's dashboard: every brain, its counters and hyperparameters, live charts of its
// loss and reward, and buttons to save or reset it. It is a Socket.IO client like any game:
// GetStatus every 2 s, WatchDashboard for a ReceiveDashboard every second, SaveBrain and
// ResetBrain for the buttons. Its state is window.dashboard, for tests and curious people.
"use strict";

const MAX_POINTS = 600; // per chart: ten minutes of seconds
const state = { engine: null, brains: {}, series: {}, said: "" };
window.dashboard = state;

const socket = io({ transports: ["websocket"], auth: engineToken.auth });
socket.on("connect_error", (error) => {
  const refused = engineToken.refused(socket, error);
  show("connection", refused ? `refused: ${error.data.Message}` : "cannot reach the engine", "warn");
});

socket.on("connect", async () => {
  show("connection", "connected", "ok");
  await socket.emitWithAck("WatchDashboard", {});
  await refresh();
});
socket.on("disconnect", () => show("connection", "not connected: trying again…", "warn"));
socket.on("ReceiveEngineInfo", (info) => {
  state.engine = info;
  show("engine", `${info.Engine} ${info.Version} · device ${info.Device}`);
});
socket.on("ReceiveDashboard", ({ Brains }) => {
  for (const second of Brains) addSecond(second);
  draw();
});
setInterval(refresh, 2000);

async function refresh() {
  if (!socket.connected) return;
  const status = await socket.emitWithAck("GetStatus", {});
  if (status.Errors) return;
  const names = new Set(status.Brains.map((b) => b.Agent));
  for (const brain of status.Brains) state.brains[brain.Agent] = brain;
  for (const name of Object.keys(state.brains)) {
    if (!names.has(name)) forget(name);
  }
  render();
}

function addSecond(second) {
  const series = (state.series[second.Agent] ||= { loss: [], reward: [] });
  if (second.Loss !== null) push(series.loss, [second.Step, second.Loss]);
  if (second.Reward !== null) push(series.reward, [second.Step, second.Reward]);
}

function push(points, point) {
  points.push(point);
  if (points.length > MAX_POINTS) points.shift();
}

function show(id, text, kind) {
  const element = document.getElementById(id);
  element.textContent = text;
  if (kind) element.className = kind;
}

const cards = new Map();

function card(name) {
  let element = cards.get(name);
  if (element) return element;
  element = document.createElement("section");
  element.className = "brain";
  element.dataset.agent = name;
  const title = document.createElement("h2");
  title.append(text("span", name), text("span", "", "state"));
  const counters = document.createElement("dl");
  counters.className = "counters";
  const charts = document.createElement("div");
  charts.className = "charts";
  for (const [key, caption] of [["loss", "loss per round"], ["reward", "reward per transition"]]) {
    const figure = document.createElement("figure");
    const canvas = document.createElement("canvas");
    canvas.dataset.series = key;
    canvas.width = 400;
    canvas.height = 110;
    figure.append(canvas, text("figcaption", caption));
    charts.append(figure);
  }
  const buttons = document.createElement("div");
  buttons.className = "buttons";
  buttons.append(button("Save", "SaveBrain", name), button("Reset", "ResetBrain", name));
  element.append(title, counters, text("p", "", "hp"), charts, buttons);
  document.getElementById("brains").append(element);
  cards.set(name, element);
  return element;
}

function forget(name) {
  delete state.brains[name];
  cards.get(name)?.remove();
  cards.delete(name);
}

function text(tag, content, className) {
  const element = document.createElement(tag);
  element.textContent = content;
  if (className) element.className = className;
  return element;
}

function button(label, event, name) {
  const element = text("button", label);
  element.dataset.event = event;
  element.addEventListener("click", async () => {
    const answer = await socket.emitWithAck(event, { Agent: name });
    state.said = answer.Message || JSON.stringify(answer);
    show("said", state.said);
    await refresh();
  });
  return element;
}

function render() {
  document.getElementById("empty").hidden = Object.keys(state.brains).length > 0;
  for (const [name, brain] of Object.entries(state.brains)) {
    const element = card(name);
    const status = element.querySelector(".state");
    status.textContent = brain.Training ? "training" : brain.Problem;
    status.className = `state ${brain.Training ? "ok" : "warn"}`;
    const counters = element.querySelector(".counters");
    counters.replaceChildren();
    const rows = {
      Step: brain.Step,
      ModelVersion: brain.ModelVersion,
      TrainStep: brain.TrainStep,
      LastLoss: brain.LastLoss === null ? "–" : brain.LastLoss.toPrecision(4),
      BufferFill: brain.BufferFill,
      Demonstrations: brain.Demonstrations ?? 0,
      PendingRounds: brain.PendingRounds,
      Clients: brain.Clients,
      Saved: brain.SavedAt ? `${brain.SavedAt}${brain.Unsaved ? " (changed since)" : ""}` : "not yet",
      Memory: `${(brain.MemoryBytes / 2 ** 20).toFixed(1)} MiB`,
    };
    for (const [key, value] of Object.entries(rows)) {
      const pair = document.createElement("div");
      pair.append(text("dt", key), text("dd", String(value)));
      counters.append(pair);
    }
    const hp = brain.Hyperparameters;
    const actions = [
      hp.MaxActions ? `${hp.MaxActions} actions` : "",
      hp.ContinuousActions ? `${hp.ContinuousActions} continuous` : "",
    ].filter(Boolean).join(" and ");
    const learns = hp.Algorithm === "ppo"
      ? `PPO: rollout ${hp.RolloutSteps}, minibatch ${hp.MiniBatchSize}`
      : `buffer ${hp.BufferSize}, batch ${hp.BatchSize}`;
    element.querySelector(".hp").textContent =
      `${hp.Layers} x ${hp.Nodes} ${hp.Activation}, ${actions}, ${learns}, ` +
      `${hp.Epochs} epochs, lr ${hp.LearningRate}, gamma ${hp.Gamma}`;
  }
  draw();
}

function draw() {
  for (const [name, element] of cards) {
    const series = state.series[name] || { loss: [], reward: [] };
    for (const canvas of element.querySelectorAll("canvas")) {
      chart(canvas, series[canvas.dataset.series]);
    }
  }
}

function chart(canvas, points) {
  const context = canvas.getContext("2d");
  const { width, height } = canvas;
  context.clearRect(0, 0, width, height);
  context.font = "11px system-ui, sans-serif";
  context.fillStyle = "#6b778c";
  if (points.length < 2) {
    context.fillText(points.length ? "one point so far" : "no points yet", 8, height / 2);
    return;
  }
  const xs = points.map((p) => p[0]);
  const ys = points.map((p) => p[1]);
  const [x0, x1] = [Math.min(...xs), Math.max(...xs)];
  let [y0, y1] = [Math.min(...ys), Math.max(...ys)];
  if (y0 === y1) [y0, y1] = [y0 - 1, y1 + 1];
  const pad = 16;
  const px = (x) => pad + ((x - x0) / (x1 - x0 || 1)) * (width - 2 * pad);
  const py = (y) => height - pad - ((y - y0) / (y1 - y0)) * (height - 2 * pad);
  context.strokeStyle = "#2f6fde";
  context.lineWidth = 1.5;
  context.beginPath();
  points.forEach(([x, y], i) => (i ? context.lineTo(px(x), py(y)) : context.moveTo(px(x), py(y))));
  context.stroke();
  context.fillText(y1.toPrecision(3), 2, 11);
  context.fillText(y0.toPrecision(3), 2, height - 3);
  context.fillText(`step ${x1}`, width - 70, height - 3);
}
