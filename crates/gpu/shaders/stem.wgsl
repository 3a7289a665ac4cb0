// The stem of EfficientNet-B0: a dense 3×3 conv, 3 → 32 channels, NHWC, folded BN as bias,
// then the pipeline's ACT (SiLU in B0); the stride and padding come from the params. Each invocation makes 2 neighbouring
// output pixels × 32 channels, held in four 4×4 matrices. The weights (3.4 KB) sit in a
// uniform buffer and the tap loops have constant bounds, so once unrolled every weight read is
// a constant-offset uniform load, which llvmpipe does once for all lanes.

struct StemParams {
    batch: u32,
    height: u32,
    width: u32,
    out_height: u32,
    out_width: u32,
    stride: u32,
    pad_top: u32,
    pad_left: u32,
}

const TAPS: u32 = 3u;
const IN: u32 = 3u;
// Output channels in vec4s.
const OUT4: u32 = 8u;

@group(0) @binding(0) var<uniform> p: StemParams;
@group(0) @binding(1) var<storage, read> x: array<real>;
// [ky][kx][in][out/4].
@group(0) @binding(2) var<uniform> weight: array<vec4<f32>, 216>;
@group(0) @binding(3) var<uniform> bias: array<vec4<f32>, 8>;
@group(0) @binding(4) var<storage, read_write> out4: array<real4>;

fn input_at(b: u32, iy: i32, ix: i32, c: u32) -> f32 {
    let inside = iy >= 0 && iy < i32(p.height) && ix >= 0 && ix < i32(p.width);
    let y = u32(clamp(iy, 0, i32(p.height) - 1));
    let xx = u32(clamp(ix, 0, i32(p.width) - 1));
    return select(0.0, f32(x[((b * p.height + y) * p.width + xx) * IN + c]), inside);
}

fn weights16(base: u32) -> mat4x4<f32> {
    return mat4x4<f32>(weight[base], weight[base + 1u], weight[base + 2u], weight[base + 3u]);
}

fn store16(base: u32, m: mat4x4<f32>) {
    for (var i = 0u; i < 4u; i++) {
        let v = m[i];
        out4[base + i] = real4(vec4<f32>(activate(v.x), activate(v.y), activate(v.z), activate(v.w)));
    }
}

@compute @workgroup_size(64)
fn stem_conv(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let pairs_x = (p.out_width + 1u) / 2u;
    let id = flat_id(wid, nwg, lid);
    if (id >= p.batch * p.out_height * pairs_x) {
        return;
    }
    let ox = (id % pairs_x) * 2u;
    let oy = (id / pairs_x) % p.out_height;
    let b = id / (pairs_x * p.out_height);
    let b_lo = mat4x4<f32>(bias[0], bias[1], bias[2], bias[3]);
    let b_hi = mat4x4<f32>(bias[4], bias[5], bias[6], bias[7]);
    var a_lo = b_lo;
    var a_hi = b_hi;
    var c_lo = b_lo;
    var c_hi = b_hi;
    for (var ky = 0u; ky < TAPS; ky++) {
        let iy = i32(oy * p.stride + ky) - i32(p.pad_top);
        for (var kx = 0u; kx < TAPS; kx++) {
            let ix = i32(ox * p.stride + kx) - i32(p.pad_left);
            for (var ic = 0u; ic < IN; ic++) {
                let x0 = input_at(b, iy, ix, ic);
                let x1 = input_at(b, iy, ix + i32(p.stride), ic);
                let base = ((ky * TAPS + kx) * IN + ic) * OUT4;
                let w_lo = weights16(base);
                let w_hi = weights16(base + 4u);
                a_lo += w_lo * x0;
                a_hi += w_hi * x0;
                c_lo += w_lo * x1;
                c_hi += w_hi * x1;
            }
        }
    }
    let first = ((b * p.out_height + oy) * p.out_width + ox) * OUT4;
    store16(first, a_lo);
    store16(first + 4u, a_hi);
    if (ox + 1u < p.out_width) {
        store16(first + OUT4, c_lo);
        store16(first + OUT4 + 4u, c_hi);
    }
}
