// out[m, n] = ACT(Σ_k A[m, k] · w[k, n] + bias[n]) + residual[m mod R, n], where A is a, or
// a·gate[image(m), k] (the SE gate), or LayerNorm(a) with gamma and beta (the transformer's
// pre-norms, so no normalised copy is written).
// Every 1×1 conv (NHWC activations are [rows, channels]) and every Linear. Edge tiles clamp
// their loads and mask their stores, so any m (and, in gemm, any n and k) works in one pass.
//   gemm_vec4_wide / gemm_vec4_narrow: k and n multiples of 4 (every conv of B0). Each
//     invocation holds 8 rows × 32 columns (4 × 8 where n/4 is not a multiple of 4) in 4×4
//     matrices; the column tile comes from the workgroup id, so every weight load is uniform
//     across the subgroup (one load feeds all lanes), and a is read as vec4 along k.
//   gemm: any shape, a 4×4 tile of scalar loads.
//   gemm_vec4_columns (gemm_few_rows.wgsl): lanes along n, for a few rows.
// The vec4 entry points read A through `load_a4`, which the module's last part defines: from
// the storage buffer a4 (gemm_a_buffer.wgsl) or through textureLoad (gemm_a_texels.wgsl).

struct GemmParams {
    m: u32,
    n: u32,
    k: u32,
    has_bias: u32,
    // 0: no residual; else the residual row of output row r is r % residual_rows.
    residual_rows: u32,
    // 0: no gate; else row r is scaled per k by gate[r / gate_rows, k] (the SE channel gate).
    gate_rows: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: GemmParams;
@group(0) @binding(1) var<storage, read> a: array<real>;
@group(0) @binding(2) var<storage, read> w: array<real>;
@group(0) @binding(3) var<storage, read> bias: array<real>;
@group(0) @binding(4) var<storage, read> gate: array<real>;
@group(0) @binding(5) var<storage, read> residual: array<real>;
@group(0) @binding(6) var<storage, read_write> out: array<real>;
@group(0) @binding(13) var<storage, read> ln: array<real>;

// 1: A rows are LayerNorm-ed on the way in, ln = [gamma (k), beta (k)], eps 1e-5. A pipeline
// constant, as ACT is: llvmpipe keeps a runtime branch in every k step.
override NORM: u32 = 0u;
// 1: the residual is added before ACT rather than after (a ResNet block's relu(conv + x)).
override SHORTCUT: u32 = 0u;

const TM: u32 = 4u;
const TN: u32 = 4u;
// Products summed apart before they join an accumulator (see `gemm`).
const K_BLOCK: u32 = 16u;

@group(0) @binding(8) var<storage, read> w4: array<real4>;
@group(0) @binding(9) var<storage, read> bias4: array<real4>;
@group(0) @binding(10) var<storage, read> gate4: array<real4>;
@group(0) @binding(11) var<storage, read> residual4: array<real4>;
@group(0) @binding(12) var<storage, read_write> out4: array<real4>;
@group(0) @binding(14) var<storage, read> ln4: array<real4>;

// (mean, 1/sqrt(var + 1e-5)) of the row of A at a4 index `base`, two passes as layernorm.wgsl;
// (0, 1) without the norm, so the callers' arithmetic is the identity.
fn row_norm4(base: u32, k4: u32) -> vec2<f32> {
    if (NORM == 0u) {
        return vec2<f32>(0.0, 1.0);
    }
    var sum = vec4<f32>();
    for (var i = 0u; i < k4; i++) {
        sum += load_a4(base + i);
    }
    let mean = (sum.x + sum.y + sum.z + sum.w) / f32(p.k);
    var sq = vec4<f32>();
    for (var i = 0u; i < k4; i++) {
        let d = load_a4(base + i) - mean;
        sq += d * d;
    }
    return vec2<f32>(mean, inverseSqrt((sq.x + sq.y + sq.z + sq.w) / f32(p.k) + 1e-5));
}

// The statistics of four rows: x = means, y = inverse deviations.
struct RowNorms {
    mean: vec4<f32>,
    inv: vec4<f32>,
}

fn row_norms4(bases: vec4<u32>, k4: u32) -> RowNorms {
    let s0 = row_norm4(bases.x, k4);
    let s1 = row_norm4(bases.y, k4);
    let s2 = row_norm4(bases.z, k4);
    let s3 = row_norm4(bases.w, k4);
    return RowNorms(vec4<f32>(s0.x, s1.x, s2.x, s3.x), vec4<f32>(s0.y, s1.y, s2.y, s3.y));
}

// A vec4 of row r's A at k-vec4 kk, normalised with that row's (mean, inv).
fn normed4(v: vec4<f32>, stats: vec2<f32>, kk: u32) -> vec4<f32> {
    let k4 = p.k / 4u;
    return (v - stats.x) * stats.y * vec4<f32>(ln4[kk]) + vec4<f32>(ln4[k4 + kk]);
}


// The 4×4 block of w at rows k4·4.. and vec4 column c, as a matrix whose column t is row t.
fn w_block(k4: u32, c: u32, n4: u32) -> mat4x4<f32> {
    let base = k4 * 4u * n4 + c;
    return mat4x4<f32>(vec4<f32>(w4[base]), vec4<f32>(w4[base + n4]), vec4<f32>(w4[base + 2u * n4]), vec4<f32>(w4[base + 3u * n4]));
}

fn store4(r: u32, c: u32, n4: u32, acc: vec4<f32>) {
    var v = acc;
    if (p.has_bias != 0u) {
        v += vec4<f32>(bias4[c]);
    }
    if (SHORTCUT == 0u) {
        v = activate4(v);
    }
    if (p.residual_rows != 0u) {
        v += vec4<f32>(residual4[(r % p.residual_rows) * n4 + c]);
    }
    if (SHORTCUT != 0u) {
        v = activate4(v);
    }
    out4[r * n4 + c] = real4(v);
}

// Four output rows from r0 of the vec4 entry points: where they read A and the gate (clamped to
// the last row; their stores are masked) and their norms.
struct RowQuad {
    a: vec4<u32>,
    gate: vec4<u32>,
    norms: RowNorms,
}

fn row_quad(r0: u32, k4: u32) -> RowQuad {
    let rows = min(vec4<u32>(r0, r0 + 1u, r0 + 2u, r0 + 3u), vec4<u32>(p.m - 1u));
    let a = rows * k4;
    return RowQuad(a, (rows / max(p.gate_rows, 1u)) * k4, row_norms4(a, k4));
}

// The quad's A at k-vec4 kk as a matrix whose column r is row r (gated or normed as asked).
fn a_block(q: RowQuad, kk: u32) -> mat4x4<f32> {
    var m = mat4x4<f32>(load_a4(q.a.x + kk), load_a4(q.a.y + kk), load_a4(q.a.z + kk),
                        load_a4(q.a.w + kk));
    if (NORM != 0u) {
        m = mat4x4<f32>(normed4(m[0], vec2<f32>(q.norms.mean.x, q.norms.inv.x), kk),
                        normed4(m[1], vec2<f32>(q.norms.mean.y, q.norms.inv.y), kk),
                        normed4(m[2], vec2<f32>(q.norms.mean.z, q.norms.inv.z), kk),
                        normed4(m[3], vec2<f32>(q.norms.mean.w, q.norms.inv.w), kk));
    }
    if (p.gate_rows != 0u) {
        m = mat4x4<f32>(m[0] * vec4<f32>(gate4[q.gate.x + kk]), m[1] * vec4<f32>(gate4[q.gate.y + kk]),
                        m[2] * vec4<f32>(gate4[q.gate.z + kk]), m[3] * vec4<f32>(gate4[q.gate.w + kk]));
    }
    return m;
}

fn store_rows(r0: u32, c: u32, n4: u32, acc: mat4x4<f32>) {
    for (var i = 0u; i < 4u; i++) {
        if (r0 + i < p.m && c < n4) {
            store4(r0 + i, c, n4, acc[i]);
        }
    }
}

// An 8 × 32 tile: lo_j (hi_j) holds rows r0.. (r0 + 4..) at vec4 column c0 + j.
fn store_8x32(r0: u32, c0: u32, n4: u32,
              lo0: mat4x4<f32>, hi0: mat4x4<f32>, lo1: mat4x4<f32>, hi1: mat4x4<f32>,
              lo2: mat4x4<f32>, hi2: mat4x4<f32>, lo3: mat4x4<f32>, hi3: mat4x4<f32>,
              lo4: mat4x4<f32>, hi4: mat4x4<f32>, lo5: mat4x4<f32>, hi5: mat4x4<f32>,
              lo6: mat4x4<f32>, hi6: mat4x4<f32>, lo7: mat4x4<f32>, hi7: mat4x4<f32>) {
    store_rows(r0, c0, n4, lo0);
    store_rows(r0 + 4u, c0, n4, hi0);
    store_rows(r0, c0 + 1u, n4, lo1);
    store_rows(r0 + 4u, c0 + 1u, n4, hi1);
    store_rows(r0, c0 + 2u, n4, lo2);
    store_rows(r0 + 4u, c0 + 2u, n4, hi2);
    store_rows(r0, c0 + 3u, n4, lo3);
    store_rows(r0 + 4u, c0 + 3u, n4, hi3);
    store_rows(r0, c0 + 4u, n4, lo4);
    store_rows(r0 + 4u, c0 + 4u, n4, hi4);
    store_rows(r0, c0 + 5u, n4, lo5);
    store_rows(r0 + 4u, c0 + 5u, n4, hi5);
    store_rows(r0, c0 + 6u, n4, lo6);
    store_rows(r0 + 4u, c0 + 6u, n4, hi6);
    store_rows(r0, c0 + 7u, n4, lo7);
    store_rows(r0 + 4u, c0 + 7u, n4, hi7);
}

// Workgroups of gemm_vec4_narrow and gemm_vec4_wide: x = column tiles (of 8 and 32), y
// (folded with z) = row tiles of 64 invocations. The tile lives in matrices, not arrays:
// llvmpipe keeps indexed private arrays in memory, while acc += W · A is straight-line vector
// code. Column r of acc_j (lo_j, hi_j) is output row r0 + r (r0 + 4 + r) at vec4 column c0 + j.
@compute @workgroup_size(64)
fn gemm_vec4_narrow(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                    @builtin(local_invocation_id) lid: vec3<u32>) {
    let n4 = p.n / 4u;
    let k4 = p.k / 4u;
    let r0 = (tile_row(wid, nwg) * 64u + lid.x) * 4u;
    if (r0 >= p.m) {
        return;
    }
    let c0 = wid.x * 2u;
    let c1 = min(c0 + 1u, n4 - 1u);
    let quad = row_quad(r0, k4);
    var acc0 = mat4x4<f32>();
    var acc1 = mat4x4<f32>();
    // Blocks of K_BLOCK products summed apart, as in `gemm`.
    for (var k0 = 0u; k0 < k4; k0 += K_BLOCK / 4u) {
        var part0 = mat4x4<f32>();
        var part1 = mat4x4<f32>();
        for (var kk = k0; kk < min(k0 + K_BLOCK / 4u, k4); kk++) {
            let am = a_block(quad, kk);
            part0 += w_block(kk, c0, n4) * am;
            part1 += w_block(kk, c1, n4) * am;
        }
        acc0 += part0;
        acc1 += part1;
    }
    store_rows(r0, c0, n4, acc0);
    store_rows(r0, c0 + 1u, n4, acc1);
}

// 8 × 32 was as fast as 8 × 16 on the project convs and 1.2–1.7× faster elsewhere.
@compute @workgroup_size(64)
fn gemm_vec4_wide(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_id) lid: vec3<u32>) {
    let n4 = p.n / 4u;
    let k4 = p.k / 4u;
    let r0 = (tile_row(wid, nwg) * 64u + lid.x) * 8u;
    if (r0 >= p.m) {
        return;
    }
    let c0 = wid.x * 8u;
    let last = n4 - 1u;
    let quad_lo = row_quad(r0, k4);
    let quad_hi = row_quad(r0 + 4u, k4);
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
    // Blocks of K_BLOCK products summed apart, as in `gemm`.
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
            let am_lo = a_block(quad_lo, kk);
            let am_hi = a_block(quad_hi, kk);
            let w0 = w_block(kk, c0, n4);
            plo0 += w0 * am_lo;
            phi0 += w0 * am_hi;
            let w1 = w_block(kk, min(c0 + 1u, last), n4);
            plo1 += w1 * am_lo;
            phi1 += w1 * am_hi;
            let w2 = w_block(kk, min(c0 + 2u, last), n4);
            plo2 += w2 * am_lo;
            phi2 += w2 * am_hi;
            let w3 = w_block(kk, min(c0 + 3u, last), n4);
            plo3 += w3 * am_lo;
            phi3 += w3 * am_hi;
            let w4 = w_block(kk, min(c0 + 4u, last), n4);
            plo4 += w4 * am_lo;
            phi4 += w4 * am_hi;
            let w5 = w_block(kk, min(c0 + 5u, last), n4);
            plo5 += w5 * am_lo;
            phi5 += w5 * am_hi;
            let w6 = w_block(kk, min(c0 + 6u, last), n4);
            plo6 += w6 * am_lo;
            phi6 += w6 * am_hi;
            let w7 = w_block(kk, min(c0 + 7u, last), n4);
            plo7 += w7 * am_lo;
            phi7 += w7 * am_hi;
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

// row_norm4 for the scalar entry point (any k).
fn row_norm(base: u32) -> vec2<f32> {
    if (NORM == 0u) {
        return vec2<f32>(0.0, 1.0);
    }
    var sum = 0.0;
    for (var i = 0u; i < p.k; i++) {
        sum += f32(a[base + i]);
    }
    let mean = sum / f32(p.k);
    var sq = 0.0;
    for (var i = 0u; i < p.k; i++) {
        let d = f32(a[base + i]) - mean;
        sq += d * d;
    }
    return vec2<f32>(mean, inverseSqrt(sq / f32(p.k) + 1e-5));
}

@compute @workgroup_size(64)
fn gemm(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = flat_id(wid, nwg, lid);
    let col_tiles = (p.n + TN - 1u) / TN;
    let row_tiles = (p.m + TM - 1u) / TM;
    if (id >= col_tiles * row_tiles) {
        return;
    }
    let r0 = (id / col_tiles) * TM;
    let c0 = (id % col_tiles) * TN;
    var rows: array<u32, 4>;
    var gate_base: array<u32, 4>;
    var norms: array<vec2<f32>, 4>;
    for (var i = 0u; i < TM; i++) {
        rows[i] = min(r0 + i, p.m - 1u) * p.k;
        gate_base[i] = (min(r0 + i, p.m - 1u) / max(p.gate_rows, 1u)) * p.k;
        norms[i] = row_norm(rows[i]);
    }
    let cols = vec4<u32>(min(c0, p.n - 1u), min(c0 + 1u, p.n - 1u), min(c0 + 2u, p.n - 1u),
                         min(c0 + 3u, p.n - 1u));
    // Sums of K_BLOCK products added to the total: rounding grows with K/K_BLOCK + K_BLOCK
    // additions rather than K, as in the blocked sums of a CPU BLAS.
    var acc: array<vec4<f32>, 4>;
    for (var k0 = 0u; k0 < p.k; k0 += K_BLOCK) {
        // Zeroed by its constructor: a bare `var part: …;` in a loop body was not zeroed again
        // on each pass in Chromium (Dawn, on SwiftShader), which summed every block's prefix.
        var part = array<vec4<f32>, 4>();
        for (var kk = k0; kk < min(k0 + K_BLOCK, p.k); kk++) {
            let base = kk * p.n;
            let wv = vec4<f32>(f32(w[base + cols.x]), f32(w[base + cols.y]), f32(w[base + cols.z]), f32(w[base + cols.w]));
            for (var i = 0u; i < TM; i++) {
                var av = f32(a[rows[i] + kk]);
                if (NORM != 0u) {
                    av = (av - norms[i].x) * norms[i].y * f32(ln[kk]) + f32(ln[p.k + kk]);
                }
                if (p.gate_rows != 0u) {
                    av *= f32(gate[gate_base[i] + kk]);
                }
                part[i] += av * wv;
            }
        }
        for (var i = 0u; i < TM; i++) {
            acc[i] += part[i];
        }
    }
    for (var i = 0u; i < TM; i++) {
        let r = r0 + i;
        if (r >= p.m) {
            break;
        }
        for (var j = 0u; j < TN; j++) {
            let c = c0 + j;
            if (c >= p.n) {
                break;
            }
            var v = acc[i][j];
            if (p.has_bias != 0u) {
                v += f32(bias[c]);
            }
            if (SHORTCUT == 0u) {
                v = activate(v);
            }
            if (p.residual_rows != 0u) {
                v += f32(residual[(r % p.residual_rows) * p.n + c]);
            }
            if (SHORTCUT != 0u) {
                v = activate(v);
            }
            out[r * p.n + c] = real(v);
        }
    }
}

// gemm_tiled, for GPUs: a 64 × 64 block of out per workgroup of 256 invocations (16 × 16),
// each holding a 4 × 4 tile in four vec4 accumulators (16 registers, not 256). A and W pass
// through workgroup memory in k-steps of 16, loaded by all 256 lanes as coalesced vec4s (A
// along k, W along n; the SE gate applied on the way in); A is stored transposed, so that the
// inner loop reads the 4 rows of a thread as one vec4. Rows of 17 vec4s keep neighbouring
// lanes on different banks. k and n multiples of 4; any m; edges load zeros and mask stores.
const TILE_ROWS: u32 = 64u;
const TILE_K: u32 = 16u;
const TILE_STRIDE: u32 = 17u;
var<workgroup> tile_a: array<vec4<f32>, 272>;
var<workgroup> tile_w: array<vec4<f32>, 272>;
var<workgroup> tile_norms: array<vec2<f32>, 64>;

@compute @workgroup_size(256)
fn gemm_tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) t: u32) {
    let n4 = p.n / 4u;
    let k4 = p.k / 4u;
    let m0 = tile_row(wid, nwg) * TILE_ROWS;
    let c0 = wid.x * 16u;
    let tx = t % 16u;
    let ty = t / 16u;
    // What this lane loads: a row of A with 4 k, and a k-row of W with 4 columns.
    let ar = t / 4u;
    let aq = t % 4u;
    let wr = t / 16u;
    let wq = t % 16u;
    // The block's 64 row statistics, once (the first 64 lanes, a row each); without the norm
    // (a pipeline constant, so uniform) neither they nor their barrier are there.
    if (NORM != 0u) {
        if (t < TILE_ROWS) {
            tile_norms[t] = row_norm4(min(m0 + t, p.m - 1u) * k4, k4);
        }
        workgroupBarrier();
    }
    var acc0 = vec4<f32>();
    var acc1 = vec4<f32>();
    var acc2 = vec4<f32>();
    var acc3 = vec4<f32>();
    for (var kb = 0u; kb < k4; kb += TILE_K / 4u) {
        var av = vec4<f32>();
        let row = m0 + ar;
        if (row < p.m && kb + aq < k4) {
            av = load_a4(row * k4 + kb + aq);
            if (NORM != 0u) {
                av = normed4(av, tile_norms[ar], kb + aq);
            }
            if (p.gate_rows != 0u) {
                av *= vec4<f32>(gate4[(row / p.gate_rows) * k4 + kb + aq]);
            }
        }
        for (var j = 0u; j < 4u; j++) {
            tile_a[(aq * 4u + j) * TILE_STRIDE + ar / 4u][ar % 4u] = av[j];
        }
        var wv = vec4<f32>();
        if (kb * 4u + wr < p.k && c0 + wq < n4) {
            wv = vec4<f32>(w4[(kb * 4u + wr) * n4 + c0 + wq]);
        }
        tile_w[wr * TILE_STRIDE + wq] = wv;
        workgroupBarrier();
        // The tile's TILE_K (= K_BLOCK) products summed apart, as in `gemm`.
        var part0 = vec4<f32>();
        var part1 = vec4<f32>();
        var part2 = vec4<f32>();
        var part3 = vec4<f32>();
        for (var kk = 0u; kk < TILE_K; kk++) {
            let a = tile_a[kk * TILE_STRIDE + ty];
            let b = tile_w[kk * TILE_STRIDE + tx];
            part0 += a.x * b;
            part1 += a.y * b;
            part2 += a.z * b;
            part3 += a.w * b;
        }
        acc0 += part0;
        acc1 += part1;
        acc2 += part2;
        acc3 += part3;
        workgroupBarrier();
    }
    let r0 = m0 + ty * 4u;
    let c = c0 + tx;
    if (c < n4) {
        if (r0 < p.m) { store4(r0, c, n4, acc0); }
        if (r0 + 1u < p.m) { store4(r0 + 1u, c, n4, acc1); }
        if (r0 + 2u < p.m) { store4(r0 + 2u, c, n4, acc2); }
        if (r0 + 3u < p.m) { store4(r0 + 3u, c, n4, acc3); }
    }
}
