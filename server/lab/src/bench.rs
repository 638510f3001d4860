//! `scoopnet bench --json`: model and planner throughput on this machine, and how far the
//! heuristic is from the simulator.

use std::time::Instant;

use scoopnet_models::nets::bench::NetThroughput;
use scoopnet_models::nets::{NetConfig, NetDynamics, ScoopDumpNet, cpu_device};
use scoopnet_models::{Dynamics, Heuristic, Oracle};
use scoopnet_planner::{CemConfig, Scorer, plan};
use scoopnet_world::{ActionBounds, SimConfig, SimRng, Simulator};
use serde::Serialize;

use crate::sim_report::noise_floor;
use scoopnet_goals::paper_pile as default_pile;

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub heuristic_predictions_per_s: f64,
    pub oracle_predictions_per_s: f64,
    /// CEM seconds per action with the default settings and the CPU-default scoop & dump-net.
    pub cem_s_per_action: f64,
    /// The same for each model.
    pub cem_s_per_action_by_model: CemTimes,
    pub cem: CemConfig,
    /// Mean per-cell |heuristic prediction − simulator outcome| over 200 random actions.
    pub heuristic_l1_mm: f64,
    /// Mean per-cell difference between two simulator runs of the same action.
    pub noise_floor_l1_mm: f64,
    pub heuristic_over_noise_floor: f64,
    /// The nets on the flex CPU backend, both presets.
    pub nets_cpu_preset: NetThroughput,
    pub nets_paper_preset: NetThroughput,
    /// The same CPU-preset scoop & dump-net forward pass on burn-ndarray (flex's figure is in
    /// `nets_cpu_preset`).
    pub ndarray_scoop_dump_cpu_forward_samples_per_s: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct CemTimes {
    pub heuristic: f64,
    pub oracle: f64,
    /// The scoop & dump-net at the CPU preset (untrained weights: the time does not depend on
    /// them).
    pub scoop_dump_cpu: f64,
}

fn predictions_per_s(
    model: &dyn Dynamics,
    state: &scoopnet_world::HeightMap,
    actions: &[scoopnet_world::ScoopDump],
    rounds: usize,
) -> f64 {
    let started = Instant::now();
    for _ in 0..rounds {
        std::hint::black_box(model.predict(state, actions));
    }
    (actions.len() * rounds) as f64 / started.elapsed().as_secs_f64()
}

pub fn run(config: &SimConfig, seed: u64) -> BenchReport {
    let mut rng = SimRng::seed_from_u64(seed);
    let bounds = ActionBounds::for_tray(&config.tray);
    let state = Simulator::new(config.clone(), rng.next_u64()).height_map();
    let actions: Vec<_> = (0..256).map(|_| bounds.sample(&mut rng)).collect();
    let heuristic = Heuristic::new(config);
    let oracle = Oracle::new(config.clone(), rng.next_u64());
    let heuristic_predictions_per_s = predictions_per_s(&heuristic, &state, &actions, 40);
    let oracle_predictions_per_s = predictions_per_s(&oracle, &state, &actions, 4);

    let cem = CemConfig::default();
    let goal = default_pile(config);
    let time_cem = |model: &dyn Dynamics, rng: &mut SimRng| {
        let started = Instant::now();
        let rounds = 2;
        for _ in 0..rounds {
            plan(&state, &goal, Scorer::Dynamics(model), &bounds, &cem, rng)
                .expect("default CEM settings are valid");
        }
        started.elapsed().as_secs_f64() / f64::from(rounds)
    };
    let device = cpu_device();
    let sd_cpu = NetDynamics::scoop_dump(
        ScoopDumpNet::new(&NetConfig::cpu(), &device),
        &NetConfig::cpu(),
        device.clone(),
    );
    let cem_s_per_action_by_model = CemTimes {
        heuristic: time_cem(&heuristic, &mut rng),
        oracle: time_cem(&oracle, &mut rng),
        scoop_dump_cpu: time_cem(&sd_cpu, &mut rng),
    };
    let nets_cpu_preset =
        scoopnet_models::nets::bench::measure(&NetConfig::cpu(), &device, &state, &actions, seed);
    let ndarray_scoop_dump_cpu_forward_samples_per_s =
        scoopnet_models::nets::bench::ndarray_scoop_dump_forward_samples_per_s(
            &NetConfig::cpu(),
            &state,
            &actions,
        );
    let nets_paper_preset =
        scoopnet_models::nets::bench::measure(&NetConfig::paper(), &device, &state, &actions, seed);

    // The heuristic against the simulator, from states along a random run.
    let mut sim = Simulator::new(config.clone(), rng.next_u64());
    let mut total = 0.0;
    let samples = 200;
    for _ in 0..samples {
        let action = bounds.sample(&mut rng);
        let predicted = heuristic
            .predict(&sim.height_map(), &[action])
            .remove(0)
            .next;
        let actual = sim.step(&action).expect("sampled in bounds").after;
        total += predicted.mean_abs_diff_mm(&actual);
    }
    let heuristic_l1_mm = total / f64::from(samples);
    let noise_floor_l1_mm = noise_floor(config, &mut rng, 100);
    BenchReport {
        heuristic_predictions_per_s,
        oracle_predictions_per_s,
        cem_s_per_action: cem_s_per_action_by_model.scoop_dump_cpu,
        cem_s_per_action_by_model,
        cem,
        heuristic_l1_mm,
        noise_floor_l1_mm,
        heuristic_over_noise_floor: heuristic_l1_mm / noise_floor_l1_mm,
        nets_cpu_preset,
        nets_paper_preset,
        ndarray_scoop_dump_cpu_forward_samples_per_s,
    }
}

/// `scoopnet bench --cells N`: N cells planning at once with one scoop & dump-net.
#[derive(Debug, Clone, Serialize)]
pub struct CellsBench {
    pub cells: usize,
    pub actions_per_cell: usize,
    pub cem: CemConfig,
    /// Planned actions per second over all cells: one net shared as it is (its calls take
    /// turns), one copy per core (cells assigned round-robin), and one net behind
    /// `BatchedDynamics` (concurrent requests merged into shared batches).
    pub shared_actions_per_s: f64,
    pub copy_per_core_actions_per_s: f64,
    pub batched_actions_per_s: f64,
    /// Requests merged per batch on average in the batched run.
    pub batched_requests_per_batch: f64,
    pub copies: usize,
}

/// Every cell plans `rounds` actions from its own tray, all cells at once, with the models
/// given (cell k uses `models[k % len]`); planned actions per second.
fn cells_throughput(
    config: &SimConfig,
    models: &[&dyn Dynamics],
    cells: usize,
    rounds: usize,
    cem: &CemConfig,
    seed: u64,
) -> f64 {
    let bounds = ActionBounds::for_tray(&config.tray);
    let goal = default_pile(config);
    let started = Instant::now();
    std::thread::scope(|scope| {
        for cell in 0..cells {
            let (model, bounds, goal) = (models[cell % models.len()], &bounds, &goal);
            scope.spawn(move || {
                let state = Simulator::new(config.clone(), seed + cell as u64).height_map();
                let mut rng = SimRng::seed_from_u64(seed ^ cell as u64);
                for _ in 0..rounds {
                    plan(&state, goal, Scorer::Dynamics(model), bounds, cem, &mut rng)
                        .expect("default CEM settings are valid");
                }
            });
        }
    });
    (cells * rounds) as f64 / started.elapsed().as_secs_f64()
}

pub fn cells(config: &SimConfig, seed: u64, cells: usize, rounds: usize) -> CellsBench {
    let device = cpu_device();
    let net = || {
        let c = NetConfig::cpu();
        let net = scoopnet_models::nets::seeded(&device, seed, || ScoopDumpNet::new(&c, &device));
        NetDynamics::scoop_dump(net, &c, device.clone())
    };
    let cem = CemConfig::default();
    let shared = net();
    let shared_actions_per_s = cells_throughput(config, &[&shared], cells, rounds, &cem, seed);
    let copies = scoopnet_planner::cores();
    let owned: Vec<NetDynamics> = (0..copies).map(|_| net()).collect();
    let refs: Vec<&dyn Dynamics> = owned.iter().map(|m| m as &dyn Dynamics).collect();
    let copy_per_core_actions_per_s = cells_throughput(config, &refs, cells, rounds, &cem, seed);
    let batched = scoopnet_models::BatchedDynamics::new(net(), cells);
    let batched_actions_per_s = cells_throughput(config, &[&batched], cells, rounds, &cem, seed);
    let stats = batched.stats();
    CellsBench {
        cells,
        actions_per_cell: rounds,
        cem,
        shared_actions_per_s,
        copy_per_core_actions_per_s,
        batched_actions_per_s,
        batched_requests_per_batch: stats.requests as f64 / stats.batches.max(1) as f64,
        copies,
    }
}
