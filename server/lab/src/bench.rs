//! `scoopnet bench --json`: model and planner throughput on this machine, and how far the
//! heuristic is from the simulator.

use std::time::Instant;

use scoopnet_models::nets::bench::NetThroughput;
use scoopnet_models::nets::{
    Engine, NetConfig, NetDynamics, ScoopDumpNet, cpu_device, planning_engine,
};
use scoopnet_models::{Dynamics, Heuristic, Oracle};
use scoopnet_planner::{ActionSpace, CemConfig, Scorer, plan};
use scoopnet_world::{SimConfig, SimRng, Simulator};
use serde::Serialize;

use crate::sim_report::noise_floor;
use scoopnet_goals::pile_task_goal as default_pile;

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
    /// `nets_cpu_preset`); absent without the `ndarray` build feature.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ndarray_scoop_dump_cpu_forward_samples_per_s: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct CemTimes {
    pub heuristic: f64,
    pub oracle: f64,
    /// The scoop & dump-net at the CPU preset on the planning engine (fused; untrained
    /// weights: the time does not depend on them).
    pub scoop_dump_cpu: f64,
    /// The same on burn-ndarray (absent without the `ndarray` build feature) and on flex
    /// (the training backend).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scoop_dump_cpu_ndarray: Option<f64>,
    pub scoop_dump_cpu_flex: f64,
    /// Every model `serve` and `eval` plan with, as shipped (`assets/models`), at the default
    /// settings (guided proposals): seconds per action, by model name; a net whose weights do
    /// not load is left out.
    pub shipped: Vec<(String, f64)>,
    /// The heuristic's search with the paper's uniform proposals (beside `heuristic`, guided).
    pub heuristic_uniform: f64,
    /// Drawing the first iteration's guided candidates (the transport plan between surplus
    /// and deficit, then its share of 128 candidates), milliseconds.
    pub guided_proposals_ms: f64,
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
    let space = ActionSpace::for_config(config);
    let bounds = space.bounds;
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
            plan(&state, &goal, Scorer::Dynamics(model), &space, &cem, rng)
                .expect("default CEM settings are valid");
        }
        started.elapsed().as_secs_f64() / f64::from(rounds)
    };
    let device = cpu_device();
    let planning = scoopnet_models::nets::planning_device();
    let scoop_dump_on = |engine: Engine| {
        NetDynamics::scoop_dump(
            ScoopDumpNet::new(&NetConfig::cpu(), &planning),
            &NetConfig::cpu(),
            engine,
        )
    };
    let cem_s_per_action_by_model = CemTimes {
        heuristic: time_cem(&heuristic, &mut rng),
        oracle: time_cem(&oracle, &mut rng),
        scoop_dump_cpu: time_cem(&scoop_dump_on(planning_engine()), &mut rng),
        scoop_dump_cpu_ndarray: scoopnet_models::nets::ndarray_device()
            .map(|ndarray| time_cem(&scoop_dump_on(ndarray.into()), &mut rng)),
        scoop_dump_cpu_flex: time_cem(&scoop_dump_on(device.clone().into()), &mut rng),
        shipped: [
            scoopnet_planner::ModelChoice::Single,
            scoopnet_planner::ModelChoice::ScoopDump,
            scoopnet_planner::ModelChoice::Value,
        ]
        .into_iter()
        .filter_map(|choice| {
            let loaded = choice.load(config, seed, None).ok()?;
            let scorer = loaded.scorer()?;
            let started = Instant::now();
            let rounds = 2;
            for _ in 0..rounds {
                plan(&state, &goal, scorer, &space, &cem, &mut rng).ok()?;
            }
            Some((
                choice.name().to_owned(),
                started.elapsed().as_secs_f64() / f64::from(rounds),
            ))
        })
        .collect(),
        heuristic_uniform: {
            let uniform = CemConfig {
                proposals: scoopnet_planner::Proposals::Uniform,
                ..cem.clone()
            };
            let started = Instant::now();
            for _ in 0..20 {
                plan(
                    &state,
                    &goal,
                    Scorer::Dynamics(&heuristic),
                    &space,
                    &uniform,
                    &mut rng,
                )
                .expect("default CEM settings are valid");
            }
            started.elapsed().as_secs_f64() / 20.0
        },
        guided_proposals_ms: {
            let started = Instant::now();
            let rounds = 50;
            for _ in 0..rounds {
                std::hint::black_box(scoopnet_planner::proposals::propose(
                    &state,
                    &goal,
                    &space,
                    cem.proposals,
                    cem.guided_fraction,
                    cem.candidates,
                    &mut rng,
                ));
            }
            started.elapsed().as_secs_f64() * 1e3 / f64::from(rounds)
        },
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
    let space = ActionSpace::for_config(config);
    let goal = default_pile(config);
    let started = Instant::now();
    std::thread::scope(|scope| {
        for cell in 0..cells {
            let (model, space, goal) = (models[cell % models.len()], &space, &goal);
            scope.spawn(move || {
                let state = Simulator::new(config.clone(), seed + cell as u64).height_map();
                let mut rng = SimRng::seed_from_u64(seed ^ cell as u64);
                for _ in 0..rounds {
                    plan(&state, goal, Scorer::Dynamics(model), space, cem, &mut rng)
                        .expect("default CEM settings are valid");
                }
            });
        }
    });
    (cells * rounds) as f64 / started.elapsed().as_secs_f64()
}

pub fn cells(config: &SimConfig, seed: u64, cells: usize, rounds: usize) -> CellsBench {
    let device = scoopnet_models::nets::planning_device();
    let net = || {
        let c = NetConfig::cpu();
        let net = scoopnet_models::nets::seeded(&device, seed, || ScoopDumpNet::new(&c, &device));
        NetDynamics::scoop_dump(net, &c, planning_engine())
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

/// `scoopnet bench --compare-torch`: each net at each size on each CPU backend burn has here,
/// then the PyTorch reference on the same nets, shapes and batch sizes, and the ratios.
#[derive(Debug, Clone, Serialize)]
pub struct TorchComparison {
    /// Threads both sides use (burn's rayon pool, `torch.set_num_threads`).
    pub threads: usize,
    pub torch_version: String,
    pub rows: Vec<ComparisonRow>,
}

/// One net, size and backend against PyTorch.
#[derive(Debug, Clone, Serialize)]
pub struct ComparisonRow {
    pub size: &'static str,
    pub net: scoopnet_models::nets::NetKind,
    pub backend: &'static str,
    pub grid: [usize; 2],
    /// `(batch, ours samples/s, torch samples/s, ours / torch)`.
    pub infer: Vec<(usize, f64, f64, f64)>,
    /// `(batch, ours s per Adam step, torch s per step, torch / ours)`: above 1 means ours
    /// is faster. Burn's backends at [`NET_ONLY_TRAIN_BATCH`] only (their steps at batch 64
    /// take seconds), the fused engine at each of [`TRAIN_BATCHES`].
    pub train: Vec<(usize, f64, f64, f64)>,
}

/// The batch sizes inference is compared at.
pub const COMPARE_BATCHES: [usize; 2] = [64, 256];

/// The batch sizes a training step is compared at.
pub const TRAIN_BATCHES: [usize; 2] = [16, 64];

/// Runs the comparison; `python` is the interpreter of a venv with PyTorch (see
/// `make torch-venv`). `progress` hears each step's name.
pub fn compare_torch(
    config: &SimConfig,
    python: &std::path::Path,
    backends: &[String],
    sizes: &[String],
    seed: u64,
    mut progress: impl FnMut(&str),
) -> anyhow::Result<TorchComparison> {
    let chosen: Vec<_> = scoopnet_models::nets::cpu_backends()
        .into_iter()
        .filter(|(name, _)| backends.is_empty() || backends.iter().any(|b| b == name))
        .collect();
    let fused = backends.is_empty() || backends.iter().any(|b| b == "fused");
    anyhow::ensure!(
        !chosen.is_empty() || fused,
        "--backends {}: none of them is in this build (it has {}, fused)",
        backends.join(","),
        scoopnet_models::nets::cpu_backends()
            .iter()
            .map(|(n, _)| *n)
            .collect::<Vec<_>>()
            .join(", ")
    );
    use scoopnet_models::nets::NetKind;
    use scoopnet_models::nets::bench::{NET_ONLY_TRAIN_BATCH, fused_infer, fused_train, net_only};
    let log_row = |row: &ComparisonRow| {
        tracing::info!(
            size = row.size,
            net = ?row.net,
            backend = row.backend,
            infer = ?row.infer,
            train = ?row.train,
            "measured"
        );
    };
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let state = Simulator::new(config.clone(), seed).height_map();
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/bench/torch_reference.py");
    let mut rows = Vec::new();
    let mut torch_version = String::new();
    let all_sizes = [("cpu", NetConfig::cpu()), ("paper", NetConfig::paper())];
    for (size, net_config) in all_sizes
        .into_iter()
        .filter(|(size, _)| sizes.is_empty() || sizes.iter().any(|s| s == size))
    {
        let pool = net_config.pool.max(1);
        let grid = [state.height().div_ceil(pool), state.width().div_ceil(pool)];
        for net in [NetKind::Single, NetKind::ScoopDump, NetKind::Value] {
            progress(&format!("{size} {net:?}: PyTorch"));
            let torch = run_torch(python, &script, net, &net_config, grid, threads, seed)?;
            torch_version = torch["torch_version"].as_str().unwrap_or("?").to_owned();
            let torch_infer = |batch: usize| {
                torch["infer"][batch.to_string()]["samples_per_s"]
                    .as_f64()
                    .unwrap_or(f64::NAN)
            };
            let torch_train = |batch: usize| {
                torch["train"][batch.to_string()]["step_s"]
                    .as_f64()
                    .unwrap_or(f64::NAN)
            };
            for (backend, device) in &chosen {
                progress(&format!("{size} {net:?}: burn {backend}"));
                let burn = net_only(net, &net_config, grid, &COMPARE_BATCHES, device, seed);
                rows.push(ComparisonRow {
                    size,
                    net,
                    backend,
                    grid,
                    infer: burn
                        .infer_samples_per_s
                        .iter()
                        .map(|&(batch, ours)| {
                            let theirs = torch_infer(batch);
                            (batch, ours, theirs, ours / theirs)
                        })
                        .collect(),
                    train: vec![(
                        NET_ONLY_TRAIN_BATCH,
                        burn.train_step_s,
                        torch_train(NET_ONLY_TRAIN_BATCH),
                        torch_train(NET_ONLY_TRAIN_BATCH) / burn.train_step_s,
                    )],
                });
                log_row(rows.last().expect("just pushed"));
            }
            if fused {
                progress(&format!("{size} {net:?}: fused"));
                {
                    let infer = fused_infer(net, &net_config, grid, &COMPARE_BATCHES, seed);
                    let train = fused_train(net, &net_config, grid, &TRAIN_BATCHES, seed);
                    rows.push(ComparisonRow {
                        size,
                        net,
                        backend: "fused",
                        grid,
                        infer: infer
                            .into_iter()
                            .map(|(batch, ours)| {
                                let theirs = torch_infer(batch);
                                (batch, ours, theirs, ours / theirs)
                            })
                            .collect(),
                        train: train
                            .into_iter()
                            .map(|(batch, ours)| {
                                let theirs = torch_train(batch);
                                (batch, ours, theirs, theirs / ours)
                            })
                            .collect(),
                    });
                    log_row(rows.last().expect("just pushed"));
                }
            }
        }
    }
    Ok(TorchComparison {
        threads,
        torch_version,
        rows,
    })
}

fn run_torch(
    python: &std::path::Path,
    script: &std::path::Path,
    net: scoopnet_models::nets::NetKind,
    config: &NetConfig,
    [h, w]: [usize; 2],
    threads: usize,
    seed: u64,
) -> anyhow::Result<serde_json::Value> {
    use anyhow::Context as _;
    use scoopnet_models::nets::NetKind;
    use scoopnet_models::nets::bench::NET_ONLY_ROUNDS;
    let name = match net {
        NetKind::Single => "single",
        NetKind::ScoopDump => "scoop-dump",
        NetKind::Value => "value",
    };
    let batches = COMPARE_BATCHES.map(|b| b.to_string()).join(",");
    let output = std::process::Command::new(python)
        .arg(script)
        .args(["--net", name])
        .args(["--channels", &config.channels.to_string()])
        .args(["--branch-depth", &config.branch_depth.to_string()])
        .args(["--trunk-depth", &config.trunk_depth.to_string()])
        .args(["--height", &h.to_string(), "--width", &w.to_string()])
        .args(["--batch-infer", &batches])
        .args([
            "--batch-train",
            &TRAIN_BATCHES.map(|b| b.to_string()).join(","),
        ])
        .args(["--threads", &threads.to_string()])
        .args(["--rounds", &NET_ONLY_ROUNDS.to_string()])
        .args(["--train-rounds", &NET_ONLY_ROUNDS.to_string()])
        .args(["--warmup", "1", "--seed", &seed.to_string()])
        .output()
        .with_context(|| {
            format!(
                "running the PyTorch reference with {} (make torch-venv installs it)",
                python.display()
            )
        })?;
    anyhow::ensure!(
        output.status.success(),
        "the PyTorch reference failed ({}): {}",
        output.status,
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).context("reading the PyTorch reference's JSON")
}

impl TorchComparison {
    /// A Markdown table: samples/s (or s per step) for ours and PyTorch, and the ratio.
    pub fn table(&self) -> String {
        let mut out = format!(
            "PyTorch {} on {} threads; ratio = ours / PyTorch speed (above 1: ours is faster)\n\n\
             | size | net | backend | infer b64 ours / torch (ratio) | infer b256 ours / torch (ratio) | train step b16 ours / torch s (ratio) | train step b64 ours / torch s (ratio) |\n\
             | --- | --- | --- | --- | --- | --- | --- |\n",
            self.torch_version, self.threads
        );
        for row in &self.rows {
            let infer: Vec<String> = row
                .infer
                .iter()
                .map(|(_, ours, theirs, ratio)| format!("{ours:.0} / {theirs:.0} ({ratio:.2}×)"))
                .collect();
            let train: Vec<String> = TRAIN_BATCHES
                .iter()
                .map(|b| match row.train.iter().find(|t| t.0 == *b) {
                    Some((_, ours, theirs, ratio)) => {
                        format!("{ours:.4} / {theirs:.4} ({ratio:.2}×)")
                    }
                    None => "–".to_owned(),
                })
                .collect();
            out.push_str(&format!(
                "| {} | {:?} | {} | {} | {} |\n",
                row.size,
                row.net,
                row.backend,
                infer.join(" | "),
                train.join(" | "),
            ));
        }
        out
    }
}
