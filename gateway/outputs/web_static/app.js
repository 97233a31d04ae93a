// zigloc live map: one WebSocket (/ws, derived from the page's own URL so a reverse proxy
// works), the socket API's objects in, an SVG of the world frame out. Every drawn robot,
// landmark and true pose carries data-robot / data-landmark / data-truth with data-x, data-y in
// world metres, so tests and tools can read the page.
"use strict";

const SVGNS = "http://www.w3.org/2000/svg";
const COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2",
  "#17becf", "#bcbd22", "#7f7f7f"];
const TRAIL_POINTS = 300;       // poses kept per robot for its fading trail
const SIGHTING_MS = 800;        // how long a robot-robot sighting line stays
const GRID_STEPS = [0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500];
const MIN_GRID_PX = 60;         // grid lines at least this far apart on screen
const TABLE_PERIOD_MS = 500;    // the side table and status line refresh at most this often

const state = {
  robots: new Map(),    // id -> ROBOT
  poses: new Map(),     // id -> POSE (mode 3)
  noFix: new Map(),     // id -> POSE with mode 1: held while its pose is searched
  trails: new Map(),    // id -> [[x, y], ...]
  landmarks: [],        // MAP.landmarks
  truth: null,          // TRUTH
  status: null,         // STATUS
  sightings: [],        // {from, to, until}
  connected: false,
  replay: null,         // id -> stored pose while the time scrubber shows the past (site.js)
};
const view = { cx: 0, cy: 0, scale: 20, auto: true };  // scale: pixels per metre
// Extensions (site.js: floor plan, zones, time scrubber) add {handle(o), draw(), points()}.
window.zigloc = { frames: 0, messages: 0, state, view, extensions: [], redraw: () => { dirty = true; } };
const shownPoses = () => state.replay || state.poses;
let dirty = true;

const $ = (id) => document.getElementById(id);
const svg = $("map");

function el(tag, attrs, parent) {
  const e = document.createElementNS(SVGNS, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

function color(id) { return COLORS[(id - 1 + COLORS.length * 100) % COLORS.length]; }

// --- the connection --------------------------------------------------------------------------
let backoff = 500;
function connect() {
  const url = new URL("ws", location.href);
  url.protocol = url.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(url);
  ws.onopen = () => { backoff = 500; setConnected(true); };
  ws.onmessage = (ev) => {
    const batch = JSON.parse(ev.data);
    for (const o of batch) handle(o);
    window.zigloc.messages += batch.length;
    dirty = true;
  };
  ws.onclose = () => {
    setConnected(false);
    setTimeout(connect, backoff);
    backoff = Math.min(backoff * 2, 5000);
  };
}

function setConnected(up) {
  state.connected = up;
  const c = $("connection");
  c.dataset.connection = up ? "up" : "down";
  c.textContent = up ? "live" : "daemon unreachable — reconnecting…";
}

function handle(o) {
  switch (o.class) {
    case "POSE": {
      if (o.mode < 2) {
        // Held while its pose is searched (no start pose, or re-found): no position to draw.
        state.poses.delete(o.robot);
        state.noFix.set(o.robot, o);
        break;
      }
      state.noFix.delete(o.robot);
      state.poses.set(o.robot, o);
      const t = state.trails.get(o.robot) || [];
      t.push([o.x, o.y, o.robot_time]);
      if (t.length > TRAIL_POINTS) t.splice(0, t.length - TRAIL_POINTS);
      state.trails.set(o.robot, t);
      break;
    }
    case "ROBOTS":
      state.robots = new Map(o.robots.map((r) => [r.robot, r]));
      break;
    case "LINK":
      if (!state.robots.has(o.robot)) state.robots.set(o.robot, { robot: o.robot, state: o.state });
      break;
    case "MAP": state.landmarks = o.landmarks; break;
    case "STATUS": state.status = o; break;
    case "DEVICE": if (state.status) state.status.device = o; break;
    case "TRUTH": state.truth = o; break;
    case "SIGHTING":
      for (const s of o.seen) state.sightings.push({ from: o.robot, to: s, until: Date.now() + SIGHTING_MS });
      break;
    default:  // VERSION and anything newer, or an extension's
      for (const x of window.zigloc.extensions) if (x.handle) x.handle(o);
      break;
  }
}

// --- geometry --------------------------------------------------------------------------------
function ellipse(cov, i, j, k) {
  // 1-sigma ellipse of the 2x2 block [[a, b], [b, c]]: semi-axes and angle (deg, world frame).
  const a = cov[i], b = cov[j], c = cov[k];
  const m = (a + c) / 2, d = Math.sqrt(((a - c) / 2) ** 2 + b * b);
  return {
    rx: Math.sqrt(Math.max(m + d, 0)),
    ry: Math.sqrt(Math.max(m - d, 0)),
    deg: (0.5 * Math.atan2(2 * b, a - c) * 180) / Math.PI,
  };
}

function fit() {
  const pts = [];
  for (const p of shownPoses().values()) pts.push([p.x, p.y]);
  for (const x of window.zigloc.extensions) if (x.points) pts.push(...x.points());
  for (const l of state.landmarks) pts.push([l.x, l.y]);
  if (state.truth) for (const p of Object.values(state.truth.robots)) pts.push([p[0], p[1]]);
  fitPoints(pts);
}

function fitPoints(pts) {
  // The view that shows every point of pts ([x, y] m) with a margin.
  if (!pts.length) return;
  const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
  const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  const w = svg.clientWidth || 800, h = svg.clientHeight || 600;
  view.cx = (x0 + x1) / 2;
  view.cy = (y0 + y1) / 2;
  view.scale = Math.min(w / Math.max(x1 - x0 + 2, 2), h / Math.max(y1 - y0 + 2, 2)) * 0.9;
}

function toScreen(x, y) {
  const w = svg.clientWidth || 800, h = svg.clientHeight || 600;
  return [w / 2 + (x - view.cx) * view.scale, h / 2 - (y - view.cy) * view.scale];
}

// --- drawing ---------------------------------------------------------------------------------
const drawnElements = new Map();  // "kind:id" -> element (no DOM queries per frame)

function keyed(parent, kind, id, build) {
  const key = `${kind}:${id}`;
  let g = drawnElements.get(key);
  if (!g) {
    g = build();
    g.setAttribute(`data-${kind}`, id);
    parent.appendChild(g);
    drawnElements.set(key, g);
  }
  return g;
}

function prune(parent, kind, keep) {
  for (const [key, g] of drawnElements) {
    const [k, id] = key.split(":");
    if (k === kind && !keep.has(id)) { g.remove(); drawnElements.delete(key); }
  }
}

let gridKey = "";
function drawGrid() {
  const w = svg.clientWidth || 800, h = svg.clientHeight || 600;
  const key = [view.cx, view.cy, view.scale, w, h].join();
  if (key === gridKey) return;
  gridKey = key;
  const step = GRID_STEPS.find((s) => s * view.scale >= MIN_GRID_PX) || 1000;
  const grid = $("grid"), labels = $("gridlabels");
  grid.replaceChildren();
  labels.replaceChildren();
  grid.setAttribute("class", "grid");
  const xmin = view.cx - w / 2 / view.scale, xmax = view.cx + w / 2 / view.scale;
  const ymin = view.cy - h / 2 / view.scale, ymax = view.cy + h / 2 / view.scale;
  for (let x = Math.ceil(xmin / step) * step; x <= xmax; x += step) {
    el("line", { x1: x, y1: ymin, x2: x, y2: ymax, class: Math.abs(x) < 1e-9 ? "axis" : "",
      "vector-effect": "non-scaling-stroke" }, grid);
    const [sx] = toScreen(x, 0);
    el("text", { x: sx + 2, y: h - 4, class: "lbl" }, labels).textContent = `${+x.toFixed(2)} m`;
  }
  for (let y = Math.ceil(ymin / step) * step; y <= ymax; y += step) {
    el("line", { x1: xmin, y1: y, x2: xmax, y2: y, class: Math.abs(y) < 1e-9 ? "axis" : "",
      "vector-effect": "non-scaling-stroke" }, grid);
    const [, sy] = toScreen(0, y);
    el("text", { x: 2, y: sy - 2, class: "lbl" }, labels).textContent = `${+y.toFixed(2)} m`;
  }
}

function drawRobots() {
  const robots = $("robots"), trails = $("trails"), labels = $("labels");
  const r = 5 / view.scale;  // a 5 px marker: the ellipse, not the marker, is the uncertainty
  const keep = new Set();
  for (const [id, p] of shownPoses()) {
    keep.add(String(id));
    const link = state.robots.get(id) || {};
    const g = keyed(robots, "robot", id, () => {
      const g = el("g", { class: "robot" });
      el("circle", { class: "body", fill: color(id) }, g);
      el("ellipse", { class: "cov", fill: color(id), stroke: color(id) }, g);
      el("line", { class: "heading" }, g);
      return g;
    });
    g.dataset.x = p.x;
    g.dataset.y = p.y;
    g.dataset.yaw = p.yaw;
    g.dataset.state = link.state || "online";
    g.setAttribute("transform", `translate(${p.x} ${p.y})`);
    const e = ellipse(p.cov, 0, 1, 4);
    const [body, cov, head] = g.children;
    cov.setAttribute("rx", e.rx);
    cov.setAttribute("ry", e.ry);
    cov.setAttribute("transform", `rotate(${e.deg})`);
    body.setAttribute("r", r);
    head.setAttribute("x2", 2 * r * Math.cos(p.yaw));
    head.setAttribute("y2", 2 * r * Math.sin(p.yaw));
    const line = keyed(trails, "trail", id, () => el("polyline", { class: "trail", stroke: color(id) }));
    line.setAttribute("points", (state.trails.get(id) || []).map((q) => `${q[0]},${q[1]}`).join(" "));
    const [sx, sy] = toScreen(p.x, p.y);
    const tag = keyed(labels, "tag", id, () => {
      const t = el("text", { class: "tag", fill: color(id) });
      t.textContent = `${id}`;
      return t;
    });
    tag.setAttribute("x", sx + 8);
    tag.setAttribute("y", sy - 8);
  }
  prune(robots, "robot", keep);
  prune(trails, "trail", keep);
  prune(labels, "tag", keep);
}

function drawGhosts() {
  const ghosts = $("ghosts"), keep = new Set();
  const r = 5 / view.scale;
  if (state.truth) {
    for (const [id, t] of Object.entries(state.truth.robots)) {
      keep.add(id);
      const g = keyed(ghosts, "truth", id, () => {
        const g = el("g", { class: "ghost" });
        el("circle", {}, g);
        el("line", {}, g);
        return g;
      });
      g.dataset.x = t[0];
      g.dataset.y = t[1];
      g.setAttribute("transform", `translate(${t[0]} ${t[1]})`);
      g.children[0].setAttribute("r", r);
      g.children[1].setAttribute("x2", 2 * r * Math.cos(t[2]));
      g.children[1].setAttribute("y2", 2 * r * Math.sin(t[2]));
    }
  }
  prune(ghosts, "truth", keep);
}

function drawLandmarks() {
  const layer = $("landmarks"), keep = new Set();
  const s = 8 / view.scale;  // an 8 px square
  for (const l of state.landmarks) {
    keep.add(String(l.id));
    const g = keyed(layer, "landmark", l.id, () => {
      const g = el("g", { class: "landmark" });
      el("ellipse", { class: "cov" }, g);
      el("rect", {}, g);
      return g;
    });
    g.dataset.x = l.x;
    g.dataset.y = l.y;
    g.dataset.surveyed = l.surveyed ? "true" : "false";
    g.setAttribute("transform", `translate(${l.x} ${l.y})`);
    const e = ellipse(l.cov, 0, 1, 3);
    g.children[0].setAttribute("rx", e.rx);
    g.children[0].setAttribute("ry", e.ry);
    g.children[0].setAttribute("transform", `rotate(${e.deg})`);
    for (const [k, v] of Object.entries({ x: -s / 2, y: -s / 2, width: s, height: s })) {
      g.children[1].setAttribute(k, v);
    }
  }
  prune(layer, "landmark", keep);
}

function drawSightings() {
  const layer = $("sightings"), now = Date.now();
  state.sightings = state.sightings.filter((s) => s.until > now);
  layer.replaceChildren();
  for (const s of state.sightings) {
    const a = shownPoses().get(s.from), b = shownPoses().get(s.to);
    if (a && b) el("line", { class: "sighting", x1: a.x, y1: a.y, x2: b.x, y2: b.y }, layer);
  }
  if (state.sightings.length) dirty = true;  // fade them out
}

function cell(v, digits) {
  if (v === undefined || v === null) return "–";
  return typeof v === "number" && digits !== undefined ? v.toFixed(digits) : String(v);
}

function errorAt(id, truePose) {
  // The position error against the truth at the truth's own time: the estimate nearest that
  // instant on the robot's clock (the trail keeps robot_time), not the newest one.
  const trail = state.trails.get(id) || [];
  const at = state.truth.time;
  let best = null;
  for (const q of trail) {
    if (q[2] === undefined) continue;
    if (best === null || Math.abs(q[2] - at) < Math.abs(best[2] - at)) best = q;
  }
  if (best === null || Math.abs(best[2] - at) > 0.5) return undefined;
  return Math.hypot(best[0] - truePose[0], best[1] - truePose[1]);
}

function drawTable() {
  const body = $("table").tBodies[0];
  const ids = [...new Set([...state.robots.keys(), ...state.poses.keys()])].sort((a, b) => a - b);
  body.replaceChildren();
  for (const id of ids) {
    const r = state.robots.get(id) || {}, p = state.poses.get(id);
    const t = state.truth && state.truth.robots[String(id)];
    const sd = p ? Math.sqrt(Math.max((p.cov[0] + p.cov[4]) / 2, 0)) : undefined;
    const err = t ? errorAt(id, t) : undefined;
    const tr = document.createElement("tr");
    tr.dataset.robot = id;
    tr.dataset.state = r.state || "online";
    const nf = state.noFix.get(id);
    if (nf) {
      tr.dataset.fix = "none";
      tr.title = nf.reason || "";
    }
    const vals = [id, nf ? nf.status : r.state, r.lqi, r.rssi_dbm, r.battery_mv !== undefined ? r.battery_mv / 1000 : undefined,
      r.messages, r.lost, r.age_s, sd, err];
    const digits = [undefined, undefined, undefined, 1, 2, undefined, undefined, 1, 3, 2];
    vals.forEach((v, i) => {
      const td = document.createElement("td");
      td.textContent = cell(v, digits[i]);
      if (i === 0) td.style.color = color(id);
      tr.appendChild(td);
    });
    body.appendChild(tr);
  }
}

function drawStatus() {
  const s = state.status;
  if (!s) return;
  const c = s.counters || {}, f = c.feed || {}, p = c.parser || {}, cl = c.client || {};
  const errors = (p.bad_fcs || 0) + (p.stale_partial || 0) + (cl.undecodable || 0);
  $("status").textContent =
    `radio ${s.phase} · frames ${cl.frames_in || 0} · errors ${errors} · p99 ${f.latency_p99_ms ?? "–"} ms` +
    ` · clients ${(c.server || {}).clients ?? 0} · robots ${s.robots.online} online, ${s.robots.stale} stale, ${s.robots.offline} offline`;
}

function render() {
  if (view.auto) fit();
  const w = svg.clientWidth || 800, h = svg.clientHeight || 600;
  $("world").setAttribute("transform",
    `translate(${w / 2} ${h / 2}) scale(${view.scale} ${-view.scale}) translate(${-view.cx} ${-view.cy})`);
  drawGrid();
  drawLandmarks();
  drawGhosts();
  drawRobots();
  drawSightings();
  for (const x of window.zigloc.extensions) if (x.draw) x.draw();
  const now = Date.now();
  if (now - lastTable >= TABLE_PERIOD_MS) {
    lastTable = now;
    drawTable();
    drawStatus();
  } else if (!tableTimer) {
    tableTimer = setTimeout(() => { tableTimer = null; dirty = true; }, TABLE_PERIOD_MS);
  }
}
let lastTable = 0, tableTimer = null;

function frame() {
  if (dirty) {
    dirty = false;
    render();
    window.zigloc.frames += 1;
  }
  requestAnimationFrame(frame);
}

// --- pan and zoom ----------------------------------------------------------------------------
svg.addEventListener("wheel", (ev) => {
  ev.preventDefault();
  const k = Math.exp(-ev.deltaY * 0.0015);
  const w = svg.clientWidth, h = svg.clientHeight;
  const wx = view.cx + (ev.offsetX - w / 2) / view.scale, wy = view.cy - (ev.offsetY - h / 2) / view.scale;
  view.scale *= k;
  view.cx = wx - (ev.offsetX - w / 2) / view.scale;
  view.cy = wy + (ev.offsetY - h / 2) / view.scale;
  view.auto = false;
  dirty = true;
}, { passive: false });
let drag = null;
svg.addEventListener("mousedown", (ev) => { drag = [ev.clientX, ev.clientY]; });
window.addEventListener("mouseup", () => { drag = null; });
window.addEventListener("mousemove", (ev) => {
  if (!drag) return;
  view.cx -= (ev.clientX - drag[0]) / view.scale;
  view.cy += (ev.clientY - drag[1]) / view.scale;
  drag = [ev.clientX, ev.clientY];
  view.auto = false;
  dirty = true;
});
svg.addEventListener("dblclick", () => { view.auto = true; dirty = true; });
window.zigloc.fitTo = (pts) => { fitPoints(pts); view.auto = false; dirty = true; };
window.zigloc.fitAll = () => { view.auto = true; dirty = true; };
window.addEventListener("resize", () => { dirty = true; });

connect();
requestAnimationFrame(frame);
