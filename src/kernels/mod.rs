//! The Rust side of each WGSL kernel family: its pipelines, bind-group layouts and params.

pub mod attention;
pub mod depthwise;
pub mod gemm;
pub mod layernorm;
pub mod pooling;
pub mod pose;
pub mod preprocess;
pub mod squeeze_excite;
pub mod stem;

use crate::gpu::context::GpuContext;

/// Every kernel module by the file it comes from, for validation without a GPU.
pub fn sources() -> Vec<(&'static str, String)> {
    let files = [
        ("attention.wgsl", attention::SOURCE),
        ("depthwise.wgsl", depthwise::SOURCE),
        ("gemm.wgsl", gemm::SOURCE),
        ("layernorm.wgsl", layernorm::SOURCE),
        ("pooling.wgsl", pooling::SOURCE),
        ("pose.wgsl", pose::SOURCE),
        ("preprocess.wgsl", preprocess::SOURCE),
        ("squeeze_excite.wgsl", squeeze_excite::SOURCE),
        ("stem.wgsl", stem::SOURCE),
    ];
    let mut all: Vec<(&str, String)> = files.iter().map(|&(n, s)| (n, s.to_string())).collect();
    all.push(("gemm_subgroup.wgsl", gemm::subgroup_source()));
    all.push(("attention_subgroup.wgsl", attention::subgroup_source()));
    all
}

/// All pipelines, compiled once per device.
pub struct Kernels {
    pub gemm: gemm::Gemm,
    pub stem: stem::Stem,
    pub depthwise: depthwise::Depthwise,
    pub se: squeeze_excite::SqueezeExcite,
    pub layernorm: layernorm::LayerNorm,
    pub attention: attention::Attention,
    pub pooling: pooling::Pooling,
    pub pose: pose::PoseKernel,
    pub preprocess: preprocess::Preprocess,
}

impl Kernels {
    pub fn new(ctx: &GpuContext) -> Kernels {
        Kernels {
            gemm: gemm::Gemm::new(ctx),
            stem: stem::Stem::new(),
            depthwise: depthwise::Depthwise::new(),
            se: squeeze_excite::SqueezeExcite::new(ctx),
            layernorm: layernorm::LayerNorm::new(ctx),
            attention: attention::Attention::new(ctx),
            pooling: pooling::Pooling::new(ctx),
            pose: pose::PoseKernel::new(ctx),
            preprocess: preprocess::Preprocess::new(ctx),
        }
    }
}
