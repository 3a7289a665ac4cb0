// The stem: a dense k×k conv, any stride, NHWC, folded BN as bias, SiLU.
// weight is [k, k, in, out] so neighbouring output channels read neighbouring weights.

struct StemParams {
    batch: u32,
    height: u32,
    width: u32,
    in_channels: u32,
    out_height: u32,
    out_width: u32,
    out_channels: u32,
    kernel: u32,
    stride: u32,
    pad_top: u32,
    pad_left: u32,
    act: u32,
}

@group(0) @binding(0) var<uniform> p: StemParams;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> weight: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64)
fn stem_conv(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = flat_id(wid, nwg, lid);
    let total = p.batch * p.out_height * p.out_width * p.out_channels;
    if (id >= total) {
        return;
    }
    let oc = id % p.out_channels;
    let pixel = id / p.out_channels;
    let ox = pixel % p.out_width;
    let oy = (pixel / p.out_width) % p.out_height;
    let b = pixel / (p.out_width * p.out_height);
    var acc = bias[oc];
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
            let src = ((b * p.height + u32(iy)) * p.width + u32(ix)) * p.in_channels;
            let wbase = (ky * p.kernel + kx) * p.in_channels * p.out_channels + oc;
            for (var ic = 0u; ic < p.in_channels; ic++) {
                acc += x[src + ic] * weight[wbase + ic * p.out_channels];
            }
        }
    }
    out[id] = activate(acc, p.act);
}
