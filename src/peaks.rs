//! `thermalloc peaks`: the adapter's own limits, measured (f32 and f16 multiply-adds, buffer
//! copy and texture-load bandwidth, dispatch overhead) and kept per adapter in the cache
//! folder, the figures `bench --profile` holds each kernel against.

use thermalloc::{adapter_peaks, EngineOptions, Peaks};

#[derive(clap::Args)]
pub struct Args {
    /// The figures as one JSON object on standard output.
    #[arg(long)]
    json: bool,
    /// Measure again, over what the cache folder keeps for this adapter.
    #[arg(long)]
    fresh: bool,
}

pub fn run(a: Args) -> thermalloc::Result<()> {
    let peaks = adapter_peaks(&EngineOptions::from_env()?, a.fresh)?;
    match a.json {
        true => println!(
            "{}",
            serde_json::to_string_pretty(&peaks).expect("serialisable")
        ),
        false => print!("{}", render(&peaks)),
    }
    Ok(())
}

pub fn render(p: &Peaks) -> String {
    use std::fmt::Write;
    let mut s = format!("adapter: {}\n", p.adapter);
    let bound = match p.cpu_fma_bound_gflops {
        Some(b) => format!(
            " ({:.0} % of the host cores' {b:.1} GFLOP/s bound)",
            100.0 * p.fma_f32_gflops / b
        ),
        None => String::new(),
    };
    writeln!(
        s,
        "f32 multiply-add   {:>10.1} GFLOP/s{bound}",
        p.fma_f32_gflops
    )
    .unwrap();
    match p.fma_f16_gflops {
        Some(f) => writeln!(s, "f16 multiply-add   {f:>10.1} GFLOP/s").unwrap(),
        None => writeln!(s, "f16 multiply-add   (no SHADER_F16)").unwrap(),
    }
    writeln!(
        s,
        "buffer copy        {:>10.1} GB/s (read + written)",
        p.copy_gbps
    )
    .unwrap();
    writeln!(s, "texture loads      {:>10.1} GB/s", p.texture_gbps).unwrap();
    writeln!(s, "dispatch           {:>10.1} µs", p.dispatch_us).unwrap();
    if let Some(age) = measured_ago(p) {
        writeln!(s, "{age} (`--fresh` measures again)").unwrap();
    }
    s
}

/// "measured 12 min ago", where the peaks know when: a kept figure from a slow hour holds every
/// roofline fraction against a lower roof.
pub fn measured_ago(p: &Peaks) -> Option<String> {
    let minutes = p.age()?.as_secs_f64() / 60.0;
    Some(match minutes {
        m if m < 1.0 => "measured just now".to_string(),
        m if m < 90.0 => format!("measured {m:.0} min ago"),
        m if m < 48.0 * 60.0 => format!("measured {:.1} h ago", m / 60.0),
        m => format!("measured {:.0} days ago", m / (24.0 * 60.0)),
    })
}
