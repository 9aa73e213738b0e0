// The mission editor: a draft mission drawn on the map and submitted as POST /missions.
//
// Click on the map (with "click adds a goal" on) to add a goal, drag a goal or the safe site to move it,
// right-click a goal or press Delete on it to remove it. The table edits the same draft: each goal's x, y and
// its own failure policy; the mission's tolerance, failure policy, planner, name and an optional fault; the
// safe site's x, y and optional parking heading (typed in degrees, sent as heading_rad in radians).
// The draft is checked against the limits of the service's own schema (GET /openapi.json, MissionCreate)
// before it can be submitted, so the page refuses what the API would answer with a 422.

import { $, api, cell, h, setStatus } from "./api.js";

const L = window.L;
// Clicked and dragged positions are kept to the centimetre: an operator reads and types them back.
const ROUND_M = 0.01;
// Used until /openapi.json has been read, and for whatever it does not say (the same numbers as schemas.py).
const FALLBACK_LIMITS = {
  minGoals: 1, maxGoals: 1000, coordMin: -1e4, coordMax: 1e4, tolMin: 0, tolMax: 5, tolDefault: 0.1,
  nameMax: 64, maxFaults: 16, policies: ["safe_return", "hold"], planners: ["paper", "governed", "baseline"],
  missionAreaM: null, headingMin: -2 * Math.PI, headingMax: 2 * Math.PI,
};
// GOALREACH_MISSION_AREA_M's default: outside it a service with default settings answers 422.
const DEFAULT_MISSION_AREA_M = 1000;

const round = (v) => Math.round(v / ROUND_M) * ROUND_M;
const num = (v) => Number(Number(v).toFixed(2));
// Degrees to radians with the factor of Python's math.radians, so "90" is sent as math.radians(90) exactly.
const RAD_PER_DEG = Math.PI / 180;
// A plain decimal number of degrees, optionally followed by a degree sign: "90", "-135.5", "45" and a sign.
const DEGREES = /^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?\s*\u00b0?$/;

// The safe site's heading field: empty is no heading (null), a number of degrees is radians, anything
// else NaN (an error of the draft, never sent).
export function parseHeading(text) {
  const t = String(text).trim();
  if (t === "") return null;
  return DEGREES.test(t) ? Number(t.replace("\u00b0", "")) * RAD_PER_DEG : NaN;
}

// Radians as the degrees an operator reads and types back (at most 4 decimals).
export function headingText(rad) {
  return rad === null || rad === undefined ? "" : `${Number((rad / RAD_PER_DEG).toFixed(4))}`;
}

function resolve(doc, schema) {
  if (!schema) return {};
  if (schema.$ref) return doc.components.schemas[schema.$ref.split("/").pop()] || {};
  if (schema.anyOf) return resolve(doc, schema.anyOf.find((s) => s.type !== "null"));
  return schema;
}

// The limits of MissionCreate as the running service publishes them.
export async function loadLimits() {
  const limits = { ...FALLBACK_LIMITS };
  try {
    const doc = await (await fetch("/openapi.json")).json();
    const mc = doc.components.schemas.MissionCreate.properties;
    const goal = resolve(doc, mc.goals.items).properties;
    const heading = resolve(doc, (resolve(doc, mc.safe_site).properties || {}).heading_rad);
    Object.assign(limits, {
      minGoals: mc.goals.minItems ?? limits.minGoals,
      maxGoals: mc.goals.maxItems ?? limits.maxGoals,
      coordMin: goal.x.minimum ?? limits.coordMin,
      coordMax: goal.x.maximum ?? limits.coordMax,
      tolMin: mc.goal_tol_m.exclusiveMinimum ?? limits.tolMin,
      tolMax: mc.goal_tol_m.maximum ?? limits.tolMax,
      tolDefault: mc.goal_tol_m.default ?? limits.tolDefault,
      nameMax: mc.name.maxLength ?? limits.nameMax,
      maxFaults: mc.faults.maxItems ?? limits.maxFaults,
      policies: resolve(doc, mc.on_failure).enum || limits.policies,
      planners: resolve(doc, mc.planner).enum || limits.planners,
      headingMin: heading.minimum ?? limits.headingMin,
      headingMax: heading.maximum ?? limits.headingMax,
    });
  } catch (err) {
    console.warn("openapi.json unreadable, the editor uses its own limits", err);
  }
  try {
    // Not published yet (see the dashboard's README section); used when /health carries it.
    const health = await (await fetch("/api/v1/health")).json();
    if (typeof health.mission_area_m === "number") limits.missionAreaM = health.mission_area_m;
  } catch (_) {
    // The service is away: the first refresh will say so.
  }
  return limits;
}

// What is wrong with a draft ({level: "error"|"warning", text}); errors block the submit.
export function checkDraft(d, limits, { faultBody = null } = {}) {
  const out = [];
  const err = (text) => out.push({ level: "error", text });
  const warn = (text) => out.push({ level: "warning", text });
  if (d.goals.length < limits.minGoals) err(`add at least ${limits.minGoals} goal (click on the map with "click adds a goal" on)`);
  if (d.goals.length > limits.maxGoals) err(`at most ${limits.maxGoals} goals (${d.goals.length})`);
  const area = limits.missionAreaM;
  const place = (what, p) => {
    for (const axis of ["x", "y"]) {
      const v = p[axis];
      if (!Number.isFinite(v)) err(`${what}: ${axis} is not a number`);
      else if (v < limits.coordMin || v > limits.coordMax) err(`${what}: ${axis} = ${v} m is outside ${limits.coordMin}..${limits.coordMax} m`);
      else if (area !== null && Math.abs(v) > area) err(`${what}: abs(${axis}) = ${Math.abs(v)} m is outside the mission area (${area} m)`);
      else if (area === null && Math.abs(v) > DEFAULT_MISSION_AREA_M) {
        warn(`${what}: abs(${axis}) = ${Math.abs(v)} m is beyond the default mission area (${DEFAULT_MISSION_AREA_M} m): the service may refuse it`);
      }
    }
  };
  d.goals.forEach((g, i) => {
    place(`goal ${i}`, g);
    if (g.on_failure && !limits.policies.includes(g.on_failure)) err(`goal ${i}: unknown failure policy ${g.on_failure}`);
    const own = g.goal_tol_m;
    if (own !== null && own !== undefined && (!Number.isFinite(own) || own <= limits.tolMin || own > limits.tolMax)) {
      err(`goal ${i}: its tolerance must be above ${limits.tolMin} m and at most ${limits.tolMax} m, or empty for the mission's`);
    }
  });
  place("safe site", d.safe_site);
  const heading = d.safe_site.heading_rad;
  if (heading !== null && heading !== undefined) {
    const range = `${headingText(limits.headingMin)}..${headingText(limits.headingMax)}\u00b0`;
    if (!Number.isFinite(heading)) err(`safe site heading: not a number of degrees (${range}, or empty for no turn)`);
    else if (heading < limits.headingMin || heading > limits.headingMax) {
      err(`safe site heading: ${headingText(heading)}\u00b0 is outside ${range} (empty: no turn)`);
    }
  }
  const tol = d.goal_tol_m;
  if (!Number.isFinite(tol) || tol <= limits.tolMin || tol > limits.tolMax) {
    err(`tolerance must be above ${limits.tolMin} m and at most ${limits.tolMax} m (${Number.isFinite(tol) ? tol : "empty"})`);
  }
  if (!limits.policies.includes(d.on_failure)) err(`unknown failure policy ${d.on_failure}`);
  if (d.planner && !limits.planners.includes(d.planner)) err(`unknown planner ${d.planner}`);
  if (d.name.length > limits.nameMax) err(`name: at most ${limits.nameMax} characters`);
  if (faultBody) {
    const t = faultBody.trigger;
    if (t.type === "at_goal" && !(t.at_goal_index >= 0 && t.at_goal_index < d.goals.length)) {
      err(`fault: on arrival at goal index ${t.at_goal_index}, but the goals are 0..${d.goals.length - 1}`);
    }
  }
  if (Number.isFinite(tol)) {
    d.goals.forEach((g, i) => {
      const prev = i ? d.goals[i - 1] : null;
      const reach = Number.isFinite(prev && prev.goal_tol_m) ? prev.goal_tol_m : tol;
      if (prev && Math.hypot(g.x - prev.x, g.y - prev.y) <= reach) warn(`goal ${i} lies within the tolerance of goal ${i - 1}: reached at once`);
    });
  }
  return out;
}

export class MissionEditor {
  // ``faultBody()``: the fault form's fault (app.js); ``onSubmitted(mission)``: after a 201.
  constructor(map, { limits, faultBody, onSubmitted }) {
    this.map = map;
    this.limits = limits;
    this.faultBody = faultBody;
    this.onSubmitted = onSubmitted;
    this.goals = [];
    // heading_rad: null (no turn), radians, or NaN while the field holds no number.
    this.safe = { x: 0, y: 0, heading_rad: null };
    // The heading of a loaded mission, kept to the bit while its field still shows the same text.
    this.loadedHeading = null;
    this.selected = null;
    this.layer = L.layerGroup().addTo(map.leaflet);
    this.path = L.polyline([], { className: "draft-path", interactive: false }).addTo(this.layer);
    this.tolCircles = [];
    this.markers = [];
    this.safeMarker = L.marker([0, 0], {
      draggable: true,
      keyboard: true,
      title: "safe site: drag to move",
      icon: L.divIcon({ className: "draft-safe", html: 'S<span class="draft-safe-heading" hidden></span>', iconSize: [20, 20] }),
      zIndexOffset: -100,
    }).addTo(this.layer);
    this.safeMarker.on("drag", (e) => this._moveSafe(e.target.getLatLng(), false));
    this.safeMarker.on("dragend", (e) => this._moveSafe(e.target.getLatLng(), true));
    map.onClick((p) => {
      if ($("edit-mode").checked) this.add(p);
    });
    this._initForm();
    this.render();
  }

  _initForm() {
    const tol = $("goal-tol");
    tol.value = this.limits.tolDefault;
    tol.max = this.limits.tolMax;
    $("draft-name").maxLength = this.limits.nameMax;
    const planner = $("planner");
    planner.replaceChildren(new Option("the planner service's own", ""), ...this.limits.planners.map((p) => new Option(p, p)));
    const policy = $("on-failure");
    policy.replaceChildren(...this.limits.policies.map((p) => new Option(p, p)));
    for (const id of ["goal-tol", "on-failure", "planner", "draft-name", "draft-with-fault", "fault-kind", "fault-trigger", "fault-goal", "fault-after", "fault-magnitude", "fault-duration"]) {
      $(id).addEventListener("input", () => this._redraw());
      $(id).addEventListener("change", () => this._redraw());
    }
    for (const axis of ["x", "y"]) {
      $(`safe-${axis}`).addEventListener("change", (ev) => {
        this.safe[axis] = ev.target.value === "" ? NaN : Number(ev.target.value);
        this.render();
      });
    }
    for (const ev of ["input", "change"]) {
      $("safe-heading").addEventListener(ev, (e) => {
        const text = e.target.value.trim();
        const kept = this.loadedHeading;
        this.safe.heading_rad = kept && kept.text === text ? kept.rad : parseHeading(text);
        this._redraw();
      });
    }
    $("edit-mode").addEventListener("change", () => this._syncMode());
    $("draft-clear").addEventListener("click", () => {
      this.goals = [];
      this.selected = null;
      this.render();
    });
    $("btn-submit-draft").addEventListener("click", () => this.submit());
    document.addEventListener("keydown", (ev) => this._onKey(ev));
    this._syncMode();
  }

  _syncMode() {
    const on = $("edit-mode").checked;
    this.map.leaflet.getContainer().classList.toggle("editing", on);
    // A double click adds two goals while editing; it must not zoom as well.
    if (on) this.map.leaflet.doubleClickZoom.disable();
    else this.map.leaflet.doubleClickZoom.enable();
    this._redraw();
  }

  add(p) {
    this.goals.push({ x: num(round(p.x)), y: num(round(p.y)), on_failure: null, goal_tol_m: null });
    this.selected = this.goals.length - 1;
    this.render();
  }

  remove(i) {
    this.goals.splice(i, 1);
    this.selected = null;
    this.render();
  }

  // Start from a mission's goals (the selected one in the missions table, or a paper sequence).
  load({ goals, safe_site: safe, goal_tol_m: tol, on_failure: policy, planner, name }) {
    this.goals = goals.map((g) => ({ x: g.x, y: g.y, on_failure: g.on_failure || null, goal_tol_m: g.goal_tol_m ?? null }));
    if (safe) {
      const rad = safe.heading_rad ?? null;
      this.safe = { x: safe.x, y: safe.y, heading_rad: rad };
      this.loadedHeading = { text: headingText(rad), rad };
      $("safe-heading").value = this.loadedHeading.text;
    }
    if (tol) $("goal-tol").value = tol;
    if (policy) $("on-failure").value = policy;
    $("planner").value = planner || "";
    $("draft-name").value = name || "";
    this.selected = null;
    this.render();
    if (this.goals.length) this.map.fit([...this.goals.map((g) => [g.x, g.y]), [this.safe.x, this.safe.y]]);
  }

  draft() {
    const tolText = $("goal-tol").value;
    return {
      goals: this.goals.map((g) => ({ ...g })),
      safe_site: { ...this.safe },
      goal_tol_m: tolText === "" ? NaN : Number(tolText),
      on_failure: $("on-failure").value,
      planner: $("planner").value || null,
      name: $("draft-name").value,
    };
  }

  // The body of POST /missions (MissionCreate): only what is set, so the service's defaults apply.
  body() {
    const d = this.draft();
    const body = {
      goals: d.goals.map((g) => {
        const out = { x: g.x, y: g.y };
        if (g.on_failure) out.on_failure = g.on_failure;
        if (g.goal_tol_m !== null && g.goal_tol_m !== undefined) out.goal_tol_m = g.goal_tol_m;
        return out;
      }),
      safe_site: { x: d.safe_site.x, y: d.safe_site.y },
      goal_tol_m: d.goal_tol_m,
      on_failure: d.on_failure,
    };
    if (d.safe_site.heading_rad !== null) body.safe_site.heading_rad = d.safe_site.heading_rad;
    if (d.planner) body.planner = d.planner;
    if (d.name) body.name = d.name;
    if ($("draft-with-fault").checked) body.faults = [this.faultBody()];
    return body;
  }

  problems() {
    return checkDraft(this.draft(), this.limits, { faultBody: $("draft-with-fault").checked ? this.faultBody() : null });
  }

  async submit() {
    const problems = this.problems().filter((p) => p.level === "error");
    if (problems.length) {
      this._say(`not submitted: ${problems[0].text}`, "error");
      return;
    }
    const label = "submit drawn mission";
    setStatus(`${label}...`);
    try {
      const m = await api("POST", "/missions", this.body());
      setStatus(`${label}: ok - ${m.id}`, "ok");
      this._say(`submitted as ${m.id}`, "ok");
      $("edit-mode").checked = false;
      this._syncMode();
      this.onSubmitted(m);
    } catch (err) {
      setStatus(`${label}: ${err.message}`, "error");
      this._say(err.message, "error");
    }
  }

  _say(text, kind) {
    const el = $("draft-status");
    el.textContent = text;
    el.dataset.kind = kind;
  }

  _moveSafe(latlng, done) {
    this.safe = { ...this.safe, x: num(round(latlng.lng)), y: num(round(latlng.lat)) };
    if (done) this.render();
    else this._redraw();
  }

  _moveGoal(i, latlng, done) {
    this.goals[i].x = num(round(latlng.lng));
    this.goals[i].y = num(round(latlng.lat));
    this.selected = i;
    if (done) this.render();
    else this._redraw();
  }

  // The selected goal is highlighted on the map and in the table; Delete removes it.
  _select(i) {
    this.selected = i;
    this.markers.forEach((m, k) => m.getElement().classList.toggle("selected", k === i));
    $("draft-goals").querySelectorAll("tbody tr").forEach((tr, k) => tr.classList.toggle("selected", k === i));
  }

  _onKey(ev) {
    if (this.selected === null || (ev.key !== "Delete" && ev.key !== "Backspace")) return;
    const tag = document.activeElement && document.activeElement.tagName;
    if (["INPUT", "SELECT", "TEXTAREA"].includes(tag)) return;
    ev.preventDefault();
    this.remove(this.selected);
  }

  // Markers and table anew (a goal added, removed or moved).
  render() {
    this.layer.eachLayer((l) => {
      if (l !== this.path && l !== this.safeMarker) this.layer.removeLayer(l);
    });
    this.markers = this.goals.map((g, i) => this._marker(g, i));
    this.tolCircles = this.goals.map((g) => L.circle([g.y, g.x], { radius: 0.1, className: "draft-tol", interactive: false }).addTo(this.layer));
    this._renderTable();
    this._redraw();
  }

  _marker(g, i) {
    const m = L.marker([g.y, g.x], {
      draggable: true,
      keyboard: true,
      title: `goal ${i}: drag to move, right-click or Delete to remove`,
      icon: L.divIcon({ className: `draft-goal${i === this.selected ? " selected" : ""}`, html: `${i}`, iconSize: [22, 22] }),
    }).addTo(this.layer);
    m.getElement().dataset.index = i;
    m.on("drag", (e) => this._moveGoal(i, e.target.getLatLng(), false));
    m.on("dragend", (e) => this._moveGoal(i, e.target.getLatLng(), true));
    m.on("contextmenu", () => this.remove(i));
    m.on("click", () => this._select(i));
    return m;
  }

  _renderTable() {
    const body = $("draft-goals").querySelector("tbody");
    body.replaceChildren();
    const policies = [["", "the mission's"], ...this.limits.policies.map((p) => [p, p])];
    this.goals.forEach((g, i) => {
      const coord = (axis) => {
        const td = document.createElement("td");
        td.append(h("input", {
          type: "number", step: "0.1", value: g[axis], class: `draft-${axis}`, title: `goal ${i} ${axis}, m`,
          onchange: (ev) => {
            g[axis] = ev.target.value === "" ? NaN : Number(ev.target.value);
            this.render();
          },
        }));
        return td;
      };
      const policy = h("select", { class: "draft-policy", title: `goal ${i}: what the supervisor does after a brake`,
        onchange: (ev) => {
          g.on_failure = ev.target.value || null;
          this._redraw();
        } }, ...policies.map(([v, text]) => new Option(text, v)));
      policy.value = g.on_failure || "";
      const tdPolicy = document.createElement("td");
      tdPolicy.append(policy);
      const tdTol = document.createElement("td");
      tdTol.append(h("input", {
        type: "number", step: "0.01", min: "0", class: "draft-tol", placeholder: "mission's",
        value: g.goal_tol_m ?? "", title: `goal ${i}: its own tolerance, m (empty: the mission's)`,
        onchange: (ev) => {
          g.goal_tol_m = ev.target.value === "" ? null : Number(ev.target.value);
          this._redraw();
        },
      }));
      const tdDel = document.createElement("td");
      tdDel.append(h("button", { class: "draft-delete", title: `remove goal ${i}`, onclick: () => this.remove(i) }, "\u00d7"));
      const tr = h("tr", { "data-index": i, class: i === this.selected ? "selected" : "" });
      tr.append(cell(`${i}`), coord("x"), coord("y"), tdTol, tdPolicy, tdDel);
      body.appendChild(tr);
    });
    $("draft-count").textContent = `${this.goals.length}`;
  }

  // What changes while dragging or typing: the path, the tolerance circles, the safe site and the checks.
  _redraw() {
    const d = this.draft();
    this.path.setLatLngs(d.goals.map((g) => [g.y, g.x]));
    const tol = Number.isFinite(d.goal_tol_m) && d.goal_tol_m > 0 ? d.goal_tol_m : 0;
    this.tolCircles.forEach((c, i) => {
      const g = d.goals[i];
      if (Number.isFinite(g.x) && Number.isFinite(g.y)) c.setLatLng([g.y, g.x]);
      c.setRadius(Number.isFinite(g.goal_tol_m) && g.goal_tol_m > 0 ? g.goal_tol_m : tol);
    });
    // A marker being dragged is a rounding step away from its goal: leave it under the pointer.
    const place = (marker, p) => {
      if (!Number.isFinite(p.x) || !Number.isFinite(p.y)) return;
      const at = marker.getLatLng();
      if (Math.abs(at.lng - p.x) > ROUND_M || Math.abs(at.lat - p.y) > ROUND_M) marker.setLatLng([p.y, p.x]);
    };
    this.markers.forEach((m, i) => place(m, d.goals[i]));
    place(this.safeMarker, this.safe);
    for (const axis of ["x", "y"]) {
      const input = $(`safe-${axis}`);
      if (document.activeElement !== input) input.value = Number.isFinite(this.safe[axis]) ? this.safe[axis] : "";
    }
    const rows = $("draft-goals").querySelectorAll("tbody tr");
    rows.forEach((tr, i) => {
      const g = d.goals[i];
      const [x, y] = tr.querySelectorAll("input.draft-x, input.draft-y");
      if (document.activeElement !== x) x.value = Number.isFinite(g.x) ? g.x : "";
      if (document.activeElement !== y) y.value = Number.isFinite(g.y) ? g.y : "";
    });
    // The draft's safe site is shown while editing or once the draft has goals; an arrow from it points
    // along its parking heading (CSS turns clockwise, the world's angles counter-clockwise).
    const el = this.safeMarker.getElement();
    if (el) el.hidden = !($("edit-mode").checked || this.goals.length);
    const heading = this.safe.heading_rad;
    const arrow = el && el.querySelector(".draft-safe-heading");
    if (arrow) {
      arrow.hidden = !Number.isFinite(heading);
      if (Number.isFinite(heading)) arrow.style.transform = `rotate(${-Number((heading / RAD_PER_DEG).toFixed(3))}deg)`;
    }
    $("safe-heading-rad").textContent = heading === null ? "no turn" : Number.isFinite(heading) ? `= ${heading.toFixed(4)} rad` : "";
    const badHeading = heading !== null && !(heading >= this.limits.headingMin && heading <= this.limits.headingMax);
    $("safe-heading").setAttribute("aria-invalid", badHeading ? "true" : "false");
    const problems = this.problems();
    $("draft-problems").replaceChildren(...problems.map((p) => h("li", { "data-level": p.level }, p.text)));
    const blocked = problems.some((p) => p.level === "error");
    $("btn-submit-draft").disabled = blocked;
    $("editor").dataset.valid = blocked ? "false" : "true";
  }
}
