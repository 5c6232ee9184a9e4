// The viewer in a real browser: starts mps-server on loopback, uploads and analyses a model with
// the mps CLI, starts the bridge, and drives Debian's chromium headless with puppeteer-core.
// Checks: the finest level arrives, as Draco payloads by default; the canvas is not blank and
// changes from level to level; the hierarchy list shows ids; a shift-drag on one page sends a
// region edit of level 0, and a second page (the follower) shows the new version; a band-factor
// slider previews a different finest level; raw float32 payloads (&encoding=raw32) decode to the
// same points; the default shading (eye-dome lighting) gains less speckle from level 1 to the
// finest level than shading by normals (whose noisy normals speckle the finest level); the level picker shows a held level at once and
// cancels the stream before; a point budget stops the stream at the finest level within it; a
// page without ?id= asks for one and opens the one clicked; on a tiled scene of two blobs far apart
// (region streams of the tiles in view), a camera move close to one blob refines its tiles and not
// the far blob's, and the tiles follow a band scaling (the same tiles, each streamed again at the
// new version) and an erase of the far blob (other tiles) made with the CLI. Prints the browser's
// time to first
// pixels and to the finest level.
//
//   node test/viewer.test.mjs [--model FILE.ply [--subset N]] [--screenshot OUT.png]
//                             [--zoomed OUT.png]
//
// --screenshot: the follower page after the drag edit; --zoomed: a page zoomed in on the model
// (the mouse wheel), beside OUT-before.png, the same page before.
// Environment: MPS_SERVER_BIN, MPS_CLIENT_BIN (default ../../build/...), CHROMIUM (default
// chromium on PATH). Exits 77 when chromium or puppeteer-core is missing.
import { spawn, execFileSync } from "node:child_process";
import { mkdtempSync, readFileSync, rmSync, writeFileSync, existsSync } from "node:fs";
import { tmpdir } from "node:os";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";

const skip = 77;
const web = join(dirname(fileURLToPath(import.meta.url)), "..");
const repo = join(web, "..", "..");

const args = { model: "", subset: 0, screenshot: "", zoomed: "" };
for (let i = 2; i < process.argv.length; i += 2) args[process.argv[i].replace(/^--/, "")] = process.argv[i + 1];

function which(name) {
  try {
    return execFileSync("sh", ["-c", `command -v ${name}`]).toString().trim();
  } catch {
    return "";
  }
}
const chromium = process.env.CHROMIUM || which("chromium");
let puppeteer;
try {
  puppeteer = (await import("puppeteer-core")).default;
} catch {
  console.log("SKIP: puppeteer-core is not installed (npm ci in clients/web)");
  process.exit(skip);
}
if (!chromium) {
  console.log("SKIP: no chromium (apt-get install chromium)");
  process.exit(skip);
}
const serverBin = process.env.MPS_SERVER_BIN || join(repo, "build", "server", "mps-server");
const clientBin = process.env.MPS_CLIENT_BIN || join(repo, "build", "client", "mps");

const children = [];
const work = mkdtempSync(join(tmpdir(), "mps-web-"));
let failed = false;
const began = performance.now();
function cleanup() {
  for (const c of children) c.kill("SIGTERM");
  rmSync(work, { recursive: true, force: true });
}
function check(condition, what) {
  const seconds = ((performance.now() - began) / 1000).toFixed(1).padStart(5);
  console.log(`${condition ? "ok  " : "FAIL"} ${seconds} s  ${what}`);
  if (!condition) failed = true;
  return condition;
}

// Starts a program whose first line on stdout is "listening on ADDRESS"; resolves to ADDRESS.
function startListening(command, argv) {
  const child = spawn(command, argv, { stdio: ["ignore", "pipe", "inherit"] });
  children.push(child);
  return new Promise((resolve, reject) => {
    let out = "";
    child.stdout.on("data", (d) => {
      out += d;
      const m = out.match(/listening on (\S+)/);
      if (m) resolve(m[1]);
    });
    child.on("exit", (code) => reject(new Error(`${command} exited with ${code}`)));
  });
}

// The points of mps-bench's random_subset (splitmix64 from seed 20080528, a partial Fisher-Yates
// shuffle, kept in file order) of a binary little-endian PLY of float properties: with happy-1m
// and 134345, the Igea stand-in.
function subsetPly(path, count, out) {
  const bytes = readFileSync(path);
  const end = bytes.indexOf("end_header\n") + "end_header\n".length;
  const header = bytes.subarray(0, end).toString();
  const total = Number(header.match(/element vertex (\d+)/)[1]);
  const properties = header.match(/^property float \w+$/gm).length;
  if (!header.includes("binary_little_endian") || /property (?!float)/.test(header))
    throw new Error(`${path}: only binary little-endian float PLY`);
  const stride = properties * 4;
  let state = 20080528n;
  const next = () => {
    // splitmix64
    state = (state + 0x9e3779b97f4a7c15n) & 0xffffffffffffffffn;
    let z = state;
    z = ((z ^ (z >> 30n)) * 0xbf58476d1ce4e5b9n) & 0xffffffffffffffffn;
    z = ((z ^ (z >> 27n)) * 0x94d049bb133111ebn) & 0xffffffffffffffffn;
    return z ^ (z >> 31n);
  };
  const index = Uint32Array.from({ length: total }, (_, i) => i);
  for (let i = 0; i < count; i++) {
    const j = i + Number(next() % BigInt(total - i));
    [index[i], index[j]] = [index[j], index[i]];
  }
  const chosen = index.subarray(0, count).sort();
  const body = Buffer.alloc(count * stride);
  for (let i = 0; i < count; i++) bytes.copy(body, i * stride, end + chosen[i] * stride, end + (chosen[i] + 1) * stride);
  writeFileSync(out, Buffer.concat([Buffer.from(header.replace(/element vertex \d+/, `element vertex ${count}`)), body]));
}

function mps(address, ...argv) {
  return execFileSync(clientBin, ["--server", address, "--timeout", "300", ...argv]).toString().trim();
}

const meanAbsDiff = (a, b) => a.reduce((s, x, i) => s + Math.abs(x - b[i]), 0) / a.length;

// Each page in a browser context of its own, its own window: a background tab draws no frames.
async function openViewer(browser, url) {
  const page = await (await browser.createBrowserContext()).newPage();
  await page.setViewport({ width: 1100, height: 720 });
  page.on("pageerror", (e) => console.log(`page error: ${e.message}`));
  page.on("console", (m) => m.type() === "error" && console.log(`page console: ${m.text()}`));
  await page.goto(url);
  return page;
}

// Zoom in with the mouse wheel on a page of `id`: the model covers more of the canvas.
async function zoomCheck(browser, bridge, id) {
  const zoom = await openViewer(browser, `${bridge}/?id=${id}&probe=1`);
  await waitFor(zoom, () => window.mpsViewer.finest !== null);
  const before = await zoom.evaluate(() => window.mpsViewer.frames.at(-1).nonBlank);
  if (args.zoomed) await zoom.screenshot({ path: args.zoomed.replace(/\.png$/, "-before.png") });
  const box = await (await zoom.$("#view")).boundingBox();
  await zoom.mouse.move(box.x + box.width / 2, box.y + box.height / 2);
  for (let i = 0; i < 20; i++) await zoom.mouse.wheel({ deltaY: -120 });
  await new Promise((resolve) => setTimeout(resolve, 500));
  const after = await zoom.evaluate(() => new Promise((resolve) => requestAnimationFrame(() => resolve(window.mpsViewer.coverage()))));
  check(after > 1.5 * before, `zooming in with the wheel: the model covers ${(100 * before).toFixed(1)} % of the canvas, then ${(100 * after).toFixed(1)} %`);
  if (args.zoomed) {
    await zoom.screenshot({ path: args.zoomed });
    console.log(`screenshots ${args.zoomed.replace(/\.png$/, "-before.png")} ${args.zoomed}`);
  }
  await zoom.close();
}

// Two copies of the PLY `path` (binary little endian, doubles or floats), the second moved along x
// by `gap` times the model's extent, as one PLY: a scene of two objects.
function twoObjects(path, gap, out) {
  const bytes = readFileSync(path);
  const end = bytes.indexOf("end_header\n") + "end_header\n".length;
  const header = bytes.subarray(0, end).toString();
  const count = Number(header.match(/element vertex (\d+)/)[1]);
  const types = [...header.matchAll(/^property (double|float) (\w+)$/gm)].map((m) => m[1]);
  const size = types[0] === "double" ? 8 : 4;
  const stride = types.length * size;
  const body = Buffer.from(bytes.subarray(end, end + count * stride));
  const read = (b, i) => (size === 8 ? b.readDoubleLE(i) : b.readFloatLE(i));
  let [lo, hi] = [Infinity, -Infinity];
  for (let i = 0; i < count; i++) {
    const x = read(body, i * stride);
    [lo, hi] = [Math.min(lo, x), Math.max(hi, x)];
  }
  const moved = Buffer.from(body);
  for (let i = 0; i < count; i++) {
    const x = read(moved, i * stride) + gap * (hi - lo);
    if (size === 8) moved.writeDoubleLE(x, i * stride);
    else moved.writeFloatLE(x, i * stride);
  }
  writeFileSync(out, Buffer.concat([Buffer.from(header.replace(/element vertex \d+/, `element vertex ${2 * count}`)), body, moved]));
  return { near: [lo, hi], far: [lo + gap * (hi - lo), hi + gap * (hi - lo)] };
}

// A tiled scene of two blobs far apart: the page streams the tiles in view; after the camera
// moves close to the first blob, its tiles are finer than before and the far blob's are not.
async function tileCheck(browser, bridge, address) {
  const blob = join(work, "tile-blob.ply");
  mps(address, "generate", "--shape", "blob", "--points", "12000", "--out", blob);
  const scene = join(work, "two-blobs.ply");
  const { near, far } = twoObjects(blob, 6, scene);
  const id = mps(address, "upload", scene, "--name", "two-blobs");
  mps(address, "analyze", id, "--tile-points", "1000");
  const info = JSON.parse(mps(address, "--json", "info", id));
  const last = info.levels.length - 1;
  const page = await openViewer(browser, `${bridge}/?id=${id}&probe=1&spacing=12`);
  await waitFor(page, () => window.mpsViewer.tilesIdle === true && window.mpsViewer.tiles?.some((t) => t.shown >= 0));
  const before = await page.evaluate(() => window.mpsViewer.tiles);
  const inNear = (t) => (t.bounds[0][0] + t.bounds[1][0]) / 2 < near[1] + (near[1] - near[0]);
  const centre = [(near[0] + near[1]) / 2, 0, 0];
  await page.evaluate((c, d) => window.mpsViewer.lookAt(c, d), centre, 1.2 * (near[1] - near[0]));
  await waitFor(page, (n) => window.mpsViewer.tilesIdle === true && JSON.stringify(window.mpsViewer.tiles.map((t) => t.target)) !== n,
    JSON.stringify(before.map((t) => t.target)));
  const after = await page.evaluate(() => window.mpsViewer.tiles);
  const levels = (tiles, f) => tiles.filter(f).map((t) => t.target);
  const nearBefore = levels(before, inNear);
  const nearAfter = levels(after, inNear);
  const farBefore = levels(before, (t) => !inNear(t));
  const farAfter = levels(after, (t) => !inNear(t));
  const max = (a) => Math.max(-1, ...a);
  // "46 at 1" or "27 at 2, 1 culled": how many tiles refine to each level.
  const histogram = (a) => [...new Set(a)].sort().map((l) => `${a.filter((x) => x === l).length} ${l < 0 ? "culled" : `at ${l}`}`).join(", ");
  const errors = await page.evaluate(() => window.mpsViewer.errors);
  check(before.length >= 4 && max(nearAfter) > max(nearBefore) && max(farAfter) <= max(farBefore) && max(farAfter) < max(nearAfter) && errors.length === 0,
    `tiles (${before.length}, levels 0-${last}): the camera moved to the near blob refines its tiles (${histogram(nearBefore)} -> ${histogram(nearAfter)}) and not the far ones (${histogram(farBefore)} -> ${histogram(farAfter)})${errors.length ? `; errors ${errors}` : ""}`);
  await tilesFollowCheck(page, address, id, info, after, far);
  await page.close();
}

// The tiles follow later versions made elsewhere: band scaling (the same tiles) has every drawn
// tile stream its level of version 2; an erase of the far blob (analysed again: other tiles) has
// the page start over with version 3's tiles, none of them over the far blob.
async function tilesFollowCheck(page, address, id, info, shown, far) {
  const drawn = (tiles) => tiles.filter((t) => t.target >= 0);
  const factors = info.levels.slice(1).map((_, i, a) => (i + 1 === a.length ? 1.5 : 1));
  mps(address, "scale", id, "--factors", factors.join(","));
  await waitFor(page, () => window.mpsViewer.tilesIdle === true && window.mpsViewer.tiles.filter((t) => t.target >= 0).every((t) => t.version === 2));
  const scaled = await page.evaluate(() => window.mpsViewer.tiles);
  const sameTiles = JSON.stringify(scaled.map((t) => t.key)) === JSON.stringify(shown.map((t) => t.key));
  check(sameTiles && drawn(scaled).length === drawn(shown).length && drawn(scaled).length > 0,
    `tiles follow band scaling: ${drawn(scaled).length} drawn tiles of ${scaled.length} show version 2 (the same tiles: ${sameTiles})`);
  const span = far[1] - far[0];
  mps(address, "erase", id, "--box", [far[0] - 0.1 * span, -1e3, -1e3, far[1] + 0.1 * span, 1e3, 1e3].join(","));
  await waitFor(page, () => window.mpsViewer.tilesIdle === true && window.mpsViewer.tiles.length > 0 && window.mpsViewer.tiles.every((t) => t.target < 0 || t.version === 3));
  const erased = await page.evaluate(() => window.mpsViewer.tiles);
  const overFar = erased.filter((t) => t.bounds[1][0] > far[0] - 0.05 * span).length;
  const errors = await page.evaluate(() => window.mpsViewer.errors);
  check(erased.length < scaled.length && overFar === 0 && drawn(erased).length > 0 && errors.length === 0,
    `tiles follow an erase of the far blob: ${scaled.length} -> ${erased.length} tiles, ${overFar} over the far blob, ${drawn(erased).length} drawn at version 3${errors.length ? `; errors ${errors}` : ""}`);
}

// A coloured hierarchy (issue 26): its levels come with their colours (Draco COLOR), which the
// colour shading draws, with more chroma on the canvas than the grey eye-dome lighting.
async function colourCheck(browser, bridge, address) {
  const file = join(work, "coloured-blob.ply");
  mps(address, "generate", "--shape", "blob", "--points", "8000", "--colors", "--out", file);
  const id = mps(address, "upload", file, "--name", "coloured");
  mps(address, "analyze", id);
  const page = await openViewer(browser, `${bridge}/?id=${id}&probe=1&shading=colour&tiles=0`);
  await waitFor(page, () => window.mpsViewer.finest?.version === 1);
  const shown = await page.evaluate(() => window.mpsViewer.shown);
  // Mean spread between a pixel's largest and smallest channel: 0 for grey.
  const chroma = await page.evaluate(() => {
    const canvas = document.getElementById("view");
    const copy = document.createElement("canvas");
    copy.width = canvas.width;
    copy.height = canvas.height;
    const c = copy.getContext("2d");
    c.drawImage(canvas, 0, 0);
    const d = c.getImageData(0, 0, copy.width, copy.height).data;
    let sum = 0;
    for (let i = 0; i < d.length; i += 4) sum += Math.max(d[i], d[i + 1], d[i + 2]) - Math.min(d[i], d[i + 1], d[i + 2]);
    return sum / (d.length / 4);
  });
  const errors = await page.evaluate(() => window.mpsViewer.errors);
  check(shown.colours && shown.shading === "colour" && chroma > 2 && errors.length === 0,
    `a coloured hierarchy is drawn in its colours (${JSON.stringify(shown)}, mean chroma ${chroma.toFixed(1)})${errors.length ? `; errors ${errors}` : ""}`);
  await page.close();
}

// Shading, the level picker, the budget and a page without an id, on the hierarchy `id`.
async function viewChecks(browser, bridge, id, info) {
  const levelPoints = info.levels.map((l) => l.points);
  const last = levelPoints.length - 1;
  const page = await openViewer(browser, `${bridge}/?id=${id}&probe=1&shading=normals`);
  await waitFor(page, () => window.mpsViewer.finest !== null);
  // Speckle (mean grey step between adjacent model pixels) of the finest level and of level 1,
  // each with the default shading and with shading by normals.
  const fine = await page.evaluate(() => ({ hasNormals: window.mpsViewer.shown.normals, edl: window.mpsViewer.roughness("edl"), normals: window.mpsViewer.roughness("normals") }));
  const streamsBefore = await page.evaluate(() => window.mpsViewer.streams.length);
  await page.select("#level", "1");
  const picked = await page.evaluate(() => ({ shown: window.mpsViewer.shown, streams: window.mpsViewer.streams }));
  check(picked.shown.level === 1, `the level picker shows level 1 at once (${picked.shown.points} points, held)`);
  await waitFor(page, (n) => window.mpsViewer.streams.length > n && window.mpsViewer.streams.at(-1).target === 1, streamsBefore);
  const streams = await page.evaluate(() => window.mpsViewer.streams);
  check(streams.at(-2).outcome === "cancelled" && streams.at(-1).outcome === "open" && streams.at(-1).start === 1,
    `the stream to level ${last} is cancelled, one to level 1 opened from level 1 (${JSON.stringify(streams.map(({ start, target, outcome }) => ({ start, target, outcome })))})`);
  const coarse = await page.evaluate(() => ({ edl: window.mpsViewer.roughness("edl"), normals: window.mpsViewer.roughness("normals") }));
  const growth = (s) => fine[s] / Math.max(coarse[s], 1e-9);
  check(fine.hasNormals && growth("edl") < growth("normals"),
    `eye-dome lighting gains less speckle from level 1 to level ${last} than shading by normals (${coarse.edl.toFixed(2)} -> ${fine.edl.toFixed(2)}, ` +
    `x${growth("edl").toFixed(2)}; shading by normals ${coarse.normals.toFixed(2)} -> ${fine.normals.toFixed(2)}, x${growth("normals").toFixed(2)})`);
  const count = await page.evaluate(() => document.getElementById("count").textContent);
  check(/^[\d,]+ points \(level 1, refining to 1 of 0–\d+\) · budget 2,000,000$/.test(count), `the point count and the budget on screen ("${count}")`);
  await page.close();

  // A budget between level 1's and level 2's points: levels 0 and 1 are streamed, not finer.
  const budget = Math.floor((levelPoints[1] + levelPoints[2]) / 2);
  const budgeted = await openViewer(browser, `${bridge}/?id=${id}&probe=1&budget=${budget}`);
  await waitFor(budgeted, () => window.mpsViewer.finest !== null);
  await new Promise((resolve) => setTimeout(resolve, 300)); // a finer level would come now
  const b = await budgeted.evaluate(() => ({ frames: window.mpsViewer.frames.map((f) => f.level), target: window.mpsViewer.target }));
  check(b.target === 1 && b.frames.join() === "0,1", `a budget of ${budget} points streams levels ${b.frames} (target ${b.target})`);
  await budgeted.close();

  // No id: the page asks, lists the hierarchy with its id, and opens it when clicked.
  const ask = await openViewer(browser, `${bridge}/?probe=1`);
  await waitFor(ask, (i) => [...document.querySelectorAll("#ask-list tbody tr")].some((r) => r.dataset.id === i), id, 30_000);
  const asked = await ask.evaluate(() => ({ visible: !document.getElementById("ask").hidden, streams: window.mpsViewer.streams.length }));
  check(asked.visible && asked.streams === 0, `a page without ?id= asks for one and streams nothing (${JSON.stringify(asked)})`);
  await ask.click(`#ask-list tbody tr[data-id="${id}"]`);
  await waitFor(ask, () => window.mpsViewer.finest !== null);
  const opened = await ask.evaluate(() => ({ hidden: document.getElementById("ask").hidden, search: location.search, level: window.mpsViewer.finest.level }));
  check(opened.hidden && opened.search.includes(`id=${id}`) && opened.level === last, `the one clicked opens (${JSON.stringify(opened)})`);
  await ask.close();
}

const waitFor = (page, predicate, arg, timeout = 120_000) =>
  page.waitForFunction(predicate, { timeout, polling: 50 }, arg);

async function main() {
  for (const b of [serverBin, clientBin])
    if (!existsSync(b)) throw new Error(`${b} not built (cmake --build build --target mps-server mps)`);
  // A throwaway server: in memory, never the user's default data directory.
  const address = await startListening(serverBin, ["--listen", "127.0.0.1:0", "--store", "memory"]);
  let model = args.model;
  if (model && args.subset) {
    const out = join(work, "subset.ply");
    subsetPly(model, Number(args.subset), out);
    model = out;
  } else if (!model) {
    model = join(work, "blob.ply");
    mps(address, "generate", "--shape", "blob", "--points", "30000", "--out", model);
  }
  const id = mps(address, "upload", model, "--name", "web-test");
  mps(address, "analyze", id);
  const info = JSON.parse(mps(address, "--json", "info", id));
  const levels = info.levels.length;
  console.log(`model ${model}: ${info.levels.map((l) => l.points).join(" · ")} points`);

  const bridge = await startListening(process.execPath, [join(web, "bridge", "bridge.mjs"), "--server", address, "--listen", "127.0.0.1:0"]);
  const browser = await puppeteer.launch({
    executablePath: chromium,
    headless: true,
    args: ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"],
  });
  try {
    const url = `${bridge}/?id=${id}&probe=1`;
    const editor = await openViewer(browser, url);
    await waitFor(editor, () => window.mpsViewer.finest?.version === 1);
    if (process.env.MPS_WEB_DEBUG) {
      await editor.screenshot({ path: "/tmp/web-debug.png" });
      console.log(await editor.evaluate(() => JSON.stringify({ w: document.getElementById("view").width, h: document.getElementById("view").height, f: window.mpsViewer.frames.map((f) => [f.nonBlank, f.digest.slice(1500, 1510)]) })));
    }
    const first = await editor.evaluate(() => ({ ...window.mpsViewer, frames: window.mpsViewer.frames.filter((f) => f.version === 1) }));
    check(first.frames.length === levels && first.frames.every((f, i) => f.level === i), `every level shown, coarse to fine (${first.frames.map((f) => f.level)})`);
    check(first.frames.at(-1).nonBlank > 0.02, `finest level not blank (${(100 * first.frames.at(-1).nonBlank).toFixed(1)} % covered)`);
    const changes = first.frames.slice(1).map((f, i) => meanAbsDiff(f.digest, first.frames[i].digest));
    check(changes.every((d) => d > 0), `the canvas changes between levels (mean grey change ${changes.map((d) => d.toFixed(2)).join(", ")})`);
    check(first.errors.length === 0, `no errors (${first.errors})`);
    check(first.shown.encoding === "draco" && first.streams[0].levels.every((l) => l.bytes > 0),
      `Draco payloads by default (finest level ${first.shown.bytes} bytes)`);
    check(first.shown.shading === "edl" && !first.shown.normals, `eye-dome lighting by default, positions only (${JSON.stringify(first.shown)})`);
    const listed = await editor.evaluate(() => [...document.querySelectorAll("#hierarchies tbody tr")].map((r) => [r.cells[0].textContent, r.cells[1].textContent]));
    check(listed.some(([i, name]) => i === id && name === "web-test"), `the list shows the id and the name (${JSON.stringify(listed)})`);

    await zoomCheck(browser, bridge, id); // before the edit: the model as uploaded

    const follower = await openViewer(browser, url);
    await waitFor(follower, () => window.mpsViewer.finest?.version === 1);
    const before = await follower.evaluate(() => window.mpsViewer.frames.at(-1).digest);

    // The drag: shift, grab the level-0 point nearest the middle, pull it up and right.
    const at = await editor.evaluate(() => window.mpsViewer.level0OnScreen());
    await editor.keyboard.down("Shift");
    await editor.mouse.move(at.x, at.y);
    await editor.mouse.down();
    await editor.mouse.move(at.x + 90, at.y - 70, { steps: 8 });
    await editor.mouse.up();
    await editor.keyboard.up("Shift");
    await waitFor(editor, () => window.mpsViewer.edits.length > 0 || window.mpsViewer.errors.length > 0, undefined, 60_000);
    const edit = await editor.evaluate(() => ({ edits: window.mpsViewer.edits, errors: window.mpsViewer.errors }));
    check(edit.edits.length === 1 && edit.edits[0].version === 2 && edit.edits[0].pointsMoved > 0,
      `drag sent a region edit (${JSON.stringify(edit)})`);
    await waitFor(follower, () => window.mpsViewer.finest?.version === 2, undefined, 60_000);
    const after = await follower.evaluate(() => window.mpsViewer.frames.at(-1));
    check(after.version === 2 && meanAbsDiff(after.digest, before) > 0.05,
      `the follower shows version 2, changed (mean grey change ${meanAbsDiff(after.digest, before).toFixed(2)})`);
    await waitFor(editor, () => window.mpsViewer.finest?.version === 2, undefined, 60_000);
    if (args.screenshot) {
      await follower.screenshot({ path: args.screenshot });
      console.log(`screenshot ${args.screenshot}`);
    }

    // Band preview: the finest band tripled, streamed with band_factors.
    const plain = await editor.evaluate(() => window.mpsViewer.frames.at(-1).digest);
    await editor.evaluate(() => {
      const inputs = document.querySelectorAll("#bands input");
      const last = inputs[inputs.length - 1];
      last.value = 3;
      last.dispatchEvent(new Event("input"));
    });
    await waitFor(editor, () => window.mpsViewer.finest?.bandFactors.length > 0, undefined, 60_000);
    const scaled = await editor.evaluate(() => ({ finest: window.mpsViewer.finest, digest: window.mpsViewer.frames.at(-1).digest }));
    check(scaled.finest.bandFactors.at(-1) === 3 && meanAbsDiff(scaled.digest, plain) > 0.05,
      `band slider previews factors ${scaled.finest.bandFactors} (mean grey change ${meanAbsDiff(scaled.digest, plain).toFixed(2)})`);

    const rawPage = await openViewer(browser, `${url}&encoding=raw32`);
    await waitFor(rawPage, () => window.mpsViewer.finest?.version === 2);
    const viaRaw = await rawPage.evaluate(() => ({ ...window.mpsViewer.frames.at(-1), shown: window.mpsViewer.shown }));
    const dracoShown = await editor.evaluate(() => window.mpsViewer.shown);
    check(viaRaw.points === info.levels.at(-1).points && viaRaw.nonBlank > 0.02 && viaRaw.shown.encoding === "raw32",
      `raw float32 payloads on request (${viaRaw.points} points, ${viaRaw.shown.bytes} bytes against Draco's ${dracoShown.bytes})`);
    await rawPage.close();

    await viewChecks(browser, bridge, id, info);
    await tileCheck(browser, bridge, address);
    await colourCheck(browser, bridge, address);

    // Errors travel through the bridge with their ErrorInfo.
    const missing = await openViewer(browser, `${bridge}/?id=no-such-id`);
    await waitFor(missing, () => window.mpsViewer.errors.length > 0, undefined, 30_000);
    const error = await missing.evaluate(() => window.mpsViewer.errors[0]);
    check(error.startsWith("NotFound (HIERARCHY_NOT_FOUND)"), `an unknown id reads as the server's error (${error})`);

    // Timing on a page as users get it (no probe: levels that arrive within one frame are drawn
    // once), with the browser warm.
    const timed = await openViewer(browser, `${bridge}/?id=${id}`);
    await waitFor(timed, () => window.mpsViewer.finest !== null);
    const warm = await timed.evaluate(() => window.mpsViewer.timings);

    const t = first.timings;
    const ms = (x) => `${x.toFixed(0)} ms`;
    console.log(`timing: first pixels ${ms(t.firstPixelsMs)}, finest level ${ms(t.finestMs)} after navigation; ` +
      `${ms(t.firstPixelsMs - t.streamStartMs)} and ${ms(t.finestMs - t.streamStartMs)} after the page called StreamLevels ` +
      `(${info.levels.at(-1).points} points, ${levels} levels, Draco; the browser's first page, every level drawn and read back)`);
    console.log(`timing: first pixels ${ms(warm.firstPixelsMs)}, finest level ${ms(warm.finestMs)} after navigation; ` +
      `${ms(warm.firstPixelsMs - warm.streamStartMs)} and ${ms(warm.finestMs - warm.streamStartMs)} after StreamLevels (a later page, as users get it)`);
    console.log(JSON.stringify({ model, points: info.levels.map((l) => l.points), first: t, later: warm }));
  } finally {
    await browser.close();
  }
}

try {
  await main();
} catch (error) {
  console.log(`FAIL ${error.stack ?? error}`);
  failed = true;
} finally {
  cleanup();
}
process.exit(failed ? 1 : 0);
