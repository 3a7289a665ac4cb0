// The A operand of gemm.wgsl's vec4 entry points as a storage buffer of vec4s along k.
@group(0) @binding(7) var<storage, read> a4: array<real4>;

fn load_a4(i: u32) -> vec4<f32> {
    return vec4<f32>(a4[i]);
}
