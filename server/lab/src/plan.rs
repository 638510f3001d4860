//! `scoopnet plan`: run a fresh simulated cell (the height-field world or the particle world)
//! toward a goal with the CEM policy.

use std::path::PathBuf;
use std::time::Instant;

use scoopnet_cells::SessionOptions;
use scoopnet_goals::ResolvedGoal;
use scoopnet_perception::Perceiver;
use scoopnet_planner::metrics::{GoalErrors, region_error_mm};
use scoopnet_planner::{ActionSpace, CemConfig, LoadedModel, ModelChoice};
use scoopnet_world::{HeightMap, Region, SimConfig, SimRng, TrayGrid};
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
    /// Where the goal is judged (`region` as runs of cells), in words.
    pub region_description: String,
    pub region: Region,
    /// Which goal the planner was given: `holdable` (the nearest shape the media can hold,
    /// the default) or `drawn`.
    pub target: String,
    /// **The error**: the region error with spill to the goal the planner was given, mm
    /// (`scoopnet_planner::metrics::region_error_mm`: mean |h − g| over the region plus the
    /// spilled volume spread over it).
    pub region_error_mm: Vec<f64>,
    /// The region error with spill to the goal as drawn, mm (the same series as
    /// `region_error_mm` when the drawn goal is holdable or is the target).
    pub drawn_region_error_mm: Vec<f64>,
    /// The whole-tray error with spill to the planned goal, mm (every cell, both halves).
    pub tray_errors_mm: Vec<f64>,
    /// The paper's plain L1 over the tray, mm.
    pub tray_l1_mm: Vec<f64>,
    /// Media in the catch tray (left the tray since the start), cm³.
    pub spilled_cm3: Vec<f64>,
    /// The goal as drawn (completed), its nearest holdable shape, and the mean distance
    /// between them over the region (the floor of the drawn goal's error), mm.
    pub goal: HeightMap,
    pub holdable_goal: HeightMap,
    pub holdable_floor_mm: f64,
    /// The final true state.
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
    /// The goal: as drawn, its holdable shape, and which the planner is given.
    pub goal: ResolvedGoal,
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
/// called after each with the state it left and its region error with spill.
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
        goal: resolved,
        cem,
        actions,
        seed,
        perceived,
        world: _,
    } = request;
    let (model, actions, seed) = (*model, *actions, *seed);
    cem.validate()?;
    let goal = resolved.goal();
    let mut rng = SimRng::seed_from_u64(seed);
    // The first draw seeded the world (`PlanRequest::fresh_world`).
    rng.next_u64();
    let space = ActionSpace::for_config(config);
    let measure = |sim: &dyn TrueWorld| {
        let (state, spilled) = (sim.true_state(), sim.spilled_cm3());
        let errors = GoalErrors::of(&state, goal, spilled);
        let drawn = region_error_mm(&state, &resolved.drawn, spilled);
        (errors, drawn, spilled, state)
    };
    let mut series = Series::default();
    let (errors, drawn, spilled, _) = measure(sim);
    series.push(errors, drawn, spilled);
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
        let action = scorer_model.next_action(&state, goal, &space, cem, &mut rng)?;
        planning_s.push(started.elapsed().as_secs_f64());
        sim.act(&action)?;
        let (errors, drawn, spilled, state) = measure(sim);
        series.push(errors, drawn, spilled);
        on_action(step, &state, errors.region_mm);
    }
    let mean_planning_s_per_action =
        planning_s.iter().sum::<f64>() / planning_s.len().max(1) as f64;
    let grid = TrayGrid::new(&config.tray);
    Ok(PlanReport {
        model,
        goal_name: resolved.name.clone(),
        seed,
        cem: cem.clone(),
        region_description: goal.region.describe(&grid),
        region: goal.region.clone(),
        target: resolved.target.name().to_owned(),
        region_error_mm: series.region,
        drawn_region_error_mm: series.drawn,
        tray_errors_mm: series.tray,
        tray_l1_mm: series.l1,
        spilled_cm3: series.spilled,
        goal: resolved.drawn.map.clone(),
        holdable_goal: resolved.holdable.goal.map.clone(),
        holdable_floor_mm: resolved.holdable.distance_mm,
        final_state: sim.true_state(),
        planning_s,
        mean_planning_s_per_action,
    })
}

/// The error series of a run, one entry per measurement.
#[derive(Default)]
struct Series {
    region: Vec<f64>,
    drawn: Vec<f64>,
    tray: Vec<f64>,
    l1: Vec<f64>,
    spilled: Vec<f64>,
}

impl Series {
    fn push(&mut self, errors: GoalErrors, drawn: f64, spilled: f64) {
        self.region.push(errors.region_mm);
        self.drawn.push(drawn);
        self.tray.push(errors.tray_with_spill_mm);
        self.l1.push(errors.tray_l1_mm);
        self.spilled.push(spilled);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_oracle_and_the_heuristic_make_progress_on_the_pile_s_half() {
        let config = SimConfig::default();
        let goal = scoopnet_goals::pile_task(&config);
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
        assert_eq!(oracle.region_error_mm.len(), 7);
        // Both start from the same tray; six spoonfuls of about 45 cm³ placed well bring the
        // half from 6.7 mm up to 1.8 mm closer (which is ahead after six is noise).
        let start = oracle.region_error_mm[0];
        assert_eq!(start, heuristic.region_error_mm[0]);
        for report in [&oracle, &heuristic] {
            let end = *report.region_error_mm.last().unwrap();
            assert!(end < start - 0.8, "{:?}: {start} -> {end} mm", report.model);
        }
        // The pile is holdable: the drawn and planned goals are one.
        assert_eq!(oracle.region_error_mm, oracle.drawn_region_error_mm);
        assert_eq!(oracle.region_description, "the right half");
        assert_eq!(oracle.target, "holdable");
        // The source half's trenches count in the whole-tray error, not in the region's.
        assert!(oracle.tray_errors_mm[6] > oracle.region_error_mm[6]);
    }
}
