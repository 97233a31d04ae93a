// zigloc web map, the site: the floor plan under everything, the zones with their occupants,
// and a time scrubber that replays the stored pose history (GET history?at=T). Hooks into
// app.js through window.zigloc.extensions. The plan image is placed by the SITE object's
// matrix (pixels, v down -> map metres); each reference point is drawn at its map position
// with data-refpoint, data-x, data-y (metres) and data-u, data-v (pixels), so tests can check
// the image lies where the reference points say.
"use strict";

(() => {
  const Z = window.zigloc, SVGNS = "http://www.w3.org/2000/svg";
  const SCRUB_HOURS = 6;           // the scrubber reaches this far back (or to the oldest row)
  const SPAN_PERIOD_MS = 5000;     // how often the stored span is refreshed
  const $ = (id) => document.getElementById(id);
  const site = { plan: null, zones: [], occupancy: new Map(), replayAt: null };
  Z.site = site;

  function el(tag, attrs, parent) {
    const e = document.createElementNS(SVGNS, tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (parent) parent.appendChild(e);
    return e;
  }

  function handle(o) {
    if (o.class === "SITE") {
      const planChanged = JSON.stringify(o.floorplan || null) !== JSON.stringify(site.plan);
      site.plan = o.floorplan || null;
      const zonesChanged = JSON.stringify((o.zones || []).map((z) => [z.name, z.points])) !==
        JSON.stringify(site.zones.map((z) => [z.name, z.points]));
      site.zones = o.zones || [];
      if (zonesChanged) buildZones();
      site.occupancy = new Map(site.zones.map((z) => [z.name, z.robots || []]));
      if (planChanged) drawPlan();
      drawZoneTable();
    } else if (o.class === "ZONE") {
      const occ = site.occupancy.get(o.zone) || [];
      const rest = occ.filter((r) => r !== o.robot);
      site.occupancy.set(o.zone, o.event === "entered" ? [...rest, o.robot].sort((a, b) => a - b) : rest);
      drawZoneTable();
    }
  }

  function drawPlan() {
    const layer = $("plan");
    layer.replaceChildren();
    const p = site.plan;
    if (!p) return;
    const img = el("image", {
      href: p.url, width: p.width_px, height: p.height_px, preserveAspectRatio: "none",
      transform: `matrix(${p.matrix.join(" ")})`, id: "plan-image",
    }, layer);
    img.dataset.corners = JSON.stringify(p.corners);
    p.reference_points.forEach((r, i) => {
      const g = el("g", { class: "refpoint" }, layer);
      g.dataset.refpoint = i + 1;
      g.dataset.x = r.map[0];
      g.dataset.y = r.map[1];
      g.dataset.u = r.pixel[0];
      g.dataset.v = r.pixel[1];
      g.setAttribute("transform", `translate(${r.map[0]} ${r.map[1]})`);
      el("circle", { r: 0.06 }, g);
    });
  }

  const zoneEls = new Map();  // name -> {poly, label}: built when the zones change, then updated

  function buildZones() {
    const layer = $("zones"), labels = $("zonelabels");
    layer.replaceChildren();
    labels.replaceChildren();
    zoneEls.clear();
    for (const z of site.zones) {
      const poly = el("polygon", { points: z.points.map((q) => q.join(",")).join(" "), class: "zone" }, layer);
      poly.dataset.zone = z.name;
      const label = el("text", { class: "zonelabel" }, labels);
      const cx = z.points.reduce((s, q) => s + q[0], 0) / z.points.length;
      const cy = z.points.reduce((s, q) => s + q[1], 0) / z.points.length;
      zoneEls.set(z.name, { poly, label, cx, cy });
    }
  }

  function draw() {
    const m = $("world").getCTM();
    for (const [name, { poly, label, cx, cy }] of zoneEls) {
      const occ = site.occupancy.get(name) || [];
      poly.dataset.occupants = occ.join(",");
      poly.dataset.occupied = occ.length ? "true" : "false";
      if (m) {
        label.setAttribute("x", m.a * cx + m.c * cy + m.e);
        label.setAttribute("y", m.b * cx + m.d * cy + m.f);
      }
      label.textContent = occ.length ? `${name} · ${occ.join(", ")}` : name;
    }
    const r = 6 / Z.view.scale;
    for (const g of $("plan").querySelectorAll(".refpoint circle")) g.setAttribute("r", r);
  }

  function points() {
    const pts = [];
    if (site.plan) pts.push(...site.plan.corners);
    for (const z of site.zones) pts.push(...z.points);
    return pts;
  }

  function drawZoneTable() {
    const body = $("zonetable").tBodies[0];
    body.replaceChildren();
    for (const z of site.zones) {
      const tr = document.createElement("tr");
      tr.dataset.zone = z.name;
      const occ = site.occupancy.get(z.name) || [];
      for (const v of [z.name, occ.length ? occ.join(", ") : "–"]) {
        const td = document.createElement("td");
        td.textContent = v;
        tr.appendChild(td);
      }
      body.appendChild(tr);
    }
    $("zonetable").hidden = !site.zones.length;
    Z.redraw();
  }

  // --- the time scrubber ----------------------------------------------------------------------
  const scrub = $("scrub"), label = $("scrub-time"), map = $("map");
  let span = null, seq = 0;

  async function refreshSpan() {
    try {
      const r = await fetch(new URL("history?at=now&span=1", location.href));
      if (!r.ok) { $("scrubber").hidden = true; return; }
      const j = await r.json();
      span = j.span;
      if (!span) return;
      $("scrubber").hidden = false;
      const now = Date.now() / 1000;
      scrub.min = Math.max(span[0], now - SCRUB_HOURS * 3600);
      scrub.max = Math.max(span[1], +scrub.min + 1);
      if (site.replayAt === null) scrub.value = scrub.max;
    } catch (e) { /* the daemon is away; the connection status says so */ }
  }

  async function replay(t) {
    const mine = ++seq;
    const r = await fetch(new URL(`history?at=${t}`, location.href));
    if (!r.ok || mine !== seq) return;
    const j = await r.json();
    const poses = new Map();
    for (const p of j.poses) {
      const c = p.cov;
      poses.set(p.robot, { ...p, cov: [c[0], c[1], 0, c[2], c[3], 0, 0, 0, p.yaw_sd ** 2] });
    }
    Z.state.replay = poses;
    site.replayAt = t;
    map.dataset.replayAt = t;
    label.textContent = new Date(t * 1000).toLocaleString();
    $("live").disabled = false;
    Z.redraw();
  }

  function goLive() {
    seq++;
    Z.state.replay = null;
    site.replayAt = null;
    delete map.dataset.replayAt;
    label.textContent = "live";
    $("live").disabled = true;
    if (span) scrub.value = scrub.max;
    Z.redraw();
  }

  scrub.addEventListener("input", () => replay(+scrub.value));
  $("live").addEventListener("click", goLive);
  $("fit-plan").addEventListener("click", () => {
    const pts = site.plan ? site.plan.corners : points();
    if (pts.length) Z.fitTo(pts);
  });
  $("fit-all").addEventListener("click", () => Z.fitAll());
  Z.replay = replay;
  Z.goLive = goLive;
  Z.extensions.push({ handle, draw, points });
  refreshSpan();
  setInterval(refreshSpan, SPAN_PERIOD_MS);
})();
