// Revisit operator console: plain JS, no build step, nothing downloaded.
// Map: SVG in ENU metres, svg x = east, svg y = -north (north up).
"use strict";

const S = { info: null, site: null, planner: null, telemetry: null, flown: [], result: null,
            bounds: null, mode: "live", ws: null };
const $ = (id) => document.getElementById(id);
const NS = "http://www.w3.org/2000/svg";

function fmt(v, d = 1, unit = "") { return (v === null || v === undefined || Number.isNaN(v)) ? "–" : Number(v).toFixed(d) + unit; }
function pts(list) { return (list || []).map((p) => `${p[0]},${-p[1]}`).join(" "); }
function el(tag, attrs, parent) {
  const e = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}
function clear(node) { while (node.firstChild) node.removeChild(node.firstChild); }
function timeStr(t) { return t ? new Date(t * 1000).toLocaleTimeString() : ""; }

// 2D convex hull (monotone chain) of [[x, y, ...], ...] -> [[x, y], ...]
function hull2d(points) {
  const p = points.map((q) => [q[0], q[1]]).sort((a, b) => a[0] - b[0] || a[1] - b[1]);
  if (p.length < 3) return p;
  const cross = (o, a, b) => (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
  const lo = [], up = [];
  for (const q of p) { while (lo.length >= 2 && cross(lo[lo.length - 2], lo[lo.length - 1], q) <= 0) lo.pop(); lo.push(q); }
  for (let i = p.length - 1; i >= 0; i--) { const q = p[i]; while (up.length >= 2 && cross(up[up.length - 2], up[up.length - 1], q) <= 0) up.pop(); up.push(q); }
  up.pop(); lo.pop();
  return lo.concat(up);
}

// ---------------------------------------------------------------- map extent
function growBounds(list) {
  for (const p of list || []) {
    if (!p) continue;
    if (!S.bounds) S.bounds = [p[0], p[1], p[0], p[1]];
    const b = S.bounds;
    b[0] = Math.min(b[0], p[0]); b[1] = Math.min(b[1], p[1]); b[2] = Math.max(b[2], p[0]); b[3] = Math.max(b[3], p[1]);
  }
}
function fitMap() {
  let b = S.site && S.site.bounds_enu ? S.site.bounds_enu.slice() : null;
  if (S.bounds) {
    b = b ? [Math.min(b[0], S.bounds[0]), Math.min(b[1], S.bounds[1]), Math.max(b[2], S.bounds[2]), Math.max(b[3], S.bounds[3])] : S.bounds.slice();
  }
  if (!b) return;
  const pad = Math.max(10, 0.05 * Math.max(b[2] - b[0], b[3] - b[1]));
  const w = b[2] - b[0] + 2 * pad, h = b[3] - b[1] + 2 * pad;
  $("map").setAttribute("viewBox", `${b[0] - pad} ${-b[3] - pad} ${w} ${h}`);
  S.extent = Math.max(w, h);
  $("map-scale").textContent = `${Math.round(b[2] - b[0])} m × ${Math.round(b[3] - b[1])} m`;
  drawVehicle();
}

// ---------------------------------------------------------------- drawing
function drawSite() {
  const site = S.site;
  const g = $("layer-site"), fp = $("layer-footprints");
  clear(g); clear(fp);
  if (!site) return;
  const [x0, y0, x1, y1] = site.bounds_enu;
  if (site.image_png_b64) {
    const img = el("image", { x: x0, y: -y1, width: x1 - x0, height: y1 - y0, preserveAspectRatio: "none", id: "site-image" }, g);
    img.setAttribute("href", `data:${site.image_mime || "image/png"};base64,${site.image_png_b64}`);
  } else {
    el("rect", { x: x0, y: -y1, width: x1 - x0, height: y1 - y0, fill: "#171c21" }, g);
  }
  for (const poly of site.footprints || []) el("polygon", { points: pts(poly), class: "footprint" }, fp);
  fitMap();
}

function drawHulls(hulls) {
  const g = $("layer-hulls");
  clear(g);
  for (const h of hulls || []) {
    const ring = hull2d(h.vertices || []);
    growBounds(ring);
    const poly = el("polygon", { points: pts(ring), class: "hull", "data-id": h.id }, g);
    const t = el("title", {}, poly);
    t.textContent = `${h.id}: ${fmt(h.volume_m3, 0)} m³`;
    const c = h.centroid_enu || ring.reduce((a, p) => [a[0] + p[0] / ring.length, a[1] + p[1] / ring.length], [0, 0]);
    const label = el("text", { x: c[0], y: -c[1], "text-anchor": "middle", class: "hull-label",
                                style: `font-size: ${((S.extent || 200) / 45).toFixed(2)}px` }, g);
    label.textContent = h.id;
  }
}

function drawFlown(segments) {
  const g = $("layer-flown");
  clear(g);
  for (const seg of segments) {
    growBounds(seg);
    const line = el("polyline", { points: pts(seg), class: "path flown" }, g);
    if (g.childNodes.length === 1) line.id = "flown-path";
  }
}

function appendFlown(p) {
  let line = $("flown-path");
  if (!line) line = el("polyline", { points: "", class: "path flown", id: "flown-path" }, $("layer-flown"));
  const before = line.getAttribute("points") || "";
  line.setAttribute("points", (before ? before + " " : "") + `${p[0]},${-p[1]}`);
}

function drawPlanner() {
  const s = S.planner;
  if (!s) return;
  $("prior-path").setAttribute("points", pts(s.prior_path));
  $("planned-path").setAttribute("points", pts(s.planned_path));
  growBounds(s.prior_path); growBounds(s.planned_path);
  if (s.flown_path && s.flown_path.length) { S.flown = s.flown_path.slice(); drawFlown([S.flown]); }
  const gv = $("layer-views");
  clear(gv);
  const r = (S.extent || 200) / 250;
  for (const v of s.views || []) {
    el("circle", { cx: v.position_enu[0], cy: -v.position_enu[1], r: r,
                   class: "view" + (v.flown ? " flown-view" : "") + (v.source === "realtime" ? " realtime" : "") }, gv);
  }
  drawHulls(s.hulls);
  $("target").setAttribute("points", s.target ? pts(hull2d(s.target.vertices || [])) : "");
  const tb = $("timings").tBodies[0];
  tb.innerHTML = "";
  for (const [k, v] of Object.entries(s.timings || {})) {
    const tr = tb.insertRow(); tr.insertCell().textContent = k; tr.insertCell().textContent = fmt(v * 1000, 1, " ms");
  }
  const nFlown = (s.views || []).filter((v) => v.flown).length;
  $("plan-counts").textContent = `${(s.views || []).length} views (${nFlown} flown), ${(s.hulls || []).length} change hulls` +
    (s.target ? `, target ${s.target.id}` : "");
  const ol = $("decisions");
  ol.innerHTML = "";
  for (const d of (s.decisions || []).slice(-200).reverse()) { const li = document.createElement("li"); li.textContent = d; ol.appendChild(li); }
  fitMap();
}

function drawVehicle() {
  const t = S.telemetry, v = $("vehicle");
  if (!t || !t.position_enu) { v.setAttribute("visibility", "hidden"); return; }
  const size = (S.extent || 200) / 60;
  v.setAttribute("transform", `translate(${t.position_enu[0]},${-t.position_enu[1]}) rotate(${t.heading_deg || 0}) scale(${size})`);
  v.setAttribute("visibility", "visible");
}

function drawTelemetry() {
  const t = S.telemetry;
  if (!t) return;
  $("st-state").textContent = t.state || "–";
  $("st-battery").textContent = t.battery_pct == null ? "–" : `${fmt(t.battery_pct, 0)} %` + (t.battery_v ? ` ${fmt(t.battery_v, 1)} V` : "");
  $("st-gnss").textContent = (t.gnss_fix || "–") + (t.gnss_sats != null ? ` · ${t.gnss_sats} sats` : "") + (t.hdop != null ? ` · hdop ${fmt(t.hdop, 1)}` : "");
  $("st-link").textContent = t.link_quality == null ? "–" : `${fmt(100 * t.link_quality, 0)} %`;
  $("st-armed").textContent = t.armed ? (t.in_air ? "armed · in air" : "armed") : "disarmed";
  $("st-item").textContent = t.mission_index == null ? "–" : `${t.mission_index}` + (t.mission_count ? ` / ${t.mission_count}` : "");
  $("st-alt").textContent = t.position_enu ? fmt(t.position_enu[2], 1, " m") : "–";
  drawVehicle();
}

function setImage(kind, v, meta) {
  const img = $("img-" + kind);
  if (!img || !v) return;
  img.src = `/api/image/${kind}?v=${v}`;
  if (kind === "frame" && meta) {
    $("frame-caption").textContent = `view ${meta.view_id} · seq ${meta.seq}`;
  }
  if (kind !== "frame" && meta && meta.stats) {
    $("frame-stats").textContent = Object.entries(meta.stats).map(([k, x]) => `${k}: ${typeof x === "number" ? (Number.isInteger(x) ? x : fmt(x, 3)) : x}`).join(" · ");
  }
}

function addEvent(e) {
  const ol = $("events");
  const li = document.createElement("li");
  li.className = e.level || "info";
  li.textContent = `${timeStr(e.t)} ${e.kind && e.kind !== "log" ? "[" + e.kind + "] " : ""}${e.message}`;
  ol.insertBefore(li, ol.firstChild);
  while (ol.childNodes.length > 500) ol.removeChild(ol.lastChild);
}

function showAck(a) {
  const box = $("ack");
  box.className = "ack " + (a.accepted ? "ok" : "bad");
  box.textContent = `${a.command}: ${a.accepted ? "accepted" : "refused"}` + (a.state ? ` — state ${a.state}` : "") +
    (a.message ? ` — ${a.message}` : "");
  box.dataset.command = a.command; box.dataset.accepted = String(a.accepted);
}

// ---------------------------------------------------------------- result folder
function drawResult(r) {
  $("result-panel").hidden = false;
  $("commands").hidden = true;
  $("timings-panel").hidden = true;
  $("mode-banner").hidden = false;
  $("mode-banner").textContent = "result: " + r.folder;
  S.site = r.site; drawSite();
  drawFlown(r.flown || []);
  drawHulls(r.hulls);
  const tb = $("summary").tBodies[0];
  tb.innerHTML = "";
  const s = r.summary || {};
  const rows = [["scene", s.scene], ["views flown", s.views_flown], ["prior views", s.prior_views],
                ["path length", fmt(s.path_length_m, 0, " m")], ["flight time", fmt(s.flight_time_s, 0, " s")],
                ["changes", (s.changes || []).length]];
  for (const [k, v] of Object.entries(s.timing_s || {})) rows.push([k, fmt(v * 1000, 1, " ms")]);
  for (const [k, v] of rows) { const tr = tb.insertRow(); tr.insertCell().textContent = k; tr.insertCell().textContent = v == null ? "–" : v; }
  const ol = $("frame-list");
  ol.innerHTML = "";
  for (const f of r.frames || []) {
    const li = document.createElement("li");
    li.textContent = `view ${f.view_id} · seq ${f.seq}`;
    li.onclick = () => showResultFrame(f);
    ol.appendChild(li);
  }
  if ((r.frames || []).length) showResultFrame(r.frames[r.frames.length - 1]);
  const dl = $("decisions");
  dl.innerHTML = "";
  for (const rec of (r.records || []).slice().reverse()) {
    const li = document.createElement("li");
    const { t, kind, ...rest } = rec;
    li.textContent = `${timeStr(t)} ${kind} ${JSON.stringify(rest).slice(0, 200)}`;
    dl.appendChild(li);
  }
  fitMap();
}

function showResultFrame(f) {
  const url = (p) => p ? `/api/result/file?path=${encodeURIComponent(p)}` : "";
  $("img-frame").src = url(f.files.image);
  $("img-render").src = url(f.files.t1_render);
  $("img-mask").src = url(f.files.mask);
  $("frame-caption").textContent = `view ${f.view_id} · seq ${f.seq}`;
  const st = f.stats || {};
  $("frame-stats").textContent = Object.entries(st).filter(([k]) => !["view_id", "seq"].includes(k))
    .map(([k, x]) => `${k}: ${typeof x === "object" ? JSON.stringify(x) : x}`).join(" · ").slice(0, 400);
}

// ---------------------------------------------------------------- live feed
function showBus(ok) {
  const b = $("bus-state");
  b.hidden = false;
  b.textContent = ok ? "bus connected" : "no controller on the bus";
  b.className = "pill" + (ok ? "" : " off");
}

function applySnapshot(s) {
  S.mode = s.mode;
  if (s.mode === "result" && s.result) { drawResult(s.result); return; }
  showBus(!!s.bus_connected);
  S.site = s.site; drawSite();
  S.flown = s.flown || []; drawFlown([S.flown]);
  S.planner = s.planner; drawPlanner();
  S.telemetry = s.telemetry; drawTelemetry();
  for (const [k, v] of Object.entries(s.images || {})) if (v.v) setImage(k, v.v, k === "frame" ? s.frame : v);
  $("events").innerHTML = "";
  for (const e of s.events || []) addEvent(e);
  fitMap();
}

function onMessage(msg) {
  const d = msg.data;
  switch (msg.type) {
    case "snapshot": applySnapshot(d); break;
    case "resync": fetch("/api/state").then((r) => r.json()).then(applySnapshot); break;
    case "site": S.site = d; drawSite(); break;
    case "planner": S.planner = d; drawPlanner(); break;
    case "telemetry":
      S.telemetry = d.telemetry;
      if (d.point) { S.flown.push(d.point); appendFlown(d.point); const before = S.bounds && S.bounds.slice(); growBounds([d.point]); if (!before || before.some((x, i) => x !== S.bounds[i])) fitMap(); }
      drawTelemetry();
      break;
    case "image": setImage(d.kind, d.v, d.meta); break;
    case "event": addEvent(d); break;
    case "ack": showAck(d); break;
    case "bus": showBus(d.connected); break;
  }
}

function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/ws`);
  S.ws = ws;
  ws.onopen = () => { $("link-state").textContent = "console connected"; $("link-state").className = "pill"; };
  ws.onmessage = (ev) => onMessage(JSON.parse(ev.data));
  ws.onclose = () => {
    $("link-state").textContent = "console disconnected"; $("link-state").className = "pill off";
    if (S.mode === "live") setTimeout(connect, 1000);
  };
}

// ---------------------------------------------------------------- commands
const CONFIRM = { start: "Start the mission? The vehicle arms and takes off.",
                  pause: "Pause the mission? The vehicle holds its position.",
                  resume: "Resume the mission from where it paused?",
                  abort: "Abort the mission? The vehicle returns to launch and lands." };

function ask(cmd) {
  const dlg = $("confirm");
  $("confirm-text").textContent = CONFIRM[cmd];
  $("confirm-ok").textContent = `Confirm ${cmd}`;
  dlg.dataset.cmd = cmd;
  dlg.returnValue = "";
  dlg.showModal();
}

async function send(cmd) {
  const box = $("ack");
  box.className = "ack wait"; box.textContent = `${cmd}: sent, waiting for the controller…`;
  box.dataset.command = cmd; box.dataset.accepted = "";
  const token = $("token").value || "";
  try {
    const r = await fetch("/api/command", { method: "POST", headers: { "Content-Type": "application/json", "X-Revisit-Token": token },
                                            body: JSON.stringify({ command: cmd }) });
    const body = await r.json();
    if (!r.ok) { box.className = "ack bad"; box.textContent = `${cmd}: ${body.error || r.status}`; box.dataset.accepted = "false"; return; }
    if (body.ack) showAck(body.ack);
    else { box.className = "ack bad"; box.textContent = `${cmd}: no acknowledgement from the controller`; box.dataset.accepted = "false"; }
  } catch (e) {
    box.className = "ack bad"; box.textContent = `${cmd}: ${e}`;
  }
}

function init() {
  for (const b of document.querySelectorAll("button.cmd")) b.addEventListener("click", () => ask(b.dataset.cmd));
  $("confirm").addEventListener("close", () => {
    const dlg = $("confirm");
    if (dlg.returnValue === "ok") send(dlg.dataset.cmd);
  });
  const m = location.hash.match(/token=([^&]+)/);
  if (m) $("token").value = decodeURIComponent(m[1]);
  fetch("/api/info").then((r) => r.json()).then((info) => {
    S.info = info;
    $("vehicle-name").textContent = `${info.prefix}/${info.vehicle} · ${info.config}`;
    $("token-row").hidden = !info.token_required;
    S.mode = info.mode;
    if (info.mode === "result") {
      fetch("/api/state").then((r) => r.json()).then(applySnapshot);
      $("link-state").textContent = "result folder"; $("link-state").className = "pill";
    } else connect();
  });
}

document.addEventListener("DOMContentLoaded", init);
