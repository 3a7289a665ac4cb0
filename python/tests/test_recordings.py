"""Recordings as the field's tools write them, read by `thermalloc frames` and `infer`: MCAP of
the ROS 1 profile (Foxglove's mcap-ros1-support) and of the ROS 2 profile (mcap-ros2-support),
rosbag2 bags compressed per message and per file and split over files in a subfolder (rosbags),
image_transport's compressedDepth, and the errors that say what a file is. Each frame's pixels
are the ones written; poses are those of the same pixels as PNG."""

import io
import os
import pathlib
import shutil
import struct
import subprocess

import numpy as np
import pytest
import yaml
from mcap.writer import Writer as McapWriter
from mcap_ros1._vendor.genpy.dynamic import generate_dynamic
from mcap_ros1._vendor.genpy.rostime import Time as Ros1Time
from mcap_ros1.writer import Writer as Ros1McapWriter
from mcap_ros2.writer import Writer as Ros2McapWriter
from PIL import Image
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

ROOT = pathlib.Path(__file__).resolve().parents[2]
WEIGHTS = ROOT / "weights-fixtures" / "tiny.safetensors"
BIN = os.environ.get("THERMALLOC_BIN", str(ROOT / "target" / "release" / "thermalloc"))
ENV = dict(os.environ, THERMALLOC_TUNE="off")
ROS2 = get_typestore(Stores.ROS2_HUMBLE)
ROS1 = get_typestore(Stores.ROS1_NOETIC)
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
T0 = 1_700_000_000
TOPIC = "/thermal/image"

ROS1_IMAGE = """Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data
================================================================================
MSG: std_msgs/Header
uint32 seq
time stamp
string frame_id
"""

ROS2_IMAGE = """std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


def run(*args, check=True):
    out = subprocess.run([BIN, *map(str, args)], capture_output=True, text=True, env=ENV)
    if check:
        assert out.returncode == 0, out.stderr
    return out


def frames_of(path, out, *flags):
    """The listing and each frame's pixels, as `thermalloc frames --out` writes them."""
    listing = run("frames", "--out", out, *flags, path).stdout.splitlines()
    assert listing[0] == "index,frame,width,height,bits,stamp"
    return listing[1:], [np.array(Image.open(p)) for p in sorted(pathlib.Path(out).glob("*.png"))]


def poses(*inputs):
    lines = run("infer", "--weights", WEIGHTS, *inputs).stdout.splitlines()[1:]
    return np.array([[float(v) for v in l.split(",")[1:]] for l in lines])


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(33)
    return [rng.integers(0, 1 << 14, (24, 40), dtype=np.uint16) for _ in range(4)]


@pytest.fixture(scope="module")
def pngs(frames, tmp_path_factory):
    d = tmp_path_factory.mktemp("pngs")
    paths = []
    for i, f in enumerate(frames):
        Image.fromarray(f).save(d / f"{i}.png")
        paths.append(d / f"{i}.png")
    return paths


def assert_frames(path, frames, tmp_path, *flags):
    listing, got = frames_of(path, tmp_path / f"out-{len(list(tmp_path.iterdir()))}", *flags)
    assert len(listing) == len(frames) and len(got) == len(frames), listing
    for i, (g, f) in enumerate(zip(got, frames, strict=True)):
        np.testing.assert_array_equal(g, f, err_msg=f"{path} frame {i}")
        assert listing[i].split(",")[-1] == f"{T0 + i}.250000000", listing[i]


def ros2_image(i, f, store=ROS2):
    t = store.types
    header = t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=T0 + i, nanosec=250_000_000), frame_id="thermal"
    )
    return t[IMAGE](header=header, height=f.shape[0], width=f.shape[1], encoding="mono16",
                    is_bigendian=0, step=2 * f.shape[1], data=f.astype("<u2").view(np.uint8).reshape(-1))


def rosbags2(path, frames, storage=StoragePlugin.MCAP, mode=None, messages=None):
    w = Writer2(path, version=9, storage_plugin=storage)
    if mode is not None:
        w.set_compression(mode, CompressionFormat.ZSTD)
    messages = messages or [(IMAGE, ros2_image(i, f)) for i, f in enumerate(frames)]
    with w:
        conn = None
        for i, (kind, m) in enumerate(messages):
            conn = conn or w.add_connection(TOPIC, kind, typestore=ROS2)
            w.write(conn, (T0 + i) * 10**9, ROS2.serialize_cdr(m, kind))
    return path


def test_mcap_of_the_ros1_profile_reads_as_its_frames(frames, pngs, tmp_path):
    classes = generate_dynamic("sensor_msgs/Image", ROS1_IMAGE)
    Image1, Header1 = classes["sensor_msgs/Image"], classes["std_msgs/Header"]
    path = tmp_path / "ros1.mcap"
    with open(path, "wb") as f:
        w = Ros1McapWriter(f)
        for i, px in enumerate(frames):
            h = Header1(seq=i, stamp=Ros1Time(T0 + i, 250_000_000), frame_id="thermal")
            m = Image1(header=h, height=px.shape[0], width=px.shape[1], encoding="16UC1",
                       is_bigendian=0, step=2 * px.shape[1], data=px.astype("<u2").tobytes())
            w.write_message(TOPIC, m, log_time=(T0 + i) * 10**9)
        w.finish()
    assert_frames(path, frames, tmp_path)
    np.testing.assert_array_equal(poses(path), poses(*pngs))
    listing = run("frames", path, "--image-topic", TOPIC).stdout
    assert f"{path}#3" in listing


def test_mcap_of_the_ros2_profile_from_mcap_ros2_support_reads_as_its_frames(frames, tmp_path):
    path = tmp_path / "ros2.mcap"
    with open(path, "wb") as f:
        w = Ros2McapWriter(f)
        schema = w.register_msgdef("sensor_msgs/msg/Image", ROS2_IMAGE)
        for i, px in enumerate(frames):
            msg = {"header": {"stamp": {"sec": T0 + i, "nanosec": 250_000_000}, "frame_id": "t"},
                   "height": px.shape[0], "width": px.shape[1], "encoding": "mono16",
                   "is_bigendian": 0, "step": 2 * px.shape[1],
                   "data": px.astype("<u2").tobytes()}
            w.write_message(TOPIC, schema, msg, log_time=(T0 + i) * 10**9)
        w.finish()
    assert_frames(path, frames, tmp_path)


def test_a_channel_of_another_encoding_is_listed_and_refused_by_name(frames, tmp_path):
    path = tmp_path / "json.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start(profile="", library="test")
        schema = w.register_schema("sensor_msgs/Image", "jsonschema", b"{}")
        channel = w.register_channel("/json/image", "json", schema)
        w.add_message(channel, log_time=0, data=b"{}", publish_time=0)
        w.finish()
    err = run("frames", path, check=False).stderr
    assert "/json/image (sensor_msgs/Image, encoded as json: not read)" in err, err
    err = run("frames", path, "--image-topic", "/json/image", check=False).stderr
    assert 'topic /json/image (sensor_msgs/Image) is encoded as "json"' in err, err


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
@pytest.mark.parametrize("mode", [CompressionMode.MESSAGE, CompressionMode.FILE])
def test_rosbag2_compressed_bags_read_as_their_frames(frames, pngs, tmp_path, storage, mode):
    bag = rosbags2(tmp_path / "bag", frames, storage, mode)
    files = sorted(p.name for p in bag.iterdir())
    if mode == CompressionMode.FILE:
        assert any(n.endswith(".zstd") for n in files), files
    assert_frames(bag, frames, tmp_path)
    np.testing.assert_array_equal(poses(bag), poses(*pngs))
    if mode == CompressionMode.FILE:
        # The compressed storage file alone reads the same.
        assert_frames(next(bag.glob("*.zstd")), frames, tmp_path)


def test_a_split_bag_in_a_subfolder_reads_in_its_metadata_s_order(frames, tmp_path):
    first = rosbags2(tmp_path / "first", frames[:2])
    second = rosbags2(tmp_path / "second", frames[2:],
                      messages=[(IMAGE, ros2_image(i + 2, f)) for i, f in enumerate(frames[2:])])
    bag = tmp_path / "split"
    (bag / "data").mkdir(parents=True)
    # Named so that their name order is not the bag's order.
    shutil.copy(next(second.glob("*.mcap")), bag / "data" / "a_1.mcap")
    shutil.copy(next(first.glob("*.mcap")), bag / "data" / "b_0.mcap")
    meta = yaml.safe_load((first / "metadata.yaml").read_text())
    meta["rosbag2_bagfile_information"]["relative_file_paths"] = ["data/b_0.mcap", "data/a_1.mcap"]
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
    assert_frames(bag, frames, tmp_path)
    meta["rosbag2_bagfile_information"]["relative_file_paths"] = ["data/c_2.mcap"]
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
    err = run("frames", bag, check=False).stderr
    assert f"lists the storage file {bag / 'data' / 'c_2.mcap'}, which is not there" in err, err


def compressed_depth(i, png, fmt="16UC1; compressedDepth png"):
    t = ROS2.types
    header = t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=T0 + i, nanosec=250_000_000), frame_id="thermal"
    )
    # image_transport's ConfigHeader: the format (int32), then two float32 depth parameters.
    data = struct.pack("<iff", 0, 0.0, 0.0) + png
    return t[COMPRESSED](header=header, format=fmt, data=np.frombuffer(data, np.uint8))


def test_compressed_depth_png_reads_as_its_16_bit_frames(frames, pngs, tmp_path):
    messages = [(COMPRESSED, compressed_depth(i, p.read_bytes())) for i, p in enumerate(pngs)]
    bag = rosbags2(tmp_path / "depth", frames, messages=messages)
    assert_frames(bag, frames, tmp_path)
    rvl = rosbags2(tmp_path / "rvl", frames, messages=[
        (COMPRESSED, compressed_depth(0, pngs[0].read_bytes(), "16UC1; compressedDepth rvl"))])
    err = run("frames", rvl, check=False).stderr
    assert "compressedDepth's RVL codec is not read" in err, err
    assert err.count(str(rvl)) == 1, err


def test_a_palette_png_in_a_compressed_image_is_named_as_one(frames, tmp_path):
    buffer = io.BytesIO()
    Image.fromarray((frames[0] >> 6).astype(np.uint8)).convert("P").save(buffer, format="PNG")
    t = ROS2.types
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=T0, nanosec=0), frame_id="t")
    message = t[COMPRESSED](header=header, format="png",
                            data=np.frombuffer(buffer.getvalue(), np.uint8))
    bag = rosbags2(tmp_path / "palette", frames, messages=[(COMPRESSED, message)])
    err = run("frames", bag, check=False).stderr
    assert "an indexed-colour (palette) PNG" in err and "Rgb8" not in err, err


def test_a_bag_folder_without_metadata_names_its_storage_files(frames, tmp_path):
    bag = rosbags2(tmp_path / "lost", frames)
    (bag / "metadata.yaml").unlink()
    err = run("frames", bag, check=False).stderr
    assert "a ROS 2 bag folder without its metadata.yaml: it holds lost.mcap" in err, err
    assert f"ros2 bag reindex {bag}" in err, err
    err = run("frames", tmp_path / "lost" / "nothing.yaml", check=False).stderr
    assert "nothing.yaml" in err, err


def test_a_ros1_bag_never_closed_says_so(frames, tmp_path):
    path = tmp_path / "open.bag"
    unclosed = tmp_path / "unclosed.bag"
    with Writer1(path) as w:
        conn = w.add_connection(TOPIC, IMAGE, typestore=ROS1)
        t = ROS1.types
        header = t["std_msgs/msg/Header"](seq=0, stamp=t["builtin_interfaces/msg/Time"](sec=T0, nanosec=0), frame_id="t")
        m = t[IMAGE](header=header, height=24, width=40, encoding="mono16", is_bigendian=0, step=80,
                     data=frames[0].astype("<u2").view(np.uint8).reshape(-1))
        w.write(conn, T0 * 10**9, ROS1.serialize_ros1(m, IMAGE))
        shutil.copy(path, unclosed)
    err = run("frames", unclosed, check=False).stderr
    assert "a ROS 1 bag without an index: it was never closed" in err, err
    assert "byte offset 0" not in err and "rosbag reindex" in err, err


def test_keep_going_fails_when_every_frame_was_skipped(tmp_path):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    out = run("infer", "--weights", WEIGHTS, "--keep-going", bad, bad, check=False)
    assert out.returncode != 0, out.stdout
    assert "every frame (2) was skipped" in out.stderr, out.stderr
    assert out.stdout == "", out.stdout


@pytest.mark.parametrize(
    "name, content, says",
    [
        ("notes.txt", b"hello", "not a frame file: a .txt file that begins 68 65 6c 6c 6f"),
        ("metadata.yaml", b"rosbag2_bagfile_information: {}", "a ROS 2 bag's metadata.yaml: give the bag's folder"),
        ("frames.zst", b"\x28\xb5\x2f\xfd\x00", "zstd-compressed data"),
    ],
)
def test_a_file_of_no_frame_format_is_named_for_what_it_is(tmp_path, name, content, says):
    path = tmp_path / name
    path.write_bytes(content)
    err = run("frames", path, check=False).stderr
    assert says in err, err
    assert "cannot decode as PNG or TIFF" not in err, err


def ros1_image_classes():
    classes = generate_dynamic("sensor_msgs/Image", ROS1_IMAGE)
    return classes["sensor_msgs/Image"], classes["std_msgs/Header"]


def ros1_mcap(path, frames, compression):
    Image1, Header1 = ros1_image_classes()
    with open(path, "wb") as f:
        w = Ros1McapWriter(f, compression=compression)
        for i, px in enumerate(frames):
            h = Header1(seq=i, stamp=Ros1Time(T0 + i, 250_000_000), frame_id="thermal")
            m = Image1(header=h, height=px.shape[0], width=px.shape[1], encoding="mono16",
                       is_bigendian=0, step=2 * px.shape[1], data=px.astype("<u2").tobytes())
            w.write_message(TOPIC, m, log_time=(T0 + i) * 10**9)
        w.finish()
    return path


@pytest.mark.parametrize("compression", ["NONE", "LZ4", "ZSTD"])
def test_ros1_mcap_chunks_of_each_compression_read_as_their_frames(frames, tmp_path, compression):
    from mcap.writer import CompressionType

    path = ros1_mcap(tmp_path / "r.mcap", frames, getattr(CompressionType, compression))
    assert_frames(path, frames, tmp_path)


def test_an_mcap_chunk_of_an_unknown_compression_is_named(frames, tmp_path):
    from mcap.writer import CompressionType

    data = ros1_mcap(tmp_path / "z.mcap", frames, CompressionType.ZSTD).read_bytes()
    # A chunk names its compression as a length-prefixed string: "zstd" becomes "brot".
    renamed = data.replace(struct.pack("<I", 4) + b"zstd", struct.pack("<I", 4) + b"brot")
    assert renamed != data
    path = tmp_path / "brot.mcap"
    path.write_bytes(renamed)
    err = run("frames", path, check=False).stderr
    assert "brot" in err and "byte offset" in err, err


@pytest.mark.parametrize("compression", ["BZ2", "LZ4"])
def test_ros1_bags_of_each_chunk_compression_read_as_their_frames(frames, tmp_path, compression):
    path = tmp_path / f"{compression}.bag"
    w = Writer1(path)
    w.set_compression(getattr(Writer1.CompressionFormat, compression))
    t = ROS1.types
    with w:
        conn = w.add_connection(TOPIC, IMAGE, typestore=ROS1)
        for i, px in enumerate(frames):
            header = t["std_msgs/msg/Header"](
                seq=i, stamp=t["builtin_interfaces/msg/Time"](sec=T0 + i, nanosec=250_000_000),
                frame_id="thermal")
            m = t[IMAGE](header=header, height=px.shape[0], width=px.shape[1], encoding="mono16",
                         is_bigendian=0, step=2 * px.shape[1],
                         data=px.astype("<u2").view(np.uint8).reshape(-1))
            w.write(conn, (T0 + i) * 10**9, ROS1.serialize_ros1(m, IMAGE))
    assert_frames(path, frames, tmp_path)


def test_a_bag_frame_over_the_pixel_budget_is_refused(frames, tmp_path):
    bag = rosbags2(tmp_path / "budget", frames)
    err = run("frames", "--max-pixels", "959", bag, check=False).stderr
    assert "a 40×24 image is 960 pixels, over the budget of 959 (max_pixels)" in err, err
    assert run("frames", "--max-pixels", "960", bag).returncode == 0


def pose_message(kind, i, p, offset_ns=0):
    """A pose message of `kind` for frame i (position p, identity rotation), stamped
    `offset_ns` after the frame."""
    t = ROS2.types
    ns = (T0 + i) * 10**9 + 250_000_000 + offset_ns
    header = t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), frame_id="map")
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
        orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
    if kind == "geometry_msgs/msg/PoseWithCovarianceStamped":
        return t[kind](header=header, pose=t["geometry_msgs/msg/PoseWithCovariance"](
            pose=pose, covariance=np.zeros(36)))
    return t[kind](header=header, pose=pose)


def ground_truth_bag(path, frames, kind, offsets_ns):
    """Frames on /thermal/image and a pose a frame on /truth, frame i's stamped offsets_ns[i]
    after it."""
    positions = [(float(i), 2.0 * i, 0.5) for i in range(len(frames))]
    with Writer2(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        images = w.add_connection(TOPIC, IMAGE, typestore=ROS2)
        truth = w.add_connection("/truth", kind, typestore=ROS2)
        for i, f in enumerate(frames):
            w.write(images, (T0 + i) * 10**9, ROS2.serialize_cdr(ros2_image(i, f), IMAGE))
            w.write(truth, (T0 + i) * 10**9 + 1,
                    ROS2.serialize_cdr(pose_message(kind, i, positions[i], offsets_ns[i]), kind))
    return path, positions


def eval_rows(bag, out, *flags, check=True):
    """`eval` on a bag: each matched frame's index, and its position error against the truth
    it was matched to."""
    result = run("eval", "--weights", WEIGHTS, "--dataset", bag, "--out", out, *flags, check=check)
    if not check:
        return result
    predicted = {l.split(",")[0]: np.array([float(v) for v in l.split(",")[1:4]])
                 for l in (out / "predictions.csv").read_text().splitlines()[1:]}  # fmt: skip
    rows = [l.split(",") for l in (out / "errors.csv").read_text().splitlines()[1:]]
    return [(int(r[1].rsplit("#", 1)[1]), predicted[r[1]], float(r[2])) for r in rows]


def test_pose_with_covariance_ground_truth_and_tolerance_matching(frames, tmp_path):
    kind = "geometry_msgs/msg/PoseWithCovarianceStamped"
    # Poses 30 ms after frames 0 and 1, 80 ms after 2, on time for 3.
    offsets = [30_000_000, 30_000_000, 80_000_000, 0]
    bag, positions = ground_truth_bag(tmp_path / "gt", frames, kind, offsets)

    def matched(tolerance):
        rows = eval_rows(bag, tmp_path / f"t{tolerance}", "--tolerance", str(tolerance))
        for i, predicted, error in rows:
            # Each frame was matched to its own pose: the error is against that position.
            want = np.linalg.norm(predicted - np.array(positions[i]))
            assert error == pytest.approx(want, rel=1e-5, abs=1e-5), (i, error, want)
        return [i for i, _, _ in rows]

    assert matched(0.1) == [0, 1, 2, 3]
    # Within 50 ms, frame 2's pose (80 ms off) is not its match: frame 2 is left out.
    assert matched(0.05) == [0, 1, 3]
    assert matched(0.01) == [3]
    late = ground_truth_bag(tmp_path / "late", frames, kind, [30_000_000] * 4)[0]
    err = eval_rows(late, tmp_path / "none", "--tolerance", "0.01", check=False).stderr
    assert "no frame has a pose on /truth within 0.01 s" in err, err


def test_python_opens_a_bag_on_the_image_topic_it_names(frames, tmp_path):
    import thermalloc

    path = tmp_path / "two"
    w = Writer2(path, version=9, storage_plugin=StoragePlugin.MCAP)
    with w:
        left = w.add_connection("/left", IMAGE, typestore=ROS2)
        right = w.add_connection("/right", IMAGE, typestore=ROS2)
        for i, f in enumerate(frames):
            w.write(left, (T0 + i) * 10**9, ROS2.serialize_cdr(ros2_image(i, f), IMAGE))
            w.write(right, (T0 + i) * 10**9, ROS2.serialize_cdr(ros2_image(i, f[::-1].copy()), IMAGE))
    with pytest.raises(thermalloc.ThermallocError, match="2 image topics"):
        thermalloc.open([str(path)])
    refs = thermalloc.open([str(path)], image_topic="/right")
    assert len(refs) == len(frames)
    for r, f in zip(refs, frames, strict=True):
        np.testing.assert_array_equal(r.load(), f[::-1])
    engine = thermalloc.Engine(str(WEIGHTS), max_batch=4)
    got = engine.infer_files([str(path)], image_topic="/left")
    assert got.shape == (len(frames), 7)
    np.testing.assert_allclose(got, engine.infer(frames), rtol=1e-5, atol=1e-6)


def test_an_mcap_cut_short_names_the_byte_offset(frames, tmp_path):
    bag = rosbags2(tmp_path / "whole", frames)
    data = next(bag.glob("*.mcap")).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    err = run("frames", cut, check=False).stderr
    assert str(cut) in err and "byte offset" in err, err
