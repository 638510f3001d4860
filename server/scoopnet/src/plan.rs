//! `scoopnet plan`: run a fresh simulated cell toward a goal with the CEM policy.

use std::time::Instant;

use std::path::{Path, PathBuf};

use anyhow::Context;
use scoopnet_models::nets::{Checkpoint, NetDynamics, NetKind, NetValue};
use std::sync::Arc;

use scoopnet_cells::ModelSet;
use scoopnet_models::{BatchedDynamics, Dynamics, Heuristic, Oracle, Value};
use scoopnet_planner::{CemConfig, PileSpec, Scorer, pile_goal, plan};
use scoopnet_world::{ActionBounds, HeightMap, ScoopDump, SimConfig, SimRng, Simulator};
use serde::Serialize;

/// Which model scores the candidates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelChoice {
    /// The paper's hand-coded baseline (§4.3).
    Heuristic,
    /// The simulator itself: the upper bound.
    Oracle,
    /// The single-net (needs `--weights`).
    Single,
    /// The scoop & dump-net (needs `--weights`).
    ScoopDump,
    /// The value-net (needs `--weights`).
    Value,
    /// No model: uniformly random actions (the floor in the paper's comparisons).
    Random,
}

/// A model ready to score candidates (or none, for random actions).
pub enum LoadedModel {
    Dynamics(Box<dyn Dynamics>),
    Value(Box<dyn Value>),
    Random,
}

impl LoadedModel {
    /// What CEM scores with; `None` for the random policy.
    pub fn scorer(&self) -> Option<Scorer<'_>> {
        match self {
            LoadedModel::Dynamics(model) => Some(Scorer::Dynamics(model.as_ref())),
            LoadedModel::Value(model) => Some(Scorer::Value(model.as_ref())),
            LoadedModel::Random => None,
        }
    }

    /// The policy's next action: CEM over the model, or a uniformly random one.
    pub fn next_action(
        &self,
        state: &HeightMap,
        goal: &HeightMap,
        bounds: &ActionBounds,
        cem: &CemConfig,
        rng: &mut SimRng,
    ) -> anyhow::Result<ScoopDump> {
        Ok(match self.scorer() {
            Some(scorer) => plan(state, goal, scorer, bounds, cem, rng)?.action,
            None => bounds.sample(rng),
        })
    }
}

/// CPU cores available to this process (2 when unknown).
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get())
}

/// Where the shipped weights live: `$SCOOPNET_MODELS`, else `assets/models` in the working
/// directory, else the source tree's `assets/models`.
pub fn shipped_models_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("SCOOPNET_MODELS") {
        return PathBuf::from(dir);
    }
    let local = PathBuf::from("assets/models");
    if local.is_dir() {
        return local;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/models")
}

impl ModelChoice {
    /// Every model, in the order reports list them.
    pub const ALL: [ModelChoice; 6] = [
        ModelChoice::Heuristic,
        ModelChoice::Single,
        ModelChoice::ScoopDump,
        ModelChoice::Value,
        ModelChoice::Oracle,
        ModelChoice::Random,
    ];

    /// The name used on the command line, in files and in reports.
    pub fn name(self) -> &'static str {
        match self {
            ModelChoice::Heuristic => "heuristic",
            ModelChoice::Oracle => "oracle",
            ModelChoice::Single => "single",
            ModelChoice::ScoopDump => "scoop-dump",
            ModelChoice::Value => "value",
            ModelChoice::Random => "random",
        }
    }

    /// Whether this is a trained net (and needs weights).
    pub fn is_net(self) -> bool {
        matches!(
            self,
            ModelChoice::Single | ModelChoice::ScoopDump | ModelChoice::Value
        )
    }

    /// `copies` independent copies of a dynamics model (a net serves one batch at a time, so
    /// parallel cells want one per core).
    pub fn load_dynamics_copies(
        self,
        config: &SimConfig,
        seed: u64,
        weights: Option<&Path>,
        copies: usize,
    ) -> anyhow::Result<Vec<Box<dyn Dynamics>>> {
        (0..copies.max(1))
            .map(|_| match self.load(config, seed, weights)? {
                LoadedModel::Dynamics(model) => Ok(model),
                _ => anyhow::bail!(
                    "--model {}: a dynamics model is needed (heuristic, oracle, single or scoop-dump)",
                    self.name()
                ),
            })
            .collect()
    }

    /// The weights a net loads when none are given: `shipped_models_dir()/<name>`.
    pub fn shipped_weights(self) -> Option<PathBuf> {
        self.is_net()
            .then(|| shipped_models_dir().join(self.name()))
    }
}

impl ModelChoice {
    /// Builds the model; the nets load their checkpoint from `weights` (default: the
    /// shipped weights) onto the flex CPU backend.
    pub fn load(
        self,
        config: &SimConfig,
        seed: u64,
        weights: Option<&Path>,
    ) -> anyhow::Result<LoadedModel> {
        let net_kind = match self {
            ModelChoice::Heuristic => {
                return Ok(LoadedModel::Dynamics(Box::new(Heuristic::new(config))));
            }
            ModelChoice::Oracle => {
                return Ok(LoadedModel::Dynamics(Box::new(Oracle::new(
                    config.clone(),
                    seed ^ 0x0AC1E,
                ))));
            }
            ModelChoice::Random => return Ok(LoadedModel::Random),
            ModelChoice::Single => NetKind::Single,
            ModelChoice::ScoopDump => NetKind::ScoopDump,
            ModelChoice::Value => NetKind::Value,
        };
        let shipped = self.shipped_weights().expect("a net");
        let weights = weights.unwrap_or(&shipped);
        let device = scoopnet_models::nets::cpu_device();
        let checkpoint = Checkpoint::load(weights, &device, Some(net_kind)).with_context(|| {
            format!(
                "--model {}: loading weights from {} (pass --weights DIR, a checkpoint folder with config.json and weights.bpk)",
                self.name(),
                weights.display()
            )
        })?;
        Ok(match checkpoint {
            Checkpoint::Single { net, config } => {
                LoadedModel::Dynamics(Box::new(NetDynamics::single(net, &config, device)))
            }
            Checkpoint::ScoopDump { net, config } => {
                LoadedModel::Dynamics(Box::new(NetDynamics::scoop_dump(net, &config, device)))
            }
            Checkpoint::Value { net, config } => {
                LoadedModel::Value(Box::new(NetValue::new(net, &config, device)))
            }
        })
    }
}

/// The models a server hosts: the heuristic and the oracle always, the nets when their
/// weights load.
pub struct HostedModels {
    pub models: Vec<(ModelChoice, LoadedModel)>,
    /// Nets whose weights did not load, and why.
    pub missing: Vec<(ModelChoice, String)>,
}

impl HostedModels {
    /// Loads every model; nets from `weights` (a folder with single/, scoop-dump/, value/),
    /// by default the shipped weights.
    pub fn load(config: &SimConfig, weights: Option<&Path>, seed: u64) -> Self {
        let mut out = Self {
            models: Vec::new(),
            missing: Vec::new(),
        };
        for model in ModelChoice::ALL {
            if model == ModelChoice::Random {
                continue;
            }
            let dir = weights.map(|w| w.join(model.name()));
            match model.load(config, seed, dir.as_deref()) {
                Ok(loaded) => out.models.push((model, loaded)),
                Err(e) => out.missing.push((model, format!("{e:#}"))),
            }
        }
        out
    }

    pub fn get(&self, model: ModelChoice) -> Option<&LoadedModel> {
        self.models
            .iter()
            .find(|(m, _)| *m == model)
            .map(|(_, l)| l)
    }

    pub fn names(&self) -> Vec<&'static str> {
        self.models.iter().map(|(m, _)| m.name()).collect()
    }

    /// The models as a cell runtime uses them, shared by `cells` cells: each net behind a
    /// [`BatchedDynamics`], so that concurrent CEM requests from several cells share batches.
    /// Also returns the missing nets' names and reasons.
    pub fn into_model_set(self, cells: usize) -> (ModelSet, Vec<(String, String)>) {
        let mut set = ModelSet {
            dynamics: Vec::new(),
            value: None,
        };
        for (choice, model) in self.models {
            match model {
                LoadedModel::Dynamics(m) if choice.is_net() => set
                    .dynamics
                    .push(Arc::new(BatchedDynamics::new(m, cells.max(1)))),
                LoadedModel::Dynamics(m) => set.dynamics.push(Arc::from(m)),
                LoadedModel::Value(v) => set.value = Some(Arc::from(v)),
                LoadedModel::Random => {}
            }
        }
        let missing = self
            .missing
            .into_iter()
            .map(|(m, why)| (m.name().to_owned(), why))
            .collect();
        (set, missing)
    }
}

/// What `plan --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct PlanReport {
    pub model: ModelChoice,
    pub goal: String,
    pub seed: u64,
    pub cem: CemConfig,
    /// L1 error to the goal in mm: before the first action, then after each action.
    pub errors_mm: Vec<f64>,
    /// Seconds spent planning each action.
    pub planning_s: Vec<f64>,
    pub mean_planning_s_per_action: f64,
}

/// One planning run: a model, a goal, CEM settings, how many actions, a seed.
#[derive(Debug, Clone)]
pub struct PlanRequest {
    pub model: ModelChoice,
    /// Checkpoint folder for the nets.
    pub weights: Option<PathBuf>,
    pub goal_name: String,
    pub goal: HeightMap,
    pub cem: CemConfig,
    pub actions: usize,
    pub seed: u64,
}

/// Runs the planned actions on a fresh simulated cell. `on_action(step, state, error_mm)` is
/// called after each with the state it left.
pub fn run(
    config: &SimConfig,
    request: &PlanRequest,
    on_action: impl FnMut(usize, &HeightMap, f64),
) -> anyhow::Result<PlanReport> {
    let model = request
        .model
        .load(config, request.seed, request.weights.as_deref())?;
    run_with(config, request, &model, on_action)
}

/// [`run`] with a model already loaded (it must be `request.model`). The simulator and the
/// planner draw from `request.seed` alone, so every model starts from the same tray.
pub fn run_with(
    config: &SimConfig,
    request: &PlanRequest,
    scorer_model: &LoadedModel,
    mut on_action: impl FnMut(usize, &HeightMap, f64),
) -> anyhow::Result<PlanReport> {
    let PlanRequest {
        model,
        weights: _,
        goal_name,
        goal,
        cem,
        actions,
        seed,
    } = request;
    let (model, actions, seed) = (*model, *actions, *seed);
    cem.validate()?;
    let mut rng = SimRng::seed_from_u64(seed);
    let mut sim = Simulator::new(config.clone(), rng.next_u64());
    let bounds = ActionBounds::for_tray(&config.tray);
    let mut errors_mm = vec![sim.height_map().mean_abs_diff_mm(goal)];
    let mut planning_s = Vec::with_capacity(actions);
    for step in 0..actions {
        let started = Instant::now();
        let action = scorer_model.next_action(&sim.height_map(), goal, &bounds, cem, &mut rng)?;
        planning_s.push(started.elapsed().as_secs_f64());
        sim.step(&action)?;
        let state = sim.height_map();
        let error = state.mean_abs_diff_mm(goal);
        errors_mm.push(error);
        on_action(step, &state, error);
    }
    let mean_planning_s_per_action =
        planning_s.iter().sum::<f64>() / planning_s.len().max(1) as f64;
    Ok(PlanReport {
        model,
        goal: goal_name.clone(),
        seed,
        cem: cem.clone(),
        errors_mm,
        planning_s,
        mean_planning_s_per_action,
    })
}

/// The paper's pile goal for this tray.
pub fn default_pile(config: &SimConfig) -> HeightMap {
    pile_goal(config, &PileSpec::paper_default(config))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_oracle_ends_at_least_as_close_to_the_pile_as_the_heuristic() {
        let config = SimConfig::default();
        let goal = default_pile(&config);
        let cem = CemConfig {
            candidates: 64,
            elites: 8,
            iterations: 3,
            ..CemConfig::default()
        };
        let run_model = |model| {
            let request = PlanRequest {
                weights: None,
                model,
                goal_name: "pile".into(),
                goal: goal.clone(),
                cem: cem.clone(),
                actions: 6,
                seed: 11,
            };
            run(&config, &request, |_, _, _| {}).unwrap()
        };
        let oracle = run_model(ModelChoice::Oracle);
        let heuristic = run_model(ModelChoice::Heuristic);
        assert_eq!(oracle.errors_mm.len(), 7);
        let (o, h) = (
            *oracle.errors_mm.last().unwrap(),
            *heuristic.errors_mm.last().unwrap(),
        );
        assert!(o <= h, "oracle {o} mm, heuristic {h} mm");
        assert!(o < oracle.errors_mm[0], "the oracle made progress");
    }
}
