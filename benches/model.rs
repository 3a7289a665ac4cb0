//! The whole model, frames to poses, at batch 1 and 8 for 64×96 and 270×480 (random weights of
//! those configs; the adapter and the FLOPs per frame are printed). Throughput is in frames.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use thermalloc::data::frame::synthetic_frame;
use thermalloc::model::cost::flops_per_frame;
use thermalloc::{Config, Engine, EngineOptions};
use thermalloc_fixtures::{random_model, tiny_config};

fn model(c: &mut Criterion) {
    for (name, config) in [("64x96", tiny_config()), ("270x480", Config::default())] {
        for batch in [1usize, 8] {
            let options = EngineOptions {
                max_batch: batch,
                ..EngineOptions::from_env().expect("THERMALLOC_* variables that mean something")
            };
            let mut engine = Engine::from_model(random_model(&config, 1), &options)
                .expect("a GPU adapter (apt-get install mesa-vulkan-drivers)");
            eprintln!(
                "{name} batch {batch}: {:.3} GFLOP per frame on {}",
                flops_per_frame(&config) as f64 * 1e-9,
                engine.device_name()
            );
            let frames: Vec<_> = (0..batch)
                .map(|i| synthetic_frame(config.input_width, config.input_height, true, i as u64))
                .collect();
            let mut g = c.benchmark_group("model");
            g.sample_size(10);
            g.throughput(Throughput::Elements(batch as u64));
            g.bench_function(format!("{name} batch {batch}"), |b| {
                b.iter(|| engine.infer(&frames).unwrap())
            });
            g.finish();
        }
    }
}

criterion_group!(benches, model);
criterion_main!(benches);
