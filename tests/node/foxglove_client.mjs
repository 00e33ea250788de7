// Foxglove's own client library (`FoxgloveClient` of @foxglove/ws-protocol, over the `ws`
// package) against `isapf view`: connect offering the given subprotocol(s) only, subscribe
// to every channel, wait for messages, call `ctl/status`, print one JSON line of what
// happened. Used by tests/test_view.py.
//
//   node foxglove_client.mjs URL SUBPROTOCOL[,SUBPROTOCOL...] [MIN_MESSAGES] [CA_PEM_FILE]
import { readFileSync } from "node:fs";

import wsProtocol from "@foxglove/ws-protocol"; // CommonJS: its default export
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;

const [url, protos, minArg, caFile] = process.argv.slice(2);
const minMessages = Number(minArg || 20);
const subprotocols = protos.split(",");
const options = caFile ? { ca: readFileSync(caFile) } : {};
const out = {
  subprotocol: null,
  serverInfo: null,
  channels: {},
  services: [],
  messages: 0,
  truthSteps: [],
  status: null,
  error: null,
};

function finish(code) {
  console.log(JSON.stringify(out));
  process.exit(code);
}
setTimeout(() => {
  out.error = out.error || "timeout";
  finish(2);
}, 90_000);

const ws = new WebSocket(url, subprotocols, options);
ws.on("unexpected-response", (_req, res) => {
  out.error = `HTTP ${res.statusCode}`;
  finish(3);
});
const client = new FoxgloveClient({ ws });
const serviceIds = {};
let called = false;

function maybeCall() {
  if (called || out.messages < minMessages || !("ctl/status" in serviceIds)) return;
  called = true;
  client.sendServiceCallRequest({
    serviceId: serviceIds["ctl/status"],
    callId: 7,
    encoding: "json",
    data: new TextEncoder().encode("{}"),
  });
}

client.on("open", () => {
  out.subprotocol = ws.protocol;
});
client.on("error", (e) => {
  out.error = String(e && e.message ? e.message : e);
});
client.on("close", () => {
  if (out.status === null) {
    out.error = out.error || "closed";
    finish(4);
  }
});
client.on("serverInfo", (info) => {
  out.serverInfo = info;
});
client.on("advertise", (channels) => {
  for (const ch of channels) {
    out.channels[ch.topic] = ch.schemaName;
    client.subscribe(ch.id);
  }
});
client.on("advertiseServices", (services) => {
  for (const s of services) {
    serviceIds[s.name] = s.id;
    out.services.push(s.name);
  }
  maybeCall();
});
client.on("message", ({ data }) => {
  out.messages += 1;
  const text = new TextDecoder().decode(data);
  const m = JSON.parse(text);
  if (m.type === "truth" && out.truthSteps.length < 1000) out.truthSteps.push(m.step);
  maybeCall();
});
client.on("serviceCallFailure", (f) => {
  out.error = `ctl/status failed: ${f.message}`;
  finish(5);
});
client.on("serviceCallResponse", (r) => {
  if (r.callId !== 7) return;
  out.status = JSON.parse(new TextDecoder().decode(r.data));
  client.close();
  finish(0);
});
