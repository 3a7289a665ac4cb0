// The page: a weights file and frames chosen here, posed in this tab by the engine's wasm
// module on the browser's WebGPU, shown as a table and a trajectory, downloadable as the
// command line's CSV and TUM files. Nothing leaves the tab.
import init, { Engine, Poses, framesOf, isFrameFile } from "./pkg/thermalloc_web.js";

const $ = (id) => document.getElementById(id);
const NO_WEBGPU =
  "This browser offers no WebGPU adapter: use Chrome or Edge 113+, Firefox 141+ or " +
  "Safari 26 with WebGPU on (and hardware acceleration), or choose the CPU reference.";

let moduleLoaded = false;
const ready = init().then(() => (moduleLoaded = true));
// The adapter the engine will get, as the browser describes it ("google swiftshader").
const adapter = (async () => {
  const found = navigator.gpu && (await navigator.gpu.requestAdapter());
  return found ? [found.info.vendor, found.info.architecture].filter(Boolean).join(" ") : null;
})();
let running = false;

// The files chosen, a folder's frame files among them in name order, as the command line
// reads a folder (the module knows which names are frames once it has loaded).
function chosenFrames() {
  const byName = (a, b) => (a.webkitRelativePath < b.webkitRelativePath ? -1 : 1);
  const folder = [...$("folder").files].filter((f) => !moduleLoaded || isFrameFile(f.name));
  return [...$("frames").files, ...folder.sort(byName)];
}

// Every frame of the files, `{name, bytes}`: a FLIR recording's frames one by one.
async function framesOfFiles(files) {
  const frames = [];
  for (const file of files) {
    frames.push(...framesOf(new Uint8Array(await file.arrayBuffer()), file.name));
  }
  return frames;
}

function updateRun() {
  $("run").disabled = running || !$("weights").files.length || !chosenFrames().length;
}

function show(message) {
  $("status").textContent = message;
}

function fail(message) {
  $("error").textContent = message;
  $("error").hidden = false;
  show("");
}

function rows(names, poses) {
  const body = $("table").tBodies[0];
  body.replaceChildren();
  for (let i = 0; i < names.length; i++) {
    const tr = body.insertRow();
    tr.insertCell().textContent = names[i];
    for (const v of poses.get(i)) tr.insertCell().textContent = v.toFixed(4);
  }
}

// The trajectory seen from above: x to the right, y up, each frame a dot, in order.
function plot(poses) {
  const canvas = $("plot");
  const g = canvas.getContext("2d");
  g.clearRect(0, 0, canvas.width, canvas.height);
  const points = [];
  for (let i = 0; i < poses.length; i++) {
    const [x, y] = poses.get(i);
    points.push([x, y]);
  }
  const xs = points.map((p) => p[0]);
  const ys = points.map((p) => p[1]);
  const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const margin = 30;
  const scale = Math.min(
    (canvas.width - 2 * margin) / Math.max(x1 - x0, 1e-9),
    (canvas.height - 2 * margin) / Math.max(y1 - y0, 1e-9),
  );
  const at = ([x, y]) => [margin + (x - x0) * scale, canvas.height - margin - (y - y0) * scale];
  g.strokeStyle = "#888";
  g.beginPath();
  points.forEach((p, i) => (i ? g.lineTo(...at(p)) : g.moveTo(...at(p))));
  g.stroke();
  g.fillStyle = "#c0392b";
  for (const p of points) {
    const [u, v] = at(p);
    g.fillRect(u - 2, v - 2, 4, 4);
  }
  g.fillStyle = "#333";
  g.fillText(`x ${x0.toFixed(2)} … ${x1.toFixed(2)} m, y ${y0.toFixed(2)} … ${y1.toFixed(2)} m`, margin, 16);
}

function offer(id, text, type) {
  const link = $(id);
  if (link.href) URL.revokeObjectURL(link.href);
  link.href = URL.createObjectURL(new Blob([text], { type }));
}

async function run() {
  $("error").hidden = true;
  $("error").textContent = "";
  $("poses").textContent = "";
  $("results").hidden = true;
  const backend = $("backend").value;
  running = true;
  updateRun();
  const progress = $("progress");
  try {
    await ready;
    const frames = await framesOfFiles(chosenFrames());
    const names = frames.map((f) => f.name);
    show("Loading the model…");
    const weights = new Uint8Array(await $("weights").files[0].arrayBuffer());
    const engine = await Engine.load(weights, { backend });
    const info = engine.info();
    const device = backend === "gpu" ? `${(await adapter) || "WebGPU"} (WebGPU)` : info.device;
    const batch = Math.max(1, info.capacity);
    const poses = new Poses();
    progress.max = frames.length;
    progress.value = 0;
    progress.hidden = false;
    const started = performance.now();
    for (let i = 0; i < frames.length; i += batch) {
      const chunk = frames.slice(i, i + batch);
      show(`Posing frames ${i + 1}–${i + chunk.length} of ${frames.length} on ${device}…`);
      const posed = await engine.infer(chunk.map((f) => f.bytes));
      poses.extend(posed);
      posed.free();
      progress.value = i + chunk.length;
    }
    const seconds = (performance.now() - started) / 1000;
    const csv = poses.csv(names);
    rows(names, poses);
    plot(poses);
    offer("csv", csv, "text/csv");
    offer("tum", poses.tum(names), "text/plain");
    $("results").hidden = false;
    show(
      `${frames.length} frames posed in ${seconds.toFixed(2)} s ` +
        `(${(seconds * 1000 / frames.length).toFixed(0)} ms a frame) on ${device}, ` +
        `${info.config.input_width}×${info.config.input_height} input, batch ${batch}.`,
    );
    poses.free();
    engine.free();
    // Last: a test waits for this text.
    $("poses").textContent = csv;
  } catch (e) {
    fail(e instanceof Error ? e.message : String(e));
  } finally {
    progress.hidden = true;
    running = false;
    updateRun();
  }
}

for (const id of ["weights", "frames", "folder"]) $(id).addEventListener("change", updateRun);
$("run").addEventListener("click", run);
adapter.then((found) => found === null && !running && show(NO_WEBGPU));
ready.catch((e) => fail(`the engine's module did not load: ${e}`));
