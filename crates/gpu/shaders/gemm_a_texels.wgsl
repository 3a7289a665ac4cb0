// The A operand of gemm.wgsl's vec4 entry points read through textureLoad from the texture
// texels.wgsl copies it into (vec4 i of the buffer at texel_at(i)). llvmpipe runs a storage
// load that differs across lanes as a loop over the lanes; an image load it gathers at once.
@group(0) @binding(15) var a_texels: texture_2d<f32>;

fn load_a4(i: u32) -> vec4<f32> {
    return textureLoad(a_texels, texel_at(i), 0);
}
