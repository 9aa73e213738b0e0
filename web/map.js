// The map: Leaflet (vendor/leaflet-*) over a planar world frame in metres (L.CRS.Simple: one map unit is one
// metre, lat = y, lng = x, north = +y), with pan, zoom, a metric scale bar and a grid.
//
// What the robot does is drawn into one SVG of Leaflet's overlay pane (the "world" layer below) in world
// coordinates under a single transform, so the trail of thousands of points is never re-projected and the
// elements keep plain ids a reader (or a test) can find: #trail, #goals > circle, #safety-circle, #safe-site
// (with #safe-site-heading, the arrow of its parking heading, when it has one), #robot. Leaflet moves and
// zooms that SVG like its own vector layers. The mission editor's draggable goals are Leaflet markers on top
// (editor.js).

const L = window.L;
const SVG_NS = "http://www.w3.org/2000/svg";
// Sizes of markers in screen pixels, whatever the zoom; lines are non-scaling strokes (style.css).
const GOAL_R_PX = 7;
const ROBOT_MIN_PX = 22;
const ROBOT_LENGTH_M = 2.5;
const HEADING_ARROW_PX = 26;
const GRID_MIN_PX = 60;
const GRID_STEPS_M = [0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000];
// What the first view shows before anything is known (x -10..10 m, y -2..20 m, the paper's field).
const HOME = [[-2, -10], [20, 10]];

function svg(tag, attrs = {}, text) {
  const el = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, v);
  if (text !== undefined) el.textContent = text;
  return el;
}

// Leaflet's SVG renderer, used for its container: it sizes, positions and zoom-animates one <svg> in the
// overlay pane and fires "update" after every move. We add our own world group and no Leaflet paths.
const WorldRenderer = L.SVG.extend({
  onAdd() {
    L.SVG.prototype.onAdd.call(this);
    this._container.id = "map-world";
    if (this.world && this.world.parentNode !== this._rootGroup) this._rootGroup.appendChild(this.world);
  },
});

export class MissionMap {
  constructor(containerId) {
    const map = L.map(containerId, {
      crs: L.CRS.Simple,
      minZoom: -4,
      maxZoom: 7, // 128 px per m; Leaflet's scale bar has no unit below 1 m
      zoomSnap: 0.25,
      zoomDelta: 0.5,
      wheelPxPerZoomLevel: 120,
      attributionControl: false,
      doubleClickZoom: true,
    });
    this.leaflet = map;
    this.scale = L.control.scale({ metric: true, imperial: false, maxWidth: 160, position: "bottomleft" }).addTo(map);
    this.world = svg("g", { id: "world" });
    this.grid = svg("g", { id: "grid" });
    this.safety = svg("circle", { id: "safety-circle", class: "safety", cx: 0, cy: 0, r: 0, visibility: "hidden" });
    this.replayPath = svg("polyline", { id: "replay-path", class: "replay-path", points: "" });
    this.trail = svg("polyline", { id: "trail", class: "trail", points: "" });
    this.goals = svg("g", { id: "goals" });
    this.goalLabels = svg("g", { id: "goal-labels" });
    this.site = svg("g", { id: "safe-site", class: "safe-site" });
    this.robot = svg("g", { id: "robot", class: "robot", visibility: "hidden" });
    this.robot.appendChild(svg("polygon", { points: "0.6,0 -0.4,0.35 -0.4,-0.35" }));
    this.world.append(this.grid, this.safety, this.replayPath, this.trail, this.goals, this.goalLabels, this.site, this.robot);
    this.renderer = new WorldRenderer({ padding: 0.5 });
    this.renderer.world = this.world;
    this.renderer.addTo(map);
    this.renderer.on("update", () => this._onView());
    this.pose = null;
    this.trailDrawn = null;
    this.goalKey = "";
    this.userMoved = false;
    map.on("movestart", () => {
      if (!this._fitting) this.userMoved = true;
    });
    map.on("mousemove", (e) => this._showCursor(e.latlng));
    map.on("mouseout", () => this._showCursor(null));
    this.fit(HOME, { initial: true });
  }

  // World metres per screen pixel follow the zoom: s screen pixels per metre.
  get pxPerM() {
    return this.leaflet.options.crs.scale(this.leaflet.getZoom());
  }

  _onView() {
    // World (x, y) -> the renderer's layer pixels: (x s - ox, -y s - oy). Everything inside #world is in metres.
    const s = this.pxPerM;
    const o = this.leaflet.getPixelOrigin();
    this.world.setAttribute("transform", `matrix(${s} 0 0 ${-s} ${-o.x} ${-o.y})`);
    this._drawGrid();
    this._sizeMarkers();
  }

  _showCursor(latlng) {
    const out = document.getElementById("map-cursor");
    if (out) out.textContent = latlng ? `x ${latlng.lng.toFixed(2)} m, y ${latlng.lat.toFixed(2)} m` : "";
  }

  // Fit the view to world points [[x, y], ...] (or Leaflet bounds [[y0, x0], [y1, x1]] with ``initial``).
  fit(points, { initial = false, padM = 2 } = {}) {
    let bounds;
    if (initial) bounds = L.latLngBounds(points);
    else {
      if (!points.length) return;
      const xs = points.map((p) => p[0]);
      const ys = points.map((p) => p[1]);
      bounds = L.latLngBounds([Math.min(...ys) - padM, Math.min(...xs) - padM], [Math.max(...ys) + padM, Math.max(...xs) + padM]);
    }
    this._fitting = true;
    this.leaflet.fitBounds(bounds, { padding: [16, 16], maxZoom: 6, animate: false });
    this._fitting = false;
    if (!initial) this.userMoved = false;
  }

  _drawGrid() {
    const s = this.pxPerM;
    const step = GRID_STEPS_M.find((m) => m * s >= GRID_MIN_PX) || GRID_STEPS_M[GRID_STEPS_M.length - 1];
    const b = this.leaflet.getBounds().pad(0.5);
    const x0 = b.getWest();
    const x1 = b.getEast();
    const y0 = b.getSouth();
    const y1 = b.getNorth();
    const lines = [];
    const digits = step < 1 ? 1 : 0;
    const view = this.leaflet.getBounds();
    const label = (text, x, y) => {
      const t = svg("text", { class: "grid-label", transform: `translate(${x} ${y}) scale(${1 / s} ${-1 / s})`, dx: 3, dy: -3 }, text);
      lines.push(t);
    };
    for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) {
      const xr = Number(x.toFixed(6));
      lines.push(svg("line", { x1: xr, y1: y0, x2: xr, y2: y1, class: xr === 0 ? "axis-line" : "grid-line" }));
      label(xr.toFixed(digits), xr, view.getSouth());
    }
    for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) {
      const yr = Number(y.toFixed(6));
      lines.push(svg("line", { x1: x0, y1: yr, x2: x1, y2: yr, class: yr === 0 ? "axis-line" : "grid-line" }));
      label(yr.toFixed(digits), view.getWest(), yr);
    }
    this.grid.replaceChildren(...lines);
  }

  // Markers of a fixed screen size: a radius or a scale in metres that depends on the zoom.
  _sizeMarkers() {
    const s = this.pxPerM;
    for (const c of this.goals.children) c.setAttribute("r", GOAL_R_PX / s);
    for (const t of this.goalLabels.children) {
      t.setAttribute("transform", `translate(${t.dataset.x} ${t.dataset.y}) scale(${1 / s} ${-1 / s})`);
    }
    const rect = this.site.querySelector("rect");
    if (rect) {
      const half = Math.max(0.5, 8 / s);
      rect.setAttribute("x", Number(rect.dataset.x) - half);
      rect.setAttribute("y", Number(rect.dataset.y) - half);
      rect.setAttribute("width", 2 * half);
      rect.setAttribute("height", 2 * half);
    }
    const text = this.site.querySelector("text");
    if (text) text.setAttribute("transform", `translate(${text.dataset.x} ${text.dataset.y}) scale(${1 / s} ${-1 / s})`);
    const arrow = this.site.querySelector("#safe-site-heading");
    if (arrow) {
      // Past the site's square (at least 0.5 m each side of it) whatever the zoom.
      const deg = (Number(arrow.dataset.heading) * 180) / Math.PI;
      arrow.setAttribute("transform", `translate(${arrow.dataset.x} ${arrow.dataset.y}) rotate(${deg}) scale(${Math.max(HEADING_ARROW_PX / s, 1.2)})`);
    }
    this._placeRobot();
  }

  _placeRobot() {
    const p = this.pose;
    if (!p) {
      this.robot.setAttribute("visibility", "hidden");
      return;
    }
    const k = Math.max(ROBOT_LENGTH_M, ROBOT_MIN_PX / this.pxPerM);
    const deg = (p.theta * 180) / Math.PI;
    this.robot.setAttribute("transform", `translate(${p.x} ${p.y}) rotate(${deg}) scale(${k})`);
    this.robot.setAttribute("visibility", "visible");
    this.robot.dataset.valid = p.valid === false ? "false" : "true";
  }

  // The robot's pose {x, y, theta, valid} (m, rad), or null.
  setRobot(pose) {
    this.pose = pose;
    this._placeRobot();
  }

  // The trail: [[t, x, y], ...] in metres. A trail that only grew gets its new points appended (a live
  // trail of thousands of points is not rewritten ten times a second); anything else is drawn anew.
  setTrail(points) {
    const first = points[0];
    const drawn = this.trailDrawn;
    if (drawn && drawn.first === first && points.length >= drawn.length) {
      if (points.length === drawn.length) return;
      const list = this.trail.points;
      const root = this.trail.ownerSVGElement;
      for (let i = drawn.length; i < points.length; i++) {
        const p = root.createSVGPoint();
        p.x = points[i][1];
        p.y = points[i][2];
        list.appendItem(p);
      }
    } else {
      this.trail.setAttribute("points", points.map(([, x, y]) => `${x.toFixed(3)},${y.toFixed(3)}`).join(" "));
    }
    this.trailDrawn = { first, length: points.length };
  }

  // The replayed mission's whole path (dim), under the trail that grows to the replay's time.
  setReplayPath(points) {
    this.replayPath.setAttribute("points", points ? points.map(([x, y]) => `${x.toFixed(3)},${y.toFixed(3)}`).join(" ") : "");
  }

  setSafetyCircle(c) {
    if (c) {
      this.safety.setAttribute("cx", c.x);
      this.safety.setAttribute("cy", c.y);
      this.safety.setAttribute("r", c.r);
      this.safety.setAttribute("visibility", "visible");
    } else {
      this.safety.setAttribute("visibility", "hidden");
    }
  }

  // The goals of a mission (GoalPublic), the active one's index (or null) and the safe site.
  setMission(goals, activeIndex, safeSite) {
    const key = JSON.stringify([goals && goals.map((g) => [g.x, g.y, g.state]), activeIndex, safeSite]);
    if (key === this.goalKey) return;
    this.goalKey = key;
    const circles = [];
    const labels = [];
    for (const g of goals || []) {
      const circle = svg("circle", {
        cx: g.x, cy: g.y, r: 0, class: "goal", "data-index": g.index,
        "data-state": activeIndex === g.index ? "active" : g.state,
      });
      circle.appendChild(svg("title", {}, `goal index ${g.index}: (${g.x}, ${g.y}) ${g.state}`));
      circles.push(circle);
      labels.push(svg("text", { class: "goal-label", "data-x": g.x, "data-y": g.y, dx: 9, dy: -7 }, `${g.index}`));
    }
    this.goals.replaceChildren(...circles);
    this.goalLabels.replaceChildren(...labels);
    this.site.replaceChildren();
    if (safeSite) {
      this.site.append(
        svg("rect", { "data-x": safeSite.x, "data-y": safeSite.y }),
        svg("text", { "data-x": safeSite.x, "data-y": safeSite.y, dx: 10, dy: 14 }, "safe site"),
      );
      // The parking heading (rad, counter-clockwise from +x), an arrow of unit length scaled to pixels.
      if (Number.isFinite(safeSite.heading_rad)) {
        const arrow = svg("polygon", {
          id: "safe-site-heading", class: "safe-site-heading", points: "0,-0.06 0.7,-0.06 0.7,-0.2 1,0 0.7,0.2 0.7,0.06 0,0.06",
          "data-x": safeSite.x, "data-y": safeSite.y, "data-heading": safeSite.heading_rad,
        });
        arrow.appendChild(svg("title", {}, `parking heading ${Number(((safeSite.heading_rad * 180) / Math.PI).toFixed(1))} deg`));
        this.site.append(arrow);
      }
    }
    this._sizeMarkers();
  }

  // Keep the robot in view: pan only when it nears the edge (the operator's zoom stays).
  follow(x, y) {
    const at = L.latLng(y, x);
    if (this.leaflet.getBounds().pad(-0.2).contains(at)) return;
    this._fitting = true;
    this.leaflet.panTo(at, { animate: false });
    this._fitting = false;
  }

  // Turn the map's click into world metres for ``handler({x, y})``; the editor decides what a click means.
  onClick(handler) {
    this.leaflet.on("click", (e) => handler({ x: e.latlng.lng, y: e.latlng.lat }));
  }

  // World metres -> the map element's pixels (for a test or a tooltip).
  toContainer(x, y) {
    const p = this.leaflet.latLngToContainerPoint([y, x]);
    return { x: p.x, y: p.y };
  }
}
