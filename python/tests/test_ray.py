"""Ray Data and Ray Serve on one local cluster (2 CPUs, lavapipe): every frame of a synthetic
sequence exactly once with `thermalloc infer`'s poses, corrupt frames as error rows, an actor
killed mid-job, and the service's batching, routes and refusals."""

import base64
import concurrent.futures
import csv
import http.client
import json
import os
import pathlib
import pickle
import queue
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import zlib

import numpy as np
import pytest
from PIL import Image

# Both sides take the fixed variant policy (see test_thermalloc.py); Ray's workers inherit it.
os.environ["THERMALLOC_TUNE"] = "off"

import ray  # noqa: E402
from ray import serve  # noqa: E402

import thermalloc  # noqa: E402
import thermalloc.ray as tray  # noqa: E402
import thermalloc.serve as tserve  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[2]
WEIGHTS = ROOT / "weights-fixtures" / "tiny.safetensors"
BIN = os.environ.get("THERMALLOC_BIN", str(ROOT / "target" / "release" / "thermalloc"))
TOKEN = "s3cret-token"
# Batches differ between Ray's actors and the command line; a pose does not depend on its batch
# beyond f32 rounding (the stream test allows the same).
CLOSE = dict(rtol=1e-5, atol=1e-6)


def cli_poses(paths):
    """`thermalloc infer`'s pose of each frame, by frame name (a container's as `FILE#i`)."""
    out = subprocess.run(
        [BIN, "infer", "--weights", str(WEIGHTS), *map(str, paths)],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.splitlines()
    assert out[0] == "frame,x,y,z,qw,qx,qy,qz"
    rows = [line.split(",") for line in out[1:]]
    assert len(rows) >= len(paths)
    return {r[0]: np.array([float(v) for v in r[1:]], dtype=np.float32) for r in rows}


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    """A synthetic sequence of 24 16-bit frames and the command line's poses of them."""
    out = tmp_path_factory.mktemp("synth")
    subprocess.run(
        [BIN, "synth", "--out", str(out), "--frames", "24", "--width", "80", "--height", "60"],
        check=True,
        capture_output=True,
    )
    paths = sorted((out / "frames").glob("*.png"))
    assert len(paths) == 24
    return paths, cli_poses(paths)


@pytest.fixture(scope="module")
def cluster():
    """One local Ray cluster for the module, in its own short temporary folder (Ray's sockets
    live there), not joined to any other."""
    os.environ.pop("RAY_ADDRESS", None)
    temp = tempfile.mkdtemp(prefix="ray-", dir="/tmp")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _temp_dir=temp)
    yield ray.get_runtime_context().gcs_address
    serve.shutdown()
    ray.shutdown()
    shutil.rmtree(temp, ignore_errors=True)


def table(ds):
    """The dataset's rows by frame, checking that no frame comes twice."""
    rows = ds.take_all()
    frames = [r["frame"] for r in rows]
    assert len(frames) == len(set(frames)), "a frame came out twice"
    assert all(set(r) == {"frame", *tray.POSE_COLUMNS, "error"} for r in rows)
    return {r["frame"]: r for r in rows}


def pose_of(row):
    return np.array([row[c] for c in tray.POSE_COLUMNS], dtype=np.float32)


def assert_poses(rows, want):
    assert sorted(rows) == sorted(want)
    for frame, row in rows.items():
        assert row["error"] is None, f"{frame}: {row['error']}"
        np.testing.assert_allclose(pose_of(row), want[frame], **CLOSE, err_msg=frame)


def relocalize(inputs, **kw):
    return tray.relocalize(inputs, WEIGHTS, actors=2, cpus_per_actor=0.5, batch_size=4, **kw)


def test_every_frame_once_with_the_cli_s_poses(cluster, sequence):
    paths, want = sequence
    assert_poses(table(relocalize([str(p) for p in paths])), want)
    # A folder and a glob name the same frames.
    assert_poses(table(relocalize(str(paths[0].parent))), want)
    assert_poses(table(relocalize(str(paths[0].parent / "*.png"))), want)


def fff(counts):
    """One little-endian FFF frame of 16-bit counts: the header, a directory of one raw-data
    record, the record's 32-byte header (width and height at bytes 2 and 4), the counts."""
    height, width = counts.shape
    directory, raw = 64, 64 + 32
    head = b"FFF\0" + b"thermalloc-test\0".ljust(16, b"\0")
    head += struct.pack("<IIII", 100, directory, 1, 1).ljust(64 - len(head), b"\0")
    entry = struct.pack("<HHIIII", 1, 2, 100, 1, raw, 32 + counts.size * 2).ljust(32, b"\0")
    record = struct.pack("<HHH", 2, width, height).ljust(32, b"\0")
    return head + entry + record + counts.astype("<u2").tobytes()


def test_a_bag_and_a_flir_recording_give_the_cli_s_poses(cluster, sequence, tmp_path):
    """The driver opens the container; each actor loads its frames from their references,
    with no state of the driver's process (the bag's message, the recording's byte range)."""
    from test_bags import mono16_bag

    paths, _ = sequence
    frames = [np.array(Image.open(p)).astype(np.uint16) for p in paths[:7]]
    seq = tmp_path / "rec.seq"
    seq.write_bytes(b"".join(fff(f) for f in frames))
    for container in (mono16_bag(tmp_path / "bag", frames), seq):
        want = cli_poses([container])
        assert sorted(want) == [f"{container}#{i}" for i in range(7)]
        assert_poses(table(relocalize(str(container))), want)
    # The references themselves, pickled as Ray would, load the same pixels elsewhere.
    refs = thermalloc.open([str(seq)])
    assert [r.name for r in refs] == [f"{seq}#{i}" for i in range(7)]
    again = pickle.loads(pickle.dumps(refs[3]))
    np.testing.assert_array_equal(again.load(), frames[3])


def test_a_dataset_of_bytes_is_decoded_in_the_actors(cluster, sequence):
    paths, want = sequence
    ds = ray.data.read_binary_files([str(p) for p in paths], include_paths=True)
    rows = table(relocalize(ds))
    # read_binary_files names a file without the leading slash of its path.
    assert_poses({"/" + f.lstrip("/"): r for f, r in rows.items()}, want)


def test_a_corrupt_frame_is_an_error_row_and_the_rest_are_posed(cluster, sequence, tmp_path):
    paths, want = sequence
    copies = []
    for p in paths[:9]:
        copies.append(tmp_path / p.name)
        shutil.copy(p, copies[-1])
    copies[4].write_bytes(b"\x89PNG\r\n\x1a\n not a png at all")
    rows = table(relocalize([str(p) for p in copies]))
    assert sorted(rows) == sorted(map(str, copies))
    bad = rows.pop(str(copies[4]))
    assert "cannot decode" in bad["error"] and copies[4].name in bad["error"], bad["error"]
    assert np.isnan(pose_of(bad)).all()
    assert_poses(rows, {str(c): want[str(p)] for c, p in zip(copies, paths[:9]) if c != copies[4]})


def relocalizer_actors():
    return [
        a
        for a in ray._private.state.actors().values()
        if "Relocalizer" in a["ActorClassName"] and a["State"] == "ALIVE"
    ]


def test_an_actor_killed_mid_job_is_restarted_and_no_frame_is_lost(cluster, sequence):
    paths, want = sequence

    def slowly(row):
        time.sleep(0.15)
        return row

    # A slow source keeps the job running long enough to kill an actor while it works.
    ds = ray.data.from_items([{"path": str(p)} for p in paths]).map(slowly)
    rows, killed = {}, None
    for row in relocalize(ds).iter_rows():
        assert row["frame"] not in rows, "a frame came out twice"
        rows[row["frame"]] = row
        if killed is None:
            alive = relocalizer_actors()
            assert alive, "no Relocalizer actor is alive while the job runs"
            killed = alive[0]["ActorID"]
            handle = ray.actor.ActorHandle._deserialization_helper(
                ray._private.worker.global_worker.core_worker.serialize_actor_handle(
                    ray.ActorID.from_hex(killed)
                )[0],
                weak_ref=True,
            )
            ray.kill(handle, no_restart=False)
    assert killed is not None and len(rows) == len(paths)
    restarts = ray._private.state.actors()[killed]["NumRestarts"]
    assert restarts >= 1, "the killed actor was not restarted"
    assert_poses(rows, want)


def test_the_filter_smooths_in_frame_order(cluster, sequence):
    paths, _ = sequence
    rows = table(relocalize([str(p) for p in paths], filter=True))
    engine = thermalloc.Engine(str(WEIGHTS), backend="cpu")
    raw = engine.infer([str(p) for p in paths])
    want = engine.filter(raw)
    got = np.stack([pose_of(rows[str(p)]) for p in paths])
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    assert not np.allclose(got, raw, rtol=1e-4, atol=1e-4)


def test_the_relocalize_command_writes_every_pose(cluster, sequence, tmp_path):
    paths, want = sequence
    out = tmp_path / "poses"
    run = subprocess.run(
        [sys.executable, "-m", "thermalloc.ray", "relocalize", "--weights", str(WEIGHTS),
         "--input", str(paths[0].parent / "*.png"), "--output", str(out), "--format", "csv",
         "--actors", "1", "--cpus-per-actor", "0.5", "--address", cluster],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "24 frames (0 failed)" in run.stderr
    rows = [row for f in sorted(out.glob("*.csv")) for row in csv.DictReader(f.open())]
    assert sorted(r["frame"] for r in rows) == sorted(want)
    for row in rows:
        assert row["error"] == "", row
        pose = np.array([row[c] for c in tray.POSE_COLUMNS], dtype=np.float32)
        np.testing.assert_allclose(pose, want[row["frame"]], **CLOSE)


def test_bad_inputs_are_refused_with_what_is_wrong(cluster, tmp_path):
    with pytest.raises(thermalloc.ThermallocError, match="matches no files"):
        tray.relocalize(str(tmp_path / "*.png"), WEIGHTS)
    with pytest.raises(thermalloc.ThermallocError, match="no such file"):
        tray.relocalize(str(tmp_path), tmp_path / "missing.safetensors")
    with pytest.raises(thermalloc.ThermallocError, match="`bytes` column"):
        tray.relocalize(ray.data.from_items([{"image": 1}]), WEIGHTS)
    with pytest.raises(thermalloc.ThermallocError, match="needs a `frame` or `path`"):
        tray.relocalize(ray.data.from_items([{"bytes": b"x"}]), WEIGHTS)


def test_ray_gpu_ids_map_to_gpu_adapters_in_order():
    adapters = [
        {"index": 0, "name": "llvmpipe", "backend": "Vulkan", "device_type": "Cpu"},
        {"index": 1, "name": "NVIDIA H100", "backend": "Vulkan", "device_type": "DiscreteGpu"},
        {"index": 2, "name": "NVIDIA H100", "backend": "Vulkan", "device_type": "DiscreteGpu"},
    ]
    assert tray.adapter_for_gpu(0, adapters) == 1
    assert tray.adapter_for_gpu(1, adapters) == 2
    with pytest.raises(thermalloc.ThermallocError, match="Ray assigned GPU 2.*2 GPU adapters"):
        tray.adapter_for_gpu(2, adapters)


# --- Ray Serve ---


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def service(cluster):
    port = free_port()
    serve.start(http_options={"host": "127.0.0.1", "port": port})
    app = tserve.app(
        WEIGHTS, max_batch=8, batch_wait_ms=100, token=TOKEN, max_body_bytes=1 << 20,
        max_request_pixels=5 * 80 * 60, cpus_per_replica=0.5,
    )  # fmt: skip
    serve.run(app, name="thermalloc", route_prefix="/")
    yield port
    serve.shutdown()


def request(port, method, path, body=b"", headers=None, token=TOKEN):
    headers = dict(headers or {})
    if token:
        headers["Authorization"] = f"Bearer {token}"
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=120)
    conn.request(method, path, body=body, headers=headers)
    r = conn.getresponse()
    data = r.read()
    conn.close()
    return r.status, json.loads(data) if data else None


def served_pose(answer):
    return np.array([answer[c] for c in tray.POSE_COLUMNS], dtype=np.float32)


def test_sixteen_concurrent_requests_are_batched_with_the_cli_s_poses(service, sequence):
    paths, want = sequence
    with concurrent.futures.ThreadPoolExecutor(16) as pool:
        answers = list(
            pool.map(lambda p: request(service, "POST", "/pose", p.read_bytes()), paths[:16])
        )
    for p, (status, answer) in zip(paths, answers):
        assert status == 200, answer
        np.testing.assert_allclose(served_pose(answer), want[str(p)], **CLOSE)
    batches = [a["batch"] for _, a in answers]
    assert max(batches) > 1 and max(batches) <= 8, batches


def test_a_frame_the_engine_refuses_fails_only_its_own_request(service, sequence):
    """A frame that decodes but the engine refuses (wider than its 16384-pixel side limit),
    batched with good ones: the good ones are still posed, only it gets the 400."""
    paths, want = sequence
    bad = ("/pose?width=20000&height=1&dtype=uint8", b"\x80" * 20000)
    jobs = [("/pose", p.read_bytes()) for p in paths[:7]]
    jobs.insert(3, bad)
    with concurrent.futures.ThreadPoolExecutor(len(jobs)) as pool:
        answers = list(pool.map(lambda job: request(service, "POST", *job), jobs))
    status, answer = answers.pop(3)
    assert status == 400 and "16384" in answer["error"], (status, answer)
    for p, (status, answer) in zip(paths, answers):
        assert status == 200, answer
        np.testing.assert_allclose(served_pose(answer), want[str(p)], **CLOSE)


def test_raw_pixels_multipart_and_json_lists_give_the_same_poses(service, sequence):
    paths, want = sequence
    pixels = thermalloc.load(str(paths[0]))
    h, w = pixels.shape
    status, answer = request(
        service, "POST", f"/pose?width={w}&height={h}&dtype=uint16", pixels.astype("<u2").tobytes()
    )
    assert status == 200, answer
    np.testing.assert_allclose(served_pose(answer), want[str(paths[0])], **CLOSE)

    boundary = "thermalloc-boundary"
    parts = b"".join(
        f'--{boundary}\r\nContent-Disposition: form-data; name="frame"; filename="{p.name}"\r\n'
        f"Content-Type: image/png\r\n\r\n".encode() + p.read_bytes() + b"\r\n"
        for p in paths[:3]
    )
    body = parts + f"--{boundary}--\r\n".encode()
    headers = {"Content-Type": f"multipart/form-data; boundary={boundary}"}
    status, answer = request(service, "POST", "/poses", body, headers)
    assert status == 200 and len(answer) == 3, answer
    for p, a in zip(paths, answer):
        np.testing.assert_allclose(served_pose(a), want[str(p)], **CLOSE)

    items = [base64.b64encode(paths[1].read_bytes()).decode()]
    items.append({"data": base64.b64encode(pixels.astype("<u2").tobytes()).decode(),
                  "width": w, "height": h, "dtype": "uint16"})  # fmt: skip
    status, answer = request(service, "POST", "/poses", json.dumps(items).encode())
    assert status == 200 and len(answer) == 2, answer
    np.testing.assert_allclose(served_pose(answer[0]), want[str(paths[1])], **CLOSE)
    np.testing.assert_allclose(served_pose(answer[1]), want[str(paths[0])], **CLOSE)


def test_bad_input_401_and_413_are_answered_before_any_engine_work(service, sequence):
    paths, _ = sequence
    png = paths[0].read_bytes()
    status, answer = request(service, "POST", "/pose", b"\x89PNG\r\n\x1a\n truncated")
    assert status == 400 and "cannot decode as PNG or TIFF" in answer["error"], answer
    status, answer = request(service, "POST", "/pose?width=7&height=3&dtype=uint16", b"\0" * 40)
    assert status == 400 and "40 bytes of raw pixels" in answer["error"], answer
    status, answer = request(service, "POST", "/pose?width=7&height=3&dtype=int32", b"\0" * 84)
    assert status == 400 and "expected uint16 or uint8" in answer["error"], answer
    status, answer = request(service, "POST", "/poses", b"[1, 2]")
    assert status == 400 and "frames[0]" in answer["error"], answer
    before = request(service, "GET", "/healthz")[1]
    assert request(service, "POST", "/pose", png, token=None)[0] == 401
    assert request(service, "POST", "/pose", png, token="wrong")[0] == 401
    headers = {"Authorization": f"Token {TOKEN}"}
    assert request(service, "POST", "/pose", png, headers=headers, token=None)[0] == 401
    # Refused unread: not a byte of those bodies was read.
    assert request(service, "GET", "/healthz")[1]["bytes_read"] == before["bytes_read"]
    status, answer = request(service, "POST", "/pose", b"\0" * (2 << 20))
    assert status == 413 and "limit" in answer["error"], answer
    assert request(service, "GET", "/pose")[0] == 405
    assert request(service, "POST", "/nowhere", png)[0] == 404
    # Nothing above reached the engine.
    status, answer = request(service, "GET", "/healthz")
    assert status == 200 and answer["batch"] == 8 and "device" in answer, answer
    assert answer["frames_posed"] == before["frames_posed"], answer
    # Without the token, /healthz says it is up and nothing more.
    assert request(service, "GET", "/healthz", token=None) == (200, {"status": "ok"})
    # The scheme in any case (RFC 7235).
    headers = {"Authorization": f"bEaReR {TOKEN}"}
    assert request(service, "POST", "/pose", png, headers=headers, token=None)[0] == 200


def raw_exchange(port, head: bytes, chunks=(), timeout=60):
    """Sends a request's head and then `chunks` as they are, as far as the server reads them:
    the status line of its answer."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        s.sendall(head)
        for chunk in chunks:
            try:
                s.sendall(chunk)
            except (BrokenPipeError, ConnectionResetError):
                break  # answered and closed before the rest
        answer = b""
        while b"\r\n" not in answer:
            data = s.recv(4096)
            if not data:
                break
            answer += data
    return answer.split(b"\r\n")[0].decode()


def test_a_streamed_body_over_the_limit_is_413(service):
    # Chunked, with no length to refuse it by: counted as it comes.
    head = (
        f"POST /pose HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n"
        "Transfer-Encoding: chunked\r\n\r\n"
    ).encode()
    piece = b"\0" * (256 << 10)
    chunks = [b"%x\r\n" % len(piece) + piece + b"\r\n"] * 8 + [b"0\r\n\r\n"]
    assert " 413 " in raw_exchange(service, head, chunks)


def crafted_png(width, height):
    """A PNG whose header says width × height 16-bit pixels, with 1 MiB of their zeros."""

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    rows = zlib.compress(b"\0" * (1 << 20), 9)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", rows) + chunk(b"IEND", b"")


def test_a_png_whose_header_says_gigapixels_is_413_at_once_and_others_are_answered(service, sequence):
    paths, want = sequence
    bomb = crafted_png(16384, 16384)
    assert len(bomb) < 8192
    # Decoded, it would be 512 MiB: refused by its header in the library too.
    with pytest.raises(thermalloc.FrameTooLargeError, match="over the budget of 16777216"):
        thermalloc.decode(bomb)
    before = request(service, "GET", "/healthz")[1]
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        bombs = [pool.submit(request, service, "POST", "/pose", bomb) for _ in range(3)]
        good = pool.submit(request, service, "POST", "/pose", paths[0].read_bytes())
        for b in bombs:
            status, answer = b.result()
            assert status == 413, answer
            # The service's request budget (24000) is below a frame's: the smaller applies.
            assert "16384×16384 is 268435456 pixels, over the budget of 24000" in answer["error"]
        status, answer = good.result()
    assert status == 200, answer
    np.testing.assert_allclose(served_pose(answer), want[str(paths[0])], **CLOSE)
    after = request(service, "GET", "/healthz")[1]
    # The replica's peak memory did not move by the frame's 512 MiB (nor a tenth of it).
    assert after["max_rss_bytes"] - before["max_rss_bytes"] < 48 << 20, (before, after)
    assert after["frames_posed"] == before["frames_posed"] + 1


def test_a_request_over_its_pixel_budget_is_413(service, sequence):
    paths, _ = sequence
    boundary = "thermalloc-boundary"
    parts = b"".join(
        f'--{boundary}\r\nContent-Disposition: form-data; name="frame"; filename="{p.name}"\r\n'
        f"Content-Type: image/png\r\n\r\n".encode() + p.read_bytes() + b"\r\n"
        for p in paths[:6]
    )
    headers = {"Content-Type": f"multipart/form-data; boundary={boundary}"}
    before = request(service, "GET", "/healthz")[1]
    status, answer = request(service, "POST", "/poses", parts + f"--{boundary}--\r\n".encode(), headers)
    assert status == 413, answer
    assert "more than its budget of 24000 pixels" in answer["error"], answer
    assert request(service, "GET", "/healthz")[1]["frames_posed"] == before["frames_posed"]
    status, answer = request(service, "POST", "/pose?width=5000&height=5000&dtype=uint8", b"\0" * 64)
    assert status == 413 and "over the budget of" in answer["error"], answer


def test_deeply_nested_json_and_bad_authorization_headers_are_refused():
    with pytest.raises(tserve.BadRequest, match="nested too deeply") as e:
        tserve.json_frames(b"[" * 100_000 + b"]" * 100_000)
    assert e.value.status == 400
    assert tserve.authorized("Bearer abc", "abc") and tserve.authorized("bearer  abc ", "abc")
    assert tserve.authorized(None, None) and tserve.authorized("anything", None)
    for header in (None, "", "abc", "Bearer", "Bearer abd", "Basic abc", "Bearerabc"):
        assert not tserve.authorized(header, "abc"), header


def test_the_serve_command_refuses_a_public_address_without_a_token():
    run = subprocess.run(
        [sys.executable, "-m", "thermalloc.serve", "--weights", str(WEIGHTS),
         "--host", "0.0.0.0"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert run.returncode == 2, run.stderr
    assert "--host 0.0.0.0 without a token" in run.stderr and "--insecure" in run.stderr


def test_the_serve_command_serves_until_stopped(cluster, sequence):
    paths, want = sequence
    serve.shutdown()  # the command starts its own Serve on the module's cluster
    port = free_port()
    env = dict(os.environ, THERMALLOC_TEST_TOKEN=TOKEN)
    proc = subprocess.Popen(
        [sys.executable, "-m", "thermalloc.serve", "--weights", str(WEIGHTS), "--port", str(port),
         "--token-env", "THERMALLOC_TEST_TOKEN", "--cpus-per-replica", "0.5",
         "--address", cluster],
        env=env, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    lines = queue.Queue()

    def pump():  # drains the pipe too, so Ray's logs never block the service
        for line in proc.stderr:
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    try:
        line, deadline = "", time.monotonic() + 240
        while "serving on" not in line:
            line = lines.get(timeout=max(0.1, deadline - time.monotonic()))
        assert f"serving on http://127.0.0.1:{port}" in line
        status, answer = request(port, "POST", "/pose", paths[5].read_bytes())
        assert status == 200, answer
        np.testing.assert_allclose(served_pose(answer), want[str(paths[5])], **CLOSE)
        assert request(port, "POST", "/pose", paths[5].read_bytes(), token=None)[0] == 401
    finally:
        proc.terminate()
        assert proc.wait(timeout=60) == 0

