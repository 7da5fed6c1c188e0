// attnplan's page: plain JS and SVG over the REST API (no framework, nothing loaded from elsewhere).
"use strict";
const $ = (id) => document.getElementById(id);
const SVGNS = "http://www.w3.org/2000/svg";
const state = { spec: null, summary: null, trace: [], at: 0, controller: null, answers: [] };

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

function source() {  // the selected model: a preset by name, or a stored model by id
  const [kind, name] = $("source").value.split(/:(.*)/s);
  return kind === "id" ? { model_id: name } : { preset: name };
}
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

function addSource(value, label) {
  let o = [...$("source").options].find((x) => x.value === value);
  if (!o) { o = document.createElement("option"); o.value = value; o.textContent = label; $("source").appendChild(o); }
  $("source").value = value;
}

async function loadModels() {
  const list = await api("GET", "/v1/presets");
  for (const p of list.presets) addSource(`preset:${p.name}`, `preset ${p.name}`);
  $("source").value = `preset:${list.presets[0].name}`;
  await pickModel();
}

async function pickModel() {  // the selected model's spec and summary (the grid and the sensed variables need them)
  const src = source();
  if (src.preset) {
    const p = await api("GET", `/v1/presets/${src.preset}`);
    const m = await api("POST", "/v1/models", { model: p.spec });  // validated and stored: its summary names the modes
    state.spec = p.spec; state.summary = m.summary;
  } else {
    const m = await api("GET", `/v1/models/${src.model_id}`);
    state.spec = m.spec; state.summary = m.summary;
  }
  const s = state.summary;
  showTask();
  $("model-info").textContent = `${s.n_states} states, ${s.n_actions} actions, modes ` +
    (s.modes.length ? s.modes.map((m) => `${m.name}=${m.attended.join("+")}`).join(", ") : "none (only M_0)");
}

function ownSource() {  // the model written in the panel, as a model source of the API
  const kind = $("own-kind").value, text = $("own-text").value;
  if (!text.trim()) throw new Error("paste a model or choose a file first");
  if (kind === "json") {
    try { return JSON.parse(text); } catch (e) { throw new Error(`not JSON: ${e.message}`); }
  }
  const gamma = $("own-gamma").value === "" ? undefined : Number($("own-gamma").value);
  if (kind === "rddl") {
    const inst = $("own-instance").value;
    return { kind: "rddl", domain: text, ...(inst.trim() ? { instance: inst } : {}), ...(gamma ? { gamma } : {}) };
  }
  let constants = {};
  const c = $("own-constants").value.trim();
  if (c) { try { constants = JSON.parse(c); } catch (e) { throw new Error(`constants: not JSON: ${e.message}`); } }
  return { kind: "prism", program: text, constants, gamma };
}

async function useOwn() {
  const out = $("own-out"); out.textContent = "validating...";
  try {
    const m = await api("POST", "/v1/models", { model: ownSource() });
    addSource(`id:${m.id}`, `yours: ${m.summary.name || "(unnamed)"} ${m.id.slice(0, 10)}`);
    await pickModel();
    out.textContent = `stored as ${m.id}: ${m.summary.n_states} states; the queries below now use it`;
  } catch (e) { fail(out, e); }
}

async function useStored() {
  const out = $("own-out"), id = $("stored-id").value.trim();
  try {
    if (!id) throw new Error("give a model id (POST /v1/models answers one)");
    const m = await api("GET", `/v1/models/${encodeURIComponent(id)}`);
    addSource(`id:${m.id}`, `stored: ${m.summary.name || "(unnamed)"} ${m.id.slice(0, 10)}`);
    await pickModel();
    out.textContent = `using stored model ${m.id}`;
  } catch (e) { fail(out, e); }
}

function ownKind() {
  const k = $("own-kind").value;
  $("own-rddl").hidden = k !== "rddl"; $("own-prism").hidden = k !== "prism"; $("own-gamma-row").hidden = k === "json";
}

async function solve() {
  const out = $("solve-out"); out.textContent = "solving...";
  try {
    const r = await api("POST", "/v1/solve", { ...source(), T: Number($("T").value), weights: weights() });
    const o = r.objectives;
    out.textContent = `G ${fmt(o.G)}   I ${fmt(o.I)}   K ${fmt(o.K)}   weighted ${fmt(o.weighted)}\n` +
      `option at x0 ${opt(r.policy.option_at_x0)}   M_0 G ${fmt(r.m0.G)}   ${r.status}, certified error ` +
      `${Number(r.bound.value_error).toExponential(1)} (absolute, in reward units)`;
  } catch (e) { fail(out, e); }
}

function scale(vals, lo, hi) {  // a linear map of the values' range (padded) onto [lo, hi], with its domain
  let a = Math.min(...vals), b = Math.max(...vals);
  if (b - a < 1e-9) { a -= 1; b += 1; }
  const pad = (b - a) * 0.06; a -= pad; b += pad;
  const f = (v) => lo + ((v - a) / (b - a)) * (hi - lo);
  f.domain = [a, b];
  return f;
}

function ticks(a, b, n = 5) {  // round tick values in [a, b]: steps of 1, 2 or 5 times a power of ten
  const raw = (b - a) / n, p = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 5, 10].map((m) => m * p).find((s) => s >= raw);
  const out = [];
  for (let v = Math.ceil(a / step) * step; v <= b + 1e-12; v += step) out.push(Number(v.toPrecision(12)));
  return { values: out, digits: Math.max(0, -Math.floor(Math.log10(step))) };
}

function axes(svg, sx, sy, W, H, L, B) {
  const g = el("g", { class: "axis" }, svg);
  el("line", { x1: L, y1: H - B, x2: W - 10, y2: H - B }, g);
  el("line", { x1: L, y1: 10, x2: L, y2: H - B }, g);
  const tx = ticks(...sx.domain), ty = ticks(...sy.domain);
  for (const v of tx.values) {
    el("line", { x1: sx(v), y1: H - B, x2: sx(v), y2: H - B + 5, class: "tick-x" }, g);
    el("text", { x: sx(v), y: H - B + 17, "text-anchor": "middle", class: "tick-x" }, g).textContent =
      v.toFixed(tx.digits);
  }
  for (const v of ty.values) {
    el("line", { x1: L - 5, y1: sy(v), x2: L, y2: sy(v), class: "tick-y" }, g);
    el("text", { x: L - 8, y: sy(v) + 4, "text-anchor": "end", class: "tick-y" }, g).textContent =
      v.toFixed(ty.digits);
  }
  el("text", { x: (L + W) / 2, y: H - 4, "text-anchor": "middle", class: "label-x" }, g).textContent =
    "G (task reward)";
  el("text", { x: 12, y: (H - B) / 2, transform: `rotate(-90 12 ${(H - B) / 2})`, "text-anchor": "middle",
               class: "label-y" }, g).textContent = "I (sensor-deactivating reward)";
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
    const W = 560, H = 360, L = 70, B = 44;
    const vs = r.vertices;
    const sx = scale(vs.map((v) => v.objectives.G), L, W - 10), sy = scale(vs.map((v) => v.objectives.I), H - B, 10);
    axes(svg, sx, sy, W, H, L, B);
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
        const box = c.getBoundingClientRect(), home = info.getBoundingClientRect();
        tip.style.left = `${Math.min(box.right - home.left + 8, home.width - 170)}px`;
        tip.style.top = `${box.bottom - home.top + 8}px`;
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
    $("vertex").textContent = `${vs.length} vertices; certified error ${Number(r.error).toExponential(2)} in ` +
      `reward units = ${Number(r.relative_error).toExponential(1)} relative to the front's range (the relative ` +
      `tolerance asked: ${Number($("tol").value)}); hover a vertex for its values, click it for its policy`;
  } catch (e) { fail($("vertex"), e); }
}

function addBound(objective = "K", op = "<=", value = "") {
  const row = document.createElement("div"); row.className = "row bound";
  row.innerHTML = '<select class="obj"><option>G</option><option>I</option><option>K</option></select>' +
    '<select class="op"><option>&lt;=</option><option>&gt;=</option></select>' +
    '<input class="val" type="number" step="any"><button class="del" title="remove this bound">&times;</button>';
  row.querySelector(".obj").value = objective; row.querySelector(".op").value = op;
  row.querySelector(".val").value = value;
  row.querySelector(".del").addEventListener("click", () => row.remove());
  $("bounds").appendChild(row);
}

function bounds() {
  return [...document.querySelectorAll("#bounds .bound")].map((row) => {
    const v = row.querySelector(".val").value;
    if (v === "") throw new Error("every bound needs a value (or remove it with ×)");
    return { objective: row.querySelector(".obj").value, op: row.querySelector(".op").value, value: Number(v) };
  });
}

async function constrained() {
  const out = $("budget-out"); out.textContent = "solving...";
  try {
    const r = await api("POST", "/v1/constrained", { ...source(), T: Number($("T").value), maximize: $("max").value,
      bounds: bounds() });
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

function stepText() {  // what the policy did at this step, on any model (the grid is drawn for capture worlds only)
  const s = state.trace[state.at];
  if (!s) return;
  const mode = (state.summary.modes || []).find((m) => m.name === s.mode);
  const sensed = s.full_sensing ? state.summary.variables : (mode ? mode.attended : []);
  $("step-text").textContent = `step ${s.time}: option (${s.mode}, ${s.t}) step ${s.step}, action ${s.action}, ` +
    `sensing ${s.full_sensing ? "everything" : sensed.join("+")}` + (s.step === 1 ? " (a decision)" : "") +
    (state.at === state.trace.length - 1 && state.terminal ? " (then the episode ends)" : "");
}

function drawGrid() {
  const svg = $("grid"); svg.innerHTML = "";
  const spec = state.spec;
  stepText();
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
}

// The controller is told, at each step, only the variables it asked to sense (sense_now, then each answer's
// sense_next), read from the simulator's state; its answers are kept so that stepping back shows them again.
async function controllerStep() {
  const i = state.at, s = state.trace[i];
  if (!state.controller || state.answers[i]) return;
  const ask = i === 0 ? state.controller.sense_now : state.answers[i - 1].sense_next;
  const observation = Object.fromEntries(ask.map((v) => [v, s.state[v]]));
  state.answers[i] = { ask, observation, ...(await api("POST", `/v1/controllers/${state.controller.id}/step`,
                                                      { observation })) };
}

function showSensing() {
  const a = state.answers[state.at], s = state.trace[state.at];
  if (!a) { $("sense-text").textContent = ""; return; }
  const seen = Object.entries(a.observation).map(([k, v]) => `${k}=${v}`).join(", ");
  $("sense-text").textContent = `controller senses ${a.ask.join("+")} (${seen}) -> action ${a.action}, ` +
    `option (${a.mode}, ${a.t}) step ${a.step}, ${a.steps_left} left; next it senses ${a.sense_next.join("+") || "-"}` +
    (a.action !== s.action ? `  [the simulator took ${s.action}]` : "");
  $("sense-text").dataset.step = String(state.at);
}

async function show() {
  drawGrid();
  try { await controllerStep(); showSensing(); } catch (e) { fail($("sense-text"), e); }
}

// The episode's own totals (one episode: the estimates are its discounted sums): the task reward earned and the
// sensing cost paid, which attention lowers by what the sustaining steps leave unsensed.
function episodeSum(r) {
  const e = r.estimates, online = r.policy_kind === "online";
  $("episode-sum").textContent = `${online ? "online planner" : `offline policy of M_${r.T}`}, ${r.trace.length} ` +
    `steps: task reward G = ${fmt(e.G.mean)}, sensing cost paid K = ${fmt(e.K.mean)} (saved I = ${fmt(e.I.mean)}),` +
    ` discounted` + (online ? `; ${r.info.decisions} decisions, ` +
    `${fmt(r.info.mean_decision_simulations, 0)} particles and ${fmt(r.info.mean_decision_seconds, 3)} s each` : "");
}

async function play() {
  try {
    const seed = Number($("seed").value);
    const body = { ...source(), T: Number($("T").value), weights: weights() };
    // online: the planner's draws are seeded by the episode's seed, so the controller plans what the episode did
    if ($("online").checked) Object.assign(body, { online: { simulations: Number($("sims").value) } });
    const r = await api("POST", "/v1/simulate", { ...body, episodes: 1, seed });
    state.controller = await api("POST", "/v1/controllers", body.online ? { ...body, seed } : body);
    state.answers = []; state.trace = r.trace; state.terminal = r.trace_terminal; state.at = 0;
    episodeSum(r);
    await show();
  } catch (e) { fail($("step-text"), e); }
}

// A temporal task (a model of kind "temporal", e.g. the preset paper-4x4-task): its undiscounted queries
// (/v1/task-*), P(satisfy) and K with their certified brackets, and a simulated episode with the DFA state.
function showTask() {
  const s = state.summary, isTask = Boolean(s && s.kind === "temporal");
  $("task").hidden = !isTask;
  $("task-out").textContent = ""; $("task-trace").innerHTML = "";
  if (!isTask) return;
  const spec = state.spec || {};
  const what = spec.formula ? `formula ${spec.formula}` : "a DFA given directly";
  $("task-info").textContent = `${what}; the DFA state is the variable "task" ` +
    `(${s.domain_sizes[s.domain_sizes.length - 1]} states), the task monitor ${spec.monitor || "always"}`;
}

function bracket(b) { return b ? `[${fmt(b[0], 6)}, ${fmt(b[1], 6)}]` : "-"; }

async function taskRun() {
  const out = $("task-out"), table = $("task-trace"), q = $("task-query").value;
  out.textContent = "solving..."; table.innerHTML = "";
  const wp = Number($("task-wp").value), weights = [wp, Number((1 - wp).toFixed(6))];
  const T = Number($("T").value);
  try {
    if (q === "m0") {
      const r = await api("POST", "/v1/task-m0", { ...source(), objective: "probability" });
      out.textContent = `${r.status}: P(satisfy) = ${fmt(r.objectives.P, 6)} ${bracket(r.brackets.P)} with full ` +
        `observation; expected steps ${fmt(r.objectives.steps, 3)}; action at x0 ${r.decision_at_x0.action}`;
    } else if (q === "weighted") {
      const r = await api("POST", "/v1/task-weighted", { ...source(), T, weights });
      out.textContent = `${r.status}: P(satisfy) = ${fmt(r.objectives.P, 6)} ${bracket(r.brackets.P)}, ` +
        `K = ${fmt(r.objectives.K)} ${bracket(r.brackets.K)}; option at x0 ${opt(r.option_at_x0)}; value ` +
        `${fmt(r.value, 6)} (optimum <= ${fmt(r.upper, 6)})`;
    } else if (q === "pareto") {
      const r = await api("POST", "/v1/task-pareto?mode=async", { ...source(), T });
      out.textContent = `${r.status}: ${r.n_vertices} vertices, certified error ` +
        `${Number(r.error).toExponential(2)}`;
      table.innerHTML = "<tr><th>vertex</th><th>P(satisfy)</th><th>K</th><th>option at x0</th></tr>";
      r.vertices.forEach((v, i) => row(table, [i, fmt(v.P, 6), fmt(v.K), opt(v.option_at_x0)]));
    } else if (q === "budget") {
      const r = await api("POST", "/v1/task-budget?mode=async", { ...source(), T,
                                                                  budget: Number($("task-budget").value) });
      if (r.status === "infeasible") { out.textContent = "infeasible: every policy pays more than the budget"; return; }
      out.textContent = `${r.status}: P(satisfy) = ${fmt(r.P, 6)} with K = ${fmt(r.K)} <= ${fmt(r.budget)}`;
      table.innerHTML = "<tr><th>policy</th><th>probability</th><th>P(satisfy)</th><th>K</th><th>option at x0</th></tr>";
      r.mixture.forEach((m, i) => row(table, [i, fmt(m.probability, 6), fmt(m.P, 6), fmt(m.K), opt(m.option_at_x0)]));
    } else {
      const r = await api("POST", "/v1/task-simulate", { ...source(), T, weights, episodes: 1000,
                                                         seed: Number($("seed").value) });
      const e = r.estimates;
      out.textContent = `${r.episodes} episodes: P(satisfy) ${fmt(e.P.mean)} [${fmt(e.P.ci95[0])}, ` +
        `${fmt(e.P.ci95[1])}] (certified ${fmt(r.computed.P, 6)}), K ${fmt(e.K.mean)} [${fmt(e.K.ci95[0])}, ` +
        `${fmt(e.K.ci95[1])}] (certified ${fmt(r.computed.K)}), steps ${fmt(e.steps.mean, 2)}; the first episode:`;
      table.innerHTML = "<tr><th>step</th><th>state</th><th>DFA state</th><th>option</th><th>action</th></tr>";
      for (const t of r.trace) {
        const st = Object.entries(t.state).filter(([k]) => k !== "task").map(([k, v]) => `${k}=${v}`).join(" ");
        const end = t.accepted === undefined || t.accepted === null ? "" : (t.accepted ? " (accepted)" : " (failed)");
        row(table, [t.step, st, t.task + end, t.option ? opt(t.option) : "", t.action || ""]);
      }
    }
  } catch (e) { fail(out, e); }
}

function row(table, cells) {
  const tr = document.createElement("tr");
  cells.forEach((x) => { const td = document.createElement("td"); td.textContent = String(x); tr.appendChild(td); });
  table.appendChild(tr);
}

$("task-run").addEventListener("click", taskRun);
$("wg").addEventListener("input", () => { $("wg-out").textContent = Number($("wg").value).toFixed(2); });
$("source").addEventListener("change", pickModel);
$("solve").addEventListener("click", solve);
$("pareto").addEventListener("click", pareto);
$("constrained").addEventListener("click", constrained);
$("play").addEventListener("click", play);
$("next").addEventListener("click", () => { if (state.at < state.trace.length - 1) { state.at++; show(); } });
$("prev").addEventListener("click", () => { if (state.at > 0) { state.at--; show(); } });
$("own-kind").addEventListener("change", ownKind);
$("own-file").addEventListener("change", async () => {
  const f = $("own-file").files[0];
  if (!f) return;
  $("own-text").value = await f.text();
  if (/\.(nm|pm|prism)$/i.test(f.name)) $("own-kind").value = "prism";
  else if (/\.rddl$/i.test(f.name)) $("own-kind").value = "rddl";
  else $("own-kind").value = "json";
  ownKind();
});
$("own-use").addEventListener("click", useOwn);
$("stored-use").addEventListener("click", useStored);
$("add-bound").addEventListener("click", () => addBound());
addBound("K", "<=", 68);
loadModels().then(() => { document.body.dataset.ready = "1"; }).catch((e) => fail($("solve-out"), e));
