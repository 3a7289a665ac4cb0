// out[m, n] = act(Σ_k (a[m, k]·gate[image(m), k]) · w[k, n] + bias[n]) + residual[m mod R, n]
// Every 1×1 conv (NHWC activations are [rows, channels]) and every Linear. Each invocation
// holds a 4×4 register tile; edge tiles clamp their loads and mask their stores, so any m, n, k
// works in one pass.

struct GemmParams {
    m: u32,
    n: u32,
    k: u32,
    act: u32,
    has_bias: u32,
    // 0: no residual; else the residual row of output row r is r % residual_rows.
    residual_rows: u32,
    // 0: no gate; else row r is scaled per k by gate[r / gate_rows, k] (the SE channel gate).
    gate_rows: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: GemmParams;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> gate: array<f32>;
@group(0) @binding(5) var<storage, read> residual: array<f32>;
@group(0) @binding(6) var<storage, read_write> out: array<f32>;

const TM: u32 = 4u;
const TN: u32 = 4u;

@compute @workgroup_size(64)
fn gemm(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = flat_id(wid, nwg, lid);
    let col_tiles = (p.n + TN - 1u) / TN;
    let row_tiles = (p.m + TM - 1u) / TM;
    if (id >= col_tiles * row_tiles) {
        return;
    }
    let r0 = (id / col_tiles) * TM;
    let c0 = (id % col_tiles) * TN;
    var rows: array<u32, 4>;
    var gate_base: array<u32, 4>;
    for (var i = 0u; i < TM; i++) {
        rows[i] = min(r0 + i, p.m - 1u) * p.k;
        gate_base[i] = (min(r0 + i, p.m - 1u) / max(p.gate_rows, 1u)) * p.k;
    }
    let cols = vec4<u32>(min(c0, p.n - 1u), min(c0 + 1u, p.n - 1u), min(c0 + 2u, p.n - 1u),
                         min(c0 + 3u, p.n - 1u));
    var acc: array<vec4<f32>, 4>;
    for (var kk = 0u; kk < p.k; kk++) {
        let base = kk * p.n;
        let wv = vec4<f32>(w[base + cols.x], w[base + cols.y], w[base + cols.z], w[base + cols.w]);
        for (var i = 0u; i < TM; i++) {
            var av = a[rows[i] + kk];
            if (p.gate_rows != 0u) {
                av *= gate[gate_base[i] + kk];
            }
            acc[i] += av * wv;
        }
    }
    for (var i = 0u; i < TM; i++) {
        let r = r0 + i;
        if (r >= p.m) {
            break;
        }
        for (var j = 0u; j < TN; j++) {
            let c = c0 + j;
            if (c >= p.n) {
                break;
            }
            var v = acc[i][j];
            if (p.has_bias != 0u) {
                v += bias[c];
            }
            v = activate(v, p.act);
            if (p.residual_rows != 0u) {
                v += residual[(r % p.residual_rows) * p.n + c];
            }
            out[r * p.n + c] = v;
        }
    }
}
