"""Real FLIR recordings against flirpy, the reference decoder: the frames of flirpy's own test
recordings (a Duo Pro R .fff and .seq, a T420 .fff) give flirpy's raw counts, so the engine
poses them as it poses 16-bit PNGs of flirpy's arrays. `.ci/run` downloads flirpy's source
distribution (the recordings are not committed) and points THERMALLOC_FLIRPY at it."""

import io
import os
import pathlib
import struct
import subprocess
import sys
import tarfile

import numpy as np
import pytest
from PIL import Image
import imagecodecs

os.environ["THERMALLOC_TUNE"] = "off"

import thermalloc  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[2]
WEIGHTS = ROOT / "weights-fixtures" / "tiny.safetensors"
FLIRPY_VERSION = "0.6.2"


def unpacked_flirpy() -> pathlib.Path:
    """flirpy's source distribution, which holds its real recordings: THERMALLOC_FLIRPY where
    it is set (.ci/run sets it), else downloaded once into the user's cache. Never a skip: a
    run that cannot read the recordings fails."""
    given = os.environ.get("THERMALLOC_FLIRPY")
    if given:
        return pathlib.Path(given)
    cache = pathlib.Path.home() / ".cache" / "thermalloc-flirpy"
    unpacked = cache / f"flirpy-{FLIRPY_VERSION}"
    if not (unpacked / "test" / "test_data" / "test.seq").is_file():
        cache.mkdir(parents=True, exist_ok=True)
        subprocess.run(
            [sys.executable, "-m", "pip", "download", "--quiet", "--no-deps", "--no-binary",
             ":all:", f"flirpy=={FLIRPY_VERSION}", "-d", str(cache)],
            check=True,
        )  # fmt: skip
        with tarfile.open(cache / f"flirpy-{FLIRPY_VERSION}.tar.gz") as archive:
            archive.extractall(cache, filter="data")
    return unpacked


FLIRPY = unpacked_flirpy()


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


# Radiometric JPEG and CSQ: no real one can be had here, so real frames of flirpy's recordings
# are rewritten as each: the FFF's raw-data record re-encoded (a PNG with FLIR's little-endian
# samples; a JPEG-LS stream by CharLS through imagecodecs), the other records kept as the
# camera wrote them. ExifTool (an independent reader of the container) and imagecodecs (the
# JPEG-LS reference) check the files; the engine's pixels must be flirpy's counts.

BIN = os.environ.get("THERMALLOC_BIN", str(ROOT / "target" / "release" / "thermalloc"))


def fff_layout(frame):
    """The byte order, the directory offset and count, and the raw record's directory entry."""
    for order in "<>":
        version, directory, count = struct.unpack_from(order + "III", frame, 0x14)
        if 100 <= version <= 199:
            break
    else:
        raise ValueError("no FFF version")
    for i in range(count):
        at = directory + 32 * i
        kind, subtype = struct.unpack_from(order + "HH", frame, at)
        if kind == 1:
            return order, at
    raise ValueError("no raw record")


def with_raw_image(frame, subtype, encode):
    """The FFF frame with its raw record's image re-encoded by `encode(counts)` (the raw
    header kept), appended after the frame and its directory entry pointed at it."""
    order, entry = fff_layout(frame)
    offset, length = struct.unpack_from(order + "II", frame, entry + 0x0C)
    raw = frame[offset : offset + length]
    raw_order = "<" if struct.unpack_from("<H", raw, 0)[0] == 2 else ">"
    width, height = struct.unpack_from(raw_order + "HH", raw, 2)
    pixel_order = "<" if struct.unpack_from(order + "H", frame, entry + 2)[0] == 2 else ">"
    counts = np.frombuffer(raw[32 : 32 + 2 * width * height], pixel_order + "u2")
    record = raw[:32] + encode(counts.reshape(height, width).astype(np.uint16))
    out = bytearray(frame)
    struct.pack_into(order + "H", out, entry + 2, subtype)
    struct.pack_into(order + "II", out, entry + 0x0C, len(out), len(record))
    return bytes(out) + record


def flir_png(counts):
    """A 16-bit PNG of the counts with each sample's bytes swapped, as FLIR stores it."""
    buffer = io.BytesIO()
    Image.fromarray(counts.byteswap()).save(buffer, format="PNG")
    return buffer.getvalue()


def radiometric_jpeg(fff, preview):
    """A JPEG of the 8-bit preview with the FFF in APP1 "FLIR" segments after its SOI."""
    buffer = io.BytesIO()
    Image.fromarray(preview).save(buffer, format="JPEG")
    jpeg = buffer.getvalue()
    size = 65_000
    parts = [fff[i : i + size] for i in range(0, len(fff), size)]
    segments = b""
    for i, part in enumerate(parts):
        body = b"FLIR\0\x01" + bytes([i, len(parts) - 1]) + part
        segments += b"\xff\xe1" + struct.pack(">H", 2 + len(body)) + body
    return jpeg[:2] + segments + jpeg[2:]


def exiftool(*args):
    out = subprocess.run(["exiftool", *map(str, args)], capture_output=True, check=True)
    return out.stdout


def frames_of(path, out):
    """What `thermalloc frames` reads: the listing, and each frame's counts."""
    listing = subprocess.run(
        [BIN, "frames", "--out", str(out), str(path)], capture_output=True, text=True
    )
    assert listing.returncode == 0, listing.stderr
    return listing.stdout, [np.array(Image.open(p)) for p in sorted(out.glob("*.png"))]


def test_a_radiometric_jpeg_gives_flirpy_s_counts(flirpy, tmp_path):
    Fff, _ = flirpy
    path = data("frame_000000.fff")
    counts = Fff(str(path)).get_image().astype(np.uint16)
    fff = with_raw_image(path.read_bytes(), 3, flir_png)
    jpeg = tmp_path / "IR_0001.jpg"
    jpeg.write_bytes(radiometric_jpeg(fff, (counts >> 8).astype(np.uint8)))
    # ExifTool reassembles the segments and finds the raw record's PNG, whose samples are
    # flirpy's counts once swapped back.
    assert exiftool("-s3", "-RawThermalImageType", jpeg).strip() == b"PNG"
    png = exiftool("-b", "-RawThermalImage", jpeg)
    np.testing.assert_array_equal(np.array(Image.open(io.BytesIO(png))).byteswap(), counts)
    _, got = frames_of(jpeg, tmp_path / "frames")
    assert len(got) == 1
    np.testing.assert_array_equal(got[0], counts)
    engine = thermalloc.Engine(str(WEIGHTS))
    np.testing.assert_array_equal(
        engine.infer_files([str(jpeg)]),
        engine.infer_files([png_of(counts, tmp_path / "flirpy.png")]),
    )


def test_a_jpeg_without_flir_segments_says_it_holds_no_radiometric_data(tmp_path):
    jpeg = tmp_path / "visible.jpg"
    Image.fromarray(np.zeros((8, 8), np.uint8)).save(jpeg)
    out = subprocess.run([BIN, "frames", str(jpeg)], capture_output=True, text=True)
    assert out.returncode != 0
    assert "holds no radiometric data (no FLIR APP1 segment)" in out.stderr, out.stderr


def test_a_csq_gives_each_frame_as_flirpy_and_charls_decode_it(flirpy, tmp_path):
    _, Seq = flirpy
    seq_path = data("test.seq")
    seq = Seq(str(seq_path))
    want = [seq[i].get_image().astype(np.uint16) for i in range(len(seq))]
    frames = []
    start = 0
    raw = seq_path.read_bytes()
    for _ in want:
        nxt = raw.find(b"FFF\0", start + 4)
        frames.append(raw[start : nxt if nxt > 0 else len(raw)])
        start = nxt
    # JPEG-LS raw records, and bytes between the frames as a camera's CSQ has them.
    rewritten = [with_raw_image(f, 4, imagecodecs.jpegls_encode) for f in frames]
    path = tmp_path / "rec.csq"
    path.write_bytes(b"".join(f + b"\0" * 16 for f in rewritten))
    # The reference: CharLS decoding each frame's stream where its directory says it is.
    for f, w in zip(rewritten, want, strict=True):
        order, entry = fff_layout(f)
        offset, length = struct.unpack_from(order + "II", f, entry + 0x0C)
        np.testing.assert_array_equal(imagecodecs.jpegls_decode(f[offset + 32 : offset + length]), w)
    listing, got = frames_of(path, tmp_path / "frames")
    assert listing.splitlines()[1].startswith(f"0,{path}#0,640,512,16,")
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    engine = thermalloc.Engine(str(WEIGHTS))
    pngs = [png_of(w, tmp_path / f"{i}.png") for i, w in enumerate(want)]
    np.testing.assert_array_equal(engine.infer_files([str(path)]), engine.infer_files(pngs))


def test_stream_replays_a_csq_as_infer_poses_it(flirpy, tmp_path):
    seq = data("test.seq").read_bytes()
    first = seq[: seq.find(b"FFF\0", 4)]
    path = tmp_path / "two.csq"
    path.write_bytes(2 * with_raw_image(first, 4, imagecodecs.jpegls_encode))
    env = dict(os.environ, THERMALLOC_TUNE="off")
    out = subprocess.run([BIN, "stream", "--weights", str(WEIGHTS), "--input", str(path)],
                         capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    streamed = np.array([[float(v) for v in l.split(",")[1:]] for l in out.stdout.splitlines()[1:]])
    infer = subprocess.run([BIN, "infer", "--weights", str(WEIGHTS), str(path)],
                           capture_output=True, text=True, env=env)
    assert infer.returncode == 0, infer.stderr
    want = np.array([[float(v) for v in l.split(",")[1:]] for l in infer.stdout.splitlines()[1:]])
    assert streamed.shape == want.shape == (2, 7)
    np.testing.assert_allclose(streamed, want, rtol=1e-5, atol=1e-6)
