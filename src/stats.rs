//! What a weights file holds and costs: parameter counts per part, FLOPs per frame, memory,
//! and the batch an adapter's limits allow (`thermalloc info`).

use crate::arch::{axis_pad, HEAD_OUT};
use crate::config::Config;
use crate::gpu::engine::{activation_bytes_per_frame, build_graph, largest_buffer_per_frame};
use crate::model::{BatchNorm, ConvBn, LayerNorm, Linear, Model};

/// Learnable parameters, as PyTorch's `sum(p.numel() for p in model.parameters())` counts
/// them: BN running statistics are buffers, not parameters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ParameterCounts {
    pub backbone: usize,
    pub bridge: usize,
    pub transformer: usize,
    pub heads: usize,
}

impl ParameterCounts {
    pub fn total(&self) -> usize {
        self.backbone + self.bridge + self.transformer + self.heads
    }
}

fn bn(b: &BatchNorm) -> usize {
    b.weight.len() + b.bias.len()
}

fn conv_bn(c: &ConvBn) -> usize {
    c.weight.len() + bn(&c.bn)
}

fn linear(l: &Linear) -> usize {
    l.weight.len() + l.bias.as_ref().map_or(0, Vec::len)
}

fn layer_norm(l: &LayerNorm) -> usize {
    l.weight.len() + l.bias.len()
}

pub fn parameter_counts(m: &Model) -> ParameterCounts {
    let blocks: usize = m
        .blocks
        .iter()
        .map(|b| {
            b.expand.as_ref().map_or(0, conv_bn)
                + conv_bn(&b.depthwise)
                + linear(&b.se_reduce)
                + linear(&b.se_expand)
                + conv_bn(&b.project)
        })
        .sum();
    let transformer: usize = m
        .layers
        .iter()
        .map(|l| {
            layer_norm(&l.attn_norm)
                + linear(&l.to_qkv)
                + l.to_out.as_ref().map_or(0, linear)
                + layer_norm(&l.ff_norm)
                + linear(&l.ff1)
                + linear(&l.ff2)
        })
        .sum::<usize>()
        + layer_norm(&m.final_norm);
    ParameterCounts {
        backbone: conv_bn(&m.stem) + blocks + conv_bn(&m.head),
        bridge: linear(&m.embed) + m.pos_embedding.len(),
        transformer,
        heads: m.fc_position.iter().chain(&m.fc_rotation).map(linear).sum(),
    }
}

/// FLOPs of one frame (a multiply-add is 2) for the convs, linears, SE layers and attention's
/// two matrix products; elementwise work, norms and pooling are left out.
pub fn flops_per_frame(c: &Config) -> u64 {
    let mut flops = 0u64;
    let mut mac = |n: usize| flops += 2 * n as u64;
    let (mut h, mut w) = (
        axis_pad(c.padding, c.input_height, 3, 2).out,
        axis_pad(c.padding, c.input_width, 3, 2).out,
    );
    mac(h * w * 32 * 27);
    for b in crate::arch::blocks() {
        if b.has_expand() {
            mac(h * w * b.in_ch * b.expanded);
        }
        h = axis_pad(c.padding, h, b.kernel, b.stride).out;
        w = axis_pad(c.padding, w, b.kernel, b.stride).out;
        mac(h * w * b.expanded * b.kernel * b.kernel);
        mac(2 * b.expanded * b.squeeze);
        mac(h * w * b.expanded * b.out_ch);
    }
    mac(h * w * 320 * HEAD_OUT);
    let n = h * w;
    let inner = c.inner();
    mac(n * HEAD_OUT * c.dim);
    let to_out = if c.has_to_out() { n * inner * c.dim } else { 0 };
    let attention = 2 * c.heads * n * n * c.dim_head;
    mac(c.depth * (n * c.dim * 3 * inner + attention + to_out + 2 * n * c.dim * c.mlp_dim));
    let head = |outputs: usize| match c.head_hidden {
        0 => c.dim * outputs,
        hid => c.dim * hid + hid * outputs,
    };
    mac(head(3) + head(c.rotation.outputs()));
    flops
}

/// GPU memory of one frame (planned activations and preprocessing buffers), the largest single
/// buffer one frame needs, and the weights' bytes.
pub struct MemoryFigures {
    pub activations_per_frame: u64,
    pub largest_buffer_per_frame: u64,
    pub weights: u64,
}

pub fn memory(m: &Model) -> MemoryFigures {
    // Memory does not depend on the kernel variants.
    let built = build_graph(m, Default::default());
    let plan = built.graph.plan(&[built.pose]);
    MemoryFigures {
        activations_per_frame: activation_bytes_per_frame(&plan, &m.config),
        largest_buffer_per_frame: largest_buffer_per_frame(&plan, &m.config),
        weights: built.weights.iter().map(|(_, d)| d.len() as u64 * 4).sum(),
    }
}

/// The text of `thermalloc info`. `size` overrides the input size for the figures; `limits`
/// are the adapter's (name, limits) when one was found, else why not.
pub fn info_report(
    path: &std::path::Path,
    size: Option<(usize, usize)>,
    adapter: std::result::Result<(String, wgpu::Limits), String>,
    verbose: bool,
) -> crate::Result<String> {
    use std::fmt::Write;
    let mut store = crate::weights::TensorStore::open(path)?;
    let from_file: Vec<String> = store
        .config_json
        .as_deref()
        .and_then(|j| serde_json::from_str::<serde_json::Value>(j).ok())
        .and_then(|v| v.as_object().map(|o| o.keys().cloned().collect()))
        .unwrap_or_default();
    let config = store.config()?;
    let file_model = Model::from_store(&mut store, config)?;
    let mut m = file_model.clone();
    let mut s = String::new();
    let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
    writeln!(s, "file: {}", path.display()).unwrap();
    writeln!(s, "backbone naming: {}", m.naming.name()).unwrap();
    writeln!(s, "config:").unwrap();
    let values: serde_json::Value = serde_json::from_str(&m.config.to_json()).expect("valid JSON");
    for field in crate::config::FIELDS {
        let source = if from_file.iter().any(|f| f == field) {
            "file"
        } else {
            "default"
        };
        writeln!(
            s,
            "  {field:<14} {:<28} ({source})",
            values[field].to_string()
        )
        .unwrap();
    }
    if let Some((h, w)) = size {
        m = m.resized_for_figures(h, w)?;
    }
    let c = &m.config;
    writeln!(
        s,
        "tokens: N = {} ({}×{} grid at {}×{} input)",
        m.tokens(),
        m.grid.0,
        m.grid.1,
        c.input_height,
        c.input_width
    )
    .unwrap();
    if m.tokens() != file_model.tokens() {
        writeln!(
            s,
            "  note: this file's pos_embedding holds N = {} (input {}×{}); it refuses {}×{}",
            file_model.tokens(),
            file_model.config.input_height,
            file_model.config.input_width,
            c.input_height,
            c.input_width
        )
        .unwrap();
    }
    let p = parameter_counts(&file_model);
    writeln!(
        s,
        "parameters: backbone {}, bridge {}, transformer {}, heads {}, total {}",
        p.backbone,
        p.bridge,
        p.transformer,
        p.heads,
        p.total()
    )
    .unwrap();
    let flops = flops_per_frame(c);
    writeln!(
        s,
        "FLOPs per frame: {flops} ({:.3} GFLOP, a multiply-add counted as 2)",
        flops as f64 * 1e-9
    )
    .unwrap();
    let mem = memory(&m);
    writeln!(
        s,
        "GPU memory: activations {:.2} MiB per frame (largest buffer {:.2} MiB), weights {:.2} MiB",
        mib(mem.activations_per_frame),
        mib(mem.largest_buffer_per_frame),
        mib(mem.weights)
    )
    .unwrap();
    match adapter {
        Ok((name, limits)) => {
            let binding = limits
                .max_storage_buffer_binding_size
                .min(limits.max_buffer_size);
            writeln!(
                s,
                "adapter: {name}\n  max_storage_buffer_binding_size {}, max_buffer_size {}, \
                 max_compute_workgroups_per_dimension {}",
                limits.max_storage_buffer_binding_size,
                limits.max_buffer_size,
                limits.max_compute_workgroups_per_dimension
            )
            .unwrap();
            writeln!(
                s,
                "largest batch the limits allow: {}",
                binding / mem.largest_buffer_per_frame.max(1)
            )
            .unwrap();
        }
        Err(why) => writeln!(s, "adapter: none ({why})").unwrap(),
    }
    let unused = &file_model.unused_keys;
    if verbose {
        writeln!(s, "unused keys ({}):", unused.len()).unwrap();
        for k in unused {
            writeln!(s, "  {k}").unwrap();
        }
    } else {
        writeln!(s, "unused keys: {} (--verbose lists them)", unused.len()).unwrap();
    }
    Ok(s)
}
