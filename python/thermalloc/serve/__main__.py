"""``python -m thermalloc.serve --weights W``: the pose service on a local Ray (or the cluster at
``--address``), until interrupted."""

import argparse
import ipaddress
import os
import signal
import socket
import sys
import time

import thermalloc


def parse(argv):
    p = argparse.ArgumentParser(prog="python -m thermalloc.serve", description=__doc__)
    p.add_argument("--weights", required=True)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--replicas", type=int, default=1)
    p.add_argument("--max-batch", type=int, help="requests per engine call (default: its capacity)")
    p.add_argument("--batch-wait-ms", type=float, default=10.0)
    p.add_argument("--token-env", help="the environment variable holding the bearer token")
    p.add_argument(
        "--insecure",
        action="store_true",
        help="serve a non-loopback address without a token (anyone who reaches it can use it)",
    )
    p.add_argument("--max-body-mb", type=float, default=64.0)
    p.add_argument(
        "--max-pixels", type=int, default=thermalloc.DEFAULT_MAX_PIXELS,
        help="the most pixels a frame may decode to (a header saying more is 413 at once)",
    )  # fmt: skip
    p.add_argument(
        "--max-request-pixels", type=int,
        help="the most pixels a request's frames may decode to together (default: 4 frames' worth)",
    )  # fmt: skip
    p.add_argument("--backend", choices=("gpu", "cpu"), default="gpu")
    p.add_argument("--precision", choices=("f32", "f16"), default="f32")
    p.add_argument("--cpus-per-replica", type=float, default=1.0)
    p.add_argument("--gpus-per-replica", type=float, default=0)
    p.add_argument("--address", help="an existing Ray cluster (default: a local one)")
    return p.parse_args(argv)


def loopback(host: str) -> bool:
    """Whether every address `host` names is this machine's loopback."""
    try:
        infos = socket.getaddrinfo(host, None)
    except socket.gaierror:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


def stop(signum, frame):
    raise KeyboardInterrupt


def main(argv=None):
    a = parse(sys.argv[1:] if argv is None else argv)
    import ray
    from ray import serve

    import thermalloc.serve as tserve

    token = None
    if a.token_env:
        token = os.environ.get(a.token_env)
        if not token:
            print(f"thermalloc.serve: error: ${a.token_env} is empty or unset", file=sys.stderr)
            return 2
    if token is None and not a.insecure and not loopback(a.host):
        print(
            f"thermalloc.serve: error: --host {a.host} without a token would let anyone who "
            "reaches it use the engine: give --token-env VAR, or --insecure",
            file=sys.stderr,
        )
        return 2
    try:
        app = tserve.app(
            a.weights,
            replicas=a.replicas,
            max_batch=a.max_batch,
            batch_wait_ms=a.batch_wait_ms,
            token=token,
            max_body_bytes=int(a.max_body_mb * (1 << 20)),
            max_pixels=a.max_pixels,
            max_request_pixels=a.max_request_pixels,
            backend=a.backend,
            precision=a.precision,
            cpus_per_replica=a.cpus_per_replica,
            gpus_per_replica=a.gpus_per_replica,
        )
    except (thermalloc.ThermallocError, ValueError) as e:
        print(f"thermalloc.serve: error: {e}", file=sys.stderr)
        return 2
    ray.init(address=a.address or "local", log_to_driver=False)
    # A service stopped by its supervisor (SIGTERM) shuts Serve and Ray down as Ctrl-C does;
    # set after ray.init, whose own handler aborts the process.
    signal.signal(signal.SIGTERM, stop)
    try:
        serve.start(http_options={"host": a.host, "port": a.port})
        serve.run(app, name="thermalloc", route_prefix="/")
        print(f"thermalloc.serve: serving on http://{a.host}:{a.port}", file=sys.stderr, flush=True)
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        serve.shutdown()
        ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
