// Needs the SUBGROUP feature (naga takes subgroup builtins without `enable subgroups`).
// The GEMM of gemm.wgsl (same params, same buffers, k and n multiples of 4) for adapters
// whose subgroups have at least 8 lanes, such as llvmpipe. llvmpipe runs each storage load
// lane by lane, so a load that every lane makes costs as much as eight different ones: here
// the eight lanes of a subgroup each load one vec4 of the 4×16 weight block of a k step and
// hand them round with subgroupBroadcast. Each invocation holds 8 rows × 16 columns in eight
// 4×4 matrices (indexed private arrays would live in memory on llvmpipe).
// Every lane reaches every broadcast: rows past the end are clamped, not returned early.
// Compiled after gemm.wgsl, whose params, bindings and helpers (a_block, store4) it uses.

// Workgroups of one 8-lane subgroup: x = column tiles of 16, y (folded with z) = row tiles of
// 8·8, small enough that a few hundred rows do not leave most lanes of a last tile idle.
@compute @workgroup_size(8)
fn gemm_subgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_id) lid: vec3<u32>,
                 @builtin(subgroup_invocation_id) lane_id: u32) {
    let n4 = p.n / 4u;
    let k4 = p.k / 4u;
    let r0 = (tile_row(wid, nwg) * 8u + lid.x) * 8u;
    let c0 = wid.x * 4u;
    let last_row = vec4<u32>(p.m - 1u);
    let rows_lo = min(vec4<u32>(r0, r0 + 1u, r0 + 2u, r0 + 3u), last_row);
    let rows_hi = min(vec4<u32>(r0 + 4u, r0 + 5u, r0 + 6u, r0 + 7u), last_row);
    let gate_div = max(p.gate_rows, 1u);
    let a_lo = rows_lo * k4;
    let a_hi = rows_hi * k4;
    let g_lo = (rows_lo / gate_div) * k4;
    let g_hi = (rows_hi / gate_div) * k4;
    // This lane's share of each weight block: row lane/4 (and 2 + lane/4), vec4 column lane%4.
    let lane = lane_id & 7u;
    let w_col = min(c0 + lane % 4u, n4 - 1u);
    let w_row = lane / 4u;
    var lo0 = mat4x4<f32>();
    var lo1 = mat4x4<f32>();
    var lo2 = mat4x4<f32>();
    var lo3 = mat4x4<f32>();
    var hi0 = mat4x4<f32>();
    var hi1 = mat4x4<f32>();
    var hi2 = mat4x4<f32>();
    var hi3 = mat4x4<f32>();
    for (var kk = 0u; kk < k4; kk++) {
        let base = (kk * 4u + w_row) * n4 + w_col;
        let w_lo = w4[base];
        let w_hi = w4[base + 2u * n4];
        let am_lo = a_block(a_lo, g_lo, kk);
        let am_hi = a_block(a_hi, g_hi, kk);
        let w0 = mat4x4<f32>(subgroupBroadcast(w_lo, 0u), subgroupBroadcast(w_lo, 4u),
                             subgroupBroadcast(w_hi, 0u), subgroupBroadcast(w_hi, 4u));
        lo0 += w0 * am_lo;
        hi0 += w0 * am_hi;
        let w1 = mat4x4<f32>(subgroupBroadcast(w_lo, 1u), subgroupBroadcast(w_lo, 5u),
                             subgroupBroadcast(w_hi, 1u), subgroupBroadcast(w_hi, 5u));
        lo1 += w1 * am_lo;
        hi1 += w1 * am_hi;
        let w2 = mat4x4<f32>(subgroupBroadcast(w_lo, 2u), subgroupBroadcast(w_lo, 6u),
                             subgroupBroadcast(w_hi, 2u), subgroupBroadcast(w_hi, 6u));
        lo2 += w2 * am_lo;
        hi2 += w2 * am_hi;
        let w3 = mat4x4<f32>(subgroupBroadcast(w_lo, 3u), subgroupBroadcast(w_lo, 7u),
                             subgroupBroadcast(w_hi, 3u), subgroupBroadcast(w_hi, 7u));
        lo3 += w3 * am_lo;
        hi3 += w3 * am_hi;
    }
    store_rows(r0, c0, n4, lo0);
    store_rows(r0, c0 + 1u, n4, lo1);
    store_rows(r0, c0 + 2u, n4, lo2);
    store_rows(r0, c0 + 3u, n4, lo3);
    store_rows(r0 + 4u, c0, n4, hi0);
    store_rows(r0 + 4u, c0 + 1u, n4, hi1);
    store_rows(r0 + 4u, c0 + 2u, n4, hi2);
    store_rows(r0 + 4u, c0 + 3u, n4, hi3);
}
