//! `bench --profile`'s summary: GPU time per op and per kernel (entry point), each with its
//! FLOPs, bytes, rates, intensity and fraction of the adapter's roofline ([`Peaks`]).

use serde::Serialize;
use thermalloc::{OpTiming, Peaks};

/// Where an op or a kernel stands against the adapter's roofline.
#[derive(Clone, Debug, Serialize)]
pub struct Rates {
    pub flops: u64,
    /// Bytes its buffers hold for the batch, each element once, as the precision stores them.
    pub bytes: u64,
    pub gflops: f64,
    pub gbps: f64,
    /// FLOPs per byte moved.
    pub intensity: f64,
    /// Achieved GFLOP/s over the roofline at its intensity, min(peak FLOP/s, intensity × peak
    /// bandwidth); for a kernel without FLOPs (copies, pooling), achieved GB/s over the peak
    /// bandwidth. None without the adapter's peaks.
    pub roofline_fraction: Option<f64>,
}

impl Rates {
    fn of(flops: u64, bytes: u64, seconds: f64, peaks: Option<&Peaks>) -> Rates {
        let rate = |x: u64| {
            if seconds > 0.0 {
                x as f64 / seconds * 1e-9
            } else {
                0.0
            }
        };
        let (gflops, gbps) = (rate(flops), rate(bytes));
        let intensity = if bytes > 0 {
            flops as f64 / bytes as f64
        } else {
            0.0
        };
        // The least time the roofline allows over the time taken: min(peak, intensity ×
        // bandwidth) against GFLOP/s, or the bandwidth against GB/s for a kernel without FLOPs.
        let roofline_fraction = peaks.map(|p| match seconds > 0.0 {
            true => p.seconds_at_roofline(flops, bytes) / seconds,
            false => 0.0,
        });
        Rates {
            flops,
            bytes,
            gflops,
            gbps,
            intensity,
            roofline_fraction,
        }
    }
}

/// GPU time of one kernel (entry point) over its ops.
#[derive(Clone, Debug, Serialize)]
pub struct FamilyTime {
    pub family: String,
    pub kernel: String,
    pub ms: f64,
    pub share: f64,
    #[serde(flatten)]
    pub rates: Rates,
    pub ops: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct OpTime {
    pub op: String,
    pub family: String,
    pub variant: String,
    pub ms: f64,
    pub share: f64,
    #[serde(flatten)]
    pub rates: Rates,
}

#[derive(Clone, Debug, Serialize)]
pub struct Profile {
    pub batch: usize,
    pub gpu_ms_total: f64,
    /// The whole batch against the roofline at the model's own intensity.
    #[serde(flatten)]
    pub rates: Rates,
    /// The batch's GPU time were every op at its roofline: Σ max(FLOPs / peak FLOP/s, bytes /
    /// peak bandwidth), the least time the adapter's measured peaks allow. None without them.
    pub roofline_ms: Option<f64>,
    pub families: Vec<FamilyTime>,
    pub ops: Vec<OpTime>,
}

pub fn summarise(timings: &[OpTiming], batch: usize, peaks: Option<&Peaks>) -> Profile {
    let total: f64 = timings.iter().map(|t| t.seconds).sum();
    // (family, kernel, seconds, FLOPs, bytes, ops) per kernel, in first-seen order.
    let mut kernels: Vec<(&str, &str, f64, u64, u64, usize)> = Vec::new();
    for t in timings {
        match kernels.iter_mut().find(|k| k.1 == t.kernel) {
            Some(k) => {
                k.2 += t.seconds;
                k.3 += t.flops;
                k.4 += t.bytes;
                k.5 += 1;
            }
            None => kernels.push((t.family, t.kernel, t.seconds, t.flops, t.bytes, 1)),
        }
    }
    let mut families: Vec<FamilyTime> = (kernels.into_iter())
        .map(|(family, kernel, seconds, flops, bytes, ops)| FamilyTime {
            family: family.to_string(),
            kernel: kernel.to_string(),
            ms: seconds * 1e3,
            share: seconds / total,
            rates: Rates::of(flops, bytes, seconds, peaks),
            ops,
        })
        .collect();
    families.sort_by(|a, b| b.ms.total_cmp(&a.ms));
    let mut ops: Vec<OpTime> = timings
        .iter()
        .map(|t| OpTime {
            op: t.label.clone(),
            family: t.family.to_string(),
            variant: t.variant.to_string(),
            ms: t.seconds * 1e3,
            share: t.seconds / total,
            rates: Rates::of(t.flops, t.bytes, t.seconds, peaks),
        })
        .collect();
    ops.sort_by(|a, b| b.ms.total_cmp(&a.ms));
    let flops = timings.iter().map(|t| t.flops).sum();
    let bytes = timings.iter().map(|t| t.bytes).sum();
    let roofline_ms = peaks.map(|p| {
        let seconds: f64 = (timings.iter())
            .map(|t| p.seconds_at_roofline(t.flops, t.bytes))
            .sum();
        seconds * 1e3
    });
    Profile {
        batch,
        gpu_ms_total: total * 1e3,
        rates: Rates::of(flops, bytes, total, peaks),
        roofline_ms,
        families,
        ops,
    }
}

/// The profile as text for a terminal: the kernels, then every op, the slowest first.
pub fn render(p: &Profile) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let roof = |r: &Rates| match r.roofline_fraction {
        Some(f) => format!("{:>6.1}%", 100.0 * f),
        None => "      -".to_string(),
    };
    writeln!(
        s,
        "\nGPU time per kernel, batch {} ({:.2} ms in all, {:.2} GFLOP/s, {:.2} GB/s, {} of \
         the roofline):",
        p.batch,
        p.gpu_ms_total,
        p.rates.gflops,
        p.rates.gbps,
        roof(&p.rates).trim()
    )
    .unwrap();
    if let Some(bound) = p.roofline_ms {
        writeln!(
            s,
            "every op at its roofline: {bound:.2} ms ({:.2} ms a frame), {:.1}% of the time measured",
            bound / p.batch as f64,
            100.0 * bound / p.gpu_ms_total
        )
        .unwrap();
    }
    writeln!(
        s,
        "  {:<18} {:>9} {:>7}  {:>10} {:>9} {:>8} {:>7}  ops",
        "kernel", "ms", "share", "GFLOP/s", "GB/s", "FLOP/B", "roof"
    )
    .unwrap();
    for f in &p.families {
        writeln!(
            s,
            "  {:<18} {:>9.3} {:>6.1}%  {:>10.2} {:>9.2} {:>8.2} {}  {}",
            f.kernel,
            f.ms,
            100.0 * f.share,
            f.rates.gflops,
            f.rates.gbps,
            f.rates.intensity,
            roof(&f.rates),
            f.ops
        )
        .unwrap();
    }
    writeln!(s, "\nGPU time per op:").unwrap();
    for o in &p.ops {
        writeln!(
            s,
            "  {:<26} {:<14} {:<20} {:>9.3} ms {:>6.1}%  {:>8.2} GFLOP/s {:>8.2} GB/s {:>7.2} FLOP/B {}",
            o.op,
            o.family,
            o.variant,
            o.ms,
            100.0 * o.share,
            o.rates.gflops,
            o.rates.gbps,
            o.rates.intensity,
            roof(&o.rates)
        )
        .unwrap();
    }
    s
}
