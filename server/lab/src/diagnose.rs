//! `scoopnet diagnose`: why a model plans as well or as badly as it does, measured.
//!
//! CEM can only pick what its model ranks best, so a model that predicts the typical action
//! well can still plan badly: what matters is how it ranks the few actions that truly help.
//! Along trajectories toward a goal (driven by CEM over the heuristic, so the states are ones
//! a planner meets), every state gets the same random candidate actions; the simulator says
//! what each truly does (a copy of the tray, stepped), and every model scores them. Per model:
//!
//! - how its scores rank the candidates against the truth (Spearman's correlation);
//! - of the candidates that truly lower the error, the share it ranks in its top `top`;
//! - the overlap of its top `top` with the truly best `top`;
//! - the true change in error of its best-scored candidate, and of its own CEM search's pick.
//!
//! A model that ranks well but whose CEM pick is poor points at the planner; one whose best
//! candidate is already poor points at the model; one whose candidates hold few improving
//! actions at all points at the action space or the goal. The models see the true height-map
//! (this is about the model, not perception); errors are the error with spill.

use std::path::Path;

use anyhow::Context as _;
use scoopnet_models::{Dynamics, Prediction};
use scoopnet_planner::metrics::error_with_spill_mm;
use scoopnet_planner::{CemConfig, LoadedModel, ModelChoice, Scorer, plan};
use scoopnet_world::{ActionBounds, HeightMap, ScoopDump, SimConfig, SimRng, Simulator};
use serde::{Deserialize, Serialize};

/// What to diagnose on.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DiagnoseSpec {
    /// Trajectories, each from its own fresh tray.
    pub trajectories: usize,
    /// States taken along each trajectory (the first is the fresh tray).
    pub states_per_trajectory: usize,
    /// Actions of CEM over the heuristic (at the default settings, whatever `cem` is) between
    /// two states.
    pub stride: usize,
    /// Random candidate actions scored at each state.
    pub candidates: usize,
    /// The size of a model's "top" (CEM's elites by default).
    pub top: usize,
    /// Each model's own CEM search at each state.
    pub cem: CemConfig,
    pub seed: u64,
    /// When above 0, the nets' predicted changes smaller than this (mm) are taken as no
    /// change, to measure how much their diffuse small changes confuse the ranking.
    #[serde(default)]
    pub deadband_mm: f32,
}

/// A dynamics model whose predicted changes below `mm` are dropped.
struct Deadband<'a> {
    inner: &'a dyn Dynamics,
    mm: f32,
}

impl Dynamics for Deadband<'_> {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
        let mut out = self.inner.predict(state, actions);
        for p in &mut out {
            for map in std::iter::once(&mut p.next).chain(p.after_scoop.as_mut()) {
                for (h, s) in map.heights_mm_mut().iter_mut().zip(state.heights_mm()) {
                    if (*h - s).abs() < self.mm {
                        *h = *s;
                    }
                }
            }
        }
        out
    }
}

impl Default for DiagnoseSpec {
    fn default() -> Self {
        let cem = CemConfig::default();
        Self {
            trajectories: 4,
            states_per_trajectory: 5,
            stride: 10,
            candidates: 512,
            top: cem.elites,
            cem,
            seed: 1,
            deadband_mm: 0.0,
        }
    }
}

/// One model's measurements, as means over the states.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelDiagnosis {
    pub model: String,
    /// Spearman's rank correlation of its scores with the true errors after each candidate.
    pub rank_correlation: f64,
    /// Truly improving candidates it ranks in its top `top`, over as many as could be there
    /// (each state's improving ones, at most `top`; pooled over the states).
    pub improving_recall: f64,
    /// Share of the truly best `top` candidates in its top `top`.
    pub top_overlap: f64,
    /// True change in error of its best-scored candidate, mm (negative: better).
    pub pick_change_mm: f64,
    /// Share of states where that candidate makes the error worse.
    pub pick_worse_share: f64,
    /// True change in error of its own CEM search's pick, mm.
    pub cem_change_mm: f64,
    /// Share of states where the CEM pick makes the error worse.
    pub cem_worse_share: f64,
}

/// The diagnosis of every model.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Diagnosis {
    pub spec: DiagnoseSpec,
    pub states: usize,
    /// Mean error with spill of the states, mm.
    pub state_error_mm: f64,
    /// Mean share of the random candidates that truly lower the error.
    pub improving_share: f64,
    /// Mean true change of the truly best candidate, mm: what a perfect ranking would get
    /// from these candidates.
    pub best_change_mm: f64,
    pub models: Vec<ModelDiagnosis>,
}

/// What each candidate truly does at one state.
struct Truth {
    before_mm: f64,
    /// Error with spill after each candidate, mm.
    after_mm: Vec<f64>,
}

fn truth(sim: &Simulator, goal: &HeightMap, actions: &[ScoopDump]) -> anyhow::Result<Truth> {
    let error =
        |sim: &Simulator| error_with_spill_mm(&sim.height_map(), goal, sim.tray().spilled_cm3);
    let after_mm = actions
        .iter()
        .map(|a| {
            let mut copy = sim.clone();
            copy.step(a)?;
            Ok(error(&copy))
        })
        .collect::<anyhow::Result<_>>()?;
    Ok(Truth {
        before_mm: error(sim),
        after_mm,
    })
}

/// Average ranks (1-based; ties share their mean rank).
fn ranks(values: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
    let mut out = vec![0.0; values.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && values[order[j + 1]] == values[order[i]] {
            j += 1;
        }
        let rank = (i + j) as f64 / 2.0 + 1.0;
        for &k in &order[i..=j] {
            out[k] = rank;
        }
        i = j + 1;
    }
    out
}

/// Spearman's rank correlation (0 when either side is constant).
pub fn spearman(a: &[f64], b: &[f64]) -> f64 {
    let (ra, rb) = (ranks(a), ranks(b));
    let n = ra.len() as f64;
    let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
    let (mut cov, mut va, mut vb) = (0.0, 0.0, 0.0);
    for (x, y) in ra.iter().zip(&rb) {
        cov += (x - ma) * (y - mb);
        va += (x - ma).powi(2);
        vb += (y - mb).powi(2);
    }
    if va == 0.0 || vb == 0.0 {
        0.0
    } else {
        cov / (va * vb).sqrt()
    }
}

/// The indices of the `k` lowest values.
fn lowest(values: &[f64], k: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
    order.truncate(k);
    order
}

#[derive(Default)]
struct Tally {
    correlation: f64,
    improving_found: usize,
    overlap: f64,
    pick_change: f64,
    pick_worse: usize,
    cem_change: f64,
    cem_worse: usize,
}

/// Diagnoses `models` (loaded from `weights/<model>` for the nets) toward `goal`.
pub fn diagnose(
    config: &SimConfig,
    goal: &HeightMap,
    models: &[ModelChoice],
    weights: Option<&Path>,
    spec: &DiagnoseSpec,
    progress: &dyn Fn(usize, usize),
) -> anyhow::Result<Diagnosis> {
    spec.cem.validate()?;
    anyhow::ensure!(
        spec.candidates >= 2 && spec.top >= 1 && spec.top <= spec.candidates,
        "diagnose needs at least 2 candidates and 1 ≤ top ≤ candidates (got {} and {})",
        spec.candidates,
        spec.top
    );
    anyhow::ensure!(
        spec.trajectories * spec.states_per_trajectory <= 1_000 && spec.candidates <= 100_000,
        "diagnose is bounded to 1,000 states and 100,000 candidates each"
    );
    let loaded: Vec<(ModelChoice, LoadedModel)> = models
        .iter()
        .map(|&m| {
            let dir = weights.map(|w| w.join(m.name()));
            m.load(config, spec.seed, dir.as_deref())
                .map(|l| (m, l))
                .with_context(|| format!("loading the {} model", m.name()))
        })
        .collect::<anyhow::Result<_>>()?;
    let scored: Vec<&(ModelChoice, LoadedModel)> = loaded
        .iter()
        .filter(|(_, l)| l.scorer().is_some())
        .collect();
    // The trajectories are the same whatever CEM settings are diagnosed.
    let heuristic = ModelChoice::Heuristic.load(config, spec.seed, None)?;
    let (drive, mut drive_rng) = (
        CemConfig::default(),
        SimRng::seed_from_u64(spec.seed ^ 0xD1A6),
    );
    let bounds = ActionBounds::for_config(config);
    let total = spec.trajectories * spec.states_per_trajectory;
    let mut tallies: Vec<Tally> = scored.iter().map(|_| Tally::default()).collect();
    // Per state, at most `top` improving candidates can be in a top `top`.
    let (mut states, mut improving_possible) = (0usize, 0usize);
    let (mut state_error, mut improving_share, mut best_change) = (0.0, 0.0, 0.0);
    let mut rng = SimRng::seed_from_u64(spec.seed);
    for t in 0..spec.trajectories {
        let mut sim = Simulator::new(config.clone(), rng.next_u64());
        for s in 0..spec.states_per_trajectory {
            if s > 0 {
                for _ in 0..spec.stride {
                    let state = sim.height_map();
                    let action =
                        heuristic.next_action(&state, goal, &bounds, &drive, &mut drive_rng)?;
                    sim.step(&action)?;
                }
            }
            let state = sim.height_map();
            let candidates: Vec<ScoopDump> = (0..spec.candidates)
                .map(|_| bounds.sample(&mut rng))
                .collect();
            let truth = truth(&sim, goal, &candidates)?;
            let change: Vec<f64> = truth.after_mm.iter().map(|a| a - truth.before_mm).collect();
            let improving: Vec<usize> = (0..change.len()).filter(|&i| change[i] < 0.0).collect();
            let best_true = lowest(&change, spec.top);
            states += 1;
            state_error += truth.before_mm;
            improving_share += improving.len() as f64 / change.len() as f64;
            improving_possible += improving.len().min(spec.top);
            best_change += change[best_true[0]];
            for ((model, loaded), tally) in scored.iter().zip(&mut tallies) {
                let scorer = loaded.scorer().expect("filtered to scored models");
                let banded;
                let scorer = match (scorer, model.is_net() && spec.deadband_mm > 0.0) {
                    (Scorer::Dynamics(inner), true) => {
                        banded = Deadband {
                            inner,
                            mm: spec.deadband_mm,
                        };
                        Scorer::Dynamics(&banded)
                    }
                    (scorer, _) => scorer,
                };
                let scores = scorer.score(&state, goal, &candidates);
                tally.correlation += spearman(&scores, &truth.after_mm);
                let top = lowest(&scores, spec.top);
                tally.improving_found += top.iter().filter(|i| change[**i] < 0.0).count();
                tally.overlap +=
                    top.iter().filter(|i| best_true.contains(i)).count() as f64 / spec.top as f64;
                tally.pick_change += change[top[0]];
                tally.pick_worse += usize::from(change[top[0]] > 0.0);
                let mut cem_rng = SimRng::seed_from_u64(spec.seed ^ ((states as u64) << 8));
                let picked = plan(&state, goal, scorer, &bounds, &spec.cem, &mut cem_rng)
                    .with_context(|| format!("CEM over the {} model", model.name()))?
                    .action;
                let cem = truth_of(&sim, goal, &picked)? - truth.before_mm;
                tally.cem_change += cem;
                tally.cem_worse += usize::from(cem > 0.0);
            }
            progress(t * spec.states_per_trajectory + s + 1, total);
        }
    }
    let n = states.max(1) as f64;
    let models = scored
        .iter()
        .zip(&tallies)
        .map(|((model, _), t)| ModelDiagnosis {
            model: model.name().to_string(),
            rank_correlation: t.correlation / n,
            improving_recall: if improving_possible == 0 {
                f64::NAN
            } else {
                t.improving_found as f64 / improving_possible as f64
            },
            top_overlap: t.overlap / n,
            pick_change_mm: t.pick_change / n,
            pick_worse_share: t.pick_worse as f64 / n,
            cem_change_mm: t.cem_change / n,
            cem_worse_share: t.cem_worse as f64 / n,
        })
        .collect();
    Ok(Diagnosis {
        spec: spec.clone(),
        states,
        state_error_mm: state_error / n,
        improving_share: improving_share / n,
        best_change_mm: best_change / n,
        models,
    })
}

fn truth_of(sim: &Simulator, goal: &HeightMap, action: &ScoopDump) -> anyhow::Result<f64> {
    Ok(truth(sim, goal, std::slice::from_ref(action))?.after_mm[0])
}

impl Diagnosis {
    /// The diagnosis as a Markdown table.
    pub fn table(&self) -> String {
        let mut md = format!(
            "{} states (mean error with spill {:.2} mm), {} random candidates each: {:.1} % of \
             them truly improve; the truly best changes the error by {:+.3} mm.\n\n\
             | model | rank corr. | improving in its top {} | top-{} overlap | its best candidate, mm | worse | its CEM pick, mm | worse |\n\
             | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n",
            self.states,
            self.state_error_mm,
            self.spec.candidates,
            100.0 * self.improving_share,
            self.best_change_mm,
            self.spec.top,
            self.spec.top,
        );
        for m in &self.models {
            md.push_str(&format!(
                "| {} | {:.3} | {:.0} % | {:.0} % | {:+.3} | {:.0} % | {:+.3} | {:.0} % |\n",
                m.model,
                m.rank_correlation,
                100.0 * m.improving_recall,
                100.0 * m.top_overlap,
                m.pick_change_mm,
                100.0 * m.pick_worse_share,
                m.cem_change_mm,
                100.0 * m.cem_worse_share,
            ));
        }
        md
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spearman_sees_order_not_scale_and_ties_share_ranks() {
        assert!((spearman(&[1.0, 2.0, 3.0], &[10.0, 200.0, 3000.0]) - 1.0).abs() < 1e-12);
        assert!((spearman(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]) + 1.0).abs() < 1e-12);
        assert_eq!(ranks(&[5.0, 1.0, 5.0]), vec![2.5, 1.0, 2.5]);
        assert_eq!(spearman(&[1.0, 1.0], &[1.0, 2.0]), 0.0);
    }

    #[test]
    fn the_oracle_ranks_candidates_better_than_random_and_its_pick_improves() {
        let config = SimConfig::default();
        let goal = scoopnet_goals::pile_task_goal(&config);
        let spec = DiagnoseSpec {
            trajectories: 1,
            states_per_trajectory: 2,
            stride: 2,
            candidates: 64,
            top: 8,
            cem: CemConfig {
                iterations: 2,
                ..CemConfig::with_candidates(32)
            },
            seed: 3,
            deadband_mm: 0.0,
        };
        let d = diagnose(
            &config,
            &goal,
            &[
                ModelChoice::Oracle,
                ModelChoice::Heuristic,
                ModelChoice::Random,
            ],
            None,
            &spec,
            &|_, _| {},
        )
        .unwrap();
        assert_eq!(d.states, 2);
        assert_eq!(d.models.len(), 2, "the random policy scores nothing");
        let oracle = &d.models[0];
        assert!(oracle.rank_correlation > 0.5, "{oracle:?}");
        assert!(oracle.pick_change_mm <= d.best_change_mm + 0.5, "{d:?}");
        assert!(d.table().contains("| oracle |"));
    }
}
