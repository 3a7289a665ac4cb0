// Depthwise k×k conv, any stride, NHWC, with the folded BN as bias and SiLU.
// weight is [k·k, C] (tap-major) so neighbouring channels read neighbouring weights.

struct DepthwiseParams {
    batch: u32,
    height: u32,
    width: u32,
    channels: u32,
    out_height: u32,
    out_width: u32,
    kernel: u32,
    stride: u32,
    pad_top: u32,
    pad_left: u32,
    act: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: DepthwiseParams;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> weight: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64)
fn depthwise(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = flat_id(wid, nwg, lid);
    let total = p.batch * p.out_height * p.out_width * p.channels;
    if (id >= total) {
        return;
    }
    let c = id % p.channels;
    let pixel = id / p.channels;
    let ox = pixel % p.out_width;
    let oy = (pixel / p.out_width) % p.out_height;
    let b = pixel / (p.out_width * p.out_height);
    var acc = bias[c];
    for (var ky = 0u; ky < p.kernel; ky++) {
        let iy = i32(oy * p.stride + ky) - i32(p.pad_top);
        if (iy < 0 || iy >= i32(p.height)) {
            continue;
        }
        for (var kx = 0u; kx < p.kernel; kx++) {
            let ix = i32(ox * p.stride + kx) - i32(p.pad_left);
            if (ix < 0 || ix >= i32(p.width)) {
                continue;
            }
            let src = ((b * p.height + u32(iy)) * p.width + u32(ix)) * p.channels + c;
            acc += x[src] * weight[(ky * p.kernel + kx) * p.channels + c];
        }
    }
    out[id] = activate(acc, p.act);
}
