// The goalreach dashboard: a live view of one robot from the mission service's API, and its operator buttons.
//
// Data: the WebSocket /api/v1/telemetry/ws pushes a frame (pose, reference, command, measured speeds,
// wheels, supervisor state) 20 times a wall second whatever the robot clock does; the tables are re-read from
// the REST API whenever a frame's events_version changes. Nothing is fetched from anywhere else.
// The WebSocket needs the API token: the page trades it for a one-time ticket (POST /telemetry/ticket),
// since a browser cannot send an Authorization header on a WebSocket and the token must stay out of URLs.
// Without a (right) token the page stays a read-only view: it polls GET /telemetry (reads need no token).
//
// Modules: api.js (requests, helpers), map.js (Leaflet map), editor.js (mission editor), plots.js (uPlot
// charts), alerts.js (health panel, alarms), replay.js (a recorded mission played back). This file holds the
// page's state, the live stream, the tables and the operator buttons, and wires the rest together.

import { $, API, api, apiToken, cell, fmt, h, isMissingEndpoint, pt, robotBase, session, setStatus } from "./api.js";
import { Alarms, renderHealth } from "./alerts.js";
import { MissionEditor, loadLimits } from "./editor.js";
import { MissionMap } from "./map.js";
import { Plots } from "./plots.js";
import { Replay } from "./replay.js";

const TRAIL_STEP_M = 0.02;
// The live trail the page keeps: beyond it the oldest points go, a block at a time (the map redraws it whole
// then, and appends points otherwise).
const MAX_TRAIL_POINTS = 20000;
const TRAIL_DROP_POINTS = 2000;
// A mode the supervisor held for a single frame (a brake at rest lasts 50 ms of robot time, less in
// lockstep) stays on the badge at least this long, so an operator sees every mode the robot went through.
const MIN_MODE_SHOW_MS = 800;
const ROBOTS_POLL_MS = 2000;
// The other robots of a fleet whose supervisor the alarm list polls (the followed one streams).
const MAX_POLLED_ROBOTS = 16;
const ENDED = ["completed", "cancelled", "rejected", "failed"];

// The paper's field sequences (Tables of section 4); safe site (0, 0).
const SEQUENCES = {
  asphalt: { name: "asphalt", goals: [[-3, 6], [3, 9], [-3, 12], [3, 15], [-3, 18]] },
  soft: { name: "soft soil", goals: [[3, 3], [-3, 6], [3, 9], [-3, 12], [3, 15], [-3, 18]] },
};
// The demo's pose fault: a 0.5 m jump for 0.25 s.
const PAPER_FAULT = { kind: "pose_jump", magnitude: 0.5, duration_s: 0.25 };

// What each supervisor reason code means (shared/messages.py Reason; a test checks that every code is here).
const REASON_TEXT = {
  idle: "no mission yet",
  mission_loaded: "mission loaded, driving to its first goal",
  mission_goal_rejected: "the supervisor refused the mission",
  acknowledge_rejected: "acknowledge refused (nothing to acknowledge, or the robot still moves)",
  cancel_rejected: "cancel refused",
  restored: "the supervisor restarted and restored its latched state",
  pose_jump: "localization fault: the pose jumped",
  heading_jump: "localization fault: the heading jumped",
  pose_frozen: "localization fault: the pose froze while moving",
  pose_lost: "localization fault: no valid pose",
  tracking_lost: "localization fault: tracking lost",
  localization_reset: "localization restarted in a new frame: holding",
  correction_too_large: "the localization announced a correction above the bound",
  localization_corrected: "announced localization correction accepted; segment re-planned",
  robot_restart: "the robot restarted: holding",
  supervisor_restart: "the supervisor restarted during a mission: holding",
  internal_error: "the supervisor caught an internal error",
  process_lost: "a required service is gone",
  reference_stale: "the planner's reference stopped",
  safety_boundary: "the safety circle's boundary was reached",
  rho_warn: "close to the safety boundary: slowing down",
  rho_ok: "back inside the safety circle",
  goal_timeout: "the goal was not reached within its time budget",
  braked_to_rest: "braked to rest; returning to the safe site",
  holding: "braked to rest; waiting for an acknowledge",
  safe_return_retry: "came to rest outside the safe site: approaching again",
  safe_return_failed: "the safe site could not be reached: holding for an operator",
  safe_site_reached: "at the safe site; acknowledge to resume",
  acknowledged: "acknowledged: resuming",
  cancelled: "mission cancelled",
  mission_complete: "every goal reached",
  operator_hold: "held by the operator (HOLD / E-STOP): acknowledge to release",
};
const reasonText = (code) => REASON_TEXT[code] || "";

function freshState() {
  return {
    trail: [],
    robot: null,
    mission: null,
    missions: [],
    selectedId: null,
    eventsVersion: -1,
    supervisor: null,
    lastTransitionId: null,
    modeQueue: [],
    shownMode: null,
    shownSince: 0,
    history: [],
    fittedFor: null,
  };
}
const state = { ...freshState(), refreshTimer: null };

// The page's parts, made once the page is read (main, below).
let map;
let editor;
let plots;
let alarms;
let replay;

// --- token and actions -------------------------------------------------------------------------

function initToken() {
  const fromHash = new URLSearchParams(location.hash.slice(1)).get("token");
  if (fromHash) {
    localStorage.setItem("goalreach-token", fromHash);
    history.replaceState(null, "", location.pathname + location.search);
  }
  $("token").value = localStorage.getItem("goalreach-token") || "";
  const store = () => localStorage.setItem("goalreach-token", $("token").value.trim());
  $("token").addEventListener("input", store);
  $("token").addEventListener("change", store);
  // A token typed in while the page only polls: open the live stream now rather than at the next retry.
  $("token").addEventListener("change", () => connectSoon(0));
}

async function act(label, fn) {
  try {
    setStatus(`${label}...`);
    const result = await fn();
    setStatus(`${label}: ok${result ? " - " + result : ""}`, "ok");
    scheduleRefresh(0);
  } catch (err) {
    setStatus(`${label}: ${err.message}`, "error");
  }
}

// --- robot selector, health and fleet alarms ---------------------------------------------------

// GET /robots every 2 s: the selector (the robots this service serves), the health panel (every robot on
// the bus), lost services, and the supervisor of the other served robots for the alarm list.
async function refreshRobots() {
  let all;
  try {
    all = (await api("GET", "/robots")).data;
  } catch (_) {
    return;
  }
  renderHealth(all, session.robotId);
  alarms.onRobots(all);
  const robots = all.filter((r) => r.served);
  pollOtherSupervisors(robots);
  if (!session.robotId || !robots.some((r) => r.robot_id === session.robotId)) {
    const fallback = robots.find((r) => r.default) || robots[0];
    if (fallback && fallback.robot_id !== session.robotId) return selectRobot(fallback.robot_id, robots);
  }
  fillRobotSelect(robots);
}

async function pollOtherSupervisors(robots) {
  const others = robots.filter((r) => r.robot_id !== session.robotId).slice(0, MAX_POLLED_ROBOTS);
  await Promise.all(others.map(async (r) => {
    try {
      alarms.onSupervisor(r.robot_id, await api("GET", "/supervisor", undefined, { robotId: r.robot_id }), { polled: true });
    } catch (_) {
      // No supervisor state yet (503): the health panel shows what is missing.
    }
  }));
}

function fillRobotSelect(robots) {
  const sel = $("robot-select");
  const ids = robots.map((r) => r.robot_id);
  if ([...sel.options].map((o) => o.value).join() !== ids.join()) {
    sel.replaceChildren(...robots.map((r) => new Option(`${r.robot_id}${r.healthy ? "" : " (incomplete)"}`, r.robot_id)));
  }
  sel.value = session.robotId || "";
}

// Follow another robot: forget everything shown of the previous one, then read the new one's state.
async function selectRobot(robotId, robots) {
  session.robotId = robotId;
  const url = new URL(location.href);
  url.searchParams.set("robot", robotId);
  history.replaceState(null, "", url.pathname + url.search + url.hash);
  Object.assign(state, freshState());
  alarms.forgetModes(robotId); // streamed from now on, not polled
  if (replay.active) replay.close();
  plots.resetLive();
  if (robots) fillRobotSelect(robots);
  if (stream.ws) stream.ws.close(); // onclose reconnects, to the new robot's stream
  refreshCamera();
  await loadTrail();
  await refreshTables();
}

// --- operator buttons --------------------------------------------------------------------------

function submitSequence(key) {
  const seq = SEQUENCES[key];
  const goals = seq.goals.map(([x, y]) => ({ x, y }));
  const body = { name: seq.name, goals, safe_site: { x: 0, y: 0 } };
  if ($("with-fault").checked) {
    // On arrival at the goal before the last one: the supervisor brakes on the last leg.
    body.faults = [{ ...PAPER_FAULT, trigger: { type: "at_goal", at_goal_index: goals.length - 2 } }];
  }
  return act(`submit ${seq.name}`, async () => {
    const m = await api("POST", "/missions", body);
    state.selectedId = m.id;
    return m.id;
  });
}

const MAGNITUDE_KINDS = ["pose_jump", "heading_jump", "pose_noise", "pose_delay", "pose_correction"];

// The fault of the "Inject a fault" form (FaultCreate), also armed with a drawn mission.
function faultBody() {
  const kind = $("fault-kind").value;
  const body = { kind };
  const mag = $("fault-magnitude").value;
  if (MAGNITUDE_KINDS.includes(kind) && mag !== "") body.magnitude = Number(mag);
  const dur = $("fault-duration").value;
  if (kind !== "clear" && dur !== "" && Number(dur) > 0) body.duration_s = Number(dur);
  if (kind.startsWith("wheel_")) body.wheel = Number($("fault-wheel").value);
  const trig = $("fault-trigger").value;
  if (trig === "at_goal") body.trigger = { type: "at_goal", at_goal_index: Number($("fault-goal").value) };
  else if (trig === "after") body.trigger = { type: "after", after_s: Number($("fault-after").value) };
  else body.trigger = { type: "now" };
  return body;
}

// HOLD / E-STOP: POST /supervisor/hold brakes the robot to rest and latches it (reason operator_hold);
// Acknowledge releases it. Distinct from Cancel, which ends the mission.
async function hold() {
  const body = { code: $("hold-code").value, detail: $("hold-detail").value.trim() };
  try {
    // 202 with the supervisor's state (BRAKE, latched, operator_hold once it has answered).
    const r = await api("POST", "/supervisor/hold", body);
    return r && r.mode ? `${r.mode} (${r.reason})` : "sent";
  } catch (err) {
    if (isMissingEndpoint(err)) throw new Error(`${err.status}: this service has no HOLD yet (POST ${robotBase()}/supervisor/hold)`);
    throw err;
  }
}

function initButtons() {
  $("btn-asphalt").addEventListener("click", () => submitSequence("asphalt"));
  $("btn-soft").addEventListener("click", () => submitSequence("soft"));
  $("btn-fault").addEventListener("click", () =>
    act("inject fault", async () => {
      const f = await api("POST", "/faults", faultBody());
      return `${f.id} (${f.kind})`;
    }),
  );
  $("btn-ack").addEventListener("click", () =>
    act("acknowledge", async () => {
      const r = await api("POST", "/supervisor/acknowledge");
      return `${r.mission_id} ${r.outcome}`;
    }),
  );
  $("btn-cancel").addEventListener("click", () =>
    act("cancel", async () => {
      const live = state.missions.find((m) => !ENDED.includes(m.state));
      if (!live) throw new Error("no mission in progress");
      const r = await api("POST", `/missions/${live.id}/cancel`);
      return `${r.mission_id} ${r.outcome}`;
    }),
  );
  $("btn-hold").addEventListener("click", () => act("hold", hold));
  $("btn-replay").addEventListener("click", () => state.mission && openReplay(state.mission));
  $("draft-from-mission").addEventListener("click", () => {
    if (state.mission) editor.load(state.mission);
  });
  $("map-fit").addEventListener("click", () => fitMap());
  $("plots-pause").addEventListener("click", () => {
    const paused = !plots.paused;
    plots.setPaused(paused);
    $("plots").dataset.paused = String(paused);
    $("plots-pause").textContent = paused ? "Resume" : "Pause";
  });
  const syncFaultForm = () => {
    const kind = $("fault-kind").value;
    $("fault-wheel").disabled = !kind.startsWith("wheel_");
    $("fault-magnitude").disabled = !MAGNITUDE_KINDS.includes(kind);
    $("fault-duration").disabled = kind === "clear";
    $("fault-goal").hidden = $("fault-trigger").value !== "at_goal";
    $("fault-after").hidden = $("fault-trigger").value !== "after";
  };
  $("fault-kind").addEventListener("change", syncFaultForm);
  $("fault-trigger").addEventListener("change", syncFaultForm);
  syncFaultForm();
}

async function openReplay(m) {
  state.selectedId = m.id;
  selectMission();
  await replay.open(m);
}

// --- map ---------------------------------------------------------------------------------------

// Every world point worth seeing: the mission, the safe site, the trail, the robot and the safety circle.
function mapPoints() {
  const pts = [];
  if (state.mission) {
    state.mission.goals.forEach((g) => pts.push([g.x, g.y]));
    pts.push([state.mission.safe_site.x, state.mission.safe_site.y]);
  }
  const step = Math.max(1, Math.floor(state.trail.length / 500));
  for (let i = 0; i < state.trail.length; i += step) pts.push([state.trail[i][1], state.trail[i][2]]);
  if (state.robot) pts.push([state.robot.x, state.robot.y]);
  const c = state.supervisor && state.supervisor.safety_circle;
  if (c) pts.push([c.x - c.r, c.y - c.r], [c.x + c.r, c.y + c.r]);
  return pts;
}

function fitMap() {
  const pts = mapPoints();
  if (pts.length) map.fit(pts);
}

function drawMap() {
  const m = state.mission;
  const sup = state.supervisor;
  const ag = sup && sup.active_goal;
  const live = !replay.active && m && ag && ag.active && !ag.is_safe_site && sup.mission_id === m.id;
  map.setMission(m ? m.goals : null, live ? ag.goal_index : null, m ? m.safe_site : null);
  if (replay.active) return;
  map.setTrail(state.trail);
  map.setRobot(state.robot);
  map.setSafetyCircle(sup && sup.safety_circle);
  // Fit the view once per mission (and once to the robot before any), unless the operator moved it.
  const key = m ? m.id : state.robot ? "robot" : null;
  if (key && key !== state.fittedFor && !map.userMoved) {
    state.fittedFor = key;
    fitMap();
  }
  if ($("map-follow").checked && state.robot) map.follow(state.robot.x, state.robot.y);
}

// --- tables ------------------------------------------------------------------------------------

function renderMissions() {
  const body = $("missions").querySelector("tbody");
  body.replaceChildren();
  for (const m of state.missions) {
    const tr = document.createElement("tr");
    tr.dataset.id = m.id;
    if (m.id === (state.mission && state.mission.id)) tr.className = "selected";
    const actions = document.createElement("td");
    actions.append(h("button", { class: "replay-btn small", title: `replay ${m.id} on the map and the plots`,
      onclick: (ev) => {
        ev.stopPropagation();
        openReplay(m);
      } }, "replay"));
    tr.append(
      cell(m.id),
      cell(m.state, "state", m.state),
      cell(m.reason),
      cell(`${m.goals_reached}/${m.goals.length}`),
      cell(fmt(m.rmse_m, 4)),
      cell(m.created_at.replace("T", " ").slice(0, 19)),
      actions,
    );
    tr.addEventListener("click", () => {
      state.selectedId = m.id;
      selectMission();
    });
    body.appendChild(tr);
  }
}

// The safe site's parking heading in the goals table, in degrees as the editor takes it.
const headingNote = (rad) => (Number.isFinite(rad) ? ` facing ${+((rad * 180) / Math.PI).toFixed(1)}\u00b0` : "");

function renderGoals() {
  const body = $("mission-goals").querySelector("tbody");
  body.replaceChildren();
  const m = state.mission;
  $("selected-mission").textContent = m ? `${m.id} (${m.state})` : "-";
  $("btn-replay").disabled = !m;
  if (!m) return;
  for (const g of [...m.goals, m.safe_site]) {
    const tr = document.createElement("tr");
    tr.append(
      cell(g.index === -1 ? "safe site" : `${g.index}`),
      cell(`(${+g.x.toFixed(3)}, ${+g.y.toFixed(3)})${headingNote(g.heading_rad)}`),
      cell(g.state, "state", g.state),
      cell(pt(g.final)),
      cell(fmt(g.error_m, 4)),
      cell(`${fmt(g.started_s, 1)}..${fmt(g.ended_s, 1)}`),
    );
    body.appendChild(tr);
  }
  const tr = document.createElement("tr");
  tr.append(cell("RMSE"), cell(""), cell(""), cell(""), cell(fmt(m.rmse_m, 4)), cell(""));
  body.appendChild(tr);
}

function selectMission() {
  const live = state.missions.find((m) => !ENDED.includes(m.state));
  state.mission = state.missions.find((m) => m.id === state.selectedId) || live || state.missions[0] || null;
  renderMissions();
  renderGoals();
  drawMap();
}

function renderFaults(faults) {
  const body = $("faults").querySelector("tbody");
  body.replaceChildren();
  for (const f of faults) {
    const trig = f.trigger.type === "at_goal" ? `at goal index ${f.trigger.at_goal_index}` :
      f.trigger.type === "after" ? `after ${f.trigger.after_s} s` : f.trigger.type === "at_time" ? `at ${f.trigger.at_s} s` : "now";
    const reaction = f.supervisor_reaction.map((t) => `${t.to_mode}:${t.reason}`).join(", ") || "-";
    const tr = document.createElement("tr");
    tr.append(
      cell(f.id),
      cell(`${f.kind}${f.wheel !== null ? " w" + f.wheel : ""}${f.magnitude !== null ? " " + f.magnitude : ""}`),
      cell(trig),
      cell(f.state, "state", f.state),
      cell(reaction, "detail"),
    );
    body.appendChild(tr);
  }
}

function renderTransitions(rows) {
  const body = $("transitions").querySelector("tbody");
  body.replaceChildren();
  for (const t of rows) {
    const tr = document.createElement("tr");
    tr.append(cell(fmt(t.stamp_s, 2)), cell(t.from_mode), cell(t.to_mode), cell(t.reason), cell(t.detail, "detail"));
    body.appendChild(tr);
  }
}

let refreshing = false;
async function refreshTables() {
  if (refreshing) return scheduleRefresh(200);
  refreshing = true;
  try {
    const [missions, faults, transitions] = await Promise.all([
      api("GET", "/missions?limit=20"),
      api("GET", "/faults?limit=20"),
      api("GET", "/supervisor/transitions?limit=25"),
    ]);
    state.missions = missions.data;
    selectMission();
    renderFaults(faults.data);
    renderTransitions(transitions.data);
  } catch (err) {
    setStatus(`refresh: ${err.message}`, "error");
  } finally {
    refreshing = false;
  }
}

function scheduleRefresh(delayMs = 250) {
  if (state.refreshTimer !== null) return;
  state.refreshTimer = setTimeout(() => {
    state.refreshTimer = null;
    refreshTables();
  }, delayMs);
}

// --- live frames -------------------------------------------------------------------------------

function queueTransitions(robotId, rows) {
  if (state.lastTransitionId === null) {
    // The page just opened: show the current mode, do not replay history.
    state.lastTransitionId = rows.length ? rows[rows.length - 1].id : 0;
    return;
  }
  for (const t of rows) {
    if (t.id <= state.lastTransitionId) continue;
    state.lastTransitionId = t.id;
    state.modeQueue.push({ mode: t.to_mode, reason: t.reason });
    state.history.push(`${t.to_mode}:${t.reason}`);
    alarms.onTransition(robotId, t);
  }
  // In lockstep many transitions can pass between two frames; keep the newest.
  while (state.modeQueue.length > 8) state.modeQueue.shift();
  while (state.history.length > 8) state.history.shift();
}

function showMode(live) {
  const now = performance.now();
  if (state.shownMode && now - state.shownSince < MIN_MODE_SHOW_MS) return;
  const next = state.modeQueue.shift() || live;
  const shown = state.shownMode;
  if (!shown || next.mode !== shown.mode || next.reason !== shown.reason) {
    state.shownMode = next;
    state.shownSince = now;
    const badge = $("mode-badge");
    if (badge.dataset.mode !== next.mode) scheduleRefresh(0);
    badge.dataset.mode = next.mode;
    badge.textContent = next.mode;
    $("mode-reason").textContent = next.reason;
    $("mode-reason").title = reasonText(next.reason) || "reason of the last transition";
    $("mode-history").textContent = state.history.join(" \u2192 ");
  }
}

function onFrame(f) {
  // A frame of the robot followed before the selector changed (a poll or stream still in flight).
  if (session.robotId && f.robot_id !== session.robotId) return;
  const sup = f.supervisor;
  state.supervisor = sup;
  queueTransitions(f.robot_id, f.recent_transitions || []);
  alarms.onSupervisor(f.robot_id, sup);
  const badge = $("mode-badge");
  badge.dataset.liveMode = sup ? sup.mode : "UNKNOWN";
  showMode(sup ? { mode: sup.mode, reason: sup.reason } : { mode: "UNKNOWN", reason: "-" });
  $("rho").textContent = sup ? fmt(sup.rho) : "-";
  $("E").textContent = sup ? fmt(sup.E) : "-";
  $("O").textContent = sup ? fmt(sup.O) : "-";
  $("latched").hidden = !(sup && sup.latched);
  $("btn-hold").dataset.held = String(Boolean(sup && sup.reason === "operator_hold"));
  $("robot-time").textContent = fmt(f.robot_s, 2);
  $("robot-id").textContent = `robot ${f.robot_id}`;
  if (f.pose) {
    state.robot = f.pose;
    const last = state.trail[state.trail.length - 1];
    if (last && f.pose.stamp_s < last[0] - 1) state.trail = [];
    if (f.pose.valid && (!last || Math.hypot(f.pose.x - last[1], f.pose.y - last[2]) >= TRAIL_STEP_M)) {
      state.trail.push([f.pose.stamp_s, f.pose.x, f.pose.y]);
      if (state.trail.length > MAX_TRAIL_POINTS) state.trail.splice(0, TRAIL_DROP_POINTS);
    }
  }
  plots.pushFrame(f);
  if (f.events_version !== state.eventsVersion) {
    state.eventsVersion = f.events_version;
    scheduleRefresh();
  }
}

// Drawn at 10 Hz (the plots at 5 Hz): enough for a robot that moves centimetres per frame, light on the browser.
let renderTick = 0;
function render() {
  drawMap();
  if (renderTick++ % 2 === 0) plots.redraw();
}

// --- the live stream ---------------------------------------------------------------------------

const POLL_MS = 250;
const stream = { ws: null, retry: null, poll: null };

function setLink(linkState, title) {
  $("link").dataset.state = linkState;
  $("link").title = title;
}

// A one-time ticket for the WebSocket, or null when there is no token or it is not the service's.
async function streamTicket() {
  const token = apiToken();
  if (!token) return null;
  try {
    const res = await fetch(API + "/telemetry/ticket", {
      method: "POST",
      headers: { Accept: "application/json", Authorization: `Bearer ${token}` },
    });
    return res.ok ? (await res.json()).ticket : null;
  } catch (_) {
    return null;
  }
}

function startPolling() {
  if (stream.poll) return;
  stream.poll = setInterval(async () => {
    try {
      onFrame(await api("GET", "/telemetry"));
    } catch (_) {
      // The service is away: the next poll, or the stream once it is back, catches up.
    }
  }, POLL_MS);
}

function stopPolling() {
  clearInterval(stream.poll);
  stream.poll = null;
}

function connectSoon(ms) {
  clearTimeout(stream.retry);
  stream.retry = setTimeout(connect, ms);
}

async function connect() {
  if (stream.ws) return;
  const ticket = await streamTicket();
  if (stream.ws) return;
  if (!ticket) {
    setLink("polling", "no live stream without the API token: polling the latest frame");
    startPolling();
    connectSoon(3000);
    return;
  }
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(`${proto}//${location.host}${robotBase()}/telemetry/ws?ticket=${encodeURIComponent(ticket)}`);
  stream.ws = ws;
  ws.onopen = () => {
    stopPolling();
    setLink("up", "telemetry stream");
  };
  ws.onmessage = (ev) => {
    try {
      onFrame(JSON.parse(ev.data));
    } catch (err) {
      console.error("bad frame", err);
    }
  };
  ws.onclose = () => {
    stream.ws = null;
    setLink("down", "telemetry stream: reconnecting");
    startPolling();
    connectSoon(1000);
  };
}

async function loadTrail() {
  try {
    const t = await api("GET", "/telemetry/trail");
    state.trail = t.points;
  } catch (err) {
    setStatus(`trail: ${err.message}`, "error");
  }
}

// The camera view: the mission service keeps the camera's latest small PNG (GET /telemetry/camera.png, 404
// when there is none or it is older than 5 s); refreshed once a second, hidden while there is none.
async function refreshCamera() {
  try {
    const res = await fetch(`${robotBase()}/telemetry/camera.png`, { cache: "no-store" });
    const shown = res.ok;
    $("camera-panel").hidden = !shown;
    $("camera-none").hidden = shown;
    if (!shown) return;
    const url = URL.createObjectURL(await res.blob());
    const img = $("camera-view");
    const old = img.src;
    img.src = url;
    if (old.startsWith("blob:")) URL.revokeObjectURL(old);
    $("camera-age").textContent = `${res.headers.get("X-Image-Age-S") || "?"} s old`;
  } catch (_) {
    $("camera-panel").hidden = true;
    $("camera-none").hidden = false;
  }
}

async function main() {
  initToken();
  map = new MissionMap("map");
  plots = new Plots($("plots"));
  alarms = new Alarms({ reasonText });
  replay = new Replay({
    map,
    plots,
    onOpen: () => {
      $("plots-source").textContent = "replay";
      map.setSafetyCircle(null);
    },
    onClose: () => {
      $("plots-source").textContent = "live";
      state.fittedFor = null;
      map.userMoved = false;
    },
  });
  initButtons();
  editor = new MissionEditor(map, {
    limits: await loadLimits(),
    faultBody,
    onSubmitted: (m) => {
      state.selectedId = m.id;
      scheduleRefresh(0);
    },
  });
  $("robot-select").addEventListener("change", (ev) => selectRobot(ev.target.value));
  await refreshRobots();
  setInterval(refreshRobots, ROBOTS_POLL_MS);
  refreshCamera();
  setInterval(refreshCamera, 1000);
  await loadTrail();
  await refreshTables();
  connect();
  setInterval(render, 100);
  // For a reader at the console (and the browser tests): the map, the editor and the rest.
  window.goalreach = { map, editor, plots, alarms, replay, state };
}

await main();
