"""benches/gpu_bench.py, the script a GPU session runs once: an engine row that fails fails the
run (exit 1, the row named), so a broken engine never reads as a table with a gap."""

import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
BIN = os.environ.get("THERMALLOC_BIN", str(ROOT / "target" / "release" / "thermalloc"))


def test_a_failing_engine_row_fails_the_run(tmp_path):
    # The real binary for everything but `bench --precision f16`, which fails as a broken
    # engine would.
    fake = tmp_path / "thermalloc"
    fake.write_text(
        "#!/bin/sh\n"
        'case " $* " in *" bench "*" --precision f16 "*) echo "thermalloc: error: GPU lost" >&2; exit 1;; esac\n'
        f'exec "{BIN}" "$@"\n'
    )
    fake.chmod(0o755)
    env = dict(os.environ, OUT=str(tmp_path), THERMALLOC_TUNE="off")
    out = subprocess.run(
        [sys.executable, str(ROOT / "benches" / "gpu_bench.py"), "--quick", "--bin", str(fake)],
        capture_output=True, text=True, env=env, timeout=900,
    )  # fmt: skip
    assert out.returncode == 1, out.stdout + out.stderr
    assert "error:" in out.stderr and "f16" in out.stderr and "GPU lost" in out.stderr, out.stderr
    # The table and the JSON are still written, the failed rows marked.
    assert (tmp_path / "gpu_bench.json").is_file()
