"""What Ray Serve's HTTP proxy holds of a streamed body: starts `python -m thermalloc.serve`
(tiny weights, a 1 MiB body limit) on a Ray of its own, sends a chunked 1 GiB upload, and
prints the proxy's peak RSS while it streams, the time the upload took and the answer.

    python benches/serve_proxy_body.py [--mib 1024]
"""

import argparse
import os
import pathlib
import socket
import subprocess
import sys
import tempfile
import threading
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]


def rss_mib(title: str) -> dict:
    """The resident memory of each process whose command line holds `title` (Ray names its
    actors' processes ray::ActorName)."""
    out = subprocess.run(["ps", "-eo", "pid,rss,args"], capture_output=True, text=True).stdout
    rows = [line.split(None, 2) for line in out.splitlines()[1:]]
    return {pid: int(rss) >> 10 for pid, rss, args in rows if title in args}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--mib", type=int, default=1024, help="the upload's size")
    a = p.parse_args()
    port = free_port()
    env = dict(os.environ, THERMALLOC_TUNE="off", RAY_TMPDIR=tempfile.mkdtemp(prefix="ray-", dir="/tmp"))
    env.pop("RAY_ADDRESS", None)
    service = subprocess.Popen(
        [sys.executable, "-m", "thermalloc.serve", "--weights", str(ROOT / "weights-fixtures" / "tiny.safetensors"),
         "--port", str(port), "--max-body-mb", "1", "--cpus-per-replica", "0.5"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True,
    )  # fmt: skip
    try:
        for line in service.stdout:
            if "serving on" in line:
                break
        before = rss_mib("ProxyActor")
        peak, done = dict(before), threading.Event()

        def watch():
            while not done.is_set():
                for pid, mib in rss_mib("ProxyActor").items():
                    peak[pid] = max(peak.get(pid, 0), mib)
                time.sleep(0.2)

        watcher = threading.Thread(target=watch)
        watcher.start()
        piece = b"\0" * (1 << 20)
        sent, start = 0, time.time()
        with socket.create_connection(("127.0.0.1", port), timeout=120) as s:
            s.sendall(b"POST /pose HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n")
            try:
                for _ in range(a.mib):
                    s.sendall(b"%x\r\n" % len(piece) + piece + b"\r\n")
                    sent += len(piece)
                s.sendall(b"0\r\n\r\n")
            except (BrokenPipeError, ConnectionResetError):
                pass  # answered and closed before the rest
            answer = s.recv(200).split(b"\r\n")[0].decode()
        took = time.time() - start
        done.set()
        watcher.join()
        print(f"sent {sent >> 20} MiB in {took:.1f} s, answered {answer!r}")
        print(f"proxy RSS before {before} MiB, peak {peak} MiB")
    finally:
        service.terminate()
        service.wait(timeout=120)
    return 0


if __name__ == "__main__":
    sys.exit(main())
