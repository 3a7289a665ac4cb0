#!/usr/bin/env bash
# The one-call GPU benchmark: the engine against PyTorch on this machine, one table, and
# $OUT/gpu_bench.json when OUT is set. Needs no Rust and no registry: a prebuilt
# target/release/thermalloc (or THERMALLOC_BIN) and python3 with torch (PYTHON to pick another).
#   benches/gpu.sh           default weights made on the spot, 270×480, batch 1/8/64, f32 and f16
#   benches/gpu.sh --quick   the tiny fixture at batch 1 and 8 (CI runs this on llvmpipe)
#   benches/gpu.sh --systems every system of §6 (the paper's tables) at 270×480, batch 8; the
#                            full run ends with this table too
# A Vulkan loader or ICD brought along: VULKAN_LIB_DIR (libvulkan.so.1) joins LD_LIBRARY_PATH,
# and the loader itself honours VK_ICD_FILENAMES (e.g. NVIDIA's nvidia_icd.json).
# THERMALLOC_PYDEPS: a folder of extra Python packages (vit_pytorch, safetensors) for a
# machine whose python3 lacks them.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN="${THERMALLOC_BIN:-$PWD/target/release/thermalloc}"
PY="${PYTHON:-python3}"
if [ ! -x "$BIN" ]; then
    echo "benches/gpu.sh: no engine binary at $BIN (cargo build --release first)" >&2
    exit 2
fi
if [ -n "${VULKAN_LIB_DIR:-}" ]; then
    export LD_LIBRARY_PATH="$VULKAN_LIB_DIR${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
fi
export PYTHONPATH="$PWD/train${THERMALLOC_PYDEPS:+:$THERMALLOC_PYDEPS}${PYTHONPATH:+:$PYTHONPATH}"
if [ -z "${XDG_RUNTIME_DIR:-}" ]; then
    XDG_RUNTIME_DIR="$(mktemp -d)"
    export XDG_RUNTIME_DIR
fi
# --quick keeps the fixed variant policy (tuning on llvmpipe only costs CI time); the full run
# tunes as a user's engine does, its picks cached in a fresh folder.
if [ "${1:-}" = "--quick" ]; then
    export THERMALLOC_TUNE="${THERMALLOC_TUNE:-off}"
fi
export THERMALLOC_CACHE_DIR="${THERMALLOC_CACHE_DIR:-$(mktemp -d)}"
exec "$PY" benches/gpu_bench.py --bin "$BIN" "$@"
