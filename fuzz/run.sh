#!/usr/bin/env bash
# Runs every fuzz target for SECONDS each (default 30) from its seed corpus (fuzz/seed.py),
# with allocations over 1 GiB and inputs that run over 10 s counted as failures, and prints a
# table: target, executions, coverage, result. A crash leaves its input in fuzz/artifacts/TARGET
# and fails the script. `bash fuzz/run.sh 600` is the long run (optimised, AddressSanitizer);
# `bash fuzz/run.sh --smoke 15`, .ci/run's, builds unoptimised without a sanitizer (2 minutes
# to build instead of 8 here) and runs the targets one per core.
set -uo pipefail
cd "$(dirname "$0")"
build=(-O)
jobs=1
if [ "${1:-}" = --smoke ]; then
    build=(--dev -s none)
    jobs="$(nproc)"
    shift
fi
seconds="${1:-30}"
shift || true
# cargo-fuzz's flags need a nightly compiler: the nightly toolchain where rustup has one, else
# the stable one told to accept them.
if rustup toolchain list 2>/dev/null | grep -q '^nightly'; then
    fuzz() { cargo +nightly fuzz "$@"; }
else
    fuzz() { RUSTC_BOOTSTRAP=1 cargo fuzz "$@"; }
fi
targets=("$@")
[ ${#targets[@]} -gt 0 ] || mapfile -t targets < <(fuzz list)
fuzz build "${build[@]}" >/dev/null 2>&1 || { echo "fuzz/run.sh: the targets do not build" >&2; exit 1; }

# One target's run; its table row goes to artifacts/TARGET/row, so that rows print in order
# whatever order the runs end in.
run_target() {
    local t="$1" log="artifacts/$1/last.log" rc execs cov result=ok
    mkdir -p "corpus/$t" "artifacts/$t"
    rm -f "artifacts/$t/row"
    fuzz run "${build[@]}" "$t" "corpus/$t" -- -max_total_time="$seconds" \
        -rss_limit_mb=1024 -malloc_limit_mb=1024 -timeout=10 -print_final_stats=1 \
        -artifact_prefix="artifacts/$t/" >"$log" 2>&1
    rc=$?
    execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
    cov=$(grep -o 'cov: [0-9]*' "$log" | tail -1 | grep -o '[0-9]*')
    if [ $rc -ne 0 ]; then
        result="FAILED ($(grep -m1 -o 'ERROR: libFuzzer: [a-z-]*\|panicked at [^:]*:[0-9]*' "$log" || echo "rc $rc"); see fuzz/$log)"
    fi
    printf '%-16s %12s %8s  %s\n' "$t" "${execs:-?}" "${cov:-?}" "$result" >"artifacts/$t/row"
}

running=0
for t in "${targets[@]}"; do
    run_target "$t" &
    running=$((running + 1))
    if [ "$running" -ge "$jobs" ]; then
        wait -n
        running=$((running - 1))
    fi
done
wait
printf '%-16s %12s %8s  %s\n' target executions coverage result
failed=0
for t in "${targets[@]}"; do
    if [ -f "artifacts/$t/row" ]; then
        cat "artifacts/$t/row"
        grep -q FAILED "artifacts/$t/row" && failed=1
    else
        echo "$t: no result (its run did not finish)"
        failed=1
    fi
done
exit $failed
