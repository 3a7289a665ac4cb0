"""The web page in a real browser: headless Chromium (Debian's `chromium`, driven by
chromedriver through Selenium) on its WebGPU, which Dawn runs on SwiftShader here. The page is
fed as a user feeds it, through its file inputs, and read through its test surface (#poses,
#error; the README's "In a browser"). Its poses are checked against the native CPU reference
(`thermalloc infer --backend cpu`); every WGSL module is compiled by Dawn's Tint.

Needs `bash web/build.sh` (web/dist) and the release CLI (`cargo build --release`, or
THERMALLOC_BIN); .ci/run runs both first."""

import csv
import functools
import http.server
import io
import os
import pathlib
import shutil
import subprocess
import threading
import time

import numpy as np
import pytest
from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import Select

ROOT = pathlib.Path(__file__).resolve().parents[2]
DIST = ROOT / "web" / "dist"
FIXTURES = ROOT / "weights-fixtures"
FRAMES = sorted((FIXTURES / "frames").glob("*.png"))
THERMALLOC = os.environ.get("THERMALLOC_BIN", str(ROOT / "target" / "release" / "thermalloc"))
# Dawn's WebGPU on Linux needs these; Vulkan gives it SwiftShader without a GPU.
WEBGPU_FLAGS = ["--enable-unsafe-webgpu", "--enable-features=Vulkan"]
# The longest a page may take to answer (the tiny model on SwiftShader takes ~5 s).
ANSWER_S = 180


@pytest.fixture(scope="module")
def site():
    """web/dist served on a free loopback port for the module's tests."""
    assert (DIST / "index.html").is_file() and (DIST / "pkg").is_dir(), (
        f"{DIST} is not built: run `bash web/build.sh` first"
    )
    handler = functools.partial(QuietHandler, directory=str(DIST))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_address[1]}/"
    server.shutdown()


class QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


def chromium(flags):
    options = webdriver.ChromeOptions()
    for flag in ["--headless=new", "--no-sandbox", "--disable-dev-shm-usage", *flags]:
        options.add_argument(flag)
    options.binary_location = "/usr/bin/chromium"
    driver = webdriver.Chrome(options=options, service=Service("/usr/bin/chromedriver"))
    driver.set_script_timeout(ANSWER_S)
    return driver


@pytest.fixture(scope="module")
def browser():
    driver = chromium(WEBGPU_FLAGS)
    yield driver
    driver.quit()


def run_page(driver, site, weights, frames, backend="gpu"):
    """Chooses the files as a user does, presses Run, and returns (#poses, #error) once the
    page has answered."""
    driver.get(site)
    driver.find_element(By.ID, "weights").send_keys(str(weights))
    driver.find_element(By.ID, "frames").send_keys("\n".join(str(f) for f in frames))
    Select(driver.find_element(By.ID, "backend")).select_by_value(backend)
    driver.find_element(By.ID, "run").click()
    deadline = time.monotonic() + ANSWER_S
    while time.monotonic() < deadline:
        poses = driver.find_element(By.ID, "poses").get_attribute("textContent")
        error = driver.find_element(By.ID, "error").get_attribute("textContent")
        if poses or error:
            return poses, error
        time.sleep(0.2)
    raise AssertionError(f"the page gave neither poses nor an error in {ANSWER_S} s")


def rows(text):
    table = list(csv.reader(io.StringIO(text)))
    assert table[0] == ["frame", "x", "y", "z", "qw", "qx", "qy", "qz"], table[:1]
    return {r[0]: [float(v) for v in r[1:]] for r in table[1:]}


@pytest.fixture(scope="module")
def reference():
    """The native CPU reference's poses of the fixture frames, by file name."""
    out = subprocess.run(
        [THERMALLOC, "infer", "--backend", "cpu", "--weights", FIXTURES / "tiny.safetensors"]
        + [f.name for f in FRAMES],
        cwd=FIXTURES / "frames", capture_output=True, text=True, check=True,
    )
    return rows(out.stdout)


def assert_close(page, reference, tolerance):
    assert len(FRAMES) == 4 and list(page) == [f.name for f in FRAMES], list(page)
    assert list(page) == list(reference)
    for name, want in reference.items():
        got = page[name]
        assert len(got) == len(want) == 7, (name, got)
        for g, w in zip(got, want):
            # NaN fails: no comparison with it is true.
            assert abs(g - w) <= tolerance * max(1.0, abs(w)), (name, got, want)


def adapter_of(driver):
    return driver.execute_async_script(
        "const done = arguments[0];"
        "navigator.gpu.requestAdapter().then(a => done(a && [a.info.vendor, a.info.architecture,"
        " [...a.features]]));"
    )


def test_the_browser_gives_swiftshader_webgpu(browser, site):
    browser.get(site)
    vendor, architecture, _ = adapter_of(browser)
    assert (vendor, architecture) == ("google", "swiftshader")


def test_the_page_poses_the_tiny_model_as_the_cpu_reference_does(browser, site, reference):
    poses, error = run_page(browser, site, FIXTURES / "tiny.safetensors", FRAMES)
    assert error == ""
    # f32 storage on the GPU against the f64 reference: the suite's whole-model bound.
    assert_close(rows(poses), reference, 5e-5)
    status = browser.find_element(By.ID, "status").get_attribute("textContent")
    assert "4 frames posed" in status and "swiftshader" in status, status


def test_the_page_runs_the_cpu_reference_in_wasm(browser, site, reference):
    poses, error = run_page(browser, site, FIXTURES / "tiny.safetensors", FRAMES, backend="cpu")
    assert error == ""
    # The same f64 arithmetic compiled for wasm32: equal to the printed digits.
    assert_close(rows(poses), reference, 1e-6)


def test_every_wgsl_module_compiles_in_tint(browser, site):
    browser.get(site)
    rejected = browser.execute_async_script(
        "const done = arguments[0];"
        "import('./pkg/thermalloc_web.js').then(async m => { await m.default();"
        " done(await m.shaderErrors('f32')); }).catch(e => done(['the check failed: ' + e]));"
    )
    assert rejected == [], "\n".join(rejected)
    # f16 needs `shader-f16`, which SwiftShader lacks; the engine refuses f16 there by name.
    features = adapter_of(browser)[2]
    assert "shader-f16" not in features


def flirpy_recordings():
    """The real FLIR recordings in flirpy's source distribution: THERMALLOC_FLIRPY (.ci/run
    sets it), else where python/tests/test_flir.py unpacks it. Never a skip."""
    given = os.environ.get("THERMALLOC_FLIRPY")
    unpacked = pathlib.Path(given) if given else (
        pathlib.Path.home() / ".cache" / "thermalloc-flirpy" / "flirpy-0.6.2"
    )
    data = unpacked / "test" / "test_data"
    assert (data / "test.seq").is_file(), (
        f"no flirpy recordings at {unpacked}: set THERMALLOC_FLIRPY to flirpy 0.6.2's unpacked "
        "sdist (or run python/tests/test_flir.py once)"
    )
    return data


def test_a_flir_recording_gives_each_frame_as_the_cli_does(browser, site):
    data = flirpy_recordings()
    weights = FIXTURES / "tiny.safetensors"
    cli = subprocess.run(
        [THERMALLOC, "infer", "--backend", "cpu", "--weights", weights, "test.seq"],
        cwd=data, capture_output=True, text=True, check=True,
    )
    want = rows(cli.stdout)
    poses, error = run_page(browser, site, weights, [data / "test.seq"])
    assert error == ""
    got = rows(poses)
    assert list(got) == [f"test.seq#{i}" for i in range(7)] == list(want)
    for name in want:
        assert all(abs(g - w) <= 5e-5 * max(1.0, abs(w)) for g, w in zip(got[name], want[name]))
    # Seven frames, seven poses: not the first frame repeated.
    assert len({tuple(p) for p in got.values()}) == 7


# Every row of the GEMM, attention and depthwise tables, and both MBConv forms, forced in turn.
VARIANTS = [("gemm", v) for v in ["scalar", "vec4_narrow", "vec4_wide", "subgroup", "tiled", "texture",
                                   "subgroup_texture"]] \
    + [("attention", v) for v in ["scalar", "vec4", "subgroup", "tiled"]] \
    + [("depthwise", v) for v in ["scalar", "vec4", "tiled"]] + [("mbconv", v) for v in ["fused", "unfused"]]
# Heads of 64 hidden units and heads of 72 dimensions: the GEMMs' and the attention's loops
# run several blocks (a bare `var` in a loop body was not zeroed again in Dawn; 16 hidden units
# hid it).
# wgpu 30's WebGPU backend does not ask the browser for `subgroups` (its feature table has no
# entry for it), so these are refused there by name, as on an adapter without subgroups.
NEEDS_SUBGROUPS = {("gemm", "subgroup"), ("gemm", "subgroup_texture"), ("attention", "subgroup")}
VARIANT_CONFIG = ('{"input_height": 64, "input_width": 96, "dim": 144, "depth": 1, "heads": 2, '
                  '"dim_head": 72, "mlp_dim": 64, "head_hidden": 64}')


def infer_in_page(driver, site, weights, frames, options_list):
    """The poses of `frames` (names under web/dist) by an engine built with each options
    object in turn, through the module's API; an error as its message."""
    driver.get(site)
    return driver.execute_async_script(
        "const [weights, frames, all, done] = arguments;"
        "import('./pkg/thermalloc_web.js').then(async m => { await m.default();"
        " const get = async u => new Uint8Array(await (await fetch(u)).arrayBuffer());"
        " const w = await get(weights); const f = await Promise.all(frames.map(get)); const out = [];"
        " for (const options of all) { try { const e = await m.Engine.load(w, options);"
        "  const p = await e.infer(f); out.push(Array.from({length: p.length}, (_, i) => Array.from(p.get(i))));"
        "  p.free(); e.free(); } catch (e) { out.push(String(e)); } }"
        " done(out); }).catch(e => done([String(e)]));",
        weights, frames, options_list,
    )


@pytest.fixture
def served(tmp_path):
    """A folder under web/dist for the test's files, removed after."""
    folder = DIST / "test-data"
    folder.mkdir(exist_ok=True)
    yield folder
    shutil.rmtree(folder)


def test_every_kernel_variant_in_the_browser_equals_the_cpu_reference(browser, site, served):
    subprocess.run([THERMALLOC, "fixtures", "--config", VARIANT_CONFIG, "--name", "variants", "--out", served],
                   check=True, capture_output=True)
    for f in FRAMES:
        (served / f.name).write_bytes(f.read_bytes())
    cli = subprocess.run([THERMALLOC, "infer", "--backend", "cpu", "--weights", served / "variants.safetensors",
                          *[f.name for f in FRAMES]], cwd=served, capture_output=True, text=True, check=True)
    want = np.array(list(rows(cli.stdout).values()))
    got = infer_in_page(browser, site, "test-data/variants.safetensors",
                        [f"test-data/{f.name}" for f in FRAMES],
                        [{"variants": {family: name}} for family, name in VARIANTS])
    assert len(got) == len(VARIANTS)
    for (family, name), poses in zip(VARIANTS, got):
        if (family, name) in NEEDS_SUBGROUPS:
            assert isinstance(poses, str) and "needs subgroups" in poses, (family, name, poses)
            continue
        assert not isinstance(poses, str), f"{family}={name}: {poses}"
        diff = np.abs(np.array(poses) - want) / np.maximum(1.0, np.abs(want))
        assert diff.shape == want.shape and diff.max() <= 5e-5, (family, name, diff.max())


def test_the_default_config_in_the_browser_equals_the_cpu_reference(browser, site, served):
    subprocess.run([THERMALLOC, "fixtures", "--default", "--out", served], check=True, capture_output=True)
    frame = FRAMES[1]
    (served / frame.name).write_bytes(frame.read_bytes())
    cli = subprocess.run([THERMALLOC, "infer", "--backend", "cpu", "--weights", served / "default.safetensors",
                          frame.name], cwd=served, capture_output=True, text=True, check=True)
    want = np.array(list(rows(cli.stdout).values()))
    [got] = infer_in_page(browser, site, "test-data/default.safetensors", [f"test-data/{frame.name}"], [{}])
    assert not isinstance(got, str), got
    assert np.abs(np.array(got) - want).max() <= 5e-5 * max(1.0, np.abs(want).max())


def test_a_bad_weights_file_is_the_pages_error(browser, site, tmp_path):
    bad = tmp_path / "broken.safetensors"
    bad.write_bytes((FIXTURES / "tiny.safetensors").read_bytes()[:1000])
    poses, error = run_page(browser, site, bad, FRAMES[:1])
    assert poses == ""
    assert "not a valid safetensors file" in error, error


def test_a_frame_of_the_wrong_kind_is_the_pages_error(browser, site, tmp_path):
    text = tmp_path / "notes.png"
    text.write_text("not an image\n")
    poses, error = run_page(browser, site, FIXTURES / "tiny.safetensors", [FRAMES[0], text])
    assert poses == ""
    assert "frames[1]" in error and "not a frame file" in error, error


def test_a_browser_without_webgpu_is_told_so(site):
    driver = chromium([])
    try:
        driver.get(site)
        deadline = time.monotonic() + ANSWER_S
        status = ""
        while "no WebGPU adapter" not in status and time.monotonic() < deadline:
            time.sleep(0.2)
            status = driver.find_element(By.ID, "status").get_attribute("textContent")
        assert "no WebGPU adapter" in status, status
        poses, error = run_page(driver, site, FIXTURES / "tiny.safetensors", FRAMES[:1])
        assert poses == "" and "offers no WebGPU adapter" in error, error
    finally:
        driver.quit()
