//! `scoopnet diagnose`: why a model plans as well or as badly as it does, measured.
//!
//! CEM can only pick what its model ranks best, so a model that predicts the typical action
//! well can still plan badly: what matters is how it ranks the few actions that truly help.
//! Along trajectories toward a goal (driven by CEM over the heuristic, so the states are ones
//! a planner meets; [`DiagnoseSpec::drive`] picks another model, to see the states that
//! model's own plans lead to), every state gets the same random candidate actions; the
//! simulator says what each truly does (a copy of the tray, stepped), and every model scores
//! them. Per model:
//!
//! - how its scores rank the candidates against the truth (Spearman's correlation);
//! - of the candidates that truly lower the error, the share it ranks in its top `top`;
//! - the overlap of its top `top` with the truly best `top`;
//! - the true change in error of its best-scored candidate, and of its own CEM search's pick.
//!
//! A model that ranks well but whose CEM pick is poor points at the planner; one whose best
//! candidate is already poor points at the model; one whose candidates hold few improving
//! actions at all points at the action space or the goal. The models see the true height-map
//! (this is about the model, not perception); errors are the region error with spill.
//!
//! The two samplers of CEM's first iteration are measured side by side: the share of truly
//! improving candidates among uniform draws and among guided ones (drawn from the transport
//! plan toward the goal), the best of each set, and each model's CEM pick with each sampler.
//!
//! Two variants of the models can be diagnosed beside them: the nets with their predicted
//! changes made to conserve the tray's volume ([`DiagnoseSpec::conserve_mass`]; a net's
//! predicted change in volume is otherwise scored as spill or as media from nowhere), and the
//! mean of several models' predictions ([`DiagnoseSpec::ensemble`]). With the oracle comes
//! `oracle-2cm`, the simulator seen through the pooled 2 cm planning grid of the CPU nets
//! ([`Coarsened`]): what a pooled net could at best do, so a net's error splits into the
//! grid's and its own.

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;

use anyhow::Context as _;
use scoopnet_models::grid::Coarsened;
use scoopnet_models::{ConserveVolume, Dynamics, Prediction};

use crate::experiment::eval::ORACLE_ON_PLANNING_GRID;
use scoopnet_planner::metrics::region_error_mm;
use scoopnet_planner::proposals::propose;
use scoopnet_planner::{
    ActionSpace, CemConfig, LoadedModel, ModelChoice, Proposals, Scorer, plan, prediction_scores,
    worst_view_scores,
};
use scoopnet_world::{Goal, HeightMap, ScoopDump, SimConfig, SimRng, Simulator};
use serde::{Deserialize, Serialize};

/// What to diagnose on.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DiagnoseSpec {
    /// Trajectories, each from its own fresh tray.
    pub trajectories: usize,
    /// States taken along each trajectory (the first is the fresh tray).
    pub states_per_trajectory: usize,
    /// Actions of CEM over the `drive` model (at the default settings, whatever `cem` is)
    /// between two states.
    pub stride: usize,
    /// The model whose CEM plans drive the trajectories (a net's weights come from the
    /// `weights` folder, as the diagnosed nets' do).
    #[serde(default = "heuristic")]
    pub drive: ModelChoice,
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
    /// The nets' predicted changes rescaled so that they move media without making or losing
    /// any ([`ConserveVolume`]).
    #[serde(default)]
    pub conserve_mass: bool,
    /// When it names two or more dynamics models, the mean of their predictions is diagnosed
    /// too, as one more model (`mean(a+b)`).
    #[serde(default)]
    pub ensemble: Vec<EnsembleMember>,
}

/// One model of an ensemble: a model, and for a net the folder its weights are in (default:
/// the `weights` folder's `<model>/`), so that nets of one kind trained with different seeds
/// can be averaged. Written `model` or `model=DIR`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnsembleMember {
    pub model: ModelChoice,
    #[serde(default)]
    pub weights: Option<PathBuf>,
}

impl FromStr for EnsembleMember {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (name, weights) = match s.split_once('=') {
            Some((name, dir)) if !dir.is_empty() => (name, Some(PathBuf::from(dir))),
            Some(_) => return Err(format!("{s:?}: `model=DIR` needs a folder after `=`")),
            None => (s, None),
        };
        let model = ModelChoice::from_name(name).ok_or_else(|| {
            let names: Vec<&str> = ModelChoice::ALL.iter().map(|m| m.name()).collect();
            format!("{name:?} is not a model (one of {})", names.join(", "))
        })?;
        Ok(Self { model, weights })
    }
}

impl EnsembleMember {
    /// The row name of an ensemble of `members`: `mean(a+b)`, or `mean(3× single)` when they
    /// are all one kind.
    fn ensemble_name(members: &[EnsembleMember]) -> String {
        let first = members[0].model;
        if members.iter().all(|m| m.model == first) {
            format!("mean({}× {})", members.len(), first.name())
        } else {
            let names: Vec<&str> = members.iter().map(|m| m.model.name()).collect();
            format!("mean({})", names.join("+"))
        }
    }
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

/// The mean of several dynamics models' predictions.
struct Mean {
    name: String,
    members: Vec<Arc<dyn Dynamics>>,
}

impl Dynamics for Mean {
    fn name(&self) -> &str {
        &self.name
    }

    fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
        let all: Vec<Vec<Prediction>> = self
            .members
            .iter()
            .map(|m| m.predict(state, actions))
            .collect();
        let w = 1.0 / self.members.len() as f32;
        (0..actions.len())
            .map(|i| {
                let mut next = all[0][i].next.clone();
                for (k, h) in next.heights_mm_mut().iter_mut().enumerate() {
                    *h = all.iter().map(|p| p[i].next.heights_mm()[k]).sum::<f32>() * w;
                }
                Prediction {
                    next,
                    after_scoop: None,
                }
            })
            .collect()
    }
}

fn heuristic() -> ModelChoice {
    ModelChoice::Heuristic
}

impl Default for DiagnoseSpec {
    fn default() -> Self {
        let cem = CemConfig::default();
        Self {
            trajectories: 4,
            states_per_trajectory: 5,
            stride: 10,
            drive: ModelChoice::Heuristic,
            candidates: 512,
            top: cem.elites,
            cem,
            seed: 1,
            deadband_mm: 0.0,
            conserve_mass: false,
            ensemble: Vec::new(),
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
    /// True change in error of its own CEM search's pick with uniform proposals, mm.
    pub cem_change_mm: f64,
    /// Share of states where the CEM pick makes the error worse.
    pub cem_worse_share: f64,
    /// The same with guided proposals (`spec.cem` otherwise).
    #[serde(default)]
    pub cem_guided_change_mm: Option<f64>,
    #[serde(default)]
    pub cem_guided_worse_share: Option<f64>,
    /// Mean |predicted − true| tray volume after a candidate, cm³ (dynamics models only): a
    /// net's volume error is scored as spill or as media from nowhere.
    #[serde(default)]
    pub volume_error_cm3: Option<f64>,
    /// Mean predicted − true tray volume after a candidate, cm³ (dynamics models only): below
    /// 0, the model loses media the simulator keeps, and the planner scores that as spill.
    #[serde(default)]
    pub volume_bias_cm3: Option<f64>,
    /// Mean L1 between its predicted and the true tray after a candidate, mm (dynamics
    /// models only): the 1-step error on the states and actions a planner weighs.
    #[serde(default)]
    pub prediction_l1_mm: Option<f64>,
    /// Mean predicted − true error after the truly improving candidates, mm (dynamics models
    /// only): above 0, the model underrates the actions that help.
    #[serde(default)]
    pub bias_improving_mm: Option<f64>,
    /// The same over the other candidates: below 0, the model overrates the ones that do not.
    #[serde(default)]
    pub bias_other_mm: Option<f64>,
    /// Mean volume a prediction moves where its action cannot reach, cm³ (dynamics models
    /// only; |predicted − state| summed outside [`scoopnet_models::Reach`]): the simulator
    /// moves almost none there, so this is change a model invents far from the spoon.
    #[serde(default)]
    pub out_of_reach_cm3: Option<f64>,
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
    /// Mean share of the random candidates that truly spill media (over 0.5 cm³).
    #[serde(default)]
    pub spilling_share: f64,
    /// The same three for each sampler's candidates (uniform: the ones above; guided: as many
    /// drawn from the transport plan, CEM's first iteration without its uniform share).
    #[serde(default)]
    pub samplers: Vec<SamplerDiagnosis>,
    pub models: Vec<ModelDiagnosis>,
}

/// What one sampler's candidates hold, as means over the states.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SamplerDiagnosis {
    pub sampler: Proposals,
    /// Share of its candidates that truly lower the error.
    pub improving_share: f64,
    /// True change of its best candidate, mm.
    pub best_change_mm: f64,
    /// Share that truly spill (over 0.5 cm³).
    pub spilling_share: f64,
}

/// Sums toward a [`SamplerDiagnosis`].
#[derive(Default)]
struct SamplerTally {
    improving: f64,
    best: f64,
    spilling: f64,
}

impl SamplerTally {
    fn add(&mut self, truth: &Truth) {
        let n = truth.after_mm.len().max(1) as f64;
        let change: Vec<f64> = truth.after_mm.iter().map(|a| a - truth.before_mm).collect();
        self.improving += change.iter().filter(|&&c| c < 0.0).count() as f64 / n;
        self.best += change.iter().copied().fold(f64::INFINITY, f64::min);
        self.spilling += truth.spilled_cm3.iter().filter(|&&v| v > 0.5).count() as f64 / n;
    }

    fn finish(&self, sampler: Proposals, states: f64) -> SamplerDiagnosis {
        SamplerDiagnosis {
            sampler,
            improving_share: self.improving / states,
            best_change_mm: self.best / states,
            spilling_share: self.spilling / states,
        }
    }
}

/// What each candidate truly does at one state.
struct Truth {
    before_mm: f64,
    /// Error with spill after each candidate, mm.
    after_mm: Vec<f64>,
    /// The tray after each candidate.
    after: Vec<HeightMap>,
    /// What each candidate spills, cm³.
    spilled_cm3: Vec<f64>,
}

fn truth(sim: &Simulator, goal: &Goal, actions: &[ScoopDump]) -> anyhow::Result<Truth> {
    let error = |sim: &Simulator| region_error_mm(&sim.height_map(), goal, sim.tray().spilled_cm3);
    let mut out = Truth {
        before_mm: error(sim),
        after_mm: Vec::with_capacity(actions.len()),
        after: Vec::with_capacity(actions.len()),
        spilled_cm3: Vec::with_capacity(actions.len()),
    };
    for a in actions {
        let mut copy = sim.clone();
        copy.step(a)?;
        out.after_mm.push(error(&copy));
        out.after.push(copy.height_map());
        out.spilled_cm3
            .push(copy.tray().spilled_cm3 - sim.tray().spilled_cm3);
    }
    Ok(out)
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
    cem_guided_change: f64,
    cem_guided_worse: usize,
    volume_error: Option<f64>,
    volume_bias: f64,
    prediction_l1: f64,
    /// Sums of predicted − true error after the improving and the other candidates.
    bias_improving: f64,
    bias_other: f64,
    out_of_reach: f64,
}

/// One diagnosed model: a loaded model or an ensemble of them.
struct Row {
    name: String,
    /// A net, or an ensemble with a net in it (what the net-only variants apply to).
    net: bool,
    model: LoadedModel,
}

/// Diagnoses `models` (loaded from `weights/<model>` for the nets) toward `goal`.
pub fn diagnose(
    config: &SimConfig,
    goal: &Goal,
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
    let reach = scoopnet_models::Reach::for_config(config);
    let loaded: Vec<(ModelChoice, LoadedModel)> = models
        .iter()
        .map(|&m| {
            let dir = weights.map(|w| w.join(m.name()));
            m.load(config, spec.seed, dir.as_deref())
                .map(|l| (m, l))
                .with_context(|| format!("loading the {} model", m.name()))
        })
        .collect::<anyhow::Result<_>>()?;
    let mut scored: Vec<Row> = loaded
        .iter()
        .filter(|(_, l)| l.scorer().is_some())
        .map(|(m, l)| Row {
            name: m.name().to_string(),
            net: m.is_net(),
            model: l.clone(),
        })
        .collect();
    if spec.ensemble.len() >= 2 {
        let members = spec
            .ensemble
            .iter()
            .map(|member| {
                let m = member.model;
                let dir = member
                    .weights
                    .clone()
                    .or_else(|| weights.map(|w| w.join(m.name())));
                let loaded = m
                    .load(config, spec.seed, dir.as_deref())
                    .with_context(|| format!("loading the ensemble's {} model", m.name()))?;
                match loaded {
                    LoadedModel::Dynamics(d) => Ok(d),
                    _ => anyhow::bail!(
                        "an ensemble averages predicted states, so it takes dynamics models \
                         only, not {}",
                        m.name()
                    ),
                }
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let name = EnsembleMember::ensemble_name(&spec.ensemble);
        scored.push(Row {
            net: spec.ensemble.iter().any(|m| m.model.is_net()),
            model: LoadedModel::Dynamics(Arc::new(Mean {
                name: name.clone(),
                members,
            })),
            name,
        });
    }
    // The oracle seen through the CPU nets' pooled planning grid, as in the multi-step test:
    // the part of a pooled net's error that is the grid's, not the net's.
    if let Some((_, LoadedModel::Dynamics(oracle))) =
        loaded.iter().find(|(m, _)| *m == ModelChoice::Oracle)
    {
        scored.push(Row {
            name: ORACLE_ON_PLANNING_GRID.to_string(),
            net: false,
            model: LoadedModel::Dynamics(Arc::new(Coarsened::new(
                ORACLE_ON_PLANNING_GRID,
                oracle.clone(),
                scoopnet_models::nets::NetConfig::cpu().pool,
            ))),
        });
    }
    // The trajectories are the same whatever CEM settings are diagnosed.
    let drive_dir = weights.map(|w| w.join(spec.drive.name()));
    let driver = spec
        .drive
        .load(config, spec.seed, drive_dir.as_deref())
        .with_context(|| {
            format!(
                "loading the {} model to drive the trajectories",
                spec.drive.name()
            )
        })?;
    let (drive, mut drive_rng) = (
        CemConfig::default(),
        SimRng::seed_from_u64(spec.seed ^ 0xD1A6),
    );
    let space = ActionSpace::for_config(config);
    let bounds = space.bounds;
    let total = spec.trajectories * spec.states_per_trajectory;
    let mut guided_tally = SamplerTally::default();
    let mut tallies: Vec<Tally> = scored.iter().map(|_| Tally::default()).collect();
    // Per state, at most `top` improving candidates can be in a top `top`.
    let (mut states, mut improving_possible) = (0usize, 0usize);
    let (mut state_error, mut improving_share, mut best_change) = (0.0, 0.0, 0.0);
    let mut spilling_share = 0.0;
    let (mut improving_total, mut candidates_total) = (0usize, 0usize);
    let mut rng = SimRng::seed_from_u64(spec.seed);
    for t in 0..spec.trajectories {
        let mut sim = Simulator::new(config.clone(), rng.next_u64());
        for s in 0..spec.states_per_trajectory {
            if s > 0 {
                for _ in 0..spec.stride {
                    let state = sim.height_map();
                    let action =
                        driver.next_action(&state, goal, &space, &drive, &mut drive_rng)?;
                    sim.step(&action)?;
                }
            }
            let state = sim.height_map();
            let candidates: Vec<ScoopDump> = (0..spec.candidates)
                .map(|_| bounds.sample(&mut rng))
                .collect();
            let truth = truth(&sim, goal, &candidates)?;
            let guided = propose(
                &state,
                goal,
                &space,
                Proposals::Guided,
                1.0,
                spec.candidates,
                &mut rng,
            );
            guided_tally.add(&self::truth(&sim, goal, &guided)?);
            let change: Vec<f64> = truth.after_mm.iter().map(|a| a - truth.before_mm).collect();
            let improving: Vec<usize> = (0..change.len()).filter(|&i| change[i] < 0.0).collect();
            let best_true = lowest(&change, spec.top);
            states += 1;
            state_error += truth.before_mm;
            improving_share += improving.len() as f64 / change.len() as f64;
            spilling_share +=
                truth.spilled_cm3.iter().filter(|&&v| v > 0.5).count() as f64 / change.len() as f64;
            improving_possible += improving.len().min(spec.top);
            improving_total += improving.len();
            candidates_total += change.len();
            best_change += change[best_true[0]];
            for (row, tally) in scored.iter().zip(&mut tallies) {
                let (banded, conserved);
                let (scorer, scores) = match row.model.scorer().expect("filtered to scored models")
                {
                    Scorer::Dynamics(mut model) => {
                        if row.net && spec.deadband_mm > 0.0 {
                            banded = Deadband {
                                inner: model,
                                mm: spec.deadband_mm,
                            };
                            model = &banded;
                        }
                        if row.net && spec.conserve_mass {
                            conserved = ConserveVolume::new(model);
                            model = &conserved;
                        }
                        let predictions = model.predict(&state, &candidates);
                        let (mut volume_error, mut volume_bias, mut l1) = (0.0, 0.0, 0.0);
                        let mut out_of_reach = 0.0;
                        for ((p, after), action) in
                            predictions.iter().zip(&truth.after).zip(&candidates)
                        {
                            let bias = p.next.volume_cm3() - after.volume_cm3();
                            volume_error += bias.abs();
                            volume_bias += bias;
                            l1 += p.next.mean_abs_diff_mm(after);
                            out_of_reach += reach.moved_outside_cm3(&state, action, &p.next);
                        }
                        let k = predictions.len() as f64;
                        tally.out_of_reach += out_of_reach / k;
                        *tally.volume_error.get_or_insert(0.0) += volume_error / k;
                        tally.volume_bias += volume_bias / k;
                        tally.prediction_l1 += l1 / k;
                        // A pessimistic ensemble ranks by its worst member, as the planner does.
                        let scores = if model.views() == 1 {
                            prediction_scores(&state, goal, &predictions)
                        } else {
                            worst_view_scores(
                                &state,
                                goal,
                                &model.predict_views(&state, &candidates),
                            )
                        };
                        for (i, (p, t)) in scores.iter().zip(&truth.after_mm).enumerate() {
                            if change[i] < 0.0 {
                                tally.bias_improving += p - t;
                            } else {
                                tally.bias_other += p - t;
                            }
                        }
                        (Scorer::Dynamics(model), scores)
                    }
                    scorer => (scorer, scorer.score(&state, goal, &candidates)),
                };
                tally.correlation += spearman(&scores, &truth.after_mm);
                let top = lowest(&scores, spec.top);
                tally.improving_found += top.iter().filter(|i| change[**i] < 0.0).count();
                tally.overlap +=
                    top.iter().filter(|i| best_true.contains(i)).count() as f64 / spec.top as f64;
                tally.pick_change += change[top[0]];
                tally.pick_worse += usize::from(change[top[0]] > 0.0);
                for proposals in Proposals::ALL {
                    let cem = CemConfig {
                        proposals,
                        ..spec.cem.clone()
                    };
                    let mut cem_rng = SimRng::seed_from_u64(spec.seed ^ ((states as u64) << 8));
                    let picked = plan(&state, goal, scorer, &space, &cem, &mut cem_rng)
                        .with_context(|| format!("CEM over the {} model", row.name))?
                        .action;
                    let change = truth_of(&sim, goal, &picked)? - truth.before_mm;
                    let (sum, worse) = match proposals {
                        Proposals::Uniform => (&mut tally.cem_change, &mut tally.cem_worse),
                        Proposals::Guided => {
                            (&mut tally.cem_guided_change, &mut tally.cem_guided_worse)
                        }
                    };
                    *sum += change;
                    *worse += usize::from(change > 0.0);
                }
            }
            progress(t * spec.states_per_trajectory + s + 1, total);
        }
    }
    let n = states.max(1) as f64;
    let models = scored
        .iter()
        .zip(&tallies)
        .map(|(row, t)| ModelDiagnosis {
            model: row.name.clone(),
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
            cem_guided_change_mm: Some(t.cem_guided_change / n),
            cem_guided_worse_share: Some(t.cem_guided_worse as f64 / n),
            volume_error_cm3: t.volume_error.map(|v| v / n),
            volume_bias_cm3: t.volume_error.map(|_| t.volume_bias / n),
            prediction_l1_mm: t.volume_error.map(|_| t.prediction_l1 / n),
            bias_improving_mm: t
                .volume_error
                .map(|_| t.bias_improving / improving_total.max(1) as f64),
            bias_other_mm: t
                .volume_error
                .map(|_| t.bias_other / (candidates_total - improving_total).max(1) as f64),
            out_of_reach_cm3: t.volume_error.map(|_| t.out_of_reach / n),
        })
        .collect();
    Ok(Diagnosis {
        spec: spec.clone(),
        states,
        state_error_mm: state_error / n,
        improving_share: improving_share / n,
        best_change_mm: best_change / n,
        spilling_share: spilling_share / n,
        samplers: vec![
            SamplerDiagnosis {
                sampler: Proposals::Uniform,
                improving_share: improving_share / n,
                best_change_mm: best_change / n,
                spilling_share: spilling_share / n,
            },
            guided_tally.finish(Proposals::Guided, n),
        ],
        models,
    })
}

fn truth_of(sim: &Simulator, goal: &Goal, action: &ScoopDump) -> anyhow::Result<f64> {
    Ok(truth(sim, goal, std::slice::from_ref(action))?.after_mm[0])
}

impl Diagnosis {
    /// The samplers side by side, a Markdown table and a blank line (empty for a diagnosis
    /// made before they were measured).
    fn sampler_table(&self) -> String {
        if self.samplers.is_empty() {
            return String::new();
        }
        let mut md = String::from(
            "| sampler | truly improving | truly best, mm | spilling |\n| --- | ---: | ---: | ---: |\n",
        );
        for s in &self.samplers {
            md.push_str(&format!(
                "| {} | {:.1} % | {:+.3} | {:.1} % |\n",
                s.sampler,
                100.0 * s.improving_share,
                s.best_change_mm,
                100.0 * s.spilling_share
            ));
        }
        md.push('\n');
        md
    }

    /// The diagnosis as a Markdown table.
    pub fn table(&self) -> String {
        let mut md = format!(
            "{} states (mean region error with spill {:.2} mm), {} random candidates each: {:.1} % of \
             them truly improve, {:.1} % spill; the truly best changes the error by {:+.3} mm.{}{}\n\n\
             {}\
             | model | rank corr. | improving in its top {} | top-{} overlap | its best candidate, mm | worse | its CEM pick (uniform), mm | worse | its CEM pick (guided), mm | worse | 1-step L1, mm | volume error, cm³ | volume bias, cm³ | bias on improving, mm | bias on others, mm | moved out of reach, cm³ |\n\
             | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n",
            self.states,
            self.state_error_mm,
            self.spec.candidates,
            100.0 * self.improving_share,
            100.0 * self.spilling_share,
            self.best_change_mm,
            if self.spec.drive == ModelChoice::Heuristic {
                String::new()
            } else {
                format!(
                    " The trajectories follow the {} model's plans.",
                    self.spec.drive.name()
                )
            },
            if self.spec.conserve_mass {
                " The nets' predictions conserve the tray's volume."
            } else {
                ""
            },
            self.sampler_table(),
            self.spec.top,
            self.spec.top,
        );
        for m in &self.models {
            md.push_str(&format!(
                "| {} | {:.3} | {:.0} % | {:.0} % | {:+.3} | {:.0} % | {:+.3} | {:.0} % | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                m.model,
                m.rank_correlation,
                100.0 * m.improving_recall,
                100.0 * m.top_overlap,
                m.pick_change_mm,
                100.0 * m.pick_worse_share,
                m.cem_change_mm,
                100.0 * m.cem_worse_share,
                m.cem_guided_change_mm
                    .map_or_else(|| "–".to_string(), |v| format!("{v:+.3}")),
                m.cem_guided_worse_share
                    .map_or_else(|| "–".to_string(), |v| format!("{:.0} %", 100.0 * v)),
                m.prediction_l1_mm
                    .map_or_else(|| "–".to_string(), |v| format!("{v:.2}")),
                m.volume_error_cm3
                    .map_or_else(|| "–".to_string(), |v| format!("{v:.1}")),
                m.volume_bias_cm3
                    .map_or_else(|| "–".to_string(), |v| format!("{v:+.1}")),
                m.bias_improving_mm
                    .map_or_else(|| "–".to_string(), |v| format!("{v:+.3}")),
                m.bias_other_mm
                    .map_or_else(|| "–".to_string(), |v| format!("{v:+.3}")),
                m.out_of_reach_cm3
                    .map_or_else(|| "–".to_string(), |v| format!("{v:.1}")),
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
            drive: ModelChoice::Heuristic,
            candidates: 64,
            top: 8,
            cem: CemConfig {
                iterations: 2,
                ..CemConfig::with_candidates(32)
            },
            seed: 3,
            deadband_mm: 0.0,
            conserve_mass: false,
            ensemble: vec!["oracle".parse().unwrap(), "heuristic".parse().unwrap()],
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
        // Guided proposals hold more candidates that truly help than uniform draws do.
        let (uniform, guided) = (&d.samplers[0], &d.samplers[1]);
        assert_eq!(
            (uniform.sampler, guided.sampler),
            (Proposals::Uniform, Proposals::Guided)
        );
        assert!(
            guided.improving_share > 2.0 * uniform.improving_share,
            "{d:?}"
        );
        assert!(d.models[0].cem_guided_change_mm.is_some());
        assert_eq!(
            d.models.len(),
            4,
            "the random policy scores nothing; the ensemble and the oracle on the 2 cm grid \
             are rows"
        );
        let oracle = &d.models[0];
        assert!(oracle.rank_correlation > 0.5, "{oracle:?}");
        assert!(oracle.pick_change_mm <= d.best_change_mm + 0.5, "{d:?}");
        // The oracle knows the tray's volume after each candidate but for its own draws of
        // the spill's noise.
        assert!(oracle.volume_error_cm3.unwrap() < 2.0, "{oracle:?}");
        assert!(oracle.volume_bias_cm3.unwrap().abs() < 2.0, "{oracle:?}");
        // The simulator moves almost nothing where the spoon cannot reach.
        assert!(oracle.out_of_reach_cm3.unwrap() < 1.0, "{oracle:?}");
        let heuristic = &d.models[1];
        assert!(
            oracle.prediction_l1_mm.unwrap() < heuristic.prediction_l1_mm.unwrap(),
            "{d:?}"
        );
        assert!(oracle.bias_improving_mm.unwrap().abs() < 0.2, "{oracle:?}");
        assert!(d.models[1].bias_other_mm.is_some());
        let mean = &d.models[2];
        assert_eq!(mean.model, "mean(oracle+heuristic)");
        // The 2 cm grid loses the detail finer than a block: the coarsened oracle is less
        // accurate than the oracle, still more than the heuristic, and keeps its volume.
        let coarse = &d.models[3];
        assert_eq!(coarse.model, "oracle-2cm");
        let l1 = |m: &ModelDiagnosis| m.prediction_l1_mm.unwrap();
        assert!(
            l1(oracle) < l1(coarse) && l1(coarse) < l1(heuristic),
            "{d:?}"
        );
        assert!(
            (coarse.volume_error_cm3.unwrap() - oracle.volume_error_cm3.unwrap()).abs() < 1.0,
            "{d:?}"
        );
        assert!(mean.rank_correlation > 0.0, "{mean:?}");
        assert!(d.table().contains("| oracle |"));
        assert!(d.table().contains("| mean(oracle+heuristic) |"));
    }

    #[test]
    fn the_drive_model_decides_the_states_and_the_table_names_it() {
        let config = SimConfig::default();
        let goal = scoopnet_goals::pile_task_goal(&config);
        let run = |drive| {
            let spec = DiagnoseSpec {
                trajectories: 1,
                states_per_trajectory: 2,
                stride: 4,
                drive,
                candidates: 8,
                top: 2,
                cem: CemConfig {
                    iterations: 1,
                    ..CemConfig::with_candidates(16)
                },
                ..DiagnoseSpec::default()
            };
            diagnose(
                &config,
                &goal,
                &[ModelChoice::Heuristic],
                None,
                &spec,
                &|_, _| {},
            )
            .unwrap()
        };
        let (planned, random) = (run(ModelChoice::Oracle), run(ModelChoice::Random));
        // The fresh tray is the same; after it, the oracle's plans lower the error and random
        // actions raise it.
        assert!(
            planned.state_error_mm < random.state_error_mm,
            "{} vs {}",
            planned.state_error_mm,
            random.state_error_mm
        );
        assert!(random.table().contains("follow the random model's plans"));
        assert!(
            !run(ModelChoice::Heuristic)
                .table()
                .contains("trajectories follow")
        );
    }

    #[test]
    fn ensemble_members_parse_with_and_without_a_folder_and_bad_ones_are_named() {
        let m: EnsembleMember = "single=/w/seed2".parse().unwrap();
        assert_eq!(m.model, ModelChoice::Single);
        assert_eq!(m.weights.as_deref(), Some(Path::new("/w/seed2")));
        let m: EnsembleMember = "scoop-dump".parse().unwrap();
        assert_eq!((m.model, m.weights), (ModelChoice::ScoopDump, None));
        let err = "singel".parse::<EnsembleMember>().unwrap_err();
        assert!(err.contains("\"singel\" is not a model"), "{err}");
        assert!("single=".parse::<EnsembleMember>().is_err());
        let three = vec![
            EnsembleMember {
                model: ModelChoice::Single,
                weights: None
            };
            3
        ];
        assert_eq!(EnsembleMember::ensemble_name(&three), "mean(3× single)");
    }
}
