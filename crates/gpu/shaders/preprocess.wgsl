// Thermal preprocessing (§4) of a batch of frames of any sizes, at each frame's own size until
// the final resize. Frames lie one after another in `raw` (f32 values of the 8- or 16-bit
// pixels); `frames` says where each starts and how big it is. z of the dispatch is the frame.
//   frame_range:       lo/hi of each frame (its min..max, or the fixed range)
//   scale_contrast:    P' = clamp(a·P + b) with P on the 8-bit scale           raw → pre
//   blur_rows:         horizontal Gaussian, reflect-101                        pre → tmp
//   blur_cols_sharpen: vertical Gaussian and T' = clamp(P' + h·(P' − G))       tmp, pre → pre
//   resize_normalize:  bilinear (half-pixel), /255, 3 channels, mean/std       pre → input NHWC

struct FrameInfo {
    width: u32,
    height: u32,
    offset: u32,
    sixteen_bit: u32,
}

struct PreParams {
    out_height: u32,
    out_width: u32,
    radius: u32,
    minmax: u32,
    fixed_lo: f32,
    fixed_hi: f32,
    contrast: f32,
    brightness: f32,
    sharpen: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
    pixel_mean: vec4<f32>,
    pixel_std: vec4<f32>,
}

@group(0) @binding(0) var<uniform> p: PreParams;
@group(0) @binding(1) var<storage, read> frames: array<FrameInfo>;
@group(0) @binding(2) var<storage, read> raw: array<f32>;
@group(0) @binding(3) var<storage, read_write> ranges_out: array<vec2<f32>>;
@group(0) @binding(4) var<storage, read> ranges: array<vec2<f32>>;
@group(0) @binding(5) var<storage, read_write> pre_out: array<f32>;
@group(0) @binding(6) var<storage, read> pre: array<f32>;
@group(0) @binding(7) var<storage, read_write> tmp_out: array<f32>;
@group(0) @binding(8) var<storage, read> tmp: array<f32>;
@group(0) @binding(9) var<storage, read> taps: array<f32>;
@group(0) @binding(10) var<storage, read_write> input_out: array<real>;

var<workgroup> partial_min: array<f32, 64>;
var<workgroup> partial_max: array<f32, 64>;

// One workgroup per frame.
@compute @workgroup_size(64)
fn frame_range(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let f = frames[wid.z];
    let count = f.width * f.height;
    var lo = 3.0e38;
    var hi = -3.0e38;
    for (var i = lid.x; i < count; i += 64u) {
        let v = raw[f.offset + i];
        lo = min(lo, v);
        hi = max(hi, v);
    }
    partial_min[lid.x] = lo;
    partial_max[lid.x] = hi;
    for (var step = 32u; step > 0u; step >>= 1u) {
        workgroupBarrier();
        if (lid.x < step) {
            partial_min[lid.x] = min(partial_min[lid.x], partial_min[lid.x + step]);
            partial_max[lid.x] = max(partial_max[lid.x], partial_max[lid.x + step]);
        }
    }
    if (lid.x == 0u) {
        if (p.minmax != 0u) {
            ranges_out[wid.z] = vec2<f32>(partial_min[0], partial_max[0]);
        } else {
            ranges_out[wid.z] = vec2<f32>(p.fixed_lo, p.fixed_hi);
        }
    }
}

@compute @workgroup_size(64)
fn scale_contrast(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_id) lid: vec3<u32>) {
    let f = frames[wid.z];
    let i = flat_id(wid, nwg, lid);
    if (i >= f.width * f.height) {
        return;
    }
    var v = raw[f.offset + i];
    if (f.sixteen_bit != 0u) {
        let r = ranges[wid.z];
        if (r.y == r.x) {
            v = 0.0;
        } else {
            v = clamp(255.0 * (v - r.x) / (r.y - r.x), 0.0, 255.0);
        }
    }
    pre_out[f.offset + i] = clamp(p.contrast * v + p.brightness, 0.0, 255.0);
}

// OpenCV's BORDER_REFLECT_101 (−1 reads 1, n reads n−2), repeated for radii beyond the frame.
fn reflect101(index: i32, n: i32) -> i32 {
    if (n == 1) {
        return 0;
    }
    var i = index;
    loop {
        if (i < 0) {
            i = -i;
        }
        if (i >= n) {
            i = 2 * n - 2 - i;
        }
        if (i >= 0 && i < n) {
            break;
        }
    }
    return i;
}

@compute @workgroup_size(64)
fn blur_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let f = frames[wid.z];
    let i = flat_id(wid, nwg, lid);
    if (i >= f.width * f.height) {
        return;
    }
    let x = i32(i % f.width);
    let row = f.offset + (i / f.width) * f.width;
    let r = i32(p.radius);
    var acc = 0.0;
    for (var t = -r; t <= r; t++) {
        acc += taps[u32(t + r)] * pre[row + u32(reflect101(x + t, i32(f.width)))];
    }
    tmp_out[f.offset + i] = acc;
}

@compute @workgroup_size(64)
fn blur_cols_sharpen(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                     @builtin(local_invocation_id) lid: vec3<u32>) {
    let f = frames[wid.z];
    let i = flat_id(wid, nwg, lid);
    if (i >= f.width * f.height) {
        return;
    }
    let x = i % f.width;
    let y = i32(i / f.width);
    let r = i32(p.radius);
    var g = 0.0;
    for (var t = -r; t <= r; t++) {
        g += taps[u32(t + r)] * tmp[f.offset + u32(reflect101(y + t, i32(f.height))) * f.width + x];
    }
    let v = pre_out[f.offset + i];
    pre_out[f.offset + i] = clamp(v + p.sharpen * (v - g), 0.0, 255.0);
}

// Source coordinate of PyTorch's bilinear, align_corners=False: (i0, i1, fraction).
fn source_coord(d: u32, n_in: u32, n_out: u32) -> vec3<f32> {
    let s = clamp((f32(d) + 0.5) * f32(n_in) / f32(n_out) - 0.5, 0.0, f32(n_in - 1u));
    let i0 = floor(s);
    return vec3<f32>(i0, min(i0 + 1.0, f32(n_in - 1u)), s - i0);
}

@compute @workgroup_size(64)
fn resize_normalize(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                    @builtin(local_invocation_id) lid: vec3<u32>) {
    let f = frames[wid.z];
    let i = flat_id(wid, nwg, lid);
    if (i >= p.out_width * p.out_height) {
        return;
    }
    let cx = source_coord(i % p.out_width, f.width, p.out_width);
    let cy = source_coord(i / p.out_width, f.height, p.out_height);
    let r0 = f.offset + u32(cy.x) * f.width;
    let r1 = f.offset + u32(cy.y) * f.width;
    let top = pre[r0 + u32(cx.x)] * (1.0 - cx.z) + pre[r0 + u32(cx.y)] * cx.z;
    let bottom = pre[r1 + u32(cx.x)] * (1.0 - cx.z) + pre[r1 + u32(cx.y)] * cx.z;
    let v = (top * (1.0 - cy.z) + bottom * cy.z) / 255.0;
    let o = (wid.z * p.out_width * p.out_height + i) * 3u;
    for (var c = 0u; c < 3u; c++) {
        input_out[o + c] = real((v - p.pixel_mean[c]) / p.pixel_std[c]);
    }
}
