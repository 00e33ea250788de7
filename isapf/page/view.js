// isapf view page: speaks the subset of the Foxglove WebSocket protocol it needs (JSON
// channels, subscribe, service calls) and draws the swarm's scene top-down on a canvas.
"use strict";

const S = {
  channels: {}, // channel id -> channel
  subs: {}, // subscription id -> topic kind
  services: {}, // name -> service id
  calls: {}, // call id -> verb
  entities: {}, // scene entity id -> entity
  trails: {}, // agent -> [[x, y], ...] true positions seen
  estTrails: {}, // agent -> [[x, y], ...] estimates seen
  truth: null,
  metrics: null,
  events: [],
  step: -1,
  drawn: 0,
  frames: 0,
  dirty: true,
  nextCall: 1,
};
window.isapfView = S;
const $ = (id) => document.getElementById(id);
const TAB10 = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
  "#7f7f7f", "#bcbd22", "#17becf"];

function kindOf(topic) {
  if (topic === "scene") return "scene";
  if (topic.endsWith("/world/truth")) return "truth";
  if (topic.endsWith("/world/metrics")) return "metrics";
  if (topic.endsWith("/world/event")) return "event";
  return null;
}

function rgba(c, a) {
  if (!c) return "rgba(0,0,0,1)";
  const f = (v) => Math.round(255 * v);
  return `rgba(${f(c.r)},${f(c.g)},${f(c.b)},${a === undefined ? c.a : a})`;
}

function connect(cfg) {
  // the run's token (a secured run): the WebSocket asks for it as the page did
  const tok = cfg.token ? `/?token=${encodeURIComponent(cfg.token)}` : "";
  const url = `${cfg.tls ? "wss" : "ws"}://${location.hostname}:${cfg.ws_port}${tok}`;
  const ws = new WebSocket(url, cfg.subprotocols);
  ws.binaryType = "arraybuffer";
  S.ws = ws;
  ws.onopen = () => { $("conn").textContent = "connected"; $("conn").className = "ok"; };
  ws.onclose = () => {
    $("conn").textContent = "disconnected (retrying)"; $("conn").className = "bad";
    setTimeout(() => connect(cfg), 1000);
  };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") onJson(ws, JSON.parse(ev.data));
    else onBinary(new DataView(ev.data));
  };
}

function onJson(ws, m) {
  if (m.op === "advertise") {
    const subs = [];
    for (const ch of m.channels) {
      S.channels[ch.id] = ch;
      const kind = kindOf(ch.topic);
      if (kind && ch.encoding === "json") {
        const id = Object.keys(S.subs).length + 1;
        S.subs[id] = kind;
        subs.push({ id: id, channelId: ch.id });
      }
    }
    if (subs.length) ws.send(JSON.stringify({ op: "subscribe", subscriptions: subs }));
  } else if (m.op === "advertiseServices") {
    for (const sv of m.services) S.services[sv.name] = sv.id;
    let any = false;
    for (const verb of ["pause", "resume", "stop"]) {
      const ok = ("ctl/" + verb) in S.services;
      $(verb).disabled = !ok;
      any = any || ok;
    }
    $("ctlnote").textContent = any ? "control: the world's ctl/* (pause, resume, stop)"
      : "control: read-only view";
    if ("ctl/status" in S.services) call("status");
  } else if (m.op === "serviceCallFailure") {
    $("ctlnote").textContent = `${S.calls[m.callId] || "call"} failed: ${m.message}`;
  } else if (m.op === "status") {
    $("ctlnote").textContent = m.message;
  }
}

function onBinary(dv) {
  const op = dv.getUint8(0);
  if (op === 1) { // message data: sub id u32, log time u64, payload
    const kind = S.subs[dv.getUint32(1, true)];
    const text = new TextDecoder().decode(new Uint8Array(dv.buffer, dv.byteOffset + 13));
    onMessage(kind, JSON.parse(text));
  } else if (op === 3) { // service call response: service id, call id, encoding, payload
    const callId = dv.getUint32(5, true);
    const encLen = dv.getUint32(9, true);
    const body = new Uint8Array(dv.buffer, dv.byteOffset + 13 + encLen);
    try {
      const r = JSON.parse(new TextDecoder().decode(body));
      if (r.state) $("state").textContent = r.state;
      if (S.calls[callId] !== "status") $("ctlnote").textContent = `${S.calls[callId]}: ok`;
    } catch (e) { /* not JSON: ignore */ }
  }
}

function push(trails, aid, x, y) {
  const t = trails[aid] || (trails[aid] = []);
  const last = t[t.length - 1];
  if (!last || last[0] !== x || last[1] !== y) t.push([x, y]);
  if (t.length > 5000) t.splice(0, t.length - 2500);
}

function onMessage(kind, m) {
  if (kind === "scene") {
    for (const d of m.deletions || []) {
      if (d.type === 1) S.entities = {}; else delete S.entities[d.id];
    }
    for (const e of m.entities || []) {
      S.entities[e.id] = e;
      const g = /^agent\/(.+)\/estimate$/.exec(e.id);
      if (g && e.spheres.length) {
        const p = e.spheres[0].pose.position;
        push(S.estTrails, g[1], p.x, p.y);
      }
    }
  } else if (kind === "truth") {
    S.truth = m;
    S.step = Math.max(S.step, m.step);
    m.ids.forEach((aid, k) => push(S.trails, aid, m.pos[k][0], m.pos[k][1]));
  } else if (kind === "metrics") {
    S.metrics = m;
  } else if (kind === "event") {
    S.events.unshift(m);
    S.events.length = Math.min(S.events.length, 30);
    if (m.kind === "paused") $("state").textContent = "paused";
    if (m.kind === "resumed") $("state").textContent = "running";
    renderEvents();
  }
  S.dirty = true;
}

function call(verb) {
  const sid = S.services["ctl/" + verb];
  if (sid === undefined || !S.ws) return;
  const id = S.nextCall++;
  S.calls[id] = verb;
  const enc = new TextEncoder().encode("json");
  const body = new TextEncoder().encode("{}");
  const buf = new ArrayBuffer(13 + enc.length + body.length);
  const dv = new DataView(buf);
  dv.setUint8(0, 2);
  dv.setUint32(1, sid, true);
  dv.setUint32(5, id, true);
  dv.setUint32(9, enc.length, true);
  new Uint8Array(buf, 13).set(enc);
  new Uint8Array(buf, 13 + enc.length).set(body);
  S.ws.send(buf);
}

function renderEvents() {
  const ul = $("events");
  ul.textContent = "";
  for (const e of S.events.slice(0, 12)) {
    const li = document.createElement("li");
    li.textContent = `step ${e.step}: ${e.kind}${e.node ? " " + e.node : ""}`;
    ul.appendChild(li);
  }
}

function agentColor(aid) {
  const e = S.entities[`agent/${aid}/truth`];
  if (e && e.spheres.length) return rgba(e.spheres[0].color, 1);
  const ids = Object.keys(S.trails).sort();
  return TAB10[Math.max(0, ids.indexOf(aid)) % 10];
}

function bounds() {
  let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
  const add = (x, y) => {
    x0 = Math.min(x0, x); y0 = Math.min(y0, y); x1 = Math.max(x1, x); y1 = Math.max(y1, y);
  };
  for (const e of Object.values(S.entities)) {
    if (e.id.endsWith("/links") || e.id.endsWith("/estimate")) continue;
    for (const k of ["cubes", "spheres", "cylinders"]) {
      for (const p of e[k] || []) add(p.pose.position.x, p.pose.position.y);
    }
  }
  for (const t of Object.values(S.trails)) for (const [x, y] of t) add(x, y);
  if (!isFinite(x0)) return [-1, -1, 1, 1];
  const pad = 0.08 * Math.max(x1 - x0, y1 - y0, 1) + 1;
  return [x0 - pad, y0 - pad, x1 + pad, y1 + pad];
}

function draw() {
  const cv = $("scene");
  const r = cv.getBoundingClientRect();
  const dpr = window.devicePixelRatio || 1;
  const W = Math.max(200, Math.round(r.width * dpr)), H = Math.max(200, Math.round(r.height * dpr));
  if (cv.width !== W || cv.height !== H) { cv.width = W; cv.height = H; }
  const g = cv.getContext("2d");
  g.clearRect(0, 0, W, H);
  const [x0, y0, x1, y1] = bounds();
  const sc = Math.min(W / (x1 - x0), H / (y1 - y0));
  const ox = (W - sc * (x1 - x0)) / 2, oy = (H - sc * (y1 - y0)) / 2;
  const X = (x) => ox + sc * (x - x0), Y = (y) => H - oy - sc * (y - y0);
  // grid, 10 m
  g.strokeStyle = "#eee"; g.lineWidth = 1;
  for (let gx = Math.ceil(x0 / 10) * 10; gx <= x1; gx += 10) {
    g.beginPath(); g.moveTo(X(gx), 0); g.lineTo(X(gx), H); g.stroke();
  }
  for (let gy = Math.ceil(y0 / 10) * 10; gy <= y1; gy += 10) {
    g.beginPath(); g.moveTo(0, Y(gy)); g.lineTo(W, Y(gy)); g.stroke();
  }
  const ents = Object.values(S.entities);
  // radio links
  for (const e of ents.filter((e) => e.id.endsWith("/links"))) {
    for (const ln of e.lines) {
      g.strokeStyle = rgba(ln.color); g.lineWidth = dpr;
      g.beginPath();
      for (let i = 0; i + 1 < ln.points.length; i += 2) {
        g.moveTo(X(ln.points[i].x), Y(ln.points[i].y));
        g.lineTo(X(ln.points[i + 1].x), Y(ln.points[i + 1].y));
      }
      g.stroke();
    }
  }
  // obstacles
  for (const e of ents.filter((e) => e.id === "obstacles")) {
    for (const c of e.cylinders) {
      g.fillStyle = rgba(c.color);
      g.beginPath();
      g.arc(X(c.pose.position.x), Y(c.pose.position.y), (sc * c.size.x) / 2, 0, 2 * Math.PI);
      g.fill();
    }
  }
  // paths: estimated (thin, faint) and true (solid)
  const line = (pts, color, width, alpha) => {
    if (pts.length < 2) return;
    g.strokeStyle = color; g.lineWidth = width * dpr; g.globalAlpha = alpha;
    g.beginPath(); g.moveTo(X(pts[0][0]), Y(pts[0][1]));
    for (const [x, y] of pts) g.lineTo(X(x), Y(y));
    g.stroke(); g.globalAlpha = 1;
  };
  for (const [aid, t] of Object.entries(S.estTrails)) line(t, agentColor(aid), 1, 0.35);
  for (const [aid, t] of Object.entries(S.trails)) line(t, agentColor(aid), 2, 1);
  // waypoints and anchors
  g.textAlign = "center"; g.textBaseline = "bottom";
  for (const e of ents.filter((e) => e.id.startsWith("waypoints/"))) {
    e.spheres.forEach((s, i) => {
      const x = X(s.pose.position.x), y = Y(s.pose.position.y);
      g.fillStyle = rgba(s.color); g.beginPath(); g.arc(x, y, 5 * dpr, 0, 2 * Math.PI); g.fill();
      const t = e.texts[i];
      if (t) { g.fillStyle = rgba(t.color); g.font = `${12 * dpr}px sans-serif`; g.fillText(t.text, x, y - 6 * dpr); }
    });
  }
  for (const e of ents.filter((e) => e.id === "anchors")) {
    e.cubes.forEach((c, i) => {
      const x = X(c.pose.position.x), y = Y(c.pose.position.y), h = 7 * dpr;
      g.fillStyle = "#555"; g.fillRect(x - h, y - h, 2 * h, 2 * h);
      const t = e.texts[i];
      if (t) { g.fillStyle = "#333"; g.font = `${12 * dpr}px sans-serif`; g.fillText(t.text, x, y - h - 2); }
    });
  }
  // estimates with their uncertainty (the filter's 1-sigma ellipse, or a disc of radius
  // sqrt(var)), then the true positions
  for (const e of ents.filter((e) => /^agent\/.+\/estimate$/.test(e.id))) {
    const [dot, disc] = e.spheres;
    if (disc) {
      const q = disc.pose.orientation || { z: 0, w: 1 };
      const yaw = 2 * Math.atan2(q.z || 0, q.w === undefined ? 1 : q.w);
      g.fillStyle = rgba(disc.color, 0.18);
      g.beginPath();
      // the canvas's y points down: a rotation by yaw in the world is -yaw on the page
      g.ellipse(X(disc.pose.position.x), Y(disc.pose.position.y), Math.max(1, (sc * disc.size.x) / 2),
        Math.max(1, (sc * disc.size.y) / 2), -yaw, 0, 2 * Math.PI);
      g.fill();
    }
    if (dot) {
      g.strokeStyle = rgba(dot.color, 1); g.lineWidth = 2 * dpr;
      g.beginPath(); g.arc(X(dot.pose.position.x), Y(dot.pose.position.y), 6 * dpr, 0, 2 * Math.PI); g.stroke();
    }
  }
  let drawn = 0;
  if (S.truth) {
    S.truth.ids.forEach((aid, k) => {
      const [px, py] = S.truth.pos[k];
      const x = X(px), y = Y(py);
      g.fillStyle = agentColor(aid);
      g.beginPath(); g.arc(x, y, 6 * dpr, 0, 2 * Math.PI); g.fill();
      g.fillStyle = "#222"; g.font = `bold ${12 * dpr}px sans-serif`; g.fillText(aid, x, y - 8 * dpr);
      drawn += 1;
    });
  }
  S.drawn = drawn;
  S.frames += 1;
  g.textAlign = "left"; g.textBaseline = "top"; g.fillStyle = "#444"; g.font = `${13 * dpr}px sans-serif`;
  g.fillText(`step ${S.step}`, 10 * dpr, 8 * dpr);
  renderPanel();
}

function renderPanel() {
  $("step").textContent = S.step >= 0 ? String(S.step) : "-";
  document.body.dataset.step = String(S.step);
  document.body.dataset.drawn = String(S.drawn);
  if (S.truth) $("crb").textContent = `${S.truth.crb.toFixed(3)} m`;
  if (S.metrics && S.metrics.rmse !== null) $("rmse").textContent = `${S.metrics.rmse.toFixed(3)} m (step ${S.metrics.step})`;
  if (!S.truth) return;
  const tb = $("agents").tBodies[0];
  S.truth.ids.forEach((aid, k) => {
    let tr = tb.querySelector(`tr[data-agent="${aid}"]`);
    if (!tr) {
      tr = document.createElement("tr");
      tr.dataset.agent = aid;
      tr.innerHTML = "<td></td><td></td><td></td><td></td><td></td>";
      tb.appendChild(tr);
    }
    const [px, py] = S.truth.pos[k];
    const e = S.entities[`agent/${aid}/estimate`];
    let sd = "-", err = "-";
    if (e && e.spheres.length > 1) {
      const p = e.spheres[0].pose.position;
      sd = (e.spheres[1].size.x / 2).toFixed(2);
      err = Math.hypot(p.x - px, p.y - py).toFixed(2);
    }
    const c = tr.cells;
    c[0].innerHTML = `<span class="sw" style="background:${agentColor(aid)}"></span>`;
    c[0].appendChild(document.createTextNode(aid));
    c[1].textContent = px.toFixed(2); c[2].textContent = py.toFixed(2);
    c[3].textContent = sd; c[4].textContent = err;
  });
}

setInterval(() => { if (S.dirty) { S.dirty = false; draw(); } }, 100);
window.addEventListener("resize", () => { S.dirty = true; });
for (const verb of ["pause", "resume", "stop"]) $(verb).onclick = () => call(verb);

fetch("config.json").then((r) => {
  if (!r.ok) throw new Error(`config.json: HTTP ${r.status}`);
  return r.json();
}).then((cfg) => {
  $("swarm").textContent = cfg.swarm + (cfg.source === "recording" ? " (recording)" : "");
  if (!cfg.control) $("ctlnote").textContent = "control: read-only view";
  connect(cfg);
}).catch((e) => { $("conn").textContent = String(e); $("conn").className = "bad"; });
