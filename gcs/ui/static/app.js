// rover-gcs live page: draws the WebSocket snapshots; buttons send commands back on the socket.
"use strict";
const COLORS = ["#1565c0", "#6a1b9a", "#00838f", "#ef6c00", "#ad1457", "#4e342e", "#283593", "#558b2f"];
const TRAIL_N = 1500;
const view = { static: { rovers: [] }, state: null, trails: {}, bounds: null };
window.gcsView = view;   // read by the browser tests
let ws = null;

function colorOf(i) { return COLORS[i % COLORS.length]; }
function fmt(v, d = 2, unit = "") { return (v === null || v === undefined) ? "–" : v.toFixed(d) + unit; }

function connect() {
  ws = new WebSocket(`ws://${location.host}/ws`);
  ws.onopen = () => { setConn(true); };
  ws.onclose = () => {
    const done = view.state && view.state.rovers.length && view.state.rovers.every((r) => r.phase === "done");
    setConn(false, done);
    setTimeout(connect, 1000);
  };
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.type === "static") {
      view.static = m; view.bounds = null; view.trails = m.trails || {}; buildPanels();
    }
    else if (m.type === "state") { view.state = m; addTrails(m); updatePanels(m); draw(); }
    else if (m.type === "ack") { logLine(`command ${m.request}: ${m.result}`); }
  };
}
function setConn(ok, done = false) {
  const el = document.getElementById("conn");
  el.textContent = ok ? "connected" : (done ? "run finished (GCS stopped); the page shows its last state" : "disconnected (retrying)");
  el.className = ok ? "ok" : "bad";
}
function send(rover, command) {
  if (ws && ws.readyState === 1) ws.send(JSON.stringify({ rover, command }));
  else logLine("not connected: command not sent");
}
function logLine(s) {
  const el = document.getElementById("log");
  el.textContent = (new Date().toLocaleTimeString() + "  " + s + "\n" + el.textContent).slice(0, 3000);
}

function addTrails(m) {
  for (const r of m.rovers) {
    const p = r.estimate || r.mocap;
    if (!p) continue;
    const tr = view.trails[r.name] || (view.trails[r.name] = []);
    const last = tr[tr.length - 1];
    if (!last || Math.hypot(last[0] - p.x, last[1] - p.y) > 0.005) tr.push([p.x, p.y]);
    if (tr.length > TRAIL_N) tr.splice(0, tr.length - TRAIL_N);
  }
}

function buildPanels() {
  const box = document.getElementById("rovers");
  box.innerHTML = "";
  view.static.rovers.forEach((r, i) => {
    const d = document.createElement("div");
    d.className = "rover"; d.id = "rover-" + r.name; d.dataset.name = r.name;
    d.style.setProperty("--c", colorOf(i));
    d.innerHTML = `<h2>${r.name} <small>${r.filter} + ${r.controller}</small></h2>
      <table>
        <tr><td>state</td><td class="f-state">–</td></tr>
        <tr><td>mode (heartbeat)</td><td class="f-mode">–</td></tr>
        <tr><td>armed</td><td class="f-armed">–</td></tr>
        <tr><td>battery</td><td class="f-battery">–</td></tr>
        <tr><td>link / mocap rate</td><td class="f-rates">–</td></tr>
        <tr><td>inlier rate</td><td class="f-inlier">–</td></tr>
        <tr><td>lateral error</td><td class="f-lateral">–</td></tr>
        <tr><td>progress</td><td class="f-progress">–</td></tr>
        <tr><td>position σ</td><td class="f-sigma">–</td></tr>
        <tr><td>hold events</td><td class="f-holds">–</td></tr>
      </table>
      <div class="buttons">
        <button class="hold" data-cmd="hold">HOLD</button>
        <button data-cmd="resume">RESUME</button>
        <button class="disarm" data-cmd="disarm">DISARM</button>
      </div>
      <div class="pending"></div>`;
    d.querySelectorAll("button").forEach((b) => b.onclick = () => {
      if (b.dataset.cmd === "disarm" && !confirm(`Disarm ${r.name}? This ends its run.`)) return;
      send(r.name, b.dataset.cmd);
    });
    box.appendChild(d);
  });
}

function updatePanels(m) {
  for (const r of m.rovers) {
    const d = document.getElementById("rover-" + r.name);
    if (!d) continue;
    const q = (c) => d.querySelector(".f-" + c);
    const st = r.phase === "drive" ? r.action : r.phase;
    q("state").textContent = st + (r.reason && r.action !== "drive" ? ` (${r.reason})` : "");
    q("state").className = "f-state state-" + r.action;
    q("mode").textContent = r.mode === null ? (r.dry_run ? "dry run" : "–") : r.mode;
    q("armed").textContent = r.armed === null ? "–" : (r.armed ? "ARMED" : "disarmed");
    q("battery").textContent = fmt(r.battery_v, 2, " V");
    q("rates").textContent = `${fmt(r.link_hz, 1)} msg/s / ${fmt(r.mocap_hz, 1)} Hz (wall clock)`;
    q("inlier").textContent = r.inlier_rate === null ? "– (filter has none)" : fmt(100 * r.inlier_rate, 1, " %");
    q("lateral").textContent = fmt(r.lateral_m, 3, " m");
    const L = (view.static.rovers.find((s) => s.name === r.name) || {}).path_length_m;
    q("progress").textContent = `${fmt(r.progress_m, 1)} / ${fmt(L, 1)} m`;
    q("sigma").textContent = r.estimate ? fmt(Math.sqrt(Math.max(r.estimate.cov_xy[0], r.estimate.cov_xy[2])) * 100, 2, " cm") : "–";
    q("holds").textContent = String(r.hold_events);
    d.dataset.mode = r.mode || ""; d.dataset.action = r.action;
    const p = d.querySelector(".pending");
    if (r.pending) {
      const c = r.pending.confirmed;
      p.className = "pending " + (c ? "ok" : "wait");
      p.textContent = `${r.pending.command.toUpperCase()}: ` + (c === null ? "applied (no vehicle link)" :
        c ? "confirmed by the vehicle's heartbeat" : `sent ${fmt(r.pending.age_s, 1)} s ago, waiting for the heartbeat`);
      p.dataset.confirmed = String(c);
    } else { p.textContent = ""; }
  }
}

function computeBounds() {
  let xs = [], ys = [];
  for (const r of view.static.rovers) for (const [x, y] of r.path) { xs.push(x); ys.push(y); }
  if (view.state) for (const r of view.state.rovers) for (const k of ["mocap", "estimate", "truth"]) {
    if (r[k]) { xs.push(r[k].x); ys.push(r[k].y); }
  }
  if (!xs.length) { xs = [-1, 1]; ys = [-1, 1]; }
  const b = { x0: Math.min(...xs), x1: Math.max(...xs), y0: Math.min(...ys), y1: Math.max(...ys) };
  const pad = Math.max(0.5, 0.08 * Math.max(b.x1 - b.x0, b.y1 - b.y0));
  return { x0: b.x0 - pad, x1: b.x1 + pad, y0: b.y0 - pad, y1: b.y1 + pad };
}

function draw() {
  const cv = document.getElementById("map"), g = cv.getContext("2d");
  const b = view.bounds = extend(view.bounds || computeBounds());
  const s = Math.min(cv.width / (b.x1 - b.x0), cv.height / (b.y1 - b.y0));
  const ox = (cv.width - s * (b.x1 - b.x0)) / 2, oy = (cv.height - s * (b.y1 - b.y0)) / 2;
  const X = (x) => ox + s * (x - b.x0), Y = (y) => cv.height - oy - s * (y - b.y0);
  view.toCanvas = (x, y) => [X(x), Y(y)];
  g.clearRect(0, 0, cv.width, cv.height);
  // 1 m grid
  g.strokeStyle = "#eceff1"; g.lineWidth = 1;
  const vx0 = b.x0 - ox / s, vx1 = b.x0 + (cv.width - ox) / s, vy0 = b.y0 - oy / s, vy1 = b.y0 + (cv.height - oy) / s;
  for (let x = Math.ceil(vx0); x <= vx1; x++) { g.beginPath(); g.moveTo(X(x), 0); g.lineTo(X(x), cv.height); g.stroke(); }
  for (let y = Math.ceil(vy0); y <= vy1; y++) { g.beginPath(); g.moveTo(0, Y(y)); g.lineTo(cv.width, Y(y)); g.stroke(); }
  document.getElementById("scale").textContent = "grid 1 m, x right, y up (ENU)";
  view.static.rovers.forEach((r) => {
    g.setLineDash([6, 4]); g.strokeStyle = "#333"; g.lineWidth = 1.5; g.beginPath();
    r.path.forEach(([x, y], k) => k ? g.lineTo(X(x), Y(y)) : g.moveTo(X(x), Y(y))); g.stroke(); g.setLineDash([]);
  });
  if (!view.state) return;
  view.state.rovers.forEach((r, i) => {
    const c = colorOf(i);
    const tr = view.trails[r.name] || [];
    g.strokeStyle = c; g.globalAlpha = 0.5; g.lineWidth = 2.5; g.beginPath();
    tr.forEach(([x, y], k) => k ? g.lineTo(X(x), Y(y)) : g.moveTo(X(x), Y(y))); g.stroke(); g.globalAlpha = 1;
    if (r.mocap) { g.fillStyle = "#9e9e9e"; g.beginPath(); g.arc(X(r.mocap.x), Y(r.mocap.y), 3, 0, 7); g.fill(); }
    if (r.truth) { g.strokeStyle = "#2e7d32"; g.lineWidth = 2; g.beginPath(); g.arc(X(r.truth.x), Y(r.truth.y), 8, 0, 7); g.stroke(); }
    if (r.estimate) {
      const e = r.estimate, [a, bb, cc] = e.cov_xy;
      if (a !== null && cc !== null) {
        const m = (a + cc) / 2, dd = Math.sqrt(((a - cc) / 2) ** 2 + bb * bb);
        const l1 = Math.sqrt(Math.max(m + dd, 0)), l2 = Math.sqrt(Math.max(m - dd, 0));
        const ang = 0.5 * Math.atan2(2 * bb, a - cc);
        g.strokeStyle = c; g.lineWidth = 1.5; g.beginPath();
        g.ellipse(X(e.x), Y(e.y), Math.max(3 * l1 * s, 1), Math.max(3 * l2 * s, 1), -ang, 0, 2 * Math.PI); g.stroke();
      }
      const h = 14;
      g.fillStyle = c; g.beginPath();
      g.moveTo(X(e.x) + h * Math.cos(e.yaw), Y(e.y) - h * Math.sin(e.yaw));
      g.lineTo(X(e.x) + 0.6 * h * Math.cos(e.yaw + 2.5), Y(e.y) - 0.6 * h * Math.sin(e.yaw + 2.5));
      g.lineTo(X(e.x) + 0.6 * h * Math.cos(e.yaw - 2.5), Y(e.y) - 0.6 * h * Math.sin(e.yaw - 2.5));
      g.closePath(); g.fill();
      g.fillStyle = "#222"; g.font = "12px sans-serif";
      g.fillText(r.name + (r.action === "hold" ? " HOLD" : ""), X(e.x) + 10, Y(e.y) - 10);
    }
  });
}

// grow the view when a rover leaves it (never shrink: a jumping map is hard to watch)
function extend(b) {
  if (!view.state) return b;
  for (const r of view.state.rovers) for (const k of ["mocap", "estimate", "truth"]) {
    const p = r[k]; if (!p) continue;
    if (p.x < b.x0 || p.x > b.x1 || p.y < b.y0 || p.y > b.y1) return computeBounds();
  }
  return b;
}

document.getElementById("hold-all").onclick = () => send("*", "hold");
connect();
