// POP A/B viewer: a scene, every agent's history, and the modes of hivt and pop overlaid.
//
// Predictions come from the public API: the page cuts every history to its last k frames
// and sends the scene to POST /v1/compare, so what is drawn is what the models answered.
// Scores (minADE/minFDE) are computed by the server (POST /ui/api/score, model.metrics),
// never here. Plain script, no build step and no network beyond this service.
"use strict";

const TIME_STEP = 0.1; // s between grid steps (10 Hz), as in the service
const EPS_S = 1e-6;
const MODELS = ["hivt", "pop"];
const LIVE_POLL_MS = 500;
const css = getComputedStyle(document.documentElement);
const color = (name) => css.getPropertyValue(`--${name}`).trim();
const COLORS = {
  hivt: color("hivt"), pop: color("pop"), truth: color("truth"), focal: color("focal"),
  target: color("target"), context: color("context"), hidden: color("hidden"),
  road: color("road"), bg: color("bg"),
};

const $ = (id) => document.getElementById(id);
const canvas = $("canvas");
const ctx = canvas.getContext("2d");

// Everything the page knows. `drawing` is what render() draws, whichever tab built it.
const state = {
  tab: "scenes",
  doc: null, // the scene document (GET /ui/api/scenes/{id} or an upload)
  uploads: {}, // uploaded documents by id, so the scene list can come back to them
  k: 50,
  targets: "focal",
  compare: null, // the last /v1/compare answer for the current scene
  score: null,
  answered: 0, // /v1/compare answers drawn so far (tests wait on it)
  wanted: false, // a prediction was asked for while one was in flight
  inFlight: false,
  drawing: null,
  view: { cx: 0, cy: 0, scale: 4 }, // world point at the canvas centre; px per metre
  live: { session: "", mapId: "", timer: null, fitted: false, polls: 0 },
};

// -- HTTP -------------------------------------------------------------------------------------

async function api(path, options = {}) {
  const response = await fetch(path, options);
  const text = await response.text();
  let body;
  try {
    body = text ? JSON.parse(text) : null;
  } catch {
    body = { message: text };
  }
  if (!response.ok) {
    // the service's errors name the field: show both
    const where = body && body.field ? `${body.field}: ` : "";
    const details = body && body.details && body.details.length > 1
      ? "\n" + body.details.map((d) => `${d.field}: ${d.message}`).join("\n") : "";
    throw new Error(`${response.status} ${where}${body && body.message ? body.message : text}${details}`);
  }
  return body;
}

const postJSON = (path, body) => api(path, {
  method: "POST", headers: { "content-type": "application/json" }, body: JSON.stringify(body),
});

function setStatus(id, text, isError = false) {
  const el = $(id);
  el.textContent = text;
  el.classList.toggle("error", isError);
}

// -- scenes -----------------------------------------------------------------------------------

async function loadSceneList() {
  const scenes = await api("/ui/api/scenes");
  const select = $("scene-select");
  select.replaceChildren();
  const groups = {};
  for (const s of scenes) {
    if (!groups[s.source]) {
      groups[s.source] = document.createElement("optgroup");
      groups[s.source].label = { av2: "Argoverse 2 (real)", commonroad: "CommonRoad NGSIM (real)",
        sumo: "SUMO test split (simulated)" }[s.source] || s.source;
      select.append(groups[s.source]);
    }
    const option = new Option(`${s.title} (${s.agents} agents)`, s.id);
    groups[s.source].append(option);
  }
  return scenes;
}

async function showScene(id) {
  setStatus("status", "loading scene…");
  const doc = state.uploads[id] || await api(`/ui/api/scenes/${encodeURIComponent(id)}`);
  useDocument(doc);
}

function useDocument(doc) {
  state.doc = doc;
  state.compare = null;
  state.score = null;
  document.body.dataset.scene = doc.id;
  $("scene-meta").textContent = `${doc.agents} agents, ${doc.lanes} lanes · ${doc.attribution}`;
  $("focal-id").textContent = doc.focal_id ? `#${doc.focal_id}` : "(none)";
  buildSceneDrawing();
  fitView();
  requestPrediction();
}

// The request for the models: every history cut to the points of the last k frames.
function cutRequest(doc, k, targets) {
  const now = doc.timestamp;
  const from = now - (k - 1) * TIME_STEP - EPS_S;
  const agents = [];
  for (const agent of doc.request.agents) {
    const history = agent.history.filter((p) => p.t >= from);
    if (!history.length) continue; // not seen in the last k frames: the models never see it
    const presentNow = history[history.length - 1].t >= now - EPS_S;
    const category = doc.categories[agent.id];
    const chosen = targets === "all" || agent.id === doc.focal_id
      || (targets === "scored" && category === "scored");
    agents.push({ ...agent, history, predict: presentNow && chosen });
  }
  return { ...doc.request, agents, num_modes: 6 };
}

function requestPrediction() {
  // latest wins: while one request runs, further slider moves fold into one more
  state.wanted = true;
  if (!state.inFlight) predictLoop();
}

async function predictLoop() {
  state.inFlight = true;
  while (state.wanted) {
    state.wanted = false;
    const doc = state.doc;
    const k = state.k;
    const body = cutRequest(doc, k, state.targets);
    if (!body.agents.some((a) => a.predict)) {
      state.compare = null;
      state.score = null;
      setStatus("status", "no agent to predict is present now", true);
      buildSceneDrawing();
      renderMetrics();
      continue;
    }
    setStatus("status", `predicting with the last ${k} frames…`);
    const started = performance.now();
    try {
      const compare = await postJSON("/v1/compare", body);
      const elapsed = performance.now() - started;
      if (state.wanted || doc !== state.doc) continue; // superseded: draw the newer one
      state.compare = compare;
      state.score = await scoreFocal(doc, compare);
      if (state.wanted || doc !== state.doc) continue;
      state.answered += 1;
      document.body.dataset.predictions = String(state.answered);
      document.body.dataset.k = String(k);
      const skipped = compare.skipped.length ? ` · ${compare.skipped.length} skipped` : "";
      setStatus("status", `predicted in ${elapsed.toFixed(0)} ms (k = ${k})${skipped}`);
    } catch (error) {
      state.compare = null;
      state.score = null;
      setStatus("status", `prediction failed: ${error.message}`, true);
    }
    buildSceneDrawing();
    renderMetrics();
  }
  state.inFlight = false;
}

async function scoreFocal(doc, compare) {
  const truth = doc.focal_id && doc.future[doc.focal_id];
  if (!truth) return null;
  const models = {};
  for (const name of MODELS) {
    const p = prediction(compare, name, doc.focal_id);
    if (p) models[name] = p.modes;
  }
  if (!Object.keys(models).length) return null;
  return postJSON("/ui/api/score", { truth, models });
}

function prediction(compare, model, agentId) {
  const result = compare && compare.results[model];
  return result ? result.predictions.find((p) => p.agent_id === agentId) : undefined;
}

function renderMetrics() {
  const body = $("metrics").tBodies[0];
  body.replaceChildren();
  const doc = state.doc;
  const fmt = (v) => (v === null || v === undefined ? "–" : v.toFixed(2));
  for (const name of MODELS) {
    const p = doc && prediction(state.compare, name, doc.focal_id);
    const s = state.score && state.score.models[name];
    const row = body.insertRow();
    row.dataset.model = name;
    const cells = [name, p ? `${p.history_steps}` : "–", fmt(s && s.min_ade), fmt(s && s.min_fde),
      fmt(s && s.top_ade), fmt(s && s.top_fde)];
    cells.forEach((text, i) => {
      const cell = row.insertCell();
      cell.textContent = text;
      if (i === 0) cell.className = name;
    });
  }
  let note = "";
  if (doc && !doc.focal_id) note = "this scene has no focal agent";
  else if (doc && !doc.future[doc.focal_id]) note = "no ground-truth future in this scene: no scores";
  else if (state.score) {
    note = `metres, over ${state.score.valid_steps} observed future steps; minADE/minFDE: the best `
      + "of the modes (by FDE); seen: history steps the model saw";
  }
  const distance = state.compare && state.compare.distances.find((d) => d.agent_id === doc.focal_id);
  if (distance) {
    note += ` · top modes of hivt and pop ${distance.mean_distance_m.toFixed(2)} m apart on average`;
  }
  $("metrics-note").textContent = note;
}

// What to draw for the scene tab: lanes, histories (cut and hidden parts), ground truth of
// the predicted agents, and the answered modes.
function buildSceneDrawing() {
  const doc = state.doc;
  if (!doc) return;
  const now = doc.timestamp;
  const from = now - (state.k - 1) * TIME_STEP - EPS_S;
  const predicted = new Set();
  for (const name of MODELS) {
    const result = state.compare && state.compare.results[name];
    for (const p of result ? result.predictions : []) predicted.add(p.agent_id);
  }
  const agents = doc.request.agents.map((a) => {
    const cut = a.history.findIndex((p) => p.t >= from); // -1: the whole history is cut
    const seen = cut < 0 ? [] : a.history.slice(cut);
    // the cut part runs up to the first seen point, so the two lines join
    const hidden = cut < 0 ? a.history : a.history.slice(0, cut + 1);
    return {
      id: a.id, type: a.type, focal: a.id === doc.focal_id, predicted: predicted.has(a.id),
      points: seen.map((p) => [p.x, p.y]), hidden: hidden.map((p) => [p.x, p.y]),
      heading: seen.length ? headingOf(seen) : null,
      presentNow: seen.length > 0 && seen[seen.length - 1].t >= now - EPS_S,
    };
  });
  const future = {};
  for (const id of predicted) if (doc.future[id]) future[id] = doc.future[id];
  if (doc.focal_id && doc.future[doc.focal_id]) future[doc.focal_id] = doc.future[doc.focal_id];
  state.drawing = {
    lanes: doc.request.map ? doc.request.map.lanes : [],
    agents, future, predictions: predictionsByModel(state.compare), focalId: doc.focal_id,
  };
  render();
}

function predictionsByModel(compare) {
  const out = {};
  for (const name of MODELS) {
    out[name] = {};
    const result = compare && compare.results[name];
    for (const p of result ? result.predictions : []) out[name][p.agent_id] = p.modes;
  }
  return out;
}

function headingOf(points) {
  const last = points[points.length - 1];
  if (last.heading !== undefined && last.heading !== null) return last.heading;
  if (points.length > 1) {
    const prev = points[points.length - 2];
    return Math.atan2(last.y - prev.y, last.x - prev.x);
  }
  return 0;
}

async function upload(event) {
  event.preventDefault();
  const scenario = $("upload-scenario").files[0];
  const map = $("upload-map").files[0];
  if (!scenario || !map) {
    setStatus("upload-status", "choose both files: the scenario parquet and its map JSON", true);
    return;
  }
  const form = new FormData();
  form.append("scenario", scenario);
  form.append("map", map);
  setStatus("upload-status", "uploading…");
  try {
    const doc = await api("/ui/api/upload", { method: "POST", body: form });
    state.uploads[doc.id] = doc;
    const select = $("scene-select");
    if (![...select.options].some((o) => o.value === doc.id)) {
      select.prepend(new Option(`${doc.title} (${doc.agents} agents)`, doc.id));
    }
    select.value = doc.id;
    setStatus("upload-status", `showing ${doc.title}`);
    useDocument(doc);
  } catch (error) {
    setStatus("upload-status", `upload failed: ${error.message}`, true);
  }
}

// -- live session -----------------------------------------------------------------------------

function watchLive() {
  stopLive();
  state.live.session = $("live-session").value.trim();
  state.live.mapId = $("live-map").value.trim();
  state.live.fitted = false;
  if (!state.live.session) {
    setStatus("live-status", "enter the session_id a client streams with", true);
    return;
  }
  pollLive();
  state.live.timer = setInterval(pollLive, LIVE_POLL_MS);
}

function stopLive() {
  if (state.live.timer) clearInterval(state.live.timer);
  state.live.timer = null;
}

async function pollLive() {
  const { session, mapId } = state.live;
  const query = mapId ? `?map_id=${encodeURIComponent(mapId)}` : "";
  try {
    const view = await api(`/ui/api/sessions/${encodeURIComponent(session)}${query}`);
    if (session !== state.live.session || state.tab !== "live") return;
    const predictions = {};
    for (const name of MODELS) predictions[name] = {};
    const counts = {};
    for (const p of view.predictions) {
      (predictions[p.model] = predictions[p.model] || {})[p.agent_id] = p.modes;
      counts[p.model] = (counts[p.model] || 0) + 1;
    }
    state.drawing = {
      lanes: view.map ? view.map.lanes : [],
      agents: view.agents.map((a) => ({
        id: a.id, type: a.type, focal: false,
        predicted: MODELS.some((m) => predictions[m] && predictions[m][a.id]) || false,
        points: a.history.map((p) => [p.x, p.y]), hidden: [], heading: headingOf(a.history),
        presentNow: a.history[a.history.length - 1].t >= view.timestamp - 0.2 - EPS_S,
      })),
      future: {}, predictions, focalId: null,
    };
    state.live.polls += 1;
    document.body.dataset.liveAgents = String(view.agents.length);
    document.body.dataset.livePredictions = String(view.predictions.length);
    if (!state.live.fitted && view.agents.length) {
      fitView();
      state.live.fitted = true;
    }
    render();
    const byModel = Object.entries(counts).map(([m, n]) => `${m} ${n}`).join(", ") || "none yet";
    const t = view.timestamp === null ? "–" : view.timestamp.toFixed(1);
    setStatus("live-status", view.cache === "unavailable"
      ? `the track store did not answer: no tracks to show · predictions: ${byModel} · `
        + `retrying, ${new Date().toLocaleTimeString()}`
      : view.agents.length
        ? `${view.agents.length} agents, newest t = ${t} s · predictions: ${byModel} · `
          + `updated ${new Date().toLocaleTimeString()}`
        : `no live track in session "${session}" (yet); waiting…`);
  } catch (error) {
    setStatus("live-status", `live view failed: ${error.message}`, true);
  }
}

// -- A/B report -------------------------------------------------------------------------------

async function loadReport() {
  setStatus("report-status", "loading…");
  try {
    const report = await api("/v1/ab/report");
    const body = $("report-table").tBodies[0];
    body.replaceChildren();
    const fmt = (v, d = 2) => (v === null || v === undefined ? "–" : v.toFixed(d));
    for (const arm of report.arms) {
      const row = body.insertRow();
      // an arm whose model is not ready gets no traffic: say so beside its weight
      const weight = arm.ready === false ? `${fmt(arm.weight)} (not ready: 0)` : fmt(arm.weight);
      if (arm.ready === false) row.title = arm.not_ready || "not ready";
      const cells = [arm.model, (arm.model_version || "–").slice(0, 12), weight,
        arm.requests, arm.scored_predictions, arm.pending_predictions,
        arm.unscorable_predictions, fmt(arm.mean_min_ade), fmt(arm.mean_min_fde),
        fmt(arm.mean_top_ade), fmt(arm.mean_top_fde), fmt(arm.latency_ms.p50, 1),
        fmt(arm.latency_ms.p90, 1), fmt(arm.latency_ms.p99, 1)];
      cells.forEach((text, i) => {
        const cell = row.insertCell();
        cell.textContent = String(text);
        if (i === 0) cell.className = arm.model;
      });
    }
    setStatus("report-status", `${report.arms.length} arms · ${new Date().toLocaleTimeString()}`);
  } catch (error) {
    setStatus("report-status", `report failed: ${error.message}`, true);
  }
}

// -- drawing ----------------------------------------------------------------------------------

function resizeCanvas() {
  const ratio = window.devicePixelRatio || 1;
  const rect = canvas.getBoundingClientRect();
  canvas.width = Math.max(1, Math.round(rect.width * ratio));
  canvas.height = Math.max(1, Math.round(rect.height * ratio));
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  render();
}

const size = () => canvas.getBoundingClientRect();
function toScreen(x, y) {
  const { width, height } = size();
  const v = state.view;
  return [(x - v.cx) * v.scale + width / 2, height / 2 - (y - v.cy) * v.scale]; // y points up
}
function toWorld(sx, sy) {
  const { width, height } = size();
  const v = state.view;
  return [(sx - width / 2) / v.scale + v.cx, (height / 2 - sy) / v.scale + v.cy];
}

// Frame what matters: the whole histories (cut or not, so the frame stays put while the
// slider moves) and the ground truth of the predicted agents (all agents when none is), at
// least 40 m across.
function fitView() {
  const d = state.drawing;
  if (!d) return;
  const xs = [];
  const ys = [];
  const add = ([x, y]) => { xs.push(x); ys.push(y); };
  const key = d.agents.filter((a) => a.focal || a.predicted);
  for (const a of key.length ? key : d.agents) [...a.hidden, ...a.points].forEach(add);
  for (const line of Object.values(d.future)) line.forEach((p) => p && add(p));
  if (!xs.length) return;
  const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const { width, height } = size();
  const span = Math.max(x1 - x0, y1 - y0, 40) * 1.25 + 20;
  state.view = { cx: (x0 + x1) / 2, cy: (y0 + y1) / 2, scale: Math.min(width, height) / span };
  render();
}

function polyline(points) {
  ctx.beginPath();
  let open = false;
  for (const p of points) {
    if (!p) { open = false; continue; } // a gap (unobserved step) breaks the line
    const [sx, sy] = toScreen(p[0], p[1]);
    if (open) ctx.lineTo(sx, sy); else ctx.moveTo(sx, sy);
    open = true;
  }
}

function render() {
  const { width, height } = size();
  ctx.fillStyle = COLORS.bg;
  ctx.fillRect(0, 0, width, height);
  const d = state.drawing;
  if (!d) return;
  drawLanes(d.lanes);
  // back to front: other agents, predicted ones, the focal one, then truth and modes on top
  for (const a of d.agents) if (!a.predicted && !a.focal) drawAgent(a);
  for (const a of d.agents) if (a.predicted && !a.focal) drawAgent(a);
  for (const a of d.agents) if (a.focal) drawAgent(a);
  for (const [id, line] of Object.entries(d.future)) drawTruth(line, id === d.focalId);
  for (const name of MODELS) {
    for (const [id, modes] of Object.entries(d.predictions[name] || {})) {
      // probabilities of the focal agent's modes always; of the others once zoomed in
      drawModes(name, modes, id === d.focalId || state.view.scale >= 8);
    }
  }
  drawScaleBar();
  canvas.dataset.renders = String(Number(canvas.dataset.renders || 0) + 1);
}

function drawLanes(lanes) {
  // road surface first (each lane's polygon between its boundaries), then the lines
  ctx.fillStyle = COLORS.road;
  for (const lane of lanes) {
    if (!lane.left_boundary || !lane.right_boundary) continue;
    polyline([...lane.left_boundary, ...[...lane.right_boundary].reverse()]);
    ctx.closePath();
    ctx.fill();
  }
  ctx.lineWidth = 1;
  ctx.setLineDash([]);
  ctx.strokeStyle = "#c9c9c2";
  for (const lane of lanes) {
    for (const side of [lane.left_boundary, lane.right_boundary]) {
      if (!side) continue;
      polyline(side);
      ctx.stroke();
    }
  }
  ctx.setLineDash([4, 6]);
  ctx.strokeStyle = "#d9d9d2";
  for (const lane of lanes) {
    polyline(lane.centerline);
    ctx.stroke();
  }
  ctx.setLineDash([]);
}

function drawAgent(a) {
  const fill = a.focal ? COLORS.focal : a.predicted ? COLORS.target : COLORS.context;
  if (a.hidden.length > 1) {
    ctx.setLineDash([2, 4]);
    ctx.strokeStyle = COLORS.hidden;
    ctx.lineWidth = 1.5;
    polyline(a.hidden);
    ctx.stroke();
    ctx.setLineDash([]);
  }
  if (!a.points.length) return;
  ctx.strokeStyle = fill;
  ctx.lineWidth = a.focal ? 2.5 : 1.5;
  polyline(a.points);
  ctx.stroke();
  const [x, y] = a.points[a.points.length - 1];
  const [sx, sy] = toScreen(x, y);
  ctx.save();
  ctx.translate(sx, sy);
  ctx.rotate(-(a.heading || 0)); // screen y points down
  ctx.globalAlpha = a.presentNow ? 1 : 0.35; // an agent that left before now
  ctx.fillStyle = fill;
  const s = state.view.scale;
  const [length, widthM] = { pedestrian: [0.7, 0.7], cyclist: [1.8, 0.7],
    motorcyclist: [2.2, 0.9], bus: [12, 2.6] }[a.type] || [4.6, 1.9];
  const lw = Math.max(length * s, 5);
  const ww = Math.max(widthM * s, 3);
  ctx.fillRect(-lw / 2, -ww / 2, lw, ww);
  ctx.restore();
}

function drawTruth(line, focal) {
  ctx.strokeStyle = COLORS.truth;
  ctx.lineWidth = focal ? 3 : 2;
  ctx.setLineDash([7, 5]);
  polyline(line);
  ctx.stroke();
  ctx.setLineDash([]);
}

function drawModes(model, modes, label) {
  const top = Math.max(...modes.map((m) => m.probability), 1e-9);
  // least likely first, so the likeliest mode lies on top
  const order = [...modes].sort((a, b) => a.probability - b.probability);
  for (const mode of order) {
    const share = mode.probability / top;
    ctx.strokeStyle = COLORS[model] || "#000";
    ctx.fillStyle = ctx.strokeStyle;
    ctx.globalAlpha = 0.25 + 0.75 * share;
    ctx.lineWidth = 1 + 2.5 * share;
    polyline(mode.trajectory);
    ctx.stroke();
    const end = mode.trajectory[mode.trajectory.length - 1];
    const [sx, sy] = toScreen(end[0], end[1]);
    ctx.beginPath();
    ctx.arc(sx, sy, 2 + 2 * share, 0, 2 * Math.PI);
    ctx.fill();
    if (label) {
      ctx.globalAlpha = 1;
      ctx.font = "11px system-ui, sans-serif";
      // hivt labels left of the end point, pop right of it, so the two rarely collide
      ctx.textAlign = model === "hivt" ? "right" : "left";
      ctx.fillText(`${(100 * mode.probability).toFixed(0)}%`, sx + (model === "hivt" ? -6 : 6), sy - 4);
    }
  }
  ctx.globalAlpha = 1;
}

function drawScaleBar() {
  const metres = [1, 2, 5, 10, 20, 50, 100, 200, 500].find((m) => m * state.view.scale >= 60) || 1000;
  const bar = $("scale-bar");
  bar.style.width = `${metres * state.view.scale}px`;
  bar.textContent = `${metres} m`;
}

// -- pan and zoom -----------------------------------------------------------------------------

function zoomAt(factor, sx, sy) {
  const [wx, wy] = toWorld(sx, sy);
  const v = state.view;
  v.scale = Math.min(200, Math.max(0.05, v.scale * factor));
  // keep the world point under the cursor where it is
  const [nx, ny] = toWorld(sx, sy);
  v.cx += wx - nx;
  v.cy += wy - ny;
  render();
}

function setupPanZoom() {
  let drag = null;
  canvas.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY };
    canvas.setPointerCapture(e.pointerId);
    canvas.classList.add("dragging");
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    state.view.cx -= (e.clientX - drag.x) / state.view.scale;
    state.view.cy += (e.clientY - drag.y) / state.view.scale;
    drag = { x: e.clientX, y: e.clientY };
    render();
  });
  const end = () => { drag = null; canvas.classList.remove("dragging"); };
  canvas.addEventListener("pointerup", end);
  canvas.addEventListener("pointercancel", end);
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    const rect = canvas.getBoundingClientRect();
    zoomAt(Math.pow(1.0015, -e.deltaY), e.clientX - rect.left, e.clientY - rect.top);
  }, { passive: false });
  canvas.addEventListener("dblclick", fitView);
  const centre = () => { const { width, height } = size(); return [width / 2, height / 2]; };
  $("zoom-in").addEventListener("click", () => zoomAt(1.5, ...centre()));
  $("zoom-out").addEventListener("click", () => zoomAt(1 / 1.5, ...centre()));
  $("zoom-fit").addEventListener("click", fitView);
}

// -- tabs and start-up ------------------------------------------------------------------------

function showTab(tab) {
  state.tab = tab;
  document.body.dataset.tab = tab;
  for (const b of document.querySelectorAll("#tabs button")) {
    b.classList.toggle("active", b.dataset.tab === tab);
  }
  for (const s of document.querySelectorAll("[data-panel]")) s.hidden = s.dataset.panel !== tab;
  $("view").hidden = tab === "report";
  $("report").hidden = tab !== "report";
  if (tab !== "live") stopLive();
  if (tab === "scenes") buildSceneDrawing();
  if (tab === "live") {
    state.drawing = null;
    render();
    if (state.live.session) watchLive();
  }
  if (tab === "report") loadReport();
  else resizeCanvas();
}

async function showModels() {
  try {
    const models = await api("/v1/models");
    $("models").textContent = models.models
      .map((m) => `${m.name} ${m.ready ? (m.version || "").slice(0, 8) : "(not ready)"}`).join(" · ");
  } catch (error) {
    $("models").textContent = `models: ${error.message}`;
  }
}

async function start() {
  setupPanZoom();
  for (const b of document.querySelectorAll("#tabs button")) {
    b.addEventListener("click", () => showTab(b.dataset.tab));
  }
  $("k-slider").addEventListener("input", (e) => {
    state.k = Number(e.target.value);
    $("k-value").textContent = String(state.k);
    $("k-seconds").textContent = (state.k * TIME_STEP).toFixed(1);
    buildSceneDrawing(); // the cut histories at once; the modes follow when answered
    requestPrediction();
  });
  $("targets").addEventListener("change", (e) => {
    state.targets = e.target.value;
    requestPrediction();
  });
  $("scene-select").addEventListener("change", (e) => showScene(e.target.value));
  $("upload-form").addEventListener("submit", upload);
  $("live-watch").addEventListener("click", watchLive);
  $("live-stop").addEventListener("click", () => {
    stopLive();
    setStatus("live-status", "stopped");
  });
  $("report-refresh").addEventListener("click", loadReport);
  window.addEventListener("resize", resizeCanvas);
  resizeCanvas();
  showModels();
  try {
    const scenes = await loadSceneList();
    if (scenes.length) await showScene(scenes[0].id);
  } catch (error) {
    setStatus("status", `could not load scenes: ${error.message}`, true);
  }
}

window.viewer = { state, cutRequest }; // for debugging from the console, and the tests
start();
