#!/usr/bin/env bash
# Builds examples/c/infer.c against include/thermalloc.h and target/release/libthermalloc.so
# and checks that it prints the poses `thermalloc infer` prints for the bundled frames (the
# same f32 values; C prints them with %.9g, Rust with the shortest exact form).
set -euo pipefail
cd "$(dirname "$0")/../.."
# Both programs take the fixed variant policy, so that neither depends on the timing cache.
export THERMALLOC_TUNE=off
out=$(mktemp -d)
cc -O2 -Wall -Wextra -Werror -Iinclude examples/c/infer.c -Ltarget/release -lthermalloc -lpng \
    -o "$out/infer"
frames=(weights-fixtures/frames/*.png)
weights=weights-fixtures/tiny.safetensors
LD_LIBRARY_PATH=target/release "$out/infer" "$weights" "${frames[@]}" >"$out/c.csv"
target/release/thermalloc infer --weights "$weights" "${frames[@]}" >"$out/rust.csv" 2>/dev/null
python3 - "$out/c.csv" "$out/rust.csv" <<'PY'
import struct, sys
def rows(path):
    lines = open(path).read().splitlines()
    assert lines[0] == "frame,x,y,z,qw,qx,qy,qz", lines[0]
    f32 = lambda v: struct.unpack("f", struct.pack("f", float(v)))[0]
    return [(l.split(",")[0], [f32(v) for v in l.split(",")[1:]]) for l in lines[1:]]
c, rust = rows(sys.argv[1]), rows(sys.argv[2])
assert len(c) == len(rust) > 0, (len(c), len(rust))
for a, b in zip(c, rust):
    assert a == b, f"C {a} != thermalloc infer {b}"
print(f"examples/c/infer.c: {len(c)} frames, the same poses as thermalloc infer")
PY
# A missing weights file is THERMALLOC_NOT_FOUND, which the example turns into exit code 3.
set +e
LD_LIBRARY_PATH=target/release "$out/infer" /no/such/weights.safetensors "${frames[0]}" 2>"$out/err"
code=$?
set -e
if [ "$code" != 3 ] || ! grep -q "/no/such/weights.safetensors: .*(status 2)" "$out/err"; then
    echo "examples/c/infer.c: a missing weights file gave exit $code: $(cat "$out/err")" >&2
    exit 1
fi
