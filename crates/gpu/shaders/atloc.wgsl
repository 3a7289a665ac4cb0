// AtLoc's attention core on one feature vector per image: gtp [batch, 3·d] holds g, θ, φ (the
// fused GEMM's three column blocks); f = φ·θᵀ [d, d], softmax over its last axis, y = softmax(f)·g.
// One invocation per (image, row i): row i of f is φ_i·θ, so its max is φ_i times the max or
// the min of θ, found in one pass.

struct AtLocParams {
    batch: u32,
    d: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: AtLocParams;
@group(0) @binding(1) var<storage, read> gtp: array<real>;
@group(0) @binding(2) var<storage, read_write> out: array<real>;

@compute @workgroup_size(64)
fn outer_attention(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = flat_id(wid, nwg, lid);
    if (id >= p.batch * p.d) {
        return;
    }
    let i = id % p.d;
    let base = (id / p.d) * 3u * p.d;
    let phi = f32(gtp[base + 2u * p.d + i]);
    var hi = -F32_MAX;
    var lo = F32_MAX;
    for (var j = 0u; j < p.d; j++) {
        let t = f32(gtp[base + p.d + j]);
        hi = max(hi, t);
        lo = min(lo, t);
    }
    let top = select(phi * lo, phi * hi, phi >= 0.0);
    var total = 0.0;
    var acc = 0.0;
    for (var j = 0u; j < p.d; j++) {
        let e = exp(phi * f32(gtp[base + p.d + j]) - top);
        total += e;
        acc += e * f32(gtp[base + j]);
    }
    out[id] = real(acc / total);
}
