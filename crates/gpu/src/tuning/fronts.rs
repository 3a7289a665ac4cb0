//! The tuner's one structural choice: whether each expanding MBConv block runs the fused front
//! (expand → depthwise → SE sums in one kernel, then the pool) or the unfused ops (expand GEMM,
//! depthwise, SE mean). It changes the graph, so it is made before lowering: from the GPU
//! profiles of the two graphs on one synthetic batch, block by block, each block's fused front
//! and pool against its three unfused ops, in the context of the whole model (caches warm as
//! they are there). The timing cache keeps each choice by the block's shape, batch and precision.

use super::cache::{Entry, Identity, TimingCache};
use super::{TuneMode, TuningOptions};
use thermalloc_core::error::Result;

const FUSED: &str = "fused";
const UNFUSED: &str = "unfused";

/// One block's choice and what it was made on.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct FrontChoice {
    pub front: Front,
    pub fused: bool,
    /// GPU seconds a batch of each side; None where the choice came from the cache.
    pub fused_seconds: Option<f64>,
    pub unfused_seconds: Option<f64>,
}

/// A block whose front could be fused.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Front {
    /// The block's name in the graph (`block3`) and its index among the backbone's blocks.
    pub block: String,
    pub index: usize,
    /// The cache key: the fused front's params at the batch, and the precision.
    pub key: String,
}

/// The blocks the fused choices fuse, as [`crate::kernels::VariantPolicy::fused_blocks`] takes
/// them.
pub fn mask(choices: &[FrontChoice]) -> u64 {
    (choices.iter())
        .filter(|c| c.fused && c.front.index < 64)
        .fold(0, |m, c| m | 1 << c.front.index)
}

/// Every front's choice from the timing cache, where it holds them all (and the mode reads it).
pub fn cached(
    options: &TuningOptions,
    identity: &Identity,
    fronts: &[Front],
) -> Option<Vec<FrontChoice>> {
    if options.mode != TuneMode::Cached {
        return None;
    }
    let cache = TimingCache::load(&identity.file(options.cache_dir.as_ref()?), identity);
    (fronts.iter())
        .map(|f| {
            let entry = cache.entries.get(&f.key)?;
            Some(FrontChoice {
                front: f.clone(),
                fused: entry.variant == FUSED,
                fused_seconds: None,
                unfused_seconds: None,
            })
        })
        .collect()
}

/// Each front's choice from the profiles (op label, GPU seconds) of the unfused and the fused
/// graph: fused where its front and pool took less GPU time than the block's expand, depthwise
/// and SE mean. The test knob `slow_variant` = `mbconv/fused` or `mbconv/unfused` times that
/// side 1000× slower.
pub fn compare(
    fronts: &[Front],
    unfused: &[(String, f64)],
    fused: &[(String, f64)],
    options: &TuningOptions,
) -> Vec<FrontChoice> {
    let seconds = |profile: &[(String, f64)], block: &str, parts: &[&str]| -> f64 {
        (profile.iter())
            .filter(|(label, _)| parts.iter().any(|p| *label == format!("{block}.{p}")))
            .map(|(_, s)| s)
            .sum()
    };
    let slowed = |side: &str, s: f64| match options.slow_variant.as_deref() {
        Some(v) if v == format!("mbconv/{side}") => s * 1000.0,
        _ => s,
    };
    (fronts.iter())
        .map(|f| {
            let unfused_s = seconds(unfused, &f.block, &["expand", "depthwise", "se.mean"]);
            let fused_s = seconds(fused, &f.block, &["mbconv", "se.mean"]);
            let (u, s) = (slowed(UNFUSED, unfused_s), slowed(FUSED, fused_s));
            FrontChoice {
                front: f.clone(),
                fused: s < u,
                fused_seconds: Some(s),
                unfused_seconds: Some(u),
            }
        })
        .collect()
}

/// The choices measured (not those read from the cache) into the timing cache, where there is
/// one.
pub fn keep(options: &TuningOptions, identity: &Identity, choices: &[FrontChoice]) -> Result<()> {
    let measured: Vec<&FrontChoice> = choices
        .iter()
        .filter(|c| c.fused_seconds.is_some())
        .collect();
    let (Some(dir), false) = (&options.cache_dir, measured.is_empty()) else {
        return Ok(());
    };
    let file = identity.file(dir);
    let mut cache = TimingCache::load(&file, identity);
    for c in measured {
        let seconds = [(FUSED, c.fused_seconds), (UNFUSED, c.unfused_seconds)];
        let entry = Entry {
            variant: if c.fused { FUSED } else { UNFUSED }.to_string(),
            seconds: (seconds.into_iter())
                .filter_map(|(k, s)| Some((k.to_string(), s?)))
                .collect(),
        };
        cache.entries.insert(c.front.key.clone(), entry);
    }
    cache.save(&file)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn front(index: usize) -> Front {
        Front {
            block: format!("block{index}"),
            index,
            key: format!("k{index}"),
        }
    }

    fn ops(list: &[(&str, f64)]) -> Vec<(String, f64)> {
        list.iter().map(|&(l, s)| (l.to_string(), s)).collect()
    }

    /// A block's unfused side is its expand, depthwise and SE mean, its fused side its front and
    /// pool; other ops (the project GEMM, another block's) count on neither.
    #[test]
    fn each_block_is_fused_where_its_front_and_pool_took_less_than_its_three_ops() {
        let unfused = ops(&[
            ("block1.expand", 2.0),
            ("block1.depthwise", 1.0),
            ("block1.se.mean", 0.5),
            ("block1.project", 9.0),
            ("block2.expand", 1.0),
            ("block2.depthwise", 0.5),
            ("block2.se.mean", 0.25),
        ]);
        let fused = ops(&[
            ("block1.mbconv", 3.0),
            ("block1.se.mean", 0.25),
            ("block1.project", 0.0),
            ("block2.mbconv", 2.0),
            ("block2.se.mean", 0.25),
        ]);
        let options = TuningOptions::default();
        let choices = compare(&[front(1), front(2)], &unfused, &fused, &options);
        let got: Vec<_> = (choices.iter())
            .map(|c| (c.fused, c.fused_seconds, c.unfused_seconds))
            .collect();
        assert_eq!(
            got,
            [
                (true, Some(3.25), Some(3.5)),
                (false, Some(2.25), Some(1.75))
            ]
        );
        assert_eq!(mask(&choices), 1 << 1);
        let slowed = TuningOptions {
            slow_variant: Some("mbconv/fused".into()),
            ..Default::default()
        };
        let choices = compare(&[front(1), front(2)], &unfused, &fused, &slowed);
        assert!(choices.iter().all(|c| !c.fused));
        assert_eq!(mask(&choices), 0);
    }
}
