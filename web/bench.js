// The wasm engine and ONNX Runtime Web's WebGPU EP in one page, on the browser's one adapter:
// each runs its batch once (the first run compiles), then `runs` times; the JSON in #result
// has each one's first and median milliseconds per frame and its poses.
import init, { Engine } from "./pkg/thermalloc_web.js";
import * as ort from "./ort/ort.webgpu.min.mjs";

const $ = (id) => document.getElementById(id);
const bytes = async (file) => new Uint8Array(await file.arrayBuffer());
const median = (xs) => [...xs].sort((a, b) => a - b)[Math.floor(xs.length / 2)];

async function timed(runs, once) {
  let start = performance.now();
  const first = await once();
  const firstMs = performance.now() - start;
  const times = [];
  for (let i = 0; i < runs; i++) {
    start = performance.now();
    await once();
    times.push(performance.now() - start);
  }
  return { first, firstMs, medianMs: median(times), times };
}

async function bench() {
  const runs = Number($("runs").value);
  const frames = await Promise.all([...$("frames").files].map(bytes));
  const batch = frames.length;

  await init();
  const engine = await Engine.load(await bytes($("weights").files[0]), { maxBatch: batch });
  const ours = await timed(runs, async () => {
    const poses = await engine.infer(frames);
    const rows = Array.from({ length: poses.length }, (_, i) => Array.from(poses.get(i)));
    poses.free();
    return rows;
  });

  ort.env.wasm.wasmPaths = new URL("./ort/", location.href).href;
  ort.env.wasm.numThreads = 1;
  const session = await ort.InferenceSession.create(await bytes($("onnx").files[0]), {
    executionProviders: ["webgpu"],
  });
  const info = engine.info();
  const shape = [batch, 3, info.config.input_height, info.config.input_width];
  const input = new ort.Tensor("float32", new Float32Array((await bytes($("input").files[0])).buffer), shape);
  const theirs = await timed(runs, async () => {
    const out = await session.run({ input });
    const flat = Array.from(out.poses.data);
    return Array.from({ length: batch }, (_, i) => flat.slice(7 * i, 7 * i + 7));
  });

  const perFrame = (r) => ({ firstMs: r.firstMs / batch, medianMs: r.medianMs / batch, poses: r.first });
  $("result").textContent = JSON.stringify({
    batch,
    runs,
    thermalloc: perFrame(ours),
    ort: { ...perFrame(theirs), version: ort.env.versions.web },
  });
}

$("bench").addEventListener("click", () =>
  bench().catch((e) => ($("error").textContent = e instanceof Error ? e.message : String(e))),
);
