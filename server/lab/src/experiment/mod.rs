//! `scoopnet experiment`: the paper's §5–6 end to end on simulated cells, and
//! `scoopnet eval`, its evaluation alone.
//!
//! Stages (each resumable: rerun the same command after an interruption):
//! 1. collect phase 1: CEM over the heuristic on the cells (`data/phase1`);
//! 2. train the phase-1 scoop & dump-net on it (`nets/phase1-scoop-dump`);
//! 3. collect phase 2: CEM over that net (`data/phase2`);
//! 4. train the final single-, scoop & dump- and value-nets on both phases, in parallel
//!    (`nets/{single,scoop-dump,value}`);
//! 5. evaluate (`eval/`: CSV, JSON, SVG plots like the paper's Figure 5, `report.md`).
//!
//! A resumed run skips the work that is done (recordings, trained nets, an `eval/eval.json`
//! made with the same evaluation settings) and adds its time to the stage times that
//! `experiment.json` kept from the earlier runs, so that the log says what the work took, not
//! what the last invocation took.
//!
//! `estimate` (`--dry-run`) predicts each stage's time on this machine before a run.

pub mod estimate;
pub mod eval;
pub mod heldout;
pub mod plot;
pub mod profile;
pub mod report;
pub mod seeds;
mod stats;
pub mod training;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use scoopnet_goals::{g_task, pile_task};
use scoopnet_models::nets::NetKind;
use scoopnet_recording::Dataset;
use scoopnet_world::SimConfig;
use serde::{Deserialize, Serialize};

pub use eval::{EvalSpec, MultiStepRow, Task, TaskRun, Weights};
pub use profile::{Profile, ProfileName};
pub use report::EvalResults;

use crate::train::TrainConfig;
use scoopnet_planner::ModelChoice;

/// Progress reporting for the long stages: `(stage, done, total)`.
pub type Progress<'a> = &'a (dyn Fn(&str, u64, u64) + Sync);

/// The models each task compares (the paper's Figure 5).
pub fn pile_models() -> Vec<ModelChoice> {
    ModelChoice::ALL.to_vec()
}

/// The G task drops the value-net, as in the paper.
pub fn g_models() -> Vec<ModelChoice> {
    ModelChoice::ALL
        .into_iter()
        .filter(|m| *m != ModelChoice::Value)
        .collect()
}

/// The two tasks of the paper on this tray: the paper's pile and G on the empty half, judged
/// there (the rest of the media levelled over the source half, for the whole-tray error); the
/// G is planned for as its holdable shape, the drawn G's floor beside it.
pub fn paper_tasks(config: &SimConfig) -> anyhow::Result<Vec<Task>> {
    Ok(vec![
        Task {
            name: "pile".into(),
            goal: pile_task(config),
            models: pile_models(),
        },
        Task {
            name: "G".into(),
            goal: g_task(config)?,
            models: g_models(),
        },
    ])
}

/// Evaluates the models and writes `out/`: `multistep.csv`, `tasks.csv`, `eval.json`,
/// `fig5a-multistep.svg`, `fig5-<task>.svg`, `goal-<task>.png`, `final-<task>-<model>.png`
/// and `report.md`. `test_episodes` feed the multi-step test (skipped when empty).
pub fn evaluate(
    config: &SimConfig,
    tasks: &[Task],
    test_episodes: &[&scoopnet_recording::Episode],
    weights: &Weights,
    spec: &EvalSpec,
    out: &Path,
    progress: Progress<'_>,
) -> anyhow::Result<EvalResults> {
    let started = Instant::now();
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let multistep = if test_episodes.is_empty() {
        Vec::new()
    } else {
        progress("multi-step test", 0, 1);
        let models = [
            ModelChoice::Heuristic,
            ModelChoice::Single,
            ModelChoice::ScoopDump,
            ModelChoice::Oracle,
        ];
        let rows = eval::multistep(config, test_episodes, &models, weights, spec)?;
        progress("multi-step test", 1, 1);
        rows
    };
    let runs = eval::run_tasks(config, tasks, weights, spec, &|done, total| {
        progress("tasks", done as u64, total as u64)
    })?;
    let summaries = report::summarise(tasks, &runs);
    let results = EvalResults {
        spec: spec.clone(),
        multistep,
        runs,
        summaries,
        seconds: started.elapsed().as_secs_f64(),
    };
    report::write_all(tasks, &results, out)?;
    Ok(results)
}

/// Stage timings and sizes, for provenance.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ExperimentLog {
    pub profile: Option<ProfileName>,
    pub seed: u64,
    pub phase1_actions: u64,
    pub phase2_actions: u64,
    pub stage_seconds: Vec<(String, f64)>,
    pub final_validation_loss: Vec<(String, Option<f32>)>,
    /// Training steps each final net got in all ([`Profile::step_budgets`]).
    #[serde(default)]
    pub train_steps: Vec<(String, usize)>,
    /// Each training run: the steps it ran, where its best validation loss was (the weights
    /// it kept), and whether it stopped early.
    #[serde(default)]
    pub training: Vec<TrainedNet>,
}

impl ExperimentLog {
    /// The log an earlier run of the same profile and seed left in `path`, if any.
    fn earlier(path: &Path, profile: ProfileName, seed: u64) -> Option<Self> {
        let text = std::fs::read_to_string(path).ok()?;
        match serde_json::from_str::<Self>(&text) {
            Ok(log) if log.profile == Some(profile) && log.seed == seed => Some(log),
            Ok(_) => None,
            Err(e) => {
                tracing::warn!(path = %path.display(), "ignoring an unreadable earlier log: {e}");
                None
            }
        }
    }

    /// This log with the earlier runs' time added to each stage and each training (a
    /// resumed stage's time is the sum over the runs that worked on it).
    fn with_time_of(&self, earlier: Option<&Self>) -> Self {
        let mut merged = self.clone();
        let Some(earlier) = earlier else {
            return merged;
        };
        for (name, seconds) in &mut merged.stage_seconds {
            if let Some((_, before)) = earlier.stage_seconds.iter().find(|s| &s.0 == name) {
                *seconds += before;
            }
        }
        for net in &mut merged.training {
            if let Some(before) = earlier.training.iter().find(|n| n.net == net.net) {
                net.seconds += before.seconds;
            }
        }
        merged
    }
}

/// One training run of an experiment, for provenance.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainedNet {
    pub net: String,
    pub steps: usize,
    pub steps_run: usize,
    pub best_step: Option<usize>,
    pub validation_loss: Option<f32>,
    pub stopped_early: bool,
    pub seconds: f64,
}

impl TrainedNet {
    fn new(net: &str, r: &crate::train::TrainReport) -> Self {
        Self {
            net: net.to_owned(),
            steps: r.steps,
            steps_run: r.steps_run,
            best_step: r.best.map(|b| b.step),
            validation_loss: r.final_validation_loss,
            stopped_early: r.stopped_early,
            seconds: r.seconds,
        }
    }
}

/// MCAP files under each path (a file is taken as it is), sorted.
pub fn mcap_files(paths: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack: Vec<PathBuf> = paths.to_vec();
    while let Some(p) = stack.pop() {
        if p.is_dir() {
            for entry in
                std::fs::read_dir(&p).with_context(|| format!("reading {}", p.display()))?
            {
                stack.push(entry?.path());
            }
        } else if p.extension().is_some_and(|e| e == "mcap") || paths.contains(&p) {
            out.push(p);
        }
    }
    out.sort();
    Ok(out)
}

/// One collection phase's settings.
struct Phase<'a> {
    groups: u32,
    seed: u64,
    out: &'a Path,
    cem: &'a scoopnet_planner::CemConfig,
    goals: scoopnet_cells::CollectGoals,
    explore: f64,
    stage: &'a str,
}

fn collect_phase(
    config: &SimConfig,
    profile: &Profile,
    phase: Phase<'_>,
    models: &[&dyn scoopnet_models::Dynamics],
    progress: Progress<'_>,
) -> anyhow::Result<u64> {
    let Phase {
        groups,
        seed,
        out,
        cem,
        goals,
        explore,
        stage,
    } = phase;
    let spec = scoopnet_cells::CollectSpec {
        cells: profile.cells,
        groups_per_cell: groups,
        actions_per_episode: profile.actions_per_episode,
        seed,
        out_dir: out.to_owned(),
        cem: cem.clone(),
        explore,
        goals,
        session: scoopnet_cells::SessionOptions {
            live_frames_per_action: profile.live_frames,
            epoch_ns: 1_765_584_000_000_000_000,
            ..Default::default()
        },
        recorder: Default::default(),
    };
    let total = spec.total_actions();
    let report = scoopnet_cells::collect(config, &spec, models, &|n| progress(stage, n, total))?;
    tracing::info!(stage, proposers = ?report.proposers, "collected");
    Ok(report.actions + u64::from(report.episodes_kept) * u64::from(profile.actions_per_episode))
}

fn train_net(
    config: &SimConfig,
    kind: NetKind,
    train: &TrainConfig,
    data: &[PathBuf],
    out: &Path,
    stage: &str,
    progress: Progress<'_>,
) -> anyhow::Result<crate::train::TrainReport> {
    crate::train::train(config, kind, train, data, out, |done, total, _| {
        progress(stage, done as u64, total as u64)
    })
}

/// Runs the whole experiment into `out`. Returns the evaluation and the stage log.
pub fn run(
    config: &SimConfig,
    profile: &Profile,
    seed: u64,
    out: &Path,
    progress: Progress<'_>,
) -> anyhow::Result<(EvalResults, ExperimentLog)> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(out.join("profile.toml"), toml::to_string(profile)?)?;
    let log_path = out.join("experiment.json");
    let earlier = ExperimentLog::earlier(&log_path, profile.name, seed);
    let mut log = ExperimentLog {
        profile: Some(profile.name),
        seed,
        train_steps: profile
            .step_budgets()
            .iter()
            .map(|&(net, steps)| (net.to_owned(), steps))
            .collect(),
        ..ExperimentLog::default()
    };
    // Each finished stage is logged at once, so that an interrupted run keeps its times.
    let timed = |name: &str, started: Instant, log: &mut ExperimentLog| -> anyhow::Result<()> {
        log.stage_seconds
            .push((name.to_string(), started.elapsed().as_secs_f64()));
        tracing::info!(
            stage = name,
            seconds = started.elapsed().as_secs_f64(),
            "stage done"
        );
        let merged = log.with_time_of(earlier.as_ref());
        std::fs::write(&log_path, serde_json::to_string_pretty(&merged)?)
            .with_context(|| format!("writing {}", log_path.display()))
    };
    let (phase1_dir, phase2_dir) = (out.join("data/phase1"), out.join("data/phase2"));
    let nets = out.join("nets");

    let t = Instant::now();
    let heuristic = scoopnet_models::Heuristic::new(config);
    log.phase1_actions = collect_phase(
        config,
        profile,
        Phase {
            groups: profile.phase1_groups,
            seed,
            out: &phase1_dir,
            cem: &profile.collect_cem,
            goals: scoopnet_cells::CollectGoals::PaperPiles,
            explore: profile.phase1_explore,
            stage: "collect phase 1",
        },
        &[&heuristic],
        progress,
    )?;
    timed("collect phase 1 (heuristic)", t, &mut log)?;

    let t = Instant::now();
    let phase1 = mcap_files(std::slice::from_ref(&phase1_dir))?;
    let phase1_train = TrainConfig {
        seed,
        split_seed: Some(seed),
        ..profile.phase1_train.clone()
    };
    let phase1_net = nets.join("phase1-scoop-dump");
    let r = train_net(
        config,
        NetKind::ScoopDump,
        &phase1_train,
        &phase1,
        &phase1_net,
        "train phase-1 scoop & dump-net",
        progress,
    )?;
    log.final_validation_loss
        .push(("phase1-scoop-dump".into(), r.final_validation_loss));
    log.training.push(TrainedNet::new("phase1-scoop-dump", &r));
    timed("train phase-1 scoop & dump-net", t, &mut log)?;

    let t = Instant::now();
    // One copy of the net per core: a net serves one batch at a time.
    let phase1_models = ModelChoice::ScoopDump.load_dynamics_copies(
        config,
        seed,
        Some(&phase1_net.join("final")),
        scoopnet_planner::cores(),
    )?;
    let models: Vec<&dyn scoopnet_models::Dynamics> =
        phase1_models.iter().map(|m| m.as_ref()).collect();
    log.phase2_actions = collect_phase(
        config,
        profile,
        Phase {
            groups: profile.phase2_groups,
            seed: seed ^ 0x2222,
            out: &phase2_dir,
            cem: &profile.phase2_cem,
            goals: match &profile.phase2_goals {
                Some(mix) => scoopnet_cells::CollectGoals::Operator(mix.clone()),
                None => scoopnet_cells::CollectGoals::PaperPiles,
            },
            explore: profile.phase2_explore,
            stage: "collect phase 2",
        },
        &models,
        progress,
    )?;
    drop(models);
    drop(phase1_models);
    timed("collect phase 2 (scoop & dump-net)", t, &mut log)?;

    // The final nets train on both phases at once, one thread each.
    let t = Instant::now();
    let mut all = phase1.clone();
    all.extend(mcap_files(std::slice::from_ref(&phase2_dir))?);
    let final_train = TrainConfig {
        seed,
        split_seed: Some(seed),
        ..profile.final_train.clone()
    };
    let sd_train = TrainConfig {
        pretrain_steps: 0,
        train_steps: profile.final_scoop_dump_steps,
        init_from: Some(phase1_net.join("final")),
        ..final_train.clone()
    };
    let jobs: [(&str, NetKind, &TrainConfig); 3] = [
        ("scoop-dump", NetKind::ScoopDump, &sd_train),
        ("single", NetKind::Single, &final_train),
        ("value", NetKind::Value, &final_train),
    ];
    let reports: Vec<anyhow::Result<crate::train::TrainReport>> = std::thread::scope(|scope| {
        let handles: Vec<_> = jobs
            .iter()
            .map(|&(name, kind, train)| {
                let (all, nets) = (&all, &nets);
                scope.spawn(move || {
                    train_net(
                        config,
                        kind,
                        train,
                        all,
                        &nets.join(name),
                        &format!("train {name}"),
                        progress,
                    )
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a training thread panicked"))
            .collect()
    });
    for ((name, _, _), r) in jobs.iter().zip(reports) {
        let r = r.with_context(|| format!("training the {name}-net"))?;
        log.final_validation_loss
            .push((name.to_string(), r.final_validation_loss));
        log.training.push(TrainedNet::new(name, &r));
    }
    timed("train final nets (in parallel)", t, &mut log)?;

    let t = Instant::now();
    let weights = Weights {
        single: Some(nets.join("single/final")),
        scoop_dump: Some(nets.join("scoop-dump/final")),
        value: Some(nets.join("value/final")),
        calibrated: None,
        conserve_volume: false,
        within_reach: false,
    };
    let dataset = Dataset::load(&all)?;
    let split = dataset.split(
        final_train.validation_fraction,
        final_train.test_fraction,
        final_train.split_seed(),
    );
    let test: Vec<_> = split.test.iter().map(|&e| &dataset.episodes[e]).collect();
    let tasks = paper_tasks(config)?;
    let spec = EvalSpec {
        seed,
        ..profile.eval.clone()
    };
    let results = match EvalResults::earlier(&out.join("eval"), &spec) {
        Some(results) => {
            tracing::info!(
                "the evaluation is already in eval/eval.json with these settings (delete it to \
                 evaluate again)"
            );
            results
        }
        None => evaluate(
            config,
            &tasks,
            &test,
            &weights,
            &spec,
            &out.join("eval"),
            progress,
        )?,
    };
    timed("evaluate", t, &mut log)?;
    training::write(&nets, &out.join("eval"))?;
    Ok((results, log.with_time_of(earlier.as_ref())))
}

/// Copies the final weights into `ship` (`single/`, `scoop-dump/`, `value/`) with a
/// `provenance.json` (the command, profile, seed, data sizes, git revision, training time,
/// final metrics and, with a seed study, every seed's results and whether each net won at
/// every seed) and the evaluation's report, plots, pictures and tables in `ship/eval/`.
pub fn ship(
    out: &Path,
    ship: &Path,
    command: &str,
    log: &ExperimentLog,
    results: &EvalResults,
    study: Option<&seeds::SeedStudy>,
) -> anyhow::Result<()> {
    for name in ["single", "scoop-dump", "value"] {
        scoopnet_models::nets::Checkpoint::copy_dir(
            &out.join("nets").join(name).join("final"),
            &ship.join(name),
        )?;
    }
    let eval_out = ship.join("eval");
    std::fs::create_dir_all(&eval_out)
        .with_context(|| format!("creating {}", eval_out.display()))?;
    for entry in std::fs::read_dir(out.join("eval"))? {
        let path = entry?.path();
        let keep = path
            .extension()
            .is_some_and(|e| ["md", "svg", "png", "csv", "toml"].iter().any(|k| e == *k));
        if keep && path.is_file() {
            let name = path.file_name().expect("a file name");
            std::fs::copy(&path, eval_out.join(name))
                .with_context(|| format!("copying {}", path.display()))?;
        }
    }
    // The revision this binary was built from (see build.rs).
    let git_revision = env!("SCOOPNET_GIT_REVISION");
    let provenance = serde_json::json!({
        "command": command,
        "profile": log.profile,
        "seed": log.seed,
        "data": {
            "phase1_actions": log.phase1_actions,
            "phase2_actions": log.phase2_actions,
        },
        "git_revision": git_revision,
        "stage_seconds": log.stage_seconds,
        "total_seconds": log.stage_seconds.iter().map(|s| s.1).sum::<f64>(),
        "final_validation_loss": log.final_validation_loss,
        "train_steps": log.train_steps,
        "training": log.training,
        "final_metrics": results.summaries,
        "multistep": results.multistep,
        "train_seeds": study,
        "wins_at_every_seed": study.map(|study| {
            seeds::NETS
                .iter()
                .map(|m| {
                    let tasks = ["pile", "G"];
                    (m.name().to_owned(), study.wins_at_every_seed(m.name(), &tasks))
                })
                .collect::<std::collections::BTreeMap<_, _>>()
        }),
    });
    std::fs::write(
        ship.join("provenance.json"),
        serde_json::to_string_pretty(&provenance)?,
    )?;
    Ok(())
}
