//! The texture an entry point that reads an operand through `textureLoad` binds
//! ([`Access::Texels`](crate::spec::Access::Texels)): rgba32float, [`TEXEL_ROW`]
//! texels wide, vec4 i of the operand at column i % TEXEL_ROW of row i / TEXEL_ROW
//! (`texel_at` in `shaders/common.wgsl`). One is shared by every such op of an engine: each
//! op's copy fills it right before the op reads it.

use crate::context::{Created, GpuContext};
use thermalloc_core::error::{Error, Result};

/// Texels per row: `TEXEL_ROW` in `shaders/common.wgsl`. Every adapter has at least 8192.
pub const TEXEL_ROW: u32 = 4096;

pub struct Texels {
    /// The whole texture: what the copy writes and then an entry point's textureLoad reads.
    pub view: wgpu::TextureView,
    /// How many vec4s it holds.
    pub vec4s: u64,
}

impl Texels {
    /// The most vec4s a texture of this adapter holds.
    pub fn max_vec4s(limits: &wgpu::Limits) -> u64 {
        TEXEL_ROW as u64 * limits.max_texture_dimension_2d as u64
    }

    /// A texture for at least `vec4s` vec4s (whole rows of [`TEXEL_ROW`]).
    pub fn new(ctx: &GpuContext, vec4s: u64) -> Result<Texels> {
        let max = Texels::max_vec4s(&ctx.limits);
        if vec4s > max {
            return Err(Error::Gpu(format!(
                "an operand of {vec4s} vec4s read through a texture needs more than this \
                 adapter's {max} texels ({TEXEL_ROW} × max_texture_dimension_2d {})",
                ctx.limits.max_texture_dimension_2d
            )));
        }
        let rows = vec4s.div_ceil(TEXEL_ROW as u64).max(1) as u32;
        // Counted with the buffers: GPU memory the engine allocates.
        Created::count(&ctx.created.buffers);
        let texture = ctx.device.create_texture(&wgpu::TextureDescriptor {
            label: Some("texels"),
            size: wgpu::Extent3d {
                width: TEXEL_ROW,
                height: rows,
                depth_or_array_layers: 1,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: wgpu::TextureFormat::Rgba32Float,
            usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::STORAGE_BINDING,
            view_formats: &[],
        });
        Ok(Texels {
            view: texture.create_view(&Default::default()),
            vec4s: rows as u64 * TEXEL_ROW as u64,
        })
    }

    /// GPU bytes of a texture for `vec4s` vec4s.
    pub fn bytes_for(vec4s: u64) -> u64 {
        16 * vec4s.div_ceil(TEXEL_ROW as u64) * TEXEL_ROW as u64
    }
}
