//! Model benchmarks: `cargo bench -p scoopnet-models`. Target: the heuristic makes ≥ 20,000
//! predictions per second. The CPU-default scoop & dump-net on the fused engine, 128
//! candidates (one CEM iteration), pooled and with sub-cells (`NetConfig::subcells`), so
//! their ratio is measured in one run.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use scoopnet_models::nets::{Engine, NetConfig, NetDynamics, ScoopDumpNet, cpu_device};
use scoopnet_models::{ActionMap, Dynamics, Heuristic, Oracle};
use scoopnet_world::{ActionBounds, SimConfig, SimRng, Simulator};

fn models(c: &mut Criterion) {
    let config = SimConfig::default();
    let bounds = ActionBounds::for_config(&config);
    let state = Simulator::new(config.clone(), 1).height_map();
    let mut rng = SimRng::seed_from_u64(2);
    let actions: Vec<_> = (0..256).map(|_| bounds.sample(&mut rng)).collect();
    let heuristic = Heuristic::new(&config);
    let oracle = Oracle::new(config, 3);
    let mut group = c.benchmark_group("models");
    group.throughput(Throughput::Elements(actions.len() as u64));
    group.bench_function("heuristic_b256", |b| {
        b.iter(|| heuristic.predict(&state, &actions))
    });
    group.bench_function("oracle_b256", |b| {
        b.iter(|| oracle.predict(&state, &actions))
    });
    group.bench_function("action_map_b256", |b| {
        b.iter(|| {
            actions
                .iter()
                .map(|a| ActionMap::render(a, 64, 48, 1.0))
                .collect::<Vec<_>>()
        })
    });
    group.finish();

    let mut group = c.benchmark_group("nets");
    group.throughput(Throughput::Elements(128));
    let device = cpu_device();
    for (name, subcells) in [
        ("scoop_dump_fused_b128", false),
        ("scoop_dump_fused_subcells_b128", true),
    ] {
        let net_config = NetConfig {
            subcells,
            ..NetConfig::cpu()
        };
        let net = NetDynamics::scoop_dump(
            ScoopDumpNet::new(&net_config, &device),
            &net_config,
            Engine::Fused,
        );
        group.bench_function(name, |b| b.iter(|| net.predict(&state, &actions[..128])));
    }
    group.finish();
}

criterion_group!(benches, models);
criterion_main!(benches);
