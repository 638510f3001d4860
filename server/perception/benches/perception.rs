//! Perception benchmark: `cargo bench -p scoopnet-perception`. Target (release, one core):
//! one 640 × 480 frame to a height-map in ≤ 2 ms.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use scoopnet_perception::Perceiver;
use scoopnet_world::{ActionBounds, Cell, SimConfig, SimRng, Simulator};

fn perceive(c: &mut Criterion) {
    let config = SimConfig::default();
    let bounds = ActionBounds::for_config(&config);
    let mut sim = Simulator::new(config, 1);
    let mut rng = SimRng::seed_from_u64(2);
    for _ in 0..20 {
        sim.step(&bounds.sample(&mut rng)).unwrap();
    }
    let frame = sim.render();
    let mut perceiver = Perceiver::new(&sim.calibration(), &sim.tray_config());
    let mut group = c.benchmark_group("perception");
    group.throughput(Throughput::Elements(1));
    group.bench_function("perceive_640x480", |b| {
        b.iter(|| perceiver.perceive(std::slice::from_ref(&frame)).unwrap())
    });
    group.finish();
}

criterion_group!(benches, perceive);
criterion_main!(benches);
