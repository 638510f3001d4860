//! The held-out set: goals and bean beds no part of the recipe was tuned on, evaluated once at
//! the end. Each case pairs a bed (the default one, or beans of another angle of repose, mass
//! or scoop fill) with a random goal of the kinds operators draw, drawn from a seed that no
//! collection, planning check or evaluation uses. Every model plans every case on that bed's
//! simulator, paired by run with the heuristic (the same start trays), and each case gets the
//! evaluation's own report in `out/<case>/`; `heldout.md` and `heldout.json` sum them up.

use std::path::Path;
use std::time::Instant;

use anyhow::Context as _;
use scoopnet_goals::{GoalMix, RandomGoal, random_goal};
use scoopnet_planner::ModelChoice;
use scoopnet_world::{SimConfig, SimRng};
use serde::{Deserialize, Serialize};

use super::eval::{EvalSpec, Task, Weights};
use super::report::{EvalResults, TaskSummary};
use super::seeds::beats_heuristic;
use super::{Progress, report};

/// The seed of the held-out goals: used nowhere else.
pub const HELD_OUT_SEED: u64 = 0x4E1D_0075;

/// One held-out case: a bed and a goal.
#[derive(Debug, Clone)]
pub struct HeldOutCase {
    pub name: String,
    /// The bed in words.
    pub bed: String,
    pub config: SimConfig,
    pub goal: RandomGoal,
}

/// The beds: the default one twice, then one change each (angle of repose, mass, scoop fill).
fn beds(base: &SimConfig) -> Vec<(String, SimConfig)> {
    let with = |f: &dyn Fn(&mut SimConfig)| {
        let mut c = base.clone();
        f(&mut c);
        c
    };
    vec![
        ("default bed".into(), base.clone()),
        ("default bed".into(), base.clone()),
        ("repose 27°".into(), with(&|c| c.media.repose_deg = 27.0)),
        ("repose 37°".into(), with(&|c| c.media.repose_deg = 37.0)),
        (
            "3.0 kg of beans".into(),
            with(&|c| c.media.initial_mass_g = 3000.0),
        ),
        (
            "4.5 kg of beans".into(),
            with(&|c| c.media.initial_mass_g = 4500.0),
        ),
        (
            "scoops 60 % full".into(),
            with(&|c| c.media.fill_mean = 0.6),
        ),
        (
            "scoops 90 % full, repose 35°".into(),
            with(&|c| {
                c.media.fill_mean = 0.9;
                c.media.repose_deg = 35.0;
            }),
        ),
    ]
}

/// The held-out cases on `base` (the same every time).
pub fn cases(base: &SimConfig) -> anyhow::Result<Vec<HeldOutCase>> {
    let mut rng = SimRng::seed_from_u64(HELD_OUT_SEED);
    beds(base)
        .into_iter()
        .enumerate()
        .map(|(k, (bed, config))| {
            config
                .validate()
                .with_context(|| format!("held-out bed {bed}"))?;
            let goal = random_goal(&config, &GoalMix::default(), &mut rng)
                .with_context(|| format!("a held-out goal on the {bed}"))?;
            Ok(HeldOutCase {
                name: format!("case{}-{}", k + 1, goal.goal.name),
                bed,
                config,
                goal,
            })
        })
        .collect()
}

/// One case's outcome.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CaseResult {
    pub case: String,
    pub bed: String,
    pub goal: String,
    pub summaries: Vec<TaskSummary>,
}

/// The held-out evaluation.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HeldOut {
    pub spec: EvalSpec,
    pub cases: Vec<CaseResult>,
    pub seconds: f64,
}

impl HeldOut {
    /// Cases where `model` beats the heuristic (by more than two standard errors of the
    /// paired difference), and cases in all.
    pub fn wins(&self, model: &str) -> (usize, usize) {
        let won = self
            .cases
            .iter()
            .filter(|c| {
                c.summaries
                    .iter()
                    .any(|s| s.model == model && beats_heuristic(s))
            })
            .count();
        (won, self.cases.len())
    }

    /// Cases where `model` ends lower than the heuristic on the mean, however small the gap.
    pub fn lower(&self, model: &str) -> usize {
        self.cases
            .iter()
            .filter(|c| {
                let of = |m: &str| c.summaries.iter().find(|s| s.model == m);
                matches!((of(model), of("heuristic")), (Some(a), Some(h)) if a.final_error_mm < h.final_error_mm)
            })
            .count()
    }
}

/// Runs `models` on every held-out case into `out/<case>/`, and writes `out/heldout.json` and
/// `out/heldout.md`.
pub fn run(
    base: &SimConfig,
    models: &[ModelChoice],
    weights: &Weights,
    spec: &EvalSpec,
    out: &Path,
    progress: Progress<'_>,
) -> anyhow::Result<HeldOut> {
    let started = Instant::now();
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut results = Vec::new();
    for case in cases(base)? {
        let t = Instant::now();
        let task = Task {
            name: case.name.clone(),
            goal: case.goal.goal.clone(),
            models: models.to_vec(),
        };
        let tasks = std::slice::from_ref(&task);
        let stage = format!("held out: {}", case.name);
        let runs = super::eval::run_tasks(&case.config, tasks, weights, spec, &|d, n| {
            progress(&stage, d as u64, n as u64)
        })?;
        let summaries = report::summarise(tasks, &runs);
        let evaluation = EvalResults {
            spec: spec.clone(),
            multistep: Vec::new(),
            runs,
            summaries: summaries.clone(),
            seconds: t.elapsed().as_secs_f64(),
        };
        let dir = out.join(&case.name);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        report::write_all(tasks, &evaluation, &dir)?;
        results.push(CaseResult {
            case: case.name,
            bed: case.bed,
            goal: format!(
                "{} on {} ({:.0} cm³)",
                case.goal.kind.name(),
                case.goal.placement.name(),
                case.goal.shape.volume_cm3()
            ),
            summaries,
        });
    }
    let held = HeldOut {
        spec: spec.clone(),
        cases: results,
        seconds: started.elapsed().as_secs_f64(),
    };
    std::fs::write(
        out.join("heldout.json"),
        serde_json::to_string_pretty(&held)?,
    )?;
    std::fs::write(out.join("heldout.md"), report_md(&held, models))?;
    Ok(held)
}

/// The held-out table: each case's final errors, each model against the heuristic, and how
/// many cases each model wins.
pub fn report_md(held: &HeldOut, models: &[ModelChoice]) -> String {
    let nets: Vec<&str> = models
        .iter()
        .map(|m| m.name())
        .filter(|m| *m != "heuristic")
        .collect();
    let mut md = format!(
        "# Held-out goals and beds\n\n{} cases, each a bed and a random goal (seed {HELD_OUT_SEED:#x}, \
         used nowhere else); {} runs × {} actions per model, perceived state, paired by run with \
         the heuristic. Final region error with spill, mm (mean ± SE); a model *beats* the \
         heuristic by more than two standard errors of the paired difference. Each case's \
         report and strip are in its folder.\n\n| case | bed | goal | heuristic |",
        held.cases.len(),
        held.spec.runs,
        held.spec.actions
    );
    for n in &nets {
        md.push_str(&format!(" {n} (vs heuristic) |"));
    }
    md.push_str("\n| --- | --- | --- | ---: |");
    for _ in &nets {
        md.push_str(" ---: |");
    }
    md.push('\n');
    for c in &held.cases {
        let of = |m: &str| c.summaries.iter().find(|s| s.model == m);
        let cell = |s: Option<&TaskSummary>| match s {
            Some(s) => format!("{:.2} ± {:.2}", s.final_error_mm, s.final_error_se_mm),
            None => "–".into(),
        };
        md.push_str(&format!(
            "| {} | {} | {} | {} |",
            c.case,
            c.bed,
            c.goal,
            cell(of("heuristic"))
        ));
        for n in &nets {
            let s = of(n);
            let versus = s
                .and_then(|s| s.vs_heuristic_error.as_ref().map(|t| (s, t)))
                .map_or(String::new(), |(s, t)| {
                    format!(
                        " ({:+.2} ± {:.2}{})",
                        t.mean_diff,
                        t.se,
                        if beats_heuristic(s) { ", beats" } else { "" }
                    )
                });
            md.push_str(&format!(" {}{versus} |", cell(s)));
        }
        md.push('\n');
    }
    md.push('\n');
    for n in &nets {
        if *n == "oracle" {
            continue;
        }
        let (won, all) = held.wins(n);
        md.push_str(&format!(
            "- {n} beats the heuristic on {won} of {all} cases and ends lower on the mean on {} \
             of {all}.\n",
            held.lower(n)
        ));
    }
    md.push_str(&format!(
        "\nThe held-out evaluation took {:.0} s.\n",
        held.seconds
    ));
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_held_out_evaluation_runs_every_case_into_its_folder_and_counts_the_wins() {
        let out = std::env::temp_dir().join(format!("scoopnet-heldout-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let spec = EvalSpec {
            runs: 1,
            actions: 1,
            cem: scoopnet_planner::CemConfig {
                iterations: 1,
                ..scoopnet_planner::CemConfig::with_candidates(8)
            },
            perceived: false,
            ..EvalSpec::default()
        };
        let models = [ModelChoice::Heuristic, ModelChoice::Random];
        let held = run(
            &SimConfig::default(),
            &models,
            &Weights::default(),
            &spec,
            &out,
            &|_, _, _| {},
        )
        .unwrap();
        assert_eq!(held.cases.len(), 8);
        for case in &held.cases {
            assert_eq!(case.summaries.len(), 2, "{}", case.case);
            assert!(out.join(&case.case).join("report.md").exists());
        }
        let (won, all) = held.wins("random");
        assert_eq!(all, 8);
        assert!(won <= all);
        let md = std::fs::read_to_string(out.join("heldout.md")).unwrap();
        assert!(
            md.contains(&format!("random beats the heuristic on {won} of 8 cases")),
            "{md}"
        );
        std::fs::remove_dir_all(&out).unwrap();
    }

    #[test]
    fn the_held_out_cases_are_fixed_valid_and_unlike_the_training_goals() {
        let base = SimConfig::default();
        let a = cases(&base).unwrap();
        let b = cases(&base).unwrap();
        assert_eq!(a.len(), 8);
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.name, y.name);
            assert_eq!(x.goal.shape, y.goal.shape);
            let media = x.config.media.initial_volume_cm3();
            assert!((x.goal.goal.goal().map.volume_cm3() - media).abs() < 0.02 * media);
        }
        assert!(
            a.iter()
                .any(|c| c.config.media.repose_deg != base.media.repose_deg)
        );
        assert!(
            a.iter()
                .any(|c| c.config.media.initial_mass_g != base.media.initial_mass_g)
        );
        // Not one of the planning check's goals.
        let check = crate::train::PlanningCheck {
            episodes: 8,
            ..Default::default()
        }
        .goals(&base)
        .unwrap();
        for c in &a {
            assert!(check.iter().all(|g| g.drawn.map != c.goal.goal.drawn.map));
        }
    }
}
