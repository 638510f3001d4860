//! `scoopnet bench --tradeoff`: what the scoop & dump-net's planning speed costs in accuracy.
//!
//! For each net size (width × planning grid) it trains a scoop & dump-net for the same number
//! of Adam steps on the same simulated transitions, measures its one-step error on held-out
//! transitions (the paper's L1, in mm) beside the heuristic's, and times CEM with it at several
//! candidate counts.

use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use scoopnet_models::nets::{DynamicsTrainer, NetConfig, NetKind, TrainEngine, Transition};
use scoopnet_models::{Dynamics, Heuristic};
use scoopnet_planner::{ActionSpace, CemConfig, Scorer, plan};
use scoopnet_world::{ActionBounds, SimConfig, SimRng, Simulator};
use serde::Serialize;

use scoopnet_goals::pile_task_goal as default_pile;

/// What the sweep covers.
#[derive(Debug, Clone, Serialize)]
pub struct TradeoffSpec {
    /// (channels, planning-grid pool) pairs; branch depth 3 and trunk depth 6 throughout.
    pub sizes: Vec<(usize, usize)>,
    /// CEM candidates per iteration to time (iterations and elites stay at the defaults).
    pub candidates: Vec<usize>,
    pub train_transitions: usize,
    pub test_transitions: usize,
    /// Adam steps (batch 16) per size.
    pub steps: usize,
    pub batch: usize,
}

impl Default for TradeoffSpec {
    fn default() -> Self {
        Self {
            sizes: vec![(8, 2), (16, 2), (32, 2), (16, 1)],
            candidates: vec![64, 128, 256],
            train_transitions: 3000,
            test_transitions: 300,
            steps: 600,
            batch: 16,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct TradeoffRow {
    pub channels: usize,
    pub pool: usize,
    pub grid_cm: f32,
    pub train_s: f64,
    pub final_train_loss: f32,
    /// Mean per-cell |prediction − simulator| over the held-out transitions, mm.
    pub test_l1_mm: f64,
    /// (candidates, CEM seconds per action) at the default iterations.
    pub cem_s_per_action: Vec<(usize, f64)>,
}

#[derive(Debug, Clone, Serialize)]
pub struct TradeoffReport {
    pub spec: TradeoffSpec,
    pub seed: u64,
    pub cem_iterations: usize,
    /// The heuristic's error on the same held-out transitions.
    pub heuristic_test_l1_mm: f64,
    /// Predicting "nothing changes" on the same transitions.
    pub identity_test_l1_mm: f64,
    pub rows: Vec<TradeoffRow>,
}

/// Transitions from a simulated cell running uniformly random actions, its tray reset every
/// `episode` actions.
pub fn simulated_transitions(
    config: &SimConfig,
    n: usize,
    episode: usize,
    rng: &mut SimRng,
) -> Vec<Transition> {
    let bounds = ActionBounds::for_config(config);
    let mut sim = Simulator::new(config.clone(), rng.next_u64());
    (0..n)
        .map(|k| {
            if k > 0 && k % episode == 0 {
                sim.reset();
            }
            let before = sim.height_map();
            let action = bounds.sample(rng);
            let outcome = sim.step(&action).expect("sampled within bounds");
            Transition {
                before,
                action,
                after_scoop: outcome.after_scoop,
                after: outcome.after,
                goal: None,
            }
        })
        .collect()
}

/// Mean one-step L1 error of `model` on `transitions`, mm.
pub fn one_step_l1_mm(model: &dyn Dynamics, transitions: &[Transition]) -> f64 {
    let total: f64 = transitions
        .iter()
        .map(|t| {
            let p = model.predict(&t.before, &[t.action]).remove(0);
            p.next.mean_abs_diff_mm(&t.after)
        })
        .sum();
    total / transitions.len() as f64
}

struct Identity;

impl Dynamics for Identity {
    fn name(&self) -> &str {
        "identity"
    }

    fn predict(
        &self,
        state: &scoopnet_world::HeightMap,
        actions: &[scoopnet_world::ScoopDump],
    ) -> Vec<scoopnet_models::Prediction> {
        actions
            .iter()
            .map(|_| scoopnet_models::Prediction {
                next: state.clone(),
                after_scoop: None,
            })
            .collect()
    }
}

pub fn run(config: &SimConfig, spec: &TradeoffSpec, seed: u64) -> TradeoffReport {
    let mut rng = SimRng::seed_from_u64(seed);
    let train = simulated_transitions(config, spec.train_transitions, 75, &mut rng);
    let test = simulated_transitions(config, spec.test_transitions, 75, &mut rng);
    let heuristic_test_l1_mm = one_step_l1_mm(&Heuristic::new(config), &test);
    let identity_test_l1_mm = one_step_l1_mm(&Identity, &test);
    let goal = default_pile(config);
    let space = ActionSpace::for_config(config);
    let state = Simulator::new(config.clone(), rng.next_u64()).height_map();
    let cem_defaults = CemConfig::default();

    let mut rows = Vec::new();
    for &(channels, pool) in &spec.sizes {
        let net_config = NetConfig {
            channels,
            pool,
            ..NetConfig::cpu()
        };
        let mut trainer =
            DynamicsTrainer::new(NetKind::ScoopDump, &net_config, TrainEngine::Fused, seed);
        let bar = ProgressBar::new(spec.steps as u64).with_style(
            ProgressStyle::with_template(
                "{msg} [{bar:30}] {pos}/{len} steps, {per_sec}, ETA {eta}",
            )
            .expect("valid template"),
        );
        bar.set_message(format!("width {channels}, {pool} cm grid"));
        let started = Instant::now();
        let mut batch_rng = SimRng::seed_from_u64(seed ^ 0xBA7C4);
        let mut loss = f32::NAN;
        for _ in 0..spec.steps {
            let batch: Vec<&Transition> = (0..spec.batch)
                .map(|_| &train[batch_rng.below(train.len())])
                .collect();
            loss = trainer.step(&batch);
            bar.inc(1);
        }
        bar.finish_and_clear();
        let train_s = started.elapsed().as_secs_f64();
        let model = trainer.dynamics();
        let test_l1_mm = one_step_l1_mm(&model, &test);
        let cem_s_per_action = spec
            .candidates
            .iter()
            .map(|&n| {
                let cem = CemConfig::with_candidates(n);
                let started = Instant::now();
                plan(
                    &state,
                    &goal,
                    Scorer::Dynamics(&model),
                    &space,
                    &cem,
                    &mut rng,
                )
                .expect("valid CEM settings");
                (n, started.elapsed().as_secs_f64())
            })
            .collect();
        tracing::info!(channels, pool, test_l1_mm, train_s, "trade-off row");
        rows.push(TradeoffRow {
            channels,
            pool,
            grid_cm: config.tray.cell_cm as f32 * pool as f32,
            train_s,
            final_train_loss: loss,
            test_l1_mm,
            cem_s_per_action,
        });
    }
    TradeoffReport {
        spec: spec.clone(),
        seed,
        cem_iterations: cem_defaults.iterations,
        heuristic_test_l1_mm,
        identity_test_l1_mm,
        rows,
    }
}
