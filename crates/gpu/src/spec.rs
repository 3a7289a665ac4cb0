//! What a pipeline is, as plain data: a WGSL module ([`Shader`]), how each binding is accessed
//! ([`Access`]), an entry point with its constants and bindings ([`PipelineSpec`]), how many
//! workgroups a dispatch takes ([`Grid`]) and the batch it is made for ([`Batch`]). The kernel
//! families describe their ops in these terms; [`crate::pipeline`] compiles and binds them.

use crate::precision::Precision;

/// The common prelude (dispatch convention, activations) every shader module starts with.
pub const COMMON: &str = include_str!("../shaders/common.wgsl");

/// One WGSL module: the prelude, then its parts (a family's file; for a subgroup module the
/// family's file and then its subgroup entry points, since only that module needs the feature).
#[derive(Debug, PartialEq, Eq, Hash)]
pub struct Shader {
    /// The file it is named after, without `.wgsl`.
    pub name: &'static str,
    pub parts: &'static [&'static str],
}

impl Shader {
    /// The full text naga and wgpu compile, with `real` the precision's number type.
    pub fn text(&self, precision: Precision) -> String {
        let mut text = precision.header().to_string();
        text.push_str(COMMON);
        for part in self.parts {
            text.push('\n');
            text.push_str(part);
        }
        text
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Access {
    Read,
    ReadWrite,
    /// A uniform buffer beside the params (small, read by every lane alike).
    Uniform,
    /// A buffer of vec4s read through `textureLoad`: the buffer given for it is copied into a
    /// [`Texels`] texture right before the dispatch, and the texture is bound.
    Texels,
    /// The rgba32float storage texture that copy writes.
    TexelsOut,
}

/// Which of a binding list's buffers (by position) is read through a texture.
pub fn texel_binding(bindings: &[(u32, Access)]) -> Option<usize> {
    bindings.iter().position(|b| b.1 == Access::Texels)
}

/// What an op runs: an entry point of a shader with its override constants, and the binding
/// number and access of each buffer after the params, in the order the op's arguments come.
#[derive(Clone, Debug, PartialEq)]
pub struct PipelineSpec {
    pub shader: &'static Shader,
    pub entry: &'static str,
    pub constants: Vec<(&'static str, u32)>,
    pub bindings: &'static [(u32, Access)],
}

impl PipelineSpec {
    /// An entry point without override constants.
    pub fn plain(
        shader: &'static Shader,
        entry: &'static str,
        bindings: &'static [(u32, Access)],
    ) -> PipelineSpec {
        PipelineSpec {
            shader,
            entry,
            constants: Vec::new(),
            bindings,
        }
    }
}

/// How many workgroups a dispatch needs, before folding into x and y.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Grid {
    /// One invocation per number, 64 to a workgroup.
    Flat(u32),
    /// `Flat(n)` once per frame of the batch (z = frame).
    PerFrame { invocations: u32, frames: u32 },
    /// One workgroup per frame.
    WorkgroupPerFrame(u32),
    /// Explicit workgroup counts (x: column tiles, y: row tiles, folded into y and z; shaders
    /// read the row tile with `tile_row`).
    Tiles { x: u32, y: u32 },
}

impl Grid {
    /// The first row of this grid's workgroups only (one frame, one row of tiles): a dispatch
    /// that writes part of its output, for the tuner's test of a broken variant.
    pub fn first_row(self) -> Grid {
        match self {
            Grid::Flat(n) => Grid::Flat(n.min(64)),
            Grid::PerFrame { invocations, .. } => Grid::PerFrame {
                invocations: invocations.min(64),
                frames: 1,
            },
            Grid::WorkgroupPerFrame(_) => Grid::WorkgroupPerFrame(1),
            Grid::Tiles { x, .. } => Grid::Tiles { x, y: 1 },
        }
    }

    /// Workgroup counts (x, y, z) with x and y ≤ 65535.
    pub fn workgroups(self) -> [u32; 3] {
        let fold = |invocations: u32, z: u32| {
            let groups = invocations.div_ceil(64).max(1);
            let x = groups.min(65535);
            [x, groups.div_ceil(x), z]
        };
        match self {
            Grid::Flat(n) => fold(n, 1),
            Grid::PerFrame {
                invocations,
                frames,
            } => fold(invocations, frames),
            Grid::WorkgroupPerFrame(frames) => [1, 1, frames],
            Grid::Tiles { x, y } => {
                let rows = y.clamp(1, 65535);
                [x.max(1), rows, y.div_ceil(rows).max(1)]
            }
        }
    }
}

/// The batch an op is dispatched for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Batch {
    pub images: u32,
    /// Pixels of the largest raw frame (preprocessing runs at the frames' own sizes).
    pub max_pixels: u32,
}

impl Batch {
    pub fn of(images: u32) -> Batch {
        Batch {
            images,
            max_pixels: 0,
        }
    }
}
