// attention_vec4 for adapters whose subgroups have at least 8 lanes (llvmpipe): a workgroup is
// one subgroup of 8 queries of the same image and head, so every lane needs the same key and
// value rows; each lane loads two vec4s of a row and subgroupBroadcast hands them round, where
// attention_vec4 has every lane load all of them (a load per lane on llvmpipe). Every lane
// reaches every broadcast: queries past the end are clamped and not stored.
// Compiled after attention.wgsl, whose params, bindings and helpers it uses.

fn shared_block(lo: vec4<f32>, hi: vec4<f32>, m: u32) -> mat4x4<f32> {
    // Block m holds vec4s 4m..4m+3 of the row: lanes 0–7 of lo, then of hi.
    switch m {
        case 0u: {
            return mat4x4<f32>(subgroupBroadcast(lo, 0u), subgroupBroadcast(lo, 1u),
                               subgroupBroadcast(lo, 2u), subgroupBroadcast(lo, 3u));
        }
        case 1u: {
            return mat4x4<f32>(subgroupBroadcast(lo, 4u), subgroupBroadcast(lo, 5u),
                               subgroupBroadcast(lo, 6u), subgroupBroadcast(lo, 7u));
        }
        case 2u: {
            return mat4x4<f32>(subgroupBroadcast(hi, 0u), subgroupBroadcast(hi, 1u),
                               subgroupBroadcast(hi, 2u), subgroupBroadcast(hi, 3u));
        }
        default: {
            return mat4x4<f32>(subgroupBroadcast(hi, 4u), subgroupBroadcast(hi, 5u),
                               subgroupBroadcast(hi, 6u), subgroupBroadcast(hi, 7u));
        }
    }
}

// Workgroups (y folded with z): one per 8 queries of each image and head.
@compute @workgroup_size(8)
fn attention_subgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                      @builtin(local_invocation_id) lid: vec3<u32>,
                      @builtin(subgroup_invocation_id) lane_id: u32) {
    let tiles = (p.tokens + 7u) / 8u;
    let tile = tile_row(wid, nwg);
    if (tile >= p.batch * p.heads * tiles) {
        return;
    }
    let head_of = tile / tiles;
    let h = head_of % p.heads;
    let b = head_of / p.heads;
    let query = (tile % tiles) * 8u + lid.x;
    let i = min(query, p.tokens - 1u);
    let inner4 = p.heads * BLOCKS * 4u;
    let head4 = h * BLOCKS * 4u;
    let row4 = 3u * inner4;
    let last4 = BLOCKS * 4u - 1u;
    let lane = lane_id & 7u;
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
        let k_lo = vec4<f32>(qkv4[k_base + min(lane, last4)]);
        let k_hi = vec4<f32>(qkv4[k_base + min(lane + 8u, last4)]);
        let v_lo = vec4<f32>(qkv4[v_base + min(lane, last4)]);
        let v_hi = vec4<f32>(qkv4[v_base + min(lane + 8u, last4)]);
        var s = dot16(q0, shared_block(k_lo, k_hi, 0u));
        if (BLOCKS > 1u) {
            s += dot16(q1, shared_block(k_lo, k_hi, 1u));
        }
        if (BLOCKS > 2u) {
            s += dot16(q2, shared_block(k_lo, k_hi, 2u)) + dot16(q3, shared_block(k_lo, k_hi, 3u));
        }
        let new_max = max(running_max, s);
        let correction = exp(running_max - new_max);
        let weight = exp(s - new_max);
        running_sum = running_sum * correction + weight;
        running_max = new_max;
        o0 = o0 * correction + shared_block(v_lo, v_hi, 0u) * weight;
        if (BLOCKS > 1u) {
            o1 = o1 * correction + shared_block(v_lo, v_hi, 1u) * weight;
        }
        if (BLOCKS > 2u) {
            o2 = o2 * correction + shared_block(v_lo, v_hi, 2u) * weight;
            o3 = o3 * correction + shared_block(v_lo, v_hi, 3u) * weight;
        }
    }
    if (query >= p.tokens) {
        return;
    }
    let out_base = (b * p.tokens + i) * inner4 + head4;
    store_head(out_base, Head(o0, o1, o2, o3), running_sum);
}
