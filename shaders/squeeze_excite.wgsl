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
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> pooled_out: array<f32>;
@group(0) @binding(3) var<storage, read> pooled: array<f32>;
@group(0) @binding(4) var<storage, read> w1: array<f32>;
@group(0) @binding(5) var<storage, read> b1: array<f32>;
@group(0) @binding(6) var<storage, read_write> hidden_out: array<f32>;
@group(0) @binding(7) var<storage, read> hidden: array<f32>;
@group(0) @binding(8) var<storage, read> w2: array<f32>;
@group(0) @binding(9) var<storage, read> b2: array<f32>;
@group(0) @binding(10) var<storage, read_write> gate_out: array<f32>;

@compute @workgroup_size(64)
fn se_mean(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = flat_id(wid, nwg, lid);
    if (id >= p.batch * p.channels) {
        return;
    }
    let c = id % p.channels;
    let b = id / p.channels;
    var sum = 0.0;
    for (var i = 0u; i < p.pixels; i++) {
        sum += x[(b * p.pixels + i) * p.channels + c];
    }
    pooled_out[id] = sum / f32(p.pixels);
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
    var acc = b1[j];
    for (var c = 0u; c < p.channels; c++) {
        acc += pooled[b * p.channels + c] * w1[j * p.channels + c];
    }
    hidden_out[id] = silu(acc);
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
    var acc = b2[c];
    for (var j = 0u; j < p.squeeze; j++) {
        acc += hidden[b * p.squeeze + j] * w2[c * p.squeeze + j];
    }
    gate_out[id] = sigmoid(acc);
}
