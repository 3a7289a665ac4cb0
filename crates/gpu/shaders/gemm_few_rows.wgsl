// gemm.wgsl's entry point for a few rows (a small batch's last stage, head and transformer:
// m = 6 at 64×96, batch 1), where the row-stacked tiles of gemm_vec4_wide give one lane of a
// workgroup rows and leave the rest of its SIMD groups idle.

// gemm_vec4_columns: 8 rows × 4 columns per invocation, a workgroup's 16 lanes side by side
// along n (x = column tiles of 64, y = row tiles of 8): A's loads are the same for every lane
// and each weight vec4 feeds 8 rows. 16 lanes, not 64, so that n = 192 still makes 3
// workgroups for 2 cores (64 lanes were 1.3× slower on those project convs on SwiftShader).
@compute @workgroup_size(16)
fn gemm_vec4_columns(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                     @builtin(local_invocation_id) lid: vec3<u32>) {
    let n4 = p.n / 4u;
    let k4 = p.k / 4u;
    let c = wid.x * 16u + lid.x;
    let r0 = tile_row(wid, nwg) * 8u;
    if (c >= n4 || r0 >= p.m) {
        return;
    }
    let quad_lo = row_quad(r0, k4);
    let quad_hi = row_quad(r0 + 4u, k4);
    var lo = mat4x4<f32>();
    var hi = mat4x4<f32>();
    // Blocks of K_BLOCK products summed apart, as in `gemm`.
    for (var k0 = 0u; k0 < k4; k0 += K_BLOCK / 4u) {
        var plo = mat4x4<f32>();
        var phi = mat4x4<f32>();
        for (var kk = k0; kk < min(k0 + K_BLOCK / 4u, k4); kk++) {
            let wb = w_block(kk, c, n4);
            plo += wb * a_block(quad_lo, kk);
            phi += wb * a_block(quad_hi, kk);
        }
        lo += plo;
        hi += phi;
    }
    store_rows(r0, c, n4, lo);
    store_rows(r0 + 4u, c, n4, hi);
}
