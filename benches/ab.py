"""Two `thermalloc` binaries timed against each other in one sitting, alternating.

This VM's timings drift by 2× within an hour, so a before/after figure is only worth the
rounds it alternates: each round runs `bench --json` once per binary (their order swapped every
other round, tuning off) and keeps `ms_per_frame_median`; the summary gives each binary's median
and minimum over the rounds, and every round's figure.

    python benches/ab.py --weights W --batch 1 --frames 16 --rounds 6 OLD/thermalloc NEW/thermalloc
"""

import argparse
import json
import os
import statistics
import subprocess


def ms_per_frame(binary, weights, batch, frames):
    out = subprocess.run(
        [binary, "bench", "--weights", weights, "--batch", str(batch), "--frames", str(frames), "--json"],
        capture_output=True, text=True, check=True, env=dict(os.environ, THERMALLOC_TUNE="off"))
    return json.loads(out.stdout)["ms_per_frame_median"]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", required=True)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("binaries", nargs=2)
    a = p.parse_args()
    times = {b: [] for b in a.binaries}
    for r in range(a.rounds):
        for b in a.binaries if r % 2 == 0 else a.binaries[::-1]:
            times[b].append(ms_per_frame(b, a.weights, a.batch, a.frames))
    for b, t in times.items():
        rounds = " ".join(f"{x:.1f}" for x in t)
        print(f"{b}: batch {a.batch}, ms/frame median {statistics.median(t):.1f} (min {min(t):.1f}); rounds {rounds}")


if __name__ == "__main__":
    main()
