// A buffer of vec4s copied into an rgba32float texture, vec4 i to texel_at(i): the operand an
// entry point that reads through textureLoad takes (gemm_a_texels.wgsl), where the op before
// it wrote a buffer. f16 values widen exactly.

struct TexelParams {
    vec4s: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: TexelParams;
@group(0) @binding(1) var<storage, read> src: array<real4>;
@group(0) @binding(2) var dst: texture_storage_2d<rgba32float, write>;

@compute @workgroup_size(64)
fn to_texels(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = flat_id(wid, nwg, lid);
    if (i >= p.vec4s) {
        return;
    }
    textureStore(dst, texel_at(i), vec4<f32>(src[i]));
}
