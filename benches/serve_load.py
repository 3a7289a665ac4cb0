"""Load on the pose service, as Triton's perf_analyzer does it: N concurrent clients, each
posting frames back to back, at each concurrency, measured over three windows of T seconds
after a warm-up. Throughput counts the requests that complete inside a window (whenever they
started), averaged over the windows, which must agree within 10 % ("stable", as
perf_analyzer's stability check); Little's law (concurrency ÷ mean latency) is reported beside
it as a cross-check. Latency percentiles are of the requests completed in the windows; the mean
batch counts each batch the service formed once (requests ÷ batches), not once per request.

    python benches/serve_load.py --weights W [--concurrency 1 4 8] [--seconds 10]
    python benches/serve_load.py --url http://host:8000 --frames DIR   # a running service

Without ``--url`` it starts ``python -m thermalloc.serve`` on a local Ray (its own, in a
private folder) and stops it after. Frames: PNGs of ``--frames``, else a synthetic sequence at
the weights' input size rendered by ``thermalloc synth``. Exits non-zero when any request fails.
"""

import argparse
import http.client
import json
import os
import pathlib
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse

ROOT = pathlib.Path(__file__).resolve().parents[1]
BIN = os.environ.get("THERMALLOC_BIN", str(ROOT / "target" / "release" / "thermalloc"))


def parse():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--url", help="a running service (default: start one with --weights)")
    p.add_argument("--weights", help="the model to serve when no --url is given")
    p.add_argument("--frames", help="a folder of PNG frames to post (default: synthetic)")
    p.add_argument("--concurrency", type=int, nargs="+", default=[1, 4, 8])
    p.add_argument("--seconds", type=float, default=10.0, help="each of the three windows")
    p.add_argument("--warmup", type=float, default=2.0, help="seconds of load before measuring")
    p.add_argument("--max-batch", type=int, help="the started service's --max-batch")
    p.add_argument("--batch-wait-ms", type=float, default=10.0)
    p.add_argument("--token-env", help="the variable holding the bearer token to send")
    p.add_argument("--json", action="store_true", help="print the rows as JSON too")
    return p.parse_args()


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def input_size(weights):
    """(width, height) the model takes (§2 of the contract, resolved)."""
    import thermalloc

    config = thermalloc.Engine(weights, backend="cpu").config
    return config["input_width"], config["input_height"]


def synthetic_frames(weights, folder):
    width, height = input_size(weights)
    subprocess.run(
        [BIN, "synth", "--out", folder, "--frames", "16", "--width", str(width),
         "--height", str(height)],
        check=True, capture_output=True,
    )  # fmt: skip
    return os.path.join(folder, "frames")


def start_service(a, port, folder):
    """`python -m thermalloc.serve` on its own local Ray; returns the process once it serves."""
    env = dict(os.environ, RAY_TMPDIR=folder)
    env.pop("RAY_ADDRESS", None)
    cmd = [sys.executable, "-m", "thermalloc.serve", "--weights", a.weights, "--port", str(port),
           "--batch-wait-ms", str(a.batch_wait_ms)]  # fmt: skip
    if a.max_batch:
        cmd += ["--max-batch", str(a.max_batch)]
    if a.token_env:
        cmd += ["--token-env", a.token_env]
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)
    for line in proc.stderr:
        if "serving on" in line:
            threading.Thread(target=proc.stderr.read, daemon=True).start()
            return proc
    raise SystemExit(f"serve_load: the service did not start (exit {proc.wait()})")


WINDOWS = 3
STABLE = 0.10


class Client(threading.Thread):
    """One connection posting frames back to back until `stop`; each answered request's end
    time, latency and batch."""

    def __init__(self, url, bodies, headers, stop):
        super().__init__(daemon=True)
        self.url, self.bodies, self.headers = url, bodies, headers
        self.stop = stop
        self.done, self.failures = [], []

    def run(self):
        conn = http.client.HTTPConnection(self.url.hostname, self.url.port, timeout=300)
        i = 0
        while not self.stop.is_set():
            body = self.bodies[i % len(self.bodies)]
            i += 1
            start = time.perf_counter()
            try:
                conn.request("POST", "/pose", body=body, headers=self.headers)
                r = conn.getresponse()
                data = r.read()
            except (OSError, http.client.HTTPException) as e:
                self.failures.append(str(e))
                conn.close()
                conn = http.client.HTTPConnection(self.url.hostname, self.url.port, timeout=300)
                continue
            end = time.perf_counter()
            if r.status != 200:
                self.failures.append(f"{r.status}: {data[:200]!r}")
                continue
            self.done.append((end, end - start, json.loads(data)["batch"]))
        conn.close()


def percentile(sorted_values, q):
    if not sorted_values:
        return float("nan")
    k = min(len(sorted_values) - 1, max(0, round(q * (len(sorted_values) - 1))))
    return sorted_values[k]


def measure(url, bodies, headers, concurrency, seconds, warmup):
    start = time.perf_counter() + warmup
    windows = [(start + k * seconds, start + (k + 1) * seconds) for k in range(WINDOWS)]
    stop = threading.Event()
    clients = [Client(url, bodies, headers, stop) for _ in range(concurrency)]
    for c in clients:
        c.start()
    time.sleep(warmup + WINDOWS * seconds)
    stop.set()
    for c in clients:
        c.join()
    done = [d for c in clients for d in c.done if start <= d[0] < windows[-1][1]]
    per_window = [sum(1 for d in done if lo <= d[0] < hi) / seconds for lo, hi in windows]
    throughput = sum(per_window) / len(per_window)
    lat = sorted(d[1] for d in done)
    batches = [d[2] for d in done]
    mean_latency = sum(lat) / len(lat) if lat else float("nan")
    return {
        "concurrency": concurrency,
        "requests": len(done),
        "throughput_per_s": throughput,
        "windows_per_s": per_window,
        "stable": bool(done) and max(abs(w - throughput) for w in per_window) <= STABLE * throughput,
        "littles_law_per_s": concurrency / mean_latency if lat else float("nan"),
        "p50_ms": 1e3 * percentile(lat, 0.50),
        "p90_ms": 1e3 * percentile(lat, 0.90),
        "p99_ms": 1e3 * percentile(lat, 0.99),
        # A batch of b frames answers b requests: requests ÷ batches counts each batch once.
        "mean_batch": len(batches) / sum(1 / b for b in batches) if batches else float("nan"),
        "max_batch": max(batches, default=0),
        "failures": [f for c in clients for f in c.failures][:5],
    }


def main():
    a = parse()
    if not a.url and not a.weights:
        raise SystemExit("serve_load: give --url of a running service, or --weights to start one")
    with tempfile.TemporaryDirectory(prefix="ray-", dir="/tmp") as folder:
        frames = a.frames or synthetic_frames(a.weights, os.path.join(folder, "synth"))
        bodies = [p.read_bytes() for p in sorted(pathlib.Path(frames).glob("*.png"))]
        if not bodies:
            raise SystemExit(f"serve_load: no PNG frames in {frames}")
        proc = None
        url = a.url
        if not url:
            port = free_port()
            proc = start_service(a, port, folder)
            url = f"http://127.0.0.1:{port}"
        headers = {"Content-Type": "image/png"}
        if a.token_env:
            headers["Authorization"] = f"Bearer {os.environ[a.token_env]}"
        try:
            parsed = urllib.parse.urlparse(url)
            rows = [measure(parsed, bodies, headers, c, a.seconds, a.warmup) for c in a.concurrency]
        finally:
            if proc is not None:
                proc.terminate()
                proc.wait(timeout=120)
    print(f"{url}, {len(bodies)} frames of {len(bodies[0])} bytes, "
          f"{WINDOWS} windows of {a.seconds:g} s per level")
    print("| concurrency | requests/s | stable | Little's law | p50 ms | p90 ms | p99 ms | mean batch | max batch |")
    print("|---:|---:|:---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['concurrency']} | {r['throughput_per_s']:.2f} | "
            f"{'yes' if r['stable'] else 'no'} | {r['littles_law_per_s']:.2f} | {r['p50_ms']:.0f} | "
            f"{r['p90_ms']:.0f} | {r['p99_ms']:.0f} | {r['mean_batch']:.2f} | {r['max_batch']} |"
        )
    if a.json:
        print(json.dumps(rows, indent=1))
    failed = [r for r in rows if r["failures"] or r["requests"] == 0]
    for r in failed:
        print(f"concurrency {r['concurrency']}: failures {r['failures']}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
