// The adapter's peaks (`thermalloc peaks`, clpeak-style): multiply-add throughput in the module's
// `real`, storage-buffer copy bandwidth, texture-load bandwidth and the cost of a dispatch. Each
// entry point writes what it computed, so that no compiler can drop the work, and what it
// writes is known exactly (kernels/peaks.rs checks it against a CPU reference).

struct PeakParams {
    // Invocations that do work (vec4s copied, texels read, chains run).
    count: u32,
    // Multiply-adds per chain, or texels each invocation reads.
    iterations: u32,
    // Each chain runs x ← x·scale + step: the benchmark gives 1 and 0, the tests 1 and 1/16,
    // and only the uniform knows which.
    scale: f32,
    step: f32,
}

@group(0) @binding(0) var<uniform> p: PeakParams;
@group(0) @binding(1) var<storage, read> src: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> dst: array<real4>;
@group(0) @binding(3) var texels: texture_2d<f32>;

// Eight independent chains of vec4 multiply-adds per invocation: enough in flight to hide an
// FMA unit's latency on a CPU's SIMD lanes and on a GPU's. 64 FLOPs per iteration. Written
// x·a + b as the kernels write theirs: llvmpipe runs WGSL's fma() 3.6× slower (16 against 57
// GFLOP/s on this 2-core VM), and no kernel calls it.
@compute @workgroup_size(64)
fn fma_chains(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = flat_id(wid, nwg, lid);
    if (i >= p.count) {
        return;
    }
    let a = real4(real(p.scale));
    let b = real4(real(p.step));
    let base = real(i % 8u);
    var x0 = real4(base);
    var x1 = x0 + real4(1.0);
    var x2 = x0 + real4(2.0);
    var x3 = x0 + real4(3.0);
    var x4 = x0 + real4(4.0);
    var x5 = x0 + real4(5.0);
    var x6 = x0 + real4(6.0);
    var x7 = x0 + real4(7.0);
    for (var n = 0u; n < p.iterations; n++) {
        x0 = x0 * a + b;
        x1 = x1 * a + b;
        x2 = x2 * a + b;
        x3 = x3 * a + b;
        x4 = x4 * a + b;
        x5 = x5 * a + b;
        x6 = x6 * a + b;
        x7 = x7 * a + b;
    }
    dst[i] = ((x0 + x1) + (x2 + x3)) + ((x4 + x5) + (x6 + x7));
}

// One vec4 read and one written per invocation, consecutive lanes on consecutive vec4s.
@compute @workgroup_size(64)
fn copy_vec4s(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = flat_id(wid, nwg, lid);
    if (i >= p.count) {
        return;
    }
    dst[i] = real4(src[i]);
}

// `iterations` texels read per invocation, `count` apart (so that consecutive lanes read
// consecutive texels), summed into one vec4.
@compute @workgroup_size(64)
fn texture_loads(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = flat_id(wid, nwg, lid);
    if (i >= p.count) {
        return;
    }
    var sum = vec4<f32>(0.0);
    for (var n = 0u; n < p.iterations; n++) {
        sum += textureLoad(texels, texel_at(n * p.count + i), 0);
    }
    dst[i] = real4(sum);
}

// Nothing but the dispatch: every invocation returns (count is 0).
@compute @workgroup_size(64)
fn empty_dispatch(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = flat_id(wid, nwg, lid);
    if (i < p.count) {
        dst[i] = real4(0.0);
    }
}
