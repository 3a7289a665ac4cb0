#!/usr/bin/env bash
# Runs every fuzz target for SECONDS each (default 30) from its seed corpus (fuzz/seed.py),
# with allocations over 1 GiB and inputs that run over 10 s counted as failures, and prints a
# table: target, executions, coverage, result. A crash leaves its input in fuzz/artifacts/TARGET
# and fails the script. `bash fuzz/run.sh 600` is the long run; .ci/run runs it short.
set -uo pipefail
cd "$(dirname "$0")"
seconds="${1:-30}"
# cargo-fuzz's flags need a nightly compiler: the nightly toolchain where rustup has one, else
# the stable one told to accept them.
if rustup toolchain list 2>/dev/null | grep -q '^nightly'; then
    fuzz() { cargo +nightly fuzz "$@"; }
else
    fuzz() { RUSTC_BOOTSTRAP=1 cargo fuzz "$@"; }
fi
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || mapfile -t targets < <(fuzz list)
fuzz build -O >/dev/null 2>&1 || { echo "fuzz/run.sh: the targets do not build" >&2; exit 1; }
failed=0
printf '%-16s %12s %8s  %s\n' target executions coverage result
for t in "${targets[@]}"; do
    mkdir -p "corpus/$t" "artifacts/$t"
    log="artifacts/$t/last.log"
    fuzz run -O "$t" "corpus/$t" -- -max_total_time="$seconds" \
        -rss_limit_mb=1024 -malloc_limit_mb=1024 -timeout=10 -print_final_stats=1 \
        -artifact_prefix="artifacts/$t/" >"$log" 2>&1
    rc=$?
    execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
    cov=$(grep -o 'cov: [0-9]*' "$log" | tail -1 | grep -o '[0-9]*')
    result=ok
    if [ $rc -ne 0 ]; then
        result="FAILED ($(grep -m1 -o 'ERROR: libFuzzer: [a-z-]*\|panicked at [^:]*:[0-9]*' "$log" || echo "rc $rc"); see fuzz/$log)"
        failed=1
    fi
    printf '%-16s %12s %8s  %s\n' "$t" "${execs:-?}" "${cov:-?}" "$result"
done
exit $failed
