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
@group(0) @binding(1) var<storage, read> x: array<real>;
@group(0) @binding(2) var<storage, read> weight: array<real>;
@group(0) @binding(3) var<storage, read> bias: array<real>;
@group(0) @binding(4) var<storage, read_write> out: array<real>;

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
    var acc = f32(bias[c]);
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
            acc += f32(x[src]) * f32(weight[(ky * p.kernel + kx) * p.channels + c]);
        }
    }
    out[id] = real(activate(acc));
}

override KERNEL: u32 = 3u;
override STRIDE: u32 = 1u;
const PIXELS: u32 = 4u;

@group(0) @binding(5) var<storage, read> x4: array<real4>;
@group(0) @binding(6) var<storage, read> weight4: array<real4>;
@group(0) @binding(7) var<storage, read> bias4: array<real4>;
@group(0) @binding(8) var<storage, read_write> out4: array<real4>;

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
    let bias = vec4<f32>(bias4[c4]);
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
            let v = vec4<f32>(x4[(row + u32(clamp(ix, 0, i32(p.width) - 1))) * c4n + c4]);
            strip[j] = select(vec4<f32>(0.0), v, inside);
        }
        for (var kx = 0u; kx < KERNEL; kx++) {
            let wv = vec4<f32>(weight4[(ky * KERNEL + kx) * c4n + c4]);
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
            out4[((b * p.out_height + oy) * p.out_width + ox) * c4n + c4] = real4(a);
        }
    }
}

// depthwise_tiled, for GPUs: a workgroup of 128 makes a 4 × 4 tile of output pixels for 8
// channel groups (32 channels). The input under the tile, its halo included, is loaded once into
// workgroup memory by all lanes, neighbouring lanes taking neighbouring channel groups of one
// pixel (coalesced vec4 loads); each lane then sums its k × k window from there. Channels a
// multiple of 4 (a partial last group is masked), kernel ≤ 5 and stride ≤ 2 (halo side ≤ 11).
const DW_TILE: u32 = 4u;
const DW_GROUPS: u32 = 8u;
var<workgroup> dw_input: array<vec4<f32>, 968>;

@compute @workgroup_size(128)
fn depthwise_tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) t: u32) {
    let c4n = p.channels / 4u;
    let g = t % DW_GROUPS;
    let c4 = wid.x * DW_GROUPS + g;
    let cc = min(c4, c4n - 1u);
    let pix = t / DW_GROUPS;
    let tiles_x = (p.out_width + DW_TILE - 1u) / DW_TILE;
    let tiles_y = (p.out_height + DW_TILE - 1u) / DW_TILE;
    let tile = tile_row(wid, nwg);
    if (tile >= p.batch * tiles_y * tiles_x) {
        return;
    }
    let tx = tile % tiles_x;
    let ty = (tile / tiles_x) % tiles_y;
    let b = tile / (tiles_x * tiles_y);
    let side = (DW_TILE - 1u) * STRIDE + KERNEL;
    let iy0 = i32(ty * DW_TILE * STRIDE) - i32(p.pad_top);
    let ix0 = i32(tx * DW_TILE * STRIDE) - i32(p.pad_left);
    for (var i = pix; i < side * side; i += DW_TILE * DW_TILE) {
        let iy = iy0 + i32(i / side);
        let ix = ix0 + i32(i % side);
        let inside = iy >= 0 && iy < i32(p.height) && ix >= 0 && ix < i32(p.width);
        let y = u32(clamp(iy, 0, i32(p.height) - 1));
        let xx = u32(clamp(ix, 0, i32(p.width) - 1));
        let v = vec4<f32>(x4[((b * p.height + y) * p.width + xx) * c4n + cc]);
        dw_input[i * DW_GROUPS + g] = select(vec4<f32>(0.0), v, inside);
    }
    workgroupBarrier();
    let py = pix / DW_TILE;
    let px = pix % DW_TILE;
    var acc = vec4<f32>(bias4[cc]);
    for (var ky = 0u; ky < KERNEL; ky++) {
        for (var kx = 0u; kx < KERNEL; kx++) {
            let at = (py * STRIDE + ky) * side + px * STRIDE + kx;
            acc += dw_input[at * DW_GROUPS + g] * vec4<f32>(weight4[(ky * KERNEL + kx) * c4n + cc]);
        }
    }
    let oy = ty * DW_TILE + py;
    let ox = tx * DW_TILE + px;
    if (c4 < c4n && oy < p.out_height && ox < p.out_width) {
        let a = vec4<f32>(activate(acc.x), activate(acc.y), activate(acc.z), activate(acc.w));
        out4[((b * p.out_height + oy) * p.out_width + ox) * c4n + c4] = real4(a);
    }
}
