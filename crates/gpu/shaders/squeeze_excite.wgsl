// Squeeze-excitation in three steps, each one invocation per output number:
// se_mean: pooled[b, c] = mean over H×W of x[b, :, :, c]
// se_reduce: hidden[b, j] = SiLU(Σ_c pooled[b, c]·w1[j, c] + b1[j])
// se_expand: gate[b, c] = sigmoid(Σ_j hidden[b, j]·w2[c, j] + b2[c])
// The gate is applied by the project GEMM that follows (its gate input).

struct SeParams {
    batch: u32,
    pixels: u32,
    channels: u32,
    squeeze: u32,
}

@group(0) @binding(0) var<uniform> p: SeParams;
@group(0) @binding(1) var<storage, read> x: array<real>;
@group(0) @binding(2) var<storage, read_write> pooled_out: array<real>;
@group(0) @binding(3) var<storage, read> pooled: array<real>;
@group(0) @binding(4) var<storage, read> w1: array<real>;
@group(0) @binding(5) var<storage, read> b1: array<real>;
@group(0) @binding(6) var<storage, read_write> hidden_out: array<real>;
@group(0) @binding(7) var<storage, read> hidden: array<real>;
@group(0) @binding(8) var<storage, read> w2: array<real>;
@group(0) @binding(9) var<storage, read> b2: array<real>;
@group(0) @binding(10) var<storage, read_write> gate_out: array<real>;

// Σ over pixels first, first + stride, … of x[b, :, :, c] in blocks of 16 additions inside blocks
// of 256, so rounding grows with pixels/256 + 32 additions rather than with the pixels (tens of
// thousands in the early blocks at 270×480, all of one sign after SiLU).
fn pixel_sum(b: u32, c: u32, first: u32, stride: u32) -> f32 {
    var sum = 0.0;
    for (var i0 = first; i0 < p.pixels; i0 += 256u * stride) {
        var block = 0.0;
        for (var i1 = i0; i1 < min(i0 + 256u * stride, p.pixels); i1 += 16u * stride) {
            var part = 0.0;
            for (var i = i1; i < min(i1 + 16u * stride, p.pixels); i += stride) {
                part += f32(x[(b * p.pixels + i) * p.channels + c]);
            }
            block += part;
        }
        sum += block;
    }
    return sum;
}

@compute @workgroup_size(64)
fn se_mean(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = flat_id(wid, nwg, lid);
    if (id >= p.batch * p.channels) {
        return;
    }
    let c = id % p.channels;
    let b = id / p.channels;
    pooled_out[id] = real(pixel_sum(b, c, 0u, 1u) / f32(p.pixels));
}

@compute @workgroup_size(64)
fn se_reduce(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = flat_id(wid, nwg, lid);
    if (id >= p.batch * p.squeeze) {
        return;
    }
    let j = id % p.squeeze;
    let b = id / p.squeeze;
    var acc = f32(b1[j]);
    for (var c = 0u; c < p.channels; c++) {
        acc += f32(pooled[b * p.channels + c]) * f32(w1[j * p.channels + c]);
    }
    hidden_out[id] = real(silu(acc));
}

@compute @workgroup_size(64)
fn se_expand(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = flat_id(wid, nwg, lid);
    if (id >= p.batch * p.channels) {
        return;
    }
    let c = id % p.channels;
    let b = id / p.channels;
    var acc = f32(b2[c]);
    for (var j = 0u; j < p.squeeze; j++) {
        acc += f32(hidden[b * p.squeeze + j]) * f32(w2[c * p.squeeze + j]);
    }
    gate_out[id] = real(sigmoid(acc));
}

// se_excite: reduce and expand in one dispatch, one workgroup per image (z): the hidden layer
// (squeeze ≤ SE_MAX_SQUEEZE numbers) stays in workgroup memory, so the two steps cost one
// dispatch and no hidden tensor.
const SE_MAX_SQUEEZE: u32 = 256u;
var<workgroup> se_hidden: array<f32, 256>;

@compute @workgroup_size(64)
fn se_excite(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let b = wid.z;
    for (var j = t; j < p.squeeze; j += 64u) {
        var acc = f32(b1[j]);
        for (var c = 0u; c < p.channels; c++) {
            acc += f32(pooled[b * p.channels + c]) * f32(w1[j * p.channels + c]);
        }
        se_hidden[j] = silu(acc);
    }
    workgroupBarrier();
    for (var c = t; c < p.channels; c += 64u) {
        var acc = f32(b2[c]);
        for (var j = 0u; j < p.squeeze; j++) {
            acc += se_hidden[j] * f32(w2[c * p.squeeze + j]);
        }
        gate_out[b * p.channels + c] = real(sigmoid(acc));
    }
}

// se_mean_tiled, for GPUs: a workgroup of 256 per (image, 64 channels). Four lanes per channel
// walk the pixels four apart, neighbouring lanes on neighbouring channels (coalesced loads), and
// their partial sums meet in workgroup memory; se_mean's one lane per channel would leave most
// of a GPU idle on the early blocks' tens of thousands of pixels.
var<workgroup> se_partial: array<f32, 256>;

@compute @workgroup_size(256)
fn se_mean_tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_index) t: u32) {
    let b = tile_row(wid, nwg);
    if (b >= p.batch) {
        return;
    }
    let c = wid.x * 64u + t % 64u;
    let part = t / 64u;
    var sum = 0.0;
    if (c < p.channels) {
        sum = pixel_sum(b, c, part, 4u);
    }
    se_partial[t] = sum;
    workgroupBarrier();
    if (part == 0u && c < p.channels) {
        let total = se_partial[t] + se_partial[t + 64u] + se_partial[t + 128u] + se_partial[t + 192u];
        pooled_out[b * p.channels + c] = real(total / f32(p.pixels));
    }
}
