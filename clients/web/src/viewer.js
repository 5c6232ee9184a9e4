// The mps viewer page: lists the server's hierarchies (with their ids), streams one coarse to fine
// (showing each level as it arrives) up to the finest level within the point budget, or the level
// picked, and follows every later version, whoever made it; shift-drag on the model sends a region
// edit of level 0, and the band sliders preview band scaling through the stream's band_factors. A
// new level, budget or hierarchy cancels the stream before and opens one for it. A tiled hierarchy
// is drawn tile by tile instead (tiles.js): region streams of the tiles in the view frustum, finer
// near the camera, within the budget, re-planned when the camera rests (&tiles=0: whole levels).
// It talks Connect (binary) to the bridge, which forwards to mps-server.
//
// URL: ?id=ID opens that hierarchy (without it the page asks for one); payloads are Draco (in any
// order: kd-tree coded, the fewest bytes) unless &encoding=raw32 asks for raw float32;
// &budget=N sets the point budget (default 2,000,000); &level=L picks a level; &shading=edl|
// normals|colour; &edl=S the EDL strength (default 1, Potree's); &step=K leaves depth steps under K
// splat sizes unshaded (default 0.5); &orient=1 gives the splats the
// depth of their tangent planes (smoother where normals are clean, noisier on a scan's finest
// level, so off by default); &spacing=PX the most pixels between a tile's points on screen
// (default 2); &probe=1 keeps a small digest of the canvas after each level (for the browser
// test). window.mpsViewer exposes the state the test reads.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { Code, ConnectError, createClient } from "@connectrpc/connect";
import { createConnectTransport } from "@connectrpc/connect-web";
import { ErrorInfoSchema, ErrorInfo_Reason, LevelEncoding, Mps } from "../gen/mps/v1/mps_pb.js";
import { decodeLevel, loadDraco } from "./decode.js";
import { PointRenderer, createPointMaterial, shadings } from "./shading.js";
import { leafTiles, planTiles } from "./tiles.js";

const params = new URLSearchParams(location.search);
const encoding = params.get("encoding") === "raw32" ? LevelEncoding.RAW_FLOAT32 : LevelEncoding.DRACO;
const probe = params.get("probe") === "1";
const defaultBudget = 2_000_000;
const client = createClient(
  Mps,
  createConnectTransport({ baseUrl: location.origin, useBinaryFormat: true }),
);
// Clients always set a deadline; a followed stream is reopened when its hour runs out.
const callTimeoutMs = 60_000;
const followTimeoutMs = 3_600_000;

const $ = (id) => document.getElementById(id);
const state = {
  id: params.get("id") ?? "",
  encoding: encoding === LevelEncoding.DRACO ? "draco" : "raw32",
  budget: positiveOr(params.get("budget"), defaultBudget), // points
  levelChoice: params.get("level") ?? "auto", // "auto" (the finest within the budget) or a level
  target: null, // the level the open stream refines to
  version: 0, // version of the levels being shown
  levelCount: 0,
  levelPoints: [], // points of each level, from the hierarchy's info
  shown: null, // { version, level, points, bytes, encoding, normals, colours, shading }
  hasColours: false, // the hierarchy has a colour channel (HierarchyInfo.attributes)
  streams: [], // { id, start, target, outcome: "open" | "cancelled" | "ended" | "failed", levels: [] }
  finest: null, // { version, points, bandFactors } of the last finest level shown
  timings: {}, // ms since navigation of the first stream: streamStartMs, headerMs,
  // firstLevelMs (first level decoded), firstPixelsMs (drawn), finestMs
  frames: [], // probe: { version, level, points, nonBlank, digest }
  edits: [], // { version, pointsMoved }
  errors: [],
  bandFactors: [],
};
window.mpsViewer = state;

function positiveOr(text, fallback) {
  const n = Math.floor(Number(text));
  return Number.isFinite(n) && n > 0 ? n : fallback;
}

// ---------------------------------------------------------------------------------------------
// Rendering
// ---------------------------------------------------------------------------------------------

const canvas = $("view");
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: probe });
renderer.setPixelRatio(window.devicePixelRatio);
const backgroundRgb = [0x16, 0x18, 0x1d];
renderer.setClearColor(new THREE.Color().setRGB(...backgroundRgb.map((c) => c / 255), THREE.SRGBColorSpace));
const scene = new THREE.Scene();
const camera = new THREE.PerspectiveCamera(35, 1, 1e-3, 1e3);
const controls = new OrbitControls(camera, canvas);
controls.addEventListener("change", () => requestRender());

const material = createPointMaterial();
const pointRenderer = new PointRenderer(renderer, material, backgroundRgb);
pointRenderer.edl.uniforms.strength.value = positiveOr(Number(params.get("edl")) * 1000, 1000) / 1000;
pointRenderer.splatStep = params.has("step") ? Number(params.get("step")) : 0.5;
pointRenderer.orientation = params.get("orient") === "1" ? 1 : 0;
pointRenderer.shading = shadings.includes(params.get("shading")) ? params.get("shading") : "edl";
const points = new THREE.Points(new THREE.BufferGeometry(), material);
points.frustumCulled = false;
scene.add(points);

// The region being dragged: where it was grabbed, and where it goes.
const regionFrom = new THREE.Mesh(
  new THREE.SphereGeometry(1, 24, 12),
  new THREE.MeshBasicMaterial({ color: 0x5aa0ff, wireframe: true, transparent: true, opacity: 0.35 }),
);
const regionTo = regionFrom.clone();
regionTo.material = regionFrom.material.clone();
regionTo.material.color.set(0xffa050);
regionFrom.visible = regionTo.visible = false;
scene.add(regionFrom, regionTo);

function draw() {
  pointRenderer.render(scene, camera, points.geometry);
}

let renderQueued = false;
let afterRender = [];
function requestRender(callback) {
  if (callback) afterRender.push(callback);
  if (renderQueued) return;
  renderQueued = true;
  requestAnimationFrame(() => {
    renderQueued = false;
    draw();
    const callbacks = afterRender;
    afterRender = [];
    for (const f of callbacks) f();
  });
}

function resize() {
  const { clientWidth: w, clientHeight: h } = canvas.parentElement;
  renderer.setSize(w, h, false);
  pointRenderer.setSize(Math.max(1, Math.round(w * renderer.getPixelRatio())), Math.max(1, Math.round(h * renderer.getPixelRatio())));
  camera.aspect = w / Math.max(h, 1);
  camera.updateProjectionMatrix();
  material.uniforms.scale.value =
    (h * renderer.getPixelRatio()) / (2 * Math.tan(THREE.MathUtils.degToRad(camera.fov) / 2));
  requestRender();
}
new ResizeObserver(resize).observe(canvas.parentElement);
resize();
// Shaders compiled while the first level is on its way (after the module has sent the stream's
// request), not when it is to be drawn.
setTimeout(() => {
  const begun = performance.now();
  if (encoding === LevelEncoding.DRACO) loadDraco();
  renderer.compileAsync(scene, camera).then(() => {
    state.timings.compileMs = performance.now() - begun;
  });
}, 0);

let diagonal = 1;
let cameraFitted = false;
function fitCamera(geometry) {
  geometry.computeBoundingBox();
  fitBox(geometry.boundingBox);
}

function fitBox(box) {
  const centre = box.getCenter(new THREE.Vector3());
  diagonal = box.getSize(new THREE.Vector3()).length() || 1;
  const distance = (0.62 * diagonal) / Math.tan(THREE.MathUtils.degToRad(camera.fov) / 2);
  camera.position.copy(centre).add(new THREE.Vector3(0, 0, distance));
  camera.near = distance / 100;
  camera.far = distance * 10;
  camera.updateProjectionMatrix();
  controls.target.copy(centre);
  controls.update();
  cameraFitted = true;
}

// Fraction of non-background pixels and a 64x48 grey-level digest of the canvas.
const probeCanvas = document.createElement("canvas");
probeCanvas.width = 64;
probeCanvas.height = 48;
function canvasDigest() {
  const context = probeCanvas.getContext("2d", { willReadFrequently: true });
  context.drawImage(canvas, 0, 0, probeCanvas.width, probeCanvas.height);
  const { data } = context.getImageData(0, 0, probeCanvas.width, probeCanvas.height);
  const digest = [];
  let covered = 0;
  for (let i = 0; i < data.length; i += 4) {
    const d = Math.abs(data[i] - backgroundRgb[0]) + Math.abs(data[i + 1] - backgroundRgb[1]) +
      Math.abs(data[i + 2] - backgroundRgb[2]);
    if (d > 24) covered++;
    digest.push(Math.round((data[i] + data[i + 1] + data[i + 2]) / 3));
  }
  return { nonBlank: covered / (data.length / 4), digest };
}

// Speckle: the mean grey difference between horizontally adjacent pixels where both show the model,
// at the canvas's full resolution (noise from splat to splat raises it; a smooth surface does not).
function canvasRoughness() {
  const full = document.createElement("canvas");
  full.width = canvas.width;
  full.height = canvas.height;
  const context = full.getContext("2d", { willReadFrequently: true });
  context.drawImage(canvas, 0, 0);
  const { data } = context.getImageData(0, 0, full.width, full.height);
  const covered = (i) => Math.abs(data[i] - backgroundRgb[0]) + Math.abs(data[i + 1] - backgroundRgb[1]) + Math.abs(data[i + 2] - backgroundRgb[2]) > 24;
  const grey = (i) => (data[i] + data[i + 1] + data[i + 2]) / 3;
  let sum = 0;
  let pairs = 0;
  for (let y = 0; y < full.height; y++)
    for (let x = 0; x + 1 < full.width; x++) {
      const i = 4 * (y * full.width + x);
      if (!covered(i) || !covered(i + 4)) continue;
      sum += Math.abs(grey(i) - grey(i + 4));
      pairs++;
    }
  return pairs ? sum / pairs : 0;
}

// ---------------------------------------------------------------------------------------------
// Showing levels
// ---------------------------------------------------------------------------------------------

let level0 = null; // positions of the current version's level 0, for picking
let shownPositions = null; // positions of the level on screen, before any drag preview
// Decoded levels of one version, by level: a level picked again is shown at once, and a stream
// opened again for a finer target starts after the finest one held.
let held = { version: -1, levels: new Map() };

function geometryOf(decoded) {
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.BufferAttribute(decoded.positions, 3));
  const normals = decoded.normals ?? new Float32Array(decoded.positions.length).fill(0.577);
  geometry.setAttribute("normal", new THREE.BufferAttribute(normals, 3));
  geometry.userData.hasNormals = Boolean(decoded.normals);
  if (decoded.colours) geometry.setAttribute("color", new THREE.BufferAttribute(decoded.colours, 3));
  return geometry;
}

function show(version, level, decoded, bytes) {
  state.timings.firstLevelMs ??= performance.now();
  const geometry = geometryOf(decoded);
  if (!cameraFitted) fitCamera(geometry);
  const n = decoded.positions.length / 3;
  material.uniforms.size.value = (2 * diagonal) / Math.sqrt(n);
  points.geometry.dispose();
  points.geometry = geometry;
  shownPositions = decoded.positions.slice();
  if (level === 0) level0 = decoded.positions;
  if (held.version !== version) held = { version, levels: new Map() };
  held.levels.set(level, { decoded, bytes });
  const finest = level === state.target;
  state.shown = {
    version, level, points: n, bytes, encoding: state.encoding,
    normals: Boolean(decoded.normals), colours: Boolean(decoded.colours),
    shading: pointRenderer.effective(geometry),
  };
  const presented = () => {
    const at = performance.now();
    state.timings.firstPixelsMs ??= at;
    if (finest) {
      state.timings.finestMs ??= at;
      state.finest = { version, level, points: n, bandFactors: [...state.bandFactors] };
    }
    showTimings();
  };
  if (probe) {
    // Every level drawn at once and read back, even when several arrive within one frame; the
    // time is taken at the next animation frame, the one that presents it.
    draw();
    state.frames.push({ version, level, points: n, ...canvasDigest() });
    requestAnimationFrame(presented);
  } else {
    requestRender(presented); // at the next frame, with whatever finer level came meanwhile
  }
  showCounts();
  for (const row of $("levels").tBodies[0].rows) row.classList.toggle("shown", Number(row.dataset.level) === level);
}

// The point count on screen against the budget, and which level it is.
function showCounts() {
  const s = state.shown;
  const last = state.levelPoints.length - 1;
  const of = state.target === null ? "" : ` (level ${s?.level ?? "–"}, refining to ${state.target} of 0–${last})`;
  $("count").textContent = `${(s?.points ?? 0).toLocaleString()} points${of} · budget ${state.budget.toLocaleString()}`;
}

function showTimings() {
  const t = state.timings;
  const f = (ms) => (ms === undefined ? "–" : `${ms.toFixed(0)} ms`);
  $("timing").textContent = `first pixels ${f(t.firstPixelsMs)} · finest ${f(t.finestMs)}`;
}

function setStatus(text, isError = false) {
  $("status").textContent = text;
  $("status").classList.toggle("error", isError);
}

function describeError(error) {
  const e = ConnectError.from(error);
  const [info] = e.findDetails(ErrorInfoSchema);
  const reason = info ? ` (${ErrorInfo_Reason[info.reason]})` : "";
  return `${Code[e.code]}${reason}: ${e.rawMessage}`;
}

// ---------------------------------------------------------------------------------------------
// Streaming
// ---------------------------------------------------------------------------------------------

let streamAbort = null;
let streamRecord = null;

function levelRow(level, points) {
  const row = document.createElement("tr");
  row.dataset.level = level;
  row.innerHTML = `<td>${level}</td><td>${points.toLocaleString()}</td><td>–</td><td>–</td>`;
  return row;
}

function buildBandSliders(count) {
  const bands = $("bands");
  if (bands.childElementCount === count) return;
  bands.replaceChildren();
  for (let i = 0; i < count; i++) {
    const label = document.createElement("label");
    label.innerHTML = `→ level ${i + 1} <input type="range" min="0" max="3" step="0.05" value="1" data-band="${i}"><span>1.00</span>`;
    const input = label.querySelector("input");
    input.addEventListener("input", () => {
      label.querySelector("span").textContent = Number(input.value).toFixed(2);
      scheduleBandPreview();
    });
    bands.append(label);
  }
}

let bandTimer = 0;
function scheduleBandPreview() {
  clearTimeout(bandTimer);
  bandTimer = setTimeout(() => {
    const factors = [...$("bands").querySelectorAll("input")].map((i) => Number(i.value));
    state.bandFactors = factors.every((f) => f === 1) ? [] : factors;
    held = { version: -1, levels: new Map() }; // levels of other factors
    startStream();
  }, 200);
}

// The level to refine to: the one picked, else the finest whose points fit the budget (level 0
// even where it does not: something is shown).
function plannedTarget(levelPoints) {
  const last = levelPoints.length - 1;
  if (state.levelChoice !== "auto") return Math.min(Math.max(0, Number(state.levelChoice) || 0), last);
  let target = 0;
  while (target < last && levelPoints[target + 1] <= state.budget) target++;
  return target;
}

function buildLevelPicker(levelPoints) {
  const picker = $("level");
  const options = [["auto", `auto: finest within the budget`]];
  levelPoints.forEach((p, l) => options.push([String(l), `level ${l}: ${p.toLocaleString()} points${p > state.budget ? " (over budget)" : ""}`]));
  picker.replaceChildren(...options.map(([value, text]) => new Option(text, value, false, value === state.levelChoice)));
}

// Ends the open stream, if any: the server stops sending it.
function cancelStream() {
  stopTiles();
  if (streamRecord?.outcome === "open") streamRecord.outcome = "cancelled";
  streamAbort?.abort();
  streamAbort = null;
}

async function startStream() {
  state.timings.streamStartMs ??= performance.now();
  cancelStream();
  const abort = new AbortController();
  streamAbort = abort;
  const record = { id: state.id, start: 0, target: null, outcome: "open", levels: [] };
  streamRecord = record;
  state.streams.push(record);
  try {
    // The level counts first (one small call), to plan the target within the budget.
    const info = await client.getInfo({ id: state.id }, { signal: abort.signal, timeoutMs: callTimeoutMs });
    if (abort.signal.aborted) return;
    state.levelPoints = info.levels.map((l) => Number(l.points));
    state.hasColours = info.attributes.some((a) => a.name === "color");
    const tiles = params.get("tiles") === "0" ? [] : leafTiles(info);
    if (tiles.length >= 2) {
      // A tiled hierarchy: region streams of the tiles in view instead of whole levels.
      record.target = "tiles";
      startTiles(info, tiles);
      await watchTiles(abort, record);
      if (!abort.signal.aborted) record.outcome = "ended";
      return;
    }
    state.target = record.target = plannedTarget(state.levelPoints);
    record.start = firstLevelToSend(record.target);
    buildLevelPicker(state.levelPoints);
    showCounts();
    await receive(abort, record);
    if (!abort.signal.aborted) {
      record.outcome = "ended";
      setStatus("stream ended (the hierarchy was deleted?)");
    }
  } catch (error) {
    if (abort.signal.aborted) return;
    const e = ConnectError.from(error);
    record.outcome = "failed";
    if (e.code === Code.DeadlineExceeded) return startStream();
    if (e.code === Code.Unavailable) {
      // The server or the bridge restarting: follow again once it answers.
      setStatus(`stream: ${describeError(e)}; retrying`, true);
      setTimeout(() => streamAbort === abort && startStream(), 2000);
      return;
    }
    state.errors.push(describeError(e));
    setStatus(`stream: ${describeError(e)}`, true);
  }
}

// The coarsest level a stream to `target` must send: every level from 0 for a version not held,
// else the target itself where it is held (a coarser level picked), else the level after the
// finest held below it. Later versions of the followed stream start there too.
function firstLevelToSend(target) {
  if (held.version !== state.version || state.bandFactors.length) return 0;
  if (held.levels.has(target)) return target;
  let start = 0;
  while (start < target && held.levels.has(start)) start++;
  return start;
}

// Normals cost bytes (happy-1m's finest level: 6.4 MB with them, in Draco): asked for only where
// the shading uses them.
function needsNormals() {
  return pointRenderer.shading === "normals" || pointRenderer.orientation > 0;
}

// What a stream's levels carry (StreamLevelsRequest): positions, normals where the shading needs
// them, and the colours where the hierarchy has them (issue 26; Draco COLOR, 8-bit exact), which
// the colour shading draws. Raw encodings carry no attributes: positions (and normals) only.
function contents() {
  if (!state.hasColours || encoding !== LevelEncoding.DRACO) return { positionsOnly: !needsNormals() };
  return { attributes: needsNormals() ? ["positions", "normals", "colors"] : ["positions", "colors"] };
}

// Reads one followed stream, levels 0 to record.target of each version, and shows each level.
async function receive(abort, record) {
  const request = {
    id: state.id,
    follow: true,
    startLevel: record.start,
    targetLevel: record.target,
    acceptedEncodings: [encoding],
    anyOrder: encoding === LevelEncoding.DRACO, // the viewer needs no point order
    ...contents(), // EDL draws from depth alone: normals only where the shading needs them
    bandFactors: state.bandFactors,
  };
  let versionStart = 0;
  let expectedPoints = 0;
  let donePoints = 0;
  let pieces = [];
  for await (const message of client.streamLevels(request, { signal: abort.signal, timeoutMs: followTimeoutMs })) {
    if (message.kind.case === "header") {
      const header = message.kind.value;
      versionStart = performance.now();
      state.timings.headerMs ??= versionStart;
      state.levelCount = header.levelCount;
      const sent = header.levelPoints.slice(header.startLevel, header.targetLevel + 1);
      expectedPoints = sent.reduce((a, b) => a + Number(b), 0);
      donePoints = 0;
      $("progress").value = 0;
      $("version").textContent = `version ${message.version}`;
      $("levels").tBodies[0].replaceChildren(...header.levelPoints.map((p, l) => levelRow(l, Number(p))));
      buildBandSliders(header.levelCount - 1);
      listHierarchies(); // the list shows every hierarchy's current version
      continue;
    }
    const chunk = message.kind.value;
    pieces.push(chunk.data);
    const row = $("levels").tBodies[0].rows[chunk.level];
    const fraction = (chunk.chunkIndex + 1) / chunk.chunkCount;
    $("progress").value = (donePoints + fraction * Number(chunk.pointCount)) / Math.max(expectedPoints, 1);
    if (chunk.chunkIndex + 1 < chunk.chunkCount) continue;
    const bytes = concat(pieces);
    pieces = [];
    donePoints += Number(chunk.pointCount);
    const decoded = await decodeLevel(chunk, bytes);
    if (abort.signal.aborted) return;
    if (row) {
      row.cells[2].textContent = bytes.byteLength.toLocaleString();
      row.cells[3].textContent = (performance.now() - versionStart).toFixed(0);
    }
    state.version = Number(message.version);
    record.levels.push({ version: state.version, level: chunk.level, bytes: bytes.byteLength });
    show(state.version, chunk.level, decoded, bytes.byteLength);
  }
}

function concat(pieces) {
  if (pieces.length === 1) return pieces[0];
  const out = new Uint8Array(pieces.reduce((a, p) => a + p.byteLength, 0));
  let at = 0;
  for (const p of pieces) {
    out.set(p, at);
    at += p.byteLength;
  }
  return out;
}

// A new level or budget: the level is shown at once where this version's is held, and the stream
// is opened again for the new target (the one before is cancelled).
function replan() {
  if (!state.id) return;
  const target = plannedTarget(state.levelPoints);
  const cached = held.version === state.version && held.levels.get(target);
  if (cached && state.levelPoints.length) {
    state.target = target;
    show(state.version, target, cached.decoded, cached.bytes);
  }
  startStream();
}

// ---------------------------------------------------------------------------------------------
// Tiles (a tiled hierarchy): region streams of the tiles the camera sees, finer near it
// ---------------------------------------------------------------------------------------------

const tileGroup = new THREE.Group();
scene.add(tileGroup);
const spacingPx = positiveOr(params.get("spacing"), 2); // most pixels between points on screen
const tileLoadsInFlight = 4; // Potree's; followed streams would hold the browser's 6 connections
let tileMode = null; // { tiles, version, entries: Map(key -> { tile, target, shown, version, stale, object, abort }), loading }
// state.tiles: { key, target, shown, version, points, bounds } per tile, for the test.

function tileMaterial(level) {
  const m = material.clone();
  for (const name of ["scale", "lit", "oriented", "base"]) m.uniforms[name] = material.uniforms[name];
  m.uniforms.size = { value: (2 * diagonal) / Math.sqrt(state.levelPoints[level]) };
  return m;
}

function startTiles(info, tiles) {
  tileMode = { tiles, version: Number(info.version), entries: new Map(), loading: new Set() };
  points.visible = false;
  const b = info.boundingBox;
  if (!cameraFitted && b) fitBox(new THREE.Box3(new THREE.Vector3(b.min.x, b.min.y, b.min.z), new THREE.Vector3(b.max.x, b.max.y, b.max.z)));
  for (const tile of tiles) tileMode.entries.set(tile.key, { tile, target: -1, shown: -1, version: 0, stale: false, object: null, abort: null });
  replanTiles();
}

// Tile streams are not followed (each would hold one of the browser's 6 connections): one
// followed stream of the coarsest level, positions only, tells of every later version, whoever
// made it. The tiles then show it: with the same tiles (an edit, band scaling), each tile drawn
// streams its planned level again and keeps its points on screen until they come; with other
// tiles (an add or erase analyses again), the tiles start over.
async function watchTiles(abort, record) {
  const request = { id: state.id, follow: true, startLevel: 0, targetLevel: 0, acceptedEncodings: [LevelEncoding.RAW_FLOAT32], positionsOnly: true };
  for await (const message of client.streamLevels(request, { signal: abort.signal, timeoutMs: followTimeoutMs })) {
    if (message.kind.case !== "header" || !tileMode || Number(message.version) <= tileMode.version) continue;
    const info = await client.getInfo({ id: state.id }, { signal: abort.signal, timeoutMs: callTimeoutMs });
    if (abort.signal.aborted || !tileMode) return;
    record.levels.push({ version: Number(info.version), level: "tiles" });
    showTilesOf(info);
  }
}

function showTilesOf(info) {
  const tiles = leafTiles(info);
  state.levelPoints = info.levels.map((l) => Number(l.points));
  state.version = Number(info.version);
  $("version").textContent = `version ${state.version}`;
  const same = tiles.length === tileMode.tiles.length && tiles.every((t) => tileMode.entries.has(t.key));
  if (!same) {
    stopTiles();
    startTiles(info, tiles);
    return;
  }
  tileMode.version = state.version;
  tileMode.tiles = tiles;
  for (const tile of tiles) {
    const entry = tileMode.entries.get(tile.key);
    entry.tile = tile;
    entry.abort?.abort(); // a stream of the version before
    entry.abort = null;
    tileMode.loading.delete(entry);
    entry.stale = entry.shown >= 0;
  }
  replanTiles();
}

function stopTiles() {
  if (!tileMode) return;
  for (const entry of tileMode.entries.values()) entry.abort?.abort();
  tileGroup.clear();
  tileMode = null;
  points.visible = true;
}

function replanTiles() {
  if (!tileMode) return;
  camera.updateMatrixWorld();
  const plan = planTiles(tileMode.tiles, {
    camera, levelPoints: state.levelPoints, diagonal, pixelScale: material.uniforms.scale.value / renderer.getPixelRatio(), spacingPx, budget: state.budget,
  });
  for (const [key, level] of plan) {
    const entry = tileMode.entries.get(key);
    if (level === entry.target) continue;
    entry.abort?.abort(); // a stream no longer needed
    entry.abort = null;
    tileMode.loading.delete(entry);
    entry.target = level;
    if (level < 0 && entry.object) {
      tileGroup.remove(entry.object);
      entry.object = null;
      entry.shown = -1;
      entry.stale = false;
    }
  }
  pumpTiles();
  publishTiles();
  requestRender();
}

// Opens streams for tiles whose target differs from what they show, nearest first, at most
// tileLoadsInFlight at once.
function pumpTiles() {
  if (!tileMode) return;
  const waiting = [...tileMode.entries.values()]
    .filter((e) => e.target >= 0 && (e.shown !== e.target || e.stale) && !e.abort)
    .sort((a, b) => a.tile.bounds.distanceToPoint(camera.position) - b.tile.bounds.distanceToPoint(camera.position));
  for (const entry of waiting) {
    if (tileMode.loading.size >= tileLoadsInFlight) break;
    loadTile(entry);
  }
}

async function loadTile(entry) {
  const mode = tileMode;
  const abort = new AbortController();
  entry.abort = abort;
  mode.loading.add(entry);
  const target = entry.target;
  // A stale tile (a later version) gets its planned level alone: each level replaces the last.
  const start = !entry.stale && entry.shown >= 0 && entry.shown < target ? entry.shown + 1 : target;
  const request = {
    id: state.id, startLevel: start, targetLevel: target, acceptedEncodings: [encoding],
    anyOrder: encoding === LevelEncoding.DRACO, ...contents(), region: { box: entry.tile.box },
  };
  let pieces = [];
  try {
    for await (const message of client.streamLevels(request, { signal: abort.signal, timeoutMs: callTimeoutMs })) {
      if (message.kind.case !== "chunk") continue;
      const chunk = message.kind.value;
      pieces.push(chunk.data);
      if (chunk.chunkIndex + 1 < chunk.chunkCount) continue;
      const bytes = concat(pieces);
      pieces = [];
      const decoded = Number(chunk.pointCount) > 0 ? await decodeLevel(chunk, bytes) : { positions: new Float32Array(0), normals: null, colours: null };
      if (abort.signal.aborted) return;
      showTile(entry, chunk.level, decoded, Number(message.version));
    }
  } catch (error) {
    if (!abort.signal.aborted) {
      state.errors.push(`tile ${entry.tile.key}: ${describeError(error)}`);
      setStatus(`tile ${entry.tile.key}: ${describeError(error)}`, true);
    }
  } finally {
    mode.loading.delete(entry);
    if (entry.abort === abort) entry.abort = null;
    if (tileMode === mode) {
      pumpTiles();
      publishTiles();
    }
  }
}

function showTile(entry, level, decoded, version) {
  const object = new THREE.Points(geometryOf(decoded), tileMaterial(level));
  object.frustumCulled = false;
  if (entry.object) {
    tileGroup.remove(entry.object);
    entry.object.geometry.dispose();
  }
  entry.object = object;
  entry.shown = level;
  entry.version = version;
  if (level === entry.target) entry.stale = false;
  tileGroup.add(object);
  state.timings.firstPixelsMs ??= performance.now();
  requestRender();
  publishTiles();
}

function publishTiles() {
  if (!tileMode) return;
  state.tiles = [...tileMode.entries.values()].map((e) => ({
    key: e.tile.key, target: e.target, shown: e.shown, version: e.version, stale: e.stale,
    points: e.object ? e.object.geometry.getAttribute("position").count : 0,
    bounds: [e.tile.bounds.min.toArray(), e.tile.bounds.max.toArray()],
  }));
  state.tilesIdle = tileMode.loading.size === 0 && state.tiles.every((t) => t.shown === t.target && !t.stale);
  const drawn = state.tiles.reduce((s, t) => s + (t.target >= 0 ? t.points : 0), 0);
  const seen = state.tiles.filter((t) => t.target >= 0).length;
  $("count").textContent = `${drawn.toLocaleString()} points in ${seen} of ${state.tiles.length} tiles · budget ${state.budget.toLocaleString()}`;
}

let replanTimer = 0;
controls.addEventListener("change", () => {
  if (!tileMode) return;
  clearTimeout(replanTimer);
  replanTimer = setTimeout(replanTiles, 150); // re-plan once the camera rests
});

// ---------------------------------------------------------------------------------------------
// Hierarchies
// ---------------------------------------------------------------------------------------------

function hierarchyRow(h) {
  const row = document.createElement("tr");
  row.title = h.id;
  row.dataset.id = h.id;
  row.classList.toggle("current", h.id === state.id);
  row.innerHTML = `<td class="id"></td><td></td><td>${Number(h.inputPoints).toLocaleString()}</td><td>${h.version}</td>`;
  row.cells[0].textContent = h.id;
  row.cells[1].textContent = h.name;
  row.addEventListener("click", () => open(h.id));
  return row;
}

async function listHierarchies() {
  const found = [];
  let pageToken = "";
  try {
    do {
      const page = await client.list({ pageSize: 100, pageToken }, { timeoutMs: callTimeoutMs });
      found.push(...page.hierarchies);
      pageToken = page.nextPageToken;
    } while (pageToken && found.length < 1000);
  } catch (error) {
    setStatus(`list: ${describeError(error)}`, true);
  }
  state.listed = found.map((h) => ({ id: h.id, name: h.name }));
  $("hierarchies").tBodies[0].replaceChildren(...found.map(hierarchyRow));
  $("ask-list").tBodies[0].replaceChildren(...found.map(hierarchyRow));
  $("ask-none").hidden = found.length > 0;
}

// Without an id the canvas asks for one: the list to pick from, or an id typed in.
function showAsk() {
  $("ask").hidden = Boolean(state.id);
}

function open(id) {
  if (!id) return;
  state.id = id;
  state.bandFactors = [];
  state.levelPoints = [];
  held = { version: -1, levels: new Map() };
  $("bands").replaceChildren();
  cameraFitted = false;
  history.replaceState(null, "", `?${new URLSearchParams({ ...Object.fromEntries(params), id })}`);
  for (const table of ["hierarchies", "ask-list"])
    for (const row of $(table).tBodies[0].rows) row.classList.toggle("current", row.dataset.id === id);
  showAsk();
  startStream();
}

// ---------------------------------------------------------------------------------------------
// Region edit of level 0 (shift-drag)
// ---------------------------------------------------------------------------------------------

const radiusInput = $("radius");
const radius = () => Number(radiusInput.value) * diagonal;
radiusInput.addEventListener("input", () => {
  $("radius-value").textContent = Number(radiusInput.value).toFixed(2);
});
$("radius-value").textContent = Number(radiusInput.value).toFixed(2);

let drag = null; // { centre, plane, translation, version }

function pointer(event) {
  const r = canvas.getBoundingClientRect();
  return new THREE.Vector2(((event.clientX - r.left) / r.width) * 2 - 1, -((event.clientY - r.top) / r.height) * 2 + 1);
}

// The level-0 point under the cursor: the closest to the eye among those within 24 px on screen
// (a coarse level 0 leaves gaps of that order between its points).
function pick(ndc) {
  if (!level0) return null;
  const r = canvas.getBoundingClientRect();
  const p = new THREE.Vector3();
  let best = null;
  let bestScore = Infinity;
  for (let i = 0; i < level0.length; i += 3) {
    p.set(level0[i], level0[i + 1], level0[i + 2]).project(camera);
    if (p.z < -1 || p.z > 1) continue;
    const dx = ((p.x - ndc.x) * r.width) / 2;
    const dy = ((p.y - ndc.y) * r.height) / 2;
    const d2 = dx * dx + dy * dy;
    if (d2 > 24 * 24) continue;
    const score = p.z + d2 * 1e-6;
    if (score < bestScore) {
      bestScore = score;
      best = new THREE.Vector3(level0[i], level0[i + 1], level0[i + 2]);
    }
  }
  return best;
}

function planeHit(ndc, plane) {
  const ray = new THREE.Raycaster();
  ray.setFromCamera(ndc, camera);
  return ray.ray.intersectPlane(plane, new THREE.Vector3());
}

// x' = x + w(|x - c| / radius) t, w(s) = (1 - s^2)^3: the server's region edit, on the level shown.
function previewRegion(centre, translation, rad) {
  const position = points.geometry.getAttribute("position");
  const out = position.array;
  for (let i = 0; i < out.length; i += 3) {
    const dx = shownPositions[i] - centre.x;
    const dy = shownPositions[i + 1] - centre.y;
    const dz = shownPositions[i + 2] - centre.z;
    const s2 = (dx * dx + dy * dy + dz * dz) / (rad * rad);
    const w = s2 < 1 ? (1 - s2) ** 3 : 0;
    out[i] = shownPositions[i] + w * translation.x;
    out[i + 1] = shownPositions[i + 1] + w * translation.y;
    out[i + 2] = shownPositions[i + 2] + w * translation.z;
  }
  position.needsUpdate = true;
}

// For the browser test: CSS pixel position of the level-0 point projected nearest the canvas
// centre (the drag picks the one nearest the eye there).
if (probe) {
  // Puts the camera `distance` in front of (+z) `target` looking at it; the tiles re-plan.
  state.lookAt = (target, distance) => {
    controls.target.set(...target);
    camera.position.set(target[0], target[1], target[2] + distance);
    controls.update();
    controls.dispatchEvent({ type: "change" });
  };
  // The share of the canvas the model covers, drawn now.
  state.coverage = () => {
    draw();
    return canvasDigest().nonBlank;
  };
  // The shading's speckle on the level shown, drawn now with `shading`.
  state.roughness = (shading) => {
    const before = pointRenderer.shading;
    pointRenderer.shading = shading;
    draw();
    const r = canvasRoughness();
    pointRenderer.shading = before;
    draw();
    return r;
  };
  state.level0OnScreen = () => {
    const r = canvas.getBoundingClientRect();
    const p = new THREE.Vector3();
    let best = null;
    for (let i = 0; i < level0.length; i += 3) {
      p.set(level0[i], level0[i + 1], level0[i + 2]).project(camera);
      const d = p.x * p.x + p.y * p.y;
      if (!best || d < best.d) best = { d, x: r.left + ((p.x + 1) / 2) * r.width, y: r.top + ((1 - p.y) / 2) * r.height };
    }
    return best && { x: best.x, y: best.y };
  };
}

canvas.addEventListener("pointerdown", (event) => {
  if (!event.shiftKey || !state.id) return;
  const centre = pick(pointer(event));
  if (!centre) return;
  event.preventDefault();
  event.stopImmediatePropagation();
  controls.enabled = false;
  canvas.setPointerCapture(event.pointerId);
  const normal = camera.getWorldDirection(new THREE.Vector3()).negate();
  drag = {
    centre,
    plane: new THREE.Plane().setFromNormalAndCoplanarPoint(normal, centre),
    translation: new THREE.Vector3(),
    version: state.version,
    radius: radius(),
  };
  regionFrom.position.copy(centre);
  regionFrom.scale.setScalar(drag.radius);
  regionTo.position.copy(centre);
  regionTo.scale.setScalar(drag.radius);
  regionFrom.visible = regionTo.visible = true;
  requestRender();
}, { capture: true });

canvas.addEventListener("pointermove", (event) => {
  if (!drag) return;
  const hit = planeHit(pointer(event), drag.plane);
  if (!hit) return;
  drag.translation.copy(hit).sub(drag.centre);
  regionTo.position.copy(hit);
  previewRegion(drag.centre, drag.translation, drag.radius);
  requestRender();
});

canvas.addEventListener("pointerup", async () => {
  if (!drag) return;
  const { centre, translation, version } = drag;
  const rad = drag.radius;
  drag = null;
  controls.enabled = true;
  regionFrom.visible = regionTo.visible = false;
  requestRender();
  if (translation.lengthSq() === 0) return;
  const v = (p) => ({ x: p.x, y: p.y, z: p.z });
  setStatus("region edit sent …");
  try {
    const response = await client.edit(
      {
        id: state.id,
        expectedVersion: BigInt(version),
        operation: {
          case: "region",
          value: {
            level: 0,
            transform: {
              rowX: { x: 1, y: 0, z: 0 },
              rowY: { x: 0, y: 1, z: 0 },
              rowZ: { x: 0, y: 0, z: 1 },
              translation: v(translation),
            },
            center: v(centre),
            radius: rad,
          },
        },
      },
      { timeoutMs: callTimeoutMs },
    );
    state.edits.push({ version: Number(response.version), pointsMoved: Number(response.pointsMoved) });
    setStatus(`region edit: version ${response.version}, ${response.pointsMoved} points of level 0 moved`);
  } catch (error) {
    state.errors.push(describeError(error));
    setStatus(`edit: ${describeError(error)}`, true);
  }
});

$("refresh").addEventListener("click", listHierarchies);
$("bands-reset").addEventListener("click", () => {
  for (const input of $("bands").querySelectorAll("input")) {
    input.value = 1;
    input.nextElementSibling.textContent = "1.00";
  }
  scheduleBandPreview();
});

$("level").addEventListener("change", (event) => {
  state.levelChoice = event.target.value;
  replan();
});
$("budget").value = state.budget;
$("budget").addEventListener("change", (event) => {
  state.budget = positiveOr(event.target.value, defaultBudget);
  event.target.value = state.budget;
  if (state.levelPoints.length) buildLevelPicker(state.levelPoints);
  if (state.levelChoice === "auto") replan();
  else showCounts();
});
$("shading").value = pointRenderer.shading;
$("shading").addEventListener("change", (event) => {
  const hadNormals = needsNormals();
  pointRenderer.shading = event.target.value;
  if (state.shown) state.shown.shading = pointRenderer.effective(points.geometry);
  requestRender();
  if (needsNormals() !== hadNormals && state.id) {
    // The levels again, with normals or without.
    held = { version: -1, levels: new Map() };
    startStream();
  }
});
$("ask-form").addEventListener("submit", (event) => {
  event.preventDefault();
  open($("ask-id").value.trim());
});

// The stream first: the list is not needed to show the model.
showAsk();
showCounts();
if (state.id) startStream();
listHierarchies();
