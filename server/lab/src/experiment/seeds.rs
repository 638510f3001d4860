//! The training-seed study: the experiment's nets trained again from other seeds on the same
//! data and the same episode split, each scored by the multi-step test and by the pile and G
//! tasks (paired by run with the evaluation's heuristic: the same start trays), so that a
//! reader can tell a difference between nets from the spread between two trainings of one, and
//! a recipe ships only where it wins at every seed ([`SeedStudy::wins_at_every_seed`]).
//!
//! Each further seed trains its own phase-1 scoop & dump-net on the phase-1 data and fine-tunes
//! it on both phases, its own single-net and its own value-net, with the profile's step budgets
//! (the phase-2 data stay those the first seed's phase-1 net collected: data, not training).

use std::path::Path;
use std::time::Instant;

use anyhow::Context as _;
use scoopnet_models::nets::NetKind;
use scoopnet_planner::ModelChoice;
use scoopnet_recording::Dataset;
use scoopnet_world::SimConfig;
use serde::{Deserialize, Serialize};

use super::eval::{MultiStepRow, Task, Weights};
use super::report::TaskSummary;
use super::stats::{mean, standard_error};
use super::{EvalResults, Profile, Progress, mcap_files, train_net};
use crate::train::TrainConfig;

/// One seed's multi-step errors.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SeedRun {
    pub seed: u64,
    /// Seconds its training took in the run that finished it (0 for the experiment's own
    /// nets, whose time is in the experiment's log).
    pub train_seconds: f64,
    pub rows: Vec<MultiStepRow>,
    /// Each net's result on each task, against the evaluation's heuristic runs.
    #[serde(default)]
    pub tasks: Vec<TaskSummary>,
}

/// A model's error `steps` ahead over the seeds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SeedSummary {
    pub model: String,
    pub steps: usize,
    pub seeds: usize,
    pub mean_mm: f64,
    /// Standard error of the mean over seeds.
    #[serde(deserialize_with = "super::stats::nan_from_null")]
    pub se_mm: f64,
    pub min_mm: f64,
    pub max_mm: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SeedStudy {
    pub runs: Vec<SeedRun>,
    pub summaries: Vec<SeedSummary>,
    pub seconds: f64,
}

/// Whether a summary beats the heuristic: lower by more than two standard errors of the
/// paired difference.
pub fn beats_heuristic(summary: &TaskSummary) -> bool {
    summary
        .vs_heuristic_error
        .as_ref()
        .is_some_and(|t| t.mean_diff < -2.0 * t.se)
}

impl SeedStudy {
    /// Whether `model` beats the heuristic on every task at every seed (seeds whose tasks were
    /// not run count as not won).
    pub fn wins_at_every_seed(&self, model: &str, tasks: &[&str]) -> bool {
        !self.runs.is_empty()
            && self.runs.iter().all(|run| {
                tasks.iter().all(|task| {
                    run.tasks
                        .iter()
                        .find(|s| s.model == model && s.task == *task)
                        .is_some_and(beats_heuristic)
                })
            })
    }
}

/// The dynamics models the multi-step test scores.
const MODELS: [ModelChoice; 2] = [ModelChoice::Single, ModelChoice::ScoopDump];

/// The models the study retrains and plans the tasks with.
pub const NETS: [ModelChoice; 3] = [
    ModelChoice::ScoopDump,
    ModelChoice::Single,
    ModelChoice::Value,
];

/// Trains seeds `seed + 1 ..` up to `profile.train_seeds` in `out/nets/seed-N/` (resumable:
/// a seed's score is kept in `seed-N/multistep.json`), scores every seed's nets (the experiment's own as the first) on the experiment's test
/// episodes, writes `out/eval/seeds.json` and `seeds.csv`, and adds its section to
/// `out/eval/report.md`.
pub fn run(
    config: &SimConfig,
    profile: &Profile,
    seed: u64,
    out: &Path,
    tasks: &[Task],
    results: &EvalResults,
    progress: Progress<'_>,
) -> anyhow::Result<SeedStudy> {
    let started = Instant::now();
    let nets = out.join("nets");
    let phase1 = mcap_files(&[out.join("data/phase1")])?;
    let mut all = phase1.clone();
    all.extend(mcap_files(&[out.join("data/phase2")])?);
    let dataset = Dataset::load(&all)?;
    let base = TrainConfig {
        seed,
        split_seed: Some(seed),
        ..profile.final_train.clone()
    };
    let split = dataset.split(
        base.validation_fraction,
        base.test_fraction,
        base.split_seed(),
    );
    let test: Vec<_> = split.test.iter().map(|&e| &dataset.episodes[e]).collect();
    let spec = super::EvalSpec {
        seed,
        ..profile.eval.clone()
    };

    // The experiment's own nets were scored by its evaluation.
    let mut runs = vec![SeedRun {
        seed,
        train_seconds: 0.0,
        rows: results
            .multistep
            .iter()
            .filter(|r| MODELS.iter().any(|m| m.name() == r.model))
            .cloned()
            .collect(),
        tasks: results
            .summaries
            .iter()
            .filter(|s| NETS.iter().any(|m| m.name() == s.model))
            .cloned()
            .collect(),
    }];
    // The tasks each further seed's nets plan, beside the evaluation's heuristic and oracle.
    let net_tasks: Vec<Task> = tasks
        .iter()
        .map(|t| Task {
            models: t
                .models
                .iter()
                .copied()
                .filter(|m| NETS.contains(m))
                .collect(),
            ..t.clone()
        })
        .collect();
    let references: Vec<_> = results
        .runs
        .iter()
        .filter(|r| r.model == "heuristic" || r.model == "oracle")
        .cloned()
        .collect();
    for k in 1..u64::from(profile.train_seeds.max(1)) {
        let s = seed + k;
        let dir = nets.join(format!("seed-{s}"));
        // A seed scored by an earlier run of the study is not trained or scored again.
        let scored = dir.join("multistep.json");
        if let Some(run) = std::fs::read_to_string(&scored)
            .ok()
            .and_then(|text| serde_json::from_str::<SeedRun>(&text).ok())
            .filter(|run| !run.tasks.is_empty())
        {
            runs.push(run);
            continue;
        }
        let t = Instant::now();
        let phase1_train = TrainConfig {
            seed: s,
            split_seed: Some(seed),
            ..profile.phase1_train.clone()
        };
        let single_train = TrainConfig {
            seed: s,
            ..base.clone()
        };
        // The scoop & dump-net's two trainings run one after the other, beside the others.
        let (sd, single, value) = std::thread::scope(|scope| {
            let sd = scope.spawn(|| -> anyhow::Result<()> {
                let stage = format!("seed {s}: train phase-1 scoop & dump-net");
                train_net(
                    config,
                    NetKind::ScoopDump,
                    &phase1_train,
                    &phase1,
                    &dir.join("phase1-scoop-dump"),
                    &stage,
                    progress,
                )?;
                let fine_tune = TrainConfig {
                    pretrain_steps: 0,
                    train_steps: profile.final_scoop_dump_steps,
                    init_from: Some(dir.join("phase1-scoop-dump/final")),
                    ..single_train.clone()
                };
                let stage = format!("seed {s}: train scoop-dump");
                train_net(
                    config,
                    NetKind::ScoopDump,
                    &fine_tune,
                    &all,
                    &dir.join("scoop-dump"),
                    &stage,
                    progress,
                )?;
                Ok(())
            });
            let single = scope.spawn(|| {
                let stage = format!("seed {s}: train single");
                train_net(
                    config,
                    NetKind::Single,
                    &single_train,
                    &all,
                    &dir.join("single"),
                    &stage,
                    progress,
                )
            });
            let value = scope.spawn(|| {
                let stage = format!("seed {s}: train value");
                train_net(
                    config,
                    NetKind::Value,
                    &single_train,
                    &all,
                    &dir.join("value"),
                    &stage,
                    progress,
                )
            });
            (
                sd.join().expect("a training thread panicked"),
                single.join().expect("a training thread panicked"),
                value.join().expect("a training thread panicked"),
            )
        });
        sd.with_context(|| format!("training seed {s}'s scoop & dump-net"))?;
        single.with_context(|| format!("training seed {s}'s single-net"))?;
        value.with_context(|| format!("training seed {s}'s value-net"))?;
        let train_seconds = t.elapsed().as_secs_f64();
        let weights = Weights {
            single: Some(dir.join("single/final")),
            scoop_dump: Some(dir.join("scoop-dump/final")),
            value: Some(dir.join("value/final")),
            calibrated: None,
            conserve_volume: false,
            within_reach: false,
        };
        let stage = format!("seed {s}: multi-step test");
        progress(&stage, 0, 1);
        let rows = super::eval::multistep(config, &test, &MODELS, &weights, &spec)?
            .into_iter()
            .filter(|r| MODELS.iter().any(|m| m.name() == r.model))
            .collect();
        progress(&stage, 1, 1);
        let stage = format!("seed {s}: tasks");
        let mut task_runs =
            super::eval::run_tasks(config, &net_tasks, &weights, &spec, &|d, t| {
                progress(&stage, d as u64, t as u64)
            })?;
        task_runs.extend(references.iter().cloned());
        let run = SeedRun {
            seed: s,
            train_seconds,
            rows,
            tasks: super::report::summarise(tasks, &task_runs)
                .into_iter()
                .filter(|s| NETS.iter().any(|m| m.name() == s.model))
                .collect(),
        };
        std::fs::write(&scored, serde_json::to_string_pretty(&run)?)
            .with_context(|| format!("writing {}", scored.display()))?;
        runs.push(run);
    }
    let study = SeedStudy {
        summaries: summarise(&runs),
        runs,
        seconds: started.elapsed().as_secs_f64(),
    };
    write(&study, &out.join("eval"))?;
    let report = out.join("eval/report.md");
    let mut md = std::fs::read_to_string(&report)
        .with_context(|| format!("reading {}", report.display()))?;
    if let Some(at) = md.find("\n## Training seeds\n") {
        md.truncate(at);
    }
    md.push_str(&report_md(&study));
    std::fs::write(&report, md)?;
    Ok(study)
}

/// Mean, standard error and range over seeds of each model's error at each chain length.
pub fn summarise(runs: &[SeedRun]) -> Vec<SeedSummary> {
    let mut keys: Vec<(String, usize)> = runs
        .iter()
        .flat_map(|r| r.rows.iter().map(|row| (row.model.clone(), row.steps)))
        .collect();
    keys.sort();
    keys.dedup();
    keys.into_iter()
        .map(|(model, steps)| {
            let values: Vec<f64> = runs
                .iter()
                .filter_map(|r| {
                    r.rows
                        .iter()
                        .find(|row| row.model == model && row.steps == steps)
                        .map(|row| row.mean_mm)
                })
                .collect();
            SeedSummary {
                seeds: values.len(),
                mean_mm: mean(values.iter().copied()),
                se_mm: standard_error(&values),
                min_mm: values.iter().copied().fold(f64::INFINITY, f64::min),
                max_mm: values.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                model,
                steps,
            }
        })
        .collect()
}

fn write(study: &SeedStudy, dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    std::fs::write(dir.join("seeds.json"), serde_json::to_string_pretty(study)?)?;
    let mut csv = String::from("seed,model,steps,mean_mm,std_mm,chains\n");
    for run in &study.runs {
        for r in &run.rows {
            csv.push_str(&format!(
                "{},{},{},{:.4},{:.4},{}\n",
                run.seed, r.model, r.steps, r.mean_mm, r.std_mm, r.chains
            ));
        }
    }
    std::fs::write(dir.join("seeds.csv"), csv)?;
    Ok(())
}

/// The study as a report section: 1-step and longest-chain errors per seed, and their mean ±
/// standard error.
pub fn report_md(study: &SeedStudy) -> String {
    let longest = study.summaries.iter().map(|s| s.steps).max().unwrap_or(1);
    let mut md = format!(
        "\n## Training seeds\n\nThe scoop & dump-, single- and value-nets trained from {} seeds \
         on the same data and episode split (each seed its own phase-1 net and fine-tuning), each \
         seed's nets planning the tasks against the heuristic's runs (the same start trays) and \
         scored by the multi-step test ({:.0} s).\n",
        study.runs.len(),
        study.seconds
    );
    md.push_str(&tasks_md(study));
    md.push_str("\nThe multi-step test per seed:\n\n| model | steps ahead | mean over seeds ± SE, mm | range | per seed |\n| --- | ---: | ---: | ---: | --- |\n");
    for s in study
        .summaries
        .iter()
        .filter(|s| s.steps == 1 || s.steps == longest)
    {
        let per_seed: Vec<String> = study
            .runs
            .iter()
            .filter_map(|r| {
                r.rows
                    .iter()
                    .find(|row| row.model == s.model && row.steps == s.steps)
                    .map(|row| format!("{}: {:.3}", r.seed, row.mean_mm))
            })
            .collect();
        md.push_str(&format!(
            "| {} | {} | {:.3} ± {:.3} | {:.3}–{:.3} | {} |\n",
            s.model,
            s.steps,
            s.mean_mm,
            s.se_mm,
            s.min_mm,
            s.max_mm,
            per_seed.join(", ")
        ));
    }
    md
}

/// Each seed's final error on each task beside the heuristic's, and whether each net wins at
/// every seed.
fn tasks_md(study: &SeedStudy) -> String {
    let mut keys: Vec<(String, String)> = study
        .runs
        .iter()
        .flat_map(|r| r.tasks.iter().map(|s| (s.task.clone(), s.model.clone())))
        .collect();
    keys.dedup();
    let mut seen = Vec::new();
    keys.retain(|k| {
        let new = !seen.contains(k);
        seen.push(k.clone());
        new
    });
    if keys.is_empty() {
        return String::new();
    }
    let mut md = String::from(
        "\n| task | model | per seed: final error, mm (vs heuristic, mean ± SE of the paired \
         difference) | beats the heuristic at every seed |\n| --- | --- | --- | --- |\n",
    );
    for (task, model) in &keys {
        let cells: Vec<String> = study
            .runs
            .iter()
            .map(|r| {
                match r
                    .tasks
                    .iter()
                    .find(|s| &s.task == task && &s.model == model)
                {
                    Some(s) => match &s.vs_heuristic_error {
                        Some(t) => format!(
                            "{}: {:.2} ({:+.2} ± {:.2}{})",
                            r.seed,
                            s.final_error_mm,
                            t.mean_diff,
                            t.se,
                            if beats_heuristic(s) { ", beats" } else { "" }
                        ),
                        None => format!("{}: {:.2}", r.seed, s.final_error_mm),
                    },
                    None => format!("{}: not run", r.seed),
                }
            })
            .collect();
        let all = study.wins_at_every_seed(model, &[task.as_str()]);
        md.push_str(&format!(
            "| {task} | {model} | {} | {} |\n",
            cells.join("; "),
            if all { "yes" } else { "no" }
        ));
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(model: &str, steps: usize, mean_mm: f64) -> MultiStepRow {
        MultiStepRow {
            model: model.into(),
            steps,
            mean_mm,
            std_mm: 0.1,
            chains: 10,
        }
    }

    fn summary(task: &str, model: &str, final_mm: f64, diff: f64, se: f64) -> TaskSummary {
        TaskSummary {
            task: task.into(),
            model: model.into(),
            runs: 5,
            start_error_mm: 6.7,
            final_error_mm: final_mm,
            final_error_std_mm: 0.1,
            final_error_se_mm: 0.05,
            final_tray_error_mm: 6.0,
            final_drawn_error_mm: final_mm,
            final_l1_mm: 6.0,
            final_in_goal_mm: 7.0,
            final_emd_cm: 2.0,
            final_emd_se_cm: 0.1,
            vs_heuristic_error: Some(super::super::stats::PairedTest {
                mean_diff: diff,
                se,
                t: diff / se,
                df: 4,
                p: 0.01,
            }),
            vs_heuristic_emd: None,
            moved_cm3: 3000.0,
            spilled_cm3: 0.0,
            actions_to_heuristic_final: None,
            fraction_of_oracle: None,
            planning_s_per_action: 0.3,
        }
    }

    #[test]
    fn a_net_wins_at_every_seed_only_when_it_beats_the_heuristic_by_two_standard_errors_at_each() {
        let run = |seed, pile_diff| SeedRun {
            seed,
            train_seconds: 1.0,
            rows: Vec::new(),
            tasks: vec![
                summary("pile", "scoop-dump", 1.6, pile_diff, 0.05),
                summary("G", "scoop-dump", 1.2, -0.3, 0.05),
                summary("pile", "single", 1.9, 0.1, 0.05),
            ],
        };
        let study = |diffs: &[f64]| SeedStudy {
            runs: diffs
                .iter()
                .enumerate()
                .map(|(k, &d)| run(k as u64 + 1, d))
                .collect(),
            summaries: Vec::new(),
            seconds: 1.0,
        };
        let both = ["pile", "G"];
        assert!(study(&[-0.2, -0.15, -0.11]).wins_at_every_seed("scoop-dump", &both));
        // One seed within two standard errors: not a win there, so not everywhere.
        let close = study(&[-0.2, -0.09, -0.3]);
        assert!(!close.wins_at_every_seed("scoop-dump", &both));
        assert!(close.wins_at_every_seed("scoop-dump", &["G"]));
        assert!(!close.wins_at_every_seed("single", &["pile"]));
        assert!(!close.wins_at_every_seed("value", &["pile"]), "never run");
        let md = tasks_md(&close);
        assert!(
            md.contains("| pile | scoop-dump | 1: 1.60 (-0.20 ± 0.05, beats); 2: 1.60 (-0.09 ± 0.05); 3: 1.60 (-0.30 ± 0.05, beats) | no |"),
            "{md}"
        );
        assert!(
            md.contains("| G | scoop-dump |") && md.contains("| yes |"),
            "{md}"
        );
    }

    #[test]
    fn seeds_summarise_to_a_mean_with_its_standard_error_and_range() {
        let runs: Vec<SeedRun> = [(1, 1.0, 3.0), (2, 1.2, 2.0), (3, 0.8, 4.0)]
            .into_iter()
            .map(|(seed, one, ten)| SeedRun {
                seed,
                train_seconds: 1.0,
                rows: vec![row("single", 1, one), row("single", 10, ten)],
                tasks: Vec::new(),
            })
            .collect();
        let s = summarise(&runs);
        assert_eq!(s.len(), 2);
        assert_eq!((s[0].steps, s[0].seeds), (1, 3));
        assert!((s[0].mean_mm - 1.0).abs() < 1e-12);
        assert!((s[0].se_mm - 0.2 / 3f64.sqrt()).abs() < 1e-12);
        assert_eq!((s[1].min_mm, s[1].max_mm), (2.0, 4.0));
        let md = report_md(&SeedStudy {
            summaries: s,
            runs,
            seconds: 5.0,
        });
        assert!(
            md.contains(
                "| single | 10 | 3.000 ± 0.577 | 2.000–4.000 | 1: 3.000, 2: 2.000, 3: 4.000 |"
            ),
            "{md}"
        );
    }
}
