//! `thermalloc synth`: a synthetic thermal sequence with real structure — a procedural town
//! (buildings with warm windows, streets, cars and people) seen from a camera moving along a
//! smooth loop through its streets — rendered by ray casting to 16-bit PNGs with 14-bit values,
//! sensor noise and column non-uniformity, written with its `poses.csv`. The scene comes from
//! the seed; passes over the same scene differ in trajectory (a lateral offset, height, start)
//! and in time of day (temperatures), as the paper splits train and test by trajectory.

use crate::dataset::poses_csv;
use crate::frame::Frame;
use crate::frame::FrameFile;
use glam::{DQuat, DVec3, Vec3};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use std::path::Path;
use thermalloc_core::error::{Error, Result};
use thermalloc_core::pose::{unit_w_positive_f32, Pose};

#[derive(Clone, Debug)]
pub struct SynthOptions {
    pub frames: usize,
    /// The scene.
    pub seed: u64,
    /// Which pass over the scene (0, 1, 2…): trajectory and time of day.
    pub pass: u32,
    pub width: usize,
    pub height: usize,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            frames: 200,
            seed: 7,
            pass: 0,
            width: 144,
            height: 96,
        }
    }
}

/// An axis-aligned box with a surface temperature (K) and whether it has windows.
struct Block {
    lo: DVec3,
    hi: DVec3,
    kelvin: f64,
    windows: bool,
}

struct Scene {
    blocks: Vec<Block>,
    radius: (f64, f64),
    /// The loop at [`PATH_SAMPLES`] points, for the distance to the street (reckoned once: a
    /// frame asks it of every ground pixel).
    path: Vec<DVec3>,
}

const PATH_SAMPLES: usize = 400;

/// The loop the camera follows, at parameter s in [0, 1): a rounded rectangle (superellipse).
fn path_point(scene: &Scene, s: f64, lateral: f64) -> DVec3 {
    let a = std::f64::consts::TAU * s;
    let (c, si) = (a.cos(), a.sin());
    let e = 0.5; // exponent < 1 squares the ellipse into a block-like loop
    let x = c.signum() * c.abs().powf(e) * (scene.radius.0 + lateral);
    let y = si.signum() * si.abs().powf(e) * (scene.radius.1 + lateral);
    DVec3::new(x, y, 0.0)
}

fn distance_to_path(scene: &Scene, p: DVec3) -> f64 {
    (scene.path.iter())
        .map(|q| ((p.x - q.x).powi(2) + (p.y - q.y).powi(2)).sqrt())
        .fold(f64::INFINITY, f64::min)
}

fn build_scene(seed: u64) -> Scene {
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut scene = Scene {
        blocks: Vec::new(),
        radius: (70.0, 45.0),
        path: Vec::new(),
    };
    scene.path = (0..PATH_SAMPLES)
        .map(|i| path_point(&scene, i as f64 / PATH_SAMPLES as f64, 0.0))
        .collect();
    // Buildings everywhere but the street corridor around the loop.
    let mut tries = 0;
    while scene.blocks.len() < 140 && tries < 5000 {
        tries += 1;
        let c = DVec3::new(
            rng.random_range(-140.0..140.0),
            rng.random_range(-110.0..110.0),
            0.0,
        );
        let half = DVec3::new(
            rng.random_range(3.0..10.0),
            rng.random_range(3.0..10.0),
            0.0,
        );
        if distance_to_path(&scene, c) < half.x.max(half.y) * 1.5 + 7.0 {
            continue;
        }
        let height = rng.random_range(4.0..28.0);
        scene.blocks.push(Block {
            lo: c - half,
            hi: c + half + DVec3::new(0.0, 0.0, height),
            kelvin: rng.random_range(283.0..296.0),
            windows: true,
        });
    }
    // Warm objects by the street: cars and people, a little off the camera's line.
    for i in 0..60 {
        let s = rng.random_range(0.0..1.0);
        let side = if rng.random_bool(0.5) { 4.5 } else { -4.5 };
        let p = path_point(&scene, s, side);
        let (half, height, kelvin) = if i % 3 == 0 {
            (DVec3::new(0.3, 0.3, 0.0), 1.8, 306.0)
        } else {
            (
                DVec3::new(2.0, 1.0, 0.0),
                1.5,
                rng.random_range(300.0..318.0),
            )
        };
        scene.blocks.push(Block {
            lo: p - half,
            hi: p + half + DVec3::new(0.0, 0.0, height),
            kelvin,
            windows: false,
        });
    }
    scene
}

/// Distance along the ray to the box and the hit's normal axis, if it is hit.
fn hit_box(o: DVec3, d: DVec3, b: &Block) -> Option<(f64, usize)> {
    let (mut t0, mut t1, mut axis) = (0.0f64, f64::INFINITY, 0);
    for a in 0..3 {
        let (oa, da, lo, hi) = (o[a], d[a], b.lo[a], b.hi[a]);
        if da.abs() < 1e-12 {
            if oa < lo || oa > hi {
                return None;
            }
            continue;
        }
        let (mut n, mut f) = ((lo - oa) / da, (hi - oa) / da);
        if n > f {
            std::mem::swap(&mut n, &mut f);
        }
        if n > t0 {
            t0 = n;
            axis = a;
        }
        t1 = t1.min(f);
        if t0 > t1 {
            return None;
        }
    }
    (t0 > 0.0).then_some((t0, axis))
}

/// Temperature (K) seen along one ray at the given time-of-day offset.
fn radiance(scene: &Scene, o: DVec3, d: DVec3, warmth: f64) -> f64 {
    let mut best: Option<(f64, &Block, usize)> = None;
    for b in &scene.blocks {
        if let Some((t, axis)) = hit_box(o, d, b) {
            if best.is_none_or(|(bt, _, _)| t < bt) {
                best = Some((t, b, axis));
            }
        }
    }
    let ground = (d.z < 0.0).then(|| -o.z / d.z);
    let sky = 255.0 + 10.0 * (1.0 - d.z.max(0.0)).powi(4);
    let (t, kelvin) = match (best, ground) {
        (Some((t, b, axis)), g) if g.is_none_or(|g| t < g) => {
            let p = o + d * t;
            let mut k = b.kelvin + if b.windows { warmth } else { 0.0 };
            if b.windows && axis != 2 {
                // Windows: a warm grid on the walls, 3 m apart.
                let u = if axis == 0 { p.y } else { p.x };
                let (fu, fz) = ((u / 3.0).rem_euclid(1.0), (p.z / 3.0).rem_euclid(1.0));
                if (0.3..0.7).contains(&fu) && (0.35..0.75).contains(&fz) {
                    k += 5.0;
                }
            }
            (t, k)
        }
        (_, Some(g)) => {
            let p = o + d * g;
            let street = distance_to_path(scene, p) < 6.0;
            let mut k = if street {
                293.0 + warmth
            } else {
                289.0 + 0.5 * warmth
            };
            // Lane markings.
            if street && (p.x * 0.25 + p.y * 0.25).rem_euclid(1.0) < 0.08 {
                k -= 3.0;
            }
            (g, k)
        }
        _ => return sky,
    };
    // Haze pulls distant surfaces toward the air's temperature.
    let keep = (-t / 250.0).exp();
    kelvin * keep + 280.0 * (1.0 - keep)
}

/// The camera's pose at frame i of a pass: position, heading along the loop, a slight pitch.
fn camera(scene: &Scene, o: &SynthOptions, i: usize) -> (DVec3, DQuat) {
    // Pass 2 lies between passes 0 and 1 in offset, height and temperature: trained on 0 and
    // 1, a model is tested on a trajectory within what it saw, as the paper's test routes are.
    let k = o.pass as usize % 4;
    let lateral = [-2.0, 2.0, 0.0, 1.0][k];
    let start = [0.0, 0.05, 0.025, 0.0125][k];
    let s = start + i as f64 / o.frames.max(1) as f64;
    let p = path_point(scene, s, lateral);
    let ahead = path_point(scene, s + 0.004, lateral);
    let yaw = (ahead.y - p.y).atan2(ahead.x - p.x) + 0.08 * (s * 37.0).sin();
    let pitch = 0.05 + 0.02 * (s * 23.0).cos();
    let position = DVec3::new(p.x, p.y, [1.7, 2.1, 1.9, 1.8][k]);
    (
        position,
        DQuat::from_rotation_z(yaw) * DQuat::from_rotation_y(pitch),
    )
}

fn render(
    scene: &Scene,
    o: &SynthOptions,
    i: usize,
    columns: &[f64],
    rng: &mut Pcg64,
) -> (Frame, Pose) {
    let (pos, rot) = camera(scene, o, i);
    let (forward, left, up) = (rot * DVec3::X, rot * DVec3::Y, rot * DVec3::Z);
    let warmth = [4.0, -4.0, 0.0, 2.0][o.pass as usize % 4];
    let focal = (o.width as f64 / 2.0) / (50f64.to_radians() / 2.0).tan();
    // The noise drawn in pixel order, as one stream of the pass's generator; the rays (most of
    // the time) traced on every core, a band of rows each.
    let noise: Vec<f64> = (0..o.width * o.height)
        .map(|_| rng.random_range(-1.0..1.0) + rng.random_range(-1.0..1.0))
        .collect();
    let mut pixels = vec![0u16; o.width * o.height];
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let band = o.height.div_ceil(threads) * o.width;
    std::thread::scope(|scope| {
        for (b, (out, noise)) in pixels.chunks_mut(band).zip(noise.chunks(band)).enumerate() {
            scope.spawn(move || {
                for (j, (pixel, noise)) in out.iter_mut().zip(noise).enumerate() {
                    let (y, x) = ((b * band + j) / o.width, (b * band + j) % o.width);
                    let u = (o.width as f64 / 2.0 - x as f64 - 0.5) / focal;
                    let v = (o.height as f64 / 2.0 - y as f64 - 0.5) / focal;
                    let d = (forward + left * u + up * v).normalize();
                    let kelvin = radiance(scene, pos, d, warmth);
                    let raw = 3000.0 + (kelvin - 250.0) * 110.0 + columns[x] + 12.0 * noise;
                    *pixel = raw.clamp(0.0, 16383.0) as u16;
                }
            });
        }
    });
    let pose = Pose {
        position: Vec3::new(pos.x as f32, pos.y as f32, pos.z as f32),
        rotation: unit_w_positive_f32(rot),
    };
    (
        Frame::from_u16(o.width, o.height, pixels).expect("a valid size"),
        pose,
    )
}

/// Writes `frames/NNNNNN.png` and `poses.csv` into `out`.
pub fn write_sequence(out: &Path, o: &SynthOptions) -> Result<()> {
    if o.frames == 0 || o.width < 8 || o.height < 8 {
        return Err(Error::Invalid(
            "synth needs at least 1 frame of at least 8×8 pixels".into(),
        ));
    }
    let frames_dir = out.join("frames");
    std::fs::create_dir_all(&frames_dir).map_err(|e| Error::io(&frames_dir, e))?;
    let scene = build_scene(o.seed);
    // The sensor: fixed column offsets of this pass's camera, and its noise.
    let mut rng = Pcg64::seed_from_u64(o.seed ^ (0x9e37_79b9 * (o.pass as u64 + 1)));
    let columns: Vec<f64> = (0..o.width)
        .map(|_| rng.random_range(-35.0..35.0))
        .collect();
    let mut rows = Vec::with_capacity(o.frames);
    for i in 0..o.frames {
        let (frame, pose) = render(&scene, o, i, &columns, &mut rng);
        let name = format!("frames/{i:06}.png");
        frame.save(&out.join(&name))?;
        rows.push((name, pose));
    }
    let csv = poses_csv(rows.iter().map(|(n, p)| (n.as_str(), *p)));
    thermalloc_core::files::write_atomically(&out.join("poses.csv"), csv.as_bytes())
}
