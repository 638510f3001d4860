//! The paper's evaluation (§6): (a) multi-step prediction error on the test episodes, and
//! the pile and letter-G tasks with every model, each run on a fresh simulated tray (of the
//! height-field world, or of the particle world: `EvalSpec::world`).

use std::path::PathBuf;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::Context as _;
use scoopnet_goals::ResolvedGoal;
use scoopnet_models::Dynamics;
use scoopnet_planner::CemConfig;
use scoopnet_planner::metrics::{
    SinkhornConfig, in_goal_error_mm, sinkhorn_emd_cm, volume_moved_cm3,
};
use scoopnet_recording::Episode;
use scoopnet_world::{HeightMap, SimConfig};
use serde::{Deserialize, Serialize};

use crate::plan::{PlanRequest, run_with};
use crate::worlds::WorldChoice;
use scoopnet_planner::{LoadedModel, ModelChoice};

/// The name of the height-field simulator with calibrated parameters
/// ([`Weights::calibrated`]) when it plans as a model.
pub const CALIBRATED: &str = "calibrated";

/// The oracle's prediction seen through the CPU nets' planning grid
/// ([`NetConfig::cpu`](scoopnet_models::nets::NetConfig::cpu)`.pool`): pooled, and brought back
/// to the 1 cm grid as a coarse change, as a net's prediction is. A net on that grid can at
/// best score this in the multi-step test, so its row tells the grid's cost from the net's.
pub const ORACLE_ON_PLANNING_GRID: &str = "oracle-2cm";

/// How much evaluation to do.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalSpec {
    /// Runs per model per task (paper: 3; 5 here, so that each comparison has a standard
    /// error worth the name).
    pub runs: usize,
    /// Actions per run (paper: 100).
    pub actions: usize,
    pub cem: CemConfig,
    /// Longest chain in the multi-step test (paper: 10).
    pub multistep_steps: usize,
    /// Chains started in the test episodes (spread evenly over them).
    pub multistep_starts: usize,
    /// The EMD is computed after every this many actions (and after the last).
    pub emd_every: usize,
    /// Runs in parallel.
    pub workers: usize,
    pub seed: u64,
    /// The planner acts on the perceived height-map, as a cell does (the metrics use the true
    /// state); `false` gives it the simulator's true height-map.
    pub perceived: bool,
    /// The world the runs act in. In the particle world, `oracle` is the height-field
    /// simulator planning as a model (not the world itself).
    pub world: WorldChoice,
}

impl Default for EvalSpec {
    fn default() -> Self {
        Self {
            runs: 5,
            actions: 100,
            cem: CemConfig::default(),
            multistep_steps: 10,
            multistep_starts: 200,
            emd_every: 10,
            workers: scoopnet_planner::cores(),
            seed: 1,
            perceived: true,
            world: WorldChoice::HeightField,
        }
    }
}

/// The weights of the three nets (`None`: the shipped ones).
#[derive(Debug, Clone, Default, Serialize)]
pub struct Weights {
    pub single: Option<PathBuf>,
    pub scoop_dump: Option<PathBuf>,
    pub value: Option<PathBuf>,
    /// A height-field configuration calibrated to another world (`scoopnet sim calibrate`):
    /// when set, each task also runs the simulator on it as a model, named [`CALIBRATED`].
    #[serde(skip)]
    pub calibrated: Option<SimConfig>,
    /// Plan with the dynamics nets' predictions rescaled to keep the tray's volume
    /// ([`scoopnet_models::ConserveVolume`]): their error in the volume is then not scored as
    /// spill (and they foresee none).
    #[serde(default)]
    pub conserve_volume: bool,
    /// Plan with the dynamics nets' predictions kept inside each action's reach
    /// ([`scoopnet_models::WithinReach`]): a change a net predicts where the spoon never
    /// goes is dropped.
    #[serde(default)]
    pub within_reach: bool,
}

impl Weights {
    /// `dir/single`, `dir/scoop-dump`, `dir/value`.
    pub fn in_dir(dir: &std::path::Path) -> Self {
        Self {
            single: Some(dir.join("single")),
            scoop_dump: Some(dir.join("scoop-dump")),
            value: Some(dir.join("value")),
            calibrated: None,
            conserve_volume: false,
            within_reach: false,
        }
    }

    pub fn for_model(&self, model: ModelChoice) -> Option<PathBuf> {
        match model {
            ModelChoice::Single => self.single.clone(),
            ModelChoice::ScoopDump => self.scoop_dump.clone(),
            ModelChoice::Value => self.value.clone(),
            _ => None,
        }
    }

    pub fn load(
        &self,
        model: ModelChoice,
        config: &SimConfig,
        seed: u64,
    ) -> anyhow::Result<LoadedModel> {
        let loaded = model.load(config, seed, self.for_model(model).as_deref())?;
        let LoadedModel::Dynamics(mut net) = loaded else {
            return Ok(loaded);
        };
        if matches!(model, ModelChoice::Single | ModelChoice::ScoopDump) {
            if self.within_reach {
                let reach = scoopnet_models::Reach::for_config(config);
                net = std::sync::Arc::new(scoopnet_models::WithinReach::new(net, reach));
            }
            if self.conserve_volume {
                net = std::sync::Arc::new(scoopnet_models::ConserveVolume::new(net));
            }
        }
        Ok(LoadedModel::Dynamics(net))
    }
}

/// One row of the multi-step test: a model's error after `steps` of its own predictions.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct MultiStepRow {
    pub model: String,
    pub steps: usize,
    pub mean_mm: f64,
    pub std_mm: f64,
    pub chains: usize,
}

/// Chains of consecutive recorded transitions: `(episode, first transition, length ≤
/// steps)`, spread evenly over every start in the episodes.
fn chains(episodes: &[&Episode], steps: usize, wanted: usize) -> Vec<(usize, usize, usize)> {
    let mut all = Vec::new();
    for (e, episode) in episodes.iter().enumerate() {
        let t = &episode.transitions;
        for start in 0..t.len() {
            let length = (start..t.len().min(start + steps))
                .take_while(|&k| t[k].index == t[start].index + (k - start) as u32)
                .count();
            all.push((e, start, length));
        }
    }
    if all.len() <= wanted {
        return all;
    }
    (0..wanted).map(|k| all[k * all.len() / wanted]).collect()
}

/// (a) For each model, start from recorded states of the test episodes and predict 1..=K
/// steps ahead (fewer near an episode's end: each row counts its chains) with the recorded
/// actions, each step from the model's own last prediction; the error is the mean
/// |prediction − recorded state| in mm. "no-change" (the state before the chain) is the
/// reference every model must beat; "calibrated" (the height field on `weights.calibrated`)
/// joins them when it is set, and [`ORACLE_ON_PLANNING_GRID`] whenever the oracle does.
pub fn multistep(
    config: &SimConfig,
    episodes: &[&Episode],
    models: &[ModelChoice],
    weights: &Weights,
    spec: &EvalSpec,
) -> anyhow::Result<Vec<MultiStepRow>> {
    let k_max = spec.multistep_steps.max(1);
    let starts = chains(episodes, k_max, spec.multistep_starts);
    anyhow::ensure!(!starts.is_empty(), "the test episodes have no transitions");
    let mut rows = Vec::new();
    let mut evaluate =
        |name: &str, predict: &dyn Fn(&HeightMap, &scoopnet_world::ScoopDump) -> HeightMap| {
            let mut errors = vec![Vec::with_capacity(starts.len()); k_max];
            for &(e, start, length) in &starts {
                let t = &episodes[e].transitions;
                let mut state = t[start].before.clone();
                for k in 0..length {
                    state = predict(&state, &t[start + k].action);
                    errors[k].push(state.mean_abs_diff_mm(&t[start + k].after));
                }
            }
            for (k, e) in errors.iter().enumerate().filter(|(_, e)| !e.is_empty()) {
                let (mean_mm, std_mm) =
                    (super::stats::mean(e.iter().copied()), super::stats::std(e));
                rows.push(MultiStepRow {
                    model: name.to_string(),
                    steps: k + 1,
                    mean_mm,
                    std_mm,
                    chains: e.len(),
                });
            }
        };
    evaluate("no-change", &|state, _| state.clone());
    let mut loaded = Vec::with_capacity(models.len() + 1);
    for &model in models {
        loaded.push((model.name(), weights.load(model, config, spec.seed)?));
    }
    // The height field on parameters fitted to another world, beside the oracle on its own.
    if let Some(calibrated) = &weights.calibrated {
        loaded.push((
            "calibrated",
            ModelChoice::Oracle.load(calibrated, spec.seed, None)?,
        ));
    }
    for (name, model) in loaded {
        let LoadedModel::Dynamics(dynamics) = model else {
            continue;
        };
        let predict = |state: &HeightMap, action: &scoopnet_world::ScoopDump| {
            dynamics.predict(state, &[*action]).remove(0).next
        };
        evaluate(name, &predict);
        if name == ModelChoice::Oracle.name() {
            let coarse = scoopnet_models::grid::Coarsened::new(
                ORACLE_ON_PLANNING_GRID,
                dynamics.clone(),
                scoopnet_models::nets::NetConfig::cpu().pool,
            );
            evaluate(ORACLE_ON_PLANNING_GRID, &|state, action| {
                coarse.predict(state, &[*action]).remove(0).next
            });
        }
    }
    Ok(rows)
}

/// One run of a task with one model.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TaskRun {
    pub task: String,
    pub model: String,
    pub run: usize,
    pub seed: u64,
    /// **The error**: the region error with spill to the task's goal, mm
    /// (`metrics::region_error_mm`): before the first action, then after each.
    pub error_mm: Vec<f64>,
    /// The region error with spill to the goal as drawn, mm (the same as `error_mm` when the
    /// drawn goal is holdable).
    #[serde(default)]
    pub drawn_error_mm: Vec<f64>,
    /// The whole-tray error with spill, mm, at the same points.
    #[serde(default)]
    pub tray_error_mm: Vec<f64>,
    /// The paper's plain L1 over the tray, mm, at the same points.
    pub l1_mm: Vec<f64>,
    /// Mean |h − g| over the goal's cells, mm, at the same points.
    pub in_goal_mm: Vec<f64>,
    /// Sinkhorn EMD, cm: `(actions done, distance)` every `emd_every` actions.
    pub emd_cm: Vec<(usize, f64)>,
    /// Volume the actions displaced, cumulative, cm³ (after each action).
    pub moved_cm3: Vec<f64>,
    /// Media in the catch tray so far, cm³ (after each action; the simulator's count).
    pub spilled_cm3: Vec<f64>,
    pub planning_s_per_action: f64,
    /// The tray after the last action (for pictures; not serialised).
    #[serde(skip)]
    pub final_state: Option<HeightMap>,
}

/// A task: a named goal (as drawn, its holdable shape, and which one is planned for).
#[derive(Debug, Clone)]
pub struct Task {
    pub name: String,
    pub goal: ResolvedGoal,
    pub models: Vec<ModelChoice>,
}

/// What plans in a task run: one of the registry's models, or the height-field simulator on
/// the calibrated configuration ([`CALIBRATED`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Player {
    Model(ModelChoice),
    Calibrated,
}

impl Player {
    fn name(self) -> &'static str {
        match self {
            Player::Model(m) => m.name(),
            Player::Calibrated => CALIBRATED,
        }
    }
}

/// The names of the models that ran `task` in `runs`, in report order.
pub fn players_of(task: &Task, runs: &[TaskRun]) -> Vec<String> {
    let mut names: Vec<String> = Vec::new();
    for r in runs.iter().filter(|r| r.task == task.name) {
        if !names.contains(&r.model) {
            names.push(r.model.clone());
        }
    }
    names.sort_by_key(|n| model_rank(n));
    names
}

/// Runs every model of every task `spec.runs` times on `spec.workers` threads (each with its
/// own copy of the model), in `spec.world`. Run `r` of every model starts from the same tray
/// (seed `spec.seed + r`). `progress(actions done, actions in all)`.
pub fn run_tasks(
    config: &SimConfig,
    tasks: &[Task],
    weights: &Weights,
    spec: &EvalSpec,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> anyhow::Result<Vec<TaskRun>> {
    spec.cem.validate()?;
    let calibrated = weights.calibrated.is_some().then_some(Player::Calibrated);
    let jobs: Vec<(usize, Player, usize)> = tasks
        .iter()
        .enumerate()
        .flat_map(|(t, task)| {
            let players = task
                .models
                .iter()
                .map(|&m| Player::Model(m))
                .chain(calibrated);
            players.flat_map(move |p| (0..spec.runs).map(move |r| (t, p, r)))
        })
        .collect();
    // The slow nets first, so the workers finish together.
    let mut jobs = jobs;
    jobs.sort_by_key(|&(_, p, _)| match p {
        Player::Model(ModelChoice::ScoopDump) => 0,
        Player::Model(ModelChoice::Value) => 1,
        Player::Model(ModelChoice::Single) => 2,
        Player::Model(ModelChoice::Oracle) | Player::Calibrated => 3,
        _ => 4,
    });
    let total = jobs.len() * spec.actions;
    let done = AtomicUsize::new(0);
    let next = AtomicUsize::new(0);
    let results = Mutex::new(Vec::with_capacity(jobs.len()));
    let first_error = Mutex::new(None);
    std::thread::scope(|scope| {
        for _ in 0..spec.workers.clamp(1, jobs.len().max(1)) {
            scope.spawn(|| {
                loop {
                    let k = next.fetch_add(1, Ordering::Relaxed);
                    let Some(&(t, model, run)) = jobs.get(k) else {
                        break;
                    };
                    if first_error.lock().expect("lock").is_some() {
                        break;
                    }
                    let result = run_one(config, &tasks[t], model, run, weights, spec, &|| {
                        progress(done.fetch_add(1, Ordering::Relaxed) + 1, total)
                    });
                    match result {
                        Ok(r) => results.lock().expect("lock").push(r),
                        Err(e) => {
                            first_error.lock().expect("lock").get_or_insert(e);
                        }
                    }
                }
            });
        }
    });
    if let Some(e) = first_error.into_inner().expect("lock") {
        return Err(e);
    }
    let mut results = results.into_inner().expect("lock");
    results.sort_by(|a, b| {
        (
            tasks.iter().position(|t| t.name == a.task),
            model_rank(&a.model),
            a.run,
        )
            .cmp(&(
                tasks.iter().position(|t| t.name == b.task),
                model_rank(&b.model),
                b.run,
            ))
    });
    Ok(results)
}

/// Report order of a model name (the oracle on the planning grid and the calibrated simulator
/// right after the oracle).
pub fn model_rank(name: &str) -> usize {
    let of = |name: &str| {
        ModelChoice::ALL
            .iter()
            .position(|m| m.name() == name)
            .map_or(usize::MAX, |k| 3 * k)
    };
    match name {
        ORACLE_ON_PLANNING_GRID => of(ModelChoice::Oracle.name()) + 1,
        CALIBRATED => of(ModelChoice::Oracle.name()) + 2,
        _ => of(name),
    }
}

fn run_one(
    config: &SimConfig,
    task: &Task,
    player: Player,
    run: usize,
    weights: &Weights,
    spec: &EvalSpec,
    tick: &dyn Fn(),
) -> anyhow::Result<TaskRun> {
    let seed = spec.seed + run as u64;
    let (model, loaded) = match player {
        Player::Model(model) => (model, weights.load(model, config, seed)),
        Player::Calibrated => {
            let calibrated = weights
                .calibrated
                .as_ref()
                .context("the calibrated model needs its configuration")?;
            let oracle = ModelChoice::Oracle;
            (oracle, oracle.load(calibrated, seed, None))
        }
    };
    let loaded = loaded.with_context(|| format!("{} task, {}", task.name, player.name()))?;
    let request = PlanRequest {
        model,
        weights: None,
        goal: ResolvedGoal {
            name: task.name.clone(),
            ..task.goal.clone()
        },
        cem: spec.cem.clone(),
        actions: spec.actions,
        seed,
        perceived: spec.perceived,
        world: spec.world.clone(),
    };
    let sinkhorn = SinkhornConfig::default();
    let goal = &task.goal.goal().map;
    let mut world = request.fresh_world(config);
    let initial = world.true_state();
    let emd = |state: &HeightMap| sinkhorn_emd_cm(state, goal, &sinkhorn).unwrap_or(f64::NAN);
    let in_goal = |state: &HeightMap| in_goal_error_mm(state, goal).unwrap_or(f64::NAN);
    let mut in_goal_mm = vec![in_goal(&initial)];
    let mut emd_cm = vec![(0, emd(&initial))];
    let mut moved_cm3 = Vec::new();
    let mut previous = initial;
    let mut last = None;
    let mut moved = 0.0;
    let report = run_with(
        config,
        &request,
        &loaded,
        world.as_mut(),
        |step, state, _| {
            moved += volume_moved_cm3(&previous, state);
            moved_cm3.push(moved);
            in_goal_mm.push(in_goal(state));
            let n = step + 1;
            if n % spec.emd_every.max(1) == 0 || n == spec.actions {
                emd_cm.push((n, emd(state)));
            }
            previous = state.clone();
            last = Some(state.clone());
            tick();
        },
    )?;
    Ok(TaskRun {
        task: task.name.clone(),
        model: player.name().to_string(),
        run,
        seed,
        error_mm: report.region_error_mm,
        drawn_error_mm: report.drawn_region_error_mm,
        tray_error_mm: report.tray_errors_mm,
        l1_mm: report.tray_l1_mm,
        in_goal_mm,
        emd_cm,
        moved_cm3,
        spilled_cm3: report.spilled_cm3[1..].to_vec(),
        planning_s_per_action: report.mean_planning_s_per_action,
        final_state: last,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conserve_volume_wraps_the_dynamics_nets_and_nothing_else() {
        let config = SimConfig::default();
        let state = scoopnet_world::Simulator::new(config.clone(), 4).height_map();
        let bounds = scoopnet_world::ActionBounds::for_config(&config);
        let mut rng = scoopnet_world::SimRng::seed_from_u64(6);
        let actions: Vec<_> = (0..16).map(|_| bounds.sample(&mut rng)).collect();
        // The largest change in the tray's volume over the candidates, cm³.
        let drift = |weights: &Weights, model: ModelChoice| {
            let LoadedModel::Dynamics(d) = weights.load(model, &config, 1).unwrap() else {
                panic!("{model:?} is a dynamics model")
            };
            d.predict(&state, &actions)
                .iter()
                .map(|p| (p.next.volume_cm3() - state.volume_cm3()).abs())
                .fold(0.0, f64::max)
        };
        let kept = Weights {
            conserve_volume: true,
            within_reach: false,
            ..Weights::default()
        };
        // The shipped single-net changes the volume; kept, it does not.
        assert!(drift(&Weights::default(), ModelChoice::Single) > 1.0);
        assert!(drift(&kept, ModelChoice::Single) < 0.05);
        assert!(drift(&kept, ModelChoice::ScoopDump) < 0.05);
        // The oracle's volume changes are the simulator's spill: left as they are.
        let oracle = |w: &Weights| {
            let LoadedModel::Dynamics(d) = w.load(ModelChoice::Oracle, &config, 1).unwrap() else {
                panic!("the oracle is a dynamics model")
            };
            d.predict(&state, &actions)
        };
        assert_eq!(oracle(&kept), oracle(&Weights::default()));
    }

    #[test]
    fn within_reach_keeps_the_dynamics_nets_changes_where_the_spoon_goes() {
        let config = SimConfig::default();
        let state = scoopnet_world::Simulator::new(config.clone(), 4).height_map();
        let bounds = scoopnet_world::ActionBounds::for_config(&config);
        let mut rng = scoopnet_world::SimRng::seed_from_u64(7);
        let actions: Vec<_> = (0..16).map(|_| bounds.sample(&mut rng)).collect();
        let reach = scoopnet_models::Reach::for_config(&config);
        // The volume moved out of reach over the candidates, cm³.
        let outside = |weights: &Weights, model: ModelChoice| {
            let LoadedModel::Dynamics(d) = weights.load(model, &config, 1).unwrap() else {
                panic!("{model:?} is a dynamics model")
            };
            d.predict(&state, &actions)
                .iter()
                .zip(&actions)
                .map(|(p, a)| reach.moved_outside_cm3(&state, a, &p.next))
                .sum::<f64>()
        };
        let within = Weights {
            within_reach: true,
            ..Weights::default()
        };
        assert!(outside(&Weights::default(), ModelChoice::ScoopDump) > 1.0);
        assert_eq!(outside(&within, ModelChoice::ScoopDump), 0.0);
        assert_eq!(outside(&within, ModelChoice::Single), 0.0);
        // The heuristic is no net: left as it is.
        assert!(outside(&within, ModelChoice::Heuristic) > 1.0);
    }

    #[test]
    fn every_model_of_a_task_starts_from_the_same_tray_and_metrics_line_up() {
        let config = SimConfig::default();
        let goal = scoopnet_goals::pile_task(&config);
        let spec = EvalSpec {
            runs: 2,
            actions: 3,
            cem: CemConfig::with_candidates(16),
            emd_every: 2,
            workers: 2,
            ..EvalSpec::default()
        };
        let task = Task {
            name: "pile".into(),
            goal,
            models: vec![
                ModelChoice::Heuristic,
                ModelChoice::Random,
                ModelChoice::Oracle,
            ],
        };
        let runs = run_tasks(&config, &[task], &Weights::default(), &spec, &|_, _| {}).unwrap();
        assert_eq!(runs.len(), 6);
        let order: Vec<_> = runs.iter().map(|r| (r.model.as_str(), r.run)).collect();
        assert_eq!(order[0], ("heuristic", 0));
        assert_eq!(order[5], ("random", 1));
        for r in &runs {
            assert_eq!(
                (r.l1_mm.len(), r.error_mm.len(), r.spilled_cm3.len()),
                (4, 4, 3)
            );
            assert_eq!((r.tray_error_mm.len(), r.drawn_error_mm.len()), (4, 4));
            for (k, (e, l1)) in r.tray_error_mm.iter().zip(&r.l1_mm).enumerate() {
                let spilled = if k == 0 { 0.0 } else { r.spilled_cm3[k - 1] };
                // 3,072 cells of 1 cm²: 0.1 cm³ per mm each.
                assert!(
                    (e - l1 - spilled / 307.2).abs() < 1e-9,
                    "{e} = {l1} + {spilled} / 307.2"
                );
            }
            // The region (the empty half) starts at the pile's mean height: 1,000 cm³ over
            // 1,488 cells.
            assert!(
                (r.error_mm[0] - 1000.0 / 148.8).abs() < 0.05,
                "{}",
                r.error_mm[0]
            );
            assert_eq!(r.in_goal_mm.len(), 4);
            assert_eq!(r.moved_cm3.len(), 3);
            assert_eq!(r.emd_cm.iter().map(|e| e.0).collect::<Vec<_>>(), [0, 2, 3]);
            assert!(r.moved_cm3.windows(2).all(|w| w[1] >= w[0]));
            assert!(r.emd_cm.iter().all(|e| e.1.is_finite() && e.1 > 0.0));
            let same_start = runs.iter().find(|o| o.run == r.run).unwrap();
            assert_eq!(r.l1_mm[0], same_start.l1_mm[0]);
        }
        assert_ne!(runs[0].l1_mm, runs[1].l1_mm, "runs differ in their seeds");
    }

    /// An evaluation of a model beside the heuristic, without the oracle, still says how the
    /// model compares with the heuristic (paired by run), and names no oracle.
    #[test]
    fn the_report_compares_with_the_heuristic_when_no_oracle_ran() {
        use super::super::report::{EvalResults, report_md, summarise};
        let config = SimConfig::default();
        let spec = EvalSpec {
            runs: 2,
            actions: 2,
            cem: CemConfig::with_candidates(16),
            emd_every: 2,
            workers: 2,
            ..EvalSpec::default()
        };
        let tasks = [Task {
            name: "pile".into(),
            goal: scoopnet_goals::pile_task(&config),
            models: vec![ModelChoice::Heuristic, ModelChoice::Random],
        }];
        let runs = run_tasks(&config, &tasks, &Weights::default(), &spec, &|_, _| {}).unwrap();
        let results = EvalResults {
            spec,
            multistep: Vec::new(),
            summaries: summarise(&tasks, &runs),
            runs,
            seconds: 1.0,
        };
        let md = report_md(&tasks, &results);
        let verdict = md
            .lines()
            .find(|l| l.starts_with("- random "))
            .unwrap_or_else(|| panic!("no verdict line for random in\n{md}"));
        assert!(
            verdict.contains(" the heuristic (") && verdict.contains("p = "),
            "{verdict}"
        );
        assert!(!md.contains("from the oracle"), "{md}");
        assert!(md.contains("Final error, best first: "), "{md}");
    }

    /// `--true-state` hands the planner the simulator's height-map: the same start, other
    /// plans (perception's noise is gone from what CEM scores).
    #[test]
    fn planning_on_the_true_state_changes_the_plans_not_the_start() {
        let config = SimConfig::default();
        let goal = scoopnet_goals::pile_task(&config);
        let task = Task {
            name: "pile".into(),
            goal,
            models: vec![ModelChoice::Heuristic],
        };
        let run = |perceived| {
            let spec = EvalSpec {
                runs: 1,
                actions: 2,
                cem: CemConfig::with_candidates(16),
                emd_every: 2,
                workers: 1,
                perceived,
                ..EvalSpec::default()
            };
            run_tasks(
                &config,
                std::slice::from_ref(&task),
                &Weights::default(),
                &spec,
                &|_, _| {},
            )
            .unwrap()
            .remove(0)
        };
        let (seen, true_state) = (run(true), run(false));
        assert_eq!(seen.l1_mm[0], true_state.l1_mm[0]);
        assert_ne!(seen.l1_mm[1..], true_state.l1_mm[1..]);
    }

    /// `--calibrated` adds the height field on those parameters to the multi-step test.
    #[test]
    fn the_multistep_test_scores_a_calibrated_height_field_beside_the_oracle() {
        let config = SimConfig::default();
        let mut simulator = scoopnet_world::Simulator::new(config.clone(), 5);
        let mut rng = scoopnet_world::SimRng::seed_from_u64(5);
        let transitions = (0..4)
            .map(|index| {
                let before = simulator.height_map();
                let action = simulator.bounds().sample(&mut rng);
                simulator.step(&action).unwrap();
                scoopnet_recording::DatasetTransition {
                    before,
                    action,
                    after_scoop: None,
                    after: simulator.height_map(),
                    goal: None,
                    index,
                }
            })
            .collect();
        let episode = Episode {
            source: "memory".into(),
            cell: scoopnet_world::CellId(1),
            episode: 0,
            initial: None,
            transitions,
        };
        let spec = EvalSpec {
            multistep_steps: 3,
            ..EvalSpec::default()
        };
        let rows_of = |weights: &Weights| {
            multistep(&config, &[&episode], &[ModelChoice::Oracle], weights, &spec).unwrap()
        };
        let plain = rows_of(&Weights::default());
        assert!(plain.iter().all(|r| r.model != "calibrated"), "{plain:?}");
        let weights = Weights {
            calibrated: Some(config.clone()),
            conserve_volume: false,
            within_reach: false,
            ..Weights::default()
        };
        let rows = rows_of(&weights);
        let of = |name: &str| -> Vec<(usize, f64)> {
            rows.iter()
                .filter(|r| r.model == name)
                .map(|r| (r.steps, r.mean_mm))
                .collect()
        };
        // The same simulator on the same parameters predicts what the oracle predicts.
        assert_eq!(of("calibrated").len(), 3, "{rows:?}");
        assert_eq!(of("calibrated"), of("oracle"));
        // Seen through the 2 cm grid the oracle loses detail, and stays ahead of no change.
        let coarse = of(ORACLE_ON_PLANNING_GRID);
        assert_eq!(coarse.len(), 3, "{rows:?}");
        for ((k, fine), (_, coarse)) in of("oracle").into_iter().zip(coarse) {
            assert!(coarse > fine, "step {k}: 2 cm {coarse} vs 1 cm {fine}");
            assert!(coarse < of("no-change")[k - 1].1, "step {k}: {coarse}");
        }
    }

    /// The same evaluation in the particle world, with a calibrated simulator beside the
    /// oracle: every run starts from the same bed of grains, and the metrics are the
    /// particle world's true state.
    #[test]
    fn the_tasks_run_in_the_particle_world_with_a_calibrated_model() {
        let config = SimConfig::default();
        let task_goal = scoopnet_goals::pile_task(&config);
        let goal = task_goal.goal().map.clone();
        let spec = EvalSpec {
            runs: 1,
            actions: 2,
            cem: CemConfig::with_candidates(16),
            emd_every: 1,
            workers: 2,
            world: WorldChoice::Particles(scoopnet_particles::ParticleConfig::default()),
            ..EvalSpec::default()
        };
        let mut calibrated = config.clone();
        calibrated.spoon.capacity_cm3 = 80.0;
        let weights = Weights {
            calibrated: Some(calibrated),
            conserve_volume: false,
            within_reach: false,
            ..Weights::default()
        };
        let task = Task {
            name: "pile".into(),
            goal: task_goal,
            models: vec![ModelChoice::Heuristic],
        };
        let runs = run_tasks(
            &config,
            std::slice::from_ref(&task),
            &weights,
            &spec,
            &|_, _| {},
        )
        .unwrap();
        let names: Vec<&str> = runs.iter().map(|r| r.model.as_str()).collect();
        assert_eq!(names, ["heuristic", CALIBRATED]);
        assert_eq!(players_of(&task, &runs), ["heuristic", CALIBRATED]);
        let start = scoopnet_particles::ParticleSim::new(
            config.clone(),
            scoopnet_particles::ParticleConfig::default(),
            scoopnet_world::SimRng::seed_from_u64(spec.seed).next_u64(),
        )
        .height_map();
        for r in &runs {
            assert_eq!(r.error_mm.len(), 3);
            assert_eq!(
                r.l1_mm[0],
                start.mean_abs_diff_mm(&goal),
                "the grains' start"
            );
            assert!(r.moved_cm3[1] > 0.0, "{} moved grains", r.model);
            let last = r.final_state.as_ref().unwrap();
            assert!((last.mean_abs_diff_mm(&goal) - r.l1_mm[2]).abs() < 1e-9);
        }
    }
}
