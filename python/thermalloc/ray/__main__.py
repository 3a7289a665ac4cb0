"""``python -m thermalloc.ray relocalize --weights W --input DIR|GLOB --output DIR``: an archive
relocalized on a local Ray (or the cluster at ``--address``), poses written as Parquet or CSV."""

import argparse
import sys
import time

import thermalloc


def parse(argv):
    p = argparse.ArgumentParser(prog="python -m thermalloc.ray", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("relocalize", help="the pose of every frame of an archive")
    r.add_argument("--weights", required=True)
    r.add_argument(
        "--input",
        required=True,
        nargs="+",
        help="frames: PNG/TIFF files, folders, FLIR recordings, bags or globs (quoted)",
    )
    r.add_argument("--output", required=True, help="a folder, written one file per block")
    r.add_argument("--format", choices=("parquet", "csv"), default="parquet")
    r.add_argument("--actors", type=int, help="engines (default: one per GPU asked, else one)")
    r.add_argument("--gpus-per-actor", type=float, default=0)
    r.add_argument("--cpus-per-actor", type=float, default=1.0)
    r.add_argument("--batch-size", type=int, help="frames per engine call (default 8)")
    r.add_argument("--precision", choices=("f32", "f16"), default="f32")
    r.add_argument("--filter", action="store_true", help="smooth the poses in frame order")
    r.add_argument("--address", help="an existing Ray cluster (default: a local one)")
    return p.parse_args(argv)


def main(argv=None):
    a = parse(sys.argv[1:] if argv is None else argv)
    import ray

    import thermalloc.ray as tray

    ray.init(address=a.address or "local", log_to_driver=False)
    try:
        start = time.perf_counter()
        ds = tray.relocalize(
            a.input,
            a.weights,
            actors=a.actors,
            gpus_per_actor=a.gpus_per_actor,
            cpus_per_actor=a.cpus_per_actor,
            batch_size=a.batch_size,
            precision=a.precision,
            filter=a.filter,
        ).materialize()
        if a.format == "parquet":
            ds.write_parquet(a.output)
        else:
            ds.write_csv(a.output)
        secs = time.perf_counter() - start
        frames = ds.count()
        failed = ds.filter(lambda row: row["error"] is not None).count()
        print(
            f"thermalloc.ray: {frames} frames ({failed} failed) in {secs:.1f} s, "
            f"{frames / secs:.2f} frames/s, written to {a.output}",
            file=sys.stderr,
        )
    except thermalloc.ThermallocError as e:
        print(f"thermalloc.ray: error: {e}", file=sys.stderr)
        return 1
    finally:
        ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
