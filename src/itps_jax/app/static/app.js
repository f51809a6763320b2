// The steering page: draws the scene from /api/scene, turns pointer gestures into interactions,
// posts them to /api/steer and draws the returned batch. Everything is in scene units except
// drawing, which maps scene -> view (the scene's affine) -> canvas pixels. A scene seen from
// above (block stacking) has a 2 x (D + 1) affine that ignores height; the page draws in (x, y),
// the server lifts strokes to 3-D and answers with the lifted points. A scene that describes a
// 3-D view (view3d) is also drawn in 3-D beside its top view (view3d.js), and takes the same
// gestures there: a drag on the table sketches, a click moves the gripper.
import { createView3D } from "./view3d.js";

const $ = (id) => document.getElementById(id);
const METHOD_NAMES = { rs: "RS", pr: "PR", op: "OP", bi: "BI", gd: "GD", ss: "SS" };
const CLICK_PX = 4;      // a gesture that moves less than this is a click
const SAMPLE_PX = 2;     // drag points closer than this to the last one are skipped

// Everything the page knows; a test reads window.itps.
const itps = {
  scene: null, start: null, drawing: null, unconditional: null, last: null,
  seq: 0, shownSeq: 0, rtts: [], drawn: 0, recorded: [], trials: [], replaying: false, view3d: null,
  living: false, liveTrace: [], liveSteps: [], liveInfo: null,
};
window.itps = itps;
itps.toView = (p) => toView(p);     // scene -> view units, for a test to check what is drawn

function setStatus(text, cls) {
  const s = $("status");
  s.textContent = text;
  s.className = "status" + (cls ? " " + cls : "");
}

// ------------------------------------------------------------------------------- coordinates

// The affine's last column is the offset; its first D columns weigh the scene axes (a point
// or action may have more entries, such as the grip, which are not drawn, or fewer, such as a
// stroke drawn in (x, y) on a scene seen from above, whose missing axes weigh nothing).
function toView(p) {
  const m = itps.scene.world_to_view, n = m[0].length - 1;
  const row = (r) => r.slice(0, n).reduce((acc, w, i) => (i < p.length ? acc + w * p[i] : acc), r[n]);
  return [row(m[0]), row(m[1])];
}

// A view point back to the drawn (x, y): the inverse of the affine's first two columns.
function fromView(u, v) {
  const m = itps.scene.world_to_view, n = m[0].length - 1;
  const a = m[0][0], b = m[0][1], c = m[1][0], d = m[1][1];
  const du = u - m[0][n], dv = v - m[1][n], det = a * d - b * c;
  return [(d * du - b * dv) / det, (-c * du + a * dv) / det];
}

// The agent state a click at drawn point p sets: the scene's other axes (a gripper's height)
// stay as the layout has them.
function startAt(p) {
  const dim = itps.scene.start_dim || p.length;
  return p.slice(0, 2).concat(itps.scene.default_start.slice(2, dim));
}

function kinds() { return itps.scene.kinds || ["none", "sketch", "point", "correction"]; }

// The layout a request names, for a scene that has several.
function withLayout(body) {
  return itps.scene.layouts ? { ...body, layout: itps.scene.layout } : body;
}

function scaleOf(canvas) { return canvas.width / itps.scene.size[0]; }

function toCanvas(canvas, p) {
  const [u, v] = toView(p), s = scaleOf(canvas);
  return [u * s, v * s];
}

function eventPoint(canvas, e) {
  const r = canvas.getBoundingClientRect();
  const s = scaleOf(canvas);
  const px = (e.clientX - r.left) * canvas.width / r.width, py = (e.clientY - r.top) * canvas.height / r.height;
  return { px, py, p: fromView(px / s, py / s) };
}

// ---------------------------------------------------------------------------------- drawing

function drawScene(canvas, boxes) {
  const g = canvas.getContext("2d"), s = scaleOf(canvas);
  g.fillStyle = "#f4f1ea";
  g.fillRect(0, 0, canvas.width, canvas.height);
  g.fillStyle = "#3d3d52";
  // Whole-pixel edges, so neighbouring walls leave no anti-aliased seams between them.
  for (const [u, v, w, h] of itps.scene.rects) {
    const x0 = Math.round(u * s), y0 = Math.round(v * s);
    g.fillRect(x0, y0, Math.round((u + w) * s) - x0, Math.round((v + h) * s) - y0);
  }
  drawBoxes(canvas, boxes || itps.scene.boxes || []);
}

// Coloured squares with a label (block stacking's cubes, lower ones first, their stack level).
function drawBoxes(canvas, boxes) {
  const g = canvas.getContext("2d"), s = scaleOf(canvas);
  for (const b of boxes) {
    const [u, v, w, h] = b.rect;
    g.fillStyle = b.color; g.globalAlpha = 0.85;
    g.fillRect(u * s, v * s, w * s, h * s);
    g.globalAlpha = 1.0; g.strokeStyle = "#222"; g.lineWidth = 1;
    g.strokeRect(u * s, v * s, w * s, h * s);
    if (b.label) {
      g.fillStyle = "#111"; g.font = `${Math.max(9, Math.round(h * s * 0.4))}px system-ui, sans-serif`;
      g.textAlign = "center"; g.textBaseline = "middle";
      g.fillText(b.label, (u + w / 2) * s, (v + h / 2) * s);
    }
  }
}

// The boxes of a rollout frame: each cube's square moved to where the physics has it
// (objects[k] is cube k's centre), lower cubes drawn first.
function movedBoxes(objects) {
  const boxes = (itps.scene.boxes || []).map((b) => {
    const k = itps.scene.cubes.findIndex((c) => c.color === b.color);
    const [u, v] = toView(objects[k]), [, , w, h] = b.rect;
    return { ...b, rect: [u - w / 2, v - h / 2, w, h], z: objects[k][2] };
  });
  return boxes.sort((a, b) => a.z - b.z);
}

function timeColor(t) {
  const r = Math.round(255 * t), b = Math.round(255 * (1 - t));
  return `rgb(${r},0,${b})`;
}

// The unconditional batch, faint grey, behind a steered one (what steering changed stays visible).
function drawFaint(canvas, result) {
  if (!result) return;
  const g = canvas.getContext("2d"), s = scaleOf(canvas);
  g.globalAlpha = 0.3; g.strokeStyle = "#7a7a7a"; g.lineWidth = Math.max(1, s / 40);
  for (const traj of result.actions) {
    g.beginPath();
    traj.forEach((a, t) => { const [x, y] = toCanvas(canvas, a); t ? g.lineTo(x, y) : g.moveTo(x, y); });
    g.stroke();
  }
  g.globalAlpha = 1.0;
}

function mainResult(resp) { return resp ? resp.methods[pickMain(resp)] : null; }

function drawBatch(canvas, result, alpha) {
  const g = canvas.getContext("2d"), s = scaleOf(canvas);
  const actions = result.actions;
  let drawn = 0;
  actions.forEach((traj, i) => {
    const best = i === result.best;
    // A colliding sample is tinted dark grey, as the paper's figures tint them.
    const hit = result.collision_steps[i] && result.collision_steps[i].length > 0;
    g.globalAlpha = best ? 1.0 : alpha;
    g.lineWidth = Math.max(1, s / (best ? 18 : 40));
    for (let t = 1; t < traj.length; t++) {
      const [x0, y0] = toCanvas(canvas, traj[t - 1]), [x1, y1] = toCanvas(canvas, traj[t]);
      g.strokeStyle = hit ? "#4a4a4a" : timeColor(t / (traj.length - 1));
      g.beginPath(); g.moveTo(x0, y0); g.lineTo(x1, y1); g.stroke();
    }
    drawn++;
  });
  g.globalAlpha = 1.0;
  g.strokeStyle = "#000";
  g.lineWidth = Math.max(1, s / 40);
  const k = Math.max(2, s / 14);
  // One x where each colliding sample first collides.
  result.collision_steps.forEach((steps, i) => {
    if (!steps.length) return;
    const [x, y] = toCanvas(canvas, actions[i][steps[0]]);
    g.beginPath(); g.moveTo(x - k, y - k); g.lineTo(x + k, y + k);
    g.moveTo(x - k, y + k); g.lineTo(x + k, y - k); g.stroke();
  });
  return drawn;
}

function drawDrawing(canvas, drawing) {
  if (!drawing || !drawing.points.length) return;
  const g = canvas.getContext("2d"), s = scaleOf(canvas);
  const color = drawing.kind === "correction" ? "#e07b00" : "#0a8f3c";
  g.strokeStyle = color; g.fillStyle = color;
  g.lineWidth = Math.max(2, s / 12);
  g.globalAlpha = 0.55;
  if (drawing.kind === "point") {
    const [x, y] = toCanvas(canvas, drawing.points[0]);
    g.beginPath(); g.arc(x, y, Math.max(4, s / 6), 0, 2 * Math.PI); g.fill();
  } else {
    g.beginPath();
    drawing.points.forEach((p, i) => { const [x, y] = toCanvas(canvas, p); i ? g.lineTo(x, y) : g.moveTo(x, y); });
    g.stroke();
  }
  g.globalAlpha = 1.0;
}

function drawAgent(canvas, p, color) {
  if (!p) return;
  const g = canvas.getContext("2d"), s = scaleOf(canvas);
  const [x, y] = toCanvas(canvas, p);
  g.fillStyle = color || "#e00000";
  g.beginPath(); g.arc(x, y, Math.max(3, s * 0.15), 0, 2 * Math.PI); g.fill();
}

function pickMain(resp) {
  // The method drawn on the main canvas: the one asked for, or (all side by side) the lowest mean cost.
  const names = Object.keys(resp.methods);
  if (names.length === 1) return names[0];
  return names.reduce((a, b) => (resp.methods[b].mean_cost < resp.methods[a].mean_cost ? b : a));
}

function redraw(boxes) {
  const canvas = $("scene");
  drawScene(canvas, boxes);
  let drawn = 0;
  const resp = itps.last || itps.unconditional;
  if (itps.last) drawFaint(canvas, mainResult(itps.unconditional));
  drawDrawing(canvas, itps.drawing);
  if (resp) drawn = drawBatch(canvas, mainResult(resp), 0.45);
  drawAgent(canvas, itps.start);
  drawMultiples();
  if (itps.view3d) {
    const v = itps.view3d;
    if (!boxes) v.setCubes(itps.scene.cubes || []);
    v.setGripper(itps.start, false);
    v.setBatch(mainResult(resp), itps.last ? mainResult(itps.unconditional) : null);
    v.setStroke(itps.lifted || (itps.drawing ? itps.preview : null));
    v.setDrawing(itps.drawing && !itps.lifted ? itps.drawing.points : null);
    if (!boxes) v.setTrace(null);
  }
  itps.drawn = drawn;
  document.body.dataset.drawn = String(drawn);
  return drawn;
}

function drawMultiples() {
  const box = $("multiples");
  const resp = itps.last;
  const many = resp && Object.keys(resp.methods).length > 1;
  box.hidden = !many;
  if (!many) { box.replaceChildren(); return; }
  const figs = Object.entries(resp.methods).map(([m, r]) => {
    const fig = document.createElement("figure");
    const c = document.createElement("canvas");
    c.width = 196; c.height = Math.round(c.width * itps.scene.size[1] / itps.scene.size[0]);
    hiDpi(c);
    c.dataset.method = m;
    drawScene(c); drawDrawing(c, itps.drawing); drawBatch(c, r, 0.45); drawAgent(c, itps.start);
    const cap = document.createElement("figcaption");
    cap.textContent = `${METHOD_NAMES[m]}: cost ${r.mean_cost.toFixed(3)}, collisions ${(100 * r.collision_rate).toFixed(0)}%, ${r.latency_ms.toFixed(0)} ms`;
    fig.append(c, cap);
    return fig;
  });
  box.replaceChildren(...figs);
}

// ----------------------------------------------------------------------------------- server

async function api(path, body) {
  const opts = body === undefined ? {} : { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) };
  let r;
  try {
    r = await fetch(path, opts);
  } catch (e) {
    throw { error: `the server did not answer (${e.message}).`, status: 0 };
  }
  let data;
  try { data = await r.json(); } catch (e) { data = { error: `HTTP ${r.status}: the answer is not JSON.` }; }
  if (!r.ok) throw { ...data, status: r.status };
  return data;
}

function numberOr(id, fallback) {
  const v = $(id).value.trim();
  return v === "" ? fallback : Number(v);
}

function settings() {
  return {
    guide_ratio: numberOr("beta", null),
    mcmc_steps: numberOr("mcmc", 4),
    batch_size: numberOr("batch", 32),
    seed: numberOr("seed", 0),
  };
}

function showStats(resp, rtt) {
  const m = pickMain(resp), r = resp.methods[m];
  $("shown-method").textContent = Object.keys(resp.methods).length > 1 ? `${METHOD_NAMES[m]} (best of all)` : METHOD_NAMES[m];
  $("rtt").textContent = `${rtt.toFixed(0)} ms`;
  const compile = Object.values(resp.methods).map((x) => x.compile_s || 0).reduce((a, b) => a + b, 0);
  $("server-ms").textContent = Object.values(resp.methods).map((x) => x.latency_ms).reduce((a, b) => a + b, 0).toFixed(0)
    + " ms" + (compile ? ` (+ ${compile.toFixed(1)} s compiling)` : "");
  $("cost").textContent = resp.kind === "none" ? "–" : r.mean_cost.toFixed(4);
  $("min-cost").textContent = resp.kind === "none" ? "–" : r.min_cost.toFixed(4);
  $("uncond-cost").textContent = resp.unconditional ? resp.unconditional.mean_cost.toFixed(4) : "–";
  $("collision").textContent = `${(100 * r.collision_rate).toFixed(1)}%`;
}

// While a steer waits, says so when the server is compiling a setting's program (its first use).
function watchCompiles(seq) {
  return setInterval(async () => {
    let st;
    try { st = await api("/api/status"); } catch (e) { return; }
    if (seq !== itps.seq || !st.compiling) return;
    const c = st.compiling, m = c.method.toUpperCase();
    itps.compiling = c;
    setStatus(`compiling ${m} (B=${c.batch_size}${c.method === "ss" ? `, M=${c.mcmc_steps}` : ""}): ${c.seconds.toFixed(0)} s so far; `
      + "a setting compiles once, on its first use", "busy");
  }, 1000);
}

// Sends one interaction; the newest one wins (older answers are dropped here, and the server
// answers 409 "superseded" for those it never ran).
async function steer(kind, points, t0, start) {
  start = start || itps.start;
  if (!start) { setStatus("Set the start first: click a free cell.", "error"); return null; }
  const method = kind === "none" ? "rs" : $("method").value;
  const body = withLayout({ start, kind, points, method, ...settings() });
  const seq = ++itps.seq;
  setStatus(`steering with ${method.toUpperCase()} ...`, "busy");
  let resp;
  const watch = watchCompiles(seq);
  try {
    resp = await api("/api/steer", body);
  } catch (e) {
    clearInterval(watch);
    if (seq !== itps.seq) return null;
    if (e.superseded) setStatus(`superseded: ${e.error}`);
    else setStatus(`Error: ${e.error}`, "error");
    return null;
  }
  clearInterval(watch);
  if (seq !== itps.seq) return null;
  if (kind === "none") {
    // A start becomes the agent's only once the server accepted it (not in a wall).
    itps.start = start; itps.drawing = null; itps.unconditional = resp; itps.last = null;
  } else itps.last = resp;
  // The stroke as the server lifted it into the scene (3-D for a scene seen from above).
  itps.lifted = kind === "none" ? null : resp.points;
  const drawn = redraw();
  const rtt = performance.now() - t0;
  itps.rtts.push(rtt);
  showStats(resp, rtt);
  const m = pickMain(resp);
  itps.lastInfo = {
    kind, method: m, methods: Object.keys(resp.methods), drawn, rtt,
    mean_cost: resp.methods[m].mean_cost, collision_rate: resp.methods[m].collision_rate,
    unconditional_cost: resp.unconditional ? resp.unconditional.mean_cost : null,
  };
  let notRecorded = "";
  if (kind === "sketch" && $("record").checked && !itps.replaying && resp.trial_problem)
    notRecorded = ` Not recorded: this sketch ${resp.trial_problem}`;
  if (kind === "sketch" && $("record").checked && !itps.replaying && !resp.trial_problem) {    // a replayed trial is on file already
    // With what it was steered and what it gave, so a replay steers it again as it was.
    const st = settings(), shown = resp.methods[m];
    const steerRec = { method: m, guide_ratio: st.guide_ratio, mcmc_steps: st.mcmc_steps, batch_size: st.batch_size,
      seed: st.seed, result: { mean_cost: shown.mean_cost, min_cost: shown.min_cost, collision_rate: shown.collision_rate } };
    itps.recorded.push(withLayout({ start: itps.start.slice(), sketch: points, steer: steerRec }));
    $("recorded").textContent = String(itps.recorded.length);
  }
  const reach = reachHint(kind, points);
  const lifted = itps.lifted && itps.lifted.length && itps.lifted[0].length > 2
    ? ` Stroke lifted from z = ${itps.lifted[0][2].toFixed(3)} to ${itps.lifted[itps.lifted.length - 1][2].toFixed(3)} m.` : "";
  setStatus(kind === "none" ? `${drawn} unconditional samples; now draw an interaction.`
    : `${drawn} steered samples (${Object.keys(resp.methods).map((x) => METHOD_NAMES[x]).join(", ")}).${lifted}${reach}${notRecorded}`,
    notRecorded ? "error" : undefined);
  return resp;
}

// A sketch far longer than the policy's plans travel is matched over one plan all the same,
// squeezed: say so, with the plans' reach (the unconditional samples' median path length).
function arcLength(pts) {
  let n = 0;
  for (let i = 1; i < pts.length; i++) n += Math.hypot(...pts[i].slice(0, 2).map((v, k) => v - pts[i - 1][k]));
  return n;
}

function reachHint(kind, points) {
  const u = mainResult(itps.unconditional);
  if (kind !== "sketch" || !u || !points || points.length < 2) return "";
  const lengths = u.actions.map(arcLength).sort((a, b) => a - b);
  const reach = lengths[Math.floor(lengths.length / 2)], drawnLen = arcLength(points);
  itps.reach = { sketch: drawnLen, plans: reach };
  return drawnLen > 2 * reach
    ? ` The sketch is ${drawnLen.toFixed(2)} long; the policy's plans travel about ${reach.toFixed(2)}: one plan is matched to all of it (draw a shorter one, or steer it live).`
    : "";
}

function setStart(p, t0) {
  return steer("none", [], t0, p);
}

// --------------------------------------------------------------------------------- gestures

let gesture = null;

function onDown(e) {
  if (!itps.scene || e.button !== 0) return;
  const canvas = $("scene");
  canvas.setPointerCapture(e.pointerId);
  const q = eventPoint(canvas, e);
  gesture = { shift: e.shiftKey, pts: [q], moved: 0 };
  itps.preview = null;
}

function onMove(e) {
  // Follow the pointer (a live run, on a scene that takes points): the pointer is the point goal.
  if (!gesture && itps.living && $("follow").checked && kinds().includes("point")) {
    itps.drawing = { kind: "point", points: [eventPoint($("scene"), e).p] };
    return;
  }
  if (!gesture) return;
  const q = eventPoint($("scene"), e), last = gesture.pts[gesture.pts.length - 1];
  const d = Math.hypot(q.px - last.px, q.py - last.py);
  if (d < SAMPLE_PX) return;
  gesture.pts.push(q);
  gesture.moved += d;
  const kind = (gesture.shift && kinds().includes("correction")) || $("mode").value === "correction" ? "correction" : "sketch";
  itps.drawing = { kind, points: gesture.pts.map((x) => x.p) };
  itps.lifted = null;
  redraw();
  preview();
}

function onUp(e) {
  if (!gesture) return;
  const t0 = performance.now();
  const g = gesture; gesture = null;
  const q = eventPoint($("scene"), e);
  if (g.pts.length === 1 || Math.hypot(q.px - g.pts[g.pts.length - 1].px, q.py - g.pts[g.pts.length - 1].py) >= SAMPLE_PX) g.pts.push(q);
  const isClick = g.moved < CLICK_PX;
  let mode = $("mode").value;
  if (mode === "auto" && !itps.start) mode = "start";
  // Without point interactions (block stacking), a click moves the agent.
  if (mode === "auto" && isClick && !kinds().includes("point")) mode = "start";
  if (mode === "start" && itps.living) { setStatus("live: the agent moves itself; draw to steer its next plan."); return; }
  if (mode === "start") {
    $("mode").value = "auto";
    if (!isClick) { setStatus("Click (without dragging) a free cell to set the start.", "error"); return; }
    setStart(startAt(g.pts[0].p), t0);
    return;
  }
  let kind;
  if (mode === "auto") kind = isClick ? "point" : (g.shift && kinds().includes("correction") ? "correction" : "sketch");
  else kind = mode;
  const points = kind === "point" ? [g.pts[0].p] : g.pts.map((x) => x.p);
  itps.drawing = { kind, points };
  redraw();
  if (itps.living) return;     // a live run steers its next plan with it
  steer(kind, points, t0);
}

// -------------------------------------------------------------------------------- play

async function play() {
  const resp = itps.last || itps.unconditional;
  if (!resp) { setStatus("Nothing to play yet: set a start and steer.", "error"); return; }
  const m = pickMain(resp), r = resp.methods[m];
  const plan = r.actions[r.best];
  setStatus(`rolling out the best ${METHOD_NAMES[m]} plan ...`, "busy");
  let out;
  try { out = await api("/api/play", withLayout({ start: itps.start, plan })); } catch (e) {
    setStatus(e.superseded ? `superseded: ${e.error}` : `Error: ${e.error}`, e.superseded ? "" : "error"); return;
  }
  const picked = out.success === undefined ? "" : out.success ? "; the pick succeeded" : "; the pick failed";
  await animate(out);
  setStatus(`played the best ${METHOD_NAMES[m]} plan: ${out.collided ? "it collides" : "no collision"}${picked}; `
    + `tracking error ${out.tracking.mean.toFixed(3)} mean, ${out.tracking.max.toFixed(3)} max (scene units) `
    + `(${out.path.length} waypoints, ${out.latency_ms.toFixed(0)} ms rollout).`);
}

// -------------------------------------------------------------------------------- live

// A live run: the policy plans from where the agent is, the physics executes the plan's first
// steps, and it plans again from there, until Stop. Whatever was drawn last steers the next plan:
// a point keeps steering every plan after it, a sketch or correction steers the one plan drawn for.
const LIVE_MAX = 40;

// Plays an executed path (/api/play, a live step's) frame by frame on both views, after the
// path already travelled (``before``: a live run's earlier steps).
function animate(out, before = []) {
  return new Promise((resolve) => {
    const canvas = $("scene"), g = canvas.getContext("2d"), path = out.path, hits = new Set(out.collision_steps);
    let i = 0;
    const frame = () => {
      redraw(out.objects ? movedBoxes(out.objects[i]) : undefined);
      g.strokeStyle = "#111"; g.lineWidth = 2; g.beginPath();
      before.concat(path.slice(0, i + 1)).forEach((p, k) => { const [x, y] = toCanvas(canvas, p); k ? g.lineTo(x, y) : g.moveTo(x, y); });
      g.stroke();
      drawAgent(canvas, path[i], hits.has(i) ? "#000" : "#e00000");
      if (itps.view3d) {
        if (out.objects) itps.view3d.setCubes(itps.scene.cubes.map((c, k) => ({ ...c, pos: out.objects[i][k] })));
        itps.view3d.setGripper(path[i], hits.has(i));
        itps.view3d.setTrace(before.concat(path.slice(0, i + 1)));
      }
      if (++i < path.length) requestAnimationFrame(frame); else resolve();
    };
    requestAnimationFrame(frame);
  });
}

async function live() {
  if (itps.living) { itps.living = false; return; }
  if (!itps.start) { setStatus("Set the start first.", "error"); return; }
  itps.living = true; $("live").textContent = "Stop live";
  itps.liveTrace = [itps.start.slice()]; itps.liveSteps = [];
  // What was drawn before the run started has had its plan; a point goes on steering.
  let start = itps.start.slice(), state = null, used = itps.drawing;
  const seed0 = numberOr("seed", 0), t0 = performance.now();
  for (let n = 0; itps.living && n < LIVE_MAX; n++) {
    const d = itps.drawing && (itps.drawing.kind === "point" || itps.drawing !== used) ? itps.drawing : null;
    const kind = d ? d.kind : "none";
    const body = withLayout({ start, state, kind, points: d ? d.points : [], method: d ? $("method").value : "rs",
      ...settings(), seed: seed0 + n });
    if (!state) delete body.state;
    if (body.method === "all") body.method = "ss";
    setStatus(`live: plan ${n + 1}${d ? ` steered by the ${kind} with ${body.method.toUpperCase()}` : ""} ...`, "busy");
    let resp;
    try { resp = await api("/api/live", body); } catch (e) {
      setStatus(`live stopped: ${e.error}`, e.superseded ? "" : "error"); break;
    }
    used = d || used;
    itps.last = kind === "none" ? null : resp;
    itps.unconditional = kind === "none" ? resp : itps.unconditional;
    itps.lifted = kind === "none" ? null : resp.points;
    await animate(resp.played, itps.liveTrace);
    itps.liveTrace = itps.liveTrace.concat(resp.played.path);
    start = resp.next_start; state = resp.played.state || null;
    if (state && itps.scene.cubes) itps.scene = { ...itps.scene, cubes: itps.scene.cubes.map((c, k) => ({ ...c, pos: state.cubes[k].slice(0, 3) })) };
    itps.start = start;
    const seconds = (performance.now() - t0) / 1000;
    const shown = resp.methods[body.method];
    itps.liveSteps.push({ kind, method: body.method, step_ms: resp.step_ms, collided: resp.played.collided, start,
      cost: shown.mean_cost, unconditional_cost: resp.unconditional ? resp.unconditional.mean_cost : null });
    itps.liveInfo = { plans: n + 1, hz: (n + 1) / seconds, steered: itps.liveSteps.filter((x) => x.kind !== "none").length };
    $("live-rate").textContent = `${n + 1} plans, ${itps.liveInfo.hz.toFixed(2)} Hz (${resp.step_ms.toFixed(0)} ms a step)`;
  }
  itps.living = false; $("live").textContent = "Live";
  if (itps.liveInfo) setStatus(`live run: ${itps.liveInfo.plans} plans at ${itps.liveInfo.hz.toFixed(2)} Hz, ${itps.liveInfo.steered} steered.`);
}

// -------------------------------------------------------------------------------- trials

async function refreshTrialFiles() {
  try {
    const r = await api("/api/trials");
    const sel = $("trial-files");
    sel.replaceChildren(...r.files.map((f) => { const o = document.createElement("option"); o.value = o.textContent = f; return o; }));
  } catch (e) { setStatus(`Error: ${e.error}`, "error"); }
}

async function saveTrials() {
  if (!itps.recorded.length) { setStatus("Nothing recorded: tick 'record sketches' and draw some.", "error"); return; }
  try {
    const r = await api("/api/trials/save", { name: $("trial-name").value.trim(), trials: itps.recorded });
    setStatus(`saved ${r.count} trials to ${r.path}`);
    refreshTrialFiles();
  } catch (e) { setStatus(`Error: ${e.error}`, "error"); }
}

async function loadTrials() {
  const path = $("trial-files").value;
  if (!path) { setStatus("No trial file in the trial folders yet.", "error"); return; }
  try {
    const r = await api("/api/trials/load", { path });
    itps.trials = r.trials;
    $("replay").disabled = !r.trials.length;
    setStatus(`loaded ${r.trials.length} trials from ${r.path}; press Replay.`);
  } catch (e) { setStatus(`Error: ${e.error}`, "error"); }
}

async function replay() {
  itps.replayed = [];
  itps.replaying = true; $("stop").disabled = false; $("replay").disabled = true;
  for (let i = 0; i < itps.trials.length && itps.replaying; i++) {
    const t = itps.trials[i];
    $("replay-pos").textContent = `${i + 1}/${itps.trials.length}`;
    if (t.layout !== undefined && t.layout !== itps.scene.layout) {
      $("layout").value = String(t.layout);
      await showLayout(t.layout);
    }
    if (t.steer) {    // the settings the trial was recorded with
      $("method").value = t.steer.method;
      $("beta").value = t.steer.guide_ratio === null ? "" : String(t.steer.guide_ratio);
      $("mcmc").value = String(t.steer.mcmc_steps); $("batch").value = String(t.steer.batch_size);
      $("seed").value = String(t.steer.seed);
    }
    const t0 = performance.now();
    if (!(await setStart(t.start, t0))) break;
    itps.drawing = { kind: "sketch", points: t.sketch };
    const again = await steer("sketch", t.sketch, performance.now());
    if (!again) break;
    if (t.steer && t.steer.result) {
      const m = Object.keys(again.methods)[0];
      itps.replayed.push({ recorded: t.steer.result.mean_cost, now: again.methods[m].mean_cost });
    }
  }
  itps.replaying = false; $("stop").disabled = true; $("replay").disabled = !itps.trials.length;
}

// ---------------------------------------------------------------------------------- start-up

// A canvas drawn at the screen's pixel density: its CSS size stays, its backing store grows (the
// drawing code scales by canvas.width, so nothing else changes).
function hiDpi(canvas) {
  const dpr = Math.min(3, window.devicePixelRatio || 1);
  canvas.style.width = `${canvas.width}px`; canvas.style.height = `${canvas.height}px`;
  canvas.width = Math.round(canvas.width * dpr); canvas.height = Math.round(canvas.height * dpr);
}

// Steers again what is on screen (the same drawing, start and seed) after a setting changed.
function again() {
  const t0 = performance.now();
  if (itps.drawing && itps.start && itps.last) steer(itps.drawing.kind, itps.drawing.points, t0);
  else if (itps.start) setStart(itps.start, t0);
}

// While a stroke is drawn, the 3-D view shows it as the server will lift it (at most every
// 150 ms; an answer for an older drawing than the one on screen is dropped).
let previewAt = 0, previewBusy = false;
async function preview() {
  const d = itps.drawing, now = performance.now();
  if (!itps.view3d || !d || d.points.length < 2 || previewBusy || now - previewAt < 150) return;
  previewAt = now; previewBusy = true;
  try {
    const r = await api("/api/lift", withLayout({ start: itps.start, kind: d.kind, points: d.points }));
    if (itps.drawing && !itps.lifted) { itps.preview = r.points; itps.view3d.setStroke(r.points); }
  } catch (e) { /* a half-drawn stroke may leave the workspace: the steer call names it */ }
  previewBusy = false;
}

// The 3-D view of a scene that describes one; without WebGL the page keeps its top view alone.
function start3d() {
  const box = $("view3d-box");
  try {
    itps.view3d = createView3D($("view3d"), itps.scene, {
      onClick: (p) => { if (!itps.living) setStart(startAt(p), performance.now()); },
      onBegin: () => { itps.preview = null; },
      onDrawing: (pts) => { itps.drawing = { kind: "sketch", points: pts }; itps.lifted = null; redraw(); preview(); },
      onStroke: (pts) => {
        const t0 = performance.now();
        itps.drawing = { kind: "sketch", points: pts }; itps.lifted = null;
        redraw();
        if (!itps.living) steer("sketch", pts, t0);
      },
    });
  } catch (e) {
    box.hidden = true;
    setStatus(`The 3-D view is unavailable here (${e.message}); the top view works alone.`, "error");
    return;
  }
  box.hidden = false;
  for (const b of box.querySelectorAll("button[data-camera]"))
    b.addEventListener("click", () => itps.view3d.setCamera(b.dataset.camera));
}

// Shows layout number i of a scene with layouts: its cubes, and the gripper where it starts.
async function showLayout(i) {
  let scene;
  try { scene = await api(`/api/scene?layout=${i}`); } catch (e) { setStatus(`Error: ${e.error}`, "error"); return; }
  itps.scene = scene;
  itps.start = null; itps.drawing = null; itps.lifted = null; itps.last = null; itps.unconditional = null;
  $("scene-title").textContent = `· ${scene.title}`;
  redraw();
  await setStart(scene.default_start, performance.now());
}

async function init() {
  try {
    itps.scene = await api("/api/scene");
  } catch (e) { setStatus(`Error: ${e.error}`, "error"); return; }
  $("scene-title").textContent = `· ${itps.scene.title}`;
  for (const o of $("mode").options) if (["point", "correction"].includes(o.value) && !kinds().includes(o.value)) o.disabled = true;
  if (!kinds().includes("point")) $("follow").disabled = true;
  if (itps.scene.layouts) {
    $("layout-box").hidden = false;
    $("layout").max = String(itps.scene.layouts - 1);
    $("layout").value = String(itps.scene.layout);
    $("layout").addEventListener("change", () => {
      const i = Math.trunc(Number($("layout").value));
      if (Number.isInteger(i) && i >= 0 && i < itps.scene.layouts) showLayout(i);
      else setStatus(`Layout must be 0 to ${itps.scene.layouts - 1}.`, "error");
    });
    $("hint").textContent = "Seen from above: cubes are labelled with their colour and stack level. Click to move the "
      + "gripper (red) at its height; drag from it to the cube to pick, and the server lifts the stroke to 3-D. "
      + "Samples run blue → red over time; × marks a collision.";
  }
  const canvas = $("scene");
  canvas.height = Math.round(canvas.width * itps.scene.size[1] / itps.scene.size[0]);
  hiDpi(canvas);
  if (itps.scene.view3d) start3d();
  for (const o of $("method").options) if (o.value !== "all" && !itps.scene.methods.includes(o.value)) o.disabled = true;
  $("batch").value = itps.scene.defaults.batch_size;
  canvas.addEventListener("pointerdown", onDown);
  canvas.addEventListener("pointermove", onMove);
  canvas.addEventListener("pointerup", onUp);
  $("play").addEventListener("click", play);
  $("live").addEventListener("click", live);
  $("resample").addEventListener("click", () => {
    $("seed").value = String(numberOr("seed", 0) + 1);
    const t0 = performance.now();
    if (itps.drawing && itps.start) steer(itps.drawing.kind, itps.drawing.points, t0);
    else if (itps.start) setStart(itps.start, t0);
  });
  $("method").addEventListener("change", () => {
    if (itps.drawing && itps.start) steer(itps.drawing.kind, itps.drawing.points, performance.now());
  });
  // beta, M and B apply on change, at the seed shown (Resample is what changes the seed).
  for (const id of ["beta", "mcmc", "batch", "seed"]) $(id).addEventListener("change", again);
  $("clear").addEventListener("click", () => {
    itps.drawing = null; itps.lifted = null; itps.last = null;
    redraw();
    setStatus("Cleared: the unconditional batch; draw an interaction.");
  });
  $("undo").addEventListener("click", () => {
    if (!itps.recorded.length) { setStatus("Nothing recorded to undo.", "error"); return; }
    itps.recorded.pop();
    $("recorded").textContent = String(itps.recorded.length);
    setStatus(`Dropped the last recorded sketch; ${itps.recorded.length} recorded.`);
  });
  $("save").addEventListener("click", saveTrials);
  $("load").addEventListener("click", loadTrials);
  $("replay").addEventListener("click", replay);
  $("stop").addEventListener("click", () => { itps.replaying = false; });
  redraw();
  refreshTrialFiles();
  if (itps.scene.layouts) {
    setStatus("Drag from the gripper to a cube to steer the pick; pick another layout on the right.");
    await setStart(itps.scene.default_start, performance.now());
  } else setStatus("Click a free cell to set the agent's start.");
  document.body.dataset.ready = "1";
}

init();
