// Fused multi-head attention straight from the single to_qkv output.
// qkv is [batch·tokens, 3·inner]: q, k, v in that order, each head-major (feature j of head h
// at column h·dim_head + j). One invocation per (image, head, query) runs an online softmax
// (running max and sum) over the keys, so no tokens×tokens matrix is written; the output is
// accumulated in chunks of 64 features, so any dim_head works (attention); attention_vec4 below
// is the fast path for dim_head 16, 32 and 64.

struct AttentionParams {
    batch: u32,
    tokens: u32,
    heads: u32,
    dim_head: u32,
    // dim_head^-0.5.
    scale: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: AttentionParams;
@group(0) @binding(1) var<storage, read> qkv: array<real>;
@group(0) @binding(2) var<storage, read_write> out: array<real>;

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
        // Zeroed by its constructor on each chunk (see gemm.wgsl's `part`).
        var acc = array<f32, 64>();
        var running_max = -3.0e38;
        var running_sum = 0.0;
        for (var j = 0u; j < p.tokens; j++) {
            let k_base = (b * p.tokens + j) * stride + inner + h * p.dim_head;
            var s = 0.0;
            for (var d = 0u; d < p.dim_head; d++) {
                s += f32(qkv[q_base + d]) * f32(qkv[k_base + d]);
            }
            s *= p.scale;
            let new_max = max(running_max, s);
            let correction = exp(running_max - new_max);
            let weight = exp(s - new_max);
            running_sum = running_sum * correction + weight;
            let v_base = k_base + inner + d0;
            for (var d = 0u; d < width; d++) {
                acc[d] = acc[d] * correction + weight * f32(qkv[v_base + d]);
            }
            running_max = new_max;
        }
        for (var d = 0u; d < width; d++) {
            out[out_base + d0 + d] = real(acc[d] / running_sum);
        }
    }
}

// attention_vec4: dim_head = 16·BLOCKS (16, 32 or 64), fixed per pipeline. q and the running
// output live in 4×4 matrices (16 features each) rather than arrays, which llvmpipe would keep
// in memory; q is loaded once, and each key and value is read as vec4s.
override BLOCKS: u32 = 4u;

@group(0) @binding(3) var<storage, read> qkv4: array<real4>;
@group(0) @binding(4) var<storage, read_write> out4: array<real4>;

fn block16(base: u32) -> mat4x4<f32> {
    return mat4x4<f32>(vec4<f32>(qkv4[base]), vec4<f32>(qkv4[base + 1u]), vec4<f32>(qkv4[base + 2u]), vec4<f32>(qkv4[base + 3u]));
}

fn dot16(a: mat4x4<f32>, b: mat4x4<f32>) -> f32 {
    let v = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3];
    return v.x + v.y + v.z + v.w;
}

// Divided, not multiplied by a reciprocal: one rounding, as softmax's own division.
fn store16(base: u32, m: mat4x4<f32>, sum: f32) {
    out4[base] = real4(m[0] / sum);
    out4[base + 1u] = real4(m[1] / sum);
    out4[base + 2u] = real4(m[2] / sum);
    out4[base + 3u] = real4(m[3] / sum);
}

// One head's 16·BLOCKS features as up to four 4×4 matrices (unused ones zero).
struct Head {
    m0: mat4x4<f32>,
    m1: mat4x4<f32>,
    m2: mat4x4<f32>,
    m3: mat4x4<f32>,
}

fn scaled_query(base: u32) -> Head {
    var h = Head(block16(base) * p.scale, mat4x4<f32>(), mat4x4<f32>(), mat4x4<f32>());
    if (BLOCKS > 1u) {
        h.m1 = block16(base + 4u) * p.scale;
    }
    if (BLOCKS > 2u) {
        h.m2 = block16(base + 8u) * p.scale;
        h.m3 = block16(base + 12u) * p.scale;
    }
    return h;
}

fn store_head(base: u32, o: Head, sum: f32) {
    store16(base, o.m0, sum);
    if (BLOCKS > 1u) {
        store16(base + 4u, o.m1, sum);
    }
    if (BLOCKS > 2u) {
        store16(base + 8u, o.m2, sum);
        store16(base + 12u, o.m3, sum);
    }
}

@compute @workgroup_size(64)
fn attention_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = flat_id(wid, nwg, lid);
    if (id >= p.batch * p.heads * p.tokens) {
        return;
    }
    let i = id % p.tokens;
    let h = (id / p.tokens) % p.heads;
    let b = id / (p.tokens * p.heads);
    // In vec4s: a row of qkv, one head, and the offsets of k and v within a row.
    let inner4 = p.heads * BLOCKS * 4u;
    let head4 = h * BLOCKS * 4u;
    let row4 = 3u * inner4;
    let q_base = (b * p.tokens + i) * row4 + head4;
    let q = scaled_query(q_base);
    let q0 = q.m0;
    let q1 = q.m1;
    let q2 = q.m2;
    let q3 = q.m3;
    var o0 = mat4x4<f32>();
    var o1 = mat4x4<f32>();
    var o2 = mat4x4<f32>();
    var o3 = mat4x4<f32>();
    var running_max = -3.0e38;
    var running_sum = 0.0;
    for (var j = 0u; j < p.tokens; j++) {
        let k_base = (b * p.tokens + j) * row4 + inner4 + head4;
        let v_base = k_base + inner4;
        var s = dot16(q0, block16(k_base));
        if (BLOCKS > 1u) {
            s += dot16(q1, block16(k_base + 4u));
        }
        if (BLOCKS > 2u) {
            s += dot16(q2, block16(k_base + 8u)) + dot16(q3, block16(k_base + 12u));
        }
        let new_max = max(running_max, s);
        let correction = exp(running_max - new_max);
        let weight = exp(s - new_max);
        running_sum = running_sum * correction + weight;
        running_max = new_max;
        o0 = o0 * correction + block16(v_base) * weight;
        if (BLOCKS > 1u) {
            o1 = o1 * correction + block16(v_base + 4u) * weight;
        }
        if (BLOCKS > 2u) {
            o2 = o2 * correction + block16(v_base + 8u) * weight;
            o3 = o3 * correction + block16(v_base + 12u) * weight;
        }
    }
    let out_base = (b * p.tokens + i) * inner4 + head4;
    store_head(out_base, Head(o0, o1, o2, o3), running_sum);
}

// attention_tiled, for GPUs: one workgroup of 64 per (image, head, block of 64 queries), a query
// per lane. Keys and values pass through workgroup memory 16 tokens at a time, loaded by all
// lanes along the feature axis (coalesced) and read by every query from there; each lane keeps
// its online softmax (running max and sum) and output in registers. dim_head ≤ 64.
const ATT_QUERIES: u32 = 64u;
const ATT_KEYS: u32 = 16u;
var<workgroup> att_k: array<f32, 1024>;
var<workgroup> att_v: array<f32, 1024>;

@compute @workgroup_size(64)
fn attention_tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) t: u32) {
    let d = p.dim_head;
    let q_blocks = (p.tokens + ATT_QUERIES - 1u) / ATT_QUERIES;
    let tile = tile_row(wid, nwg);
    if (tile >= p.batch * p.heads * q_blocks) {
        return;
    }
    let h = (tile / q_blocks) % p.heads;
    let b = tile / (q_blocks * p.heads);
    let i = (tile % q_blocks) * ATT_QUERIES + t;
    let inner = p.heads * d;
    let stride = 3u * inner;
    let q_base = (b * p.tokens + min(i, p.tokens - 1u)) * stride + h * d;
    var q: array<f32, 64>;
    var acc: array<f32, 64>;
    for (var e = 0u; e < d; e++) {
        q[e] = f32(qkv[q_base + e]) * p.scale;
        acc[e] = 0.0;
    }
    var running_max = -3.0e38;
    var running_sum = 0.0;
    for (var j0 = 0u; j0 < p.tokens; j0 += ATT_KEYS) {
        for (var e = t; e < ATT_KEYS * d; e += ATT_QUERIES) {
            let kj = e / d;
            let f = e % d;
            let at = (b * p.tokens + min(j0 + kj, p.tokens - 1u)) * stride + h * d + f;
            att_k[kj * 64u + f] = f32(qkv[at + inner]);
            att_v[kj * 64u + f] = f32(qkv[at + 2u * inner]);
        }
        workgroupBarrier();
        let keys = min(ATT_KEYS, p.tokens - j0);
        for (var kj = 0u; kj < keys; kj++) {
            var s = 0.0;
            for (var e = 0u; e < d; e++) {
                s += q[e] * att_k[kj * 64u + e];
            }
            let new_max = max(running_max, s);
            let correction = exp(running_max - new_max);
            let weight = exp(s - new_max);
            running_sum = running_sum * correction + weight;
            for (var e = 0u; e < d; e++) {
                acc[e] = acc[e] * correction + weight * att_v[kj * 64u + e];
            }
            running_max = new_max;
        }
        workgroupBarrier();
    }
    if (i < p.tokens) {
        let out_base = (b * p.tokens + i) * inner + h * d;
        for (var e = 0u; e < d; e++) {
            out[out_base + e] = real(acc[e] / running_sum);
        }
    }
}
