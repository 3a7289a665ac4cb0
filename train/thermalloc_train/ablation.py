"""`python -m thermalloc_train ablation`: the paper's comparisons (Tables II–V) on your data.
Every system of the contract's §6 is trained on the same sequences with the same recipe and
budget, evaluated by `thermalloc eval` (§5: median and mean errors), timed by `thermalloc bench`,
and written as one table (`ablation.md`, `ablation.json`)."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess

# (the paper's table, the row, the config fields the row changes).
SYSTEMS = [
    ("II", "PoseNet (ResNet-34)", {"architecture": "posenet"}),
    ("II", "AtLoc (ResNet-34)", {"architecture": "atloc"}),
    ("II–V", "ThermalLoc (EfficientNet-B0, Shape-First)", {}),
    ("III", "ThermalLoc, depth 1", {"depth": 1}),
    ("III", "ThermalLoc, depth 3", {"depth": 3}),
    ("IV", "ResNet-based (ResNet-34, Shape-First)", {"backbone": "resnet34"}),
    ("IV", "EfficientNet-only (no transformer)", {"bridge": "none"}),
    ("V", "Patch-First", {"bridge": "patch_first"}),
    ("V", "ViNT-like (one pooled token)", {"bridge": "pooled"}),
]


def slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name.lower()).strip("_")


def add_parser(sub):
    from .fit import add_recipe

    a = sub.add_parser("ablation", help="train, evaluate and time every system of §6 on the same data")
    add_recipe(a, epochs=10)
    a.add_argument("--out", required=True, help="folder for the weights, the evaluations and the table")
    a.add_argument("--systems", default="", help="comma-separated row numbers (1-based) to run; all by default")
    a.add_argument("--thermalloc", default=None,
                   help="the engine's binary (default: THERMALLOC_BIN, `thermalloc` on PATH, or this "
                        "checkout's target/release/thermalloc)")
    a.add_argument("--bench-batch", type=int, default=8)
    a.add_argument("--reuse", action="store_true", help="keep weights already trained in --out")


def engine_binary(given: str | None) -> str:
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    for path in [given, os.environ.get("THERMALLOC_BIN"), shutil.which("thermalloc"),
                 os.path.join(root, "target", "release", "thermalloc")]:
        if path and os.path.exists(path):
            return path
    raise SystemExit("ablation: no thermalloc binary; build one (cargo build --release) or pass --thermalloc")


def engine_json(binary: str, args: list[str]) -> dict:
    out = subprocess.run([binary, *args], check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


def run(a):
    from .fit import fit

    binary = engine_binary(a.thermalloc)
    os.makedirs(a.out, exist_ok=True)
    shared = json.loads(a.config)
    chosen = [int(i) - 1 for i in a.systems.split(",") if i.strip()] or range(len(SYSTEMS))
    rows = []
    for i in chosen:
        table, name, fields = SYSTEMS[i]
        key = slug(name)
        weights = os.path.join(a.out, f"{key}.safetensors")
        cfg = {**shared, **fields}
        print(f"== {name}: {json.dumps(cfg)}", flush=True)
        trained = {}
        if not (a.reuse and os.path.exists(weights)):
            trained = fit(argparse.Namespace(**{**vars(a), "config": json.dumps(cfg), "out": weights}))
        eval_dir = os.path.join(a.out, key)
        subprocess.run([binary, "eval", "--weights", weights, "--dataset", a.val, "--out", eval_dir],
                       check=True, capture_output=True, text=True)
        with open(os.path.join(eval_dir, "summary.json")) as f:
            summary = json.load(f)["average"]
        bench = engine_json(binary, ["bench", "--weights", weights, "--batch", str(a.bench_batch),
                                     "--frames", str(8 * a.bench_batch), "--json"])
        rows.append({"table": table, "system": name, "config": cfg, "weights": weights,
                     "median_position_m": summary["median_position_m"],
                     "median_rotation_deg": summary["median_rotation_deg"],
                     "mean_position_m": summary["mean_position_m"],
                     "mean_rotation_deg": summary["mean_rotation_deg"],
                     "frames": summary["frames"],
                     "frames_per_second": bench["frames_per_second"],
                     "gflop_per_frame": bench["gflop_per_frame"],
                     "adapter": bench["adapter"], "batch": bench["batch"], **trained})
        print(f"   {render_row(rows[-1])}", flush=True)
        write(a.out, rows)
    print(render(rows))


HEADER = ("| table | system | median position | median rotation | mean position | mean rotation "
          "| GFLOP/frame | engine frames/s |\n|---|---|---|---|---|---|---|---|")


def render_row(r: dict) -> str:
    return (f"| {r['table']} | {r['system']} | {r['median_position_m']:.2f} m | {r['median_rotation_deg']:.2f}° "
            f"| {r['mean_position_m']:.2f} m | {r['mean_rotation_deg']:.2f}° | {r['gflop_per_frame']:.3f} "
            f"| {r['frames_per_second']:.1f} |")


def render(rows: list[dict]) -> str:
    lines = [HEADER, *map(render_row, rows)]
    if rows:
        r = rows[0]
        lines.append(f"\n{r['frames']} evaluation frames; engine frames/s at batch {r['batch']} on {r['adapter']}.")
    return "\n".join(lines) + "\n"


def write(out: str, rows: list[dict]):
    with open(os.path.join(out, "ablation.json"), "w") as f:
        json.dump(rows, f, indent=2)
    with open(os.path.join(out, "ablation.md"), "w") as f:
        f.write(render(rows))
