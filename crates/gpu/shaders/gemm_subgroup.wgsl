// Needs the SUBGROUP feature (naga takes subgroup builtins without `enable subgroups`).
// The GEMM of gemm.wgsl (same params, same buffers, k and n multiples of 4) for CPU adapters
// with subgroups, such as llvmpipe. llvmpipe runs each storage load lane by lane, so a load
// that every lane makes costs as much as eight different ones: here each of the eight lanes of
// a subgroup loads one vec4 column of the 4×32 weight block of a k step and hands it round with
// subgroupBroadcast. In subgroups of 4 (SwiftShader) the workgroup is two subgroups, and each
// lane loads two columns, j and j + 4; wider subgroups hold the whole workgroup. Each
// invocation holds 8 rows × 32 columns in sixteen 4×4 matrices (indexed private arrays would
// live in memory on llvmpipe); 8 × 16 was 10–35% slower, 16 × 32 slower still.
// Every lane reaches every broadcast: rows past the end are clamped, not returned early.
// Compiled after gemm.wgsl, whose params, bindings and helpers (a_block, store_8x32) it uses.

// The adapter's narrowest subgroups (pipeline.rs sets it): below 8, the path for 4 lanes,
// which is right at any width from 4; the width-8 one is compiled out.
override SUBGROUP_MIN_LANES: u32 = 8u;

// Workgroups of 8 invocations (one subgroup, or two of 4): x = column tiles of 32, y (folded with z) = row tiles of
// 8·8, small enough that a few hundred rows do not leave most lanes of a last tile idle.
@compute @workgroup_size(8)
fn gemm_subgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_id) lid: vec3<u32>,
                 @builtin(subgroup_invocation_id) lane_id: u32) {
    let narrow = SUBGROUP_MIN_LANES < 8u;
    let n4 = p.n / 4u;
    let k4 = p.k / 4u;
    let r0 = (tile_row(wid, nwg) * 8u + lid.x) * 8u;
    let c0 = wid.x * 8u;
    let quad_lo = row_quad(r0, k4);
    let quad_hi = row_quad(r0 + 4u, k4);
    // This lane's vec4 column of each weight block (clamped past the end; its stores are not).
    let w_col = min(c0 + (lane_id & 7u), n4 - 1u);
    let w_col_upper = min(c0 + 4u + (lane_id & 3u), n4 - 1u);
    // lo_j (hi_j): rows r0.. (r0 + 4..) at vec4 column c0 + j, column r of the matrix = row r.
    var lo0 = mat4x4<f32>();
    var hi0 = mat4x4<f32>();
    var lo1 = mat4x4<f32>();
    var hi1 = mat4x4<f32>();
    var lo2 = mat4x4<f32>();
    var hi2 = mat4x4<f32>();
    var lo3 = mat4x4<f32>();
    var hi3 = mat4x4<f32>();
    var lo4 = mat4x4<f32>();
    var hi4 = mat4x4<f32>();
    var lo5 = mat4x4<f32>();
    var hi5 = mat4x4<f32>();
    var lo6 = mat4x4<f32>();
    var hi6 = mat4x4<f32>();
    var lo7 = mat4x4<f32>();
    var hi7 = mat4x4<f32>();
    // Blocks of K_BLOCK products summed apart, as in gemm.wgsl's `gemm`.
    for (var k0 = 0u; k0 < k4; k0 += K_BLOCK / 4u) {
        var plo0 = mat4x4<f32>();
        var phi0 = mat4x4<f32>();
        var plo1 = mat4x4<f32>();
        var phi1 = mat4x4<f32>();
        var plo2 = mat4x4<f32>();
        var phi2 = mat4x4<f32>();
        var plo3 = mat4x4<f32>();
        var phi3 = mat4x4<f32>();
        var plo4 = mat4x4<f32>();
        var phi4 = mat4x4<f32>();
        var plo5 = mat4x4<f32>();
        var phi5 = mat4x4<f32>();
        var plo6 = mat4x4<f32>();
        var phi6 = mat4x4<f32>();
        var plo7 = mat4x4<f32>();
        var phi7 = mat4x4<f32>();
        for (var kk = k0; kk < min(k0 + K_BLOCK / 4u, k4); kk++) {
            let base = kk * 4u * n4 + w_col;
            let w0 = vec4<f32>(w4[base]);
            let w1 = vec4<f32>(w4[base + n4]);
            let w2 = vec4<f32>(w4[base + 2u * n4]);
            let w3 = vec4<f32>(w4[base + 3u * n4]);
            // Subgroups of 4: columns 4–7 from each lane's second load.
            var u0 = w0;
            var u1 = w1;
            var u2 = w2;
            var u3 = w3;
            if (narrow) {
                let upper = kk * 4u * n4 + w_col_upper;
                u0 = vec4<f32>(w4[upper]);
                u1 = vec4<f32>(w4[upper + n4]);
                u2 = vec4<f32>(w4[upper + 2u * n4]);
                u3 = vec4<f32>(w4[upper + 3u * n4]);
            }
            let am_lo = a_block(quad_lo, kk);
            let am_hi = a_block(quad_hi, kk);
            // Column block j is lane j's four vec4s (the broadcast lane must be a constant).
            let b0 = mat4x4<f32>(subgroupBroadcast(w0, 0u), subgroupBroadcast(w1, 0u),
                                 subgroupBroadcast(w2, 0u), subgroupBroadcast(w3, 0u));
            plo0 += b0 * am_lo;
            phi0 += b0 * am_hi;
            let b1 = mat4x4<f32>(subgroupBroadcast(w0, 1u), subgroupBroadcast(w1, 1u),
                                 subgroupBroadcast(w2, 1u), subgroupBroadcast(w3, 1u));
            plo1 += b1 * am_lo;
            phi1 += b1 * am_hi;
            let b2 = mat4x4<f32>(subgroupBroadcast(w0, 2u), subgroupBroadcast(w1, 2u),
                                 subgroupBroadcast(w2, 2u), subgroupBroadcast(w3, 2u));
            plo2 += b2 * am_lo;
            phi2 += b2 * am_hi;
            let b3 = mat4x4<f32>(subgroupBroadcast(w0, 3u), subgroupBroadcast(w1, 3u),
                                 subgroupBroadcast(w2, 3u), subgroupBroadcast(w3, 3u));
            plo3 += b3 * am_lo;
            phi3 += b3 * am_hi;
            var b4: mat4x4<f32>;
            if (narrow) {
                b4 = mat4x4<f32>(subgroupBroadcast(u0, 0u), subgroupBroadcast(u1, 0u),
                                  subgroupBroadcast(u2, 0u), subgroupBroadcast(u3, 0u));
            } else {
                b4 = mat4x4<f32>(subgroupBroadcast(w0, 4u), subgroupBroadcast(w1, 4u),
                                  subgroupBroadcast(w2, 4u), subgroupBroadcast(w3, 4u));
            }
            plo4 += b4 * am_lo;
            phi4 += b4 * am_hi;
            var b5: mat4x4<f32>;
            if (narrow) {
                b5 = mat4x4<f32>(subgroupBroadcast(u0, 1u), subgroupBroadcast(u1, 1u),
                                  subgroupBroadcast(u2, 1u), subgroupBroadcast(u3, 1u));
            } else {
                b5 = mat4x4<f32>(subgroupBroadcast(w0, 5u), subgroupBroadcast(w1, 5u),
                                  subgroupBroadcast(w2, 5u), subgroupBroadcast(w3, 5u));
            }
            plo5 += b5 * am_lo;
            phi5 += b5 * am_hi;
            var b6: mat4x4<f32>;
            if (narrow) {
                b6 = mat4x4<f32>(subgroupBroadcast(u0, 2u), subgroupBroadcast(u1, 2u),
                                  subgroupBroadcast(u2, 2u), subgroupBroadcast(u3, 2u));
            } else {
                b6 = mat4x4<f32>(subgroupBroadcast(w0, 6u), subgroupBroadcast(w1, 6u),
                                  subgroupBroadcast(w2, 6u), subgroupBroadcast(w3, 6u));
            }
            plo6 += b6 * am_lo;
            phi6 += b6 * am_hi;
            var b7: mat4x4<f32>;
            if (narrow) {
                b7 = mat4x4<f32>(subgroupBroadcast(u0, 3u), subgroupBroadcast(u1, 3u),
                                  subgroupBroadcast(u2, 3u), subgroupBroadcast(u3, 3u));
            } else {
                b7 = mat4x4<f32>(subgroupBroadcast(w0, 7u), subgroupBroadcast(w1, 7u),
                                  subgroupBroadcast(w2, 7u), subgroupBroadcast(w3, 7u));
            }
            plo7 += b7 * am_lo;
            phi7 += b7 * am_hi;
        }
        lo0 += plo0;
        hi0 += phi0;
        lo1 += plo1;
        hi1 += phi1;
        lo2 += plo2;
        hi2 += phi2;
        lo3 += plo3;
        hi3 += phi3;
        lo4 += plo4;
        hi4 += phi4;
        lo5 += plo5;
        hi5 += phi5;
        lo6 += plo6;
        hi6 += phi6;
        lo7 += plo7;
        hi7 += phi7;
    }
    store_8x32(r0, c0, n4, lo0, hi0, lo1, hi1, lo2, hi2, lo3, hi3, lo4, hi4, lo5, hi5, lo6, hi6, lo7,
               hi7);
}
