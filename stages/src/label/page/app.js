// affmap label: the page. Plain JavaScript, no libraries; everything it draws comes from the
// local affmap process (see stages/src/label/server.rs for the API).
"use strict";

const $ = (id) => document.getElementById(id);
const BOUNDS = ["x_min", "x_max", "y_min", "y_max", "z_min", "z_max", "theta_min", "theta_max"];
const TAU = 2 * Math.PI;

const ed = {
  session: null,   // /api/session
  files: [],       // [{key, path, prefix, version, rows: [record]}]; rows edited in place
  loaded: [],      // per file: JSON of its rows as on disk
  undo: [],        // snapshots of every file's rows
  redo: [],        // snapshots undone, newest last; any new edit clears them
  scene: null,     // /api/scene/<n>
  sceneIndex: 0,
  affordance: null,
  slice: null,     // [zlo, zhi] map-frame metres, or null for every height
  selected: null,  // {key, index} of a box
  suggestion: null,// index of a selected suggestion
  handled: {},     // "scene|affordance" -> Set of suggestion indices accepted or rejected
  drag: null,
  view: null,      // {scale, x0, y0, ox, oy}; zoomed and panned from `fit`
  fit: null,       // the view that shows the whole room
  busy: false,
};
window.labelEditor = ed;

function message(text, kind) {
  const m = $("message");
  m.textContent = text || "";
  m.className = kind || "";
}

async function api(path, body) {
  const opts = body === undefined ? {} : {
    method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body),
  };
  const r = await fetch(path, opts);
  let j = null;
  try { j = await r.json(); } catch (e) { j = { error: `${r.status} ${r.statusText}` }; }
  return { status: r.status, body: j };
}

// ---- geometry -------------------------------------------------------------------------------

function toScreen(x, y) {
  const v = ed.view;
  return [v.ox + (x - v.x0) * v.scale, v.oy - (y - v.y0) * v.scale];
}
function toMap(px, py) {
  const v = ed.view;
  return [v.x0 + (px - v.ox) / v.scale, v.y0 + (v.oy - py) / v.scale];
}
ed.toScreen = toScreen;

function fitView() {
  const c = $("plan");
  const [lo, hi] = ed.scene.room;
  const pad = 0.3;
  const w = hi[0] - lo[0] + 2 * pad, h = hi[1] - lo[1] + 2 * pad;
  const scale = Math.min(c.width / w, c.height / h);
  ed.view = {
    scale, x0: lo[0] - pad, y0: lo[1] - pad,
    ox: (c.width - w * scale) / 2, oy: c.height - (c.height - h * scale) / 2,
  };
  ed.fit = { ...ed.view };
}

// Zoom by `factor` keeping the map point under canvas pixel (px, py) where it is; from a
// quarter of the whole room's scale to 40 times it.
function zoomAt(factor, px, py) {
  const v = ed.view, [mx, my] = toMap(px, py);
  const scale = Math.min(ed.fit.scale * 40, Math.max(ed.fit.scale / 4, v.scale * factor));
  v.scale = scale;
  v.ox = px - (mx - v.x0) * scale;
  v.oy = py + (my - v.y0) * scale;
  redraw();
}
function zoomCentre(factor) { const c = $("plan"); zoomAt(factor, c.width / 2, c.height / 2); }
function panBy(dpx, dpy) { ed.view.ox += dpx; ed.view.oy += dpy; redraw(); }
ed.zoomAt = zoomAt;
ed.toMap = toMap;

function gridToMap(gx, gy) {
  const m = ed.scene.map_from_grid;
  return [m[0] * gx + m[1] * gy + m[2], m[3] * gx + m[4] * gy + m[5]];
}

// ---- the room ------------------------------------------------------------------------------

// How far past the room's grid a box may reach (half a voxel and the split's tolerance).
const ROOM_SLACK = 0.1;
const AXES = ["x", "y", "z"];

// A rectangle [x0, x1, y0, y1] clipped to the room: null when none of it is inside.
function clipToRoom(rect) {
  const [lo, hi] = ed.scene.room;
  const out = [Math.max(rect[0], lo[0]), Math.min(rect[1], hi[0]),
    Math.max(rect[2], lo[1]), Math.min(rect[3], hi[1])];
  return out[1] - out[0] < 0.05 || out[3] - out[2] < 0.05 ? null : out;
}

// Why a box bound (index k of BOUNDS, value v) is past the room's walls, or null.
function pastTheRoom(k, v) {
  if (k >= 6 || v === null || !Number.isFinite(v)) return null;
  const [lo, hi] = ed.scene.room, a = Math.floor(k / 2);
  const span = `the room spans ${AXES[a]} ${lo[a].toFixed(2)}–${hi[a].toFixed(2)} m`;
  if (v > hi[a] + ROOM_SLACK) return `${v} is ${(v - hi[a]).toFixed(2)} m past the room's wall at ${AXES[a]} ${hi[a].toFixed(2)} (${span}): a box must lie within the room`;
  if (v < lo[a] - ROOM_SLACK) return `${v} is ${(lo[a] - v).toFixed(2)} m past the room's wall at ${AXES[a]} ${lo[a].toFixed(2)} (${span}): a box must lie within the room`;
  return null;
}

// A typed θ bound: the facing range is the arc from θ min counter-clockwise to θ max, so
// typing either end moves only that end and keeps the other: the same range whichever end is
// typed first (an end typed onto the other gives the full turn only when typed as such).
function typedTheta(bounds, k, v) {
  const [t0, t1] = [bounds[6], bounds[7]];
  const arc = (a) => ((a % TAU) + TAU) % TAU;
  if (k === 6) {
    const w = arc(t1 - v);
    return [v, v + (w === 0 && t1 !== v ? TAU : w)];
  }
  const w = arc(v - t0);
  return [t0, t0 + (w === 0 && v !== t0 ? TAU : w)];
}
ed.typedTheta = typedTheta;

function facing(theta) { return [-Math.sin(theta), Math.cos(theta)]; }
function thetaOf(dx, dy) { return ((Math.atan2(-dx, dy) % TAU) + TAU) % TAU; }

// ---- state ----------------------------------------------------------------------------------

function snapshot() { return JSON.stringify(ed.files.map((f) => f.rows)); }
function pushUndo() { ed.undo.push(snapshot()); if (ed.undo.length > 200) ed.undo.shift(); ed.redo = []; }
function undo() {
  const s = ed.undo.pop();
  if (!s) { message("nothing to undo", "ok"); return; }
  ed.redo.push(snapshot()); restore(s); ed.selected = null; message("undone", "ok"); redraw();
}
function redo() {
  const s = ed.redo.pop();
  if (!s) { message("nothing to redo", "ok"); return; }
  ed.undo.push(snapshot()); restore(s); ed.selected = null; message("redone", "ok"); redraw();
}
function restore(s) { const rows = JSON.parse(s); ed.files.forEach((f, i) => { f.rows = rows[i]; }); }

function fileOfScene(sceneId) {
  // The file that already holds the scene's rows, else the first file of its source.
  let first = null;
  for (const f of ed.files) {
    if (!sceneId.startsWith(f.prefix)) continue;
    const name = sceneId.slice(f.prefix.length);
    if (f.rows.some((r) => r.scene === name)) return f;
    if (first === null) first = f;
  }
  return first;
}

// The room's boxes of the chosen affordance (`mine`), or of every other one.
function boxesOf(mine) {
  const out = [];
  for (const f of ed.files) {
    if (!ed.scene.id.startsWith(f.prefix)) continue;
    const name = ed.scene.id.slice(f.prefix.length);
    f.rows.forEach((r, index) => {
      if (r.scene === name && (r.affordance === ed.affordance) === mine) out.push({ key: f.key, index, r });
    });
  }
  return out;
}
function boxesHere() { return boxesOf(true); }

ed.boxesHere = boxesHere;

// The room's boxes of every other affordance (drawn, not edited here).
function otherBoxesHere() { return boxesOf(false); }
ed.otherBoxesHere = otherBoxesHere;

// Each affordance's colour: the chosen one is always blue; the others take these in the
// session's order.
const OTHER_COLOURS = ["#c026d3", "#0d9488", "#ea580c", "#65a30d", "#be123c", "#7c3aed"];
function colourOf(affordance) {
  const list = ed.session.affordances.filter((a) => a !== ed.affordance);
  const k = list.indexOf(affordance);
  return OTHER_COLOURS[(k < 0 ? list.length : k) % OTHER_COLOURS.length];
}
ed.colourOf = colourOf;

function boxOf(sel) { return sel ? ed.files[sel.key].rows[sel.index] : null; }

function dirtyFiles() {
  return ed.files.filter((f, i) => JSON.stringify(f.rows) !== ed.loaded[i]);
}

// Check one record as the split would (the server runs the split's checks), then apply it.
// `apply(rows)` changes the file's rows; the record checked is rows[index] after it.
async function commit(key, index, apply, what) {
  const f = ed.files[key];
  const trial = JSON.parse(JSON.stringify(f.rows));
  apply(trial);
  if (index !== null) {
    const res = await api("/api/check", { key, row: index + 1, record: trial[index] });
    if (res.status !== 200) {
      message(`Refused (${what}): ${res.body.error}`, "error");
      redraw();
      return false;
    }
  }
  pushUndo();
  f.rows = trial;
  message(`${what}: done`, "ok");
  redraw();
  return true;
}

// ---- loading --------------------------------------------------------------------------------

async function loadSession() {
  const res = await api("/api/session");
  if (res.status !== 200) { message(res.body.error, "error"); return; }
  const s = res.body;
  ed.session = s;
  ed.files = s.files.map((f) => ({ key: f.key, path: f.path, prefix: f.prefix, version: f.version, rows: f.rows }));
  ed.loaded = ed.files.map((f) => JSON.stringify(f.rows));
  $("scene").innerHTML = s.scenes.map((x, i) => `<option value="${i}">${esc(x.id)}</option>`).join("");
  $("affordance").innerHTML = s.affordances.map((a) => `<option>${esc(a)}</option>`).join("");
  $("affordance-list").innerHTML = s.affordances.map((a) => `<option value="${esc(a)}">`).join("");
  ed.affordance = s.affordances[0];
  $("files").textContent = "Label files: " + ed.files.map((f) => f.path).join(", ");
  $("map-note").textContent = s.map.stage ? `Suggestions: stage ${s.map.stage}.` : `No suggestions: ${s.map.none}`;
  $("scene").value = String(s.first);
  await loadScene(s.first);
}

async function loadScene(i) {
  const res = await api(`/api/scene/${i}`);
  if (res.status !== 200) { message(res.body.error, "error"); return; }
  ed.scene = res.body;
  ed.sceneIndex = i;
  ed.selected = null;
  ed.suggestion = null;
  const z = ed.scene.level_z;
  const opts = [["", "every height (top view)"]];
  for (const [lo, hi] of [[-10, 0.4], [0.4, 0.8], [0.8, 1.2], [1.2, 2.0]]) {
    opts.push([`${lo},${hi}`, `${lo < -1 ? "floor" : lo.toFixed(1)}–${hi.toFixed(1)} m`]);
  }
  z.forEach((v, k) => {
    const half = ed.scene.voxel / 2;
    opts.push([`${v - half},${v + half}`, `level ${k}: z ${v.toFixed(2)} m`]);
  });
  $("slice").innerHTML = opts.map(([v, t]) => `<option value="${v}">${esc(t)}</option>`).join("");
  ed.slice = null;
  fitView();
  redraw();
  document.body.dataset.scene = ed.scene.id;
}

function esc(s) {
  return String(s).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c]));
}

// ---- drawing --------------------------------------------------------------------------------

function redraw() {
  if (!ed.scene) return;
  const c = $("plan"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  drawCells(g);
  if ($("show-points").checked) drawPoints(g);
  if ($("show-suggestions").checked) drawSuggestions(g);
  if ($("show-all").checked) drawOtherBoxes(g);
  drawBoxes(g);
  if (ed.drag && ed.drag.mode === "draw") {
    const [ax, ay] = toScreen(ed.drag.x0, ed.drag.y0), [bx, by] = toScreen(ed.drag.x1, ed.drag.y1);
    g.setLineDash([4, 3]); g.strokeStyle = "#1d4ed8"; g.strokeRect(ax, ay, bx - ax, by - ay); g.setLineDash([]);
  }
  panels();
  const d = dirtyFiles();
  $("dirty").textContent = d.length ? `unsaved: ${d.map((f) => f.path).join(", ")}` : "";
}

function inSlice(z) { return !ed.slice || (z >= ed.slice[0] && z <= ed.slice[1]); }

function drawCells(g) {
  const s = ed.scene, [nx, ny, nz] = s.dims, v = s.voxel;
  for (let iy = 0; iy < ny; iy++) {
    for (let ix = 0; ix < nx; ix++) {
      let top = -1, kind = "0";
      for (let iz = nz - 1; iz >= 0; iz--) {
        if (!inSlice(s.level_z[iz])) continue;
        const ch = s.levels[iz][iy * nx + ix];
        if (ch !== "0") { top = iz; kind = ch; break; }
      }
      if (top < 0) continue;
      const h = s.level_z[top];
      g.fillStyle = kind === "2"
        ? (h < 0.25 ? "#d6d3d1" : h < 0.7 ? "#f59e0b" : h < 1.2 ? "#a16207" : "#78716c")
        : "#57534e";
      const gx = s.origin[0] + ix * v, gy = s.origin[1] + iy * v;
      const corners = [[gx, gy], [gx + v, gy], [gx + v, gy + v], [gx, gy + v]].map(([a, b]) => toScreen(...gridToMap(a, b)));
      g.beginPath();
      corners.forEach(([px, py], k) => (k ? g.lineTo(px, py) : g.moveTo(px, py)));
      g.closePath();
      g.fill();
    }
  }
}

function drawPoints(g) {
  g.fillStyle = "rgba(37, 99, 235, 0.25)";
  for (const p of ed.scene.points) {
    if (!inSlice(p[2])) continue;
    const [px, py] = toScreen(p[0], p[1]);
    g.fillRect(px, py, 1.2, 1.2);
  }
}

function suggestionsHere() {
  const s = ed.scene.suggestions[ed.affordance];
  return s ? s.detections : [];
}
function handledSet() {
  const k = `${ed.scene.id}|${ed.affordance}`;
  if (!ed.handled[k]) ed.handled[k] = new Set();
  return ed.handled[k];
}

function drawSuggestions(g) {
  const done = handledSet();
  suggestionsHere().forEach((d, i) => {
    if (done.has(i)) return;
    const sel = ed.suggestion === i;
    g.fillStyle = sel ? "rgba(22, 163, 74, 0.9)" : "rgba(22, 163, 74, 0.55)";
    const js = d.joints.map((j) => toScreen(j[0], j[1]));
    g.strokeStyle = sel ? "rgba(20, 83, 45, 0.9)" : "rgba(22, 163, 74, 0.45)";
    g.beginPath();
    for (const [a, b] of ed.scene.bones) { if (js[a] && js[b]) { g.moveTo(...js[a]); g.lineTo(...js[b]); } }
    g.stroke();
    for (const [px, py] of js) g.fillRect(px - 1.5, py - 1.5, 3, 3);
    const [px, py] = toScreen(d.x, d.y);
    const [fx, fy] = facing(d.theta);
    g.strokeStyle = sel ? "#14532d" : "#16a34a"; g.lineWidth = sel ? 3 : 2;
    g.beginPath(); g.arc(px, py, 0.12 * ed.view.scale, 0, TAU); g.stroke();
    g.beginPath(); g.moveTo(px, py); g.lineTo(px + fx * 0.35 * ed.view.scale, py - fy * 0.35 * ed.view.scale); g.stroke();
    g.lineWidth = 1;
  });
}

function drawOtherBoxes(g) {
  for (const b of otherBoxesHere()) {
    const [x0, x1, y0, y1] = b.r.bounds;
    const [ax, ay] = toScreen(x0, y1), [bx, by] = toScreen(x1, y0);
    const col = colourOf(b.r.affordance);
    g.setLineDash([5, 3]); g.strokeStyle = col; g.lineWidth = 1.5;
    g.strokeRect(ax, ay, bx - ax, by - ay);
    g.setLineDash([]); g.lineWidth = 1;
    // Its facing: a line from the centre along the middle of its θ range.
    const [fx, fy] = facing((b.r.bounds[6] + b.r.bounds[7]) / 2), rad = 0.25 * ed.view.scale;
    const cx = (ax + bx) / 2, cy = (ay + by) / 2;
    g.beginPath(); g.moveTo(cx, cy); g.lineTo(cx + fx * rad, cy - fy * rad); g.strokeStyle = col; g.stroke();
  }
}

function drawBoxes(g) {
  for (const b of boxesHere()) {
    const r = b.r, sel = ed.selected && ed.selected.key === b.key && ed.selected.index === b.index;
    let [x0, x1, y0, y1] = r.bounds;
    if (sel && ed.drag && (ed.drag.mode === "move" || ed.drag.mode === "resize")) [x0, x1, y0, y1] = ed.drag.rect;
    const [ax, ay] = toScreen(x0, y1), [bx, by] = toScreen(x1, y0);
    g.fillStyle = sel ? "rgba(29, 78, 216, 0.25)" : "rgba(29, 78, 216, 0.12)";
    g.fillRect(ax, ay, bx - ax, by - ay);
    g.strokeStyle = "#1d4ed8"; g.lineWidth = sel ? 3 : 1.5; g.strokeRect(ax, ay, bx - ax, by - ay); g.lineWidth = 1;
    // Facing: a wedge from the centre over the box's θ range.
    const cx = (ax + bx) / 2, cy = (ay + by) / 2, rad = 0.3 * ed.view.scale;
    const [t0, t1] = [r.bounds[6], r.bounds[7]];
    g.beginPath(); g.moveTo(cx, cy);
    const steps = Math.max(2, Math.ceil((t1 - t0) / 0.1));
    for (let k = 0; k <= steps; k++) {
      const t = t0 + (Math.min(t1 - t0, TAU) * k) / steps, [fx, fy] = facing(t);
      g.lineTo(cx + fx * rad, cy - fy * rad);
    }
    g.closePath(); g.fillStyle = "rgba(220, 38, 38, 0.35)"; g.fill();
    if (sel) for (const [hx, hy] of [[ax, ay], [bx, ay], [ax, by], [bx, by]]) { g.fillStyle = "#1d4ed8"; g.fillRect(hx - 4, hy - 4, 8, 8); }
  }
}

function panels() {
  const b = boxOf(ed.selected);
  $("box-panel").hidden = !b;
  if (b) {
    $("box-title").textContent = `(${ed.files[ed.selected.key].path}, row ${ed.selected.index + 1})`;
    BOUNDS.forEach((n, k) => { const el = $(`f-${n}`); if (document.activeElement !== el) el.value = round(b.bounds[k]); });
    if (document.activeElement !== $("f-affordance")) $("f-affordance").value = b.affordance;
    drawDial(b.bounds[6], b.bounds[7]);
  }
  const sg = ed.suggestion === null ? null : suggestionsHere()[ed.suggestion];
  $("suggestion-panel").hidden = !sg;
  if (sg) {
    const s = ed.scene.suggestions[ed.affordance];
    $("suggestion-text").textContent = `${s.method} (${s.model}) score ${sg.score.toFixed(3)} ≥ threshold ${s.threshold.toFixed(3)}; x ${sg.x.toFixed(2)}, y ${sg.y.toFixed(2)}, z ${sg.z.toFixed(2)} m, θ ${sg.theta.toFixed(2)} rad`;
  }
  $("boxes").innerHTML = boxesHere().map((b) => {
    const sel = ed.selected && ed.selected.key === b.key && ed.selected.index === b.index;
    const r = b.r.bounds;
    return `<li data-key="${b.key}" data-index="${b.index}" class="${sel ? "selected" : ""}"><span class="name">${esc(boxName(b))}</span> x ${round(r[0])}–${round(r[1])}, y ${round(r[2])}–${round(r[3])}, z ${round(r[4])}–${round(r[5])}, θ ${round(r[6])}–${round(r[7])}</li>`;
  }).join("");
  const others = [...new Set(otherBoxesHere().map((b) => b.r.affordance))];
  $("legend").innerHTML = $("show-all").checked && others.length
    ? "Also drawn: " + others.map((a) => `<span style="color:${colourOf(a)}">▭ ${esc(a)} (${otherBoxesHere().filter((b) => b.r.affordance === a).length})</span>`).join(", ")
    : "";
}

// A box's name in the list: where it came from (the label file's `source`: a rule and its
// object, the generator, the editor) and its row in its file.
function boxName(b) {
  const f = ed.files[b.key];
  const src = b.r.source ? b.r.source : "no source";
  return `${src} — ${f.path.split("/").pop()} row ${b.index + 1}:`;
}
function round(v) { return Math.round(v * 1000) / 1000; }

// ---- the facing dial ------------------------------------------------------------------------

function dialPos(t) { const [fx, fy] = facing(t); return [90 + fx * 70, 90 - fy * 70]; }
function drawDial(t0, t1) {
  const g = $("dial").getContext("2d");
  g.clearRect(0, 0, 180, 180);
  g.strokeStyle = "#999"; g.beginPath(); g.arc(90, 90, 70, 0, TAU); g.stroke();
  g.fillStyle = "rgba(220, 38, 38, 0.35)"; g.beginPath(); g.moveTo(90, 90);
  const steps = Math.max(2, Math.ceil((t1 - t0) / 0.05));
  for (let k = 0; k <= steps; k++) { const [px, py] = dialPos(t0 + (Math.min(t1 - t0, TAU) * k) / steps); g.lineTo(px, py); }
  g.closePath(); g.fill();
  for (const [t, col] of [[t0, "#1d4ed8"], [t1, "#dc2626"]]) {
    const [px, py] = dialPos(t); g.fillStyle = col; g.beginPath(); g.arc(px, py, 7, 0, TAU); g.fill();
  }
  g.fillStyle = "#333"; g.fillText("+y", 84, 12); g.fillText("θ min", 4, 172); g.fillStyle = "#dc2626"; g.fillText("θ max", 140, 172);
}

function dialEvents() {
  const d = $("dial");
  let which = null, orig = null;
  const angle = (e) => { const r = d.getBoundingClientRect(); return thetaOf(e.clientX - r.left - 90, -(e.clientY - r.top - 90)); };
  d.addEventListener("pointerdown", (e) => {
    const b = boxOf(ed.selected); if (!b) return;
    const r = d.getBoundingClientRect(), x = e.clientX - r.left, y = e.clientY - r.top;
    const dist = (t) => { const [px, py] = dialPos(t); return Math.hypot(px - x, py - y); };
    which = dist(b.bounds[6]) <= dist(b.bounds[7]) ? 6 : 7;
    orig = b.bounds.slice();
    d.setPointerCapture(e.pointerId);
  });
  d.addEventListener("pointermove", (e) => {
    if (which === null) return;
    const b = boxOf(ed.selected), a = angle(e);
    if (which === 7) b.bounds[7] = b.bounds[6] + (((a - b.bounds[6]) % TAU) + TAU) % TAU;
    else b.bounds[6] = b.bounds[7] - (((b.bounds[7] - a) % TAU) + TAU) % TAU;
    drawDial(b.bounds[6], b.bounds[7]);
  });
  d.addEventListener("pointerup", async () => {
    if (which === null) return;
    const b = boxOf(ed.selected), now = b.bounds.slice();
    b.bounds = orig; which = null;
    const { key, index } = ed.selected;
    await commit(key, index, (rows) => { rows[index].bounds = now; }, "facing");
  });
}

// ---- the plan's mouse -----------------------------------------------------------------------

function hitBox(x, y) {
  const list = boxesHere();
  for (let k = list.length - 1; k >= 0; k--) {
    const r = list[k].r.bounds;
    if (x >= r[0] && x <= r[1] && y >= r[2] && y <= r[3]) return list[k];
  }
  return null;
}
function hitHandle(px, py) {
  const b = boxOf(ed.selected); if (!b) return null;
  const r = b.bounds;
  const corners = [[0, 3], [1, 3], [0, 2], [1, 2]]; // (x index, y index) into bounds
  for (const [xi, yi] of corners) {
    const [hx, hy] = toScreen(r[xi], r[yi]);
    if (Math.abs(hx - px) <= 6 && Math.abs(hy - py) <= 6) return [xi, yi];
  }
  return null;
}
function hitSuggestion(x, y) {
  if (!$("show-suggestions").checked) return null;
  const done = handledSet();
  let best = null, bd = 0.2;
  suggestionsHere().forEach((d, i) => {
    if (done.has(i)) return;
    const dd = Math.hypot(d.x - x, d.y - y);
    if (dd < bd) { bd = dd; best = i; }
  });
  return best;
}

function planEvents() {
  const c = $("plan");
  const pos = (e) => { const r = c.getBoundingClientRect(); return [e.clientX - r.left, e.clientY - r.top]; };
  c.addEventListener("wheel", (e) => {
    if (!ed.scene) return;
    e.preventDefault();
    const [px, py] = pos(e);
    zoomAt(Math.exp(-e.deltaY * 0.0015), px, py);
  }, { passive: false });
  c.addEventListener("contextmenu", (e) => e.preventDefault());
  c.addEventListener("pointerdown", (e) => {
    if (!ed.scene || ed.busy) return;
    const [px, py] = pos(e), [x, y] = toMap(px, py);
    c.setPointerCapture(e.pointerId);
    if (e.button === 1 || e.button === 2 || e.shiftKey) { ed.drag = { mode: "pan", px, py }; return; }
    const h = hitHandle(px, py);
    if (h) { ed.drag = { mode: "resize", handle: h, rect: boxOf(ed.selected).bounds.slice(0, 4) }; return; }
    const b = hitBox(x, y);
    if (b) {
      ed.selected = { key: b.key, index: b.index }; ed.suggestion = null;
      ed.drag = { mode: "move", x0: x, y0: y, start: b.r.bounds.slice(0, 4), rect: b.r.bounds.slice(0, 4) };
      redraw(); return;
    }
    const s = hitSuggestion(x, y);
    if (s !== null) { ed.suggestion = s; ed.selected = null; ed.drag = null; redraw(); return; }
    ed.selected = null; ed.suggestion = null;
    ed.drag = { mode: "draw", x0: x, y0: y, x1: x, y1: y };
    redraw();
  });
  c.addEventListener("pointermove", (e) => {
    const [px, py] = pos(e), [x, y] = toMap(px, py);
    tooltip(px, py, x, y);
    const d = ed.drag; if (!d) return;
    if (d.mode === "pan") { const dx = px - d.px, dy = py - d.py; d.px = px; d.py = py; panBy(dx, dy); return; }
    if (d.mode === "draw") { d.x1 = x; d.y1 = y; }
    if (d.mode === "move") { const dx = x - d.x0, dy = y - d.y0; d.rect = [d.start[0] + dx, d.start[1] + dx, d.start[2] + dy, d.start[3] + dy]; }
    if (d.mode === "resize") { d.rect[d.handle[0]] = x; d.rect[d.handle[1]] = y; }
    redraw();
  });
  c.addEventListener("pointerup", async () => {
    const d = ed.drag; ed.drag = null; if (!d) return;
    if (d.mode === "pan") { redraw(); return; }
    if (d.mode === "draw") {
      const [x0, x1] = [Math.min(d.x0, d.x1), Math.max(d.x0, d.x1)], [y0, y1] = [Math.min(d.y0, d.y1), Math.max(d.y0, d.y1)];
      if (x1 - x0 < 0.05 || y1 - y0 < 0.05) { redraw(); return; }
      const rect = clipToRoom([x0, x1, y0, y1]);
      if (!rect) { message("Refused (new box): it lies outside the room", "error"); redraw(); return; }
      const clipped = rect.some((v, k) => v !== [x0, x1, y0, y1][k]);
      await addBox(rect, null, clipped ? "new box (clipped to the room)" : "new box");
    } else {
      const { key, index } = ed.selected;
      const r = d.rect;
      const raw = [Math.min(r[0], r[1]), Math.max(r[0], r[1]), Math.min(r[2], r[3]), Math.max(r[2], r[3])];
      if (raw.every((v, k) => Math.abs(v - boxOf(ed.selected).bounds[k]) < 1e-9)) { redraw(); return; }
      const what = d.mode === "move" ? "move" : "resize";
      const rect = clipToRoom(raw);
      if (!rect) { message(`Refused (${what}): the box would lie outside the room`, "error"); redraw(); return; }
      const clipped = rect.some((v, k) => v !== raw[k]);
      await commit(key, index, (rows) => { rect.forEach((v, k) => { rows[index].bounds[k] = v; }); }, clipped ? `${what} (clipped to the room)` : what);
    }
  });
  c.addEventListener("pointerleave", () => { $("tooltip").hidden = true; });
}

function tooltip(px, py, x, y) {
  const t = $("tooltip");
  const s = hitSuggestion(x, y);
  if (s === null || ed.drag) { t.hidden = true; return; }
  const d = suggestionsHere()[s];
  t.textContent = `score ${d.score.toFixed(3)} · θ ${d.theta.toFixed(2)} rad`;
  t.style.left = `${px + 12}px`; t.style.top = `${py + 12}px`; t.hidden = false;
}

async function addBox(rect, z, what, theta) {
  const f = fileOfScene(ed.scene.id);
  if (!f) { message(`no label file of this scene's source`, "error"); return false; }
  const def = ed.scene.defaults[ed.affordance];
  const zr = z || def.z;
  const th = theta || [-def.theta_half, def.theta_half];
  const rec = {
    scene: ed.scene.id.slice(f.prefix.length), affordance: ed.affordance,
    bounds: [rect[0], rect[1], rect[2], rect[3], zr[0], zr[1], th[0], th[1]], source: "affmap label",
  };
  const index = f.rows.length;
  const ok = await commit(f.key, index, (rows) => { rows.push(rec); }, what);
  if (ok) { ed.selected = { key: f.key, index }; redraw(); }
  return ok;
}

// ---- buttons and keys -----------------------------------------------------------------------

async function deleteSelected() {
  if (!ed.selected) return;
  const { key, index } = ed.selected;
  ed.selected = null;
  await commit(key, null, (rows) => { rows.splice(index, 1); }, "delete");
}

async function accept() {
  const i = ed.suggestion; if (i === null) return;
  const d = suggestionsHere()[i], def = ed.scene.defaults[ed.affordance], p = def.position_half;
  const src = ed.scene.suggestions[ed.affordance];
  const ok = await addBox([d.x - p, d.x + p, d.y - p, d.y + p], [d.z - p, d.z + p], "accept suggestion", [d.theta - def.theta_half, d.theta + def.theta_half]);
  if (ok) {
    const f = ed.files[ed.selected.key];
    f.rows[ed.selected.index].source = `affmap label: accepted ${src.method} ${src.model} score ${d.score.toFixed(4)}`;
    handledSet().add(i); ed.suggestion = null; redraw();
  }
}

async function save() {
  const files = dirtyFiles().map((f) => ({ key: f.key, version: f.version, rows: f.rows }));
  if (!files.length) { message("nothing to save", "ok"); return; }
  const res = await api("/api/save", { files });
  if (res.status !== 200) {
    message(`Not saved: ${res.body.error}`, "error");
    const r = res.body.refusal;
    if (r && r.row) { ed.selected = { key: r.key, index: r.row - 1 }; redraw(); }
    return;
  }
  const notes = [];
  for (const s of res.body.saved) {
    const f = ed.files[s.key];
    f.version = s.version;
    ed.loaded[s.key] = JSON.stringify(f.rows);
    if (s.written) notes.push(`${f.path}${s.backup ? ` (previous version kept as ${s.backup})` : ""}`);
  }
  message(`Saved ${notes.join(", ") || "nothing (no change)"}`, "ok");
  document.body.dataset.saved = String((Number(document.body.dataset.saved) || 0) + 1);
  redraw();
}

function wire() {
  $("scene").addEventListener("change", (e) => loadScene(Number(e.target.value)));
  $("affordance").addEventListener("change", (e) => { ed.affordance = e.target.value; ed.selected = null; ed.suggestion = null; redraw(); });
  $("slice").addEventListener("change", (e) => { ed.slice = e.target.value ? e.target.value.split(",").map(Number) : null; redraw(); });
  $("show-points").addEventListener("change", redraw);
  $("show-suggestions").addEventListener("change", redraw);
  $("show-all").addEventListener("change", redraw);
  $("undo").addEventListener("click", undo);
  $("redo").addEventListener("click", redo);
  $("zoom-in").addEventListener("click", () => zoomCentre(1.5));
  $("zoom-out").addEventListener("click", () => zoomCentre(1 / 1.5));
  $("fit").addEventListener("click", () => { ed.view = { ...ed.fit }; redraw(); });
  $("delete").addEventListener("click", deleteSelected);
  $("save").addEventListener("click", save);
  $("accept").addEventListener("click", accept);
  $("reject").addEventListener("click", () => { if (ed.suggestion !== null) { handledSet().add(ed.suggestion); ed.suggestion = null; message("suggestion rejected", "ok"); redraw(); } });
  $("boxes").addEventListener("click", (e) => {
    const li = e.target.closest("li"); if (!li) return;
    ed.selected = { key: Number(li.dataset.key), index: Number(li.dataset.index) }; ed.suggestion = null; redraw();
  });
  BOUNDS.forEach((n, k) => $(`f-${n}`).addEventListener("change", async (e) => {
    if (!ed.selected) return;
    const v = e.target.value === "" ? null : Number(e.target.value);
    const { key, index } = ed.selected, what = `set ${n.replace("_", " ")}`;
    const past = pastTheRoom(k, v);
    let ok = false;
    if (past) {
      message(`Refused (${what}): ${past}`, "error");
    } else if (k >= 6 && v !== null && Number.isFinite(v)) {
      const th = typedTheta(boxOf(ed.selected).bounds, k, v);
      ok = await commit(key, index, (rows) => { rows[index].bounds[6] = th[0]; rows[index].bounds[7] = th[1]; }, what);
    } else {
      ok = await commit(key, index, (rows) => { rows[index].bounds[k] = v; }, what);
    }
    // A refused value does not stay in the field: it shows the box as it is.
    if (!ok && ed.selected) e.target.value = round(boxOf(ed.selected).bounds[k]);
    redraw();
  }));
  $("f-affordance").addEventListener("change", async (e) => {
    if (!ed.selected) return;
    const { key, index } = ed.selected, name = e.target.value.trim();
    const ok = await commit(key, index, (rows) => { rows[index].affordance = name; }, "set affordance");
    if (!ok && ed.selected) e.target.value = boxOf(ed.selected).affordance;
    // A box moved to another affordance leaves this one's view; show it where it went.
    if (ok && name !== ed.affordance) { ed.affordance = name; $("affordance").value = name; redraw(); }
  });
  document.addEventListener("keydown", (e) => {
    if (e.target.tagName === "INPUT") return;
    if (e.key === "Delete" || e.key === "Backspace") { e.preventDefault(); deleteSelected(); }
    const mod = e.ctrlKey || e.metaKey;
    if (mod && (e.key === "y" || ((e.key === "z" || e.key === "Z") && e.shiftKey))) { e.preventDefault(); redo(); return; }
    if (e.key === "z" && mod) { e.preventDefault(); undo(); }
    if (!mod && (e.key === "+" || e.key === "=")) zoomCentre(1.5);
    if (!mod && e.key === "-") zoomCentre(1 / 1.5);
    if (!mod && e.key === "0") { ed.view = { ...ed.fit }; redraw(); }
  });
  window.addEventListener("beforeunload", (e) => { if (dirtyFiles().length) { e.preventDefault(); e.returnValue = ""; } });
  planEvents();
  dialEvents();
}

wire();
loadSession().then(() => { document.body.dataset.ready = "1"; });
