// freealign live view: reads the state from /events (Server-Sent Events) and draws it.
// window.freealignView exposes what was drawn, for tests and for the browser console.
"use strict";

const PALETTE = ["#d62728", "#1f77b4", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2",
                 "#17becf", "#bcbd22"];
const OWN_COLOUR = "#333333";
const FUSED_COLOUR = "#2ca02c";
const STALE_S = 3.0;

const view = {
  connected: false,
  updates: 0,          // snapshots rendered
  version: -1,         // the server state's version of the last one
  drawnBoxes: 0,       // boxes drawn by the last render
  drawn: { own: 0, fused: 0, collaborators: {} },
  colours: {},         // collaborator -> its colour (#rrggbb)
  snapshot: null,
};
window.freealignView = view;

let arrivedMs = 0;     // performance.now() when the last snapshot arrived
let extentM = 20;      // half-width of the BEV, metres

function fmt(value, digits) {
  return value === null || value === undefined ? "–" : Number(value).toFixed(digits);
}

function signed(value, digits) {
  if (value === null || value === undefined) return "–";
  return (value >= 0 ? "+" : "") + Number(value).toFixed(digits);
}

function colours(snapshot) {
  const ids = new Set(snapshot.links.map((link) => link.collaborator));
  if (snapshot.frame) Object.keys(snapshot.frame.collaborators).forEach((id) => ids.add(id));
  const map = {};
  [...ids].sort().forEach((id, k) => { map[id] = PALETTE[k % PALETTE.length]; });
  return map;
}

function sinceArrival() {
  return (performance.now() - arrivedMs) / 1000;
}

function cell(row, text, field, cls) {
  const td = document.createElement("td");
  td.textContent = text;
  td.dataset.field = field;
  td.className = cls ? `${cls} ${field}` : field;
  row.appendChild(td);
  return td;
}

function renderTable(snapshot, colour) {
  const body = document.querySelector("#links tbody");
  body.replaceChildren();
  if (snapshot.links.length === 0) {
    const row = document.createElement("tr");
    row.className = "empty";
    const td = document.createElement("td");
    td.colSpan = 12;
    td.textContent = `no pose update yet on freealign/${snapshot.agent}/poses`;
    row.appendChild(td);
    body.appendChild(row);
  }
  for (const link of snapshot.links) {
    const row = document.createElement("tr");
    row.dataset.collaborator = link.collaborator;
    row.className = link.success ? "accepted" : "rejected";
    const id = cell(row, "", "collaborator", "text");
    const swatch = document.createElement("span");
    swatch.className = "swatch";
    swatch.style.borderColor = colour[link.collaborator];
    id.append(swatch, link.collaborator);
    cell(row, link.success ? "accepted" : "rejected", "verdict", "text");
    cell(row, link.reason_code, "reason_code", "text").title = link.reason;
    cell(row, fmt(link.x_m, 2), "x_m");
    cell(row, fmt(link.y_m, 2), "y_m");
    cell(row, fmt(link.yaw_deg, 1), "yaw_deg");
    cell(row, link.clock_offset_s === null ? "–" : signed(1000 * link.clock_offset_s, 1),
         "clock_offset_ms");
    cell(row, fmt(link.lag_frames, 0), "lag_frames");
    cell(row, fmt(link.frames_tracked, 0), "frames_tracked");
    cell(row, fmt(link.evidence, 1), "evidence");
    cell(row, fmt(link.seq, 0), "seq");
    cell(row, "", "age_s");
    body.appendChild(row);
  }
  renderAges();
}

function renderAges() {
  const snapshot = view.snapshot;
  if (!snapshot) return;
  const extra = sinceArrival();
  for (const link of snapshot.links) {
    const row = document.querySelector(`#links tr[data-collaborator="${link.collaborator}"]`);
    if (!row) continue;
    const age = link.age_s + extra;
    row.querySelector("td.age_s").textContent = age.toFixed(1);
    row.classList.toggle("stale", age > STALE_S);
  }
  if (snapshot.frame) {
    const f = snapshot.frame;
    document.getElementById("frame").textContent =
      `frame ${f.seq}: ${f.own.boxes.length} own, ${f.fused.boxes.length} fused boxes; ` +
      `capture ${f.capture_time_s.toFixed(2)} s; age ${(f.age_s + extra).toFixed(1)} s`;
  }
}

function boxesOf(snapshot) {
  const f = snapshot.frame;
  if (!f) return { own: [], fused: [], collaborators: {} };
  return { own: f.own.boxes, fused: f.fused.boxes, collaborators: f.collaborators };
}

function chooseExtent(snapshot) {
  let far = 0;
  const b = boxesOf(snapshot);
  const all = [b.own, b.fused, ...Object.values(b.collaborators)];
  for (const boxes of all) {
    for (const box of boxes) far = Math.max(far, Math.abs(box[0]), Math.abs(box[1]));
  }
  for (const link of snapshot.links) {
    if (link.success && link.x_m !== null) {
      far = Math.max(far, Math.abs(link.x_m), Math.abs(link.y_m));
    }
  }
  const wanted = Math.max(20, Math.ceil((far + 5) / 10) * 10);
  // grow at once, shrink only when far too large: the picture does not breathe
  if (wanted > extentM || wanted < 0.6 * extentM) extentM = wanted;
}

function drawBox(ctx, box, toPx, style) {
  const [x, y, , l, w, , yaw] = box;
  const c = Math.cos(yaw), s = Math.sin(yaw);
  const corners = [[l / 2, w / 2], [l / 2, -w / 2], [-l / 2, -w / 2], [-l / 2, w / 2]]
    .map(([a, b]) => toPx(x + c * a - s * b, y + s * a + c * b));
  ctx.beginPath();
  corners.forEach(([u, v], k) => (k ? ctx.lineTo(u, v) : ctx.moveTo(u, v)));
  ctx.closePath();
  if (style.fill) { ctx.fillStyle = style.fill; ctx.fill(); }
  if (style.stroke) {
    ctx.strokeStyle = style.stroke;
    ctx.lineWidth = style.width || 1.5;
    ctx.setLineDash(style.dash || []);
    ctx.stroke();
    const [u0, v0] = toPx(x, y);
    const [u1, v1] = toPx(x + c * l / 2, y + s * l / 2);
    ctx.setLineDash([]);
    ctx.beginPath();
    ctx.moveTo(u0, v0);
    ctx.lineTo(u1, v1);
    ctx.stroke();
  }
}

function drawBev(snapshot, colour) {
  const canvas = document.getElementById("bev");
  const ratio = window.devicePixelRatio || 1;
  const size = canvas.clientWidth || 560;
  if (canvas.width !== Math.round(size * ratio)) {
    canvas.width = canvas.height = Math.round(size * ratio);
  }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  ctx.clearRect(0, 0, size, size);
  chooseExtent(snapshot);
  const half = size / 2, scale = (half - 18) / extentM;
  // x forward is up, y left is left
  const toPx = (x, y) => [half - y * scale, half - x * scale];

  const step = extentM <= 40 ? 10 : extentM <= 100 ? 20 : 50;
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillStyle = "#888";
  ctx.lineWidth = 1;
  for (let m = -Math.floor(extentM / step) * step; m <= extentM; m += step) {
    ctx.strokeStyle = m === 0 ? "#bbb" : "#e6e6e6";
    const [u] = toPx(0, m), [, v] = toPx(m, 0);
    ctx.beginPath(); ctx.moveTo(u, 0); ctx.lineTo(u, size); ctx.stroke();
    ctx.beginPath(); ctx.moveTo(0, v); ctx.lineTo(size, v); ctx.stroke();
    if (m !== 0) { ctx.fillText(`${m}`, 3, v - 2); ctx.fillText(`${m}`, u + 2, size - 4); }
  }
  ctx.fillText("x m ↑   y m ←", size - 84, 12);

  const b = boxesOf(snapshot);
  const drawn = { own: 0, fused: 0, collaborators: {} };
  for (const box of b.fused) {
    drawBox(ctx, box, toPx, { fill: "rgba(44, 160, 44, 0.28)", stroke: FUSED_COLOUR, width: 1 });
    drawn.fused += 1;
  }
  for (const box of b.own) {
    drawBox(ctx, box, toPx, { stroke: OWN_COLOUR, width: 2 });
    drawn.own += 1;
  }
  for (const id of Object.keys(b.collaborators).sort()) {
    drawn.collaborators[id] = 0;
    for (const box of b.collaborators[id]) {
      drawBox(ctx, box, toPx, { stroke: colour[id], dash: [4, 3], width: 2 });
      drawn.collaborators[id] += 1;
    }
  }
  // the agents: the ego at the origin, each accepted collaborator at its pose
  const marker = (x, y, yaw, fill, label) => {
    const [u, v] = toPx(x, y);
    const a = -yaw;  // screen angle of the heading (x up)
    ctx.save();
    ctx.translate(u, v);
    ctx.rotate(a);
    ctx.beginPath(); ctx.moveTo(0, -9); ctx.lineTo(6, 6); ctx.lineTo(-6, 6); ctx.closePath();
    ctx.fillStyle = fill; ctx.fill();
    ctx.restore();
    ctx.fillStyle = fill;
    ctx.font = "bold 12px system-ui, sans-serif";
    ctx.fillText(label, u + 9, v - 6);
  };
  for (const link of snapshot.links) {
    if (link.success && link.x_m !== null) {
      marker(link.x_m, link.y_m, link.yaw_deg * Math.PI / 180, colour[link.collaborator],
             link.collaborator);
    }
  }
  marker(0, 0, 0, OWN_COLOUR, snapshot.agent);
  view.drawn = drawn;
  view.drawnBoxes = drawn.own + drawn.fused +
    Object.values(drawn.collaborators).reduce((sum, n) => sum + n, 0);
}

function renderLegend(snapshot, colour) {
  const legend = document.getElementById("legend");
  const item = (stroke, fill, text) => {
    const span = document.createElement("span");
    const swatch = document.createElement("span");
    swatch.className = "swatch";
    swatch.style.borderColor = stroke;
    if (fill) swatch.style.background = fill;
    span.append(swatch, text);
    return span;
  };
  const items = [item(OWN_COLOUR, null, `own (${snapshot.agent})`),
                 item(FUSED_COLOUR, "rgba(44, 160, 44, 0.28)", "fused")];
  const aligned = snapshot.frame ? Object.keys(snapshot.frame.collaborators).sort() : [];
  for (const id of aligned) items.push(item(colour[id], null, `${id} aligned`));
  legend.replaceChildren(...items);
}

function renderStatus(snapshot) {
  const c = snapshot.counts;
  const status = document.getElementById("status");
  const state = view.connected ? "live" : "<span class=\"bad\">disconnected, retrying</span>";
  status.innerHTML = `${state} · ${c.poses} pose updates, ${c.fused} fused frames, ` +
    `<span class="${c.malformed ? "bad" : ""}">${c.malformed} malformed payloads</span>`;
  document.getElementById("error").textContent =
    snapshot.last_error ? `last malformed payload: ${snapshot.last_error}` : "";
}

function render(snapshot) {
  arrivedMs = performance.now();
  view.snapshot = snapshot;
  view.version = snapshot.version;
  document.getElementById("agent").textContent = snapshot.agent;
  document.title = `freealign view: ${snapshot.agent}`;
  const colour = colours(snapshot);
  view.colours = colour;
  renderStatus(snapshot);
  renderTable(snapshot, colour);
  drawBev(snapshot, colour);
  renderLegend(snapshot, colour);
  view.updates += 1;
}

function connect() {
  const events = new EventSource("events");
  events.onopen = () => { view.connected = true; };
  events.onerror = () => {
    view.connected = false;
    if (view.snapshot) renderStatus(view.snapshot);
  };
  events.onmessage = (message) => {
    view.connected = true;
    render(JSON.parse(message.data));
  };
}

setInterval(renderAges, 250);
connect();
