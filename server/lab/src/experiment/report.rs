//! Summaries, CSV, JSON, plots and `report.md` of an evaluation.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context as _;
use serde::{Deserialize, Serialize};

use super::eval::{EvalSpec, MultiStepRow, Task, TaskRun};
use super::plot::{Chart, Series, model_colour};
use super::stats::{PairedTest, mean, nan_from_null, paired_t_test, standard_error, std};

/// One model's result on one task, over its runs.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TaskSummary {
    pub task: String,
    pub model: String,
    pub runs: usize,
    /// The region error with spill (mean |h − g| over the goal's region plus the spilled
    /// volume spread over the region's cells, mm): at the start, and mean and standard
    /// deviation after the last action.
    pub start_error_mm: f64,
    pub final_error_mm: f64,
    pub final_error_std_mm: f64,
    /// The standard error of `final_error_mm` over the runs.
    #[serde(deserialize_with = "nan_from_null")]
    pub final_error_se_mm: f64,
    /// The whole-tray error with spill after the last action, mm.
    #[serde(default)]
    pub final_tray_error_mm: f64,
    /// The region error with spill to the goal as drawn after the last action, mm (the
    /// same as `final_error_mm` for a holdable goal).
    #[serde(default)]
    pub final_drawn_error_mm: f64,
    /// The paper's plain tray L1 after the last action, mm.
    pub final_l1_mm: f64,
    pub final_in_goal_mm: f64,
    pub final_emd_cm: f64,
    #[serde(deserialize_with = "nan_from_null")]
    pub final_emd_se_cm: f64,
    /// This model against the heuristic on the final error with spill and the final EMD,
    /// paired by run (the same seeds, so the same start trays): negative `mean_diff` is
    /// better than the heuristic (`None` for the heuristic itself and below two runs).
    pub vs_heuristic_error: Option<PairedTest>,
    pub vs_heuristic_emd: Option<PairedTest>,
    pub moved_cm3: f64,
    pub spilled_cm3: f64,
    /// Actions until the mean error with spill first reached the heuristic's final mean
    /// (`None`: never within the run).
    pub actions_to_heuristic_final: Option<usize>,
    /// The share of the oracle's error reduction this model achieved: (start − final) /
    /// (start − oracle's final). 1 is as good as the simulator itself.
    pub fraction_of_oracle: Option<f64>,
    pub planning_s_per_action: f64,
}

/// What an evaluation found.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalResults {
    pub spec: EvalSpec,
    pub multistep: Vec<MultiStepRow>,
    pub runs: Vec<TaskRun>,
    pub summaries: Vec<TaskSummary>,
    pub seconds: f64,
}

impl EvalResults {
    /// The results an earlier evaluation left in `dir/eval.json`, if they were made with
    /// `spec` (the number of workers aside, which does not change them).
    pub fn earlier(dir: &Path, spec: &EvalSpec) -> Option<Self> {
        let path = dir.join("eval.json");
        let text = std::fs::read_to_string(&path).ok()?;
        let results: Self = serde_json::from_str(&text)
            .map_err(|e| tracing::warn!(path = %path.display(), "evaluating again: {e}"))
            .ok()?;
        let same = EvalSpec {
            workers: spec.workers,
            ..results.spec.clone()
        } == *spec;
        same.then_some(results)
    }
}

/// The mean curve of a metric over runs (`curve(run)` gives one run's values).
fn mean_curve(runs: &[&TaskRun], curve: impl Fn(&TaskRun) -> &[f64]) -> Vec<(f64, f64)> {
    let len = runs.iter().map(|r| curve(r).len()).min().unwrap_or(0);
    (0..len)
        .map(|k| {
            let values: Vec<f64> = runs.iter().map(|r| curve(r)[k]).collect();
            (mean(values.iter().copied()), std(&values))
        })
        .collect()
}

/// Per task and model: final metrics, actions to the heuristic's final error, closeness to
/// the oracle.
pub fn summarise(tasks: &[Task], runs: &[TaskRun]) -> Vec<TaskSummary> {
    let mut out = Vec::new();
    for task in tasks {
        let of = |model: &str| -> Vec<&TaskRun> {
            runs.iter()
                .filter(|r| r.task == task.name && r.model == model)
                .collect()
        };
        let final_mean = |model: &str| {
            let r = of(model);
            (!r.is_empty()).then(|| mean(r.iter().map(|r| *r.error_mm.last().expect("error"))))
        };
        let heuristic_final = final_mean("heuristic");
        let oracle_final = final_mean("oracle");
        // Per-run finals in seed order, for the paired tests.
        let finals_by_seed = |model: &str, metric: &dyn Fn(&TaskRun) -> f64| {
            let mut r = of(model);
            r.sort_by_key(|r| r.seed);
            r.iter().map(|r| (r.seed, metric(r))).collect::<Vec<_>>()
        };
        let final_error = |r: &TaskRun| *r.error_mm.last().expect("error");
        let final_emd = |r: &TaskRun| r.emd_cm.last().map_or(f64::NAN, |e| e.1);
        let versus = |model: &str, metric: &dyn Fn(&TaskRun) -> f64| {
            if model == "heuristic" {
                return None;
            }
            let (ours, theirs) = (
                finals_by_seed(model, metric),
                finals_by_seed("heuristic", metric),
            );
            let seeds_match =
                ours.len() == theirs.len() && ours.iter().zip(&theirs).all(|(a, b)| a.0 == b.0);
            seeds_match.then(|| {
                let values = |v: &[(u64, f64)]| v.iter().map(|p| p.1).collect::<Vec<_>>();
                paired_t_test(&values(&ours), &values(&theirs))
            })?
        };
        for name in &super::eval::players_of(task, runs) {
            let name = name.as_str();
            let r = of(name);
            if r.is_empty() {
                continue;
            }
            let curve = mean_curve(&r, |r| &r.error_mm);
            let finals: Vec<f64> = r
                .iter()
                .map(|r| *r.error_mm.last().expect("error"))
                .collect();
            let start = curve.first().map_or(f64::NAN, |c| c.0);
            let mean_final = mean(finals.iter().copied());
            let emds: Vec<f64> = r.iter().map(|r| final_emd(r)).collect();
            out.push(TaskSummary {
                task: task.name.clone(),
                model: name.to_string(),
                runs: r.len(),
                start_error_mm: start,
                final_error_mm: mean_final,
                final_error_std_mm: std(&finals),
                final_error_se_mm: standard_error(&finals),
                final_tray_error_mm: mean(
                    r.iter()
                        .map(|r| r.tray_error_mm.last().copied().unwrap_or(f64::NAN)),
                ),
                final_drawn_error_mm: mean(
                    r.iter()
                        .map(|r| r.drawn_error_mm.last().copied().unwrap_or(f64::NAN)),
                ),
                final_l1_mm: mean(r.iter().map(|r| *r.l1_mm.last().expect("l1"))),
                final_in_goal_mm: mean(r.iter().map(|r| *r.in_goal_mm.last().expect("in goal"))),
                final_emd_cm: mean(emds.iter().copied()),
                final_emd_se_cm: standard_error(&emds),
                vs_heuristic_error: versus(name, &final_error),
                vs_heuristic_emd: versus(name, &final_emd),
                moved_cm3: mean(r.iter().map(|r| r.moved_cm3.last().copied().unwrap_or(0.0))),
                spilled_cm3: mean(
                    r.iter()
                        .map(|r| r.spilled_cm3.last().copied().unwrap_or(0.0)),
                ),
                actions_to_heuristic_final: heuristic_final
                    .and_then(|h| curve.iter().position(|c| c.0 <= h + 1e-9)),
                fraction_of_oracle: oracle_final
                    .filter(|o| start - o > 1e-9)
                    .map(|o| (start - mean_final) / (start - o)),
                planning_s_per_action: mean(r.iter().map(|r| r.planning_s_per_action)),
            });
        }
    }
    out
}

fn write(path: &Path, text: &str) -> anyhow::Result<()> {
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// The paper's panel (a): error against steps of prediction.
fn multistep_chart(rows: &[MultiStepRow]) -> Chart {
    let mut names: Vec<&str> = rows.iter().map(|r| r.model.as_str()).collect();
    names.dedup();
    Chart {
        title: "(a) test-set multi-step prediction error".into(),
        x_label: "steps predicted (each from the model's own last prediction)".into(),
        y_label: "L1 error (mm)".into(),
        series: names
            .iter()
            .map(|&name| Series {
                name: name.to_string(),
                colour: model_colour(name),
                dashed: matches!(name, "oracle" | "no-change" | "oracle-2cm"),
                points: rows
                    .iter()
                    .filter(|r| r.model == name)
                    .map(|r| (r.steps as f64, r.mean_mm, r.std_mm))
                    .collect(),
            })
            .collect(),
    }
}

fn task_chart(task: &Task, runs: &[TaskRun], panel: &str) -> Chart {
    Chart {
        title: format!(
            "({panel}) {} task: error in {}",
            task.name,
            region_words(task)
        ),
        x_label: "scoop & dump actions".into(),
        y_label: "region error with spill (mm)".into(),
        series: super::eval::players_of(task, runs)
            .iter()
            .filter_map(|m| {
                let r: Vec<&TaskRun> = runs
                    .iter()
                    .filter(|r| r.task == task.name && &r.model == m)
                    .collect();
                (!r.is_empty()).then(|| Series {
                    name: m.clone(),
                    colour: model_colour(m),
                    dashed: matches!(
                        m.as_str(),
                        "oracle" | "random" | "calibrated" | "oracle-2cm"
                    ),
                    points: mean_curve(&r, |r| &r.error_mm)
                        .into_iter()
                        .enumerate()
                        .map(|(k, (m, s))| (k as f64, m, s))
                        .collect(),
                })
            })
            .collect(),
    }
}

/// Writes every output file of an evaluation into `out`.
pub fn write_all(tasks: &[Task], results: &EvalResults, out: &Path) -> anyhow::Result<()> {
    let mut csv = String::from("model,steps,mean_mm,std_mm,chains\n");
    for r in &results.multistep {
        let _ = writeln!(
            csv,
            "{},{},{},{},{}",
            r.model, r.steps, r.mean_mm, r.std_mm, r.chains
        );
    }
    write(&out.join("multistep.csv"), &csv)?;
    let mut csv = String::from(
        "task,model,run,actions,region_error_mm,drawn_region_error_mm,tray_error_mm,l1_mm,in_goal_mm,moved_cm3,spilled_cm3,emd_cm\n",
    );
    for r in &results.runs {
        for (k, (error, l1)) in r.error_mm.iter().zip(&r.l1_mm).enumerate() {
            let at = |series: &[f64]| series.get(k).map_or(String::new(), |v| v.to_string());
            let (drawn, tray) = (at(&r.drawn_error_mm), at(&r.tray_error_mm));
            let emd = r
                .emd_cm
                .iter()
                .find(|e| e.0 == k)
                .map_or(String::new(), |e| format!("{}", e.1));
            let moved = if k == 0 { 0.0 } else { r.moved_cm3[k - 1] };
            let spilled = if k == 0 { 0.0 } else { r.spilled_cm3[k - 1] };
            let _ = writeln!(
                csv,
                "{},{},{},{k},{error},{drawn},{tray},{l1},{},{moved},{spilled},{emd}",
                r.task, r.model, r.run, r.in_goal_mm[k]
            );
        }
    }
    write(&out.join("tasks.csv"), &csv)?;
    write(
        &out.join("eval.json"),
        &serde_json::to_string_pretty(results)?,
    )?;
    if !results.multistep.is_empty() {
        write(
            &out.join("fig5a-multistep.svg"),
            &multistep_chart(&results.multistep).to_svg(),
        )?;
    }
    let panels = ["b", "c", "d", "e"];
    // The browser's scale (the wall height): the same colour is the same height everywhere.
    let max_mm = crate::images::HEIGHT_SCALE_MM;
    for (k, task) in tasks.iter().enumerate() {
        let slug = task.name.to_lowercase();
        write(
            &out.join(format!("fig5-{slug}.svg")),
            &task_chart(task, &results.runs, panels[k.min(panels.len() - 1)]).to_svg(),
        )?;
        let planned = &task.goal.goal().map;
        crate::images::save_height_map(planned, max_mm, 6, &out.join(format!("goal-{slug}.png")))?;
        let mut strip = Vec::new();
        if !task.goal.holdable.unchanged() {
            strip.push(("drawn".to_owned(), &task.goal.drawn.map));
        }
        strip.push(("goal".to_owned(), planned));
        for r in results
            .runs
            .iter()
            .filter(|r| r.task == task.name && r.run == 0)
        {
            if let Some(state) = &r.final_state {
                crate::images::save_height_map(
                    state,
                    max_mm,
                    6,
                    &out.join(format!("final-{slug}-{}.png", r.model)),
                )?;
                strip.push((r.model.clone(), state));
            }
        }
        // Goal, then each model's final state of run 1, on one colour scale.
        crate::images::save_strip(&strip, max_mm, 4, &out.join(format!("strip-{slug}.png")))?;
    }
    write(&out.join("report.md"), &report_md(tasks, results))?;
    Ok(())
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(v) if v.is_finite() => format!("{v:.digits$}"),
        _ => "–".into(),
    }
}

/// `report.md`: the tables and what they say.
pub fn report_md(tasks: &[Task], results: &EvalResults) -> String {
    let spec = &results.spec;
    let mut md = String::from("# scoopnet evaluation\n\n");
    let _ = writeln!(
        md,
        "{} runs × {} actions per model and task; CEM N = {}, K = {}, I = {}, {} proposals, \
         lookahead {}; seed {}. \
         Every run r of every model starts from the same simulated tray (3.75 kg levelled in one half). \
         **The error is the region error with spill**: the mean absolute height error over the goal's region \
         (the half the shape is drawn in; the other half is its supply, dug up by every scoop), plus the volume \
         spilled into the catch tray spread over the region's cells, so that beans poured over the rim count \
         against a model, never for it. Beside it: the whole-tray error with spill (every cell of both halves) \
         and the paper's plain tray L1. A goal steeper than the beans' angle of repose is planned for as its \
         nearest holdable shape; the error to the goal as drawn, and its floor, are listed beside it.\n",
        spec.runs,
        spec.actions,
        spec.cem.candidates,
        spec.cem.elites,
        spec.cem.iterations,
        spec.cem.proposals.name(),
        spec.cem.lookahead.depth,
        spec.seed
    );
    if !spec.perceived {
        md.push_str(
            "**True state.** The planner saw the simulator's true height-map, not the perceived one \
             a cell's camera gives.\n\n",
        );
    }
    if let crate::worlds::WorldChoice::Particles(_) = &spec.world {
        md.push_str(
            "**World: particles.** The runs act in the particle world (beans as rigid grains in rapier), \
             which no model was trained on. Here `oracle` is the height-field simulator planning as a model \
             (the world the nets were trained on, with its default parameters), not the world itself; \
             `calibrated` is the same simulator with the parameters fitted to the particle world \
             (`scoopnet sim calibrate`).\n\n",
        );
    }
    if !results.multistep.is_empty() {
        md.push_str(
            "## (a) Test-set multi-step prediction error\n\n![multi-step](fig5a-multistep.svg)\n\n",
        );
        let mut names: Vec<&str> = results.multistep.iter().map(|r| r.model.as_str()).collect();
        names.dedup();
        let steps: Vec<usize> = {
            let mut s: Vec<usize> = results.multistep.iter().map(|r| r.steps).collect();
            s.sort_unstable();
            s.dedup();
            s
        };
        let _ = write!(md, "| model |");
        for s in &steps {
            let _ = write!(md, " {s} |");
        }
        md.push('\n');
        md.push_str(&format!("|---|{}\n", "---:|".repeat(steps.len())));
        for name in names {
            let _ = write!(md, "| {name} |");
            for s in &steps {
                let row = results
                    .multistep
                    .iter()
                    .find(|r| r.model == name && r.steps == *s);
                let _ = write!(
                    md,
                    " {} |",
                    row.map_or("–".into(), |r| format!(
                        "{:.2} ± {:.2}",
                        r.mean_mm, r.std_mm
                    ))
                );
            }
            md.push('\n');
        }
        let chains = results.multistep.first().map_or(0, |r| r.chains);
        let _ = writeln!(
            md,
            "\nmm, mean ± std over {chains} chains of recorded test-episode transitions; \"no-change\" predicts the state before the chain.\n"
        );
        if results
            .multistep
            .iter()
            .any(|r| r.model == super::eval::ORACLE_ON_PLANNING_GRID)
        {
            let _ = writeln!(
                md,
                "`{}` is the oracle's prediction pooled to the CPU nets' 2 cm planning grid and brought back as a change, \
                 as a net's prediction is: the best a net on that grid can score.\n",
                super::eval::ORACLE_ON_PLANNING_GRID
            );
        }
    }
    for (k, task) in tasks.iter().enumerate() {
        let slug = task.name.to_lowercase();
        let panel = ["b", "c", "d", "e"][k.min(3)];
        let _ = writeln!(
            md,
            "## ({panel}) The {} task\n\n![{}](fig5-{slug}.svg)\n\n![goal, then each model's final state]\
             (strip-{slug}.png)\n\nThe goal, then each model's final state after run 1, on one colour scale \
             (0–{:.0} mm).\n",
            task.name,
            task.name,
            crate::images::HEIGHT_SCALE_MM
        );
        let held = &task.goal.holdable;
        if !held.unchanged() {
            let _ = writeln!(
                md,
                "The drawn {} stands at up to {:.0}° where the beans hold {:.0}°: the planner is given its \
                 nearest holdable shape at the same volume, {:.2} mm (mean over {}) from the drawing. That \
                 is the floor of the error to the drawn goal: no pile of beans gets closer.\n",
                task.name,
                held.drawn.steepest_deg,
                held.repose_deg,
                held.distance_mm,
                region_words(task)
            );
        }
        md.push_str("| model | final region error with spill (mm) | to the drawn goal (mm) | whole-tray error with spill (mm) | plain tray L1 (mm) | in-goal error (mm) | EMD (cm) | moved (cm³) | spilled (cm³) | actions to heuristic's final | share of oracle's gain | planning (s/action) |\n");
        md.push_str("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
        let summaries: Vec<&TaskSummary> = results
            .summaries
            .iter()
            .filter(|s| s.task == task.name)
            .collect();
        for s in &summaries {
            let _ = writeln!(
                md,
                "| {} | {:.2} ± {} | {} | {} | {:.2} | {:.2} | {} ± {} | {:.0} | {:.0} | {} | {} | {:.3} |",
                s.model,
                s.final_error_mm,
                fmt_opt(Some(s.final_error_se_mm), 2),
                fmt_opt(Some(s.final_drawn_error_mm), 2),
                fmt_opt(Some(s.final_tray_error_mm), 2),
                s.final_l1_mm,
                s.final_in_goal_mm,
                fmt_opt(Some(s.final_emd_cm), 2),
                fmt_opt(Some(s.final_emd_se_cm), 2),
                s.moved_cm3,
                s.spilled_cm3,
                s.actions_to_heuristic_final
                    .map_or("never".into(), |a| a.to_string()),
                s.fraction_of_oracle
                    .map_or("–".into(), |f| format!("{:.0} %", 100.0 * f)),
                s.planning_s_per_action
            );
        }
        md.push('\n');
        let find = |m: &str| summaries.iter().find(|s| s.model == m);
        let oracle = find("oracle");
        if let Some(h) = find("heuristic") {
            let _ = writeln!(
                md,
                "Start {:.2} mm. The heuristic ends at {:.2} mm{}.",
                h.start_error_mm,
                h.final_error_mm,
                oracle.map_or(String::new(), |o| format!(
                    ", the oracle (the simulator as the model) at {:.2} mm",
                    o.final_error_mm
                ))
            );
            let mut ranked: Vec<&&TaskSummary> = summaries.iter().collect();
            ranked.sort_by(|a, b| a.final_error_mm.total_cmp(&b.final_error_mm));
            let order: Vec<String> = ranked
                .iter()
                .map(|s| format!("{} {:.2}", s.model, s.final_error_mm))
                .collect();
            let _ = writeln!(md, "Final error, best first: {}.", order.join(", "));
            for s in &summaries {
                if matches!(s.model.as_str(), "oracle" | "heuristic") {
                    continue;
                }
                let verdict = verdict(s.vs_heuristic_error.as_ref(), "mm");
                let emd = verdict_short(s.vs_heuristic_emd.as_ref(), "cm");
                let _ = writeln!(
                    md,
                    "- {} {verdict} on the region error with spill, {emd} on the EMD{}{}.",
                    s.model,
                    oracle.map_or(String::new(), |o| format!(
                        ", and is {:.2} mm from the oracle",
                        s.final_error_mm - o.final_error_mm
                    )),
                    s.actions_to_heuristic_final
                        .map_or(String::new(), |a| format!(
                            "; it reached the heuristic's final error after {a} actions"
                        )),
                );
            }
            md.push('\n');
        }
    }
    let _ = writeln!(
        md,
        "Errors and EMDs are mean ± standard error over the runs; comparisons with the heuristic \
         are paired by run (the same start trays) with Student's t-test, and \"beats\" means by \
         more than two standard errors of the paired difference.\n"
    );
    let _ = writeln!(md, "Evaluation took {:.0} s.", results.seconds);
    md
}

/// The region a task is judged on, in words.
fn region_words(task: &Task) -> &str {
    &task.goal.region_description
}

/// How a paired comparison with the heuristic reads: "beats the heuristic (−0.52 ± 0.10 mm,
/// p = 0.003)".
fn verdict(test: Option<&PairedTest>, unit: &str) -> String {
    let Some(t) = test else {
        return "cannot be compared with the heuristic (fewer than two paired runs)".into();
    };
    let word = if t.mean_diff < -2.0 * t.se {
        "beats"
    } else if t.mean_diff > 2.0 * t.se {
        "loses to"
    } else {
        "does not differ clearly from"
    };
    format!(
        "{word} the heuristic ({:+.2} ± {:.2} {unit}, p = {:.3})",
        t.mean_diff, t.se, t.p
    )
}

fn verdict_short(test: Option<&PairedTest>, unit: &str) -> String {
    test.map_or("–".into(), |t| {
        format!("{:+.2} ± {:.2} {unit} (p = {:.3})", t.mean_diff, t.se, t.p)
    })
}
