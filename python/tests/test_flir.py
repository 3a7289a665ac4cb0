"""Real FLIR recordings against flirpy, the reference decoder: the frames of flirpy's own test
recordings (a Duo Pro R .fff and .seq, a T420 .fff) give flirpy's raw counts, so the engine
poses them as it poses 16-bit PNGs of flirpy's arrays. `.ci/run` downloads flirpy's source
distribution (the recordings are not committed) and points THERMALLOC_FLIRPY at it."""

import os
import pathlib
import sys

import numpy as np
import pytest
from PIL import Image

os.environ["THERMALLOC_TUNE"] = "off"

import thermalloc  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[2]
WEIGHTS = ROOT / "weights-fixtures" / "tiny.safetensors"
FLIRPY = os.environ.get("THERMALLOC_FLIRPY")

pytestmark = pytest.mark.skipif(
    FLIRPY is None,
    reason="set THERMALLOC_FLIRPY to an unpacked flirpy sdist "
    "(pip download --no-deps --no-binary :all: flirpy), as .ci/run does",
)


@pytest.fixture(scope="module")
def flirpy():
    sys.path.insert(0, str(pathlib.Path(FLIRPY) / "src"))
    from flirpy.io.fff import Fff
    from flirpy.io.seq import Seq

    return Fff, Seq


def data(name):
    return pathlib.Path(FLIRPY) / "test" / "test_data" / name


def png_of(array, path):
    assert array.dtype == np.uint16
    Image.fromarray(np.ascontiguousarray(array)).save(path)
    return str(path)


@pytest.mark.parametrize("name", ["frame_000000.fff", "frame_000000_le.fff"])
def test_a_real_fff_poses_as_a_png_of_flirpy_s_counts(flirpy, tmp_path, name):
    Fff, _ = flirpy
    counts = Fff(str(data(name))).get_image()
    engine = thermalloc.Engine(str(WEIGHTS))
    got = engine.infer_files([str(data(name))])
    want = engine.infer_files([png_of(counts, tmp_path / "flirpy.png")])
    assert got.shape == (1, 7)
    np.testing.assert_array_equal(got, want)


def test_a_real_seq_poses_each_frame_as_flirpy_decodes_it(flirpy, tmp_path):
    _, Seq = flirpy
    seq = Seq(str(data("test.seq")))
    assert len(seq) == 7
    pngs = [png_of(seq[i].get_image(), tmp_path / f"{i}.png") for i in range(len(seq))]
    engine = thermalloc.Engine(str(WEIGHTS))
    got = engine.infer_files([str(data("test.seq"))])
    want = engine.infer_files(pngs)
    assert got.shape == (7, 7)
    np.testing.assert_array_equal(got, want)
    # The frames differ: seven poses, not one repeated.
    assert len({tuple(p) for p in got}) > 1
