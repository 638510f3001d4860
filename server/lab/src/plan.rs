//! `scoopnet plan`: run a fresh simulated cell (the height-field world or the particle world)
//! toward a goal with the CEM policy.

use std::path::PathBuf;
use std::time::Instant;

use scoopnet_cells::SessionOptions;
use scoopnet_perception::Perceiver;
use scoopnet_planner::metrics::error_with_spill_mm;
use scoopnet_planner::{CemConfig, LoadedModel, ModelChoice};
use scoopnet_world::{ActionBounds, HeightMap, SimConfig, SimRng};
use serde::Serialize;

use crate::worlds::{TrueWorld, WorldChoice};

/// What `plan --json` prints. Every series has one entry before the first action, then one
/// after each action, all from the world's true state (whatever the planner saw).
#[derive(Debug, Clone, Serialize)]
pub struct PlanReport {
    pub model: ModelChoice,
    pub goal_name: String,
    pub seed: u64,
    pub cem: CemConfig,
    /// The error with spill to the goal, mm (`scoopnet_planner::metrics::error_with_spill_mm`:
    /// the tray's L1 plus the spilled volume spread over the tray's cells).
    pub errors_mm: Vec<f64>,
    /// The paper's plain L1 over the tray, mm.
    pub tray_l1_mm: Vec<f64>,
    /// Media in the catch tray (left the tray since the start), cm³.
    pub spilled_cm3: Vec<f64>,
    /// The goal the planner used, and the final true state.
    pub goal: HeightMap,
    pub final_state: HeightMap,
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
    /// What the planner plans from: `true` (the default of `plan` and the evaluation) the
    /// height-map a cell perceives (its depth camera's frames fused by perception, as a
    /// cell's state estimate is); `false` the simulator's true height-map. The metrics always
    /// use the true state.
    pub perceived: bool,
    /// The world the actions run in.
    pub world: WorldChoice,
}

impl PlanRequest {
    /// The fresh world this request's run starts from (the same for every model given the
    /// same seed).
    pub fn fresh_world(&self, config: &SimConfig) -> Box<dyn TrueWorld> {
        self.world
            .fresh(config, SimRng::seed_from_u64(self.seed).next_u64())
    }
}

/// Runs the planned actions on a fresh simulated cell. `on_action(step, state, error_mm)` is
/// called after each with the state it left and its error with spill.
pub fn run(
    config: &SimConfig,
    request: &PlanRequest,
    on_action: impl FnMut(usize, &HeightMap, f64),
) -> anyhow::Result<PlanReport> {
    let model = request
        .model
        .load(config, request.seed, request.weights.as_deref())?;
    let mut world = request.fresh_world(config);
    run_with(config, request, &model, world.as_mut(), on_action)
}

/// [`run`] with a model already loaded (it must be `request.model`) and the world it acts in
/// (`request.fresh_world`, perhaps already looked at). The world and the planner draw from
/// `request.seed` alone, so every model starts from the same tray.
pub fn run_with(
    config: &SimConfig,
    request: &PlanRequest,
    scorer_model: &LoadedModel,
    sim: &mut dyn TrueWorld,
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
        perceived,
        world: _,
    } = request;
    let (model, actions, seed) = (*model, *actions, *seed);
    cem.validate()?;
    let mut rng = SimRng::seed_from_u64(seed);
    // The first draw seeded the world (`PlanRequest::fresh_world`).
    rng.next_u64();
    let bounds = ActionBounds::for_config(config);
    let measure = |sim: &dyn TrueWorld| {
        let (state, spilled) = (sim.true_state(), sim.spilled_cm3());
        (
            error_with_spill_mm(&state, goal, spilled),
            state.mean_abs_diff_mm(goal),
            spilled,
            state,
        )
    };
    let (error, l1, spilled, _) = measure(sim);
    let (mut errors_mm, mut tray_l1_mm, mut spilled_cm3) = (vec![error], vec![l1], vec![spilled]);
    let mut planning_s = Vec::with_capacity(actions);
    let mut perceiver = Perceiver::new(&sim.calibration(), &config.tray);
    let frames_per_estimate = SessionOptions::default().frames_per_estimate;
    for step in 0..actions {
        let state = if *perceived {
            let frames = (0..frames_per_estimate)
                .map(|_| sim.depth_frame())
                .collect::<Result<Vec<_>, _>>()?;
            perceiver.perceive(&frames)?.height_map
        } else {
            sim.true_state()
        };
        let started = Instant::now();
        let action = scorer_model.next_action(&state, goal, &bounds, cem, &mut rng)?;
        planning_s.push(started.elapsed().as_secs_f64());
        sim.act(&action)?;
        let (error, l1, spilled, state) = measure(sim);
        errors_mm.push(error);
        tray_l1_mm.push(l1);
        spilled_cm3.push(spilled);
        on_action(step, &state, error);
    }
    let mean_planning_s_per_action =
        planning_s.iter().sum::<f64>() / planning_s.len().max(1) as f64;
    Ok(PlanReport {
        model,
        goal_name: goal_name.clone(),
        seed,
        cem: cem.clone(),
        errors_mm,
        tray_l1_mm,
        spilled_cm3,
        goal: goal.clone(),
        final_state: sim.true_state(),
        planning_s,
        mean_planning_s_per_action,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_oracle_ends_at_least_as_close_to_the_pile_as_the_heuristic() {
        let config = SimConfig::default();
        let goal = scoopnet_goals::pile_task_goal(&config);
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
                perceived: true,
                world: WorldChoice::HeightField,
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
