"""thermalloc's wasm engine against ONNX Runtime Web's WebGPU EP in one page of headless
Chromium (Dawn on SwiftShader here): the same network (exported by
`thermalloc_train.export_onnx`), the same frames, one sitting.

    bash web/build.sh --ort
    python benches/web_ort.py --weights weights-fixtures/tiny.safetensors --batch 1 8

Per batch one Markdown row: ms per frame (median of the timed runs; the first run, which
compiles, apart), the ratio, and each one's largest pose difference from the CPU reference
(`thermalloc infer --backend cpu`) on the same frames. ORT gets the preprocessed input (§4
outside its graph); the engine raw frames (its preprocessing included). Needs the venv of
.ci/run (torch, selenium) and the release CLI (THERMALLOC_BIN)."""

import argparse
import functools
import http.server
import json
import os
import pathlib
import sys
import tempfile
import threading
import time

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from ort_webgpu import BIN, ROOT, engine, export, frames, load, poses_of, preprocess  # noqa: E402
from selenium import webdriver  # noqa: E402
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402

DIST = ROOT / "web" / "dist"


class Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


def page(driver, url, weights, onnx, paths, raw_input, runs, timeout_s):
    driver.get(url)
    driver.find_element(By.ID, "weights").send_keys(str(pathlib.Path(weights).resolve()))
    driver.find_element(By.ID, "onnx").send_keys(str(onnx))
    driver.find_element(By.ID, "frames").send_keys("\n".join(map(str, paths)))
    driver.find_element(By.ID, "input").send_keys(str(raw_input))
    runs_box = driver.find_element(By.ID, "runs")
    runs_box.clear()
    runs_box.send_keys(str(runs))
    driver.find_element(By.ID, "bench").click()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        result = driver.find_element(By.ID, "result").get_attribute("textContent")
        error = driver.find_element(By.ID, "error").get_attribute("textContent")
        if error:
            raise SystemExit(f"the bench page: {error}")
        if result:
            return json.loads(result)
        time.sleep(0.5)
    raise SystemExit(f"the bench page gave nothing in {timeout_s} s")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", required=True)
    p.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--timeout", type=float, default=3000, help="seconds per batch")
    a = p.parse_args()
    if not (DIST / "bench.html").is_file() or not (DIST / "ort").is_dir():
        raise SystemExit(f"{DIST} has no bench page: run `bash web/build.sh --ort` first")
    cfg = load(a.weights).cfg
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Quiet, directory=str(DIST)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}/bench.html"
    options = webdriver.ChromeOptions()
    for flag in ["--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--enable-unsafe-webgpu",
                 "--enable-features=Vulkan"]:
        options.add_argument(flag)
    options.binary_location = "/usr/bin/chromium"
    driver = webdriver.Chrome(options=options, service=Service("/usr/bin/chromedriver"))
    env = dict(os.environ, THERMALLOC_TUNE="off")
    print(f"{a.weights}: {cfg.input_width}×{cfg.input_height}, headless {driver.capabilities['browserVersion']}"
          " (Dawn, SwiftShader)")
    print("| config | batch | ORT Web ms/frame (first run) | thermalloc ms/frame (first run) | ratio "
          "| ORT max Δ | thermalloc max Δ |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = pathlib.Path(tmp)
            for batch in a.batch:
                raws, paths = frames(cfg, batch, tmp)
                reference = poses_of(engine(["infer", "--backend", "cpu", "--weights", a.weights, *paths], env))
                onnx = tmp / f"b{batch}.onnx"
                export(a.weights, str(onnx), batch)
                raw_input = tmp / f"b{batch}.f32"
                raw_input.write_bytes(torch.stack([preprocess(r, cfg) for r in raws]).numpy().astype("<f4").tobytes())
                r = page(driver, url, a.weights, onnx, paths, raw_input, a.runs, a.timeout)
                ours, theirs = r["thermalloc"], r["ort"]
                delta = lambda run: np.abs(np.array(run["poses"]) - reference).max()  # noqa: E731
                print(f"| {cfg.input_width}×{cfg.input_height} | {batch} | {theirs['medianMs']:.1f} "
                      f"({theirs['firstMs']:.1f}) | {ours['medianMs']:.1f} ({ours['firstMs']:.1f}) "
                      f"| {theirs['medianMs'] / ours['medianMs']:.2f}× | {delta(theirs):.1e} | {delta(ours):.1e} |",
                      flush=True)
    finally:
        driver.quit()
        server.shutdown()
    print(f"ORT Web {r['ort']['version']}; thermalloc {BIN}")


if __name__ == "__main__":
    main()
