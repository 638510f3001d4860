//! `scoopnet plan`: run a fresh simulated cell toward a goal with the CEM policy.

use std::time::Instant;

use scoopnet_models::{Dynamics, Heuristic, Oracle};
use scoopnet_planner::{CemConfig, PileSpec, Scorer, pile_goal, plan};
use scoopnet_world::{ActionBounds, HeightMap, SimConfig, SimRng, Simulator};
use serde::Serialize;

/// Which model scores the candidates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelChoice {
    /// The paper's hand-coded baseline (§4.3).
    Heuristic,
    /// The simulator itself: the upper bound.
    Oracle,
}

impl ModelChoice {
    pub fn build(self, config: &SimConfig, seed: u64) -> Box<dyn Dynamics> {
        match self {
            ModelChoice::Heuristic => Box::new(Heuristic::new(config)),
            ModelChoice::Oracle => Box::new(Oracle::new(config.clone(), seed ^ 0x0AC1E)),
        }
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
    pub goal_name: String,
    pub goal: HeightMap,
    pub cem: CemConfig,
    pub actions: usize,
    pub seed: u64,
}

/// Runs the planned actions on a fresh simulated cell. `on_action(step, error_mm)` is called
/// after each.
pub fn run(
    config: &SimConfig,
    request: &PlanRequest,
    mut on_action: impl FnMut(usize, f64),
) -> anyhow::Result<PlanReport> {
    let PlanRequest {
        model,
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
    let dynamics = model.build(config, rng.next_u64());
    let bounds = ActionBounds::for_tray(&config.tray);
    let mut errors_mm = vec![sim.height_map().mean_abs_diff_mm(goal)];
    let mut planning_s = Vec::with_capacity(actions);
    for step in 0..actions {
        let started = Instant::now();
        let chosen = plan(
            &sim.height_map(),
            goal,
            Scorer::Dynamics(dynamics.as_ref()),
            &bounds,
            cem,
            &mut rng,
        )?;
        planning_s.push(started.elapsed().as_secs_f64());
        sim.step(&chosen.action)?;
        let error = sim.height_map().mean_abs_diff_mm(goal);
        errors_mm.push(error);
        on_action(step, error);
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
                model,
                goal_name: "pile".into(),
                goal: goal.clone(),
                cem: cem.clone(),
                actions: 6,
                seed: 11,
            };
            run(&config, &request, |_, _| {}).unwrap()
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
