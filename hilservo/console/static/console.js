// hilservo console: the live page. Reads /api/stream (Server-Sent Events), plots with uPlot, and sends the
// operator's commands with the token the page got from its URL (Authorization: Bearer).
"use strict";

const QUERY = new URLSearchParams(location.search);
const TOKEN = QUERY.get("token") || "";
const HZ = Number(QUERY.get("hz")) || 20; // values a second from the stream (the plots redraw at most 10)
const WINDOW_S = 10;
const $ = (id) => document.getElementById(id);
const fmt = (v, digits) => (v === null || v === undefined ? "-" : Number(v).toFixed(digits));

function api(method, path, body) {
  const opts = { method, headers: { Authorization: "Bearer " + TOKEN } };
  if (body !== undefined) {
    opts.headers["Content-Type"] = "application/json";
    opts.body = JSON.stringify(body);
  }
  return fetch(path, opts).then(async (r) => {
    const data = await r.json().catch(() => ({}));
    if (!r.ok) throw new Error(data.error || r.status + " " + r.statusText);
    return data;
  });
}

function say(text, ok) {
  const m = $("message");
  m.textContent = text;
  m.style.color = ok ? "#2f8132" : "#7a2e0e";
}

// -- plots ---------------------------------------------------------------------------------------------
const series = { t: [], ex: [], ey: [], ux: [], uy: [], xd: [], yd: [], xm: [], ym: [] };

function makePlot(el, labels, colors, unit) {
  const opts = {
    width: Math.max(300, el.clientWidth || 420), height: 250, legend: { show: true },
    scales: { x: { time: false } },
    axes: [{ label: "t (s)" }, { label: unit }],
    series: [{ label: "t" }].concat(labels.map((l, i) => ({ label: l, stroke: colors[i], width: 1.5 }))),
  };
  return new uPlot(opts, [[], [], []], el);
}

const plotE = makePlot($("plot-e"), ["e_x", "e_y"], ["#1f6fb5", "#c81e1e"], "µm");
const plotU = makePlot($("plot-u"), ["u_x", "u_y"], ["#1f6fb5", "#c81e1e"], "V");

function drawXY() {
  const c = $("plot-xy"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const gain = Number($("xy-gain").value);
  const xm = gain === 1 ? series.xm : series.xd.map((x, i) => (series.ex[i] === null ? null : x - series.ex[i] * 1e-3 * gain));
  const ym = gain === 1 ? series.ym : series.yd.map((y, i) => (series.ey[i] === null ? null : y - series.ey[i] * 1e-3 * gain));
  const xs = series.xd.concat(xm).filter(Number.isFinite);
  const ys = series.yd.concat(ym).filter(Number.isFinite);
  if (!xs.length) return;
  const lo = Math.min(Math.min(...xs), Math.min(...ys)), hi = Math.max(Math.max(...xs), Math.max(...ys));
  const span = Math.max(hi - lo, 1e-6), pad = 16, s = (c.width - 2 * pad) / span;
  const cx = (Math.min(...xs) + Math.max(...xs)) / 2, cy = (Math.min(...ys) + Math.max(...ys)) / 2;
  const px = (x) => c.width / 2 + (x - cx) * s, py = (y) => c.height / 2 - (y - cy) * s;
  for (const [xa, ya, color, w] of [[series.xd, series.yd, "#9aa5b1", 3], [xm, ym, "#c81e1e", 1.2]]) {
    g.strokeStyle = color; g.lineWidth = w; g.beginPath();
    let pen = false;
    for (let i = 0; i < xa.length; i++) {
      if (!Number.isFinite(xa[i]) || !Number.isFinite(ya[i])) { pen = false; continue; }
      if (pen) g.lineTo(px(xa[i]), py(ya[i])); else g.moveTo(px(xa[i]), py(ya[i]));
      pen = true;
    }
    g.stroke();
  }
  g.fillStyle = "#52606d"; g.font = "11px system-ui";
  g.fillText(`${span.toFixed(1)} mm across` + (gain === 1 ? "" : `; measured: error ×${gain}`), 6, c.height - 6);
}

function clearSeries() {
  for (const k in series) series[k].length = 0;
}

function append(points) {
  // columns: t (s), e_x, e_y (µm), u_x, u_y (V), desired x, y (mm) (hilservo/console/server.py PLOT_UNITS)
  const [t, ex, ey, ux, uy, xd, yd] = points;
  for (let i = 0; i < t.length; i++) {
    series.t.push(t[i]);
    series.ex.push(ex[i]); series.ey.push(ey[i]);
    series.ux.push(ux[i]); series.uy.push(uy[i]);
    series.xd.push(xd[i]); series.yd.push(yd[i]);
    series.xm.push(xd[i] === null || ex[i] === null ? null : xd[i] - ex[i] * 1e-3);
    series.ym.push(yd[i] === null || ey[i] === null ? null : yd[i] - ey[i] * 1e-3);
  }
  const tEnd = series.t[series.t.length - 1];
  let cut = 0;
  while (cut < series.t.length && series.t[cut] < tEnd - WINDOW_S) cut++;
  if (cut) for (const k in series) series[k].splice(0, cut);
}

// The stream only appends; the plots are drawn on the first event of each DRAW_MS slot, once however many
// events came since: 10 times a second from 20 events (no timers: the browser shares the machine with the
// loop; docs/console.md has what it costs). Slots, not "DRAW_MS since the last draw": that skipped the
// event 99 ms after a draw and drew at the next, 150 ms apart. After a stall it draws once, then half a
// slot later, not a burst.
const DRAW_MS = 100;
// live_first_ms / live_last_ms: the first and the latest event that brought new rows (the redraw rate is
// draws over that span: before a run's first row and after its last there is nothing new to draw)
const stats = { events: 0, draws: 0, draw_ms: 0, handle_ms: 0, draw_errors: 0, last_error: "",
  live_first_ms: null, live_last_ms: null };
window.consoleStats = stats;
let dirty = false, nextDraw = -Infinity;
function redraw() { dirty = true; }
function drawIfDue() {
  const t0 = performance.now();
  if (!dirty || t0 < nextDraw) return;
  nextDraw = Math.max(nextDraw + DRAW_MS, t0 + DRAW_MS / 2);
  dirty = false;
  try {
    plotE.setData([series.t, series.ex, series.ey]);
    plotU.setData([series.t, series.ux, series.uy]);
    drawXY();
  } catch (e) {
    stats.draw_errors++; stats.last_error = String(e);
  }
  stats.draws++; stats.draw_ms += performance.now() - t0;
}

// -- live values ---------------------------------------------------------------------------------------
let updates = 0, lastRuns = "", shownFailure = "";
setInterval(() => { $("v-ups").textContent = String(updates); updates = 0; }, 1000);

function show(live) {
  updates++;
  $("run-name").textContent = live.run || "no run yet";
  const st = $("run-status");
  st.textContent = live.run_status; st.className = "badge status-" + live.run_status;
  const state = $("state");
  state.textContent = live.state; state.className = "badge state-" + live.state;
  $("fault").textContent = live.bus && live.bus.fault ? "fault " + live.bus.fault : "";
  $("v-cycle").textContent = live.cycle === null ? "-" : String(live.cycle);
  $("v-t").textContent = fmt(live.t_s, 3);
  $("v-ex").textContent = fmt(live.e_x_um, 2);
  $("v-ey").textContent = fmt(live.e_y_um, 2);
  $("v-ux").textContent = fmt(live.u_x_v, 3);
  $("v-uy").textContent = fmt(live.u_y_v, 3);
  $("v-misses").textContent = live.deadline_misses === null ? "-" : String(live.deadline_misses);
  $("v-late").textContent = live.late_syncs === null ? "-" : `${live.late_syncs} (max ${fmt(live.late_max_ms, 1)} ms)`;
  $("v-pauses").textContent = live.host_pauses === null ? (live.run_status === "running" ? "at the end" : "-") :
    String(live.host_pauses);
  $("v-rtf").textContent = fmt(live.realtime_factor, 3);
  $("v-load").textContent = live.bus && live.bus.bus_load !== undefined ? fmt(live.bus.bus_load * 100, 1) + " %" : "-";
  const behind = live.bus && live.bus.behind_s > 0.2 ? `heard ${fmt(live.bus.behind_s, 1)} s late` : "";
  const lost = live.bus && live.bus.kernel_drops ? `${live.bus.kernel_drops} frames lost` : "";
  const skipped = live.bus && live.bus.resyncs ? `skipped to the present ${live.bus.resyncs}x` : "";
  const notes = [behind, lost, skipped].filter(Boolean).join("; ");
  $("v-load").title = notes || "as heard, the last second";
  $("v-load-note").textContent = notes;
  if (live.bus && live.bus.bitrate) $("l-load").textContent = `bus load at ${live.bus.bitrate / 1e6} Mbit/s`;
  $("v-fps").textContent = live.bus && live.bus.frames_per_s !== undefined ? String(live.bus.frames_per_s) : "-";
  $("stop").disabled = !(live.started_here && live.run_status === "running");
  $("start").disabled = live.run_status === "running";
  showTuning(live.live_tuning);
  const started = live.last_start;
  if (started && started.exit_code === 2 && started.run !== shownFailure) {
    shownFailure = started.run;
    say(`${started.run} did not start: ${started.last_line}`, false);
  }
  const key = live.run + live.run_status;
  if (key !== lastRuns) { lastRuns = key; loadRuns(); }
}

function connect() {
  const es = new EventSource(`/api/stream?hz=${HZ}&token=${encodeURIComponent(TOKEN)}`);
  es.onmessage = (ev) => {
    const t0 = performance.now();
    const live = JSON.parse(ev.data);
    if (live.new_run) clearSeries();
    if (live.points) {
      append(live.points); redraw();
      if (stats.live_first_ms === null) stats.live_first_ms = t0;
      stats.live_last_ms = t0;
    }
    drawIfDue();
    show(live);
    stats.events++; stats.handle_ms += performance.now() - t0;
  };
  es.onerror = () => say("the console's stream broke off; retrying", false);
}

// -- commands ------------------------------------------------------------------------------------------
$("estop").addEventListener("click", () => {
  api("POST", "/api/estop").then((r) => say(r.confirmed ? `E-STOP: the drive confirmed in ${r.ms} ms` :
    "E-STOP sent; no drive confirmed it", r.confirmed)).catch((e) => say("E-STOP failed: " + e.message, false));
});
$("reset").addEventListener("click", () => {
  api("POST", "/api/reset").then((r) => say(r.confirmed ? "fault reset: the drive is DISABLED" :
    "reset sent; no drive confirmed it", r.confirmed)).catch((e) => say("reset failed: " + e.message, false));
});
$("stop").addEventListener("click", () => {
  api("POST", "/api/stop").then((r) => say(`stopping ${r.stopping} (controlled stop)`, true))
    .catch((e) => say(e.message, false));
});

function showTuning(t) {
  const form = $("tune-form");
  form.hidden = !t;
  if (!t) return;
  for (const [id, key] of [["t-k", "k_per_j"], ["t-g", "gamma_per_j"]]) {
    const input = $(id);
    if (input.dataset.shown !== String(t[key])) { input.value = t[key]; input.dataset.shown = String(t[key]); }
    const [lo, hi] = t.limits[key];
    Object.assign(input, { min: lo, max: hi });
    $(id + "-lim").textContent = `[${lo}, ${hi}]`;
  }
  $("t-now").textContent = `in effect: K/J ${t.k_per_j}, Γ/J ${t.gamma_per_j}` +
    (t.last_cycle !== null ? ` (changed at cycle ${t.last_cycle})` : "");
}
$("tune-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const body = { k_per_j: Number($("t-k").value), gamma_per_j: Number($("t-g").value) };
  api("POST", "/api/tune", body).then((r) => {
    say(`gains ${r.status} at cycle ${r.cycle}: K/J ${r.k_per_j}, Γ/J ${r.gamma_per_j}`, r.status === "applied");
  }).catch((e) => say("tune: " + e.message, false));
});

let laws = {};
function paramInputs() {
  const box = $("f-params"), law = laws[$("f-controller").value] || {};
  box.textContent = "";
  for (const [name, lim] of Object.entries(law)) {
    const label = document.createElement("label");
    label.title = lim.text;
    const input = document.createElement("input");
    Object.assign(input, { type: "number", name, value: lim.paper, min: lim.low, max: lim.high, step: "any" });
    input.dataset.param = name;
    const span = document.createElement("span");
    span.className = "limits";
    span.textContent = `[${lim.low}, ${lim.high}] ${lim.unit}`;
    label.append(`${name} `, span, input);
    box.append(label);
  }
}

function startForm() {
  const sets = $("f-set");
  for (let n = 1; n <= 8; n++) sets.append(new Option(`set ${n}`, String(n)));
  $("f-kind").addEventListener("change", () => {
    $("l-set").hidden = $("f-kind").value !== "experiment";
    $("l-seconds").hidden = $("f-kind").value === "experiment";
  });
  $("l-set").hidden = true;
  api("GET", "/api/choices").then((c) => {  // the clocks and profiles the rig knows, the default first
    for (const name of c.clocks) $("f-clock").append(new Option(name, name));
    for (const name of c.profiles) $("f-profile").append(new Option(name, name));
  });
  api("GET", "/api/laws").then((t) => {
    laws = t;
    for (const name of Object.keys(t)) $("f-controller").append(new Option(name, name));
    $("f-controller").value = "pd";
    paramInputs();
  });
  $("f-controller").addEventListener("change", paramInputs);
  $("start-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const params = {};
    for (const input of $("f-params").querySelectorAll("input")) params[input.dataset.param] = Number(input.value);
    const body = { kind: $("f-kind").value, controller: $("f-controller").value, params,
                   profile: $("f-profile").value, clock: $("f-clock").value };
    if (body.kind === "experiment") body.set = Number($("f-set").value);
    else if ($("f-seconds").value) body.seconds = Number($("f-seconds").value);
    api("POST", "/api/runs", body).then((r) => say(`started ${r.run}`, true)).catch((e) => say(e.message, false));
  });
}

// -- past runs -----------------------------------------------------------------------------------------
function runUrl(name, file) { return `/runs/${encodeURIComponent(name)}/${file}?token=${encodeURIComponent(TOKEN)}`; }

function loadRuns() {
  api("GET", "/api/runs").then((runs) => {
    const body = $("runs").querySelector("tbody");
    body.textContent = "";
    for (const r of runs.slice(0, 30)) {
      const tr = document.createElement("tr");
      tr.className = "clickable";
      const check = document.createElement("input");
      check.type = "checkbox"; check.value = r.name; check.disabled = r.status !== "finished";
      check.addEventListener("click", (ev) => { ev.stopPropagation(); compareButton(); });
      const cells = [r.name, r.controller || "", r.mode || "",
                     r.e_M_um ? r.e_M_um.map((v) => fmt(v, 2)).join(" / ") : "",
                     r.deadline_misses ?? "",
                     r.status !== "finished" ? r.status : r.completed === false ? "stopped" : (r.stable || "")];
      const first = document.createElement("td"); first.append(check); tr.append(first);
      for (const c of cells) { const td = document.createElement("td"); td.textContent = String(c); tr.append(td); }
      tr.addEventListener("click", () => showRun(r.name));
      body.append(tr);
    }
    compareButton();
  }).catch((e) => say("runs: " + e.message, false));
}

function checked() { return [...$("runs").querySelectorAll("input:checked")].map((c) => c.value); }
function compareButton() { $("compare").disabled = checked().length !== 2; }

const changes = (h) => (h.tuning_events || []).map((e) =>
  `K/J ${e.k_per_j}, Γ/J ${e.gamma_per_j} at cycle ${e.cycle}` + (e.status === "applied" ? "" : ` (${e.status})`)).join("; ") || "none";
const ROWS = [["controller", (h) => h.controller], ["params", (h) => JSON.stringify(h.params || {})],
  ["changed during the run", changes],
  ["mode", (h) => h.mode], ["completed", (h) => h.completed + (h.stop_reason ? ` (${h.stop_reason})` : "")],
  ["stability", (h) => h.stable], ["e_M x / y (µm)", (h) => (h.e_M_um || []).map((v) => fmt(v, 2)).join(" / ")],
  ["L2[e] x / y (µm)", (h) => (h.l2_e_um || []).map((v) => fmt(v, 2)).join(" / ")],
  ["c_u x / y", (h) => (h.c_u || []).map((v) => fmt(v, 3)).join(" / ")], ["cycles", (h) => h.cycles],
  ["deadline misses", (h) => h.deadline_misses], ["host pauses", (h) => h.host_pauses],
  ["realtime factor", (h) => h.realtime_factor],
  ["round trip p50 / p99 (µs)", (h) => h.round_trip_us ? `${h.round_trip_us.p50} / ${h.round_trip_us.p99}` : "-"],
  ["compute p50 / p99 (µs)", (h) => h.compute_us ? `${h.compute_us.p50} / ${h.compute_us.p99}` : "-"],
  ["timing", (h) => h.timing_verdict && h.timing_verdict.verdict ? h.timing_verdict.verdict : JSON.stringify(h.timing_verdict ?? "-")]];

function table(names, heads) {
  const t = document.createElement("table");
  const hr = document.createElement("tr");
  for (const h of [""].concat(names)) { const th = document.createElement("th"); th.textContent = h; hr.append(th); }
  t.append(hr);
  for (const [label, get] of ROWS) {
    const tr = document.createElement("tr");
    const th = document.createElement("th"); th.textContent = label; tr.append(th);
    for (const h of heads) { const td = document.createElement("td"); td.textContent = String(get(h) ?? "-"); tr.append(td); }
    t.append(tr);
  }
  return t;
}

function figures(names, lists) {
  const box = $("detail-figures");
  box.textContent = "";
  names.forEach((name, i) => {
    for (const f of lists[i]) {
      const img = document.createElement("img");
      img.src = runUrl(name, f); img.alt = `${name} ${f}`; img.title = `${name}: ${f}`;
      box.append(img);
    }
  });
}

function showRun(name) {
  api("GET", "/api/runs/" + encodeURIComponent(name)).then((r) => {
    $("detail").hidden = false;
    $("detail-title").textContent = `run ${name}` + (r.console ? ` (started by ${r.console.started_by})` : "");
    $("detail-table").textContent = "";
    if (r.summary) $("detail-table").append(table([name], [r]));
    figures([name], [r.figures]);
  }).catch((e) => say(e.message, false));
}

$("compare").addEventListener("click", () => {
  const [a, b] = checked();
  Promise.all([api("GET", `/api/compare?a=${encodeURIComponent(a)}&b=${encodeURIComponent(b)}`),
               api("GET", "/api/runs/" + encodeURIComponent(a)), api("GET", "/api/runs/" + encodeURIComponent(b))])
    .then(([c, ra, rb]) => {
      $("detail").hidden = false;
      $("detail-title").textContent = `${a} against ${b}`;
      $("detail-table").textContent = "";
      $("detail-table").append(table([a, b], [c.headline[a], c.headline[b]]));
      figures([a, b], [ra.figures, rb.figures]);
    }).catch((e) => say(e.message, false));
});

$("xy-gain").addEventListener("change", () => { redraw(); nextDraw = -Infinity; drawIfDue(); });
startForm();
loadRuns();
connect();
