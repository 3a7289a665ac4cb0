// LayerNorm (eps 1e-5) over rows of `dim` numbers, one invocation per row, two passes.
//   layernorm_add: then adds residual row (row % residual_rows), a per-image table such as
//   Patch-First's position embedding after its last norm.

struct LayerNormParams {
    rows: u32,
    dim: u32,
    residual_rows: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: LayerNormParams;
@group(0) @binding(1) var<storage, read> x: array<real>;
@group(0) @binding(2) var<storage, read> gamma: array<real>;
@group(0) @binding(3) var<storage, read> beta: array<real>;
@group(0) @binding(4) var<storage, read_write> out: array<real>;

@group(0) @binding(5) var<storage, read> residual: array<real>;

// Numbers summed apart in blocks of this many before they join the row's sum: rounding grows
// with dim/SUM_BLOCK + SUM_BLOCK additions rather than dim, as in a CPU library's blocked sums.
const SUM_BLOCK: u32 = 16u;

// The row's mean and 1/√(var + eps), two passes.
fn row_stats(base: u32) -> vec2<f32> {
    var sum = 0.0;
    for (var i0 = 0u; i0 < p.dim; i0 += SUM_BLOCK) {
        var part = 0.0;
        for (var i = i0; i < min(i0 + SUM_BLOCK, p.dim); i++) {
            part += f32(x[base + i]);
        }
        sum += part;
    }
    let mean = sum / f32(p.dim);
    var sq = 0.0;
    for (var i0 = 0u; i0 < p.dim; i0 += SUM_BLOCK) {
        var part = 0.0;
        for (var i = i0; i < min(i0 + SUM_BLOCK, p.dim); i++) {
            let d = f32(x[base + i]) - mean;
            part += d * d;
        }
        sq += part;
    }
    return vec2<f32>(mean, inverseSqrt(sq / f32(p.dim) + 1e-5));
}

@compute @workgroup_size(64)
fn layernorm(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = flat_id(wid, nwg, lid);
    if (row >= p.rows) {
        return;
    }
    let base = row * p.dim;
    let s = row_stats(base);
    for (var i = 0u; i < p.dim; i++) {
        out[base + i] = real((f32(x[base + i]) - s.x) * s.y * f32(gamma[i]) + f32(beta[i]));
    }
}

@compute @workgroup_size(64)
fn layernorm_add(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = flat_id(wid, nwg, lid);
    if (row >= p.rows) {
        return;
    }
    let base = row * p.dim;
    let s = row_stats(base);
    let add = (row % p.residual_rows) * p.dim;
    for (var i = 0u; i < p.dim; i++) {
        let v = (f32(x[base + i]) - s.x) * s.y * f32(gamma[i]) + f32(beta[i]);
        out[base + i] = real(v + f32(residual[add + i]));
    }
}
