// Max-pool k×k, stride and zero padding that never wins the max (nn.MaxPool2d), NHWC, one
// output number per invocation.

struct MaxPoolParams {
    batch: u32,
    height: u32,
    width: u32,
    channels: u32,
    out_height: u32,
    out_width: u32,
    kernel: u32,
    stride: u32,
    pad: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: MaxPoolParams;
@group(0) @binding(1) var<storage, read> x: array<real>;
@group(0) @binding(2) var<storage, read_write> out: array<real>;

@compute @workgroup_size(64)
fn max_pool(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = flat_id(wid, nwg, lid);
    if (id >= p.batch * p.out_height * p.out_width * p.channels) {
        return;
    }
    let c = id % p.channels;
    let pixel = id / p.channels;
    let ox = pixel % p.out_width;
    let oy = (pixel / p.out_width) % p.out_height;
    let b = pixel / (p.out_width * p.out_height);
    // Every window holds at least one input pixel when pad < kernel, as PyTorch requires.
    var best = -F32_MAX;
    for (var ky = 0u; ky < p.kernel; ky++) {
        let iy = i32(oy * p.stride + ky) - i32(p.pad);
        if (iy < 0 || iy >= i32(p.height)) {
            continue;
        }
        for (var kx = 0u; kx < p.kernel; kx++) {
            let ix = i32(ox * p.stride + kx) - i32(p.pad);
            if (ix >= 0 && ix < i32(p.width)) {
                best = max(best, f32(x[((b * p.height + u32(iy)) * p.width + u32(ix)) * p.channels + c]));
            }
        }
    }
    out[id] = real(best);
}
