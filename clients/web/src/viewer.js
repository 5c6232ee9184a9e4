// The mps viewer page: lists the server's hierarchies, streams one coarse to fine (showing each
// level as it arrives) and follows every later version, whoever made it; shift-drag on the model
// sends a region edit of level 0, and the band sliders preview band scaling through the stream's
// band_factors. It talks Connect (binary) to the bridge, which forwards to mps-server.
//
// URL: ?id=ID opens that hierarchy; &encoding=draco asks for Draco payloads instead of raw
// float32; &probe=1 keeps a small digest of the canvas after each level (for the browser test).
// window.mpsViewer exposes the state the test reads.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { Code, ConnectError, createClient } from "@connectrpc/connect";
import { createConnectTransport } from "@connectrpc/connect-web";
import createDracoDecoderModule from "draco3d/draco_decoder_nodejs.js";
import { ErrorInfoSchema, ErrorInfo_Reason, LevelEncoding, Mps } from "../gen/mps/v1/mps_pb.js";

const params = new URLSearchParams(location.search);
const encoding = params.get("encoding") === "draco" ? LevelEncoding.DRACO : LevelEncoding.RAW_FLOAT32;
const probe = params.get("probe") === "1";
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
  version: 0, // version of the levels being shown
  levelCount: 0,
  shown: null, // { version, level, points }
  finest: null, // { version, points, bandFactors } of the last finest level shown
  timings: {}, // ms since navigation of the first stream: streamStartMs, headerMs,
  // firstLevelMs (first level decoded), firstPixelsMs (drawn), finestMs
  frames: [], // probe: { version, level, points, nonBlank, digest }
  edits: [], // { version, pointsMoved }
  errors: [],
  bandFactors: [],
};
window.mpsViewer = state;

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

// Splats shaded by their normals; world-space size, so coarse levels look filled too.
const material = new THREE.ShaderMaterial({
  uniforms: { size: { value: 0.01 }, scale: { value: 1 } },
  vertexShader: `
    uniform float size;
    uniform float scale;
    varying vec3 viewNormal;
    void main() {
      vec4 mv = modelViewMatrix * vec4(position, 1.0);
      viewNormal = normalize(normalMatrix * normal);
      gl_Position = projectionMatrix * mv;
      gl_PointSize = clamp(size * scale / -mv.z, 1.5, 64.0);
    }`,
  fragmentShader: `
    varying vec3 viewNormal;
    void main() {
      vec2 c = gl_PointCoord * 2.0 - 1.0;
      if (dot(c, c) > 1.0) discard;
      vec3 n = normalize(viewNormal);
      float light = abs(dot(n, normalize(vec3(0.35, 0.55, 1.0))));
      vec3 base = vec3(0.85, 0.78, 0.62);
      gl_FragColor = vec4(base * (0.35 + 0.65 * light), 1.0);
    }`,
});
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

let renderQueued = false;
let afterRender = [];
function requestRender(callback) {
  if (callback) afterRender.push(callback);
  if (renderQueued) return;
  renderQueued = true;
  requestAnimationFrame(() => {
    renderQueued = false;
    renderer.render(scene, camera);
    const callbacks = afterRender;
    afterRender = [];
    for (const f of callbacks) f();
  });
}

function resize() {
  const { clientWidth: w, clientHeight: h } = canvas.parentElement;
  renderer.setSize(w, h, false);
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
  renderer.compileAsync(scene, camera).then(() => {
    state.timings.compileMs = performance.now() - begun;
  });
}, 0);

let diagonal = 1;
let cameraFitted = false;
function fitCamera(geometry) {
  geometry.computeBoundingBox();
  const box = geometry.boundingBox;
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

// ---------------------------------------------------------------------------------------------
// Decoding levels
// ---------------------------------------------------------------------------------------------

function decodeRaw(bytes, count, hasNormals) {
  // A fresh copy is 4-byte aligned; the payload is little endian, as every browser's floats.
  const all = new Float32Array(bytes.slice().buffer);
  if (all.length !== count * (hasNormals ? 6 : 3)) throw new Error("raw payload size mismatch");
  return { positions: all.subarray(0, count * 3), normals: hasNormals ? all.subarray(count * 3) : null };
}

let dracoModule = null;
function draco() {
  dracoModule ??= fetch("draco_decoder.wasm")
    .then((r) => r.arrayBuffer())
    .then((wasmBinary) => createDracoDecoderModule({ wasmBinary }));
  return dracoModule;
}

async function decodeDraco(bytes) {
  const m = await draco();
  const decoder = new m.Decoder();
  const buffer = new m.DecoderBuffer();
  const cloud = new m.PointCloud();
  try {
    buffer.Init(new Int8Array(bytes.buffer, bytes.byteOffset, bytes.byteLength), bytes.byteLength);
    const status = decoder.DecodeBufferToPointCloud(buffer, cloud);
    if (!status.ok()) throw new Error(`draco: ${status.error_msg()}`);
    const n = cloud.num_points();
    const read = (type) => {
      const id = decoder.GetAttributeId(cloud, m[type]);
      if (id < 0) return null;
      const attribute = decoder.GetAttribute(cloud, id);
      const byteLength = n * 3 * 4;
      const pointer = m._malloc(byteLength);
      try {
        decoder.GetAttributeDataArrayForAllPoints(cloud, attribute, m.DT_FLOAT32, byteLength, pointer);
        return new Float32Array(m.HEAPF32.buffer, pointer, n * 3).slice();
      } finally {
        m._free(pointer);
      }
    };
    return { positions: read("POSITION"), normals: read("NORMAL") };
  } finally {
    m.destroy(cloud);
    m.destroy(buffer);
    m.destroy(decoder);
  }
}

function decodeLevel(chunk, bytes) {
  const count = Number(chunk.pointCount);
  switch (chunk.encoding) {
    case LevelEncoding.RAW_FLOAT32:
      return decodeRaw(bytes, count, chunk.hasNormals);
    case LevelEncoding.DRACO:
      return decodeDraco(bytes);
    default:
      throw new Error(`level ${chunk.level}: encoding ${LevelEncoding[chunk.encoding]} not decoded here`);
  }
}

// ---------------------------------------------------------------------------------------------
// Showing levels
// ---------------------------------------------------------------------------------------------

let level0 = null; // positions of the current version's level 0, for picking
let shownPositions = null; // positions of the level on screen, before any drag preview

function show(version, level, decoded) {
  state.timings.firstLevelMs ??= performance.now();
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.BufferAttribute(decoded.positions, 3));
  if (decoded.normals) geometry.setAttribute("normal", new THREE.BufferAttribute(decoded.normals, 3));
  else geometry.setAttribute("normal", new THREE.BufferAttribute(new Float32Array(decoded.positions.length).fill(0.577), 3));
  if (!cameraFitted) fitCamera(geometry);
  const n = decoded.positions.length / 3;
  material.uniforms.size.value = (2 * diagonal) / Math.sqrt(n);
  points.geometry.dispose();
  points.geometry = geometry;
  shownPositions = decoded.positions.slice();
  if (level === 0) level0 = decoded.positions;
  const finest = level === state.levelCount - 1;
  state.shown = { version, level, points: n };
  const presented = () => {
    const at = performance.now();
    state.timings.firstPixelsMs ??= at;
    if (finest) {
      state.timings.finestMs ??= at;
      state.finest = { version, points: n, bandFactors: [...state.bandFactors] };
    }
    showTimings();
  };
  if (probe) {
    // Every level drawn at once and read back, even when several arrive within one frame; the
    // time is taken at the next animation frame, the one that presents it.
    renderer.render(scene, camera);
    state.frames.push({ version, level, points: n, ...canvasDigest() });
    requestAnimationFrame(presented);
  } else {
    requestRender(presented); // at the next frame, with whatever finer level came meanwhile
  }
  for (const row of $("levels").tBodies[0].rows) row.classList.toggle("shown", Number(row.dataset.level) === level);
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
    startStream();
  }, 200);
}

async function startStream() {
  state.timings.streamStartMs ??= performance.now();
  streamAbort?.abort();
  const abort = new AbortController();
  streamAbort = abort;
  const request = {
    id: state.id,
    follow: true,
    acceptedEncodings: [encoding],
    bandFactors: state.bandFactors,
  };
  let versionStart = 0;
  let expectedPoints = 0;
  let donePoints = 0;
  let pieces = [];
  try {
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
        $("levels").tBodies[0].replaceChildren(
          ...header.levelPoints.map((p, l) => levelRow(l, Number(p))),
        );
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
      show(state.version, chunk.level, decoded);
    }
    if (!abort.signal.aborted) setStatus("stream ended (the hierarchy was deleted?)");
  } catch (error) {
    if (abort.signal.aborted) return;
    const e = ConnectError.from(error);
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

// ---------------------------------------------------------------------------------------------
// Hierarchies
// ---------------------------------------------------------------------------------------------

async function listHierarchies() {
  const rows = [];
  let pageToken = "";
  try {
    do {
      const page = await client.list({ pageSize: 100, pageToken }, { timeoutMs: callTimeoutMs });
      for (const h of page.hierarchies) {
        const row = document.createElement("tr");
        row.title = h.id;
        row.classList.toggle("current", h.id === state.id);
        row.innerHTML = `<td></td><td>${Number(h.inputPoints).toLocaleString()}</td><td>${h.version}</td>`;
        row.cells[0].textContent = h.name || h.id.slice(0, 8);
        row.addEventListener("click", () => open(h.id));
        rows.push(row);
      }
      pageToken = page.nextPageToken;
    } while (pageToken && rows.length < 1000);
  } catch (error) {
    setStatus(`list: ${describeError(error)}`, true);
  }
  $("hierarchies").tBodies[0].replaceChildren(...rows);
}

function open(id) {
  state.id = id;
  state.bandFactors = [];
  $("bands").replaceChildren();
  cameraFitted = false;
  history.replaceState(null, "", `?${new URLSearchParams({ ...Object.fromEntries(params), id })}`);
  for (const row of $("hierarchies").tBodies[0].rows) row.classList.toggle("current", row.title === id);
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

// The stream first: the list is not needed to show the model.
if (state.id) startStream();
listHierarchies();
