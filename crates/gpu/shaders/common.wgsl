// Prepended to every kernel file: the dispatch convention and the activations.

// Flat dispatches are 1-D grids of 64-wide workgroups, their count folded into x and y (each
// ≤ 65535); z is the frame of the batch in per-frame dispatches. Tiles dispatches (Grid::Tiles)
// give x to column tiles and fold their row tiles into y and z.
fn flat_id(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.y * nwg.x + wid.x) * 64u + lid.x;
}

// Row tile of a Grid::Tiles dispatch, whose y count is folded into y and z.
fn tile_row(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.z * nwg.y + wid.y;
}

// Textures that hold a buffer's vec4s (texels.wgsl) are TEXEL_ROW texels wide, vec4 i at
// column i % TEXEL_ROW of row i / TEXEL_ROW (`TEXEL_ROW` in src/gpu/texels.rs).
const TEXEL_ROW: u32 = 4096u;

fn texel_at(i: u32) -> vec2<u32> {
    return vec2<u32>(i % TEXEL_ROW, i / TEXEL_ROW);
}

fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

fn silu(x: f32) -> f32 {
    return x * sigmoid(x);
}

// erfc with fractional error below 1.2e-7 everywhere (Numerical Recipes' Chebyshev fit), so
// that GELU keeps its relative accuracy for negative inputs too.
fn erfc_approx(x: f32) -> f32 {
    let z = abs(x);
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418
        + t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587
        + t * (-0.82215223 + t * 0.17087277))))))));
    let r = t * exp(poly);
    return select(2.0 - r, r, x >= 0.0);
}

// Exact (erf) GELU: 0.5·x·erfc(−x/√2).
fn gelu(x: f32) -> f32 {
    return 0.5 * x * erfc_approx(-x * 0.70710678118654752);
}

// The largest finite f32, written exactly: Tint refuses a literal past it, as 3.4028235e38 is
// (naga rounds that one down).
const F32_MAX: f32 = 3.40282346638528859811704183484516925440e38;

const ACT_NONE: u32 = 0u;
const ACT_SILU: u32 = 1u;
const ACT_GELU: u32 = 2u;
const ACT_RELU: u32 = 3u;

// The activation of kernels that end in one, fixed per pipeline: llvmpipe evaluates every case
// of a switch on a runtime value (GELU's polynomial for a SiLU conv made the small-K expand
// convs twice as slow), while a constant leaves one case.
override ACT: u32 = ACT_NONE;

fn activate(x: f32) -> f32 {
    switch ACT {
        case ACT_SILU: { return silu(x); }
        case ACT_GELU: { return gelu(x); }
        case ACT_RELU: { return max(x, 0.0); }
        default: { return x; }
    }
}

fn activate4(v: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(activate(v.x), activate(v.y), activate(v.z), activate(v.w));
}
