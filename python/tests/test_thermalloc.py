"""The Python package against the command line: the same poses for the bundled frames, every
input form, every error path, and threads."""

import collections.abc
import os
import pathlib
import subprocess
import threading
import time

import numpy as np
import pytest
from PIL import Image

# Poses are compared number for number with the command line's: both take the fixed variant
# policy, not whatever the timing cache holds when each starts.
os.environ["THERMALLOC_TUNE"] = "off"

import thermalloc  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "weights-fixtures"
WEIGHTS = FIXTURES / "tiny.safetensors"
FRAMES = sorted((FIXTURES / "frames").glob("*.png"))
BIN = os.environ.get("THERMALLOC_BIN", str(ROOT / "target" / "release" / "thermalloc"))


def cli_poses(backend="gpu"):
    out = subprocess.run(
        [BIN, "infer", "--backend", backend, "--weights", str(WEIGHTS), *map(str, FRAMES)],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    lines = out.splitlines()
    assert lines[0] == "frame,x,y,z,qw,qx,qy,qz"
    return np.array([[float(v) for v in l.split(",")[1:]] for l in lines[1:]], dtype=np.float32)


def pixels(path):
    """A PNG's pixels as numpy, at its own bit depth."""
    img = Image.open(path)
    a = np.array(img)
    return a.astype(np.uint16) if img.mode.startswith("I") else a.astype(np.uint8)


@pytest.fixture(scope="module")
def engine():
    return thermalloc.Engine(str(WEIGHTS), backend="gpu", adapter=None, max_batch=8)


@pytest.fixture(scope="module")
def want():
    return cli_poses()


def test_paths_give_the_cli_poses(engine, want):
    got = engine.infer([str(p) for p in FRAMES])
    assert got.dtype == np.float32 and got.shape == (len(FRAMES), 7)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(engine.infer(FRAMES), want)  # pathlib paths
    np.testing.assert_array_equal(engine.infer_files([str(p) for p in FRAMES]), want)


class Frames(collections.abc.Sequence):
    """A Sequence that is neither a list nor a tuple."""

    def __init__(self, items):
        self.items = items

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def test_any_sequence_of_paths_or_arrays_is_frames(engine, want):
    np.testing.assert_array_equal(engine.infer(tuple(str(p) for p in FRAMES)), want)
    np.testing.assert_array_equal(engine.infer(Frames(FRAMES)), want)
    arrays = [pixels(p) for p in FRAMES]
    np.testing.assert_array_equal(engine.infer(tuple(arrays)), want)
    np.testing.assert_array_equal(engine.infer(Frames(arrays)), want)


def test_arrays_give_the_cli_poses(engine, want):
    arrays = [pixels(p) for p in FRAMES]
    assert {a.dtype for a in arrays} == {np.dtype(np.uint8), np.dtype(np.uint16)}
    np.testing.assert_array_equal(engine.infer(arrays), want)
    for i, a in enumerate(arrays):
        np.testing.assert_array_equal(engine.infer(a), want[i : i + 1])


def test_a_stack_and_a_strided_view_are_frames_too(engine):
    rng = np.random.default_rng(1)
    stack = rng.integers(4000, 12000, size=(3, 64, 96), dtype=np.uint16)
    one_by_one = np.concatenate([engine.infer(f) for f in stack])
    np.testing.assert_array_equal(engine.infer(stack), one_by_one)
    big = rng.integers(0, 255, size=(128, 192), dtype=np.uint8)
    view = big[::2, ::2]
    assert not view.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(engine.infer(view), engine.infer(np.ascontiguousarray(view)))
    transposed = np.ascontiguousarray(big[:96, :64]).T
    np.testing.assert_array_equal(
        engine.infer(transposed), engine.infer(np.ascontiguousarray(transposed))
    )


def test_f16_storage_is_close_to_f32(want):
    # f16 storage really runs (the poses move) and stays close on this small random model; the
    # contract's 5e-3 at the default config is tests/fidelity.rs's.
    half = thermalloc.Engine(str(WEIGHTS), precision="f16")
    got = half.infer([str(f) for f in FRAMES])
    assert 0 < np.abs(got[:, 3:] - want[:, 3:]).max() < 2e-2
    with pytest.raises(ValueError, match="precision"):
        thermalloc.Engine(str(WEIGHTS), precision="f64")


def test_the_cpu_backend_agrees(want):
    cpu = thermalloc.Engine(str(WEIGHTS), backend="cpu")
    assert "CPU" in cpu.device
    got = cpu.infer([str(p) for p in FRAMES])
    np.testing.assert_array_equal(got, cli_poses("cpu"))
    np.testing.assert_allclose(got, want, atol=1e-4)


def test_device_config_info_and_version(engine):
    # The adapter the command line's `info` opens: the same name, not merely a non-empty one.
    info_text = subprocess.run(
        [BIN, "info", "--weights", str(WEIGHTS)], check=True, capture_output=True, text=True
    ).stdout
    adapter = [l for l in info_text.splitlines() if l.startswith("adapter: ")]
    assert adapter == [f"adapter: {engine.device}"], (adapter, engine.device)
    c = engine.config
    assert (c["input_height"], c["input_width"], c["dim"], c["depth"]) == (64, 96, 32, 2)
    assert c["contrast"] == pytest.approx(1.2)
    info = engine.info()
    assert info["tokens"] == 6 and info["grid"] == [2, 3]
    assert info["parameters"]["total"] == 4066867
    assert info["flops_per_frame"] == 95972192
    assert info["backbone_naming"] == "torchvision"
    version = subprocess.run([BIN, "--version"], capture_output=True, text=True).stdout
    assert version.split()[-1] == thermalloc.__version__


@pytest.mark.parametrize(
    "frames, error, words",
    [
        (np.zeros((64, 96), np.float32), TypeError, ["float32", "uint8 or uint16"]),
        (np.zeros(10, np.uint8), ValueError, ["(10,)", "(H, W) or (N, H, W)"]),
        (np.zeros((2, 2, 2, 2), np.uint16), ValueError, ["(2, 2, 2, 2)"]),
        (np.zeros((0, 5), np.uint8), ValueError, ["at least 1"]),
        ([], ValueError, ["empty sequence"]),
        ([np.zeros((4, 4), np.uint8), "x"], TypeError, ["frames[1]", "str"]),
        (42, TypeError, ["int", "sequence of PNG/TIFF paths"]),
        ({"a": 1}, TypeError, ["dict"]),
        (str(WEIGHTS), TypeError, ["str", "sequence of PNG/TIFF paths"]),
    ],
)
def test_bad_frames_name_what_was_given(engine, frames, error, words):
    with pytest.raises(error) as e:
        engine.infer(frames)
    for w in words:
        assert w in str(e.value), str(e.value)


def test_engine_errors_are_thermalloc_errors(engine, tmp_path):
    assert issubclass(thermalloc.ThermallocError, RuntimeError)
    with pytest.raises(thermalloc.ThermallocError, match="no-such.png"):
        engine.infer([str(tmp_path / "no-such.png")])
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(thermalloc.ThermallocError, match="bad.png"):
        engine.infer_files([str(bad)])
    with pytest.raises(ValueError, match="empty list of paths"):
        engine.infer_files([])
    with pytest.raises(thermalloc.ThermallocError, match="missing.safetensors"):
        thermalloc.Engine(str(tmp_path / "missing.safetensors"))
    with pytest.raises(ValueError, match='"tpu"'):
        thermalloc.Engine(str(WEIGHTS), backend="tpu")
    with pytest.raises(ValueError, match="max_batch 0"):
        thermalloc.Engine(str(WEIGHTS), max_batch=0)
    with pytest.raises(thermalloc.ThermallocError, match="no-such-adapter"):
        thermalloc.Engine(str(WEIGHTS), adapter="no-such-adapter")


def test_the_gil_is_released_while_the_engine_works():
    cpu = thermalloc.Engine(str(WEIGHTS), backend="cpu")
    frames = [pixels(p) for p in FRAMES] * 2
    ticks = []
    done = threading.Event()

    def count():
        while not done.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0.001)

    counter = threading.Thread(target=count)
    start = time.perf_counter()
    counter.start()
    cpu.infer(frames)
    elapsed = time.perf_counter() - start
    done.set()
    counter.join()
    # A held GIL would freeze the counter for the whole call.
    assert elapsed > 0.05 and len(ticks) > 10, (elapsed, len(ticks))


def test_threads_with_their_own_engines_and_one_shared_engine(want):
    results = {}

    def own(i):
        e = thermalloc.Engine(str(WEIGHTS))
        results[("own", i)] = e.infer([str(p) for p in FRAMES])

    shared = thermalloc.Engine(str(WEIGHTS))

    def share(i):
        results[("shared", i)] = shared.infer([str(p) for p in FRAMES])

    threads = [threading.Thread(target=own, args=(i,)) for i in range(2)]
    threads += [threading.Thread(target=share, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 5
    for got in results.values():
        np.testing.assert_array_equal(got, want)


def test_a_stream_yields_each_frame_s_pose_in_order_as_the_cli_does(engine, want):
    arrays = [pixels(p) for p in FRAMES]

    def camera():
        for a in arrays * 3:
            yield a

    got = list(engine.stream(camera(), max_batch=3))
    assert [i for i, _ in got] == list(range(3 * len(FRAMES)))
    poses = np.stack([p for _, p in got])
    assert poses.dtype == np.float32 and poses.shape == (3 * len(FRAMES), 7)
    np.testing.assert_allclose(poses, np.concatenate([want] * 3), rtol=1e-5, atol=1e-6)
    # The exhausted stream gave the engine back.
    np.testing.assert_array_equal(engine.infer([str(p) for p in FRAMES]), want)


def test_the_engine_is_the_stream_s_until_it_ends(engine, want):
    stream = engine.stream(iter([pixels(FRAMES[0]), str(FRAMES[1])]))
    with pytest.raises(thermalloc.ThermallocError, match="running a stream"):
        engine.infer(pixels(FRAMES[0]))
    assert [i for i, _ in stream] == [0, 1]
    np.testing.assert_array_equal(engine.infer([str(FRAMES[0])]), want[:1])
    bad = engine.stream(iter([pixels(FRAMES[0]), 42]))
    with pytest.raises(TypeError, match="stream item of type int"):
        list(bad)
    bad.close()
    np.testing.assert_array_equal(engine.infer([str(FRAMES[0])]), want[:1])


def test_filtered_poses_equal_the_cli_s(engine):
    out = subprocess.run(
        [BIN, "infer", "--filter", "--weights", str(WEIGHTS), *map(str, FRAMES)],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    cli = np.array([[float(v) for v in l.split(",")[1:]] for l in out.splitlines()[1:]])
    got = engine.infer([str(p) for p in FRAMES], filter=True)
    np.testing.assert_allclose(got, cli, rtol=1e-6, atol=1e-6)
    # The filter changed something: the frames are of unrelated scenes.
    assert not np.allclose(got, engine.infer([str(p) for p in FRAMES]))
    # The filter over poses already computed is the same filter.
    np.testing.assert_array_equal(engine.filter(engine.infer([str(p) for p in FRAMES])), got)


def test_the_filter_of_given_poses_checks_them(engine):
    poses = engine.infer([str(p) for p in FRAMES])
    # A gap in the frame numbers is a longer prediction: not the same as no gap.
    assert not np.allclose(engine.filter(poses, [0, 1, 2, 30]), engine.filter(poses))
    with pytest.raises(ValueError, match=r"shape \(4, 6\)"):
        engine.filter(np.ascontiguousarray(poses[:, :6]))
    with pytest.raises(ValueError, match="3 frame numbers for 4 poses"):
        engine.filter(poses, [0, 1, 2])
    with pytest.raises(ValueError, match=r"frames\[2\] = 1 follows 1"):
        engine.filter(poses, [0, 1, 1, 2])


def test_decode_and_load_give_the_file_s_pixels():
    for path in FRAMES:
        want = pixels(path)
        for got in (thermalloc.load(str(path)), thermalloc.decode(path.read_bytes())):
            assert got.dtype == want.dtype and got.shape == want.shape
            np.testing.assert_array_equal(got, want)
    with pytest.raises(thermalloc.ThermallocError, match="camera-7.*cannot decode"):
        thermalloc.decode(b"\x89PNG\r\n\x1a\n truncated", name="camera-7")
    assert thermalloc.frame_paths([str(FIXTURES / "frames")]) == [str(p) for p in FRAMES]


def test_an_adapter_index_opens_the_listed_adapter():
    listed = thermalloc.adapters()
    assert [a["index"] for a in listed] == list(range(len(listed)))
    assert listed, "no adapter listed"
    for a in listed:
        engine = thermalloc.Engine(str(WEIGHTS), adapter_index=a["index"])
        assert engine.device.startswith(a["name"]) and engine.capacity == 8
    with pytest.raises(thermalloc.ThermallocError, match=f"adapter index {len(listed)} is past"):
        thermalloc.Engine(str(WEIGHTS), adapter_index=len(listed))
    with pytest.raises(thermalloc.ThermallocError, match="both an adapter name"):
        thermalloc.Engine(str(WEIGHTS), adapter=listed[0]["name"], adapter_index=0)
