#!/usr/bin/env bash
# Builds the web page and its wasm module into web/dist/: the engine for wasm32 (the
# thermalloc-web crate, wgpu on the browser's WebGPU), its JS glue by wasm-bindgen, the page.
# Serve it with `python3 -m http.server -b 127.0.0.1 -d web/dist` and open http://127.0.0.1:8000.
# --ort: also the benchmark page against ONNX Runtime Web (bench.html; benches/web_ort.py drives
# it), with onnxruntime-web from npm.
set -euo pipefail
ORT_WEB=1.31.1
cd "$(dirname "$0")/.."
# The CLI must be the version of the crate (crates/web/Cargo.toml pins it).
WASM_BINDGEN=0.2.130
if ! rustup target list --installed 2>/dev/null | grep -qx wasm32-unknown-unknown; then
    rustup target add wasm32-unknown-unknown
fi
if [ "$(wasm-bindgen --version 2>/dev/null)" != "wasm-bindgen $WASM_BINDGEN" ]; then
    # Not --locked: its lock names a webpki-roots that some registry mirrors lack.
    cargo install --quiet wasm-bindgen-cli --version "$WASM_BINDGEN"
fi
cargo build --quiet --release --target wasm32-unknown-unknown -p thermalloc-web
rm -rf web/dist
mkdir -p web/dist
wasm-bindgen --target web --no-typescript --out-dir web/dist/pkg \
    target/wasm32-unknown-unknown/release/thermalloc_web.wasm
cp web/index.html web/app.js web/style.css web/dist/
if [ "${1:-}" = "--ort" ]; then
    cache="$HOME/.cache/thermalloc-ort-web"
    if [ ! -f "$cache/node_modules/onnxruntime-web/package.json" ] ||
        ! grep -q "\"version\": \"$ORT_WEB\"" "$cache/node_modules/onnxruntime-web/package.json"; then
        mkdir -p "$cache"
        npm install --silent --no-audit --no-fund --prefix "$cache" "onnxruntime-web@$ORT_WEB"
    fi
    mkdir -p web/dist/ort
    cp "$cache"/node_modules/onnxruntime-web/dist/{ort.webgpu.min.mjs,ort-wasm-simd-threaded.*} web/dist/ort/
    rm -f web/dist/ort/*.map
    cp web/bench.html web/bench.js web/dist/
fi
echo "web/dist: $(du -sh web/dist | cut -f1) (serve: python3 -m http.server -b 127.0.0.1 -d web/dist)"
