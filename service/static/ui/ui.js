// attnplan's page: plain JS and SVG over the REST API (no framework, nothing loaded from elsewhere).
"use strict";
const $ = (id) => document.getElementById(id);
const SVGNS = "http://www.w3.org/2000/svg";
const state = { spec: null, summary: null, trace: [], at: 0 };

async function api(method, path, body) {
  const r = await fetch(path, { method, headers: body ? { "content-type": "application/json" } : {},
                                body: body ? JSON.stringify(body) : undefined });
  const doc = await r.json();
  if (!r.ok) {
    const errs = (doc.errors || []).map((e) => `${e.pointer || "/"}: ${e.detail}`).join("; ");
    throw new Error(`${doc.status} ${doc.title}: ${errs || doc.detail}`);
  }
  if (r.status === 202) return waitJob(r.headers.get("Location") || doc.location);
  return doc;
}

async function waitJob(location) {  // a long query runs as a job: show its live progress
  $("job").style.display = "block";
  try {
    for (;;) {
      const job = await api("GET", location);
      $("job-bar").style.width = `${Math.round(100 * (job.progress || 0))}%`;
      $("job-text").textContent = `${job.status} ${Math.round(100 * (job.progress || 0))}% ${job.message || ""}`;
      if (job.status === "succeeded") return job.result;
      if (job.status === "failed" || job.status === "cancelled") throw new Error(`job ${job.status}`);
      await new Promise((ok) => setTimeout(ok, 250));
    }
  } finally { $("job").style.display = "none"; }
}

function source() { return { preset: $("source").value }; }
function weights() { const w = Number($("wg").value); return [w, Number((1 - w).toFixed(6))]; }
function fmt(x, d = 4) { return x === null || x === undefined ? "-" : Number(x).toFixed(d); }
function opt(o) {
  if (!o) return "-";
  if (o.terminal) return "terminal";
  if (o.randomized) return o.randomized.map((r) => `(${r.mode}, ${r.t}) p=${fmt(r.probability)}`).join(" | ");
  return `(${o.mode}, ${o.t})`;
}
function fail(el, e) { el.innerHTML = ""; const s = document.createElement("span"); s.className = "err";
  s.textContent = String(e.message || e); el.appendChild(s); }

async function loadModels() {
  const list = await api("GET", "/v1/presets");
  for (const p of list.presets) {
    const o = document.createElement("option"); o.value = p.name; o.textContent = `preset ${p.name}`;
    $("source").appendChild(o);
  }
  await pickModel();
}

async function pickModel() {
  const p = await api("GET", `/v1/presets/${$("source").value}`);
  state.spec = p.spec;
  const m = await api("POST", "/v1/models", { model: p.spec });  // validated and stored: its summary names the modes
  state.summary = m.summary;
}

async function solve() {
  const out = $("solve-out"); out.textContent = "solving...";
  try {
    const r = await api("POST", "/v1/solve", { ...source(), T: Number($("T").value), weights: weights() });
    const o = r.objectives;
    out.textContent = `G ${fmt(o.G)}   I ${fmt(o.I)}   K ${fmt(o.K)}   weighted ${fmt(o.weighted)}\n` +
      `option at x0 ${opt(r.policy.option_at_x0)}   M_0 G ${fmt(r.m0.G)}   ${r.status}, bound ` +
      `${Number(r.bound.value_error).toExponential(1)}`;
  } catch (e) { fail(out, e); }
}

function scale(vals, lo, hi) {
  let a = Math.min(...vals), b = Math.max(...vals);
  if (b - a < 1e-9) { a -= 1; b += 1; }
  const pad = (b - a) * 0.06; a -= pad; b += pad;
  return (v) => lo + ((v - a) / (b - a)) * (hi - lo);
}

function el(name, attrs, parent) {
  const e = document.createElementNS(SVGNS, name);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

async function pareto() {
  const svg = $("plot"); svg.innerHTML = ""; $("vertex").textContent = "";
  try {
    const r = await api("POST", "/v1/pareto?mode=async",
                        { ...source(), T: Number($("T").value), objectives: ["G", "I"], tol: Number($("tol").value) });
    const W = 560, H = 360, L = 60, B = 40;
    const vs = r.vertices;
    const sx = scale(vs.map((v) => v.objectives.G), L, W - 10), sy = scale(vs.map((v) => v.objectives.I), H - B, 10);
    el("line", { x1: L, y1: H - B, x2: W - 10, y2: H - B, stroke: "#555" }, svg);
    el("line", { x1: L, y1: 10, x2: L, y2: H - B, stroke: "#555" }, svg);
    el("text", { x: W / 2, y: H - 8, "text-anchor": "middle" }, svg).textContent = "G (task reward)";
    el("text", { x: 14, y: H / 2, transform: `rotate(-90 14 ${H / 2})`, "text-anchor": "middle" }, svg)
      .textContent = "I (sensor-deactivating reward)";
    const pts = vs.map((v) => `${sx(v.objectives.G)},${sy(v.objectives.I)}`).join(" ");
    el("polyline", { points: pts, fill: "none", stroke: "#9ab" }, svg);
    const info = $("plot").parentElement;
    vs.forEach((v, i) => {
      const c = el("circle", { cx: sx(v.objectives.G), cy: sy(v.objectives.I), r: 5, class: "vertex",
                               "data-index": i }, svg);
      const text = `vertex ${i}\nG ${fmt(v.objectives.G)}\nI ${fmt(v.objectives.I)}\nK ${fmt(v.objectives.K)}\n` +
        `w_G in [${fmt(v.weight_interval[0])}, ${fmt(v.weight_interval[1])}]`;
      c.addEventListener("mouseenter", () => {
        const tip = $("tip"); tip.textContent = text; tip.hidden = false;
        tip.style.left = `${Number(c.getAttribute("cx")) + 20}px`;
        tip.style.top = `${Number(c.getAttribute("cy")) + 60}px`;
      });
      c.addEventListener("mouseleave", () => { $("tip").hidden = true; });
      c.addEventListener("click", () => {
        svg.querySelectorAll("circle.sel").forEach((s) => s.classList.remove("sel"));
        c.classList.add("sel");
        $("vertex").textContent = `vertex ${i}: G ${fmt(v.objectives.G)}  I ${fmt(v.objectives.I)}  ` +
          `K ${fmt(v.objectives.K)}\npolicy: option at x0 ${opt(v.policy.option_at_x0)}; selected by w_G in ` +
          `[${fmt(v.weight_interval[0])}, ${fmt(v.weight_interval[1])}]`;
      });
    });
    info.dataset.vertices = String(vs.length);
    $("vertex").textContent = `${vs.length} vertices, certified error ${Number(r.error).toExponential(2)}; ` +
      "hover a vertex for its values, click it for its policy";
  } catch (e) { fail($("vertex"), e); }
}

async function constrained() {
  const out = $("budget-out"); out.textContent = "solving...";
  try {
    const r = await api("POST", "/v1/constrained", { ...source(), T: Number($("T").value), maximize: $("max").value,
      bounds: [{ objective: "K", op: "<=", value: Number($("budget-K").value) }] });
    out.innerHTML = "";
    const head = document.createElement("div");
    if (r.status === "infeasible") {
      head.textContent = `infeasible: best achievable ${r.best_achievable.map((b) => `${b.objective} ${b.op} ` +
        fmt(b.value)).join(", ")}`;
      out.appendChild(head); return;
    }
    head.textContent = `${r.status}: ${r.maximize} = ${fmt(r.value)} (dual bound ${fmt(r.dual_bound)}); ` +
      `G ${fmt(r.objectives.G)} I ${fmt(r.objectives.I)} K ${fmt(r.objectives.K)}`;
    out.appendChild(head);
    const t = document.createElement("table"); t.id = "mixture";
    t.innerHTML = "<tr><th>policy</th><th>probability</th><th>G</th><th>I</th><th>K</th><th>option at x0</th></tr>";
    r.mixture.forEach((m, i) => {
      const tr = document.createElement("tr");
      [i, fmt(m.probability, 6), fmt(m.objectives.G), fmt(m.objectives.I), fmt(m.objectives.K),
       opt(m.option_at_x0)].forEach((x) => { const td = document.createElement("td"); td.textContent = x; tr.appendChild(td); });
      t.appendChild(tr);
    });
    out.appendChild(t);
  } catch (e) { fail(out, e); }
}

function cellOf(v) { const m = /^\((\d+),(\d+)\)$/.exec(String(v)); return m ? [Number(m[1]), Number(m[2])] : null; }

function drawGrid() {
  const svg = $("grid"); svg.innerHTML = "";
  const spec = state.spec;
  if (!spec || spec.kind !== "capture" || !state.trace.length) return;
  const n = Math.max(spec.rows, spec.cols), size = Math.floor(340 / n);
  const walls = new Set((spec.walls || []).map((w) => `${w[0]},${w[1]}`));
  const pen = new Set((spec.penalty_cells || []).map((w) => `${w[0]},${w[1]}`));
  for (let r = 0; r < spec.rows; r++) for (let c = 0; c < spec.cols; c++) {
    const k = `${r},${c}`;
    el("rect", { x: c * size + 5, y: r * size + 5, width: size, height: size, stroke: "#889",
                 fill: walls.has(k) ? "#445" : pen.has(k) ? "#f3d6d6" : "#fff" }, svg);
  }
  const s = state.trace[state.at];
  const mode = (state.summary.modes || []).find((m) => m.name === s.mode);
  const sensed = new Set(s.full_sensing ? state.summary.variables : (mode ? mode.attended : []));
  const put = (name, label, cls, dx) => {
    const cell = cellOf(s.state[name]);
    if (!cell) return;
    const x = cell[1] * size + 5 + size / 2 + dx, y = cell[0] * size + 5 + size / 2;
    if (cls === "agent" && sensed.has(name)) el("circle", { cx: x, cy: y, r: size / 4 + 5, fill: "none",
      stroke: "#e63", "stroke-width": 3, class: "sensed", "data-agent": name }, svg);
    el("circle", { cx: x, cy: y, r: size / 4, fill: cls === "robot" ? "#37a" : "#a53", class: cls }, svg);
    el("text", { x, y: y + 5, "text-anchor": "middle", fill: "#fff", "font-size": 14 }, svg).textContent = label;
  };
  state.summary.variables.slice(1).forEach((v, i) => put(v, String(i + 1), "agent", size / 6));
  put(state.summary.variables[0], "R", "robot", -size / 6);
  $("step-text").textContent = `step ${s.time}: option (${s.mode}, ${s.t}) step ${s.step}, action ${s.action}, ` +
    `sensing ${s.full_sensing ? "everything" : [...sensed].join("+")}` +
    (state.at === state.trace.length - 1 && state.terminal ? " (then every agent is captured)" : "");
}

async function play() {
  try {
    const r = await api("POST", "/v1/simulate", { ...source(), T: Number($("T").value), weights: weights(),
                                                  episodes: 1, seed: Number($("seed").value) });
    state.trace = r.trace; state.terminal = r.trace_terminal; state.at = 0; drawGrid();
  } catch (e) { fail($("step-text"), e); }
}

$("wg").addEventListener("input", () => { $("wg-out").textContent = Number($("wg").value).toFixed(2); });
$("source").addEventListener("change", pickModel);
$("solve").addEventListener("click", solve);
$("pareto").addEventListener("click", pareto);
$("constrained").addEventListener("click", constrained);
$("play").addEventListener("click", play);
$("next").addEventListener("click", () => { if (state.at < state.trace.length - 1) { state.at++; drawGrid(); } });
$("prev").addEventListener("click", () => { if (state.at > 0) { state.at--; drawGrid(); } });
loadModels().then(() => { document.body.dataset.ready = "1"; }).catch((e) => fail($("solve-out"), e));
