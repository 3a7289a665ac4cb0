// attention_vec4 for adapters with subgroups (llvmpipe): a workgroup is 8 queries of the same
// image and head, so every lane needs the same key and value rows; each lane loads two vec4s
// of a row and subgroupBroadcast hands them round, where attention_vec4 has every lane load
// all of them (a load per lane on llvmpipe). In subgroups of 4 (SwiftShader) the workgroup is
// two subgroups and each lane loads four vec4s of a row, lane + 4m for block m. Every lane
// reaches every broadcast: queries past the end are clamped and not stored.
// Compiled after attention.wgsl, whose params, bindings and helpers it uses.

// A row's vec4s as the lanes hold them: lo and hi are vec4s lane and lane + 8; in subgroups
// of 4, lo_upper and hi_upper are lane + 4 and lane + 12.
struct LaneRow {
    lo: vec4<f32>,
    hi: vec4<f32>,
    lo_upper: vec4<f32>,
    hi_upper: vec4<f32>,
}

fn lane_row(base: u32, lane: u32, last4: u32, narrow: bool) -> LaneRow {
    let lo = vec4<f32>(qkv4[base + min(lane, last4)]);
    let hi = vec4<f32>(qkv4[base + min(lane + 8u, last4)]);
    var row = LaneRow(lo, hi, lo, hi);
    if (narrow) {
        row.lo_upper = vec4<f32>(qkv4[base + min(lane + 4u, last4)]);
        row.hi_upper = vec4<f32>(qkv4[base + min(lane + 12u, last4)]);
    }
    return row;
}

fn broadcast_quad(v: vec4<f32>) -> mat4x4<f32> {
    return mat4x4<f32>(subgroupBroadcast(v, 0u), subgroupBroadcast(v, 1u),
                       subgroupBroadcast(v, 2u), subgroupBroadcast(v, 3u));
}

fn shared_block(r: LaneRow, m: u32, narrow: bool) -> mat4x4<f32> {
    // Block m holds vec4s 4m..4m+3 of the row: lanes 0–7 of lo, then of hi (in subgroups of
    // 4: lanes 0–3 of lo, lo_upper, hi, hi_upper).
    switch m {
        case 0u: {
            return broadcast_quad(r.lo);
        }
        case 1u: {
            if (narrow) {
                return broadcast_quad(r.lo_upper);
            }
            return mat4x4<f32>(subgroupBroadcast(r.lo, 4u), subgroupBroadcast(r.lo, 5u),
                               subgroupBroadcast(r.lo, 6u), subgroupBroadcast(r.lo, 7u));
        }
        case 2u: {
            return broadcast_quad(r.hi);
        }
        default: {
            if (narrow) {
                return broadcast_quad(r.hi_upper);
            }
            return mat4x4<f32>(subgroupBroadcast(r.hi, 4u), subgroupBroadcast(r.hi, 5u),
                               subgroupBroadcast(r.hi, 6u), subgroupBroadcast(r.hi, 7u));
        }
    }
}

// The adapter's narrowest subgroups (pipeline.rs sets it): below 8, the path for 4 lanes,
// which is right at any width from 4; the width-8 one is compiled out.
override SUBGROUP_MIN_LANES: u32 = 8u;

// Workgroups (y folded with z): one per 8 queries of each image and head.
@compute @workgroup_size(8)
fn attention_subgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                      @builtin(local_invocation_id) lid: vec3<u32>,
                      @builtin(subgroup_invocation_id) lane_id: u32) {
    let narrow = SUBGROUP_MIN_LANES < 8u;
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
        let k = lane_row(k_base, lane, last4, narrow);
        let v = lane_row(v_base, lane, last4, narrow);
        var s = dot16(q0, shared_block(k, 0u, narrow));
        if (BLOCKS > 1u) {
            s += dot16(q1, shared_block(k, 1u, narrow));
        }
        if (BLOCKS > 2u) {
            s += dot16(q2, shared_block(k, 2u, narrow)) + dot16(q3, shared_block(k, 3u, narrow));
        }
        let new_max = max(running_max, s);
        let correction = exp(running_max - new_max);
        let weight = exp(s - new_max);
        running_sum = running_sum * correction + weight;
        running_max = new_max;
        o0 = o0 * correction + shared_block(v, 0u, narrow) * weight;
        if (BLOCKS > 1u) {
            o1 = o1 * correction + shared_block(v, 1u, narrow) * weight;
        }
        if (BLOCKS > 2u) {
            o2 = o2 * correction + shared_block(v, 2u, narrow) * weight;
            o3 = o3 * correction + shared_block(v, 3u, narrow) * weight;
        }
    }
    if (query >= p.tokens) {
        return;
    }
    let out_base = (b * p.tokens + i) * inner4 + head4;
    store_head(out_base, Head(o0, o1, o2, o3), running_sum);
}
