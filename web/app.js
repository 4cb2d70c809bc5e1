// The stalkbot operator console: plain JavaScript over the REST API and the robot's state
// WebSocket. No library, nothing fetched from the network: the page works beside a field with
// no internet. Every action goes through the API, which enforces roles whatever the page shows.
"use strict";

const $ = (sel) => document.querySelector(sel);
const ENDED = new Set(["done", "failed", "cancelled"]);
const RANK = { viewer: 0, labeller: 1, operator: 2 };
const HEARTBEAT_MS = 150; // the supervisor stops a motion after 0.5 s of silence
const WS_RATE_HZ = 25;

const app = { token: null, user: null, robot: null, motion: 0, run: null, lost: false, safety: null, safetyUrl: null };

// -- talking to the server ---------------------------------------------------------------------

function banner(text) {
  const el = $("#banner");
  el.textContent = text || "";
  el.hidden = !text;
}

async function api(method, path, body) {
  const headers = {};
  if (app.token) headers.Authorization = `Bearer ${app.token}`;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  let r;
  try {
    r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  } catch (err) {
    app.lost = true;
    banner("The server cannot be reached; retrying. Nothing you saved is lost.");
    throw new Error("the server cannot be reached");
  }
  if (app.lost) { app.lost = false; banner(""); }
  const text = await r.text();
  const data = text ? JSON.parse(text) : null;
  if (r.status === 401 && path !== "/api/me") showLogin("Your token is no longer valid; log in again.");
  if (!r.ok) throw new Error(explain(data) || `${method} ${path}: HTTP ${r.status}`);
  return data;
}

// A request whose body or answer is not JSON (a form upload, a file) with the token; a refusal
// becomes an Error in the server's words.
async function fetchAuthed(path, init = {}) {
  const r = await fetch(path, { ...init, headers: { Authorization: `Bearer ${app.token}` } });
  if (!r.ok) {
    const text = await r.text();
    let why = `HTTP ${r.status}`;
    try { why = explain(JSON.parse(text)) || why; } catch (_) { /* not JSON */ }
    throw new Error(why);
  }
  return r;
}

async function postForm(path, form) {
  return (await fetchAuthed(path, { method: "POST", body: form })).json();
}

// A file from the API saved by the browser: a plain link cannot carry the bearer token.
async function download(path, filename) {
  const url = URL.createObjectURL(await (await fetchAuthed(path)).blob());
  const a = document.createElement("a");
  a.href = url;
  a.download = filename;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

function explain(data) {
  if (!data || data.detail === undefined) return "";
  if (typeof data.detail === "string") return data.detail;
  return data.detail.map((e) => `${(e.loc || []).slice(1).join(".")}: ${e.msg}`).join("; ");
}

async function waitJob(id, onProgress) {
  for (;;) {
    let job;
    try {
      job = await api("GET", `/api/jobs/${id}`);
    } catch (err) {
      await sleep(1000); // a lost server: keep asking
      continue;
    }
    if (onProgress) onProgress(job);
    if (ENDED.has(job.status)) return job;
    await sleep(200);
  }
}

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

// -- login ---------------------------------------------------------------------------------------

function showLogin(message) {
  $("#login").hidden = false;
  $("#login-error").textContent = message || "";
  $("#login-token").focus();
}

async function login(token) {
  app.token = token;
  try {
    app.user = await api("GET", "/api/me");
  } catch (err) {
    app.token = null;
    sessionStorage.removeItem("stalkbot-token");
    showLogin(err.message.includes("reached") ? err.message : "That token is not known: check it, or ask an operator for one.");
    return false;
  }
  sessionStorage.setItem("stalkbot-token", token);
  $("#login").hidden = true;
  $("#user").textContent = `${app.user.name} (${app.user.role})`;
  for (const [role, rank] of Object.entries(RANK)) {
    for (const el of document.querySelectorAll(`.${role}-only`)) el.hidden = RANK[app.user.role] < rank;
  }
  connectState();
  connectSafety();
  await refreshAll();
  return true;
}

// -- the e-stop, on every page -------------------------------------------------------------------

// Every path at once: the safety path (a process of its own beside the API: its WebSocket, and a
// POST that carries the token as its body, which a browser sends without asking first), the
// state stream's WebSocket and the API's route. The controller latches on the first to arrive.
async function estop() {
  const sent = [];
  for (const ws of [app.safety, app.ws]) {
    if (ws && ws.readyState === WebSocket.OPEN) {
      ws.send(JSON.stringify({ op: "estop" }));
      sent.push(ws);
    }
  }
  const direct = app.safetyUrl ? fetch(`${app.safetyUrl}/estop`, { method: "POST", body: app.token }).then((r) => r.ok) : Promise.resolve(false);
  const routed = api("POST", "/api/robot/estop").then(
    (ack) => {
      if (!ack.latched) banner("The robot's controller is not running: nothing moves. Use the hardware e-stop if in doubt.");
      return true;
    },
    () => false,
  );
  const [viaSafety, viaApi] = await Promise.all([direct.catch(() => false), routed]);
  if (!viaSafety && !viaApi && !sent.length) banner("E-stop request failed on every path. Use the hardware e-stop.");
}

document.addEventListener("keydown", (ev) => {
  const typing = ["INPUT", "SELECT", "TEXTAREA"].includes(document.activeElement?.tagName);
  if (ev.code === "Space" && !typing && app.token) {
    ev.preventDefault();
    estop();
  }
});

// -- robot state over the WebSocket, heartbeats while a motion runs -----------------------------

function connectState() {
  if (app.ws) return;
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/api/robot/ws?token=${encodeURIComponent(app.token)}&rate_hz=${WS_RATE_HZ}`);
  app.ws = ws;
  let count = 0;
  let t0 = performance.now();
  ws.onmessage = (ev) => {
    const message = JSON.parse(ev.data);
    if (message.type === "ack") {
      if (message.op === "estop" && message.latched === false) banner("The robot's controller is not running: nothing moves.");
      return;
    }
    app.robot = message;
    count += 1;
    const now = performance.now();
    if (now - t0 > 1000) {
      $("#robot-rate").textContent = `${((1000 * count) / (now - t0)).toFixed(0)} Hz`;
      count = 0;
      t0 = now;
    }
    showRobot(app.robot);
  };
  ws.onclose = () => {
    app.ws = null;
    $("#robot-state").textContent = "no connection";
    if (app.token) setTimeout(connectState, 1000);
  };
}

function num(v, digits) {
  return v === null || v === undefined ? "-" : v.toFixed(digits);
}

function showRobot(s) {
  $("#robot-state").textContent = s.state + (s.busy ? ` (${s.busy})` : "");
  const loop = s.loop || {};
  const ctl = s.controller || {};
  const rows = [
    ["supervisor", s.state + (s.fault ? `: ${s.fault}` : "") + (s.fault_detail ? ` (${s.fault_detail})` : "")],
    ["motion", s.busy || "none"],
    ["stage height (m)", num(s.q[0], 3)],
    ["shoulder, elbow (rad)", `${num(s.q[1], 3)}, ${num(s.q[2], 3)}`],
    ["along the row x (m)", num(s.x_m, 3)],
    ["plunger (mm)", s.plunger_m === null ? "-" : (1000 * s.plunger_m).toFixed(1)],
    ["needle force, load cell (N)", num(s.force_n, 1)],
    ["gripping", s.gripping === null ? "-" : String(s.gripping)],
    ["field dataset", s.field_dataset_id ?? "none"],
    ["heartbeat age (s)", num(s.heartbeat_age_s, 2)],
    ["loop period p50 / p99 / max (ms)", `${num(loop.period_p50_ms, 2)} / ${num(loop.period_p99_ms, 2)} / ${num(loop.period_max_ms, 2)}`],
    ["missed deadlines", `${loop.missed ?? "-"} of ${loop.ticks ?? "-"} periods${loop.realtime_priority === false ? " (normal priority)" : ""}`],
    ["controller", ctl.alive === false ? `lost: ${ctl.lost}` : `running${ctl.pid ? `, pid ${ctl.pid}` : ""}${ctl.external ? ", apart" : ""}`],
    ["safety path", s.safety_path === false ? "not running (a reset starts it)" : app.safety && app.safety.readyState === WebSocket.OPEN ? "connected" : "connecting"],
  ];
  // text nodes, never markup: a fault's detail carries user names
  const body = document.createDocumentFragment();
  for (const [k, v] of rows) {
    const tr = document.createElement("tr");
    const th = document.createElement("th");
    const td = document.createElement("td");
    th.textContent = k;
    td.textContent = String(v);
    tr.append(th, td);
    body.append(tr);
  }
  $("#robot-kv").replaceChildren(body);
  showStore(s);
  liveForce(s);
}

// A banner while the robot's event log cannot reach the store; the stop button keeps working.
function showStore(s) {
  const el = $("#store-banner");
  const text = s.log_error ? `The store is refusing writes: ${s.log_backlog} robot event(s) wait (${s.log_error}). The e-stop still works.` : "";
  if (el.textContent !== text) el.textContent = text;
  el.hidden = !text;
}

// The needle force as it comes during a routine: the state stream's samples, the last 10 s.
const live = { t: [], f: [], drawn: 0 };
function liveForce(s) {
  if (s.force_n === null || s.force_n === undefined) return;
  if (!s.busy && live.t.length && s.t - live.t[live.t.length - 1] > 10) return; // idle: keep the last trace
  live.t.push(s.t);
  live.f.push(s.force_n);
  while (live.t.length && s.t - live.t[0] > 10) { live.t.shift(); live.f.shift(); }
  const now = performance.now();
  if (now - live.drawn < 100 || $("#robot").hidden) return; // 10 redraws a second are enough
  live.drawn = now;
  const t0 = live.t[0];
  const { sx, sy, frame } = axes(live.t.map((t) => t - t0), live.f);
  const line = live.t.map((t, i) => `${sx(t - t0).toFixed(1)},${sy(live.f[i]).toFixed(1)}`).join(" ");
  $("#live-force").innerHTML = `${frame}<polyline fill="none" stroke="#c00" stroke-width="1.2" points="${line}"/><text x="300" y="30">N, last 10 s</text>`;
}

// On the state stream when it is open (the route otherwise): straight to the controller.
// The safety path's WebSocket when it is open, else the state stream's, else the route.
function heartbeat() {
  for (const ws of [app.safety, app.ws]) {
    if (ws && ws.readyState === WebSocket.OPEN) {
      ws.send(JSON.stringify({ op: "heartbeat" }));
      return;
    }
  }
  api("POST", "/api/robot/heartbeat").catch(() => {});
}

// The safety path (GET /api/robot/safety): its address and a WebSocket to it, opened again
// when it closes.
async function connectSafety() {
  if (app.safety || !app.token) return;
  try {
    app.safetyUrl = (await api("GET", "/api/robot/safety")).url;
  } catch {
    app.safetyUrl = null;
  }
  if (!app.safetyUrl) {
    setTimeout(connectSafety, 2000);
    return;
  }
  const ws = new WebSocket(`${app.safetyUrl.replace(/^http/, "ws")}/ws?token=${encodeURIComponent(app.token)}`);
  app.safety = ws;
  ws.onmessage = (ev) => {
    const ack = JSON.parse(ev.data);
    if (ack.op === "estop" && !ack.ok) banner(`The safety path could not stop the robot: ${ack.error}. Use the hardware e-stop.`);
  };
  ws.onclose = () => {
    app.safety = null;
    if (app.token) setTimeout(connectSafety, 1000);
  };
}

setInterval(() => {
  const busy = app.motion > 0 || (app.robot && app.robot.busy);
  if (busy && app.token && app.user && app.user.role === "operator") heartbeat();
}, HEARTBEAT_MS);

async function motion(label, path, body) {
  $("#robot-error").textContent = "";
  $("#robot-job").textContent = `${label}: starting`;
  $("#robot-progress").value = 0;
  app.motion += 1;
  try {
    heartbeat();
    const started = await api("POST", path, body);
    const job = await waitJob(started.id, (j) => {
      $("#robot-job").textContent = `${label}: ${j.status} ${j.message || ""}`;
      $("#robot-progress").value = j.progress;
    });
    if (job.status !== "done") throw new Error(job.error || job.status);
    return job.result;
  } catch (err) {
    $("#robot-error").textContent = `${label}: ${err.message}`;
    return null;
  } finally {
    app.motion -= 1;
  }
}

// -- datasets ------------------------------------------------------------------------------------

async function refreshDatasets() {
  const page = await api("GET", "/api/datasets?limit=200");
  $("#dataset-table tbody").innerHTML = page.items
    .map((d) => `<tr><td>${d.id}</td><td>${esc(d.name)}</td><td>${d.kind}</td><td>${d.profile}</td><td>${d.frames}</td><td>${d.has_truth ? "yes" : "no"}</td></tr>`)
    .join("");
  const options = page.items.map((d) => `<option value="${d.id}">${d.id}: ${esc(d.name)}</option>`).join("");
  $("#run-dataset").innerHTML = options;
  $("#field-dataset").innerHTML = page.items.filter((d) => d.has_truth).map((d) => `<option value="${d.id}">${d.id}: ${esc(d.name)}</option>`).join("");
}

$("#twin-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const form = ev.target;
  if (!form.reportValidity()) return;
  const f = new FormData(form);
  const body = { profile: f.get("profile"), seed: +f.get("seed"), frames: +f.get("frames"), scale: +f.get("scale") };
  if (f.get("row_length_m")) body.row_length_m = +f.get("row_length_m");
  const status = $("#twin-status");
  const bar = $("#twin-progress");
  bar.hidden = false;
  bar.value = 0;
  status.textContent = "starting";
  try {
    const started = await api("POST", "/api/datasets/twin", body);
    const job = await waitJob(started.id, (j) => {
      bar.value = j.progress;
      status.textContent = `${j.status} ${j.message || ""}`;
    });
    status.textContent = job.status === "done" ? `dataset ${job.result.dataset_id} ready` : `failed: ${job.error}`;
    await refreshDatasets();
  } catch (err) {
    status.textContent = err.message;
  }
});

$("#ingest-form").addEventListener("submit", async (ev) => {
  // A recording is uploaded as multipart (the file and the non-empty fields), then ingested as
  // a job whose progress is shown like a twin's.
  ev.preventDefault();
  const form = ev.target;
  if (!form.reportValidity()) return;
  const body = new FormData();
  for (const [key, value] of new FormData(form)) if (value !== "") body.append(key, value);
  const status = $("#ingest-status");
  const bar = $("#ingest-progress");
  bar.hidden = false;
  bar.value = 0;
  status.textContent = "uploading";
  try {
    const started = await postForm("/api/datasets/ingest", body);
    const job = await waitJob(started.id, (j) => {
      bar.value = j.progress;
      status.textContent = `${j.status} ${j.message || ""}`;
    });
    if (job.status === "done") {
      const res = job.result;
      const warned = res.warning_count ? `, ${res.warning_count} warning(s): ${res.warnings[0]}` : "";
      status.textContent = `dataset ${res.dataset_id}: ${res.frames} frames, ${res.points.toLocaleString()} points${warned}`;
    } else {
      status.textContent = `failed: ${job.error}`;
    }
    await refreshDatasets();
  } catch (err) {
    status.textContent = err.message;
  }
});

$("#upload-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const status = $("#upload-status");
  status.textContent = "uploading";
  try {
    const body = await postForm("/api/clouds", new FormData(ev.target));
    status.textContent = `cloud ${body.id}: ${body.points.toLocaleString()} points stored`;
  } catch (err) {
    status.textContent = err.message;
  }
});

// -- runs ----------------------------------------------------------------------------------------

async function loadParams() {
  const name = $("#run-pipeline").value;
  const schema = await api("GET", `/api/pipelines/${name}/params`);
  const props = schema.json_schema.properties || {};
  const fields = [];
  for (const [key, spec] of Object.entries(props)) {
    const p = { ...spec, default: schema.defaults[key] }; // the set a run uses unless told
    const type = p.type || (p.anyOf && p.anyOf.find((a) => a.type !== "null")?.type);
    if (!["number", "integer", "boolean"].includes(type)) continue; // nested models keep their defaults
    const title = esc(p.description || p.title || key);
    if (type === "boolean") {
      fields.push(`<label title="${title}">${key} <input type="checkbox" name="${key}" ${p.default ? "checked" : ""}></label>`);
    } else {
      const min = p.minimum ?? p.exclusiveMinimum;
      const max = p.maximum ?? p.exclusiveMaximum;
      const step = type === "integer" ? "1" : "any";
      fields.push(`<label title="${title}">${key} <input type="number" name="${key}" step="${step}" ${min !== undefined ? `min="${min}"` : ""} ${max !== undefined ? `max="${max}"` : ""} value="${p.default ?? ""}" data-default="${p.default ?? ""}"></label>`);
    }
  }
  $("#param-fields").innerHTML = fields.join("") || '<span class="muted">no simple parameters</span>';
}

function changedParams() {
  const params = {};
  for (const input of $("#param-fields").querySelectorAll("input")) {
    if (input.type === "checkbox") {
      if (input.checked !== input.defaultChecked) params[input.name] = input.checked;
    } else if (input.value !== input.dataset.default && input.value !== "") {
      params[input.name] = Number(input.value);
    }
  }
  return params;
}

$("#run-pipeline").addEventListener("change", () => loadParams().catch((e) => ($("#run-error").textContent = e.message)));

$("#run-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  if (!ev.target.reportValidity()) return; // the model's bounds, before anything is sent
  $("#run-error").textContent = "";
  $("#run-status").textContent = "starting";
  $("#run-progress").value = 0;
  const body = { dataset_id: +$("#run-dataset").value, pipeline: $("#run-pipeline").value, params: changedParams() };
  // A study's best set (the full parameter set) under the fields changed by hand.
  if (app.tuned && app.tuned.pipeline === body.pipeline) body.params = { ...app.tuned.params, ...body.params };
  try {
    const started = await api("POST", "/api/runs", body);
    app.run = started.id;
    $("#run-cancel").disabled = false;
    const job = await waitJob(started.id, (j) => {
      if (!ENDED.has(j.status)) $("#run-status").textContent = j.status;
      $("#run-progress").value = j.progress;
      $("#run-message").textContent = j.message || "";
    });
    $("#run-cancel").disabled = true;
    if (job.status === "failed") $("#run-error").textContent = job.error;
    await showRun(started.id);
    await refreshRuns();
    if (job.status === "done") await show3d(started.id);
    $("#run-status").textContent = job.status; // last: the run's results are on the page
  } catch (err) {
    $("#run-error").textContent = err.message;
  }
});

$("#run-cancel").addEventListener("click", () => {
  if (app.run) api("POST", `/api/jobs/${app.run}/cancel`).catch((e) => ($("#run-error").textContent = e.message));
});

async function showRun(id) {
  const run = await api("GET", `/api/runs/${id}`);
  const r = run.result || { stalks: [], grasp_points: [] };
  const rows = [];
  r.stalks.forEach((s, k) => {
    const mid = s.base.map((v, i) => ((v + s.top[i]) / 2).toFixed(3)).join(", ");
    rows.push(`<tr data-at="${mid}" title="click: focus the 3-D view here"><td>${k}</td><td>stalk</td><td>${mid}</td><td>${s.radius ? (1000 * s.radius).toFixed(1) : "-"}</td><td>-</td><td><button class="labeller-only" data-testid="detection-accept" data-run="${id}" data-k="${k}" data-do="accept">Accept as label</button> <button class="labeller-only" data-run="${id}" data-k="${k}" data-do="reject">Reject</button> <button class="operator-only" data-run="${id}" data-k="${k}" data-do="measure">Measure</button></td></tr>`);
  });
  r.grasp_points.forEach((g, k) => {
    rows.push(`<tr data-at="${g.position.join(",")}" title="click: focus the 3-D view here"><td>${k}</td><td>grasp point</td><td>${g.position.map((v) => v.toFixed(3)).join(", ")}</td><td>-</td><td data-testid="grasp-confidence">${g.confidence == null ? "-" : g.confidence.toFixed(2)}</td><td></td></tr>`);
  });
  $("#detection-table tbody").innerHTML = rows.join("");
  $("#detections-count").textContent = String(r.stalks.length + r.grasp_points.length);
  const mcap = $("#run-mcap");
  mcap.hidden = !run.result;
  mcap.dataset.run = String(id);
  for (const el of document.querySelectorAll("#detection-table .labeller-only")) el.hidden = RANK[app.user.role] < RANK.labeller;
  for (const el of document.querySelectorAll("#detection-table .operator-only")) el.hidden = RANK[app.user.role] < RANK.operator;
}

$("#detection-table").addEventListener("click", async (ev) => {
  const b = ev.target.closest("button[data-k]");
  const row = ev.target.closest("tr[data-at]");
  if (!b && row) {
    // focus the 3-D view on it
    api("POST", "/api/viewer/focus", { point: row.dataset.at.split(",").map(Number) }).catch((e) => ($("#run-error").textContent = e.message));
    return;
  }
  if (!b) return;
  try {
    // measuring a stalk accepts it first: the reading then belongs to its label
    const verb = b.dataset.do === "reject" ? "reject" : "accept";
    const label = await api("POST", `/api/runs/${b.dataset.run}/detections/${b.dataset.k}/${verb}`);
    const cell = b.parentElement;
    cell.textContent = `label ${label.id} (${label.status})`;
    if (b.dataset.do === "measure") await measure({ label_id: label.id });
  } catch (err) {
    $("#run-error").textContent = err.message;
  }
});

$("#run-mcap").addEventListener("click", (ev) => {
  const id = ev.target.dataset.run;
  $("#run-error").textContent = "";
  download(`/api/runs/${id}/mcap`, `run-${id}.mcap`).catch((e) => ($("#run-error").textContent = `MCAP export: ${e.message}`));
});

$("#readings-csv").addEventListener("click", () => {
  $("#export-error").textContent = "";
  download("/api/readings/export.csv", "readings.csv").catch((e) => ($("#export-error").textContent = e.message));
});

$("#readings-brapi").addEventListener("click", () => {
  $("#export-error").textContent = "";
  download("/api/export/brapi", "stalkbot-brapi-v2.1.json").catch((e) => ($("#export-error").textContent = e.message));
});

async function refreshRuns() {
  const page = await api("GET", "/api/runs?limit=50");
  $("#review-run").innerHTML = page.items
    .filter((r) => r.status === "done")
    .map((r) => `<option value="${r.id}">run ${r.id} (${r.pipeline})</option>`)
    .join("");
  $("#measure-run").innerHTML = page.items
    .filter((r) => r.pipeline === "grasp" && r.status === "done")
    .map((r) => `<option value="${r.id}">run ${r.id} (${r.result ? r.result.grasp_points.length : 0} grasp points)</option>`)
    .join("");
}

// -- the 3-D view (viser's own client, embedded) -------------------------------------------------

async function show3d(runId) {
  try {
    const shown = await api("POST", "/api/viewer/show", { run_id: runId });
    const drawn = shown.points_shown < shown.points ? ` (${shown.points_shown.toLocaleString()} drawn)` : "";
    $("#view-shown").textContent = `Run ${shown.run_id}: ${shown.points.toLocaleString()} points${drawn}, ${shown.nodes.length - 1} detections and labels.`;
  } catch (err) {
    $("#view-shown").textContent = `The 3-D view could not show run ${runId}: ${err.message}`;
  }
}

async function openViewer(frame = $("#viewer")) {
  if (frame.src) return;
  try {
    const where = await api("GET", "/api/viewer");
    frame.src = where.url;
    // on the console's own site the view runs in this page's process: say so, it can slow it
    $("#view-note").textContent = where.isolated ? "" : where.note;
  } catch (err) {
    $("#view-shown").textContent = err.message;
  }
}

// -- labelling ground truth ----------------------------------------------------------------------

const labelling = { base: null, top: null, undo: [] };
const fmt = (v) => v.map((x) => x.toFixed(3)).join(", ");

async function refreshLabelClouds() {
  const [clouds, labels] = await Promise.all([api("GET", "/api/clouds?limit=1000"), api("GET", "/api/labels?limit=1000")]);
  const per = {};
  for (const l of labels.items) {
    per[l.cloud_id] = per[l.cloud_id] || { n: 0, proposed: 0 };
    per[l.cloud_id].n += 1;
    if (l.status === "proposed") per[l.cloud_id].proposed += 1;
  }
  const state = (c) => (!per[c.id] ? "not started" : per[c.id].proposed ? `${per[c.id].proposed} to review` : "done");
  const current = $("#label-cloud").value;
  $("#label-cloud").innerHTML = clouds.items.map((c) => `<option value="${c.id}">${c.id}: ${esc(c.name)} (${state(c)})</option>`).join("");
  if (current) $("#label-cloud").value = current;
  const done = clouds.items.filter((c) => state(c) === "done").length;
  $("#label-clouds-done").textContent = `${done} of ${clouds.total} clouds done`;
}

async function refreshLabels() {
  const cloud = +$("#label-cloud").value;
  if (!cloud) return;
  const page = await api("GET", `/api/labels?cloud_id=${cloud}&limit=1000`);
  const canEdit = RANK[app.user.role] >= RANK.labeller;
  $("#label-table tbody").innerHTML = page.items.map((l) => `<tr><td>${l.id}</td><td>${l.status}</td><td>${fmt(l.base)}</td><td>${fmt(l.top)}</td><td>${(1000 * l.radius).toFixed(1)}</td><td>${canEdit ? `<button data-label="${l.id}" data-do="accepted">Accept</button> <button data-label="${l.id}" data-do="rejected">Reject</button> <button data-label="${l.id}" data-do="delete">Delete</button>` : ""}</td></tr>`).join("");
  labelling.items = Object.fromEntries(page.items.map((l) => [l.id, l]));
}

async function labelsChanged() {
  await Promise.all([refreshLabels(), refreshLabelClouds()]);
  await api("POST", "/api/viewer/show", { cloud_id: +$("#label-cloud").value }).catch(() => {});
}

async function fromPick(end) {
  $("#label-error").textContent = "";
  try {
    const pick = await api("GET", "/api/viewer/pick");
    labelling[end] = pick.point;
    $(`#label-${end}`).textContent = fmt(pick.point);
  } catch (err) {
    $("#label-error").textContent = err.message;
  }
}

async function labelDo(fn, undo) {
  $("#label-error").textContent = "";
  try {
    await fn();
    if (undo) labelling.undo.push(undo);
    await labelsChanged();
  } catch (err) {
    $("#label-error").textContent = err.message;
  }
}

function saveLabel() {
  if (!labelling.base || !labelling.top) {
    $("#label-error").textContent = "pick the base (B) and the top (T) first";
    return;
  }
  const body = { cloud_id: +$("#label-cloud").value, base: labelling.base, top: labelling.top, radius: +$("#label-radius").value / 1000 };
  const undo = {};
  labelDo(async () => {
    const label = await api("POST", "/api/labels", body);
    undo.apply = () => api("DELETE", `/api/labels/${label.id}`);
  }, undo);
  labelling.base = labelling.top = null;
  $("#label-base").textContent = $("#label-top").textContent = "-";
}

function undoLast() {
  const last = labelling.undo.pop();
  if (!last) {
    $("#label-error").textContent = "nothing to undo";
    return;
  }
  labelDo(last.apply, null);
}

// A click in the 3-D view gives keyboard focus to its frame (another origin), so picks are
// taken as they come: the first is the base, the next the top.
setInterval(async () => {
  if ($("#labels").hidden || !app.token) return;
  let pick;
  try {
    pick = await api("GET", "/api/viewer/pick");
  } catch (err) {
    return; // none yet
  }
  refreshMoved();
  const key = pick.point.join(",");
  if (key === labelling.lastPick) return;
  labelling.lastPick = key;
  const end = labelling.base && !labelling.top ? "top" : "base";
  if (end === "base") labelling.top = null, ($("#label-top").textContent = "-");
  labelling[end] = pick.point;
  $(`#label-${end}`).textContent = fmt(pick.point);
}, 300);

async function refreshMoved() {
  const moved = await api("GET", "/api/viewer/moved").catch(() => []);
  labelling.moved = moved;
  const b = $("#label-save-moved");
  b.hidden = !moved.length || RANK[app.user.role] < RANK.labeller;
  b.textContent = `Save moved ends (${moved.length})`;
}

$("#label-save-moved").addEventListener("click", () => {
  const moved = labelling.moved || [];
  const before = moved.map((m) => labelling.items[m.label_id]).filter(Boolean);
  labelDo(
    async () => {
      for (const m of moved) {
        const body = {};
        if (m.base) body.base = m.base;
        if (m.top) body.top = m.top;
        await api("PATCH", `/api/labels/${m.label_id}`, body);
      }
    },
    { apply: async () => { for (const l of before) await api("PATCH", `/api/labels/${l.id}`, { base: l.base, top: l.top }); } },
  );
});

$("#label-table").addEventListener("click", (ev) => {
  const b = ev.target.closest("button[data-label]");
  if (!b) return;
  const before = labelling.items[b.dataset.label];
  if (b.dataset.do === "delete") {
    const again = { cloud_id: before.cloud_id, base: before.base, top: before.top, radius: before.radius, status: before.status };
    labelDo(() => api("DELETE", `/api/labels/${before.id}`), { apply: () => api("POST", "/api/labels", again) });
  } else {
    labelDo(() => api("PATCH", `/api/labels/${before.id}`, { status: b.dataset.do }), { apply: () => api("PATCH", `/api/labels/${before.id}`, { status: before.status }) });
  }
});

$("#label-cloud").addEventListener("change", () => refreshLabels().catch((e) => ($("#label-error").textContent = e.message)));
$("#label-show").addEventListener("click", () => labelsChanged());
$("#label-set-base").addEventListener("click", () => fromPick("base"));
$("#label-set-top").addEventListener("click", () => fromPick("top"));
$("#label-save").addEventListener("click", saveLabel);
$("#label-undo").addEventListener("click", undoLast);
$("#label-radius").addEventListener("input", () => ($("#label-radius-mm").textContent = `${(+$("#label-radius").value).toFixed(1)} mm`));

document.addEventListener("keydown", (ev) => {
  const typing = ["INPUT", "SELECT", "TEXTAREA"].includes(document.activeElement?.tagName);
  if (typing || $("#labels").hidden || ev.ctrlKey || ev.metaKey || ev.altKey) return;
  const keys = { b: () => fromPick("base"), t: () => fromPick("top"), s: saveLabel, z: undoLast };
  const fn = keys[ev.key.toLowerCase()];
  if (fn) {
    ev.preventDefault();
    fn();
  }
});

// -- the robot panel -----------------------------------------------------------------------------

$("#estop").addEventListener("click", estop);
$("#estop-reset").addEventListener("click", () => api("POST", "/api/robot/reset").catch((e) => banner(e.message)));

$("#field-set").addEventListener("click", async () => {
  $("#robot-error").textContent = "";
  try {
    await api("POST", "/api/robot/field", { dataset_id: +$("#field-dataset").value, x: +$("#move-x").value });
  } catch (err) {
    $("#robot-error").textContent = err.message;
  }
});
$("#move").addEventListener("click", () => motion("move", "/api/robot/move", { x: +$("#move-x").value }));
for (const b of document.querySelectorAll("button.jog")) {
  b.addEventListener("click", () => motion("jog", "/api/robot/jog", { joint: +$("#jog-joint").value, delta: +b.dataset.delta }));
}
$("#capture").addEventListener("click", async () => {
  const result = await motion("capture", "/api/robot/capture", { scale: 0.25 });
  if (result) await refreshDatasets();
});
// The penetrometer routine on a target (a grasp point or a label); the reading, its trace.
async function measure(body) {
  const result = await motion("measure", "/api/robot/measure", body);
  if (!result) return;
  showReading(result);
  await refreshReadings();
  const r = await api("GET", `/api/readings/${result.reading_id}`);
  $("#trace-title").textContent = `reading ${r.id}`;
  drawTrace(r.trace_t_s, r.force_trace_n);
}

$("#measure").addEventListener("click", () => measure({ run_id: +$("#measure-run").value, grasp_index: +$("#measure-index").value }));
$("#measure-label-go").addEventListener("click", () => measure({ label_id: +$("#measure-label").value }));

function showReading(r) {
  const d = r.diameter_m ? `${(1000 * r.diameter_m).toFixed(1)} mm` : "no diameter";
  const f = r.peak_force_n !== undefined ? r.peak_force_n : r.force_n;
  $("#reading-latest").textContent = `reading ${r.reading_id ?? r.id}: ${r.outcome || r.source}, ${f ? f.toFixed(1) : "-"} N, ${d}${r.reason ? ` (${r.reason})` : ""}`;
}

// -- readings ------------------------------------------------------------------------------------

async function refreshReadings() {
  const page = await api("GET", "/api/readings?limit=1");
  const last = Math.max(0, page.total - 50);
  const recent = await api("GET", `/api/readings?limit=50&offset=${last}`);
  $("#reading-table tbody").innerHTML = recent.items
    .reverse()
    .map((r) => `<tr data-reading="${r.id}"><td>${r.id}</td><td>${r.source}</td><td>${r.plot_id ?? "-"}</td><td>${r.label_id ?? "-"}</td><td>${r.force_n?.toFixed(1) ?? "-"}</td><td>${r.diameter_m ? (1000 * r.diameter_m).toFixed(1) : "-"}</td><td>${r.outcome ?? "-"}</td><td>${esc(r.taken_by)}</td><td>${r.taken_at}</td></tr>`)
    .join("");
}

$("#reading-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  if (!ev.target.reportValidity()) return;
  const f = new FormData(ev.target);
  const body = { plot_id: +f.get("plot_id"), force_n: +f.get("force_n"), source: "manual", request_id: crypto.randomUUID() };
  if (f.get("diameter_mm")) body.diameter_m = +f.get("diameter_mm") / 1000;
  try {
    await api("POST", "/api/readings", body);
    $("#reading-error").textContent = "";
    await refreshReadings();
  } catch (err) {
    $("#reading-error").textContent = err.message;
  }
});

// -- plots (SVG, drawn here: no plotting library to load) --------------------------------------

function axes(xs, ys) {
  const [x0, x1] = [Math.min(...xs), Math.max(...xs)];
  const [y0, y1] = [Math.min(0, ...ys), Math.max(...ys)];
  const sx = (x) => 40 + (350 * (x - x0)) / (x1 - x0 || 1);
  const sy = (y) => 180 - (165 * (y - y0)) / (y1 - y0 || 1);
  const frame = `<line x1="40" y1="180" x2="390" y2="180" stroke="#888"/><line x1="40" y1="15" x2="40" y2="180" stroke="#888"/>` +
    `<text x="40" y="195">${x0.toFixed(2)}</text><text x="360" y="195">${x1.toFixed(2)}</text>` +
    `<text x="2" y="20">${y1.toFixed(1)}</text><text x="2" y="180">${y0.toFixed(1)}</text>`;
  return { sx, sy, frame };
}

function drawTrace(t, f) {
  const svg = $("#trace");
  if (!t || !t.length) {
    svg.innerHTML = '<text x="120" y="100">no force trace (a manual reading)</text>';
    return;
  }
  const { sx, sy, frame } = axes(t, f);
  const line = t.map((ti, i) => `${sx(ti).toFixed(1)},${sy(f[i]).toFixed(1)}`).join(" ");
  svg.innerHTML = `${frame}<polyline fill="none" stroke="#c00" stroke-width="1.5" points="${line}"/><text x="300" y="30">N against s</text>`;
}

function drawHistogram(values) {
  const svg = $("#diff-hist");
  if (!values.length) {
    svg.innerHTML = "";
    return;
  }
  const lo = Math.min(...values);
  const hi = Math.max(...values);
  const bins = 10;
  const width = (hi - lo || 1) / bins;
  const counts = new Array(bins).fill(0);
  for (const v of values) counts[Math.min(bins - 1, Math.floor((v - lo) / width))] += 1;
  const edges = counts.map((_, i) => lo + i * width);
  const { sx, sy, frame } = axes([lo, hi], counts);
  const bars = counts.map((c, i) => `<rect x="${sx(edges[i]).toFixed(1)}" y="${sy(c).toFixed(1)}" width="${(sx(edges[i] + width) - sx(edges[i]) - 1).toFixed(1)}" height="${(180 - sy(c)).toFixed(1)}" fill="#1d3b2a"/>`).join("");
  svg.innerHTML = `${frame}${bars}<text x="200" y="30">automated - manual (N)</text>`;
}

$("#reading-table").addEventListener("click", async (ev) => {
  const row = ev.target.closest("tr[data-reading]");
  if (!row) return;
  const r = await api("GET", `/api/readings/${row.dataset.reading}`);
  $("#trace-title").textContent = `reading ${r.id}`;
  drawTrace(r.trace_t_s, r.force_trace_n);
});

async function refreshTost() {
  try {
    const t = await api("GET", "/api/review/penetrometer");
    const res = t.result;
    $("#tost").textContent = `${t.stalks} stalks, ${t.automated} automated and ${t.manual} manual readings (mean manual ${t.mean_manual_n.toFixed(1)} N): ` +
      `${t.equivalent ? "equivalent" : "not shown equivalent"} (${Object.entries(res).filter(([, v]) => typeof v === "number").map(([k, v]) => `${k} ${v.toPrecision(3)}`).join(", ")})`;
    drawHistogram(t.differences_n);
  } catch (err) {
    $("#tost").textContent = err.message;
    drawHistogram([]);
  }
}
$("#tost-refresh").addEventListener("click", refreshTost);

$("#review-go").addEventListener("click", async () => {
  try {
    const r = await api("GET", `/api/review/runs/${$("#review-run").value}`);
    const sc = r.stalks.scores;
    const rows = [["accepted labels", r.labels], ["detections", r.detections], ["true positives", sc.tp], ["false positives", sc.fp], ["missed (false negatives)", sc.fn], ["precision", sc.precision], ["recall", sc.recall], ["F1", sc.f1]];
    $("#review-kv").innerHTML = rows.map(([k, v]) => `<tr><th>${k}</th><td>${typeof v === "number" && !Number.isInteger(v) ? v.toFixed(3) : v}</td></tr>`).join("");
  } catch (err) {
    $("#review-kv").innerHTML = `<tr><td class="error">${esc(err.message)}</td></tr>`;
  }
});

// -- tuning studies (issue 15): score against trial, the best set, the held-out scores --------

async function refreshStudies(select) {
  const page = await api("GET", "/api/studies?limit=50");
  const held = (s) => (s.held_out_after == null ? "" : `, held-out ${s.held_out_after.toFixed(3)}`);
  $("#study-pick").innerHTML = page.items.map((s) => `<option value="${s.id}">study ${s.id}: ${esc(s.pipeline)}, ${esc(s.status)}${held(s)}</option>`).join("");
  if (select) $("#study-pick").value = String(select);
}

function drawStudy(trials) {
  const svg = $("#study-plot");
  const done = trials.filter((t) => t.score != null);
  if (!done.length) {
    svg.innerHTML = '<text x="130" y="100">no finished trial yet</text>';
    return;
  }
  const xs = done.map((t) => t.number);
  const { sx, sy, frame } = axes([0, Math.max(1, ...xs)], [1, ...done.map((t) => t.score)]);
  let best = -Infinity;
  const line = done.map((t) => { best = Math.max(best, t.score); return `${sx(t.number).toFixed(1)},${sy(best).toFixed(1)}`; }).join(" ");
  const dots = done.map((t) => `<circle cx="${sx(t.number).toFixed(1)}" cy="${sy(t.score).toFixed(1)}" r="3" fill="#1d3b2a"><title>trial ${t.number}: ${t.score.toFixed(3)}</title></circle>`).join("");
  svg.innerHTML = `${frame}<polyline fill="none" stroke="#c00" stroke-width="1.5" points="${line}"/>${dots}<text x="230" y="30">score against trial (red: best so far)</text>`;
}

async function showStudy(id) {
  if (!id) return;
  const st = await api("GET", `/api/studies/${id}`);
  drawStudy(st.trial_log);
  const fmt = (v) => (v == null ? "-" : v.toFixed(3));
  const before = Object.entries(st.held_out_before || {}).map(([k, v]) => `${esc(k)} ${fmt(v)}`).join(", ");
  $("#study-info").textContent = st.status === "done"
    ? `${st.pipeline}, ${st.metric}: ${st.trial_log.length} trials; held-out clouds ${(st.held_out_cloud_ids || []).join(", ")} before: ${before}; after: ${fmt(st.held_out_after)}`
    : `${st.status} ${Math.round(100 * st.progress)} % ${st.message || ""} ${st.error || ""}`;
  const values = (st.best && st.best.values) || {};
  $("#study-best").innerHTML = Object.entries(values).map(([k, v]) => `<tr><th>${esc(k)}</th><td>${typeof v === "number" && !Number.isInteger(v) ? v.toPrecision(4) : esc(v)}</td></tr>`).join("");
  if (!ENDED.has(st.status)) setTimeout(() => { if ($("#study-pick").value === String(id)) showStudy(id).catch(() => {}); }, 2000);
}

$("#study-show").addEventListener("click", () => showStudy($("#study-pick").value).catch((e) => ($("#study-info").textContent = e.message)));

$("#tune-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  if (!ev.target.reportValidity()) return;
  const f = new FormData(ev.target);
  const body = { pipeline: f.get("pipeline"), trials: Number(f.get("trials")), metric: f.get("metric") || null, preset: f.get("preset") || null };
  try {
    const started = await api("POST", "/api/studies", body);
    await refreshStudies(started.id);
    await showStudy(started.id);
  } catch (err) {
    $("#study-info").textContent = err.message;
  }
});

$("#study-use").addEventListener("click", async () => {
  try {
    const best = await api("GET", `/api/studies/${$("#study-pick").value}/best`);
    app.tuned = { pipeline: best.pipeline, params: best.params };
    $("#run-pipeline").value = best.pipeline;
    await loadParams();
    $("#run-tuned-name").textContent = `study ${best.id} (score ${best.score.toFixed(3)})`;
    $("#run-tuned").hidden = false;
    $("#study-info").textContent = `the Run page's next ${best.pipeline} run takes study ${best.id}'s best set`;
  } catch (err) {
    $("#study-info").textContent = err.message;
  }
});

$("#run-tuned-clear").addEventListener("click", () => {
  app.tuned = null;
  $("#run-tuned").hidden = true;
});

// -- row maps (issue 15): a row's stalks from its datasets, as a job; the plot is fetched with
// the token (an <img> cannot send it) and shown from a blob URL ---------------------------------

async function refreshMaps(select) {
  const [maps, datasets] = await Promise.all([api("GET", "/api/jobs?kind=map&limit=50"), api("GET", "/api/datasets?limit=200")]);
  const stalks = (j) => (j.result && j.result.summary ? `, ${j.result.summary.stalks} stalks` : "");
  $("#rowmap-pick").innerHTML = maps.items.map((j) => `<option value="${j.id}">map ${j.id}: ${esc(j.status)}${stalks(j)}</option>`).join("");
  if (select) $("#rowmap-pick").value = String(select);
  const picked = new Set([...$("#rowmap-datasets").selectedOptions].map((o) => o.value));
  $("#rowmap-datasets").innerHTML = datasets.items
    .map((d) => `<option value="${d.id}"${picked.has(String(d.id)) ? " selected" : ""}>${d.id}: ${esc(d.name)} (${d.frames} frames)</option>`)
    .join("");
}

async function showMap(id) {
  if (!id) return;
  const m = await api("GET", `/api/maps/${id}`);
  const img = $("#rowmap-plot");
  if (m.status !== "done") {
    $("#rowmap-status").textContent = `map ${id} ${m.status}${m.error ? `: ${m.error}` : ""}`;
    img.hidden = true;
    $("#rowmap-kv").innerHTML = "";
    return;
  }
  const s = m.summary;
  const rows = [["datasets", m.dataset_ids.join(", ")], ["row covered (m)", s.length_m], ["stalks", s.stalks], ["stalks per metre", s.stalks_per_metre],
    ["mean diameter (mm)", s.mean_diameter_mm ?? "-"], ["gaps", s.gaps ? `${s.gaps} (longest ${s.longest_gap_m} m)` : "none"]];
  $("#rowmap-kv").innerHTML = rows.map(([k, v]) => `<tr><th>${k}</th><td>${esc(v)}</td></tr>`).join("");
  const plot = await fetchAuthed(`/api/maps/${id}/plot.png`).catch((e) => { throw new Error(`map ${id}: its plot: ${e.message}`); });
  if (img.src.startsWith("blob:")) URL.revokeObjectURL(img.src);
  img.src = URL.createObjectURL(await plot.blob());
  img.hidden = false;
  $("#rowmap-status").textContent = `map ${id}`;
}

$("#rowmap-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const status = $("#rowmap-status");
  const bar = $("#rowmap-progress");
  const ids = [...$("#rowmap-datasets").selectedOptions].map((o) => +o.value).sort((a, b) => a - b);
  if (!ids.length) {
    status.textContent = "pick the row's datasets first";
    return;
  }
  bar.hidden = false;
  bar.value = 0;
  status.textContent = "starting";
  try {
    const started = await api("POST", "/api/maps", { dataset_ids: ids });
    await waitJob(started.id, (j) => {
      bar.value = j.progress;
      status.textContent = `${j.status} ${j.message || ""}`;
    });
    await refreshMaps(started.id);
    await showMap(started.id);
  } catch (err) {
    status.textContent = err.message;
  } finally {
    bar.hidden = true;
  }
});

$("#rowmap-show").addEventListener("click", () => showMap($("#rowmap-pick").value).catch((e) => ($("#rowmap-status").textContent = e.message)));

$("#rowmap-csv").addEventListener("click", () => {
  const id = $("#rowmap-pick").value;
  if (id) download(`/api/maps/${id}/map.csv`, `map-${id}.csv`).catch((e) => ($("#rowmap-status").textContent = e.message));
});

$("button.tab[data-tab=readings]").addEventListener("click", () => refreshMaps().catch((e) => ($("#rowmap-status").textContent = e.message)));

$("#import-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const data = new FormData(ev.target);
  try {
    const report = await postForm("/api/readings/import", data);
    $("#import-report").textContent = `${report.taken} taken; ` + (report.refused.map((x) => `line ${x.line}: ${x.reason}`).join("; ") || "none refused");
    await refreshReadings();
  } catch (err) {
    $("#import-report").textContent = err.message;
  }
});

// -- tabs and start ------------------------------------------------------------------------------

for (const tab of document.querySelectorAll("button.tab")) {
  tab.addEventListener("click", () => {
    for (const t of document.querySelectorAll("button.tab")) t.classList.toggle("active", t === tab);
    for (const p of document.querySelectorAll("section.panel")) p.hidden = p.id !== tab.dataset.tab;
    if (tab.dataset.tab === "view") openViewer();
    if (tab.dataset.tab === "readings") { refreshTost(); refreshStudies().catch((e) => ($("#study-info").textContent = e.message)); }
    if (tab.dataset.tab === "labels") {
      openViewer($("#label-viewer"));
      refreshLabelClouds().then(refreshLabels).catch((e) => banner(e.message));
    }
  });
}

function esc(s) {
  return String(s ?? "").replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" })[c]);
}

async function refreshAll() {
  await Promise.all([refreshDatasets(), refreshRuns(), refreshReadings(), loadParams()]).catch((e) => banner(e.message));
}

$("#login-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  login($("#login-token").value.trim());
});

(async function start() {
  const url = new URL(location.href);
  const fromUrl = url.searchParams.get("token");
  if (fromUrl) {
    url.searchParams.delete("token"); // out of the address bar and the history
    history.replaceState(null, "", url.pathname + url.search);
  }
  const token = fromUrl || sessionStorage.getItem("stalkbot-token");
  if (!token || !(await login(token))) showLogin();
})();
