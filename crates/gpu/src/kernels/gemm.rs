//! `shaders/gemm.wgsl` (and `gemm_subgroup.wgsl`, `gemm_few_rows.wgsl`): every 1×1 conv and
//! Linear, with bias, activation, SE gate and residual fused.

use super::{
    bytes, f32_bytes, params, Act, Batch, Capabilities, Interface, KernelOp, ParamsLayout,
    VariantPolicy, VariantRow,
};
use crate::spec::{texel_binding, Access, Grid, PipelineSpec, Shader};
use crate::Precision;

const GEMM_WGSL: &str = include_str!("../../shaders/gemm.wgsl");
const FEW_ROWS_WGSL: &str = include_str!("../../shaders/gemm_few_rows.wgsl");
const SUBGROUP_WGSL: &str = include_str!("../../shaders/gemm_subgroup.wgsl");
/// Where the vec4 entry points read A: a storage buffer, or a texture through textureLoad.
const A_BUFFER: &str = include_str!("../../shaders/gemm_a_buffer.wgsl");
const A_TEXELS: &str = include_str!("../../shaders/gemm_a_texels.wgsl");

pub static SHADER: Shader = Shader {
    name: "gemm",
    parts: &[GEMM_WGSL, A_BUFFER, FEW_ROWS_WGSL],
};

/// The entry point for adapters with subgroups (of 4 lanes or more), after gemm.wgsl in a
/// module of its own (a module that uses subgroups needs the feature).
pub static SUBGROUP_SHADER: Shader = Shader {
    name: "gemm_subgroup",
    parts: &[GEMM_WGSL, A_BUFFER, SUBGROUP_WGSL],
};

/// The same entry points reading A through textureLoad.
pub static TEXELS_SHADER: Shader = Shader {
    name: "gemm_texels",
    parts: &[GEMM_WGSL, A_TEXELS],
};
pub static SUBGROUP_TEXELS_SHADER: Shader = Shader {
    name: "gemm_subgroup_texels",
    parts: &[GEMM_WGSL, A_TEXELS, SUBGROUP_WGSL],
};

params! {
    /// `m` rows of `k` times a [k, n] weight. Per image in the graph; the batch multiplies `m`.
    GemmParams {
        m: u32,
        n: u32,
        k: u32,
        has_bias: u32,
        /// 0: no residual; else the residual row of output row r is r % residual_rows.
        residual_rows: u32,
        /// 0: no gate; else row r is scaled per k by gate[r / gate_rows, k] (the SE gate).
        gate_rows: u32,
        _pad0: u32,
        _pad1: u32,
    }
}

/// How a GEMM's residual input is indexed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Residual {
    None,
    /// Same shape as the output.
    Same,
    /// Broadcast over the batch: `rows` rows per image (the position embedding).
    PerImage {
        rows: u32,
    },
    /// Same shape as the output, added before the activation: a ResNet block's
    /// relu(conv + shortcut). The `SHORTCUT` pipeline constant.
    Shortcut,
}

/// Which GEMM kernel an op runs: a row of [`GEMM_KERNELS`], by its index, where everything
/// else about it is. The constants name the rows the fixed policy chooses among, each found
/// by its row's name when the crate compiles (a name no row has does not compile).
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct GemmVariant(usize);

impl GemmVariant {
    pub const SCALAR: GemmVariant = GemmVariant::row("scalar");
    pub const VEC4_NARROW: GemmVariant = GemmVariant::row("vec4_narrow");
    pub const VEC4_WIDE: GemmVariant = GemmVariant::row("vec4_wide");
    pub const VEC4_COLUMNS: GemmVariant = GemmVariant::row("vec4_columns");
    pub const SUBGROUP: GemmVariant = GemmVariant::row("subgroup");
    pub const TILED: GemmVariant = GemmVariant::row("tiled");
    pub const TEXTURE: GemmVariant = GemmVariant::row("texture");
    pub const SUBGROUP_TEXTURE: GemmVariant = GemmVariant::row("subgroup_texture");

    /// The row of the table named `name`.
    const fn row(name: &str) -> GemmVariant {
        const fn same(a: &[u8], b: &[u8]) -> bool {
            if a.len() != b.len() {
                return false;
            }
            let mut i = 0;
            while i < a.len() && a[i] == b[i] {
                i += 1;
            }
            i == a.len()
        }
        let mut i = 0;
        while i < GEMM_KERNELS.len() {
            if same(GEMM_KERNELS[i].row.name.as_bytes(), name.as_bytes()) {
                return GemmVariant(i);
            }
            i += 1;
        }
        panic!("no row of GEMM_KERNELS has this name")
    }
}

impl std::fmt::Debug for GemmVariant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How a variant's invocations cover the [m, n] output.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Cover {
    /// 4 × 4 scalar outputs per invocation, flat.
    Scalar,
    /// `rows` rows × `column_vec4s` vec4 columns per invocation, `workgroup` invocations
    /// stacked along the rows.
    Rows {
        rows: u32,
        column_vec4s: u32,
        workgroup: u32,
    },
    /// `rows` rows × one vec4 column per invocation, `workgroup` invocations side by side
    /// along the columns.
    Columns { rows: u32, workgroup: u32 },
    /// 64 × 64 blocks through workgroup memory, 256 invocations of 4 × 4 outputs each.
    Blocks,
}

/// 8 rows × 32 columns per invocation, 64 invocations (8 for the subgroup kernels) stacked.
const WIDE_ROWS: Cover = Cover::Rows {
    rows: 8,
    column_vec4s: 8,
    workgroup: 64,
};
const SUBGROUP_ROWS: Cover = Cover::Rows {
    rows: 8,
    column_vec4s: 8,
    workgroup: 8,
};

/// One GEMM variant: what the engine, the environment (`THERMALLOC_GEMM`), the tuner, the
/// profiles, the timing cache and the tests know of it. A new variant is a WGSL entry point
/// and a row here: the kernel, fidelity and tuning tests iterate the table.
pub struct GemmKernel {
    /// What every family's row says: name, entry point, adapter needs.
    pub row: VariantRow,
    cover: Cover,
    /// Needs k and n multiples of 4.
    pub vec4: bool,
}

pub static GEMM_KERNELS: &[GemmKernel] = &[
    GemmKernel {
        row: VariantRow {
            name: "scalar",
            summary: "any shape: a 4×4 tile of scalar loads",
            shader: &SHADER,
            entry: "gemm",
            bindings: SCALAR_BINDINGS,
            subgroups: false,
            tuned_on_cpu: true,
        },
        cover: Cover::Scalar,
        vec4: false,
    },
    GemmKernel {
        row: VariantRow {
            name: "vec4_narrow",
            summary: "4 rows × 8 columns per invocation (n/4 not a multiple of 4)",
            shader: &SHADER,
            entry: "gemm_vec4_narrow",
            bindings: VEC4_BINDINGS,
            subgroups: false,
            tuned_on_cpu: true,
        },
        cover: Cover::Rows {
            rows: 4,
            column_vec4s: 2,
            workgroup: 64,
        },
        vec4: true,
    },
    GemmKernel {
        row: VariantRow {
            name: "vec4_wide",
            summary: "8 rows × 32 columns per invocation",
            shader: &SHADER,
            entry: "gemm_vec4_wide",
            bindings: VEC4_BINDINGS,
            subgroups: false,
            tuned_on_cpu: true,
        },
        cover: WIDE_ROWS,
        vec4: true,
    },
    GemmKernel {
        row: VariantRow {
            name: "vec4_columns",
            summary: "8 rows × 4 columns per invocation, 16 lanes along the columns (few rows)",
            shader: &SHADER,
            entry: "gemm_vec4_columns",
            bindings: VEC4_BINDINGS,
            subgroups: false,
            tuned_on_cpu: true,
        },
        cover: Cover::Columns {
            rows: 8,
            workgroup: 16,
        },
        vec4: true,
    },
    GemmKernel {
        row: VariantRow {
            name: "subgroup",
            summary: "8 rows × 32 columns, weights loaded once per subgroup and broadcast",
            shader: &SUBGROUP_SHADER,
            entry: "gemm_subgroup",
            bindings: VEC4_BINDINGS,
            subgroups: true,
            tuned_on_cpu: true,
        },
        cover: SUBGROUP_ROWS,
        vec4: true,
    },
    GemmKernel {
        row: VariantRow {
            name: "tiled",
            summary: "for GPUs: 64 × 64 blocks through workgroup memory",
            shader: &SHADER,
            entry: "gemm_tiled",
            bindings: VEC4_BINDINGS,
            subgroups: false,
            tuned_on_cpu: false,
        },
        cover: Cover::Blocks,
        vec4: true,
    },
    GemmKernel {
        row: VariantRow {
            name: "texture",
            summary: "vec4_wide reading A through textureLoad, after a copy into a texture",
            shader: &TEXELS_SHADER,
            entry: "gemm_vec4_wide",
            bindings: TEXEL_BINDINGS,
            subgroups: false,
            tuned_on_cpu: true,
        },
        cover: WIDE_ROWS,
        vec4: true,
    },
    GemmKernel {
        row: VariantRow {
            name: "subgroup_texture",
            summary: "subgroup reading A through textureLoad, after a copy into a texture",
            shader: &SUBGROUP_TEXELS_SHADER,
            entry: "gemm_subgroup",
            bindings: TEXEL_BINDINGS,
            subgroups: true,
            tuned_on_cpu: true,
        },
        cover: SUBGROUP_ROWS,
        vec4: true,
    },
    // A copy of vec4_wide under a name of its own, only in a build with the feature: a variant
    // added by a row alone, which the kernel, fidelity and tuning tests must cover unedited
    // (`cargo test --features test-variant-row`, tests/variant_row.rs).
    #[cfg(feature = "test-variant-row")]
    GemmKernel {
        row: VariantRow {
            name: "vec4_wide_again",
            summary: "a test-only copy of vec4_wide",
            shader: &SHADER,
            entry: "gemm_vec4_wide",
            bindings: VEC4_BINDINGS,
            subgroups: false,
            tuned_on_cpu: true,
        },
        cover: WIDE_ROWS,
        vec4: true,
    },
];

/// From this k on, the subgroup GEMM reading A through a texture beat the one reading the
/// buffer on llvmpipe on every shape of the default model, copy included (`thermalloc tune`,
/// 270×480, batch 8: 1.3–2.1× on the transformer, the head and the embedding; below it the two
/// were within ±15% either way).
pub const TEXTURE_MIN_K: usize = 256;

/// Rows (per submission) up to which a CPU adapter's fixed policy takes vec4_columns: one row
/// tile of the wide kernels, whose other lanes idle. Measured with `thermalloc tune --full` on
/// the tiny model at batch 1 (m = 6 in the last stage, the head and the transformer): the
/// expand convs and the head 2.2–2.4× (SwiftShader) and 1.8× (llvmpipe) faster than the fixed
/// policy's kernel before, the project convs 1.2× and 1.4×.
pub const FEW_ROWS: usize = 8;

/// Buffers of every variant: a [m, k], w [k, n], bias [n], gate, residual, ln [2, k],
/// out [m, n].
const SCALAR_BINDINGS: &[(u32, Access)] = &[
    (1, Access::Read),
    (2, Access::Read),
    (3, Access::Read),
    (4, Access::Read),
    (5, Access::Read),
    (13, Access::Read),
    (6, Access::ReadWrite),
];
const VEC4_BINDINGS: &[(u32, Access)] = &[
    (7, Access::Read),
    (8, Access::Read),
    (9, Access::Read),
    (10, Access::Read),
    (11, Access::Read),
    (14, Access::Read),
    (12, Access::ReadWrite),
];
/// VEC4_BINDINGS with a texture of A in place of the buffer.
const TEXEL_BINDINGS: &[(u32, Access)] = &[
    (15, Access::Texels),
    (8, Access::Read),
    (9, Access::Read),
    (10, Access::Read),
    (11, Access::Read),
    (14, Access::Read),
    (12, Access::ReadWrite),
];

impl GemmVariant {
    /// Every variant, in table order (the portable reference first).
    pub fn all() -> impl Iterator<Item = GemmVariant> {
        (0..GEMM_KERNELS.len()).map(GemmVariant)
    }

    pub fn kernel(self) -> &'static GemmKernel {
        &GEMM_KERNELS[self.0]
    }

    /// The variant for `m` rows per image times an n×k weight: the fastest the shape, the
    /// batch and the policy allow. With subgroups, A through a texture from k =
    /// [`TEXTURE_MIN_K`] on; on a CPU adapter, where the batch leaves at most
    /// [`FEW_ROWS`] rows, lanes along the columns.
    pub fn choose(m: usize, n: usize, k: usize, policy: VariantPolicy) -> GemmVariant {
        let vec4 = n.is_multiple_of(4) && k.is_multiple_of(4);
        let narrow = !(n / 4).is_multiple_of(4);
        let few_rows = !policy.workgroup_tiles && m * policy.batch as usize <= FEW_ROWS;
        match policy.forced_gemm {
            _ if !vec4 => GemmVariant::SCALAR,
            Some(GemmVariant::VEC4_WIDE) if narrow => GemmVariant::VEC4_NARROW,
            Some(v) => v,
            None if few_rows => GemmVariant::VEC4_COLUMNS,
            None if policy.subgroups && k >= TEXTURE_MIN_K => GemmVariant::SUBGROUP_TEXTURE,
            None if policy.subgroups => GemmVariant::SUBGROUP,
            None if policy.workgroup_tiles => GemmVariant::TILED,
            None if narrow => GemmVariant::VEC4_NARROW,
            None => GemmVariant::VEC4_WIDE,
        }
    }

    /// Whether this variant can run an n×k weight.
    pub fn fits(self, n: u32, k: u32) -> bool {
        !self.kernel().vec4 || (n.is_multiple_of(4) && k.is_multiple_of(4))
    }

    /// Whether an adapter that runs (or does not run) the subgroup kernels can run it.
    pub fn runs_with(self, subgroup_kernels: bool) -> bool {
        self.kernel().row.runs_with(subgroup_kernels)
    }

    pub fn name(self) -> &'static str {
        self.kernel().row.name
    }
}

/// out = act(A · w + bias) + residual, A = a, gate ⊙ a or LayerNorm(a).
#[derive(Clone, Debug, PartialEq)]
pub struct GemmOp {
    /// `m` and `gate_rows` per image; `residual_rows` is set from `residual`.
    pub p: GemmParams,
    pub act: Act,
    pub residual: Residual,
    /// Rows of a LayerNorm-ed on the way in (ln = [gamma, beta], eps 1e-5): the `NORM`
    /// pipeline constant.
    pub norm: bool,
    pub variant: GemmVariant,
}

impl GemmOp {
    /// The params for `batch` images.
    pub fn params(&self, batch: Batch) -> GemmParams {
        GemmParams {
            m: self.p.m * batch.images,
            residual_rows: match self.residual {
                Residual::None => 0,
                Residual::Same | Residual::Shortcut => u32::MAX,
                Residual::PerImage { rows } => rows,
            },
            ..self.p
        }
    }
}

impl KernelOp for GemmOp {
    fn family(&self) -> &'static str {
        "gemm"
    }

    fn variant(&self) -> &'static str {
        self.variant.name()
    }

    fn pipeline(&self) -> PipelineSpec {
        let kernel = self.variant.kernel();
        PipelineSpec {
            shader: kernel.row.shader,
            entry: kernel.row.entry,
            constants: vec![
                self.act.constant(),
                ("NORM", self.norm as u32),
                ("SHORTCUT", (self.residual == Residual::Shortcut) as u32),
            ],
            bindings: kernel.row.bindings,
        }
    }

    fn uniform(&self, batch: Batch) -> Vec<u8> {
        bytes(&self.params(batch))
    }

    fn grid(&self, batch: Batch) -> Grid {
        let p = self.params(batch);
        match self.variant.kernel().cover {
            Cover::Scalar => Grid::Flat(p.m.div_ceil(4) * p.n.div_ceil(4)),
            Cover::Blocks => Grid::Tiles {
                x: (p.n / 4).div_ceil(16),
                y: p.m.div_ceil(64),
            },
            Cover::Columns { rows, workgroup } => Grid::Tiles {
                x: (p.n / 4).div_ceil(workgroup),
                y: p.m.div_ceil(rows),
            },
            Cover::Rows {
                rows,
                column_vec4s,
                workgroup,
            } => Grid::Tiles {
                x: (p.n / 4).div_ceil(column_vec4s),
                y: p.m.div_ceil(rows * workgroup),
            },
        }
    }

    fn flops_per_image(&self) -> u64 {
        2 * self.p.m as u64 * self.p.n as u64 * self.p.k as u64
    }

    fn bytes_as_f32(&self, batch: Batch) -> u64 {
        let p = self.params(batch);
        let (m, n, k) = (p.m as u64, p.n as u64, p.k as u64);
        let residual = match self.residual {
            Residual::None => 0,
            Residual::Same | Residual::Shortcut => m * n,
            Residual::PerImage { rows } => rows as u64 * n,
        };
        let gate = if p.gate_rows > 0 {
            batch.images as u64 * k
        } else {
            0
        };
        f32_bytes(m * k + k * n + p.has_bias as u64 * n + gate + residual + m * n)
    }

    /// Through a texture, A moves twice more: the copy writes it as f32 texels, which the GEMM
    /// reads in place of the buffer the copy reads.
    fn bytes(&self, batch: Batch, precision: Precision) -> u64 {
        let stored = self.bytes_as_f32(batch) / 4 * precision.bytes() as u64;
        let through_texture = texel_binding(self.variant.kernel().row.bindings).is_some();
        let p = self.params(batch);
        stored + through_texture as u64 * 2 * f32_bytes(p.m as u64 * p.k as u64)
    }

    fn candidates(&self, caps: Capabilities) -> Vec<Box<dyn KernelOp>> {
        let fitting: Vec<GemmVariant> = GemmVariant::all()
            .filter(|v| v.fits(self.p.n, self.p.k) && v.kernel().row.tuned_on(caps))
            .collect();
        if fitting.len() < 2 {
            return Vec::new();
        }
        fitting
            .into_iter()
            .map(|variant| -> Box<dyn KernelOp> {
                Box::new(GemmOp {
                    variant,
                    ..self.clone()
                })
            })
            .collect()
    }
}

pub fn catalogue() -> Vec<Interface> {
    GemmVariant::all()
        .map(|variant| Interface {
            spec: GemmOp {
                p: GemmParams::default(),
                act: Act::None,
                residual: Residual::None,
                norm: false,
                variant,
            }
            .pipeline(),
            params: ParamsLayout::of::<GemmParams>(),
        })
        .collect()
}

#[cfg(test)]
mod tests;
