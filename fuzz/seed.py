"""Writes each fuzz target's seed corpus into fuzz/corpus/TARGET from the files the tests use:
the committed fixtures, `thermalloc synth` frames and poses, bags written by rosbags, and
flirpy's real FLIR recordings (downloaded as test_flir.py does). `python fuzz/seed.py`."""

import io
import pathlib
import struct
import subprocess
import sys
import tempfile

import numpy as np
from PIL import Image
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

ROOT = pathlib.Path(__file__).resolve().parents[1]
CORPUS = ROOT / "fuzz" / "corpus"
BIN = ROOT / "target" / "release" / "thermalloc"
sys.path.insert(0, str(ROOT / "python" / "tests"))


def put(target, name, data):
    d = CORPUS / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)


def ros_messages(store, i, frame):
    t = store.types
    stamp = t["builtin_interfaces/msg/Time"](sec=1_700_000_000 + i, nanosec=5)
    header = (t["std_msgs/msg/Header"](seq=i, stamp=stamp, frame_id="thermal")
              if store is ROS1 else t["std_msgs/msg/Header"](stamp=stamp, frame_id="thermal"))
    image = t["sensor_msgs/msg/Image"](
        header=header, height=frame.shape[0], width=frame.shape[1], encoding="mono16",
        is_bigendian=0, step=2 * frame.shape[1], data=frame.astype("<u2").view(np.uint8).reshape(-1))
    pose = t["geometry_msgs/msg/PoseStamped"](header=header, pose=t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=3.0),
        orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))
    buffer = io.BytesIO()
    Image.fromarray(frame).save(buffer, format="PNG")
    compressed = t["sensor_msgs/msg/CompressedImage"](
        header=header, format="png", data=np.frombuffer(buffer.getvalue(), np.uint8))
    return image, pose, compressed


ROS1 = get_typestore(Stores.ROS1_NOETIC)
ROS2 = get_typestore(Stores.ROS2_HUMBLE)


def bags(frames, tmp):
    kinds = [("sensor_msgs/msg/Image", 0), ("geometry_msgs/msg/PoseStamped", 1)]
    for plugin, target, ext in [(StoragePlugin.MCAP, "mcap", "mcap"), (StoragePlugin.SQLITE3, "sqlite_bag", "db3")]:
        path = tmp / ext
        with Writer2(path, version=9, storage_plugin=plugin) as w:
            for kind, which in kinds:
                conn = w.add_connection(f"/t{which}", kind, typestore=ROS2)
                for i, f in enumerate(frames):
                    w.write(conn, i, ROS2.serialize_cdr(ros_messages(ROS2, i, f)[which], kind))
        put(target, f"rosbags.{ext}", next(path.glob(f"*.{ext}")).read_bytes())
    path = tmp / "run.bag"
    with Writer1(path) as w:
        for kind, which in kinds:
            conn = w.add_connection(f"/t{which}", kind, typestore=ROS1)
            for i, f in enumerate(frames):
                w.write(conn, i, ROS1.serialize_ros1(ros_messages(ROS1, i, f)[which], kind))
    put("ros1_bag", "rosbags.bag", path.read_bytes())
    for i, (store, serialize, wire) in enumerate([(ROS2, ROS2.serialize_cdr, 0), (ROS1, ROS1.serialize_ros1, 1)]):
        image, pose, compressed = ros_messages(store, 0, frames[0])
        put("messages", f"image-{wire}", bytes([wire]) + serialize(image, "sensor_msgs/msg/Image"))
        put("messages", f"compressed-{wire}", bytes([wire | 2]) + serialize(compressed, "sensor_msgs/msg/CompressedImage"))
        put("messages", f"pose-{wire}", bytes([wire | 4]) + serialize(pose, "geometry_msgs/msg/PoseStamped"))


def main():
    import json

    from safetensors.numpy import save

    tiny = (ROOT / "weights-fixtures" / "tiny.safetensors").read_bytes()
    header = json.loads(tiny[8 : 8 + struct.unpack("<Q", tiny[:8])[0]])
    config = header["__metadata__"]["thermalloc.config"]
    put("config_json", "tiny.json", config.encode())
    # The fixture's metadata over two small tensors of its names, and its header whole with the
    # data cut: small enough to mutate quickly, near enough to reach the model's checks.
    tensors = {k: np.zeros(header[k]["shape"], np.float32) for k in sorted(header)[:3]
               if k != "__metadata__" and np.prod(header[k]["shape"]) < 4096}  # fmt: skip
    put("safetensors", "small.safetensors", save(tensors, metadata=header["__metadata__"]))
    put("safetensors", "tiny-header.safetensors", tiny[: 8 + struct.unpack("<Q", tiny[:8])[0] + 1024])
    with tempfile.TemporaryDirectory() as d:
        tmp = pathlib.Path(d)
        subprocess.run([BIN, "synth", "--out", tmp / "synth", "--frames", "3", "--width", "24",
                        "--height", "16"], check=True, capture_output=True)  # fmt: skip
        pngs = sorted((tmp / "synth" / "frames").glob("*.png"))
        frames = [np.array(Image.open(p)) for p in pngs]
        put("poses_csv", "synth.csv", (tmp / "synth" / "poses.csv").read_bytes())
        put("tum_trajectory", "groundtruth.txt",
            b"# timestamp tx ty tz qx qy qz qw\n1.0 0 0 0 0 0 0 1\n2.5 1 2 3 0 0 0.6 0.8\n")  # fmt: skip
        for p in pngs[:2]:
            put("frame_decode", p.name, p.read_bytes())
        buffer = io.BytesIO()
        Image.fromarray(frames[0]).save(buffer, format="TIFF")
        put("frame_decode", "frame.tiff", buffer.getvalue())
        put("raw_stream", "gray16", bytes([24, 16]) + b"".join(f.astype("<u2").tobytes() for f in frames))
        bags(frames, tmp)
        # The C ABI's calls are chosen by the input's bytes: random prefixes of several lengths,
        # which choose options and calls, followed by a synth frame's pixels.
        rng = np.random.default_rng(0)
        for i, n in enumerate([16, 48, 96, 192, 384, 768]):
            put("c_abi", f"calls{i}", rng.bytes(n) + frames[i % len(frames)].astype("<u2").tobytes())
    from test_flir import data, with_raw_image, flir_png, radiometric_jpeg

    small = data("frame_000000_le.fff").read_bytes()
    put("flir_recording", "t420.fff", bytes([2]) + small)
    put("frame_decode", "t420.fff", small)
    seq = data("test.seq").read_bytes()
    first = seq[: seq.find(b"FFF\0", 4)]
    put("flir_recording", "duo-pro-r.seq", bytes([0]) + first * 2)
    counts = np.zeros((512, 640), np.uint16)
    put("flir_recording", "r.jpg", bytes([3]) + radiometric_jpeg(with_raw_image(first, 3, flir_png), counts.astype(np.uint8)))
    print(f"seeds in {CORPUS}: " + ", ".join(f"{d.name} {len(list(d.iterdir()))}" for d in sorted(CORPUS.iterdir())))


main()
