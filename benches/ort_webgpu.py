"""thermalloc against ONNX Runtime's WebGPU execution provider, natively, on one adapter in one
sitting: the same network (exported from the weights file by `thermalloc_train.export_onnx`),
the same frames, batch by batch. ORT's WebGPU EP finds no adapter on lavapipe, so run it on
SwiftShader:

    VK_ICD_FILENAMES=/usr/lib/chromium/vk_swiftshader_icd.json \\
        python benches/ort_webgpu.py --weights weights-fixtures/tiny.safetensors --batch 1 8

`--provider cpu` times ORT's CPU execution provider instead, on the host's cores, against the
engine on its default adapter (lavapipe here: the same cores).

Per batch it prints one Markdown row: ms per frame (median of the timed runs, the first run
apart: it compiles) of each, the ratio, and each one's largest pose difference from the CPU
reference (`thermalloc infer --backend cpu`) on the same frames. ORT is given the preprocessed
input (§4 outside the graph, as ORT users run it); thermalloc's figure is `bench`'s, from raw
frames (preprocessing, upload and readback included), with tuning off. Needs the venv of
.ci/run with onnxruntime-webgpu, and the release CLI (THERMALLOC_BIN)."""

import argparse
import csv
import io
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
from PIL import Image

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "train"))

import onnxruntime as ort  # noqa: E402
import torch  # noqa: E402

from thermalloc_train.export_onnx import export  # noqa: E402
from thermalloc_train.model import load  # noqa: E402
from thermalloc_train.preprocess import preprocess  # noqa: E402

BIN = os.environ.get("THERMALLOC_BIN", str(ROOT / "target" / "release" / "thermalloc"))


def frames(cfg, count, folder):
    """`count` 16-bit frames at the config's input size (a warm gradient with noise), saved as
    PNGs for the engine, and their raw pixels for ORT's preprocessing."""
    rng = np.random.default_rng(7)
    h, w = cfg.input_height, cfg.input_width
    ramp = np.add.outer(np.linspace(0, 9000, h), np.linspace(0, 6000, w))
    raws, paths = [], []
    for i in range(count):
        raw = (20000 + ramp * (1 + 0.1 * i) + rng.normal(0, 300, (h, w))).clip(0, 65535).astype(np.uint16)
        path = folder / f"frame_{i:03d}.png"
        Image.fromarray(raw).save(path)
        raws.append(raw)
        paths.append(path)
    return raws, paths


def engine(args, env=None):
    out = subprocess.run([BIN, *map(str, args)], capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise SystemExit(f"thermalloc {' '.join(map(str, args))}: {out.stderr.strip()}")
    return out.stdout


def poses_of(text):
    table = list(csv.reader(io.StringIO(text)))[1:]
    return np.array([[float(v) for v in row[1:]] for row in table])


PROVIDERS = {"webgpu": ("WebGpuExecutionProvider", "WebGPU"), "cpu": ("CPUExecutionProvider", "CPU")}


def ort_ms(onnx, x, runs, provider):
    session = ort.InferenceSession(str(onnx), providers=[provider])
    if session.get_providers()[0] != provider:
        raise SystemExit(f"ORT fell back to {session.get_providers()}: no WebGPU adapter (set VK_ICD_FILENAMES)")
    start = time.perf_counter()
    poses = session.run(None, {"input": x})[0]
    first = time.perf_counter() - start
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        session.run(None, {"input": x})
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times) / len(x), 1000 * first / len(x), poses


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", required=True)
    p.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    p.add_argument("--runs", type=int, default=3, help="timed runs of each after the first")
    p.add_argument("--provider", choices=PROVIDERS, default="webgpu", help="ORT's execution provider")
    a = p.parse_args()
    provider, shown = PROVIDERS[a.provider]
    cfg = load(a.weights).cfg
    env = dict(os.environ, THERMALLOC_TUNE="off")
    adapter = json.loads(engine(["bench", "--weights", a.weights, "--frames", 1, "--batch", 1, "--json"], env))["adapter"]
    print(f"{a.weights}: {cfg.input_width}×{cfg.input_height}, on {adapter}; ORT {ort.__version__}")
    print(f"| config | batch | ORT {shown} ms/frame (first run) | thermalloc ms/frame | ratio | ORT max Δ | "
          "thermalloc max Δ |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for batch in a.batch:
            raws, paths = frames(cfg, batch, tmp)
            reference = poses_of(engine(["infer", "--backend", "cpu", "--weights", a.weights, *paths], env))
            ours = poses_of(engine(["infer", "--batch", batch, "--weights", a.weights, *paths], env))
            onnx = tmp / f"b{batch}.onnx"
            export(a.weights, str(onnx), batch)
            x = torch.stack([preprocess(r, cfg) for r in raws]).numpy()
            ort_median, ort_first, ort_poses = ort_ms(onnx, x, a.runs, provider)
            bench = json.loads(engine(["bench", "--weights", a.weights, "--batch", batch,
                                       "--frames", batch * max(1, a.runs), "--json"], env))
            ms = bench["ms_per_frame_median"]
            print(f"| {cfg.input_width}×{cfg.input_height} | {batch} | {ort_median:.1f} ({ort_first:.1f}) | {ms:.1f} "
                  f"| {ort_median / ms:.2f}× | {np.abs(ort_poses - reference).max():.1e} "
                  f"| {np.abs(ours - reference).max():.1e} |", flush=True)


if __name__ == "__main__":
    main()
