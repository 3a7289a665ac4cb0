// Mean over the tokens of each image: x [batch, tokens, dim] → out [batch, dim].

struct PoolParams {
    batch: u32,
    tokens: u32,
    dim: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: PoolParams;
@group(0) @binding(1) var<storage, read> x: array<real>;
@group(0) @binding(2) var<storage, read_write> out: array<real>;

@compute @workgroup_size(64)
fn token_mean(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = flat_id(wid, nwg, lid);
    if (id >= p.batch * p.dim) {
        return;
    }
    let d = id % p.dim;
    let b = id / p.dim;
    // Blocks of 16 tokens summed apart, so rounding grows with tokens/16 + 16 additions.
    var sum = 0.0;
    for (var t0 = 0u; t0 < p.tokens; t0 += 16u) {
        var part = 0.0;
        for (var t = t0; t < min(t0 + 16u, p.tokens); t++) {
            part += f32(x[(b * p.tokens + t) * p.dim + d]);
        }
        sum += part;
    }
    out[id] = real(sum / f32(p.tokens));
}
