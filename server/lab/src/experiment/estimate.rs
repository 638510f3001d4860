//! `scoopnet experiment --dry-run`: each stage's estimated time on this machine and its
//! training device, extrapolated from short measurements of the stage's own work. Nothing is
//! written but a temporary folder, removed afterwards.
//!
//! What is measured, and how it is scaled:
//! - collection: a few actions of the real collection path (simulator, rendered depth,
//!   perception, CEM with the phase's model, the MCAP recorder) on one cell; × actions ÷ the
//!   cells that run at once (at most one per core);
//! - training: Adam steps of each net at the profile's size and batch on the training device;
//!   × steps (the three final nets share the device, so their times add up);
//! - evaluation: one CEM search per model at the evaluation's settings, × models × runs ×
//!   actions ÷ parallel runs; the multi-step test from single predictions. Data loading,
//!   checkpoints, plots and the EMD are left out (seconds to minutes).

use std::time::Instant;

use scoopnet_models::nets::{
    self, NetConfig, NetDynamics, NetKind, NetValue, ScoopDumpNet, SingleNet, ValueNetConfig,
};
use scoopnet_models::{Dynamics, Heuristic, Oracle, Value};
use scoopnet_planner::{ActionSpace, ModelChoice, Scorer, plan};
use scoopnet_world::{HeightMap, SimConfig, SimRng, Simulator};
use serde::Serialize;

use super::{Profile, ProfileName, collect_phase, g_models, pile_models};

/// One stage's estimate.
#[derive(Debug, Clone, Serialize)]
pub struct StageEstimate {
    pub stage: String,
    /// The work, in words: "10,500 actions × 0.41 s ÷ 2 at once".
    pub work: String,
    pub seconds: f64,
}

/// `experiment --dry-run`'s answer.
#[derive(Debug, Clone, Serialize)]
pub struct Estimate {
    pub profile: ProfileName,
    pub training_device: String,
    pub planning: String,
    pub cores: usize,
    pub stages: Vec<StageEstimate>,
    pub total_seconds: f64,
}

/// Measures and extrapolates (about a minute for the paper profile on this 2-core machine).
/// `progress` hears what is being measured.
pub fn estimate(
    config: &SimConfig,
    profile: &Profile,
    seed: u64,
    mut progress: impl FnMut(&str),
) -> anyhow::Result<Estimate> {
    let cores = scoopnet_planner::cores();
    let (training, training_name) = nets::training_engine();
    let state = Simulator::new(config.clone(), seed).height_map();
    let mut stages = Vec::new();
    let (phase1_actions, phase2_actions) = profile.actions();
    let at_once = (profile.cells as usize).clamp(1, cores) as f64;

    // Collection: both phases' real path on one cell, a few actions each.
    let scratch = std::env::temp_dir().join(format!("scoopnet-dry-run-{}", std::process::id()));
    let small = Profile {
        cells: 1,
        actions_per_episode: 3,
        ..profile.clone()
    };
    let net = &profile.phase1_train.net;
    let phase1_net = NetDynamics::scoop_dump(
        ScoopDumpNet::new(net, &nets::planning_device()),
        net,
        nets::planning_engine(),
    );
    let heuristic = Heuristic::new(config);
    let phase2_goals = match &profile.phase2_goals {
        Some(mix) => scoopnet_cells::CollectGoals::Operator(mix.clone()),
        None => scoopnet_cells::CollectGoals::PaperPiles,
    };
    let phases: [(&str, &dyn Dynamics, u64, f64, _, _); 2] = [
        (
            "collect phase 1 (heuristic)",
            &heuristic,
            phase1_actions,
            profile.phase1_explore,
            &profile.collect_cem,
            scoopnet_cells::CollectGoals::PaperPiles,
        ),
        (
            "collect phase 2 (scoop & dump-net)",
            &phase1_net,
            phase2_actions,
            profile.phase2_explore,
            &profile.phase2_cem,
            phase2_goals,
        ),
    ];
    for (k, (stage, model, actions, explore, cem, goals)) in phases.into_iter().enumerate() {
        progress(stage);
        let started = Instant::now();
        let out = scratch.join(format!("phase{k}"));
        let measured = collect_phase(
            config,
            &small,
            super::Phase {
                groups: 1,
                seed,
                out: &out,
                cem,
                goals,
                explore,
                stage,
            },
            &[model],
            &|_, _, _| {},
        );
        let elapsed = started.elapsed().as_secs_f64();
        let _ = std::fs::remove_dir_all(&scratch);
        let per_action = elapsed / measured?.max(1) as f64;
        stages.push(StageEstimate {
            stage: stage.to_string(),
            work: format!(
                "{} actions × {per_action:.2} s ÷ {at_once} cells at once",
                thousands(actions)
            ),
            seconds: actions as f64 * per_action / at_once,
        });
    }

    // Training: each net's step at the profile's size and batch on the training engine.
    let grid = |net: &NetConfig| {
        let pool = net.pool.max(1);
        [state.height().div_ceil(pool), state.width().div_ceil(pool)]
    };
    let mut step_s = |kind: NetKind, net: &NetConfig, batch: usize| {
        progress(&format!("a {kind:?} training step on {training_name}"));
        nets::bench::train_steps_s(kind, net, grid(net), batch, 2, &training) / 2.0
    };
    let p1 = &profile.phase1_train;
    let p1_steps = p1.pretrain_steps + p1.train_steps;
    let sd1 = step_s(NetKind::ScoopDump, &p1.net, p1.batch);
    stages.push(StageEstimate {
        stage: "train phase-1 scoop & dump-net".into(),
        work: format!("{} steps × {sd1:.3} s", thousands(p1_steps as u64)),
        seconds: p1_steps as f64 * sd1,
    });
    let f = &profile.final_train;
    let f_steps = f.pretrain_steps + f.train_steps;
    let sd = if f.net == p1.net && f.batch == p1.batch {
        sd1
    } else {
        step_s(NetKind::ScoopDump, &f.net, f.batch)
    };
    let single = step_s(NetKind::Single, &f.net, f.batch);
    let value = step_s(NetKind::Value, &f.net, f.batch);
    let sd_steps = profile.final_scoop_dump_steps;
    stages.push(StageEstimate {
        stage: "train final nets".into(),
        work: format!(
            "scoop & dump {} × {sd:.3} s + single {} × {single:.3} s + value {} × {value:.3} s \
             (sharing the device)",
            thousands(sd_steps as u64),
            thousands(f_steps as u64),
            thousands(f_steps as u64)
        ),
        seconds: sd_steps as f64 * sd + f_steps as f64 * (single + value),
    });

    // Evaluation: one CEM search per model at the evaluation's settings.
    let spec = &profile.eval;
    let space = ActionSpace::for_config(config);
    let bounds = space.bounds;
    let goal = scoopnet_goals::pile_task_goal(config);
    let models = EvalModels::new(config, &f.net, &state, seed);
    let mut rng = SimRng::seed_from_u64(seed);
    let mut cem_s = |choice: ModelChoice| -> anyhow::Result<f64> {
        progress(&format!("a CEM search with {}", choice.name()));
        let started = Instant::now();
        match models.scorer(choice) {
            Some(scorer) => {
                plan(&state, &goal, scorer, &space, &spec.cem, &mut rng)?;
            }
            None => drop(bounds.sample(&mut rng)),
        }
        Ok(started.elapsed().as_secs_f64())
    };
    let mut searches = 0.0;
    let mut parts = Vec::new();
    let mut per_model = std::collections::BTreeMap::new();
    for model in pile_models().into_iter().chain(g_models()) {
        let s = match per_model.get(&model.name()) {
            Some(&s) => s,
            None => {
                let s = cem_s(model)?;
                per_model.insert(model.name(), s);
                s
            }
        };
        searches += s * (spec.runs * spec.actions) as f64;
    }
    for (name, s) in &per_model {
        parts.push(format!("{name} {s:.2} s"));
    }
    let parallel = spec.workers.clamp(1, cores) as f64;
    let tasks_s = searches / parallel;
    stages.push(StageEstimate {
        stage: "evaluate: pile and G tasks".into(),
        work: format!(
            "{} × {} per model and task, a CEM search each ({}; {} candidates × {} iterations) \
             ÷ {parallel} at once",
            plural(spec.runs, "run"),
            plural(spec.actions, "action"),
            parts.join(", "),
            spec.cem.candidates,
            spec.cem.iterations
        ),
        seconds: tasks_s,
    });
    let predictions = (spec.multistep_starts * spec.multistep_steps) as f64;
    let action = bounds.sample(&mut rng);
    let mut one = 0.0;
    for model in [
        ModelChoice::Heuristic,
        ModelChoice::Single,
        ModelChoice::ScoopDump,
        ModelChoice::Oracle,
    ] {
        if let Some(m) = models.dynamics(model) {
            let started = Instant::now();
            drop(m.predict(&state, &[action]));
            one += started.elapsed().as_secs_f64();
        }
    }
    stages.push(StageEstimate {
        stage: "evaluate: multi-step test".into(),
        work: format!(
            "{} chains × {} steps, one prediction per step of 4 models ({one:.3} s)",
            thousands(spec.multistep_starts as u64),
            spec.multistep_steps
        ),
        seconds: predictions * one,
    });
    // Selection by planning: every validation of every net plans the check's episodes
    // (a search of N × I over each action, at about the evaluation's cost per candidate).
    let check = &f.planning;
    let checks_s = if check.enabled() {
        let evaluations = (spec.cem.candidates * spec.cem.iterations).max(1) as f64;
        let per_candidate =
            |m: ModelChoice| per_model.get(m.name()).copied().unwrap_or(0.0) / evaluations;
        let per_check = |m: ModelChoice| {
            (check.episodes * check.actions * check.candidates * check.iterations) as f64
                * per_candidate(m)
        };
        let validations = |steps: usize| (steps / f.checkpoint_every.max(1)) as f64;
        let s = validations(p1.train_steps) * per_check(ModelChoice::ScoopDump)
            + validations(sd_steps) * per_check(ModelChoice::ScoopDump)
            + validations(f.train_steps)
                * (per_check(ModelChoice::Single) + per_check(ModelChoice::Value));
        stages.push(StageEstimate {
            stage: "selection by planning (inside training)".into(),
            work: format!(
                "a check of {} × {} actions ({} candidates × {} iterations) at every validation",
                plural(check.episodes, "episode"),
                check.actions,
                check.candidates,
                check.iterations
            ),
            seconds: s,
        });
        s
    } else {
        0.0
    };
    let extra_seeds = profile.train_seeds.saturating_sub(1);
    if extra_seeds > 0 {
        let per_seed = p1_steps as f64 * sd1
            + sd_steps as f64 * sd
            + f_steps as f64 * (single + value)
            + checks_s;
        let nets_tasks: f64 = [
            ModelChoice::ScoopDump,
            ModelChoice::Single,
            ModelChoice::Value,
        ]
        .iter()
        .map(|m| {
            let tasks =
                usize::from(pile_models().contains(m)) + usize::from(g_models().contains(m));
            per_model.get(m.name()).copied().unwrap_or(0.0)
                * (tasks * spec.runs * spec.actions) as f64
        })
        .sum::<f64>()
            / parallel;
        stages.push(StageEstimate {
            stage: "seed study".into(),
            work: format!(
                "{} more: scoop & dump {} + {} steps, single and value {} steps each, their \
                 pile and G tasks and multi-step test",
                plural(extra_seeds as usize, "seed"),
                thousands(p1_steps as u64),
                thousands(sd_steps as u64),
                thousands(f_steps as u64)
            ),
            seconds: f64::from(extra_seeds) * (per_seed + nets_tasks + predictions * one / 2.0),
        });
    }
    let total_seconds = stages.iter().map(|s| s.seconds).sum();
    Ok(Estimate {
        profile: profile.name,
        training_device: training_name.to_string(),
        planning: "fused CPU engine".into(),
        cores,
        stages,
        total_seconds,
    })
}

/// The evaluation's models at the final nets' size, untrained (time does not depend on the
/// weights).
struct EvalModels {
    heuristic: Heuristic,
    oracle: Oracle,
    single: NetDynamics,
    scoop_dump: NetDynamics,
    value: NetValue,
}

impl EvalModels {
    fn new(config: &SimConfig, net: &NetConfig, state: &HeightMap, seed: u64) -> Self {
        let device = nets::planning_device();
        let value_config =
            ValueNetConfig::for_state_grid(net.clone(), state.width(), state.height());
        Self {
            heuristic: Heuristic::new(config),
            oracle: Oracle::new(config.clone(), seed),
            single: NetDynamics::single(SingleNet::new(net, &device), net, nets::planning_engine()),
            scoop_dump: NetDynamics::scoop_dump(
                ScoopDumpNet::new(net, &device),
                net,
                nets::planning_engine(),
            ),
            value: NetValue::new(
                value_config.init(&device),
                &value_config,
                nets::planning_engine(),
            ),
        }
    }

    fn dynamics(&self, choice: ModelChoice) -> Option<&dyn Dynamics> {
        Some(match choice {
            ModelChoice::Heuristic => &self.heuristic,
            ModelChoice::Oracle => &self.oracle,
            ModelChoice::Single => &self.single,
            ModelChoice::ScoopDump => &self.scoop_dump,
            ModelChoice::Value | ModelChoice::Random => return None,
        })
    }

    fn scorer(&self, choice: ModelChoice) -> Option<Scorer<'_>> {
        match choice {
            ModelChoice::Value => Some(Scorer::Value(&self.value as &dyn Value)),
            other => self.dynamics(other).map(Scorer::Dynamics),
        }
    }
}

/// `1, "run"` → `1 run`; `3, "run"` → `3 runs`.
fn plural(n: usize, noun: &str) -> String {
    if n == 1 {
        format!("1 {noun}")
    } else {
        format!("{} {noun}s", thousands(n as u64))
    }
}

/// `10500` → `10,500`.
fn thousands(n: u64) -> String {
    let digits = n.to_string();
    let mut out = String::new();
    for (k, c) in digits.chars().enumerate() {
        if k > 0 && (digits.len() - k).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

impl Estimate {
    /// A Markdown table, stage by stage, and the total.
    pub fn table(&self) -> String {
        let mut out = format!(
            "Profile {:?}: training on {}, planning on the {}, {} cores\n\n\
             | stage | work | estimate |\n| --- | --- | --- |\n",
            self.profile, self.training_device, self.planning, self.cores
        );
        for s in &self.stages {
            out.push_str(&format!(
                "| {} | {} | {} |\n",
                s.stage,
                s.work,
                duration(s.seconds)
            ));
        }
        out.push_str(&format!(
            "| **total** | | **{}** |\n",
            duration(self.total_seconds)
        ));
        out
    }
}

/// `5400.0` → `1 h 30 min`.
pub fn duration(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match s {
        0..60 => format!("{s} s"),
        60..3600 => format!("{} min {} s", s / 60, s % 60),
        _ => format!("{} h {} min", s / 3600, (s % 3600) / 60),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_and_durations_read_as_a_person_writes_them() {
        assert_eq!(thousands(10_500), "10,500");
        assert_eq!(thousands(999), "999");
        assert_eq!(thousands(1_000_000), "1,000,000");
        assert_eq!(duration(42.4), "42 s");
        assert_eq!(duration(5_400.0), "1 h 30 min");
        assert_eq!(duration(61.0), "1 min 1 s");
        assert_eq!(plural(1, "run"), "1 run");
        assert_eq!(plural(1_000, "chain"), "1,000 chains");
    }
}
