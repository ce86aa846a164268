// A Foxglove WebSocket client (Foxglove's @foxglove/ws-protocol): connects to URL, subscribes to
// every channel the server advertises, counts the messages per topic for SECONDS, tries to
// advertise a channel of its own (a read-only server must refuse it), and prints JSON:
// {capabilities, channels: [{topic, encoding, schemaName}], counts, statuses}.
//
//   node client.js ws://127.0.0.1:8765 5
// foxglove 0.30's server speaks the subprotocol foxglove.sdk.v1 (not the client's default).
const WebSocket = require("ws");
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const [url, seconds = "5"] = process.argv.slice(2);
const client = new FoxgloveClient({ ws: new WebSocket(url, ["foxglove.sdk.v1"]) });
const topicBySub = new Map();
const counts = {};
const channels = [];
const statuses = [];
const firstJson = {};
let capabilities = null;
client.on("serverInfo", (info) => {
  capabilities = info.capabilities;
  // What a viewer that wanted to command the cell would do first.
  try {
    client.advertise({ topic: "/control/operator", encoding: "json", schemaName: "x" });
  } catch (e) {
    statuses.push(`advertise threw: ${e.message}`);
  }
});
client.on("status", (s) => statuses.push(s.message));
client.on("advertise", (chs) => {
  for (const ch of chs) {
    channels.push({ topic: ch.topic, encoding: ch.encoding, schemaName: ch.schemaName });
    counts[ch.topic] ??= 0;
    topicBySub.set(client.subscribe(ch.id), ch);
  }
});
client.on("message", ({ subscriptionId, data }) => {
  const ch = topicBySub.get(subscriptionId);
  counts[ch.topic]++;
  if (ch.encoding === "json" && !(ch.topic in firstJson)) {
    firstJson[ch.topic] = JSON.parse(new TextDecoder().decode(data));
  }
});
client.on("error", (e) => statuses.push(`error: ${e?.message ?? e}`));
setTimeout(() => {
  console.log(JSON.stringify({ capabilities, channels, counts, statuses, firstJson }));
  client.close();
  process.exit(0);
}, Number(seconds) * 1000);
