//! Simulator benchmarks: `cargo bench -p scoopnet-world`. Targets (release, one core):
//! scoop & dump ≤ 2 ms, depth render ≤ 3 ms.

use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use scoopnet_world::{ActionBounds, DepthRenderer, SimConfig, SimRng, Simulator};

fn scoop_dump(c: &mut Criterion) {
    let config = SimConfig::default();
    let bounds = ActionBounds::for_config(&config);
    let mut group = c.benchmark_group("world");
    group.throughput(Throughput::Elements(1));
    // A tray 20 random actions into an episode, then one more random action per iteration.
    let mut warm = Simulator::new(config.clone(), 1);
    let mut rng = SimRng::seed_from_u64(2);
    for _ in 0..20 {
        warm.step(&bounds.sample(&mut rng)).unwrap();
    }
    group.bench_function("scoop_dump_64x48", |b| {
        b.iter_batched(
            || (warm.clone(), bounds.sample(&mut rng)),
            |(mut sim, action)| sim.step(&action).unwrap(),
            BatchSize::SmallInput,
        )
    });
    let mut renderer = DepthRenderer::new(&config.camera, &config.tray);
    let tray = warm.tray().clone();
    group.bench_function("render_depth_640x480_clean", |b| {
        b.iter(|| renderer.render(&tray, 0, None))
    });
    let mut noise = SimRng::seed_from_u64(3);
    group.bench_function("render_depth_640x480_noisy", |b| {
        b.iter(|| renderer.render(&tray, 0, Some(&mut noise)))
    });
    group.finish();
}

criterion_group!(benches, scoop_dump);
criterion_main!(benches);
