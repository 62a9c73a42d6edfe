// refnlos studio page: scene editor (SVG, metres), live H and reconstruction (canvas figures
// with metre axes and colour bars). The scene is the dictionary of a refnlos TOML scene; every
// edit sends it whole to the server, which validates it like a scene file. No third-party code.
"use strict";

const GRIDS = [[56, 32], [114, 64], [227, 128], [256, 144], [455, 256], [910, 512], [1821, 1024]];
const SPAD_COUNTS = [16, 32, 64, 128, 256];
const MAT_FIELDS = { diffuse: ["albedo"], mirror: ["reflectance"], dielectric: ["ior"],
  rough_mirror: ["roughness", "reflectance"], rough_dielectric: ["roughness", "ior"] };
const MAT_DEFAULTS = { albedo: 0.5, reflectance: 1.0, ior: 1.5, roughness: 0.2 };
const MAT_WORDS = { albedo: "albedo: a reflectance in [0, 1] (e.g. 0.5)",
  reflectance: "reflectance: a number in [0, 1] (e.g. 1)",
  ior: "IOR: a positive index of refraction (e.g. 1.5)",
  roughness: "roughness: a positive number (e.g. 0.2)" };
const C_M_PER_S = 299792458.0;

const S = {
  ws: null, sid: null, scene: null, seq: 0, undo: [], redo: [], sel: null,
  lastFrame: null, frames: 0, builtins: [], errors: [], sentAt: {}, latency: [],
  firstFrameOf: {}, tone: "linear", show: "amplitude", fluence: false, fluenceURL: null,
  overlay: false, playing: null, limits: { max_message_bytes: 16 << 20 },
  // the last scene the server accepted (acknowledged), and what each sent edit changed
  validScene: null, validSeq: 0, sentScenes: {}, editPaths: {},
  // fields whose value was refused: key (data-path or id) -> {message, text}
  bad: {}, renderError: null, state: "", busy: null, reconNote: "", arrivals: [],
  materials: null, origin: null, plot: { recon: null, H: null },
};
window.studio = S;   // for the browser tests and the benchmark

const $ = (id) => document.getElementById(id);
// set an element's text / hidden only when it changes (a frame would restyle the page)
function setText(id, text) { const e = $(id); if (e.textContent !== text) e.textContent = text; }
function setHidden(id, h) { const e = $(id); if (e.hidden !== h) e.hidden = h; }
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

function sendText(text) {
  if (text.length > S.limits.max_message_bytes) {
    showError(`message: ${text.length} bytes is more than the limit of ${S.limits.max_message_bytes}`);
    return false;
  }
  if (S.ws && S.ws.readyState === 1) S.ws.send(text);
  return true;
}
function send(obj) { return sendText(JSON.stringify(obj)); }

function onText(m) {
  if (m.type === "hello") {
    S.sid = m.session; S.builtins = m.builtins; S.limits = m.limits || S.limits;
    S.materials = m.materials || null;
    const sel = $("builtin");
    sel.innerHTML = "";
    for (const n of m.builtins) sel.add(new Option(n, n));
    for (const [id, what] of [["dl-scene", "scene.toml"], ["dl-capture", "capture.h5"],
                              ["dl-npz", "image.npz"], ["dl-png", "image.png"],
                              ["dl-raw", "image_raw.png"], ["dl-h", "H.png"]])
      $(id).href = `/download/${S.sid}/${what}`;
    fillWallMaterials();
    S.sentAt[0] = performance.now();
    S.validSeq = 0;
    S.validScene = JSON.stringify(m.scene);
    S.origin = { kind: "open" };
    setScene(m.scene, false);
    setState("rendering the first image…");
  } else if (m.type === "scene") {     // an opened / uploaded / faceted scene becomes the page's
    pushUndo();
    clearAllBad();
    S.origin = m.origin || { kind: "open" };
    S.validSeq = Math.max(S.validSeq, m.seq || 0);
    S.validScene = JSON.stringify(m.scene);
    S.renderError = null;
    setScene(m.scene, false);
    hideError();
  } else if (m.type === "ack") {
    onAck(m);
  } else if (m.type === "error") {
    onError(m);
  } else if (m.type === "status") {
    onStatus(m);
  }
}

function onAck(m) {
  if (m.of !== "scene" || m.superseded || m.seq == null) return;
  const s = m.seq;
  if (s > S.validSeq) {
    S.validSeq = s;
    if (S.sentScenes[s] !== undefined) S.validScene = S.sentScenes[s];
  }
  for (const e of S.editPaths[s] || []) unmarkBad(e.key);
  for (const k of Object.keys(S.sentScenes)) if (+k < S.validSeq) delete S.sentScenes[k];
  for (const k of Object.keys(S.editPaths)) if (+k < S.validSeq - 50) delete S.editPaths[k];
  if (s === S.seq) { S.renderError = null; if (!Object.keys(S.bad).length) hideError(); }
  updateStale();
}

// An error of a sent edit: refused when read (before any ack: the server keeps its last valid
// scene) or when rendered (after the ack). A refused value does not stick: the page's scene
// goes back to the last valid one for that field (the field keeps showing what was typed,
// marked), so the next edit is not refused for it again.
function onError(m) {
  S.errors.push(m.message);
  const s = m.seq;
  if (s == null || S.sentScenes[s] === undefined && !(S.editPaths[s])) {
    showError(m.message);
    updateStale();
    return;
  }
  const paths = S.editPaths[s] || [];
  if (s > S.validSeq) {          // refused when read
    S.refusedUpTo = Math.max(S.refusedUpTo || 0, s);
    let valid = null;
    try { valid = JSON.parse(S.validScene); } catch (e) { valid = null; }
    let reverted = false;
    for (const e of paths) {
      markBad(e.key, m.message, e.text);
      if (valid && e.scenePath) {
        const v = getPath(valid, e.scenePath);
        if (v !== undefined) { setPath(S.scene, e.scenePath, clone(v)); reverted = true; }
      }
    }
    if (!reverted && s === S.seq && valid) S.scene = valid;      // no one field: all of it
    if (s === S.seq) {
      refresh();
      if (JSON.stringify(S.scene) !== S.validScene) sendScene([]);
    }
  } else {                       // refused when rendered: the scene stays, the image is stale
    for (const e of paths) markBad(e.key, m.message, e.text);
    S.renderError = { seq: s, message: m.message };
  }
  showError(m.message);
  updateStale();
}

function onStatus(m) {
  if (m.state === "imaging") {
    S.busy = { seq: m.seq, progress: m.progress || 0 };
    $("busy-text").textContent = `imaging ${m.camera || ""} ${m.grid ? m.grid.join("×") : ""}… ` +
      `${Math.round(100 * (m.progress || 0))} %` + (m.eta_s != null ? ` (${m.eta_s.toFixed(1)} s left)` : "");
    $("busy").hidden = false;
    return;
  }
  if (m.state === "imaging-cancelled") { setBusy(null); return; }
  // "done" only for the scene the page shows (not while a newer edit is on its way)
  if (m.state === "done" && m.seq === S.validSeq && S.seq <= Math.max(S.validSeq, S.refusedUpTo || 0)) {
    setBusy(null);
    setState(`render done (${fmtInt(m.samples)} paths/spot)`);
  }
  if (m.state === "stopped") { setBusy(null); setState("stopped"); S.stoppedSeq = S.validSeq; updateStale(); }
}
function setBusy(b) { S.busy = b; if (!b) $("busy").hidden = true; }
function setState(text) { S.state = text; setText("state", text); }

function showError(msg) { $("error-text").textContent = msg; $("error").hidden = false; }
function hideError() {
  const left = Object.values(S.bad);
  if (left.length) { showError(left[left.length - 1].message); return; }
  $("error").hidden = true; $("error-text").textContent = "";
}
function showNotice(msg) {
  if (!msg) return;
  $("notice-text").textContent = msg; $("notice").hidden = false;
}

// fields marked as refused
function inputsOf(key) {
  return [...document.querySelectorAll("input, select")].filter(
    (e) => e.dataset.path === key || e.id === key);
}
function markBad(key, message, text) {
  if (!key) return;
  S.bad[key] = { message, text };
  for (const e of inputsOf(key)) {
    e.classList.add("bad"); e.dataset.badTitle = message;
    if (text !== undefined && e.tagName === "INPUT") e.value = text;
  }
}
function unmarkBad(key) {
  if (!(key in S.bad)) return;
  delete S.bad[key];
  for (const e of inputsOf(key)) { e.classList.remove("bad"); delete e.dataset.badTitle; }
}
function clearAllBad() { for (const k of Object.keys(S.bad)) unmarkBad(k); }

// the image is stale when it is not of the scene the page shows: a refused field, a render
// error, or (for more than 0.4 s) an edit whose first frame has not come yet
function updateStale() {
  const f = S.lastFrame, badge = $("recon-stale");
  let why = "";
  const bad = Object.keys(S.bad);
  if (bad.length) why = `stale: ${bad.join(", ")} was refused; the image is of the last valid scene`;
  else if (S.renderError) why = `stale: the scene of edit ${S.renderError.seq} could not be rendered; the image is of an earlier scene`;
  else if (f && f.header.seq < S.validSeq) {
    const sent = S.sentAt[S.validSeq];
    if ((S.stoppedSeq || 0) >= S.validSeq)
      why = `stale: image of edit ${f.header.seq}; Stop ended the image of edit ${S.validSeq}`;
    else if (sent !== undefined && performance.now() - sent > 400)
      why = `stale: image of edit ${f.header.seq}, waiting for edit ${S.validSeq}`;
  }
  if (badge.hidden !== !why) badge.hidden = !why;
  if (badge.textContent !== why) badge.textContent = why;
}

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
  S.arrivals.push(f.receivedAt);
  while (S.arrivals.length && f.receivedAt - S.arrivals[0] > 3000) S.arrivals.shift();
  if (h.seq === S.seq) {
    if (!(h.seq in S.firstFrameOf)) {
      S.firstFrameOf[h.seq] = f.receivedAt;
      const sent = S.sentAt[h.seq];
      if (sent !== undefined) {
        S.latency.unshift({ seq: h.seq, page_s: (f.receivedAt - sent) / 1000,
          server_s: h.edit_to_frame_s, batches: h.batches, batch_s: h.batch_s, recon_s: h.recon_s });
        S.latency.length = Math.min(S.latency.length, 8);
        drawLatency();
      }
    }
  }
  if (S.busy && h.seq >= S.busy.seq) setBusy(null);
  if (S.renderError && h.seq > S.renderError.seq) S.renderError = null;
  if (h.seq >= S.validSeq && !h.fluence_only) {
    if (h.samples < h.total && !h.final) setState(`rendering edit ${h.seq}: ${(100 * h.samples / h.total).toFixed(1)} %`);
    else if (h.final && !/done|stopped/.test(S.state)) setState(`image of edit ${h.seq} updated`);
  } else if (h.fluence_only && h.seq >= S.validSeq) {
    setState(h.final ? "fluence done" : `rendering the fluence: round ${h.batches}`);
  }
  if (f.arrays.image) {
    drawRecon();
    // H and the kernel plot change with the render (not with a re-imaging): drawn when they do
    // (during a render at most 10 times a second, and the last state always: H changes little
    // from batch to batch; the reconstruction is drawn every frame)
    const hk = [h.render, h.samples, h.batches, S.tone, h.H_max].join(":");
    if (hk !== S.hKey) {
      const now = performance.now(), newRender = h.render !== S.hRender;
      clearTimeout(S.hTimer);
      if (newRender || h.final || now - (S.hDrawnAt || 0) >= 100) {
        S.hKey = hk; S.hRender = h.render; S.hDrawnAt = now; drawH();
      } else {
        S.hTimer = setTimeout(() => { S.hKey = hk; S.hDrawnAt = performance.now(); drawH(); }, 100);
      }
    }
    const kr = f.arrays.kernel_re ? f.arrays.kernel_re.data : null;
    const kk = kr ? [h.kernel_half_m, kr.length, kr[kr.length >> 1], kr[(kr.length >> 1) + 3], kr[kr.length >> 2]].join(":") : "none";
    if (kk !== S.kKey) { S.kKey = kk; drawKernel(); }
  } else { S.hKey = S.kKey = null; noCapture(); }
  drawStats();
  drawFrameTimes();
  updateStale();
  if (f.arrays.fluence) { S.fluenceURL = fluenceURL(f.arrays.fluence); drawScene(); }
}

// ---------------------------------------------------------------- colour maps and tones
// matplotlib's "hot" (piecewise linear), "RdBu_r" (diverging, for signed values, zero at the
// white centre) and "twilight" (cyclic, for phases): the command line's figures' maps.
const RDBU_R = [[5,48,97],[23,82,144],[42,113,178],[63,142,192],[107,172,209],[155,201,224],[194,221,236],[224,236,243],[247,246,246],[251,229,216],[251,204,180],[245,170,137],[228,128,102],[208,85,72],[186,40,50],[147,14,38],[103,0,31]];
const TWILIGHT = [[226,217,226],[209,213,218],[179,198,206],[149,181,199],[123,161,194],[107,140,191],[98,118,186],[95,94,179],[94,67,165],[89,42,143],[78,24,111],[61,17,77],[47,20,54],[63,18,61],[88,22,71],[116,30,79],[142,44,80],[162,64,80],[178,86,82],[190,111,91],[198,137,108],[204,163,137],[212,188,172],[221,208,206],[226,217,226]];
function hot(v) {
  return [Math.min(1, v / 0.365), Math.min(1, Math.max(0, (v - 0.365) / 0.381)),
          Math.min(1, Math.max(0, (v - 0.746) / 0.254))];
}
function table(tab, v) {
  const x = Math.min(1, Math.max(0, v)) * (tab.length - 1), i = Math.min(tab.length - 2, Math.floor(x)), f = x - i;
  const a = tab[i], b = tab[i + 1];
  return [(a[0] + f * (b[0] - a[0])) / 255, (a[1] + f * (b[1] - a[1])) / 255, (a[2] + f * (b[2] - a[2])) / 255];
}
const CMAPS = { hot, RdBu_r: (v) => table(RDBU_R, v), twilight: (v) => table(TWILIGHT, v) };

// The picture's normalisation, as refnlos.plot.capture.value_norm: non-negative values from 0
// to the maximum (linear, sqrt, or the top 3 decades for log); signed values from -max|v| to
// +max|v| with 0 at the centre (sqrt: sign·sqrt|v|; log: symmetric log, linear within 1e-3);
// phases from -pi to pi.
function makeNorm(data, tone, kind) {
  if (kind === "phase") return { kind, cmap: "twilight", vmin: -Math.PI, vmax: Math.PI, tone: "linear",
    f: (v) => (v + Math.PI) / (2 * Math.PI), lin: [0.5, 0.5 / Math.PI] };
  let lo = Infinity, hi = -Infinity;
  for (const v of data) if (Number.isFinite(v)) { if (v < lo) lo = v; if (v > hi) hi = v; }
  const signed = kind === "signed" || lo < 0;
  if (signed) {
    let m = Math.max(Math.abs(lo), Math.abs(hi));
    if (!(m > 0)) m = 1;
    let g;
    if (tone === "sqrt") g = (a) => Math.sqrt(a);
    else if (tone === "log") g = (a) => (a < 1e-3 ? 0.05 * a / 1e-3 : 0.05 + 0.95 * (Math.log10(a) + 3) / 3);
    else g = (a) => a;
    return { kind: "signed", cmap: "RdBu_r", vmin: -m, vmax: m, tone,
      lin: tone === "sqrt" || tone === "log" ? null : [0.5, 0.5 / m],
      f: (v) => 0.5 + 0.5 * Math.sign(v) * g(Math.min(1, Math.abs(v) / m)) };
  }
  if (!(hi > 0)) hi = 1;
  let f;
  if (tone === "sqrt") f = (v) => Math.sqrt(Math.max(0, v) / hi);
  else if (tone === "log") f = (v) => Math.min(1, Math.max(0, 1 + Math.log10(Math.max(v / hi, 1e-300)) / 3));
  else f = (v) => Math.max(0, v) / hi;
  return { kind: "positive", cmap: "hot", vmin: tone === "log" ? hi * 1e-3 : 0, vmax: hi, tone, f,
    lin: tone === "sqrt" || tone === "log" ? null : [0, 1 / hi] };
}

// the same display normalisation as refnlos.io.images.tone_map (the fluence picture)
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

// colour look-up tables (1024 entries per map)
const LUTS = {};
function lut(name) {
  if (!LUTS[name]) {
    const cm = CMAPS[name], t = new Uint8ClampedArray(3 * 1024);
    for (let i = 0; i < 1024; i++) { const c = cm(i / 1023); t[3 * i] = 255 * c[0]; t[3 * i + 1] = 255 * c[1]; t[3 * i + 2] = 255 * c[2]; }
    LUTS[name] = t;
  }
  return LUTS[name];
}
// an offscreen canvas of a (ny, nx) array: rows with y up unless rowsDown
function rasterize(arr, norm, rowsDown, cmapName) {
  const [ny, nx] = arr.shape;
  const off = document.createElement("canvas");
  off.width = nx; off.height = ny;
  const ctx = off.getContext("2d");
  const img = ctx.createImageData(nx, ny);
  const t = lut(cmapName || norm.cmap), out = img.data, d = arr.data, f = norm.f;
  const lin = norm.lin;      // u = lin[0] + lin[1] * v (linear norms: no call per pixel)
  for (let iy = 0; iy < ny; iy++) {
    const row = rowsDown ? iy : ny - 1 - iy;
    let k = 4 * row * nx, j = iy * nx;
    for (let ix = 0; ix < nx; ix++, k += 4, j++) {
      const v = d[j];
      if (v !== v || v === Infinity || v === -Infinity) { out[k] = out[k + 1] = out[k + 2] = 128; out[k + 3] = 255; continue; }
      let u = lin ? lin[0] + lin[1] * v : f(v);
      u = u < 0 ? 0 : u > 1 ? 1 : u;
      const c = 3 * ((u * 1023 + 0.5) | 0);
      out[k] = t[c]; out[k + 1] = t[c + 1]; out[k + 2] = t[c + 2]; out[k + 3] = 255;
    }
  }
  ctx.putImageData(img, 0, 0);
  return off;
}

function paint(canvas, arr, opts) {   // the fluence picture (hot, tone-mapped like tone_map)
  const [ny, nx] = arr.shape;
  const v = toneMap(arr.data, opts.tone || S.tone);
  const off = rasterize({ shape: [ny, nx], data: v }, { f: (x) => x, lin: [0, 1] }, !!opts.rowsDown, "hot");
  if (opts.returnCanvas) return off;
  const g = canvas.getContext("2d");
  g.imageSmoothingEnabled = false;
  g.clearRect(0, 0, canvas.width, canvas.height);
  g.drawImage(off, 0, 0, canvas.width, canvas.height);
  return off;
}

// ---------------------------------------------------------------- axes, ticks, colour bars
function niceStep(range, n) {
  const raw = range / Math.max(1, n), p = Math.pow(10, Math.floor(Math.log10(raw))), r = raw / p;
  return (r < 1.5 ? 1 : r < 3.5 ? 2 : r < 7.5 ? 5 : 10) * p;
}
function niceTicks(lo, hi, n = 6) {
  if (!(hi > lo)) return [lo];
  const st = niceStep(hi - lo, n), out = [];
  for (let v = Math.ceil(lo / st - 1e-9) * st; v <= hi + 1e-9 * st; v += st) out.push(Math.abs(v) < st * 1e-9 ? 0 : v);
  return out;
}
function fmtTick(v, step) {
  const d = Math.max(0, Math.min(6, -Math.floor(Math.log10(step || 1) + 1e-9)));
  return v.toFixed(d);
}
function fmtVal(v) {
  if (v === 0) return "0";
  const a = Math.abs(v);
  return (a < 1e-2 || a >= 1e4) ? v.toExponential(1) : +v.toPrecision(3) + "";
}
// axes frame, ticks and labels around the plot rectangle r = {x, y, w, h} (canvas px)
function drawAxes(g, r, xr, yr, xlabel, ylabel, top) {
  g.save();
  g.strokeStyle = "#bbb"; g.fillStyle = "#ccc"; g.lineWidth = 1; g.font = "10px sans-serif";
  g.strokeRect(r.x + 0.5, r.y + 0.5, r.w - 1, r.h - 1);
  const X = (v) => r.x + (v - xr[0]) / (xr[1] - xr[0]) * r.w, Y = (v) => r.y + (yr[1] - v) / (yr[1] - yr[0]) * r.h;
  const xt = niceTicks(xr[0], xr[1], Math.max(3, Math.round(r.w / 70))), xs = xt.length > 1 ? xt[1] - xt[0] : 1;
  g.textAlign = "center"; g.textBaseline = "top";
  g.beginPath();
  for (const v of xt) { const x = X(v); g.moveTo(x, r.y + r.h); g.lineTo(x, r.y + r.h + 4); }
  g.stroke();
  for (const v of xt) g.fillText(fmtTick(v, xs), X(v), r.y + r.h + 5);
  const yt = niceTicks(yr[0], yr[1], Math.max(3, Math.round(r.h / 45))), ys = yt.length > 1 ? yt[1] - yt[0] : 1;
  g.textAlign = "right"; g.textBaseline = "middle";
  g.beginPath();
  for (const v of yt) { const y = Y(v); g.moveTo(r.x, y); g.lineTo(r.x - 4, y); }
  g.stroke();
  for (const v of yt) g.fillText(fmtTick(v, ys), r.x - 6, Y(v));
  g.textAlign = "center"; g.textBaseline = "bottom";
  g.fillText(xlabel, r.x + r.w / 2, r.y + r.h + 30);
  g.save(); g.translate(r.x - 40, r.y + r.h / 2); g.rotate(-Math.PI / 2); g.textBaseline = "top"; g.fillText(ylabel, 0, 0); g.restore();
  if (top) {   // a second x axis on top: top.f maps the bottom axis's values, top.label
    const tr = [top.f(xr[0]), top.f(xr[1])];
    const tt = niceTicks(tr[0], tr[1], Math.max(3, Math.round(r.w / 70))), ts = tt.length > 1 ? tt[1] - tt[0] : 1;
    g.textBaseline = "bottom";
    g.beginPath();
    for (const v of tt) { const x = r.x + (v - tr[0]) / (tr[1] - tr[0]) * r.w; g.moveTo(x, r.y); g.lineTo(x, r.y - 4); }
    g.stroke();
    for (const v of tt) g.fillText(fmtTick(v, ts), r.x + (v - tr[0]) / (tr[1] - tr[0]) * r.w, r.y - 5);
    g.textAlign = "left"; g.fillText(top.label, r.x + r.w + 6, r.y - 5);
  }
  g.restore();
  return { xticks: xt, yticks: yt };
}
// the axes (frame, ticks, labels) drawn once per (canvas, ranges, labels) into a transparent
// layer and copied onto each frame (text is the dearest part of a frame)
const AXES = {};
function cachedAxes(g, id, r, xr, yr, xlabel, ylabel, top) {
  const key = JSON.stringify([g.canvas.width, g.canvas.height, r, xr, yr, xlabel, ylabel, top ? top.label : null]);
  let e = AXES[id];
  if (!e || e.key !== key) {
    const c = document.createElement("canvas"); c.width = g.canvas.width; c.height = g.canvas.height;
    const ticks = drawAxes(c.getContext("2d"), r, xr, yr, xlabel, ylabel, top);
    e = AXES[id] = { key, c, ticks };
  }
  g.drawImage(e.c, 0, 0);
  return e.ticks;
}
function colourbarTicks(norm) {
  if (norm.kind === "phase") return [-Math.PI, -Math.PI / 2, 0, Math.PI / 2, Math.PI];
  if (norm.tone === "log" && norm.kind === "positive") {
    const out = []; for (let k = 0; k <= 3; k++) out.push(norm.vmax * Math.pow(10, -k)); return out.reverse();
  }
  if (norm.tone === "log" && norm.kind === "signed") {
    const m = norm.vmax; return [-m, -m / 10, -m / 100, 0, m / 100, m / 10, m];
  }
  return niceTicks(norm.vmin, norm.vmax, 5);
}
// the colour map as a 1 x 256 image (drawn scaled into the colour bar: one call, not a rect
// per pixel row)
const BARS = {};
function barImage(name) {
  if (!BARS[name]) {
    const c = document.createElement("canvas"); c.width = 1; c.height = 256;
    const g = c.getContext("2d"), img = g.createImageData(1, 256), t = lut(name);
    for (let i = 0; i < 256; i++) {
      const k = 3 * Math.round((1 - i / 255) * 1023);
      img.data[4 * i] = t[k]; img.data[4 * i + 1] = t[k + 1]; img.data[4 * i + 2] = t[k + 2]; img.data[4 * i + 3] = 255;
    }
    g.putImageData(img, 0, 0);
    BARS[name] = c;
  }
  return BARS[name];
}
// a vertical colour bar in rectangle r with ticks and the rotated label (quantity and unit)
function drawColourbar(g, r, norm, label) {
  g.save();
  g.imageSmoothingEnabled = true;
  g.drawImage(barImage(norm.cmap), r.x, r.y, r.w, r.h);
  g.strokeStyle = "#bbb"; g.strokeRect(r.x + 0.5, r.y + 0.5, r.w - 1, r.h - 1);
  g.fillStyle = "#ccc"; g.font = "10px sans-serif"; g.textAlign = "left"; g.textBaseline = "middle";
  const ticks = colourbarTicks(norm);
  for (const v of ticks) {
    const u = norm.f(v);
    if (!(u >= -1e-6 && u <= 1 + 1e-6)) continue;
    const y = r.y + (1 - u) * r.h;
    g.beginPath(); g.moveTo(r.x + r.w, y); g.lineTo(r.x + r.w + 3, y); g.stroke();
    g.fillText(norm.kind === "phase" ? ["−π", "−π/2", "0", "π/2", "π"][ticks.indexOf(v)] : fmtVal(v), r.x + r.w + 5, y);
  }
  g.save(); g.translate(r.x + r.w + 50, r.y + r.h / 2); g.rotate(-Math.PI / 2);
  g.textAlign = "center"; g.textBaseline = "top"; g.font = "10px sans-serif";
  let text = label;
  while (g.measureText(text).width > r.h + 40 && text.length > 8) text = text.slice(0, -2);
  g.fillText(text === label ? label : text + "…", 0, 0);
  g.restore();
  g.restore();
  return ticks;
}

// ---------------------------------------------------------------- the reconstruction figure
const FIG = { L: 54, R: 96, T: 8, B: 52, W: 610 };
const OVERLAY = { wall: "#00bfff", spads: "#39ff14", laser: "#ff00ff", geometry: "#00ffff" };

// the part of the rectangle [x0, x1] x [y0, y1] behind the wall's line (away from its normal):
// the mirror region (refnlos.plot.setup.behind_wall_polygon)
function behindWallPolygon(setup, ext) {
  const [x0, x1, y0, y1] = ext;
  const rect = [[x0, y0], [x1, y0], [x1, y1], [x0, y1]], p = setup.wall[0], n = setup.normal;
  const side = (q) => (q[0] - p[0]) * n[0] + (q[1] - p[1]) * n[1];
  const out = [];
  for (let i = 0; i < 4; i++) {
    const a = rect[i], b = rect[(i + 1) % 4], sa = side(a), sb = side(b);
    if (sa < 0) out.push(a);
    if ((sa < 0) !== (sb < 0) && sa !== sb) { const t = sa / (sa - sb); out.push([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]); }
  }
  return out;
}

function reconValues(f) {
  // what the "show" menu picks: the image, Re I (image · cos phase), or the phase
  const img = f.arrays.image;
  if (S.show === "phase" && f.arrays.phase) return { arr: f.arrays.phase, kind: "phase", part: "phase" };
  if (S.show === "real" && f.arrays.phase) {
    const out = new Float32Array(img.data.length), ph = f.arrays.phase.data;
    for (let i = 0; i < out.length; i++) out[i] = img.data[i] * Math.cos(ph[i]);
    return { arr: { shape: img.shape, data: out }, kind: "signed", part: "real" };
  }
  return { arr: img, kind: null, part: "image" };
}

function drawRecon() {
  const f = S.lastFrame;
  if (!f || !f.arrays.image) return;
  const h = f.header, c = $("recon"), g = c.getContext("2d");
  const [x0, x1, y0, y1] = h.extent;
  let pw = FIG.W - FIG.L - FIG.R, ph = pw * (y1 - y0) / (x1 - x0);
  if (ph > 420) { ph = 420; pw = ph * (x1 - x0) / (y1 - y0); }
  if (ph < 90) ph = 90;
  const r = { x: FIG.L, y: FIG.T, w: Math.round(pw), h: Math.round(ph) };
  // (resizing a canvas reallocates it: only when the size changes)
  if (c.width !== FIG.W) c.width = FIG.W;
  if (c.height !== r.h + FIG.T + FIG.B) c.height = r.h + FIG.T + FIG.B;
  g.fillStyle = "#15171b"; g.fillRect(0, 0, c.width, c.height);
  const v = reconValues(f);
  const norm = makeNorm(v.arr.data, v.part === "phase" ? "linear" : S.tone, v.kind);
  const off = rasterize(v.arr, norm, false);
  g.imageSmoothingEnabled = false;
  g.drawImage(off, r.x, r.y, r.w, r.h);
  const X = (x) => r.x + (x - x0) / (x1 - x0) * r.w, Y = (y) => r.y + (y1 - y) / (y1 - y0) * r.h;
  const info = { extent: [x0, x1, y0, y1], plotRect: r, cmap: norm.cmap, vmin: norm.vmin, vmax: norm.vmax,
    tone: norm.tone, part: v.part, label: "", overlay: {}, hatched: [], legend: [] };
  // the set-up over the image: mirror region hatched, true geometry, wall, SPADs, laser spots
  g.save();
  g.beginPath(); g.rect(r.x, r.y, r.w, r.h); g.clip();
  const st = h.setup;
  if (st) {
    const poly = behindWallPolygon(st, [x0, x1, y0, y1]);
    if (poly.length >= 3) {
      g.save();
      g.beginPath(); poly.forEach((p, i) => (i ? g.lineTo(X(p[0]), Y(p[1])) : g.moveTo(X(p[0]), Y(p[1])))); g.closePath();
      g.fillStyle = "rgba(153,153,153,0.3)"; g.fill(); g.clip();
      g.strokeStyle = "rgba(230,230,230,0.6)"; g.lineWidth = 1;
      g.beginPath();
      for (let s = -r.h; s < r.w + r.h; s += 8) { g.moveTo(r.x + s, r.y + r.h); g.lineTo(r.x + s + r.h, r.y); }
      g.stroke();
      g.restore();
      info.hatched = poly;
      info.legend.push("behind the relay wall (mirror image)");
    }
  }
  if (S.overlay && f.arrays.geometry) {
    const gd = f.arrays.geometry.data;
    g.strokeStyle = OVERLAY.geometry; g.lineWidth = 0.9; g.beginPath();
    for (let i = 0; i + 3 < gd.length; i += 4) { g.moveTo(X(gd[i]), Y(gd[i + 1])); g.lineTo(X(gd[i + 2]), Y(gd[i + 3])); }
    g.stroke();
    info.overlay.geometry = gd.length / 4;
    info.legend.push("true geometry");
  }
  if (st) {
    g.strokeStyle = OVERLAY.wall; g.lineWidth = 2;
    g.beginPath(); g.moveTo(X(st.wall[0][0]), Y(st.wall[0][1])); g.lineTo(X(st.wall[1][0]), Y(st.wall[1][1])); g.stroke();
    g.fillStyle = OVERLAY.spads;
    g.beginPath();
    for (const p of st.spads) { const x = X(p[0]), y = Y(p[1]); g.moveTo(x + 1.4, y); g.arc(x, y, 1.4, 0, 2 * Math.PI); }
    g.fill();
    let spots = st.laser_spots;
    if (st.mode === "confocal" && spots.length > 1) spots = [spots[0], spots[spots.length - 1]];
    for (const p of spots) star(g, X(p[0]), Y(p[1]), 5, OVERLAY.laser);
    info.overlay.wall = st.wall; info.overlay.spads = st.spads.length; info.overlay.laser_spots = spots.length;
    info.legend.push("relay wall", `${st.spads.length} SPADs`,
      st.mode === "confocal" ? "laser spots = SPADs (confocal)" : spots.length === 1 ? "laser spot" : `${spots.length} laser spots`);
  }
  g.restore();
  drawLegend(g, r, info.legend);
  const ax = cachedAxes(g, "recon", r, [x0, x1], [y0, y1], "x (m)", "y (m)");
  info.xticks = ax.xticks; info.yticks = ax.yticks;
  const labels = h.labels || {};
  info.label = v.part === "phase" ? labels.phase : v.part === "real" ? labels.real : labels.image;
  info.cbarTicks = drawColourbar(g, { x: r.x + r.w + 12, y: r.y, w: 14, h: r.h }, norm, info.label || "");
  S.plot.recon = info;
  const pk = S.peak();
  const behind = pk && st ? ((pk[0] - st.wall[0][0]) * st.normal[0] + (pk[1] - st.wall[0][1]) * st.normal[1] < 0) : false;
  setText("peak", pk ? `brightest voxel (${pk[0].toFixed(3)}, ${pk[1].toFixed(3)}) m` +
    (behind ? " — behind the relay wall (mirror image)" : "") +
    (S.show !== "amplitude" && !f.arrays.phase ? ` — no ${S.show === "real" ? "complex image" : "phase"} for this filter` : "") : "");
  setText("recon-title", reconTitle(h));
  const notes = [h.notice, S.reconNote].filter((x) => x);
  setText("recon-notice", notes.join(" · "));
  setHidden("recon-notice", !notes.length);
}
function star(g, x, y, r, col) {
  g.save(); g.fillStyle = col; g.strokeStyle = "#000"; g.lineWidth = 0.6; g.beginPath();
  for (let i = 0; i < 10; i++) {
    const a = -Math.PI / 2 + i * Math.PI / 5, rr = i % 2 ? r * 0.45 : r;
    i ? g.lineTo(x + rr * Math.cos(a), y + rr * Math.sin(a)) : g.moveTo(x + rr * Math.cos(a), y + rr * Math.sin(a));
  }
  g.closePath(); g.fill(); g.stroke(); g.restore();
}
// the legend: one line under the x axis (it never hides a part of the image)
function drawLegend(g, r, items) {
  if (!items.length) return;
  const cols = { "relay wall": OVERLAY.wall, "true geometry": OVERLAY.geometry };
  g.save(); g.font = "10px sans-serif"; g.textBaseline = "middle";
  let x = r.x, y = r.y + r.h + 44;
  for (const t of items) {
    const col = cols[t] || (t.includes("SPAD") && !t.includes("laser") ? OVERLAY.spads : t.includes("laser") ? OVERLAY.laser : "rgba(200,200,200,0.8)");
    g.fillStyle = col; g.fillRect(x, y - 3, 10, 6);
    g.fillStyle = "#ccc"; g.fillText(t, x + 13, y);
    x += 13 + g.measureText(t).width + 12;
  }
  g.restore();
}
function reconTitle(h) {
  const base = ((h.labels && h.labels.title) || `${h.camera} / ${h.filter}`).replace(/, gate t_g = .*$/, "");
  if (h.camera === "steady-state") return `${base}, all gates summed`;
  const gt = h.gate_time_m || 0;
  return `${base}, t_g = ${gt.toFixed(3)} m (${(gt / C_M_PER_S * 1e9).toFixed(3)} ns)` +
    (h.camera === "confocal" && gt !== 0 ? " — the confocal camera gated: not its focused image (t_g = 0)" : "");
}

function noCapture() {   // a scene without a relay wall: its fluence is the whole render
  S.plot.recon = null; S.plot.H = null;
  $("peak").textContent = "";
  $("h-caption").textContent = "";
}

// ---------------------------------------------------------------- H figure
const HFIG = { L: 58, R: 96, T: 24, B: 36 };
function drawH() {
  const f = S.lastFrame;
  if (!f || !f.arrays.H) return;
  const h = f.header, c = $("H"), g = c.getContext("2d");
  const [S_, cols] = f.arrays.H.shape;
  g.fillStyle = "#15171b"; g.fillRect(0, 0, c.width, c.height);
  const r = { x: HFIG.L, y: HFIG.T, w: c.width - HFIG.L - HFIG.R, h: c.height - HFIG.T - HFIG.B };
  const t0 = h.t_start_m, t1 = t0 + cols * h.H_bins_per_column * h.delta_t_m;
  const ax = h.spad_axis || { pos: Array.from({ length: S_ }, (_, i) => i), label: "SPAD index" };
  const pos = ax.pos, inc = pos.length < 2 || pos[pos.length - 1] >= pos[0];
  const half = pos.length > 1 ? Math.abs(pos[pos.length - 1] - pos[0]) / (pos.length - 1) / 2 : 0.005;
  const ylo = Math.min(pos[0], pos[pos.length - 1]) - half, yhi = Math.max(pos[0], pos[pos.length - 1]) + half;
  const norm = makeNorm(f.arrays.H.data, S.tone, (h.H_min || 0) < 0 ? "signed" : null);
  const off = rasterize(f.arrays.H, norm, !inc);   // row 0 at the bottom when positions grow
  g.imageSmoothingEnabled = false;
  g.drawImage(off, r.x, r.y, r.w, r.h);
  cachedAxes(g, "H", r, [t0, t1], [ylo, yhi], "time: optical path length (m)", ax.label,
    { f: (m) => m / C_M_PER_S * 1e9, label: "ns" });
  const label = (h.labels && h.labels.H) || "H";
  drawColourbar(g, { x: r.x + r.w + 12, y: r.y, w: 14, h: r.h }, norm, label);
  S.plot.H = { xlim: [t0, t1], ylim: [ylo, yhi], ylabel: ax.label, xlabel: "time: optical path length (m)",
    toplabel: "ns", ns: [t0 / C_M_PER_S * 1e9, t1 / C_M_PER_S * 1e9], cmap: norm.cmap, label };
  setText("h-caption", `${S_} SPADs × ${cols} columns ` +
    `(${h.H_bins_per_column} bins of Δt = ${h.delta_t_m} m = ${fmtTime(h.delta_t_m)} each), max ${h.H_max.toExponential(3)}` +
    (h.H_laser_rows ? ` — exhaustive: laser spot 1 of ${h.H_laser_rows} shown` : ""));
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
  g.fillStyle = "#888"; g.fillText(`t = ±${half.toFixed(3)} m (±${fmtTime(half)})`, c.width - 150, c.height - 4);
}

function fmtInt(n) { return Number(n).toLocaleString("en-US"); }
// an optical path length in metres as a time (ps below 1 ns)
function fmtTime(m) {
  const t = m / C_M_PER_S;
  if (!Number.isFinite(t)) return "–";
  if (Math.abs(t) < 1e-9) return `${+(t * 1e12).toPrecision(4)} ps`;
  return `${+(t * 1e9).toPrecision(4)} ns`;
}

function drawStats() {
  const h = S.lastFrame.header;
  $("progress").value = h.total ? h.samples / h.total : 0;
  const eta = h.eta_s == null ? "–" : `${h.eta_s.toFixed(1)} s`;
  if (h.fluence_only) {
    $("stats").textContent = `fluence: ${fmtInt(h.samples)} / ${fmtInt(h.total)} paths · round ${h.batches}`;
    return;
  }
  $("stats").textContent = `${fmtInt(h.samples)} / ${fmtInt(h.total)} paths per spot · ` +
    `${h.paths_per_s ? fmtInt(Math.round(h.paths_per_s)) : "–"} paths/s (tracing) · ` +
    `${(100 * h.samples / h.total).toFixed(1)} % · ETA ${h.samples >= h.total ? "–" : eta} · batch ${h.batches}`;
}
function drawFrameTimes() {
  const h = S.lastFrame.header, a = S.arrivals;
  const fps = a.length > 1 && a[a.length - 1] > a[0] ? (a.length - 1) / ((a[a.length - 1] - a[0]) / 1000) : null;
  const ms = (s) => (s == null ? "–" : `${(1000 * s).toFixed(0)} ms`);
  setText("frame-ms", h.fluence_only ? "fluence picture" :
    `last frame: render ${ms(h.batch_s)} · reconstruction ${ms(h.recon_s)}`);
  setText("fps", `${fps == null ? "–" : fps.toFixed(1)} frames/s`);
  S.fps = fps;
}

function drawLatency() {
  const tb = $("latency").tBodies[0];
  tb.innerHTML = "";
  const ms = (s) => (s == null ? "–" : (1000 * s).toFixed(0));
  for (const r of S.latency) {
    const tr = tb.insertRow();
    for (const v of [r.seq, `${r.page_s.toFixed(3)} s`,
                     r.server_s == null ? "–" : `${r.server_s.toFixed(3)} s`, ms(r.batch_s), ms(r.recon_s), r.batches])
      tr.insertCell().textContent = v;
  }
}

// brightest voxel of the last reconstruction the page received: (x, y) metres
S.peak = function () {
  const f = S.lastFrame;
  if (!f || !f.arrays.image) return null;
  const { shape: [ny, nx], data } = f.arrays.image;
  let best = -Infinity, bi = 0;
  for (let i = 0; i < data.length; i++) if (data[i] > best) { best = data[i]; bi = i; }
  const [x0, x1, y0, y1] = f.header.extent;
  const ix = bi % nx, iy = Math.floor(bi / nx);
  return [x0 + (ix + 0.5) * (x1 - x0) / nx, y0 + (iy + 0.5) * (y1 - y0) / ny];
};
S.imageMax = function () {
  const f = S.lastFrame;
  if (!f || !f.arrays.image) return 0;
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
// convex hull (monotone chain) of points: the grab region of open shapes (the Bunny); cached
// per coordinate array (a drag makes a new one)
const HULLS = new WeakMap();
function hullOf(o) {
  const key = o.segments || o.points;
  if (!HULLS.has(key)) HULLS.set(key, convexHull(shapePoints(o)));
  return HULLS.get(key);
}
function convexHull(pts) {
  const p = pts.map((q) => [q[0], q[1]]).sort((a, b) => a[0] - b[0] || a[1] - b[1]);
  if (p.length < 3) return p;
  const cross = (o, a, b) => (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
  const lo = [], up = [];
  for (const q of p) { while (lo.length >= 2 && cross(lo[lo.length - 2], lo[lo.length - 1], q) <= 0) lo.pop(); lo.push(q); }
  for (let i = p.length - 1; i >= 0; i--) { const q = p[i]; while (up.length >= 2 && cross(up[up.length - 2], up[up.length - 1], q) <= 0) up.pop(); up.push(q); }
  up.pop(); lo.pop();
  return lo.concat(up);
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
// A point given in the frame of the wall a0-a1 (fraction along it, offset along its normal)
// placed in the same frame of the wall b0-b1: what a wall drag does to the SPADs and laser
// spot, so that they stay on the wall where they were on it.
function wallFrameMap(a0, a1, b0, b1) {
  const ax = a1[0] - a0[0], ay = a1[1] - a0[1], La = Math.hypot(ax, ay);
  const bx = b1[0] - b0[0], by = b1[1] - b0[1], Lb = Math.hypot(bx, by);
  return (p) => {
    const u = ((p[0] - a0[0]) * ax + (p[1] - a0[1]) * ay) / (La * La);
    const v = ((p[0] - a0[0]) * -ay + (p[1] - a0[1]) * ax) / La;     // offset along the left normal
    return [b0[0] + u * bx + v * -by / Lb, b0[1] + u * by + v * bx / Lb];
  };
}
function moveWall(sc, p0, p1) {
  const w = sc.wall, m = wallFrameMap(w.p0, w.p1, p0, p1);
  if (sc.spads.points) sc.spads.points = sc.spads.points.map(m);
  else { sc.spads.start = m(sc.spads.start); sc.spads.end = m(sc.spads.end); }
  if (sc.capture && sc.capture.laser_points) sc.capture.laser_points = sc.capture.laser_points.map(m);
  sc.laser.target = m(sc.laser.target);
  w.p0 = p0; w.p1 = p1;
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

  // grab regions of open shapes (segments objects, polylines): their convex hull, under the
  // strokes, so that the Bunny can be grabbed anywhere inside its outline
  (sc.objects || []).forEach((o, i) => {
    if (o.type !== "segments" && o.type !== "polyline") return;
    const hull = hullOf(o);
    if (hull.length < 3) return;
    const g = el("polygon", { points: hull.map((p) => `${px(p[0])},${py(p[1])}`).join(" "),
      fill: "transparent", stroke: "none", class: "shape grab hull", "data-idx": i, "data-type": o.type }, svg);
    g.addEventListener("pointerdown", (ev) => startDrag(ev, { kind: "shape", idx: i }));
  });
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
    handle(svg, w.p0, "#ff9f40", { kind: "wall-end", key: "p0" }, "wall p0 (the SPADs and laser spot follow)");
    handle(svg, w.p1, "#ff9f40", { kind: "wall-end", key: "p1" }, "wall p1 (the SPADs and laser spot follow)");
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
      const m = (q) => [q[0] + dx, q[1] + dy];
      if (sc.spads.points) sc.spads.points = sc.spads.points.map(m);
      else for (const k of ["start", "end"]) sc.spads[k] = m(sc.spads[k]);
      if (sc.capture && sc.capture.laser_points) sc.capture.laser_points = sc.capture.laser_points.map(m);
      sc.laser.target = m(sc.laser.target);
      break;
    }
    case "wall-end": {   // the SPADs and the laser spot stay where they were on the wall
      const w = sc.wall, other = t.key === "p0" ? w.p1 : w.p0;
      if (Math.hypot(p[0] - other[0], p[1] - other[1]) < 0.02) break;   // not onto the other end
      moveWall(sc, t.key === "p0" ? p : w.p0, t.key === "p1" ? p : w.p1);
      break;
    }
    case "spad-end": sc.spads[t.key] = projectOnWall(p); break;
    case "laser": sc.laser.origin = p; break;
    case "laser-target": sc.laser.target = projectOnWall(p); break;
    case "sensor": sc.sensor.origin = p; break;
    case "emitter": sc.emitters[t.idx].position = p; break;
    case "emitter-end": sc.emitters[t.idx][t.key] = p; break;
  }
  if (t.kind === "spad-end" || t.kind === "wall-end") showNotice(couple(sc).join(" "));
  drawScene();
  sendSceneThrottled();
}
function onDragEnd() {
  if (!drag) return;
  const moved = drag.moved;
  drag = null;
  if (moved) { clearTimeout(sendTimer); sendTimer = null; refresh(); sendScene(); }
}
function sendSceneThrottled() {
  const now = performance.now();
  if (now - lastSend > 60) { sendScene(); return; }
  if (!sendTimer) sendTimer = setTimeout(() => { sendTimer = null; sendScene(); }, 60);
}
// send the page's scene; ``paths`` lists the fields this edit changed ({key, scenePath, text})
// so that an error of this edit can mark them and take back only them
function sendScene(paths) {
  lastSend = performance.now();
  S.seq += 1;
  S.sentAt[S.seq] = performance.now();
  const text = JSON.stringify(S.scene);
  S.sentScenes[S.seq] = text;
  S.editPaths[S.seq] = paths || [];
  sendText(`{"type":"scene","seq":${S.seq},"scene":${text}}`);
  setState(`edit ${S.seq} sent…`);
}
function pushUndo() { if (S.scene) { S.undo.push(JSON.stringify(S.scene)); S.redo = []; } }
// (an edit of the reconstruction settings only does not redraw the scene view: a gate scrub
// stays cheap for the page)
function reconOnly(paths) {
  return !!(paths && paths.length && paths.every((e) => (e.scenePath || "").startsWith("reconstruction.")));
}
function edit(fn, undoable = true, paths) {
  if (undoable) pushUndo();
  fn(S.scene);
  const notes = couple(S.scene);
  if (notes.length) showNotice(notes.join(" "));
  hideError();
  refresh(reconOnly(paths));
  sendScene(paths);
}
function undo() {
  if (!S.undo.length) return;
  S.redo.push(JSON.stringify(S.scene));
  S.scene = JSON.parse(S.undo.pop());
  clearAllBad(); S.renderError = null; hideError();
  S.sel = null; refresh(); sendScene();
}
function redo() {
  if (!S.redo.length) return;
  S.undo.push(JSON.stringify(S.scene));
  S.scene = JSON.parse(S.redo.pop());
  clearAllBad(); S.renderError = null; hideError();
  S.sel = null; refresh(); sendScene();
}

// ---------------------------------------------------------------- coupled settings
// Values that depend on others are kept valid: the capture radius is at most half the SPAD
// spacing (256 SPADs on 1 m: 0.00195 m, below the default 0.0035 m); the bounce window's min is
// at most its max. Returns what was changed (shown as a notice).
function spadSpacing(sp) {
  const pts = spadPositions(sp);
  if (pts.length < 2) return Infinity;
  let m = Infinity;
  for (let i = 1; i < pts.length; i++) m = Math.min(m, Math.hypot(pts[i][0] - pts[i - 1][0], pts[i][1] - pts[i - 1][1]));
  return m;
}
function roundDown(v, digits = 4) {
  if (!(v > 0) || !Number.isFinite(v)) return v;
  const p = Math.pow(10, Math.floor(Math.log10(v)) - digits + 1);
  return Math.floor(v / p * (1 - 1e-12)) * p;
}
function maxRadius(sc) {
  const half = 0.5 * spadSpacing(sc.spads);
  return Number.isFinite(half) ? +roundDown(half * (1 - 1e-9)).toPrecision(4) : Infinity;
}
function couple(sc) {
  const notes = [];
  if (!sc || !(sc.wall && sc.wall.p0) || !sc.capture) return notes;
  const c = sc.capture, rmax = maxRadius(sc);
  if (Number.isFinite(c.capture_radius_m) && c.capture_radius_m > rmax && rmax > 0) {
    notes.push(`capture radius r lowered from ${c.capture_radius_m} m to ${rmax} m: at most half ` +
      `the SPAD spacing (${(2 * rmax).toPrecision(3)} m with ${sc.spads.points ? sc.spads.points.length : sc.spads.count} SPADs).`);
    c.capture_radius_m = rmax;
  }
  if (Number.isInteger(c.bounce_min) && Number.isInteger(c.bounce_max) && c.bounce_min > c.bounce_max) {
    notes.push(`bounce window: max raised to ${c.bounce_min} (at least its min).`);
    c.bounce_max = c.bounce_min;
  }
  return notes;
}

function setScene(scene, send_) {
  S.scene = scene;
  showOrigin();
  S.sel = null;
  setView();
  refresh();
  if (send_) sendScene();
}
// the scene menu names where the scene came from: a built-in, or an uploaded file (even when
// the file's scene has a built-in's name)
function showOrigin() {
  const sel = $("builtin");
  for (const o of [...sel.options]) if (o.dataset.upload) o.remove();
  const org = S.origin || { kind: "open" };
  if (org.kind === "upload") {
    const o = new Option(`uploaded: ${org.filename || "file"} (${S.scene.name})`, "");
    o.dataset.upload = "1";
    sel.add(o, 0);
    sel.value = "";
    sel.selectedIndex = 0;
  } else if (org.kind === "open" && S.builtins.includes(S.scene.name)) {
    sel.value = S.scene.name;
  }
}

function refresh(formsOnly) {
  if (!formsOnly) { drawScene(); updateSelectionPanel(); }
  updateForms(); updatePanels();
  if ($("undo").disabled !== !S.undo.length) $("undo").disabled = !S.undo.length;
  if ($("redo").disabled !== !S.redo.length) $("redo").disabled = !S.redo.length;
}
// panels that do not apply are hidden: no relay wall, no capture and no reconstruction
function updatePanels() {
  const nlos = !!(S.scene && S.scene.wall && S.scene.wall.p0);
  for (const id of ["capture-box", "recon-box", "recon-wrap", "recon-title", "h-box", "view-tools", "frame-times",
                    "dl-capture", "dl-npz", "dl-png", "dl-raw", "dl-h"])
    setHidden(id, !nlos);
  if (!nlos) setHidden("recon-notice", true);
  setHidden("no-wall-note", nlos);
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
const FACETABLE = ["segment", "segments", "polyline", "polygon", "box", "prism"];
function facetSel() {
  if (S.sel === null) return;
  const fs = Number($("facet-size").value);
  if (!($("facet-size").value !== "" && Number.isFinite(fs) && fs > 0)) {
    markBad("facet-size", `feature size: "${$("facet-size").value}" must be a positive length in metres (e.g. 0.02)`);
    showError(S.bad["facet-size"].message);
    return;
  }
  unmarkBad("facet-size");
  S.seq += 1; S.sentAt[S.seq] = performance.now();
  send({ type: "facet", seq: S.seq, scene: S.scene, object: S.sel, feature_size_m: fs });
}

function updateSelectionPanel() {
  const o = S.sel !== null && S.scene.objects ? S.scene.objects[S.sel] : null;
  $("material-fields").hidden = !o;
  $("facet-fields").hidden = !(o && FACETABLE.includes(o.type));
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
    const inp = $("mat-" + k);
    if (S.bad["mat-" + k] && S.bad["mat-" + k].text !== undefined) { inp.value = S.bad["mat-" + k].text; continue; }
    if (document.activeElement !== inp) inp.value = m[k] !== undefined ? m[k] : MAT_DEFAULTS[k];
  }
}
// a number typed into a material field: an empty or non-numeric value is refused on that
// field (it was silently replaced by the default)
function readMatField(prefix, k) {
  const inp = $(prefix + k), text = inp.value, v = Number(text);
  if (text.trim() === "" || !Number.isFinite(v)) {
    const msg = `${MAT_WORDS[k].split(":")[0]}: "${text}" is not a number — ${MAT_WORDS[k].split(": ")[1]}`;
    return { bad: msg, key: prefix + k, text };
  }
  return { v };
}
function onMaterialChange(ev) {
  if (S.sel === null) return;
  const i = S.sel, type = $("mat-type").value;
  const changed = ev && ev.target ? ev.target.id : "mat-type";
  const m = { type };
  const old = S.scene.objects[i].material || {};
  for (const k of MAT_FIELDS[type]) {
    if (changed === "mat-type" && old.type !== type) { m[k] = old[k] !== undefined ? old[k] : MAT_DEFAULTS[k]; continue; }
    const r = readMatField("mat-", k);
    if (r.bad) {
      if (changed === "mat-" + k) { markBad(r.key, r.bad, r.text); S.errors.push(r.bad); showError(r.bad); updateStale(); return; }
      m[k] = old[k] !== undefined ? old[k] : MAT_DEFAULTS[k];
    } else m[k] = r.v;
  }
  if (changed !== "mat-type") unmarkBad(changed);
  edit((sc) => { sc.objects[i].material = m; }, true,
    [{ key: changed, scenePath: `objects.${i}.material`, text: changed !== "mat-type" ? $(changed).value : undefined }]);
}

// the relay wall's material (diffuse or rough mirror: what the capture estimators support)
function fillWallMaterials() {
  const sel = $("wall-mat");
  sel.innerHTML = "";
  const names = (S.materials && S.materials.wall) || ["diffuse", "rough_mirror"];
  for (const n of names) sel.add(new Option(n.replace("_", " "), n));
}
function updateWallFields() {
  const w = S.scene && S.scene.wall;
  setHidden("wall-fields", !(w && w.p0));
  if (!(w && w.p0)) return;
  const m = w.material || { type: "diffuse", albedo: 0.5 };
  if (document.activeElement !== $("wall-mat") && $("wall-mat").value !== m.type) $("wall-mat").value = m.type;
  for (const lab of document.querySelectorAll("[data-wallmat]")) {
    const k = lab.dataset.wallmat, h = !(MAT_FIELDS[m.type] || []).includes(k);
    if (lab.hidden !== h) lab.hidden = h;
    const inp = $("wall-" + k);
    if (S.bad["wall-" + k] && S.bad["wall-" + k].text !== undefined) { inp.value = S.bad["wall-" + k].text; continue; }
    const v = String(m[k] !== undefined ? m[k] : MAT_DEFAULTS[k]);
    if (document.activeElement !== inp && inp.value !== v) inp.value = v;
  }
}
function onWallMaterialChange(ev) {
  const type = $("wall-mat").value, changed = ev.target.id;
  const old = S.scene.wall.material || {};
  const m = { type };
  for (const k of MAT_FIELDS[type] || []) {
    if (changed === "wall-mat" && old.type !== type) { m[k] = old[k] !== undefined ? old[k] : MAT_DEFAULTS[k]; continue; }
    const r = readMatField("wall-", k);
    if (r.bad) {
      if (changed === "wall-" + k) { markBad(r.key, r.bad, r.text); S.errors.push(r.bad); showError(r.bad); return; }
      m[k] = old[k] !== undefined ? old[k] : MAT_DEFAULTS[k];
    } else m[k] = r.v;
  }
  if (changed !== "wall-mat") unmarkBad(changed);
  edit((sc) => { sc.wall.material = m; }, true,
    [{ key: changed, scenePath: "wall.material", text: changed !== "wall-mat" ? $(changed).value : undefined }]);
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
    const b = S.bad[inp.dataset.path];
    if (b && b.text !== undefined && inp.tagName === "INPUT") { inp.value = b.text; continue; }
    let v = getPath(sc, inp.dataset.path);
    if (v === undefined && inp.dataset.default !== undefined) v = inp.dataset.default;   // omitted: the default
    if (v !== undefined && document.activeElement !== inp && inp.value !== String(v)) inp.value = v;
  }
  const r = sc.reconstruction || {};
  const g = $("grid");
  const res = r.resolution || [910, 512];
  const key = `${res[0]}x${res[1]}`;
  if (![...g.options].some((o) => o.value === key)) g.add(new Option(`${res[0]}×${res[1]}`, key));
  if (g.value !== key) g.value = key;
  const cap = sc.capture || {};
  const tmax = (cap.t_start_m || 0) + (cap.n_bins || 3333) * (cap.delta_t_m || 0.003);
  if (S.bad.tmax && S.bad.tmax.text !== undefined) $("tmax").value = S.bad.tmax.text;
  else if (document.activeElement !== $("tmax") && $("tmax").value !== String(+tmax.toFixed(4))) $("tmax").value = +tmax.toFixed(4);
  updateEmitterRows();
  updateWallFields();
  for (const inp of document.querySelectorAll("input[data-slider]")) syncSlider(inp);
  const gate = $("gate");
  if (+gate.max !== tmax) gate.max = tmax;
  if (+gate.step !== (cap.delta_t_m || 0.003)) gate.step = cap.delta_t_m || 0.003;
  if (document.activeElement !== gate && +gate.value !== (r.gate_time_m || 0)) gate.value = r.gate_time_m || 0;
  const gt = r.gate_time_m || 0;
  setText("gate-value", r.camera === "steady-state" ? "— (the steady-state camera sums all gates)" :
    `${gt.toFixed(3)} m = ${fmtTime(gt)} (${r.camera} camera)`);
  for (const s of document.querySelectorAll(".tconv")) {
    const k = s.dataset.conv;
    const v = k === "tmax" ? tmax : getPath(sc, k);
    const t = typeof v === "number" ? `= ${fmtTime(v)}` : "";
    if (s.textContent !== t) s.textContent = t;
  }
  for (const b of $("spad-buttons").children) {
    const on = (sc.spads && sc.spads.count) === +b.textContent;
    if (b.classList.contains("on") !== on) b.classList.toggle("on", on);
  }
}
function onFormChange(e) { applyInput(e.target, true, false); }

// one form field into the scene: `undoable` pushes an undo step, `live` sends throttled (a
// slider being dragged: one undo step per gesture, updates as fast as a drag)
function applyInput(inp, undoable, live) {
  const key = inp.dataset.path || inp.id;
  const path = key;
  let v = inp.value;
  const text = inp.value;
  if (inp.dataset.kind === "int" || inp.dataset.kind === "float") v = text.trim() === "" ? NaN : Number(text);
  const refuse = (msg) => { markBad(key, msg, text); S.errors.push(msg); showError(msg); updateStale(); };
  if (inp.dataset.kind && !Number.isFinite(v)) { refuse(`${path}: "${text}" is not a number`); return; }
  if (inp.dataset.kind === "int" && !Number.isInteger(v)) { refuse(`${path}: ${text} must be a whole number`); return; }
  let scenePath = path;
  if (path === "tmax") {
    const c = S.scene.capture, t0 = c.t_start_m || 0, dt = c.delta_t_m || 0.003;
    if (!(v > t0 + 0.5 * dt)) {
      refuse(`t_max = ${text} m: the max time captured must be more than t_start + Δt/2 = ${+(t0 + 0.5 * dt).toPrecision(6)} m ` +
        `(it sets N_t = (t_max − t_start)/Δt; ${c.n_bins} bins now)`);
      return;
    }
    scenePath = "capture.n_bins";
  }
  unmarkBad(key);
  let note = "";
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
    const old = getPath(sc, path);
    setPath(sc, path, v);
    if (path === "reconstruction.camera") note = cameraChanged(sc, old, v);
  };
  const paths = [{ key, scenePath, text }];
  if (path.startsWith("reconstruction.")) S.reconNote = "";
  if (!live) { edit(fn, undoable, paths); if (note) setReconNote(note); return; }
  if (undoable) pushUndo();
  fn(S.scene);
  const notes = couple(S.scene);
  if (notes.length) showNotice(notes.join(" "));
  hideError();
  refresh(reconOnly(paths));
  if (note) setReconNote(note);
  sendSceneThrottledPaths(paths);
}
let pendingPaths = [];
function sendSceneThrottledPaths(paths) {
  pendingPaths = pendingPaths.concat(paths);
  const now = performance.now();
  const go = () => { const p = pendingPaths; pendingPaths = []; sendScene(p); };
  if (now - lastSend > 60) { clearTimeout(sendTimer); sendTimer = null; go(); return; }
  if (!sendTimer) sendTimer = setTimeout(() => { sendTimer = null; go(); }, 60);
}
// a camera change never changes the gate's meaning silently: the steady-state camera has no
// gate (t_g = 0); back to the confocal camera from a gated one, t_g goes back to 0 (its
// focused image), and the page says so
function cameraChanged(sc, old, cam) {
  const r = sc.reconstruction, g = r.gate_time_m || 0;
  if (cam === "steady-state" && g !== 0) { r.gate_time_m = 0; return `t_g set to 0 (was ${g} m): the steady-state camera sums all gates.`; }
  if (cam === "confocal" && old !== "confocal" && g !== 0) {
    r.gate_time_m = 0;
    return `t_g reset to 0 for the confocal camera (was ${g.toFixed(3)} m = ${fmtTime(g)} with the ${old} camera): its focused image. Move the gate to gate it.`;
  }
  return "";
}
function setReconNote(text) {
  S.reconNote = text;
  const notes = [S.lastFrame && S.lastFrame.header.notice, text].filter((x) => x);
  $("recon-notice").textContent = notes.join(" · ");
  $("recon-notice").hidden = !notes.length;
}

// ---------------------------------------------------------------- sliders
// Every number field with data-slider="lo hi [log]" gets a range slider after it (Flatland's
// sliders); the number field stays for exact values. Dragging edits the scene live. A slider
// whose end depends on other settings (data-slider-hi="half-spacing": the capture radius) has
// that end recomputed, so that its range holds valid values only.
function sliderRange(inp) {
  const [lo, hi, scale] = inp.dataset.slider.split(" ");
  let a = +lo, b = +hi;
  if (inp.dataset.sliderHi === "half-spacing" && S.scene && S.scene.spads) {
    const m = maxRadius(S.scene);
    if (Number.isFinite(m) && m > 0) { b = m; a = Math.min(a, b / 10); }
  }
  return [a, b, scale === "log"];
}
function makeSliders(root) {
  for (const inp of root.querySelectorAll("input[data-slider]")) {
    if (inp._slider) continue;
    const r = document.createElement("input");
    r.type = "range"; r.min = 0; r.max = 1000; r.step = 1; r.className = "slider";
    r.dataset.sliderFor = inp.dataset.path || inp.id;
    const lab = inp.closest("label");
    r.title = (lab && lab.title) || inp.title || r.dataset.sliderFor;
    r._to = (v) => {
      const [a, b, log] = sliderRange(inp);
      return Math.max(0, Math.min(1000, 1000 * (log ? Math.log(v / a) / Math.log(b / a) : (v - a) / (b - a))));
    };
    r._from = (u) => {
      const [a, b, log] = sliderRange(inp);
      let v = log ? a * Math.pow(b / a, u / 1000) : a + (b - a) * u / 1000;
      if (inp.dataset.kind === "int") return Math.round(v);
      v = +v.toPrecision(3);
      return v > b ? +roundDown(b, 3).toPrecision(3) : v;     // never past the valid end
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
  if (Number.isFinite(v) && inp.value !== "") {
    const u = String(Math.round(r._to(v)));
    if (r.value !== u) r.value = u;
  }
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
const EMITTER_HELP = { spread_rad: "full angle of the cone (rad)", direction_deg: "direction of emission, counter-clockwise from +x (degrees)",
  width_m: "width of the collimated beam (m)", power_w: "total (flatland) power (W)" };
function convertEmitter(em, type) {
  if (em.type === type) return em;
  const power_w = em.power_w === undefined ? 1 : em.power_w;
  let pos = em.position, dir = em.direction_deg === undefined ? 0 : em.direction_deg;
  if (em.type === "area") {
    // an area light emits to the side of its left normal (p1 − p0 rotated by +90°): the
    // converted emitter keeps that direction
    pos = [(em.p0[0] + em.p1[0]) / 2, (em.p0[1] + em.p1[1]) / 2];
    dir = Math.atan2(em.p1[0] - em.p0[0], em.p0[1] - em.p1[1]) * 180 / Math.PI;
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
  const spread = (sc.laser && sc.laser.spread) || "laser";
  for (const l of document.querySelectorAll("[data-spread]")) l.hidden = !l.dataset.spread.split(" ").includes(spread);
  setText("spread-note", spread === "laser" ? "" :
    `paths start where a ray of the ${spread} spread first hits; single captures only; imaging drops |x0 − x_l|`);
  const ems = sc.emitters || [];
  const key = JSON.stringify(ems.map((e) => e.type));
  if (box.dataset.key !== key) {
    box.dataset.key = key;
    box.innerHTML = "";
    ems.forEach((em, i) => {
      const row = document.createElement("div");
      row.className = "emitter-row";
      let html = `emitter ${i}: <select data-path="emitters.${i}.type" title="emitter spread (Flatland's light source): point, cone, beam, laser ray or area light">` +
        Object.keys(EMITTER_FIELDS).map((t) => `<option${t === em.type ? " selected" : ""}>${t}</option>`).join("") + "</select> ";
      for (const [k, label, sl] of EMITTER_FIELDS[em.type] || [])
        html += `<label title="${EMITTER_HELP[k] || label}">${label} <input data-path="emitters.${i}.${k}" data-kind="float" data-slider="${sl}" type="number" step="any" class="w5"></label> `;
      row.innerHTML = html;
      box.appendChild(row);
      for (const inp of row.querySelectorAll("[data-path]")) inp.addEventListener("change", onFormChange);
    });
  }
  for (const inp of box.querySelectorAll("[data-path]")) {
    if (S.bad[inp.dataset.path]) continue;
    const v = getPath(sc, inp.dataset.path);
    if (v !== undefined && document.activeElement !== inp) inp.value = typeof v === "number" ? +v.toPrecision(6) : v;
  }
  makeSliders(box);
  $("light-box").hidden = !nlos && !ems.length;
}

function togglePlay() {
  if (S.playing) { clearInterval(S.playing); S.playing = null; $("play").textContent = "▶ play"; return; }
  if (S.scene.reconstruction.camera !== "time-gated") {
    const was = S.scene.reconstruction.camera;
    edit((sc) => { sc.reconstruction.camera = "time-gated"; });
    setReconNote(`camera switched from ${was} to time-gated for the video (▶ play steps the time-gated camera's gate).`);
  }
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
    b.title = `${n} SPADs on the SPAD interval`;
    b.addEventListener("click", () => edit((sc) => { sc.spads.count = n; delete sc.spads.points; }));
    $("spad-buttons").appendChild(b);
  }
  for (const inp of document.querySelectorAll("[data-path]")) inp.addEventListener("change", onFormChange);
  $("tmax").addEventListener("change", onFormChange);
  makeSliders(document);
  $("grid").addEventListener("change", () => {
    const [w, h] = $("grid").value.split("x").map(Number);
    S.reconNote = "";
    edit((sc) => { sc.reconstruction.resolution = [w, h]; }, true, [{ key: "grid", scenePath: "reconstruction.resolution" }]);
  });
  $("gate").addEventListener("input", () => {
    const t = +$("gate").value;
    let note = "";
    edit((sc) => {
      sc.reconstruction.gate_time_m = t;
      if (sc.reconstruction.camera === "steady-state") {
        sc.reconstruction.camera = "time-gated";
        note = "camera switched from steady-state to time-gated: the steady-state camera has no gate.";
      }
    }, false, [{ key: "gate", scenePath: "reconstruction.gate_time_m" }]);
    if (note || S.reconNote) setReconNote(note);
  });
  $("play").addEventListener("click", togglePlay);
  document.querySelectorAll("[data-add]").forEach((b) => b.addEventListener("click", () => addShape(b.dataset.add)));
  $("delete").addEventListener("click", deleteSel);
  $("rot-ccw").addEventListener("click", () => rotateSel(15));
  $("rot-cw").addEventListener("click", () => rotateSel(-15));
  $("facet").addEventListener("click", facetSel);
  $("undo").addEventListener("click", undo);
  $("redo").addEventListener("click", redo);
  $("stop").addEventListener("click", () => { send({ type: "stop" }); setState("stopping…"); });
  $("error-close").addEventListener("click", () => { $("error").hidden = true; });
  $("notice-close").addEventListener("click", () => { $("notice").hidden = true; });
  $("mat-type").addEventListener("change", onMaterialChange);
  for (const k of ["albedo", "reflectance", "ior", "roughness"]) {
    $("mat-" + k).addEventListener("change", onMaterialChange);
    $("wall-" + k) && $("wall-" + k).addEventListener("change", onWallMaterialChange);
  }
  $("wall-mat").addEventListener("change", onWallMaterialChange);
  $("builtin").addEventListener("change", () => {
    if (!$("builtin").value) return;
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
    if (S.lastFrame && S.lastFrame.arrays.image) { drawRecon(); drawH(); S.hKey = null; }
    if (S.lastFrame && S.lastFrame.arrays.fluence) { S.fluenceURL = fluenceURL(S.lastFrame.arrays.fluence); drawScene(); }
  });
  $("show").addEventListener("change", () => { S.show = $("show").value; sendView(); drawRecon(); });
  $("overlay").addEventListener("change", () => { S.overlay = $("overlay").checked; sendView(); drawRecon(); });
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
  setInterval(updateStale, 250);
  connect();
}
function sendView() {
  send({ type: "view", fluence: S.fluence, phase: S.show === "phase" || S.show === "real", overlay: S.overlay });
}

document.addEventListener("DOMContentLoaded", init);
