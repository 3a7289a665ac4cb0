"""The one-call GPU benchmark behind benches/gpu.sh: the engine's `bench --json` and the same
weights in PyTorch (train/'s module) on the same machine, as one table and one JSON file.

Engine rows time raw frames in, poses out (upload and preprocessing included); PyTorch rows time
the network on frames already preprocessed on the device, so they are the more generous."""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "train"))

FULL = {"batches": [1, 8, 64], "precisions": ["f32", "f16"], "frames": {1: 64, 8: 128, 64: 512}}
QUICK = {"batches": [1, 8], "precisions": ["f32", "f16"], "frames": {1: 8, 8: 16}}


def engine_bench(binary: str, weights: Path, batch: int, frames: int, precision: str,
                 profile: bool = False, env: dict | None = None) -> dict:
    cmd = [binary, "bench", "--weights", str(weights), "--batch", str(batch), "--frames",
           str(frames), "--precision", precision, "--json"]
    if profile:
        cmd.append("--profile")
    run = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **(env or {})})
    if run.returncode != 0:
        return {"error": run.stderr.strip().splitlines()[-1] if run.stderr.strip() else "failed"}
    return json.loads(run.stdout)


def torch_rows(weights: Path, batches: list[int], quick: bool) -> tuple[str, list[dict]]:
    import torch
    from thermalloc_train.model import load

    device = "cuda" if torch.cuda.is_available() else "cpu"
    name = torch.cuda.get_device_name(0) if device == "cuda" else f"CPU ({os.cpu_count()} threads)"
    model = load(str(weights), dropout=0.0).eval().to(device)
    cfg = model.cfg
    rows = []

    def timed(fn, x, label, batch):
        with torch.inference_mode():
            for _ in range(3):
                fn(x)
            if device == "cuda":
                torch.cuda.synchronize()
            runs = 5 if quick else 20
            start = time.perf_counter()
            for _ in range(runs):
                fn(x)
            if device == "cuda":
                torch.cuda.synchronize()
            seconds = (time.perf_counter() - start) / runs
        rows.append({"system": f"PyTorch {label}", "batch": batch,
                     "ms_per_frame": seconds * 1e3 / batch, "frames_per_second": batch / seconds})

    for batch in batches:
        x = torch.randn(batch, 3, cfg.input_height, cfg.input_width, device=device)
        timed(model, x, "eager fp32", batch)
        if device == "cuda":
            half = model.to(memory_format=torch.channels_last)
            xc = x.to(memory_format=torch.channels_last)

            def autocast(v):
                with torch.autocast("cuda", dtype=torch.float16):
                    return half(v)

            timed(autocast, xc, "eager fp16 autocast channels_last", batch)
            model = model.to(memory_format=torch.contiguous_format)
            try:
                compiled = torch.compile(model)
                timed(compiled, x, "torch.compile fp32", batch)
            except Exception as e:  # noqa: BLE001 (compile fails in many ways; the row says so)
                rows.append({"system": "PyTorch torch.compile fp32", "batch": batch,
                             "error": str(e).splitlines()[0]})
        else:
            rows.append({"system": "PyTorch eager fp16 autocast channels_last", "batch": batch,
                         "error": "CUDA only"})
            if quick:
                rows.append({"system": "PyTorch torch.compile fp32", "batch": batch,
                             "error": "skipped in --quick on the CPU (minutes of compiling)"})
    return name, rows


def systems_table(binary: str, work: Path, batch: int, frames: int) -> list[dict]:
    """Every system of the paper's tables (the ablation's rows) at 270×480 with random weights:
    the engine at `batch` in f32, and PyTorch eager fp32 on the same weights."""
    from thermalloc_train.ablation import SYSTEMS, slug

    rows = []
    for table, name, fields in SYSTEMS:
        if fields.get("bridge") == "patch_first":
            fields = {**fields, "patch_size": [3, 3]}
        subprocess.run([binary, "fixtures", "--config", json.dumps(fields), "--name", slug(name),
                        "--out", str(work)], check=True, stdout=subprocess.DEVNULL)
        weights = work / f"{slug(name)}.safetensors"
        r = engine_bench(binary, weights, batch, frames, "f32")
        row = {"table": table, "system": name, "config": fields, **{k: r.get(k) for k in (
            "frames_per_second", "ms_per_frame_median", "gflop_per_frame", "gflops_per_second",
            "batch_requested", "batch", "frames_timed", "dispatches", "adapter", "error")}}
        device, torch_results = torch_rows(weights, [batch], quick=True)
        eager = next((t for t in torch_results if t["system"] == "PyTorch eager fp32"), {})
        row.update(torch_device=device, torch_ms_per_frame=eager.get("ms_per_frame"))
        rows.append(row)
        print(f"{table:<5} {name:<44} {row['gflop_per_frame'] or 0:>8.3f} GFLOP "
              f"{row['frames_per_second'] or 0:>8.2f} frames/s (batch {row['batch']}) "
              f"{row['gflops_per_second'] or 0:>7.1f} GFLOP/s; PyTorch eager "
              f"{eager.get('ms_per_frame', float('nan')):.1f} ms/frame on {device}", flush=True)
    return rows


def roofline_table(profile: dict) -> str:
    """`bench --profile`'s kernels against the adapter's roofline, the slowest first."""
    def roof(entry: dict) -> str:
        f = entry.get("roofline_fraction")
        return f"{100 * f:6.1f}%" if f is not None else "      -"

    lines = [f"{'kernel':<22} {'ms':>9} {'share':>7} {'GFLOP/s':>10} {'GB/s':>9} {'FLOP/B':>8} {'roof':>7}"]
    for k in profile["families"]:
        lines.append(f"{k['kernel']:<22} {k['ms']:>9.3f} {100 * k['share']:>6.1f}% {k['gflops']:>10.2f} "
                     f"{k['gbps']:>9.2f} {k['intensity']:>8.2f} {roof(k)}")
    lines.append(f"{'all':<22} {profile['gpu_ms_total']:>9.3f} {100.0:>6.1f}% {profile['gflops']:>10.2f} "
                 f"{profile['gbps']:>9.2f} {profile['intensity']:>8.2f} {roof(profile)}")
    bound = profile.get("roofline_ms")
    if bound is not None:
        lines.append(f"{'every op at its roof':<22} {bound:>9.3f} {100 * bound / profile['gpu_ms_total']:>6.1f}%")
    return "\n".join(lines)


MBCONV_FRONT = re.compile(r"^(block\d+)\.(expand|depthwise|se\.mean|mbconv)$")


def mbconv_table(unfused: dict, fused: dict) -> str:
    """Per expanding block, the front half's GPU ms and bytes (expand, depthwise and SE mean
    unfused; the fused kernel and its pool) from two profiles of the same batch, and the
    frame's bytes moved in each."""
    def fronts(profile: dict) -> dict:
        blocks = {}
        for op in profile["ops"]:
            m = MBCONV_FRONT.match(op["op"])
            if m:
                ms, size = blocks.get(m.group(1), (0.0, 0))
                blocks[m.group(1)] = (ms + op["ms"], size + op["bytes"])
        return blocks
    fused_blocks = {op["op"].split(".")[0] for op in fused["ops"] if op["op"].endswith(".mbconv")}
    before, after = fronts(unfused), fronts(fused)
    mib = 1 / (1 << 20) / unfused["batch"]
    lines = [f"{'MBConv front':<12} {'unfused ms':>10} {'fused ms':>9} {'× faster':>8} "
             f"{'unfused MiB':>11} {'fused MiB':>9}"]
    for name in sorted(fused_blocks, key=lambda b: int(b[5:])):
        (u_ms, u_b), (f_ms, f_b) = before[name], after[name]
        lines.append(f"{name:<12} {u_ms:>10.3f} {f_ms:>9.3f} {u_ms / f_ms:>8.2f} "
                     f"{u_b * mib:>11.2f} {f_b * mib:>9.2f}")
    lines.append(f"{'frame':<12} {unfused['gpu_ms_total']:>10.3f} {fused['gpu_ms_total']:>9.3f} "
                 f"{unfused['gpu_ms_total'] / fused['gpu_ms_total']:>8.2f} "
                 f"{unfused['bytes'] * mib:>11.2f} {fused['bytes'] * mib:>9.2f}")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="the tiny config at batch 1 and 8")
    ap.add_argument("--systems", action="store_true",
                    help="only the table of §6's systems at 270×480, batch 8 (the full run ends with it)")
    ap.add_argument("--bin", default=str(ROOT / "target" / "release" / "thermalloc"))
    args = ap.parse_args()
    if args.systems:
        rows = systems_table(args.bin, Path(tempfile.mkdtemp(prefix="thermalloc-systems-")), 8, 16)
        out = os.environ.get("OUT")
        if out:
            (Path(out) / "systems_bench.json").write_text(json.dumps(rows, indent=2))
        failed = [r for r in rows if r.get("error")]
        for r in failed:
            print(f"error: {r['system']}: {r['error']}", file=sys.stderr)
        sys.exit(1 if failed else 0)
    plan = QUICK if args.quick else FULL
    work = Path(tempfile.mkdtemp(prefix="thermalloc-gpu-bench-"))
    if args.quick:
        weights = ROOT / "weights-fixtures" / "tiny.safetensors"
    else:
        subprocess.run([args.bin, "fixtures", "--default", "--out", str(work)], check=True,
                       stdout=subprocess.DEVNULL)
        weights = work / "default.safetensors"

    engine = []
    adapter = None
    for precision in plan["precisions"]:
        for batch in plan["batches"]:
            r = engine_bench(args.bin, weights, batch, plan["frames"][batch], precision)
            row = {"system": f"thermalloc {precision}", "batch": batch}
            if "error" in r:
                row["error"] = r["error"]
            else:
                adapter = r["adapter"]
                # The frames each timed submission ran: fewer than asked where the adapter caps.
                row.update(batch=r["batch"], batch_requested=r["batch_requested"],
                           frames_timed=r["frames_timed"],
                           frames_per_second=r["frames_per_second"],
                           ms_per_frame=r["ms_per_frame_median"],
                           gflop_per_frame=r["gflop_per_frame"], dispatches=r["dispatches"],
                           variants=r["variants"], peak_fraction=r.get("peak_fraction"))
            engine.append(row)
    profile = engine_bench(args.bin, weights, 8, 16, "f32", profile=True)
    # The fused MBConv front against the five-dispatch one, block by block (batch 8, f32).
    fused = engine_bench(args.bin, weights, 8, 16, "f32", profile=True,
                         env={"THERMALLOC_MBCONV": "fused"})
    gflop = next((r["gflop_per_frame"] for r in engine if "gflop_per_frame" in r), None)

    device, torch_results = torch_rows(weights, plan["batches"], args.quick)
    rows = engine + torch_results
    eager = {r["batch"]: r["ms_per_frame"] for r in torch_results
             if r["system"] == "PyTorch eager fp32" and "ms_per_frame" in r}
    for r in rows:
        if "ms_per_frame" in r:
            r["device"] = adapter if r["system"].startswith("thermalloc") else device
            if gflop is not None:
                r["tflops_per_second"] = gflop * 1e-3 * r["frames_per_second"]
            if r["batch"] in eager:
                r["speedup_vs_torch_eager_fp32"] = eager[r["batch"]] / r["ms_per_frame"]

    print(f"weights {weights.name}, {gflop:.3f} GFLOP per frame; engine on {adapter}, "
          f"PyTorch on {device}")
    print(f"{'system':<44} {'batch':>5} {'frames/s':>10} {'ms/frame':>9} {'TFLOP/s':>8} "
          f"{'× eager':>8}  device")
    for r in rows:
        if "error" in r:
            print(f"{r['system']:<44} {r['batch']:>5}  ({r['error']})")
            continue
        ratio = r.get("speedup_vs_torch_eager_fp32")
        print(f"{r['system']:<44} {r['batch']:>5} {r['frames_per_second']:>10.1f} "
              f"{r['ms_per_frame']:>9.3f} {r.get('tflops_per_second', 0):>8.3f} "
              f"{ratio if ratio is not None else float('nan'):>8.2f}  {r['device']}")
    peaks = profile.get("peaks")
    if peaks:
        f16 = peaks.get("fma_f16_gflops")
        print(f"adapter peaks (thermalloc peaks): f32 multiply-add {peaks['fma_f32_gflops']:.1f} GFLOP/s, "
              f"f16 {'%.1f GFLOP/s' % f16 if f16 else 'none'}, copy {peaks['copy_gbps']:.1f} GB/s, "
              f"texture {peaks['texture_gbps']:.1f} GB/s, {peaks['dispatch_us']:.1f} µs a dispatch")
    if "profile" in profile and profile["profile"]:
        p = profile["profile"]
        print(f"profile (f32, batch {p['batch']}): {profile['dispatches']} dispatches, "
              f"{p['gpu_ms_total']:.2f} GPU ms per batch")
        print(roofline_table(p))
        if fused.get("profile"):
            print("MBConv blocks' front half, unfused against fused (GPU ms per batch of "
                  f"{p['batch']}; bytes moved per frame):")
            print(mbconv_table(p, fused["profile"]))
    systems = [] if args.quick else systems_table(args.bin, work, 8, 128)
    report = {"quick": args.quick, "weights": weights.name, "gflop_per_frame": gflop,
              "adapter": adapter, "torch_device": device, "rows": rows,
              "profile": profile.get("profile"), "peaks": profile.get("peaks"),
              "dispatches": profile.get("dispatches"),
              "fused_mbconv_profile": fused.get("profile"),
              "systems": systems}
    out = os.environ.get("OUT")
    if out:
        path = Path(out) / "gpu_bench.json"
        path.write_text(json.dumps(report, indent=2))
        print(f"written: {path}")
    # A failed engine row fails the run, so that CI and a GPU session see it.
    failed = [r for r in engine + systems if r.get("error")]
    for what, run in [("profile", profile), ("fused MBConv profile", fused)]:
        if "error" in run:
            failed.append({"system": f"thermalloc f32 {what}", "error": run["error"]})
    if failed:
        for r in failed:
            print(f"error: {r['system']}: {r['error']}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
