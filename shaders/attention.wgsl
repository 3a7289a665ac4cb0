// Fused multi-head attention straight from the single to_qkv output.
// qkv is [batch·tokens, 3·inner]: q, k, v in that order, each head-major (feature j of head h
// at column h·dim_head + j). One invocation per (image, head, query) runs an online softmax
// (running max and sum) over the keys, so no tokens×tokens matrix is written; the output is
// accumulated in chunks of 64 features, so any dim_head works.

struct AttentionParams {
    batch: u32,
    tokens: u32,
    heads: u32,
    dim_head: u32,
    scale: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: AttentionParams;
@group(0) @binding(1) var<storage, read> qkv: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

const CHUNK: u32 = 64u;

@compute @workgroup_size(64)
fn attention(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = flat_id(wid, nwg, lid);
    if (id >= p.batch * p.heads * p.tokens) {
        return;
    }
    let i = id % p.tokens;
    let h = (id / p.tokens) % p.heads;
    let b = id / (p.tokens * p.heads);
    let inner = p.heads * p.dim_head;
    let stride = 3u * inner;
    let q_base = (b * p.tokens + i) * stride + h * p.dim_head;
    let out_base = (b * p.tokens + i) * inner + h * p.dim_head;
    for (var d0 = 0u; d0 < p.dim_head; d0 += CHUNK) {
        let width = min(CHUNK, p.dim_head - d0);
        var acc: array<f32, 64>;
        var running_max = -3.0e38;
        var running_sum = 0.0;
        for (var j = 0u; j < p.tokens; j++) {
            let k_base = (b * p.tokens + j) * stride + inner + h * p.dim_head;
            var s = 0.0;
            for (var d = 0u; d < p.dim_head; d++) {
                s += qkv[q_base + d] * qkv[k_base + d];
            }
            s *= p.scale;
            let new_max = max(running_max, s);
            let correction = exp(running_max - new_max);
            let weight = exp(s - new_max);
            running_sum = running_sum * correction + weight;
            let v_base = k_base + inner + d0;
            for (var d = 0u; d < width; d++) {
                acc[d] = acc[d] * correction + weight * qkv[v_base + d];
            }
            running_max = new_max;
        }
        for (var d = 0u; d < width; d++) {
            out[out_base + d0 + d] = acc[d] / running_sum;
        }
    }
}
