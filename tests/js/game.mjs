// A JavaScript "game" using the official socket.io-client@4: connects, trains, predicts, and
// sends one bad payload. Prints one JSON line per received event, then "done".
import { io } from "socket.io-client";

const url = process.argv[2];
const agent = process.argv[3] ?? "js-npc";
const socket = io(url, { transports: ["websocket"], reconnection: false, timeout: 10000 });
const print = (event, payload) => console.log(JSON.stringify({ event, payload }));

for (const event of ["ReceiveEngineInfo", "ReceivePrediction", "ReceiveLoss", "ReceiveLog", "ReceiveError"]) {
  socket.on(event, (payload) => print(event, payload));
}

socket.on("connect", async () => {
  const struct = {
    Agent: agent, LastAction: 0, ActionSelected: 1, Reward: 0, Gamma: 0.8,
    Observations: "1011", PreviousObservations: "1011", ObsReducer: 10000,
    BufferSize: 200, BatchSize: 4, Epochs: 2, LearningRate: 0.001, Nodes: 16, Layers: 1, MaxActions: 4,
  };
  for (let i = 0; i < 8; i++) {
    const ack = await socket.timeout(10000).emitWithAck("CallLearningEngine",
      { ...struct, LastAction: (i % 4) + 1, ActionSelected: ((i + 1) % 4) + 1, Reward: i % 2 });
    print("ack:CallLearningEngine", ack);
  }
  print("ack:Predict", await socket.timeout(10000).emitWithAck("Predict",
    { Agent: agent, Observations: "1011", LastAction: 2 }));
  print("ack:bad", await socket.timeout(10000).emitWithAck("CallLearningEngine",
    { ...struct, ActionSelected: 9 }));
  print("ack:GetStatus", await socket.timeout(10000).emitWithAck("GetStatus", { Agent: agent }));
  setTimeout(() => { console.log("done"); socket.close(); }, 300);
});
socket.on("connect_error", (error) => { console.error("connect_error", error.message); process.exit(2); });
