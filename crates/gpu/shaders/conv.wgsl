// Dense k×k conv, NHWC, as an implicit GEMM (rows: output pixels, columns: output channels,
// K = k·k·C_in read straight from the input), with the folded BN as bias, the residual added
// when has_residual, then the pipeline's ACT: ResNet's relu(bn(conv(x)) + shortcut) in one pass.
// weight is [k, k, C_in, C_out] (C_out fastest).
//   conv: any shape; one output number per invocation (the portable reference).
//   conv_vec4: C_out a multiple of 8. Each invocation makes 4 neighbouring output pixels of 8
//     channels; the channel group comes from the workgroup id, so the weight loads are uniform,
//     and each input number loaded serves 8 channels (llvmpipe makes every non-uniform load a
//     loop over the lanes).
//   im2col, im2col_vec4 (at the end): the same conv as a gather into a column matrix for the
//     GEMM kernels.

struct ConvParams {
    batch: u32,
    height: u32,
    width: u32,
    in_ch: u32,
    out_height: u32,
    out_width: u32,
    out_ch: u32,
    kernel: u32,
    stride: u32,
    pad_top: u32,
    pad_left: u32,
    has_residual: u32,
}

@group(0) @binding(0) var<uniform> p: ConvParams;
@group(0) @binding(1) var<storage, read> x: array<real>;
@group(0) @binding(2) var<storage, read> weight: array<real>;
@group(0) @binding(3) var<storage, read> bias: array<real>;
@group(0) @binding(4) var<storage, read> residual: array<real>;
@group(0) @binding(5) var<storage, read_write> out: array<real>;

@compute @workgroup_size(64)
fn conv(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = flat_id(wid, nwg, lid);
    if (id >= p.batch * p.out_height * p.out_width * p.out_ch) {
        return;
    }
    let co = id % p.out_ch;
    let pixel = id / p.out_ch;
    let ox = pixel % p.out_width;
    let oy = (pixel / p.out_width) % p.out_height;
    let b = pixel / (p.out_width * p.out_height);
    var acc = f32(bias[co]);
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
            let src = ((b * p.height + u32(iy)) * p.width + u32(ix)) * p.in_ch;
            let taps = (ky * p.kernel + kx) * p.in_ch;
            for (var ci = 0u; ci < p.in_ch; ci++) {
                acc += f32(x[src + ci]) * f32(weight[(taps + ci) * p.out_ch + co]);
            }
        }
    }
    if (p.has_residual != 0u) {
        acc += f32(residual[id]);
    }
    out[id] = real(activate(acc));
}

const PIXELS: u32 = 4u;

@group(0) @binding(6) var<storage, read> xs: array<real>;
@group(0) @binding(7) var<storage, read> weight4: array<real4>;
@group(0) @binding(8) var<storage, read> bias4: array<real4>;
@group(0) @binding(9) var<storage, read> residual4: array<real4>;
@group(0) @binding(10) var<storage, read_write> out4: array<real4>;

// Workgroups: x = channel groups of 8, y (folded with z) = tiles of 64 strips of 4 pixels.
@compute @workgroup_size(64)
fn conv_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let cout4 = p.out_ch / 4u;
    let c4 = 2u * wid.x;
    let strips = (p.out_width + PIXELS - 1u) / PIXELS;
    let strip = tile_row(wid, nwg) * 64u + lid.x;
    if (strip >= p.batch * p.out_height * strips) {
        return;
    }
    let ox0 = (strip % strips) * PIXELS;
    let oy = (strip / strips) % p.out_height;
    let b = strip / (strips * p.out_height);
    var acc: array<vec4<f32>, 8>;
    for (var t = 0u; t < PIXELS; t++) {
        acc[2u * t] = vec4<f32>(bias4[c4]);
        acc[2u * t + 1u] = vec4<f32>(bias4[c4 + 1u]);
    }
    for (var ky = 0u; ky < p.kernel; ky++) {
        let iy = i32(oy * p.stride + ky) - i32(p.pad_top);
        if (iy < 0 || iy >= i32(p.height)) {
            continue;
        }
        let row = (b * p.height + u32(iy)) * p.width;
        for (var kx = 0u; kx < p.kernel; kx++) {
            // Each pixel's input offset; one outside the frame (or past the row's end) reads a
            // clamped address and counts zero.
            var src: array<u32, 4>;
            var inside: array<bool, 4>;
            for (var t = 0u; t < PIXELS; t++) {
                let ix = i32((ox0 + t) * p.stride + kx) - i32(p.pad_left);
                inside[t] = ix >= 0 && ix < i32(p.width) && ox0 + t < p.out_width;
                src[t] = (row + u32(clamp(ix, 0, i32(p.width) - 1))) * p.in_ch;
            }
            let taps = (ky * p.kernel + kx) * p.in_ch;
            for (var ci = 0u; ci < p.in_ch; ci++) {
                let w0 = vec4<f32>(weight4[(taps + ci) * cout4 + c4]);
                let w1 = vec4<f32>(weight4[(taps + ci) * cout4 + c4 + 1u]);
                for (var t = 0u; t < PIXELS; t++) {
                    let v = select(0.0, f32(xs[src[t] + ci]), inside[t]);
                    acc[2u * t] += v * w0;
                    acc[2u * t + 1u] += v * w1;
                }
            }
        }
    }
    for (var t = 0u; t < PIXELS; t++) {
        let ox = ox0 + t;
        if (ox < p.out_width) {
            let o = ((b * p.out_height + oy) * p.out_width + ox) * cout4 + c4;
            var lo = acc[2u * t];
            var hi = acc[2u * t + 1u];
            if (p.has_residual != 0u) {
                lo += vec4<f32>(residual4[o]);
                hi += vec4<f32>(residual4[o + 1u]);
            }
            out4[o] = real4(activate4(lo));
            out4[o + 1u] = real4(activate4(hi));
        }
    }
}

// im2col: the implicit GEMM's A written out for the GEMM kernels (whose variants llvmpipe runs
// several times faster than conv_vec4): cols [batch·pixels, K4], K4 = k·k·C_in rounded up to a
// multiple of 4, column (ky·k + kx)·C_in + ci, zero outside the frame and in the padding columns.
// One invocation per (output pixel, tap) copies that tap's C_in channels, so the index
// arithmetic (integer division is scalar on llvmpipe) is paid once per channel run.
//   im2col_vec4: C_in a multiple of 4 (every conv after a ResNet's stem), vec4 copies.
//   im2col_coalesced (last): the same for GPUs, one vec4 per invocation.
@group(0) @binding(11) var<storage, read> xi: array<real>;
@group(0) @binding(12) var<storage, read_write> cols: array<real>;
@group(0) @binding(13) var<storage, read> xi4: array<real4>;
@group(0) @binding(14) var<storage, read_write> cols4: array<real4>;

// (first input element of the tap's run or -1 outside the frame, first column) of invocation id.
fn im2col_source(id: u32, k4: u32) -> vec2<i32> {
    let taps = p.kernel * p.kernel;
    let tap = id % taps;
    let pixel = id / taps;
    let ox = pixel % p.out_width;
    let oy = (pixel / p.out_width) % p.out_height;
    let b = pixel / (p.out_width * p.out_height);
    let iy = i32(oy * p.stride + tap / p.kernel) - i32(p.pad_top);
    let ix = i32(ox * p.stride + tap % p.kernel) - i32(p.pad_left);
    let inside = iy >= 0 && iy < i32(p.height) && ix >= 0 && ix < i32(p.width);
    let src = select(-1, i32(((b * p.height + u32(max(iy, 0))) * p.width + u32(max(ix, 0))) * p.in_ch), inside);
    return vec2<i32>(src, i32(pixel * k4 + tap * p.in_ch));
}

@compute @workgroup_size(64)
fn im2col(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_id) lid: vec3<u32>) {
    let taps = p.kernel * p.kernel;
    let k4 = (taps * p.in_ch + 3u) / 4u * 4u;
    let id = flat_id(wid, nwg, lid);
    if (id >= p.batch * p.out_height * p.out_width * taps) {
        return;
    }
    let at = im2col_source(id, k4);
    for (var c = 0u; c < p.in_ch; c++) {
        var v = 0.0;
        if (at.x >= 0) {
            v = f32(xi[u32(at.x) + c]);
        }
        cols[u32(at.y) + c] = real(v);
    }
    // The last tap also zeroes the row's padding columns.
    if (id % taps == taps - 1u) {
        for (var c = u32(at.y) + p.in_ch; c % 4u != 0u; c++) {
            cols[c] = real(0.0);
        }
    }
}

@compute @workgroup_size(64)
fn im2col_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_id) lid: vec3<u32>) {
    let taps = p.kernel * p.kernel;
    let id = flat_id(wid, nwg, lid);
    if (id >= p.batch * p.out_height * p.out_width * taps) {
        return;
    }
    let at = im2col_source(id, taps * p.in_ch);
    let dst = u32(at.y) / 4u;
    for (var c = 0u; c < p.in_ch / 4u; c++) {
        var v = vec4<f32>(0.0);
        if (at.x >= 0) {
            v = vec4<f32>(xi4[u32(at.x) / 4u + c]);
        }
        cols4[dst + c] = real4(v);
    }
}

// im2col_coalesced, for GPUs: one vec4 of channels per invocation, neighbouring lanes on
// neighbouring vec4s of one tap, so each warp's loads and stores are contiguous runs. C_in a
// multiple of 4.
@compute @workgroup_size(64)
fn im2col_coalesced(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                    @builtin(local_invocation_id) lid: vec3<u32>) {
    let c4n = p.in_ch / 4u;
    let taps = p.kernel * p.kernel;
    let id = flat_id(wid, nwg, lid);
    if (id >= p.batch * p.out_height * p.out_width * taps * c4n) {
        return;
    }
    let at = im2col_source(id / c4n, taps * p.in_ch);
    var v = vec4<f32>(0.0);
    if (at.x >= 0) {
        v = vec4<f32>(xi4[u32(at.x) / 4u + id % c4n]);
    }
    cols4[u32(at.y) / 4u + id % c4n] = real4(v);
}
