// An MBConv block's front half in one dispatch: expand 1×1 (folded BN, SiLU) → depthwise k×k
// (folded BN, SiLU) → each output tile's SE channel sums. The expanded activation, the largest
// tensor of the network, never goes to memory: it is computed for a tile of output pixels and
// its halo (neighbouring tiles recompute the halo) and kept in the invocation's or the
// workgroup's memory. The depthwise output and the sums go to memory; mbconv_pool turns the
// sums into the SE mean, and the SE gate scales inside the project GEMM as unfused.
//   x NHWC [B, H, W, Cin]; expand_w [Cin, E]; expand_b [E]; dw_w [k·k, E]; dw_b [E];
//   out NHWC [B, Ho, Wo, E]; sums f32 [B, ceil(Ho/4), ceil(Wo/4), E], one row per 4×4 output
//   quadrant whatever the variant's tile, so that the pool reads either variant's sums.
// Cin and E multiples of 4, KERNEL ≤ 5, STRIDE ≤ 2.

struct MbConvParams {
    batch: u32,
    height: u32,
    width: u32,
    in_channels: u32,
    channels: u32,
    out_height: u32,
    out_width: u32,
    pad_top: u32,
    pad_left: u32,
    quads_y: u32,
    quads_x: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: MbConvParams;
@group(0) @binding(1) var<storage, read> x4: array<real4>;
@group(0) @binding(2) var<storage, read> expand_w4: array<real4>;
@group(0) @binding(3) var<storage, read> expand_b4: array<real4>;
@group(0) @binding(4) var<storage, read> dw_w4: array<real4>;
@group(0) @binding(5) var<storage, read> dw_b4: array<real4>;
@group(0) @binding(6) var<storage, read_write> sums4: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> out4: array<real4>;
@group(0) @binding(8) var<storage, read> sums: array<f32>;
@group(0) @binding(9) var<storage, read_write> pooled: array<real>;

override KERNEL: u32 = 3u;
override STRIDE: u32 = 1u;
// Output pixels per side of a workgroup's tile: a multiple of QUAD.
override TILE: u32 = 4u;
// The output quadrant the sums are kept per.
const QUAD: u32 = 4u;
// Both variants' expanded tile, then their output tile for the sums: 16 KiB, WebGPU's
// default limit. (Private arrays of this size take lavapipe's compiler a minute.)
var<workgroup> tile_memory: array<vec4<f32>, 1024>;

fn silu4(v: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(silu(v.x), silu(v.y), silu(v.z), silu(v.w));
}

// Where input pixel (iy, ix) of image b starts in x4, or -1 outside the frame: there the
// expanded activation is zero, the depthwise conv's zero padding of its input.
fn input_base(b: u32, iy: i32, ix: i32) -> i32 {
    if (iy < 0 || iy >= i32(p.height) || ix < 0 || ix >= i32(p.width)) {
        return -1;
    }
    return i32(((b * p.height + u32(iy)) * p.width + u32(ix)) * (p.in_channels / 4u));
}

// The tile's first output row and column, and image, of a workgroup's tile index.
struct TileAt {
    b: u32,
    oy: u32,
    ox: u32,
}

fn tile_at(tile: u32) -> TileAt {
    let tiles_x = (p.out_width + TILE - 1u) / TILE;
    let tiles_y = (p.out_height + TILE - 1u) / TILE;
    return TileAt(tile / (tiles_x * tiles_y), ((tile / tiles_x) % tiles_y) * TILE, (tile % tiles_x) * TILE);
}

fn tile_count() -> u32 {
    return p.batch * ((p.out_height + TILE - 1u) / TILE) * ((p.out_width + TILE - 1u) / TILE);
}

// The input window of a tile: (TILE - 1)·STRIDE + KERNEL pixels a side.
fn window_side() -> u32 {
    return (TILE - 1u) * STRIDE + KERNEL;
}

// Where the sums of the quadrant holding output pixel (oy, ox) of image b go.
fn quad_row(b: u32, oy: u32, ox: u32) -> u32 {
    return (b * p.quads_y + oy / QUAD) * p.quads_x + ox / QUAD;
}

// mbconv_pixels, for llvmpipe: lanes take pixels and a workgroup two channel groups, as the
// GEMMs for llvmpipe do, so that weight loads are uniform (one load broadcast to the SIMD lanes,
// where a lane-varying load is a scalar loop) and the tile is as large as workgroup memory holds
// for 8 channels (side ≤ 22, TILE set per kernel and stride), to recompute little halo.
const PIXEL_GROUPS: u32 = 2u;

// Workgroups: x = pairs of channel groups, y (folded with z) = output tiles.
@compute @workgroup_size(64)
fn mbconv_pixels(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_id) lid: vec3<u32>) {
    let e4n = p.channels / 4u;
    let in4 = p.in_channels / 4u;
    let tile = tile_row(wid, nwg);
    if (tile >= tile_count()) {
        return;
    }
    let at = tile_at(tile);
    // An odd group count: the last workgroup computes its one group twice and stores it once.
    let c0 = wid.x * PIXEL_GROUPS;
    let c1 = min(c0 + 1u, e4n - 1u);
    let side = window_side();
    let iy0 = i32(at.oy * STRIDE) - i32(p.pad_top);
    let ix0 = i32(at.ox * STRIDE) - i32(p.pad_left);
    let bias0 = vec4<f32>(expand_b4[c0]);
    let bias1 = vec4<f32>(expand_b4[c1]);
    for (var i = lid.x; i < side * side; i += 64u) {
        let base = input_base(at.b, iy0 + i32(i / side), ix0 + i32(i % side));
        var e0 = vec4<f32>(0.0);
        var e1 = vec4<f32>(0.0);
        if (base >= 0) {
            var acc0 = bias0;
            var acc1 = bias1;
            for (var k4 = 0u; k4 < in4; k4++) {
                let xv = vec4<f32>(x4[u32(base) + k4]);
                let row = 4u * k4 * e4n;
                acc0 += xv.x * vec4<f32>(expand_w4[row + c0]) + xv.y * vec4<f32>(expand_w4[row + e4n + c0])
                    + xv.z * vec4<f32>(expand_w4[row + 2u * e4n + c0])
                    + xv.w * vec4<f32>(expand_w4[row + 3u * e4n + c0]);
                acc1 += xv.x * vec4<f32>(expand_w4[row + c1]) + xv.y * vec4<f32>(expand_w4[row + e4n + c1])
                    + xv.z * vec4<f32>(expand_w4[row + 2u * e4n + c1])
                    + xv.w * vec4<f32>(expand_w4[row + 3u * e4n + c1]);
            }
            e0 = silu4(acc0);
            e1 = silu4(acc1);
        }
        tile_memory[i * PIXEL_GROUPS] = e0;
        tile_memory[i * PIXEL_GROUPS + 1u] = e1;
    }
    workgroupBarrier();
    let dbias0 = vec4<f32>(dw_b4[c0]);
    let dbias1 = vec4<f32>(dw_b4[c1]);
    // The outputs as stored, kept to be summed once the expanded tile is read.
    var stored0: array<vec4<f32>, 7>;
    var stored1: array<vec4<f32>, 7>;
    for (var o = lid.x; o < TILE * TILE; o += 64u) {
        let ty = o / TILE;
        let tx = o % TILE;
        var acc0 = dbias0;
        var acc1 = dbias1;
        for (var ky = 0u; ky < KERNEL; ky++) {
            for (var kx = 0u; kx < KERNEL; kx++) {
                let at_in = ((ty * STRIDE + ky) * side + tx * STRIDE + kx) * PIXEL_GROUPS;
                let t = (ky * KERNEL + kx) * e4n;
                acc0 += tile_memory[at_in] * vec4<f32>(dw_w4[t + c0]);
                acc1 += tile_memory[at_in + 1u] * vec4<f32>(dw_w4[t + c1]);
            }
        }
        let oy = at.oy + ty;
        let ox = at.ox + tx;
        let inside = oy < p.out_height && ox < p.out_width;
        let v0 = real4(silu4(acc0));
        let v1 = real4(silu4(acc1));
        if (inside) {
            let out_row = ((at.b * p.out_height + oy) * p.out_width + ox) * e4n;
            out4[out_row + c0] = v0;
            if (c1 != c0) {
                out4[out_row + c1] = v1;
            }
        }
        stored0[o / 64u] = select(vec4<f32>(0.0), vec4<f32>(v0), inside);
        stored1[o / 64u] = select(vec4<f32>(0.0), vec4<f32>(v1), inside);
    }
    workgroupBarrier();
    for (var o = lid.x; o < TILE * TILE; o += 64u) {
        tile_memory[o * PIXEL_GROUPS] = stored0[o / 64u];
        tile_memory[o * PIXEL_GROUPS + 1u] = stored1[o / 64u];
    }
    workgroupBarrier();
    // One invocation per (quadrant, group) of the tile sums its 16 outputs.
    let quads = TILE / QUAD;
    let q = lid.x / PIXEL_GROUPS;
    let g = lid.x % PIXEL_GROUPS;
    let c = select(c0, c1, g == 1u);
    let qy = at.oy + (q / quads) * QUAD;
    let qx = at.ox + (q % quads) * QUAD;
    if (q < quads * quads && qy < p.out_height && qx < p.out_width && (g == 0u || c1 != c0)) {
        var sum = vec4<f32>(0.0);
        for (var i = 0u; i < QUAD * QUAD; i++) {
            let o = ((q / quads) * QUAD + i / QUAD) * TILE + (q % quads) * QUAD + i % QUAD;
            sum += tile_memory[o * PIXEL_GROUPS + g];
        }
        sums4[quad_row(at.b, qy, qx) * e4n + c] = sum;
    }
}

// mbconv_tiled, for GPUs (TILE = QUAD): a workgroup of 128 makes a 4×4 output tile for 8
// channel groups (32 channels), as depthwise_tiled does, with its input computed rather than
// loaded: lanes of one pixel share its x loads and read neighbouring weight columns (coalesced),
// and the expanded tile and its halo (side ≤ 11) sit in workgroup memory. The tile's sums are
// reduced there too.
const WG_GROUPS: u32 = 8u;

@compute @workgroup_size(128)
fn mbconv_tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) t: u32) {
    let e4n = p.channels / 4u;
    let in4 = p.in_channels / 4u;
    let g = t % WG_GROUPS;
    let c4 = wid.x * WG_GROUPS + g;
    let cc = min(c4, e4n - 1u);
    let pix = t / WG_GROUPS;
    let tile = tile_row(wid, nwg);
    if (tile >= tile_count()) {
        return;
    }
    let at = tile_at(tile);
    let side = window_side();
    let iy0 = i32(at.oy * STRIDE) - i32(p.pad_top);
    let ix0 = i32(at.ox * STRIDE) - i32(p.pad_left);
    for (var i = pix; i < side * side; i += QUAD * QUAD) {
        let base = input_base(at.b, iy0 + i32(i / side), ix0 + i32(i % side));
        var e = vec4<f32>(0.0);
        if (base >= 0) {
            var acc = vec4<f32>(expand_b4[cc]);
            for (var k4 = 0u; k4 < in4; k4++) {
                let xv = vec4<f32>(x4[u32(base) + k4]);
                let row = 4u * k4 * e4n + cc;
                acc += xv.x * vec4<f32>(expand_w4[row]) + xv.y * vec4<f32>(expand_w4[row + e4n])
                    + xv.z * vec4<f32>(expand_w4[row + 2u * e4n])
                    + xv.w * vec4<f32>(expand_w4[row + 3u * e4n]);
            }
            e = silu4(acc);
        }
        tile_memory[i * WG_GROUPS + g] = e;
    }
    workgroupBarrier();
    let py = pix / QUAD;
    let px = pix % QUAD;
    var acc = vec4<f32>(dw_b4[cc]);
    for (var ky = 0u; ky < KERNEL; ky++) {
        for (var kx = 0u; kx < KERNEL; kx++) {
            let at_in = (py * STRIDE + ky) * side + px * STRIDE + kx;
            acc += tile_memory[at_in * WG_GROUPS + g] * vec4<f32>(dw_w4[(ky * KERNEL + kx) * e4n + cc]);
        }
    }
    let oy = at.oy + py;
    let ox = at.ox + px;
    let inside = oy < p.out_height && ox < p.out_width;
    let v = real4(silu4(acc));
    if (c4 < e4n && inside) {
        out4[((at.b * p.out_height + oy) * p.out_width + ox) * e4n + c4] = v;
    }
    // The expanded tile read by all, its first 128 slots hold the outputs for the sums.
    workgroupBarrier();
    tile_memory[t] = select(vec4<f32>(0.0), vec4<f32>(v), inside);
    workgroupBarrier();
    if (pix == 0u && c4 < e4n) {
        var sum = vec4<f32>(0.0);
        for (var i = 0u; i < QUAD * QUAD; i++) {
            sum += tile_memory[i * WG_GROUPS + g];
        }
        sums4[quad_row(at.b, at.oy, at.ox) * e4n + c4] = sum;
    }
}
// pooled[b, c] = Σ of the quadrants' sums / (Ho·Wo): the SE mean.
@compute @workgroup_size(64)
fn mbconv_pool(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = flat_id(wid, nwg, lid);
    if (id >= p.batch * p.channels) {
        return;
    }
    let c = id % p.channels;
    let b = id / p.channels;
    let quads = p.quads_y * p.quads_x;
    var sum = 0.0;
    for (var q = 0u; q < quads; q++) {
        sum += sums[(b * quads + q) * p.channels + c];
    }
    pooled[id] = real(sum / f32(p.out_height * p.out_width));
}
