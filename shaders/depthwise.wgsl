// Depthwise k×k conv, NHWC, with the folded BN as bias and the pipeline's ACT (SiLU in B0). weight is [k·k, C] (tap-major).
//   depthwise_vec4: C a multiple of 4 (all of B0), KERNEL and STRIDE fixed per pipeline so the
//     loops unroll. Each invocation makes 4 neighbouring output pixels of 4 channels; the
//     channel group comes from the workgroup id (uniform weight loads) and each input row strip
//     is loaded once for all 4 pixels.
//   depthwise: any C, kernel and stride; one output number per invocation.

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
    _pad0: u32,
    _pad1: u32,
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
    out[id] = activate(acc);
}

override KERNEL: u32 = 3u;
override STRIDE: u32 = 1u;
const PIXELS: u32 = 4u;

@group(0) @binding(5) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> weight4: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read> bias4: array<vec4<f32>>;
@group(0) @binding(8) var<storage, read_write> out4: array<vec4<f32>>;

// Workgroups: x = channel groups of 4, y (folded with z) = tiles of 64 × 4 output pixels.
@compute @workgroup_size(64)
fn depthwise_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_id) lid: vec3<u32>) {
    let c4n = p.channels / 4u;
    let c4 = wid.x;
    let tiles_x = (p.out_width + PIXELS - 1u) / PIXELS;
    let tile = tile_row(wid, nwg) * 64u + lid.x;
    if (tile >= p.batch * p.out_height * tiles_x) {
        return;
    }
    let ox0 = (tile % tiles_x) * PIXELS;
    let oy = (tile / tiles_x) % p.out_height;
    let b = tile / (tiles_x * p.out_height);
    let bias = bias4[c4];
    var acc: array<vec4<f32>, 4>;
    for (var t = 0u; t < PIXELS; t++) {
        acc[t] = bias;
    }
    let ix0 = i32(ox0 * STRIDE) - i32(p.pad_left);
    for (var ky = 0u; ky < KERNEL; ky++) {
        let iy = i32(oy * STRIDE + ky) - i32(p.pad_top);
        if (iy < 0 || iy >= i32(p.height)) {
            continue;
        }
        let row = (b * p.height + u32(iy)) * p.width;
        // The input pixels under all 4 outputs' windows, zero outside the frame.
        var strip: array<vec4<f32>, 12>;
        for (var j = 0u; j < (PIXELS - 1u) * STRIDE + KERNEL; j++) {
            let ix = ix0 + i32(j);
            let inside = ix >= 0 && ix < i32(p.width);
            let v = x4[(row + u32(clamp(ix, 0, i32(p.width) - 1))) * c4n + c4];
            strip[j] = select(vec4<f32>(0.0), v, inside);
        }
        for (var kx = 0u; kx < KERNEL; kx++) {
            let wv = weight4[(ky * KERNEL + kx) * c4n + c4];
            for (var t = 0u; t < PIXELS; t++) {
                acc[t] += strip[t * STRIDE + kx] * wv;
            }
        }
    }
    for (var t = 0u; t < PIXELS; t++) {
        let ox = ox0 + t;
        if (ox < p.out_width) {
            let v = acc[t];
            let a = vec4<f32>(activate(v.x), activate(v.y), activate(v.z), activate(v.w));
            out4[((b * p.out_height + oy) * p.out_width + ox) * c4n + c4] = a;
        }
    }
}
