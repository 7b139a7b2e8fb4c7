// Commissioning page: one WebSocket for the live state and the camera image, fetch() for
// the tuning. Plots keep the last 60 s, appended from the rows the server sends.
"use strict";
const WINDOW_S = 60;
const $ = (id) => document.getElementById(id);
const data = {};  // column -> array, the last 60 s
const PLOTS = [
  ["velocity (m/s)", ["u", "v"]],
  ["altitude (m)", ["altitude"]],
  ["line offset (m) and angle (rad)", ["line_offset", "line_angle"]],
  ["frames per second", ["fps"]],
  ["latency (ms)", ["latency_ms"]],
  ["stage time per frame (ms)", ["supervisor", "lasers", "line", "rate", "tokens", "motion", "fusion"]],
];
const COLOURS = ["#4cf", "#fa4", "#6e6", "#f6c", "#ff6", "#c9f", "#f66"];
const plots = [];
let imageUrl = null;
window.pageStats = { images: 0, states: 0, lastFrame: -1 };

function token() { return $("token").value; }

function makePlots() {
  for (const [title, cols] of PLOTS) {
    const div = document.createElement("div");
    $("plots").appendChild(div);
    const series = [{}].concat(cols.map((c, i) => ({ label: c, stroke: COLOURS[i], width: 1.5 })));
    const u = new uPlot({
      title, width: 420, height: 170, series,
      scales: { x: { time: false } },
      axes: [{ stroke: "#aaa", grid: { stroke: "#333" } }, { stroke: "#aaa", grid: { stroke: "#333" } }],
    }, [[]].concat(cols.map(() => [])), div);
    plots.push([u, cols]);
  }
}

function fpsOf(t) {
  // frames in the second before each row
  const out = new Array(t.length);
  let j = 0;
  for (let i = 0; i < t.length; i++) {
    while (t[j] <= t[i] - 1) j++;
    out[i] = t[i] - t[0] >= 1 ? i - j + 1 : null;
  }
  return out;
}

function appendSeries(s) {
  if (!s.t || !s.t.length) return;
  for (const k of Object.keys(s)) data[k] = (data[k] || []).concat(s[k]);
  const tEnd = data.t[data.t.length - 1];
  let cut = 0;
  while (cut < data.t.length && data.t[cut] < tEnd - WINDOW_S) cut++;
  if (cut) for (const k of Object.keys(data)) data[k] = data[k].slice(cut);
  data.fps = fpsOf(data.t);
  const x = data.t.map((t) => t - tEnd);
  for (const [u, cols] of plots) u.setData([x].concat(cols.map((c) => data[c])));
  window.pageStats.lastT = tEnd;
  window.pageStats.rows = data.t.length;
}

function fmt(v, d = 3) {
  if (v === null || v === undefined) return "—";
  if (typeof v === "number") return Number.isInteger(v) ? String(v) : v.toFixed(d);
  return String(v);
}

function table(el, obj) {
  el.innerHTML = "";
  for (const [k, v] of Object.entries(obj)) {
    const tr = el.insertRow();
    tr.insertCell().textContent = k;
    tr.insertCell().textContent = typeof v === "object" && v !== null ? JSON.stringify(v) : fmt(v);
  }
}

function histogram(title, counts) {
  const c = document.createElement("canvas");
  c.width = 160; c.height = 60;
  const g = c.getContext("2d");
  const max = Math.max(...counts, 1);
  g.fillStyle = "#8cf";
  const w = c.width / counts.length;
  counts.forEach((n, i) => g.fillRect(i * w, c.height - (n / max) * c.height, w - 1, (n / max) * c.height));
  const box = document.createElement("div");
  box.className = "hist";
  box.append(title, document.createElement("br"), c);
  return box;
}

function showState(st) {
  window.pageStats.states++;
  $("mode").textContent = st.mode;
  $("source").textContent = st.source;
  $("state").textContent = st.state + (st.paused ? " (paused)" : "");
  $("state").className = "pill " + (st.state === "delivering" ? "ok" : "bad");
  $("pause").hidden = st.mode !== "replay";
  $("pause").textContent = st.paused ? "resume" : "pause";
  $("pause").dataset.paused = st.paused ? "1" : "";
  appendSeries(st.series);
  table($("counters"), Object.assign({ processed: st.processed }, st.counters));
  const f = st.frame;
  if (f) {
    window.pageStats.lastFrame = f.index;
    const v = f.verdict;
    $("verdict").innerHTML = "";
    const verdict = v.pattern_present ? "pattern present" : (v.image_usable ? "image usable, no pattern" : "image unusable");
    const span = document.createElement("span");
    span.className = "pill " + (v.pattern_present ? "ok" : "bad");
    span.id = "verdict-text";
    span.textContent = verdict + (v.reason ? ": " + v.reason : "");
    $("verdict").append(span, ` σ > ${f.thresholds.sigma_min}, ρ < ${f.thresholds.rho_max}`);
    $("hists").innerHTML = "";
    for (const [k, h] of Object.entries(f.histograms)) $("hists").appendChild(histogram(k, h));
    table($("estimate"), Object.assign({}, f.estimate, f.gates, f.channels));
    $("frameinfo").textContent = `frame ${f.index}  t=${fmt(f.t, 2)} s  latency ${fmt(f.latency_ms, 1)} ms`;
  }
  const l = st.link;
  if (l) {
    const hb = l.autopilot_heartbeat || {};
    table($("link"), {
      link: l.link_up ? "up" : (l.link_open ? "open, no autopilot" : "closed"),
      autopilot: l.autopilot ? `system ${l.autopilot[0]} component ${l.autopilot[1]}` : "none seen",
      armed: hb.armed, "EKF odometry": l.ekf_odometry || "not reported",
      "sent": l.sent, "received": l.received, "our text": l.status_text,
    });
    $("texts").innerHTML = "";
    for (const [t, sev, text] of (l.autopilot_texts || []).slice(-12).reverse()) {
      const li = document.createElement("li");
      li.textContent = `${new Date(t * 1000).toLocaleTimeString()} [${sev}] ${text}`;
      $("texts").appendChild(li);
    }
  } else {
    table($("link"), { link: "no MAVLink in this mode" });
  }
}

function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.binaryType = "blob";
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") { showState(JSON.parse(ev.data)); return; }
    const url = URL.createObjectURL(ev.data);
    $("camera").onload = () => {
      if (imageUrl) URL.revokeObjectURL(imageUrl);
      imageUrl = url;
      window.pageStats.images++;
      ws.send("shown");
    };
    $("camera").onerror = () => { URL.revokeObjectURL(url); ws.send("shown"); };
    $("camera").src = url;
  };
  ws.onclose = () => { $("state").textContent = "disconnected"; setTimeout(connect, 1000); };
}

function message(text, ok) {
  $("message").textContent = text;
  $("message").className = ok ? "done" : "error";
}

async function post(url, body) {
  const r = await fetch(url, {
    method: "POST", headers: { "Content-Type": "application/json", "X-Token": token() },
    body: JSON.stringify(body),
  });
  let j;
  try { j = await r.json(); } catch (e) { j = { ok: false, message: `HTTP ${r.status}` }; }
  message(j.message, r.ok);
  return r.ok ? j : null;
}

function parseValue(text, original) {
  if (typeof original === "number") { const n = Number(text); return text.trim() === "" || isNaN(n) ? text : n; }
  if (typeof original === "boolean") return text === "true" ? true : (text === "false" ? false : text);
  if (Array.isArray(original)) { try { return JSON.parse(text); } catch (e) { return text; } }
  return text;
}

async function loadKeys() {
  const r = await fetch("/api/config");
  const j = await r.json();
  $("keys").innerHTML = "";
  let section = null;
  for (const k of j.keys) {
    if (k.section !== section) {
      section = k.section;
      const h = document.createElement("h3");
      h.textContent = `[${section}]` + (k.live ? "" : " (at the next start)");
      $("keys").appendChild(h);
    }
    const div = document.createElement("div");
    div.className = "key";
    const id = `key-${k.section}-${k.key}`;
    const range = k.choices ? ` (${k.choices.join(", ")})` :
      (k.lo !== null || k.hi !== null ? ` (${k.lo ?? ""}…${k.hi ?? ""})` : "");
    const input = document.createElement("input");
    input.id = id;
    input.value = Array.isArray(k.value) ? JSON.stringify(k.value) : String(k.value);
    input.dataset.original = input.value;
    input.addEventListener("change", async () => {
      const res = await post("/api/config", { section: k.section, key: k.key, value: parseValue(input.value, k.value) });
      if (res) { k.value = res.value; input.value = Array.isArray(res.value) ? JSON.stringify(res.value) : String(res.value); }
      else input.value = input.dataset.original;
      input.dataset.original = input.value;
    });
    const label = document.createElement("label");
    label.htmlFor = id;
    label.textContent = k.key;
    const help = document.createElement("div");
    help.className = "help";
    help.textContent = k.help + range;
    div.append(label, " ", input, help);
    $("keys").appendChild(div);
  }
}

$("save").addEventListener("click", () => post("/api/save", {}));
$("pause").addEventListener("click", () => post("/api/pause", { paused: !$("pause").dataset.paused }));
makePlots();
loadKeys();
connect();
