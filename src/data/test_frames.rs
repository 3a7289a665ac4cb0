//! Synthetic test frames: noise-and-blob thermal images for tests, benchmarks and fixtures
//! (the `synth` command renders a whole scene instead).

use crate::data::frame::Frame;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// A synthetic thermal frame: a sky-to-ground gradient, warm blobs, sensor noise and column
/// non-uniformity; 16-bit frames hold 14-bit values.
pub fn synthetic_frame(width: usize, height: usize, sixteen_bit: bool, seed: u64) -> Frame {
    let mut rng = Pcg64::seed_from_u64(seed);
    let blobs: Vec<(f32, f32, f32, f32)> = (0..6)
        .map(|_| {
            (
                rng.random_range(0.0..width as f32),
                rng.random_range(0.0..height as f32),
                rng.random_range(2.0..(width.max(height) as f32 / 4.0).max(3.0)),
                rng.random_range(0.2..0.6),
            )
        })
        .collect();
    let columns: Vec<f32> = (0..width).map(|_| rng.random_range(-0.02..0.02)).collect();
    let mut values = Vec::with_capacity(width * height);
    for y in 0..height {
        for (x, column) in columns.iter().enumerate() {
            let mut v = 0.2 + 0.3 * y as f32 / height as f32 + column;
            for &(bx, by, r, heat) in &blobs {
                let d2 = ((x as f32 - bx).powi(2) + (y as f32 - by).powi(2)) / (r * r);
                v += heat * (-d2).exp();
            }
            v += rng.random_range(-0.02..0.02);
            values.push(v.clamp(0.0, 1.0));
        }
    }
    if sixteen_bit {
        let px = values
            .iter()
            .map(|v| (4000.0 + v * 8000.0) as u16)
            .collect();
        Frame::from_u16(width, height, px).expect("a valid size")
    } else {
        let px = values.iter().map(|v| (v * 255.0) as u8).collect();
        Frame::from_u8(width, height, px).expect("a valid size")
    }
}

/// The committed fixture files: (name, width, height, 16-bit, seed).
pub const FIXTURE_FRAMES: &[(&str, usize, usize, bool, u64)] = &[
    ("frame_000_8bit.png", 96, 64, false, 1),
    ("frame_001_16bit.png", 120, 80, true, 2),
    ("frame_002_16bit.png", 77, 53, true, 3),
    ("frame_003_8bit.png", 160, 100, false, 4),
];
