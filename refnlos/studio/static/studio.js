// refnlos studio page: scene editor (SVG, metres), live H and reconstruction (canvas).
// The scene is the dictionary of a refnlos TOML scene; every edit sends it whole to the server,
// which validates it like a scene file. No third-party code.
"use strict";

const GRIDS = [[56, 32], [114, 64], [227, 128], [256, 144], [455, 256], [910, 512], [1821, 1024]];
const SPAD_COUNTS = [16, 32, 64, 128, 256];
const MAT_FIELDS = { diffuse: ["albedo"], mirror: ["reflectance"], dielectric: ["ior"],
  rough_mirror: ["roughness", "reflectance"], rough_dielectric: ["roughness", "ior"] };
const MAT_DEFAULTS = { albedo: 0.5, reflectance: 1.0, ior: 1.5, roughness: 0.2 };

const S = {
  ws: null, sid: null, scene: null, seq: 0, undo: [], redo: [], sel: null,
  lastFrame: null, frames: 0, builtins: [], errors: [], sentAt: {}, latency: [],
  firstFrameOf: {}, tone: "linear", show: "amplitude", fluence: false, fluenceURL: null,
  playing: null, limits: { max_message_bytes: 16 << 20 },
};
window.studio = S;   // for the browser tests and the benchmark

const $ = (id) => document.getElementById(id);
const clone = (o) => JSON.parse(JSON.stringify(o));

// ---------------------------------------------------------------- connection
function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.binaryType = "arraybuffer";
  S.ws = ws;
  ws.onopen = () => { $("conn").textContent = "connected"; };
  ws.onclose = (e) => {
    $("conn").textContent = "disconnected";
    showError(`connection closed (${e.code}${e.reason ? ": " + e.reason : ""})` +
      (e.code === 1009 ? ": the message was too big" : "") + " — reload the page");
  };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") onText(JSON.parse(ev.data));
    else onFrame(ev.data);
  };
}

function send(obj) {
  const text = JSON.stringify(obj);
  if (text.length > S.limits.max_message_bytes) {
    showError(`message: ${text.length} bytes is more than the limit of ${S.limits.max_message_bytes}`);
    return false;
  }
  if (S.ws && S.ws.readyState === 1) S.ws.send(text);
  return true;
}

function onText(m) {
  if (m.type === "hello") {
    S.sid = m.session; S.builtins = m.builtins; S.limits = m.limits || S.limits;
    const sel = $("builtin");
    sel.innerHTML = "";
    for (const n of m.builtins) sel.add(new Option(n, n));
    for (const [id, what] of [["dl-scene", "scene.toml"], ["dl-capture", "capture.h5"],
                              ["dl-npz", "image.npz"], ["dl-png", "image.png"]])
      $(id).href = `/download/${S.sid}/${what}`;
    S.sentAt[0] = performance.now();
    setScene(m.scene, false);
  } else if (m.type === "scene") {     // an opened / uploaded scene becomes the page's
    pushUndo();
    setScene(m.scene, false);
    hideError();
  } else if (m.type === "error") {
    S.errors.push(m.message);
    showError(m.message);
  } else if (m.type === "status") {
    if (m.state === "done") $("conn").textContent = `connected — render done (${fmtInt(m.samples)} paths/spot)`;
    if (m.state === "stopped") $("conn").textContent = "connected — stopped";
  }
}

function showError(msg) { $("error-text").textContent = msg; $("error").hidden = false; }
function hideError() { $("error").hidden = true; $("error-text").textContent = ""; }

// ---------------------------------------------------------------- frames
function decodeFrame(buf) {
  const dv = new DataView(buf);
  const magic = String.fromCharCode(dv.getUint8(0), dv.getUint8(1), dv.getUint8(2), dv.getUint8(3));
  if (magic !== "RNS1") throw new Error("not a studio frame");
  const n = dv.getUint32(4, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 8, n)));
  const arrays = {};
  for (const a of header.arrays) {
    const count = a.shape.reduce((x, y) => x * y, 1);
    arrays[a.name] = { shape: a.shape, data: new Float32Array(buf, 8 + n + a.offset, count) };
  }
  return { header, arrays };
}

function onFrame(buf) {
  const f = decodeFrame(buf);
  const h = f.header;
  f.receivedAt = performance.now();
  S.lastFrame = f;
  S.frames += 1;
  if (h.seq === S.seq) {
    if (!(h.seq in S.firstFrameOf)) {
      S.firstFrameOf[h.seq] = f.receivedAt;
      const sent = S.sentAt[h.seq];
      if (sent !== undefined) {
        S.latency.unshift({ seq: h.seq, page_s: (f.receivedAt - sent) / 1000,
          server_s: h.edit_to_frame_s, batches: h.batches });
        S.latency.length = Math.min(S.latency.length, 8);
        drawLatency();
      }
    }
    if (!h.final) hideErrorIfStale();
  }
  if (f.arrays.image) { drawRecon(); drawH(); drawKernel(); } else noCapture();
  drawStats();
  if (f.arrays.fluence) { S.fluenceURL = fluenceURL(f.arrays.fluence); drawScene(); }
}

function hideErrorIfStale() { /* errors stay until the user edits or closes them */ }

// colour maps: matplotlib's "hot" (piecewise linear) and a hue wheel for phases
function hot(v) {
  return [Math.min(1, v / 0.365), Math.min(1, Math.max(0, (v - 0.365) / 0.381)),
          Math.min(1, Math.max(0, (v - 0.746) / 0.254))];
}
function wheel(p) {   // p in [-pi, pi] -> rgb
  const h = (p / (2 * Math.PI) + 0.5) * 6, i = Math.floor(h) % 6, f = h - Math.floor(h);
  const t = [[1, f, 0], [1 - f, 1, 0], [0, 1, f], [0, 1 - f, 1], [f, 0, 1], [1, 0, 1 - f]][i];
  return t;
}
// the same display normalisation as refnlos.io.images.tone_map (auto: max, or minmax if signed)
function toneMap(data, tone) {
  let lo = Infinity, hi = -Infinity;
  for (const v of data) if (Number.isFinite(v)) { if (v < lo) lo = v; if (v > hi) hi = v; }
  const out = new Float32Array(data.length);
  const signed = lo < 0;
  for (let i = 0; i < data.length; i++) {
    let v = data[i];
    if (!Number.isFinite(v)) { out[i] = 0; continue; }
    v = signed ? (hi > lo ? (v - lo) / (hi - lo) : 0) : (hi > 0 ? v / hi : 0);
    v = Math.min(1, Math.max(0, v));
    if (tone === "sqrt") v = Math.sqrt(v);
    else if (tone === "log") v = Math.min(1, Math.max(0, 1 + Math.log10(Math.max(v, 1e-300)) / 3));
    out[i] = v;
  }
  return out;
}

function paint(canvas, arr, opts) {
  // arr: {shape: [ny, nx], data}; rows with y up unless opts.rowsDown
  const [ny, nx] = arr.shape;
  const off = document.createElement("canvas");
  off.width = nx; off.height = ny;
  const ctx = off.getContext("2d");
  const img = ctx.createImageData(nx, ny);
  const v = opts.phase ? arr.data : toneMap(arr.data, opts.tone || S.tone);
  for (let iy = 0; iy < ny; iy++) {
    const row = opts.rowsDown ? iy : ny - 1 - iy;
    for (let ix = 0; ix < nx; ix++) {
      const x = v[iy * nx + ix];
      const c = opts.phase ? wheel(x) : hot(x);
      const k = 4 * (row * nx + ix);
      img.data[k] = 255 * c[0]; img.data[k + 1] = 255 * c[1]; img.data[k + 2] = 255 * c[2];
      img.data[k + 3] = 255;
    }
  }
  ctx.putImageData(img, 0, 0);
  if (opts.returnCanvas) return off;
  const g = canvas.getContext("2d");
  g.imageSmoothingEnabled = false;
  g.clearRect(0, 0, canvas.width, canvas.height);
  g.drawImage(off, 0, 0, canvas.width, canvas.height);
  return off;
}

function drawRecon() {
  const f = S.lastFrame;
  if (!f) return;
  const c = $("recon");
  const [ny, nx] = f.arrays.image.shape;
  c.height = Math.round(c.width * ny / nx);
  if (S.show === "phase" && f.arrays.phase) paint(c, f.arrays.phase, { phase: true });
  else paint(c, f.arrays.image, {});
  const pk = S.peak();
  $("peak").textContent = pk ? `brightest voxel (${pk[0].toFixed(3)}, ${pk[1].toFixed(3)}) m` +
    (S.show === "phase" && !f.arrays.phase ? " — no phase for this filter" : "") : "";
}

function noCapture() {   // a scene without a relay wall: its fluence is the whole render
  for (const id of ["recon", "H"]) {
    const c = $(id), g = c.getContext("2d");
    g.fillStyle = "#000"; g.fillRect(0, 0, c.width, c.height);
    g.fillStyle = "#999"; g.font = "14px sans-serif";
    g.fillText("no relay wall: this scene shows its fluence only (scene view)", 12, 24);
  }
  $("peak").textContent = "";
  $("h-caption").textContent = "";
  const k = $("kernel"); k.getContext("2d").clearRect(0, 0, k.width, k.height);
}

function drawH() {
  const f = S.lastFrame;
  if (!f) return;
  paint($("H"), f.arrays.H, { rowsDown: true });
  const h = f.header;
  $("h-caption").textContent = `${f.arrays.H.shape[0]} SPADs × ${f.arrays.H.shape[1]} columns ` +
    `(${h.H_bins_per_column} bins of Δt = ${h.delta_t_m} m each), max ${h.H_max.toExponential(3)}` +
    (h.H_laser_rows ? ` — exhaustive: laser spot 1 of ${h.H_laser_rows} shown` : "");
}

function drawKernel() {
  const f = S.lastFrame, c = $("kernel"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  if (!f || !f.arrays.kernel_re) { g.fillStyle = "#777"; g.fillText("(phasor filter only)", 8, 38); return; }
  const re = f.arrays.kernel_re.data, im = f.arrays.kernel_im.data, n = re.length;
  const X = (i) => 4 + (c.width - 8) * i / Math.max(1, n - 1), Y = (v) => c.height / 2 - v * (c.height / 2 - 4);
  const line = (vals, col) => {
    g.strokeStyle = col; g.beginPath();
    for (let i = 0; i < n; i++) { const y = Y(vals(i)); i ? g.lineTo(X(i), y) : g.moveTo(X(i), y); }
    g.stroke();
  };
  g.strokeStyle = "#333"; g.beginPath(); g.moveTo(0, c.height / 2); g.lineTo(c.width, c.height / 2); g.stroke();
  line((i) => Math.hypot(re[i], im[i]), "#aaa");
  line((i) => re[i], "#ff9f40");
  line((i) => im[i], "#5fb0ff");
  const half = f.header.kernel_half_m || 0;
  g.fillStyle = "#888"; g.fillText(`t = ±${half.toFixed(3)} m`, c.width - 80, c.height - 4);
}

function fmtInt(n) { return Number(n).toLocaleString("en-US"); }

function drawStats() {
  const h = S.lastFrame.header;
  $("progress").value = h.total ? h.samples / h.total : 0;
  const eta = h.eta_s == null ? "–" : `${h.eta_s.toFixed(1)} s`;
  if (h.fluence_only) {
    $("stats").textContent = `fluence: ${fmtInt(h.samples)} / ${fmtInt(h.total)} paths · round ${h.batches}`;
    return;
  }
  $("stats").textContent = `${fmtInt(h.samples)} / ${fmtInt(h.total)} paths per spot · ` +
    `${h.paths_per_s ? fmtInt(Math.round(h.paths_per_s)) : "–"} paths/s · ` +
    `${(100 * h.samples / h.total).toFixed(1)} % · ETA ${eta} · batch ${h.batches}`;
}

function drawLatency() {
  const tb = $("latency").tBodies[0];
  tb.innerHTML = "";
  for (const r of S.latency) {
    const tr = tb.insertRow();
    for (const v of [r.seq, `${r.page_s.toFixed(3)} s`,
                     r.server_s == null ? "–" : `${r.server_s.toFixed(3)} s`, r.batches])
      tr.insertCell().textContent = v;
  }
}

// brightest voxel of the last reconstruction the page received: (x, y) metres
S.peak = function () {
  const f = S.lastFrame;
  if (!f) return null;
  const { shape: [ny, nx], data } = f.arrays.image;
  let best = -Infinity, bi = 0;
  for (let i = 0; i < data.length; i++) if (data[i] > best) { best = data[i]; bi = i; }
  const [x0, x1, y0, y1] = f.header.extent;
  const ix = bi % nx, iy = Math.floor(bi / nx);
  return [x0 + (ix + 0.5) * (x1 - x0) / nx, y0 + (iy + 0.5) * (y1 - y0) / ny];
};
S.imageMax = function () {
  const f = S.lastFrame;
  if (!f) return 0;
  let m = 0;
  for (const v of f.arrays.image.data) if (v > m) m = v;
  return m;
};

function fluenceURL(arr) {
  // NLOS scenes: the laser beam outshines the hidden scene by decades, so log-toned; scenes
  // without a relay wall follow the tone menu
  const nlos = S.scene && S.scene.wall && S.scene.wall.p0;
  const c = paint(null, arr, { rowsDown: true, returnCanvas: true, tone: nlos ? "log" : S.tone });
  return c.toDataURL("image/png");
}

// ---------------------------------------------------------------- scene geometry helpers
const SVGNS = "http://www.w3.org/2000/svg";
const VIEW = { x0: -1.9, x1: 1.9, y0: -1.1, y1: 1.1, k: 1 };
function px(x) { return (x - VIEW.x0) * VIEW.k; }
function py(y) { return (VIEW.y1 - y) * VIEW.k; }
function toScene(evt) {
  const svg = $("scene");
  const pt = svg.createSVGPoint();
  pt.x = evt.clientX; pt.y = evt.clientY;
  const p = pt.matrixTransform(svg.getScreenCTM().inverse());
  return [VIEW.x0 + p.x / VIEW.k, VIEW.y1 - p.y / VIEW.k];
}
function el(tag, attrs, parent) {
  const e = document.createElementNS(SVGNS, tag);
  for (const k in attrs) e.setAttribute(k, attrs[k]);
  if (parent) parent.appendChild(e);
  return e;
}
function rot(p, c, deg) {
  const a = deg * Math.PI / 180, ca = Math.cos(a), sa = Math.sin(a);
  const dx = p[0] - c[0], dy = p[1] - c[1];
  return [c[0] + ca * dx - sa * dy, c[1] + sa * dx + ca * dy];
}
function boxCorners(o) {
  const c = [(o.x_min + o.x_max) / 2, (o.y_min + o.y_max) / 2];
  return [[o.x_min, o.y_min], [o.x_max, o.y_min], [o.x_max, o.y_max], [o.x_min, o.y_max]]
    .map((p) => rot(p, c, o.rotation_deg || 0));
}
function prismCorners(o) {
  const r = o.side_m / Math.sqrt(3);
  return [90, 210, 330].map((a) => rot([o.center[0] + r * Math.cos(a * Math.PI / 180),
    o.center[1] + r * Math.sin(a * Math.PI / 180)], o.center, o.rotation_deg || 0));
}
function lensCorners(o) {
  const hx = o.thickness_m / 2, hy = o.aperture_m / 2, c = o.center;
  return [[c[0] - hx, c[1] - hy], [c[0] + hx, c[1] - hy], [c[0] + hx, c[1] + hy], [c[0] - hx, c[1] + hy]]
    .map((p) => rot(p, c, o.rotation_deg || 0));
}
function centroid(o) {
  const pts = shapePoints(o);
  if (!pts.length) return [0, 0];
  return [pts.reduce((s, p) => s + p[0], 0) / pts.length, pts.reduce((s, p) => s + p[1], 0) / pts.length];
}
function shapePoints(o) {
  switch (o.type) {
    case "segment": return [o.p0, o.p1];
    case "segments": return o.segments.flatMap((r) => [[r[0], r[1]], [r[2], r[3]]]);
    case "polyline": case "polygon": return o.points;
    case "box": return boxCorners(o);
    case "circle": return [o.center];
    case "prism": return [o.center];
    case "lens": return [o.center];
    default: return [];
  }
}
function translate(o, dx, dy) {
  const m = (p) => [p[0] + dx, p[1] + dy];
  if (o.p0) o.p0 = m(o.p0);
  if (o.p1) o.p1 = m(o.p1);
  if (o.center) o.center = m(o.center);
  if (o.points) o.points = o.points.map(m);
  if (o.segments) o.segments = o.segments.map((r) => [r[0] + dx, r[1] + dy, r[2] + dx, r[3] + dy]);
  if (o.type === "box") { o.x_min += dx; o.x_max += dx; o.y_min += dy; o.y_max += dy; }
}
function rotateShape(o, deg) {
  const c = centroid(o);
  const r = (p) => rot(p, c, deg);
  if (o.type === "segment") { o.p0 = r(o.p0); o.p1 = r(o.p1); }
  else if (o.type === "segments") o.segments = o.segments.map((s) => [...r([s[0], s[1]]), ...r([s[2], s[3]])]);
  else if (o.points) o.points = o.points.map(r);
  else if ("rotation_deg" in o || ["box", "prism", "lens"].includes(o.type))
    o.rotation_deg = (((o.rotation_deg || 0) + deg) % 360 + 360) % 360;
}
function matColor(m) {
  const t = (m && m.type) || "diffuse";
  return { diffuse: "#e6e6e6", mirror: "#5fe0ff", dielectric: "#6f8cff", rough_mirror: "#c58bff",
    rough_dielectric: "#9aa7ff" }[t] || "#e6e6e6";
}
function spadPositions(sp) {
  if (sp.points) return sp.points;
  const n = sp.count || 64, out = [];
  for (let i = 0; i < n; i++) {
    const u = (i + 0.5) / n;
    out.push([sp.start[0] + u * (sp.end[0] - sp.start[0]), sp.start[1] + u * (sp.end[1] - sp.start[1])]);
  }
  return out;
}
function projectOnWall(p) {
  const w = S.scene.wall, a = w.p0, b = w.p1;
  const dx = b[0] - a[0], dy = b[1] - a[1];
  const t = Math.max(0, Math.min(1, ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / (dx * dx + dy * dy)));
  return [a[0] + t * dx, a[1] + t * dy];
}

// ---------------------------------------------------------------- drawing the scene
function setView() {
  const b = S.scene.bounds || { center: [0, 0], half_size: [1.79, 1.0] };
  const m = 0.08;
  VIEW.x0 = b.center[0] - b.half_size[0] - m; VIEW.x1 = b.center[0] + b.half_size[0] + m;
  VIEW.y0 = b.center[1] - b.half_size[1] - m; VIEW.y1 = b.center[1] + b.half_size[1] + m;
  const svg = $("scene"), W = 640;
  VIEW.k = W / (VIEW.x1 - VIEW.x0);
  svg.setAttribute("width", W);
  svg.setAttribute("height", Math.round((VIEW.y1 - VIEW.y0) * VIEW.k));
}

function drawScene() {
  const svg = $("scene");
  svg.innerHTML = "";
  const sc = S.scene;
  if (!sc) return;
  const b = sc.bounds || { center: [0, 0], half_size: [1.79, 1.0] };
  const bx0 = b.center[0] - b.half_size[0], bx1 = b.center[0] + b.half_size[0];
  const by0 = b.center[1] - b.half_size[1], by1 = b.center[1] + b.half_size[1];
  if ((S.fluence || !(sc.wall && sc.wall.p0)) && S.fluenceURL)
    el("image", { href: S.fluenceURL, x: px(bx0), y: py(by1), width: px(bx1) - px(bx0),
      height: py(by0) - py(by1), preserveAspectRatio: "none" }, svg);
  // axes: ticks every 0.25 m, labels every 0.5 m
  const ax = el("g", { stroke: "#333", "stroke-width": 1 }, svg);
  for (let x = Math.ceil(VIEW.x0 * 4) / 4; x <= VIEW.x1; x += 0.25) {
    el("line", { x1: px(x), y1: py(VIEW.y0), x2: px(x), y2: py(VIEW.y1), stroke: Math.abs(x) < 1e-9 ? "#555" : "#262626" }, ax);
    if (Math.abs(x * 2 - Math.round(x * 2)) < 1e-9) el("text", { x: px(x) + 2, y: py(VIEW.y0) - 3 }, svg).textContent = x.toFixed(1);
  }
  for (let y = Math.ceil(VIEW.y0 * 4) / 4; y <= VIEW.y1; y += 0.25) {
    el("line", { x1: px(VIEW.x0), y1: py(y), x2: px(VIEW.x1), y2: py(y), stroke: Math.abs(y) < 1e-9 ? "#555" : "#262626" }, ax);
    if (Math.abs(y * 2 - Math.round(y * 2)) < 1e-9) el("text", { x: px(VIEW.x0) + 2, y: py(y) - 2 }, svg).textContent = y.toFixed(1);
  }
  el("rect", { x: px(bx0), y: py(by1), width: px(bx1) - px(bx0), height: py(by0) - py(by1),
    fill: "none", stroke: "#444", "stroke-dasharray": "4 3" }, svg);
  el("text", { x: px(VIEW.x1) - 40, y: py(VIEW.y0) - 14 }, svg).textContent = "x, y in m";
  if (!$("schematic").checked) return;

  // hidden geometry
  (sc.objects || []).forEach((o, i) => drawShape(svg, o, i));
  // relay wall, SPADs, devices
  if (sc.wall && sc.wall.p0) {
    const w = sc.wall;
    const wl = el("line", { x1: px(w.p0[0]), y1: py(w.p0[1]), x2: px(w.p1[0]), y2: py(w.p1[1]),
      stroke: "#ff9f40", "stroke-width": 4, class: "shape", "data-kind": "wall" }, svg);
    wl.addEventListener("pointerdown", (e) => startDrag(e, { kind: "wall" }));
    for (const p of spadPositions(sc.spads))
      el("circle", { cx: px(p[0]), cy: py(p[1]), r: 1.6, fill: "#7dff7d" }, svg);
    handle(svg, w.p0, "#ff9f40", { kind: "wall-end", key: "p0" }, "wall p0");
    handle(svg, w.p1, "#ff9f40", { kind: "wall-end", key: "p1" }, "wall p1");
    if (!sc.spads.points) {
      handle(svg, sc.spads.start, "#7dff7d", { kind: "spad-end", key: "start" }, "SPAD start");
      handle(svg, sc.spads.end, "#7dff7d", { kind: "spad-end", key: "end" }, "SPAD end");
    }
  }
  (sc.emitters || []).forEach((em, i) => drawEmitter(svg, em, i));
  if (!(sc.wall && sc.wall.p0)) return;   // no NLOS devices without a relay wall
  const L = sc.laser, sn = sc.sensor;
  el("line", { x1: px(L.origin[0]), y1: py(L.origin[1]), x2: px(L.target[0]), y2: py(L.target[1]),
    stroke: "#ff4040", "stroke-dasharray": "3 3" }, svg);
  handle(svg, L.target, "#ff4040", { kind: "laser-target" }, "laser spot", 4);
  handle(svg, sn.origin, "#40ff80", { kind: "sensor" }, "sensor device", 7, "rect");
  handle(svg, L.origin, "#ff4040", { kind: "laser" }, "laser device", 6);
}

function drawEmitter(svg, em, i) {
  const col = "#ffe14a";
  if (em.type === "area") {
    el("line", { x1: px(em.p0[0]), y1: py(em.p0[1]), x2: px(em.p1[0]), y2: py(em.p1[1]), stroke: col, "stroke-width": 3 }, svg);
    handle(svg, em.p0, col, { kind: "emitter-end", idx: i, key: "p0" }, `emitter ${i} (area) p0`);
    handle(svg, em.p1, col, { kind: "emitter-end", idx: i, key: "p1" }, `emitter ${i} (area) p1`);
    return;
  }
  const p = em.position;
  if (em.direction_deg !== undefined) {
    const a = em.direction_deg * Math.PI / 180, r = 0.15;
    el("line", { x1: px(p[0]), y1: py(p[1]), x2: px(p[0] + r * Math.cos(a)), y2: py(p[1] + r * Math.sin(a)), stroke: col, "stroke-width": 2 }, svg);
    if (em.type === "cone") {   // the cone's full angle (its spread)
      for (const sgn of [-1, 1]) {
        const b = a + sgn * (em.spread_rad || 0) / 2, r2 = 0.25;
        el("line", { x1: px(p[0]), y1: py(p[1]), x2: px(p[0] + r2 * Math.cos(b)), y2: py(p[1] + r2 * Math.sin(b)), stroke: col, "stroke-dasharray": "3 2" }, svg);
      }
    }
    if (em.type === "beam") {
      const w = em.width_m / 2, nx = -Math.sin(a), ny = Math.cos(a);
      el("line", { x1: px(p[0] - w * nx), y1: py(p[1] - w * ny), x2: px(p[0] + w * nx), y2: py(p[1] + w * ny), stroke: col, "stroke-dasharray": "3 2" }, svg);
    }
  }
  handle(svg, p, col, { kind: "emitter", idx: i }, `emitter ${i} (${em.type})`, 6);
}

function drawShape(svg, o, i) {
  const selected = S.sel === i;
  const col = matColor(o.material);
  const common = { stroke: col, "stroke-width": selected ? 3 : 2, fill: "none",
    class: "shape" + (selected ? " selected" : ""), "data-idx": i, "data-type": o.type };
  let e;
  const pts = (ps) => ps.map((p) => `${px(p[0])},${py(p[1])}`).join(" ");
  switch (o.type) {
    case "segment":
      e = el("line", { ...common, x1: px(o.p0[0]), y1: py(o.p0[1]), x2: px(o.p1[0]), y2: py(o.p1[1]) }, svg); break;
    case "segments":
      e = el("path", { ...common, "stroke-width": selected ? 2 : 1.2,
        d: o.segments.map((r) => `M${px(r[0])},${py(r[1])}L${px(r[2])},${py(r[3])}`).join("") }, svg); break;
    case "polyline": e = el("polyline", { ...common, points: pts(o.points) }, svg); break;
    case "polygon": e = el("polygon", { ...common, points: pts(o.points) }, svg); break;
    case "box": e = el("polygon", { ...common, points: pts(boxCorners(o)) }, svg); break;
    case "prism": e = el("polygon", { ...common, points: pts(prismCorners(o)) }, svg); break;
    case "lens": e = el("polygon", { ...common, points: pts(lensCorners(o)), "stroke-dasharray": "2 2" }, svg); break;
    case "circle":
      e = el("circle", { ...common, cx: px(o.center[0]), cy: py(o.center[1]), r: o.radius_m * VIEW.k }, svg); break;
    default: return;
  }
  // a wide invisible twin makes thin shapes easy to grab
  const grab = e.cloneNode();
  grab.setAttribute("stroke", "transparent"); grab.setAttribute("stroke-width", 12);
  grab.setAttribute("class", "shape grab");
  if (o.type === "box" || o.type === "circle" || o.type === "polygon" || o.type === "prism")
    grab.setAttribute("fill", "transparent");
  svg.appendChild(grab);
  for (const g of [e, grab]) g.addEventListener("pointerdown", (ev) => startDrag(ev, { kind: "shape", idx: i }));
  if (selected) {
    if (o.type === "segment") {
      handle(svg, o.p0, "#ffd54a", { kind: "point", idx: i, key: "p0" }, "end point p0");
      handle(svg, o.p1, "#ffd54a", { kind: "point", idx: i, key: "p1" }, "end point p1");
    } else if (o.points) {
      o.points.forEach((p, j) => handle(svg, p, "#ffd54a", { kind: "vertex", idx: i, j }, `vertex ${j}`));
    } else if (o.type === "circle") {
      handle(svg, [o.center[0] + o.radius_m, o.center[1]], "#ffd54a", { kind: "radius", idx: i }, "radius");
    } else if (o.type === "box") {
      const c = boxCorners(o)[2];
      handle(svg, c, "#ffd54a", { kind: "box-corner", idx: i }, "size");
    }
  }
}

function handle(svg, p, color, target, title, r = 5, shape = "circle") {
  const h = shape === "rect"
    ? el("rect", { x: px(p[0]) - r, y: py(p[1]) - r, width: 2 * r, height: 2 * r, fill: color, class: "handle" }, svg)
    : el("circle", { cx: px(p[0]), cy: py(p[1]), r, fill: color, stroke: "#000", class: "handle" }, svg);
  h.setAttribute("data-handle", target.kind + (target.key ? ":" + target.key : ""));
  el("title", {}, h).textContent = title;
  h.addEventListener("pointerdown", (e) => startDrag(e, target));
  return h;
}

// ---------------------------------------------------------------- editing
let drag = null, sendTimer = null, lastSend = 0;
function startDrag(e, target) {
  e.preventDefault(); e.stopPropagation();
  if (target.kind === "shape") { S.sel = target.idx; updateSelectionPanel(); }
  drag = { target, last: toScene(e), moved: false, snapshot: JSON.stringify(S.scene) };
  $("scene").setPointerCapture(e.pointerId);
  drawScene();
}
function onDragMove(e) {
  if (!drag) return;
  const p = toScene(e), sc = S.scene, t = drag.target;
  const dx = p[0] - drag.last[0], dy = p[1] - drag.last[1];
  if (!drag.moved && Math.hypot(dx, dy) * VIEW.k < 1) return;
  if (!drag.moved) { S.undo.push(drag.snapshot); S.redo = []; drag.moved = true; }
  drag.last = p;
  const o = t.idx !== undefined && !t.kind.startsWith("emitter") ? sc.objects[t.idx] : null;
  switch (t.kind) {
    case "shape": translate(o, dx, dy); break;
    case "point": o[t.key] = p; break;
    case "vertex": o.points[t.j] = p; break;
    case "radius": o.radius_m = Math.max(0.005, Math.hypot(p[0] - o.center[0], p[1] - o.center[1])); break;
    case "box-corner": {
      const c = [(o.x_min + o.x_max) / 2, (o.y_min + o.y_max) / 2];
      const q = rot(p, c, -(o.rotation_deg || 0));
      const hx = Math.max(0.005, Math.abs(q[0] - c[0])), hy = Math.max(0.005, Math.abs(q[1] - c[1]));
      o.x_min = c[0] - hx; o.x_max = c[0] + hx; o.y_min = c[1] - hy; o.y_max = c[1] + hy; break;
    }
    case "wall": {
      for (const k of ["p0", "p1"]) sc.wall[k] = [sc.wall[k][0] + dx, sc.wall[k][1] + dy];
      for (const k of ["start", "end"]) sc.spads[k] = [sc.spads[k][0] + dx, sc.spads[k][1] + dy];
      sc.laser.target = [sc.laser.target[0] + dx, sc.laser.target[1] + dy];
      break;
    }
    case "wall-end": sc.wall[t.key] = p; break;
    case "spad-end": sc.spads[t.key] = projectOnWall(p); break;
    case "laser": sc.laser.origin = p; break;
    case "laser-target": sc.laser.target = projectOnWall(p); break;
    case "sensor": sc.sensor.origin = p; break;
    case "emitter": sc.emitters[t.idx].position = p; break;
    case "emitter-end": sc.emitters[t.idx][t.key] = p; break;
  }
  drawScene();
  sendSceneThrottled();
}
function onDragEnd() {
  if (!drag) return;
  const moved = drag.moved;
  drag = null;
  if (moved) { clearTimeout(sendTimer); sendTimer = null; sendScene(); }
}
function sendSceneThrottled() {
  const now = performance.now();
  if (now - lastSend > 60) { sendScene(); return; }
  if (!sendTimer) sendTimer = setTimeout(() => { sendTimer = null; sendScene(); }, 60);
}
function sendScene() {
  lastSend = performance.now();
  S.seq += 1;
  S.sentAt[S.seq] = performance.now();
  send({ type: "scene", seq: S.seq, scene: S.scene });
}
function pushUndo() { if (S.scene) { S.undo.push(JSON.stringify(S.scene)); S.redo = []; } }
function edit(fn, undoable = true) {
  if (undoable) pushUndo();
  fn(S.scene);
  hideError();
  refresh();
  sendScene();
}
function undo() {
  if (!S.undo.length) return;
  S.redo.push(JSON.stringify(S.scene));
  S.scene = JSON.parse(S.undo.pop());
  S.sel = null; refresh(); sendScene();
}
function redo() {
  if (!S.redo.length) return;
  S.undo.push(JSON.stringify(S.scene));
  S.scene = JSON.parse(S.redo.pop());
  S.sel = null; refresh(); sendScene();
}

function setScene(scene, send_) {
  S.scene = scene;
  if (S.builtins.includes(scene.name)) $("builtin").value = scene.name;
  S.sel = null;
  setView();
  refresh();
  if (send_) sendScene();
}

function refresh() {
  drawScene(); updateForms(); updateSelectionPanel();
  $("undo").disabled = !S.undo.length; $("redo").disabled = !S.redo.length;
}

function addShape(kind) {
  const c = [-0.5, 0.0];
  const mat = { type: "diffuse", albedo: 0.5 };
  const o = { segment: { type: "segment", p0: [c[0], c[1] - 0.15], p1: [c[0], c[1] + 0.15] },
    polygon: { type: "polygon", points: [[c[0] - 0.12, c[1] - 0.1], [c[0] + 0.12, c[1] - 0.1], [c[0], c[1] + 0.12]] },
    box: { type: "box", x_min: c[0] - 0.1, x_max: c[0] + 0.1, y_min: c[1] - 0.1, y_max: c[1] + 0.1, rotation_deg: 0 },
    circle: { type: "circle", center: c, radius_m: 0.1 } }[kind];
  o.material = mat;
  edit((sc) => { sc.objects = sc.objects || []; sc.objects.push(o); });
  S.sel = S.scene.objects.length - 1; refresh();
}
function deleteSel() {
  if (S.sel === null) return;
  const i = S.sel;
  S.sel = null;
  edit((sc) => sc.objects.splice(i, 1));
}
function rotateSel(deg) {
  if (S.sel === null) return;
  const i = S.sel;
  edit((sc) => rotateShape(sc.objects[i], deg));
}

function updateSelectionPanel() {
  const o = S.sel !== null && S.scene.objects ? S.scene.objects[S.sel] : null;
  $("material-fields").hidden = !o;
  if (!o) {
    $("sel-name").textContent = "nothing selected: click a shape (drag moves it, handles move end points); drag the laser (red), sensor (green), wall ends, SPAD ends, laser spot";
    return;
  }
  const n = o.type === "segments" ? ` (${o.segments.length} segments)` : "";
  $("sel-name").textContent = `object ${S.sel}: ${o.type}${n}`;
  const m = o.material || { type: "diffuse", albedo: 0.5 };
  $("mat-type").value = m.type;
  for (const lab of document.querySelectorAll("[data-mat]")) {
    const k = lab.dataset.mat;
    lab.hidden = !MAT_FIELDS[m.type].includes(k);
    $("mat-" + k).value = m[k] !== undefined ? m[k] : MAT_DEFAULTS[k];
  }
}
function onMaterialChange() {
  if (S.sel === null) return;
  const i = S.sel, type = $("mat-type").value;
  edit((sc) => {
    const m = { type };
    for (const k of MAT_FIELDS[type]) {
      const v = parseFloat($("mat-" + k).value);
      m[k] = Number.isFinite(v) ? v : MAT_DEFAULTS[k];
    }
    sc.objects[i].material = m;
  });
}

// forms bound to scene paths (data-path="capture.n_bins")
function getPath(o, path) { return path.split(".").reduce((a, k) => (a == null ? a : a[k]), o); }
function setPath(o, path, v) {
  const ks = path.split("."), last = ks.pop();
  let a = o;
  for (const k of ks) { if (a[k] == null) a[k] = {}; a = a[k]; }
  a[last] = v;
}
function updateForms() {
  const sc = S.scene;
  for (const inp of document.querySelectorAll("[data-path]")) {
    const v = getPath(sc, inp.dataset.path);
    if (v !== undefined && document.activeElement !== inp) inp.value = v;
  }
  const r = sc.reconstruction || {};
  const g = $("grid");
  const res = r.resolution || [910, 512];
  const key = `${res[0]}x${res[1]}`;
  if (![...g.options].some((o) => o.value === key)) g.add(new Option(`${res[0]}×${res[1]}`, key));
  g.value = key;
  const cap = sc.capture || {};
  const tmax = (cap.t_start_m || 0) + (cap.n_bins || 3333) * (cap.delta_t_m || 0.003);
  if (document.activeElement !== $("tmax")) $("tmax").value = +tmax.toFixed(4);
  updateEmitterRows();
  for (const inp of document.querySelectorAll("input[data-slider]")) syncSlider(inp);
  const gate = $("gate");
  gate.max = tmax; gate.step = cap.delta_t_m || 0.003;
  gate.value = r.gate_time_m || 0;
  $("gate-value").textContent = `${(+gate.value).toFixed(3)} m` + (r.camera === "time-gated" ? "" : " (time-gated camera)");
  for (const b of $("spad-buttons").children)
    b.classList.toggle("on", (sc.spads && sc.spads.count) === +b.textContent);
}
function onFormChange(e) { applyInput(e.target, true, false); }
// one form field into the scene: `undoable` pushes an undo step, `live` sends throttled (a
// slider being dragged: one undo step per gesture, updates as fast as a drag)
function applyInput(inp, undoable, live) {
  const path = inp.dataset.path || inp.id;
  let v = inp.value;
  if (inp.dataset.kind === "int") v = Number(v);
  else if (inp.dataset.kind === "float") v = Number(v);
  if (inp.dataset.kind && !Number.isFinite(v)) { showError(`${path}: "${inp.value}" is not a number`); return; }
  const fn = (sc) => {
    if (path === "tmax") {   // max time captured: sets N_t
      const c = sc.capture, dt = c.delta_t_m || 0.003;
      c.n_bins = Math.max(1, Math.round((v - (c.t_start_m || 0)) / dt));
      return;
    }
    if (path.startsWith("emitters.") && path.endsWith(".type")) {
      const i = +path.split(".")[1];
      sc.emitters[i] = convertEmitter(sc.emitters[i], v);
      return;
    }
    setPath(sc, path, v);
    if (path === "reconstruction.camera" && v === "steady-state") sc.reconstruction.gate_time_m = 0;
  };
  if (!live) { edit(fn, undoable); return; }
  if (undoable) pushUndo();
  fn(S.scene);
  hideError();
  refresh();
  sendSceneThrottled();
}

// ---------------------------------------------------------------- sliders
// Every number field with data-slider="lo hi [log]" gets a range slider after it (Flatland's
// sliders); the number field stays for exact values. Dragging edits the scene live.
function makeSliders(root) {
  for (const inp of root.querySelectorAll("input[data-slider]")) {
    if (inp._slider) continue;
    const [lo, hi, scale] = inp.dataset.slider.split(" ");
    const a = +lo, b = +hi, log = scale === "log";
    const r = document.createElement("input");
    r.type = "range"; r.min = 0; r.max = 1000; r.step = 1; r.className = "slider";
    r.dataset.sliderFor = inp.dataset.path || inp.id;
    const lab = inp.closest("label");
    r.title = (lab && lab.title) || r.dataset.sliderFor;
    r._to = (v) => Math.max(0, Math.min(1000, 1000 * (log ? Math.log(v / a) / Math.log(b / a) : (v - a) / (b - a))));
    r._from = (u) => {
      const v = log ? a * Math.pow(b / a, u / 1000) : a + (b - a) * u / 1000;
      return inp.dataset.kind === "int" ? Math.round(v) : +v.toPrecision(3);
    };
    let gesture = false;
    r.addEventListener("input", () => {
      inp.value = r._from(+r.value);
      applyInput(inp, !gesture, true);
      gesture = true;
    });
    r.addEventListener("change", () => { gesture = false; });
    inp._slider = r;
    inp.after(r);
    syncSlider(inp);
  }
}
function syncSlider(inp) {
  const r = inp._slider;
  if (!r || document.activeElement === r) return;
  const v = Number(inp.value);
  if (Number.isFinite(v) && inp.value !== "") r.value = r._to(v);
}

// ---------------------------------------------------------------- emitters (light source)
// Scenes without a relay wall light the scene with emitters: Flatland's "emitter spread"
// (point, cone with its full angle, beam with its width, laser ray, area light).
const EMITTER_FIELDS = {
  point: [["power_w", "power (W)", "0.1 10 log"]],
  cone: [["spread_rad", "spread (rad)", "0.01 6.283"], ["direction_deg", "direction (°)", "-180 180"], ["power_w", "power (W)", "0.1 10 log"]],
  beam: [["width_m", "width (m)", "0.005 1 log"], ["direction_deg", "direction (°)", "-180 180"], ["power_w", "power (W)", "0.1 10 log"]],
  laser: [["direction_deg", "direction (°)", "-180 180"], ["power_w", "power (W)", "0.1 10 log"]],
  area: [["power_w", "power (W)", "0.1 10 log"]],
};
function convertEmitter(em, type) {
  if (em.type === type) return em;
  const power_w = em.power_w === undefined ? 1 : em.power_w;
  let pos = em.position, dir = em.direction_deg === undefined ? 0 : em.direction_deg;
  if (em.type === "area") {
    pos = [(em.p0[0] + em.p1[0]) / 2, (em.p0[1] + em.p1[1]) / 2];
    dir = Math.atan2(em.p0[0] - em.p1[0], em.p1[1] - em.p0[1]) * 180 / Math.PI;   // its left normal
  }
  switch (type) {
    case "point": return { type, position: pos, power_w };
    case "cone": return { type, position: pos, direction_deg: dir, spread_rad: 0.3 * Math.PI, power_w };
    case "beam": return { type, position: pos, direction_deg: dir, width_m: 0.1, power_w };
    case "laser": return { type, position: pos, direction_deg: dir, power_w };
    case "area": {
      const a = dir * Math.PI / 180, t = [Math.sin(a) * 0.1, -Math.cos(a) * 0.1];   // p1 - p0 ⟂ direction
      return { type, p0: [pos[0] - t[0], pos[1] - t[1]], p1: [pos[0] + t[0], pos[1] + t[1]], power_w };
    }
  }
  return em;
}
function updateEmitterRows() {
  const sc = S.scene, box = $("emitter-rows");
  const nlos = !!(sc.wall && sc.wall.p0);
  $("laser-note").hidden = !nlos;
  const ems = sc.emitters || [];
  const key = JSON.stringify(ems.map((e) => e.type));
  if (box.dataset.key !== key) {
    box.dataset.key = key;
    box.innerHTML = "";
    ems.forEach((em, i) => {
      const row = document.createElement("div");
      row.className = "emitter-row";
      let html = `emitter ${i}: <select data-path="emitters.${i}.type" title="emitter spread">` +
        Object.keys(EMITTER_FIELDS).map((t) => `<option${t === em.type ? " selected" : ""}>${t}</option>`).join("") + "</select> ";
      for (const [k, label, sl] of EMITTER_FIELDS[em.type] || [])
        html += `<label>${label} <input data-path="emitters.${i}.${k}" data-kind="float" data-slider="${sl}" type="number" step="any" class="w5"></label> `;
      row.innerHTML = html;
      box.appendChild(row);
      for (const inp of row.querySelectorAll("[data-path]")) inp.addEventListener("change", onFormChange);
    });
  }
  for (const inp of box.querySelectorAll("[data-path]")) {
    const v = getPath(sc, inp.dataset.path);
    if (v !== undefined && document.activeElement !== inp) inp.value = typeof v === "number" ? +v.toPrecision(6) : v;
  }
  makeSliders(box);
  $("light-box").hidden = !nlos && !ems.length;
}

function togglePlay() {
  if (S.playing) { clearInterval(S.playing); S.playing = null; $("play").textContent = "▶ play"; return; }
  if (S.scene.reconstruction.camera !== "time-gated")
    edit((sc) => { sc.reconstruction.camera = "time-gated"; });
  $("play").textContent = "❚❚ pause";
  S.playing = setInterval(() => {
    if (!S.lastFrame || S.lastFrame.header.seq < S.seq) return;   // wait for the last frame
    const cap = S.scene.capture, g = $("gate");
    let t = (S.scene.reconstruction.gate_time_m || 0) + 20 * cap.delta_t_m;
    if (t > +g.max) t = 0;
    edit((sc) => { sc.reconstruction.gate_time_m = +t.toFixed(6); }, false);
  }, 100);
}

// ---------------------------------------------------------------- wiring
function init() {
  for (const [w, h] of GRIDS) $("grid").add(new Option(`${w}×${h}`, `${w}x${h}`));
  for (const n of SPAD_COUNTS) {
    const b = document.createElement("button");
    b.textContent = n;
    b.addEventListener("click", () => edit((sc) => { sc.spads.count = n; delete sc.spads.points; }));
    $("spad-buttons").appendChild(b);
  }
  for (const inp of document.querySelectorAll("[data-path]")) inp.addEventListener("change", onFormChange);
  $("tmax").addEventListener("change", onFormChange);
  makeSliders(document);
  $("grid").addEventListener("change", () => {
    const [w, h] = $("grid").value.split("x").map(Number);
    edit((sc) => { sc.reconstruction.resolution = [w, h]; });
  });
  $("gate").addEventListener("input", () => {
    const t = +$("gate").value;
    edit((sc) => {
      sc.reconstruction.gate_time_m = t;
      if (sc.reconstruction.camera === "steady-state") sc.reconstruction.camera = "time-gated";
    }, false);
  });
  $("play").addEventListener("click", togglePlay);
  document.querySelectorAll("[data-add]").forEach((b) => b.addEventListener("click", () => addShape(b.dataset.add)));
  $("delete").addEventListener("click", deleteSel);
  $("rot-ccw").addEventListener("click", () => rotateSel(15));
  $("rot-cw").addEventListener("click", () => rotateSel(-15));
  $("undo").addEventListener("click", undo);
  $("redo").addEventListener("click", redo);
  $("stop").addEventListener("click", () => send({ type: "stop" }));
  $("error-close").addEventListener("click", hideError);
  $("mat-type").addEventListener("change", onMaterialChange);
  for (const k of ["albedo", "reflectance", "ior", "roughness"]) $("mat-" + k).addEventListener("change", onMaterialChange);
  $("builtin").addEventListener("change", () => {
    S.seq += 1; S.sentAt[S.seq] = performance.now();
    send({ type: "open", seq: S.seq, name: $("builtin").value });
  });
  $("upload").addEventListener("change", async () => {
    const f = $("upload").files[0];
    if (!f) return;
    if (f.size > S.limits.max_message_bytes) { showError(`${f.name}: ${f.size} bytes is more than the limit of ${S.limits.max_message_bytes} bytes`); return; }
    const text = await f.text();
    S.seq += 1; S.sentAt[S.seq] = performance.now();
    send({ type: "upload", seq: S.seq, filename: f.name, text });
    $("upload").value = "";
  });
  $("tone").addEventListener("change", () => {
    S.tone = $("tone").value;
    if (S.lastFrame && S.lastFrame.arrays.image) { drawRecon(); drawH(); }
    if (S.lastFrame && S.lastFrame.arrays.fluence) { S.fluenceURL = fluenceURL(S.lastFrame.arrays.fluence); drawScene(); }
  });
  $("show").addEventListener("change", () => { S.show = $("show").value; sendView(); drawRecon(); });
  $("fluence").addEventListener("change", () => { S.fluence = $("fluence").checked; sendView(); drawScene(); });
  $("schematic").addEventListener("change", drawScene);
  const svg = $("scene");
  svg.addEventListener("pointermove", onDragMove);
  svg.addEventListener("pointerup", onDragEnd);
  svg.addEventListener("pointercancel", onDragEnd);
  svg.addEventListener("pointerdown", () => { if (S.sel !== null) { S.sel = null; refresh(); } });
  document.addEventListener("keydown", (e) => {
    if (e.target.tagName === "INPUT" || e.target.tagName === "SELECT") return;
    if ((e.ctrlKey || e.metaKey) && e.key.toLowerCase() === "z") { e.preventDefault(); e.shiftKey ? redo() : undo(); }
    else if ((e.ctrlKey || e.metaKey) && e.key.toLowerCase() === "y") { e.preventDefault(); redo(); }
    else if (e.key === "Delete" || e.key === "Backspace") deleteSel();
    else if (e.key === "r") rotateSel(15);
    else if (e.key === "R") rotateSel(-15);
  });
  connect();
}
function sendView() { send({ type: "view", fluence: S.fluence, phase: S.show === "phase" }); }

document.addEventListener("DOMContentLoaded", init);
