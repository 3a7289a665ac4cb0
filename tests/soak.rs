//! Soak: many frames of the tiny config through the engine in batches. Resident memory after
//! the warm-up and at the end must differ by less than 5%, and every pose must equal the pose
//! of the same frame run alone. CI runs a reduced form; the full run is
//! `THERMALLOC_SOAK_FRAMES=10000 cargo test --release --test suite soak:: -- --nocapture`.

use crate::common;

use common::{fixtures_dir, resident_kib};
use thermalloc::data::frame::synthetic_frame;
use thermalloc::{Engine, EngineOptions, Frame};

/// The soak in a process of its own: the suite's other tests, running beside it, would move
/// the resident memory it measures.
#[test]
fn memory_stays_flat_and_poses_stay_exact() {
    const NAME: &str = "soak::memory_stays_flat_and_poses_stay_exact";
    if !common::alone(NAME) {
        let said = common::run_alone(NAME, &[]);
        for line in said.lines().filter(|l| l.starts_with("soak:")) {
            eprintln!("{line}");
        }
        return;
    }
    let total: usize = std::env::var("THERMALLOC_SOAK_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(160);
    let warmup = (total / 3).min(500);
    let weights = fixtures_dir().join("tiny.safetensors");
    let mut engine = Engine::new(
        &weights,
        &EngineOptions {
            max_batch: 8,
            ..common::untuned()
        },
    )
    .unwrap();
    // 16 distinct frames, sizes and depths mixed so batches differ in shape as well as content.
    let pool: Vec<Frame> = (0..16)
        .map(|i| synthetic_frame(90 + i % 5 * 3, 60 + i % 3 * 4, i % 2 == 0, 100 + i as u64))
        .collect();
    let alone: Vec<_> = pool
        .iter()
        .map(|f| engine.infer(std::slice::from_ref(f)).unwrap()[0])
        .collect();
    let mut done = 0;
    let mut after_warmup = None;
    let mut step = 0usize;
    while done < total {
        // Batch sizes cycle 1..=8 (the last one of a cycle splits nothing, the others vary).
        let b = (step % 8 + 1).min(total - done);
        let idx: Vec<usize> = (0..b).map(|j| (done + 7 * j + step) % pool.len()).collect();
        let frames: Vec<Frame> = idx.iter().map(|&i| pool[i].clone()).collect();
        let poses = engine.infer(&frames).unwrap();
        assert_eq!(poses.len(), b, "a pose for each frame of the batch");
        for (&i, pose) in idx.iter().zip(&poses) {
            assert_eq!(
                *pose, alone[i],
                "frame {i} in a batch of {b} differs from it alone"
            );
        }
        done += b;
        step += 1;
        if after_warmup.is_none() && done >= warmup {
            after_warmup = Some(resident_kib());
        }
    }
    let (start, end) = (after_warmup.unwrap(), resident_kib());
    let growth = (end as f64 - start as f64) / start as f64;
    eprintln!(
        "soak: {total} frames, resident {start} KiB after {warmup}, {end} KiB at the end ({:+.2}%)",
        100.0 * growth
    );
    assert!(
        growth.abs() < 0.05,
        "resident memory moved {:.2}%",
        100.0 * growth
    );
}
