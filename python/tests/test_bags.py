"""ROS bags no one here wrote the reader for: written by the `rosbags` package (ROS 2 with MCAP
and with sqlite3 storage, ROS 1), holding synthetic frames and ground truth. `thermalloc infer`
on a bag gives the poses of `infer` on the same frames as PNG, `eval` on a bag the errors of
`eval` on the same poses.csv folder, and `infer --out poses.mcap` reads back in rosbags."""

import json
import os
import pathlib
import subprocess

import numpy as np
import pytest
from PIL import Image

from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[2]
WEIGHTS = ROOT / "weights-fixtures" / "tiny.safetensors"
BIN = os.environ.get("THERMALLOC_BIN", str(ROOT / "target" / "release" / "thermalloc"))
ENV = dict(os.environ, THERMALLOC_TUNE="off")
ROS2 = get_typestore(Stores.ROS2_HUMBLE)
ROS1 = get_typestore(Stores.ROS1_NOETIC)
T0 = 1_700_000_000


def run(*args, check=True):
    out = subprocess.run([BIN, *map(str, args)], capture_output=True, text=True, env=ENV)
    if check:
        assert out.returncode == 0, out.stderr
    return out


def csv_poses(text):
    lines = text.splitlines()
    assert lines[0] == "frame,x,y,z,qw,qx,qy,qz"
    return [l.split(",")[0] for l in lines[1:]], np.array(
        [[float(v) for v in l.split(",")[1:]] for l in lines[1:]]
    )


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    """A synthetic pass: 16-bit frames, their poses, and 8-bit versions of the frames."""
    d = tmp_path_factory.mktemp("synth")
    run("synth", "--out", d, "--frames", "6", "--width", "64", "--height", "48", "--pass", "2")
    pngs = sorted((d / "frames").glob("*.png"))
    frames = [np.array(Image.open(p)).astype(np.uint16) for p in pngs]
    lines = (d / "poses.csv").read_text().splitlines()[1:]
    poses = np.array([[float(v) for v in l.split(",")[1:]] for l in lines])
    eight = []
    for i, f in enumerate(frames):
        e = (f >> 6).astype(np.uint8)
        path = d / f"eight{i}.png"
        Image.fromarray(e).save(path)
        eight.append((e, path))
    return d, pngs, frames, poses, eight


def stamp(i):
    return T0 + i, 250_000_000


def header(store, i, frame_id="thermal"):
    sec, nanosec = stamp(i)
    if store is ROS1:
        return store.types["std_msgs/msg/Header"](
            seq=i, stamp=store.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
            frame_id=frame_id,
        )
    return store.types["std_msgs/msg/Header"](
        stamp=store.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
        frame_id=frame_id,
    )


def image(store, i, pixels, encoding, big_endian=False, pad=0):
    h, w = pixels.shape
    if pixels.dtype == np.uint16:
        pixels = pixels.astype(">u2" if big_endian else "<u2")
    rows = pixels.view(np.uint8).reshape(h, -1)
    data = np.concatenate([rows, np.full((h, pad), 0xAB, np.uint8)], axis=1).reshape(-1)
    return store.types["sensor_msgs/msg/Image"](
        header=header(store, i), height=h, width=w, encoding=encoding,
        is_bigendian=int(big_endian), step=rows.shape[1] + pad, data=data,
    )


def compressed(store, i, png_path):
    data = np.frombuffer(pathlib.Path(png_path).read_bytes(), np.uint8)
    return store.types["sensor_msgs/msg/CompressedImage"](
        header=header(store, i), format="mono16; png compressed", data=data
    )


def pose_stamped(store, i, p):
    t = store.types
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
        orientation=t["geometry_msgs/msg/Quaternion"](x=p[4], y=p[5], z=p[6], w=p[3]),
    )
    return t["geometry_msgs/msg/PoseStamped"](header=header(store, i, "map"), pose=pose)


def odometry(store, i, p):
    t = store.types
    ps = pose_stamped(store, i, p)
    cov = np.zeros(36)
    return t["nav_msgs/msg/Odometry"](
        header=ps.header, child_frame_id="base",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=ps.pose, covariance=cov),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](
                linear=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
            ),
            covariance=cov,
        ),
    )


def write_topics(writer, store, serialize, topics):
    """topics: {name: (msgtype, [message, ...])}, message i logged at stamp(i)."""
    with writer as w:
        for name, (msgtype, messages) in topics.items():
            conn = w.add_connection(name, msgtype, typestore=store)
            for i, m in enumerate(messages):
                sec, nanosec = stamp(i)
                w.write(conn, sec * 10**9 + nanosec, serialize(m, msgtype))


def write_ros2(path, storage, topics):
    write_topics(Writer2(path, version=9, storage_plugin=storage), ROS2, ROS2.serialize_cdr, topics)
    return path


def write_ros1(path, topics):
    write_topics(Writer1(path), ROS1, ROS1.serialize_ros1, topics)
    return path


IMAGE = "sensor_msgs/msg/Image"


def mono16_bag(path, frames):
    """A ROS 2 MCAP bag of mono16 frames on /thermal/image."""
    images = [image(ROS2, i, f, "mono16") for i, f in enumerate(frames)]
    return write_ros2(path, StoragePlugin.MCAP, {"/thermal/image": (IMAGE, images)})


def test_bags_of_every_storage_pose_as_their_frames_as_png(sequence, tmp_path):
    d, pngs, frames, _, eight = sequence
    _, want16 = csv_poses(run("infer", "--weights", WEIGHTS, *pngs).stdout)
    _, want8 = csv_poses(run("infer", "--weights", WEIGHTS, *[p for _, p in eight]).stdout)
    bags = {
        "mcap mono16": (mono16_bag(tmp_path / "mcap", frames), want16),
        "sqlite3 mono8": (write_ros2(tmp_path / "sqlite", StoragePlugin.SQLITE3, {
            "/thermal/image": (IMAGE, [image(ROS2, i, e, "mono8") for i, (e, _) in enumerate(eight)])}), want8),
        "ros1 16UC1 big-endian, padded step": (write_ros1(tmp_path / "run.bag", {
            "/thermal/image": (IMAGE, [image(ROS1, i, f, "16UC1", big_endian=True, pad=6)
                                       for i, f in enumerate(frames)])}), want16),
        "mcap CompressedImage": (write_ros2(tmp_path / "compressed", StoragePlugin.MCAP, {
            "/thermal/compressed": ("sensor_msgs/msg/CompressedImage",
                                    [compressed(ROS2, i, p) for i, p in enumerate(pngs)])}), want16),
        "ros1 8UC1": (write_ros1(tmp_path / "eight.bag", {
            "/thermal/image": (IMAGE, [image(ROS1, i, e, "8UC1") for i, (e, _) in enumerate(eight)])}), want8),
    }
    for what, (bag, want) in bags.items():
        names, got = csv_poses(run("infer", "--weights", WEIGHTS, bag).stdout)
        assert names == [f"{bag}#{i}" for i in range(len(frames))], what
        np.testing.assert_array_equal(got, want, err_msg=what)
    # The bare .mcap inside a ROS 2 bag folder reads the same.
    mcap = next((tmp_path / "mcap").glob("*.mcap"))
    np.testing.assert_array_equal(csv_poses(run("infer", "--weights", WEIGHTS, mcap).stdout)[1], want16)


def test_eval_on_a_bag_gives_eval_on_its_poses_csv_folder(sequence, tmp_path):
    d, _, frames, poses, _ = sequence
    want = json.loads(
        (run("eval", "--weights", WEIGHTS, "--dataset", d, "--out", tmp_path / "folder")
         and (tmp_path / "folder" / "summary.json")).read_text()
    )["average"]
    cases = {
        "mcap PoseStamped": write_ros2(tmp_path / "gt-mcap", StoragePlugin.MCAP, {
            "/thermal/image": (IMAGE, [image(ROS2, i, f, "mono16") for i, f in enumerate(frames)]),
            "/ground_truth": ("geometry_msgs/msg/PoseStamped",
                              [pose_stamped(ROS2, i, p) for i, p in enumerate(poses)])}),
        "ros1 Odometry": write_ros1(tmp_path / "gt.bag", {
            "/thermal/image": (IMAGE, [image(ROS1, i, f, "mono16") for i, f in enumerate(frames)]),
            "/odom": ("nav_msgs/msg/Odometry", [odometry(ROS1, i, p) for i, p in enumerate(poses)])}),
    }
    for what, bag in cases.items():
        out = tmp_path / what.replace(" ", "-")
        run("eval", "--weights", WEIGHTS, "--dataset", bag, "--out", out)
        got = json.loads((out / "summary.json").read_text())["average"]
        for key in ["frames", "median_position_m", "median_rotation_deg", "mean_position_m", "mean_rotation_deg"]:
            assert got[key] == pytest.approx(want[key], rel=1e-6), (what, key)
    # With --filter, the bag's run also writes the ground truth, the engine's poses and the
    # filtered ones as topics of poses.mcap.
    out = tmp_path / "filtered"
    run("eval", "--weights", WEIGHTS, "--dataset", cases["mcap PoseStamped"], "--out", out, "--filter")
    with AnyReader([out / "poses.mcap"], default_typestore=ROS2) as reader:
        by_topic = {}
        for c, _, raw in reader.messages():
            by_topic.setdefault(c.topic, []).append(reader.deserialize(raw, c.msgtype))
    assert sorted(by_topic) == ["/thermalloc/ground_truth", "/thermalloc/pose", "/thermalloc/pose_filtered"]
    assert all(len(m) == len(frames) for m in by_topic.values())
    truth = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in by_topic["/thermalloc/ground_truth"]])
    np.testing.assert_allclose(truth, poses[:, :3], rtol=1e-6)


def test_infer_out_mcap_reads_back_as_posestamped(sequence, tmp_path):
    _, _, frames, _, _ = sequence
    bag = mono16_bag(tmp_path / "in", frames)
    _, want = csv_poses(run("infer", "--weights", WEIGHTS, bag).stdout)
    out = tmp_path / "poses.mcap"
    run("infer", "--weights", WEIGHTS, bag, "--out", out, "--frame-id", "odom")
    with AnyReader([out], default_typestore=ROS2) as reader:
        conns = [c for c in reader.connections if c.topic == "/thermalloc/pose"]
        assert len(conns) == 1 and conns[0].msgtype == "geometry_msgs/msg/PoseStamped"
        msgs = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=conns)]
    assert len(msgs) == len(frames)
    for i, m in enumerate(msgs):
        assert (m.header.stamp.sec, m.header.stamp.nanosec) == stamp(i)
        assert m.header.frame_id == "odom"
        p, q = m.pose.position, m.pose.orientation
        got = np.array([p.x, p.y, p.z, q.w, q.x, q.y, q.z])
        np.testing.assert_allclose(got, want[i], rtol=1e-6, atol=1e-7)


def test_bag_errors_name_the_problem(sequence, tmp_path):
    _, _, frames, _, _ = sequence
    two = write_ros2(tmp_path / "two", StoragePlugin.MCAP, {
        "/left": (IMAGE, [image(ROS2, i, f, "mono16") for i, f in enumerate(frames[:2])]),
        "/right": (IMAGE, [image(ROS2, i, f, "mono16") for i, f in enumerate(frames[:2])])})
    err = run("infer", "--weights", WEIGHTS, two, check=False).stderr
    assert "2 image topics (/left, /right): pick one with --image-topic" in err, err
    assert run("infer", "--weights", WEIGHTS, two, "--image-topic", "/right").returncode == 0
    err = run("infer", "--weights", WEIGHTS, two, "--image-topic", "/middle", check=False).stderr
    assert "no topic /middle" in err and "/left (sensor_msgs/Image)" in err, err
    rgb = np.zeros((48, 64 * 3), np.uint8)
    colour = write_ros2(tmp_path / "rgb", StoragePlugin.MCAP, {
        "/camera": (IMAGE, [ROS2.types[IMAGE](header=header(ROS2, 0), height=48, width=64,
                                               encoding="rgb8", is_bigendian=0, step=192,
                                               data=rgb.reshape(-1))])})
    err = run("infer", "--weights", WEIGHTS, colour, check=False).stderr
    assert '"rgb8"' in err and "mono16, 16UC1, mono8, 8UC1" in err, err


def test_a_cut_bag_poses_the_frames_before_the_cut_with_keep_going(sequence, tmp_path):
    _, pngs, frames, _, _ = sequence
    _, want = csv_poses(run("infer", "--weights", WEIGHTS, *pngs).stdout)
    for what, bag in {
        "mcap": mono16_bag(tmp_path / "m", frames),
        "ros1": write_ros1(tmp_path / "r.bag", {
            "/thermal/image": (IMAGE, [image(ROS1, i, f, "mono16") for i, f in enumerate(frames)])}),
    }.items():
        file = bag if bag.is_file() else next(bag.glob("*.mcap"))
        data = file.read_bytes()
        cut = tmp_path / f"cut-{what}{file.suffix}"
        cut.write_bytes(data[: len(data) * 2 // 3])
        stopped = run("infer", "--weights", WEIGHTS, cut, check=False)
        assert stopped.returncode == 1 and str(cut) in stopped.stderr, (what, stopped.stderr)
        if what == "ros1":
            # A ROS 1 bag's index is at its end: cut, it is refused whole, by offset.
            assert f"its index is at byte offset" in stopped.stderr, stopped.stderr
            assert f"{len(data) * 2 // 3} bytes are there" in stopped.stderr, stopped.stderr
            continue
        kept = run("infer", "--weights", WEIGHTS, "--keep-going", cut, check=False)
        assert kept.returncode == 0, (what, kept.stderr)
        names, got = csv_poses(kept.stdout)
        assert 1 <= len(got) < len(frames), (what, names)
        np.testing.assert_array_equal(got, want[: len(got)], err_msg=what)


def test_a_bag_replayed_through_stream_gives_infer_s_poses(sequence, tmp_path):
    _, _, frames, _, _ = sequence
    bag = mono16_bag(tmp_path / "replay", frames)
    _, want = csv_poses(run("infer", "--weights", WEIGHTS, bag).stdout)
    mcap = tmp_path / "streamed.mcap"
    out = run("stream", "--weights", WEIGHTS, "--input", bag, "--max-batch", "2", "--out", mcap)
    names, got = csv_poses(out.stdout)
    assert names == [str(i) for i in range(len(frames))]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # The stream's poses as a bag too, each with its frame's header stamp.
    with AnyReader([mcap], default_typestore=ROS2) as reader:
        msgs = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()]
    assert [(m.header.stamp.sec, m.header.stamp.nanosec) for m in msgs] == [stamp(i) for i in range(len(frames))]
    xs = np.array([m.pose.position.x for m in msgs])
    np.testing.assert_allclose(xs, got[:, 0], rtol=1e-6)
    err = run("stream", "--weights", WEIGHTS, check=False).stderr
    assert "a raw stream needs --width and --height" in err, err
