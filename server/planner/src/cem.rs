//! Greedy CEM: propose N actions (most from the transport plan toward the goal, the rest
//! uniformly within bounds: [`crate::proposals`]), score them, keep the best K, fit a
//! diagonal Gaussian, resample N (clamped to bounds), for I iterations; return the best seen.

use crate::metrics::{predicted_spill_cm3, region_error_mm};
use crate::proposals::{ActionSpace, Proposals, propose_counted};
use scoopnet_models::{Dynamics, Prediction, Value};
use scoopnet_world::{Goal, HeightMap, ScoopDump, SimRng};
use serde::{Deserialize, Serialize};

/// CEM settings. The defaults are what `scoopnet plan` uses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CemConfig {
    /// N: candidates per iteration. Default 128.
    pub candidates: usize,
    /// K: the best candidates the Gaussian is fitted to. Default 16.
    pub elites: usize,
    /// I: iterations. Default 3.
    pub iterations: usize,
    /// The Gaussian's σ never drops below this fraction of a parameter's range. Default 0.02.
    pub min_std_fraction: f64,
    /// Where the first iteration's candidates come from. Default guided.
    pub proposals: Proposals,
    /// With guided proposals, the share of the first iteration drawn from the transport plan
    /// (the rest uniform). Default 0.75.
    pub guided_fraction: f64,
    /// A short receding horizon (dynamics models only). Default: none (greedy, depth 1).
    pub lookahead: Lookahead,
}

/// A short receding horizon: the best first-step candidates of the search (the beam) are each
/// followed by a smaller search from their predicted next state, `depth − 1` steps deep, and
/// the first step whose line ends lowest is taken. Only dynamics models predict a next state,
/// so a value model plans greedily whatever this says.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Lookahead {
    /// Steps looked at: 1 (greedy, the default) to 3.
    pub depth: usize,
    /// First-step candidates followed.
    pub beam: usize,
    /// Each deeper search's candidates per iteration.
    pub candidates: usize,
    /// Each deeper search's iterations.
    pub iterations: usize,
}

impl Default for Lookahead {
    /// Greedy; at depth 2 a beam of 3 followed by searches of 48 × 2 (1.76× the greedy
    /// search's evaluations at the default N = 128, I = 3).
    fn default() -> Self {
        Self {
            depth: 1,
            beam: 3,
            candidates: 48,
            iterations: 2,
        }
    }
}

impl Default for CemConfig {
    fn default() -> Self {
        Self {
            candidates: 128,
            elites: 16,
            iterations: 3,
            min_std_fraction: 0.02,
            proposals: Proposals::Guided,
            guided_fraction: 0.75,
            lookahead: Lookahead::default(),
        }
    }
}

/// Bad CEM settings, naming the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("cem.{field}: {reason}")]
pub struct CemError {
    pub field: &'static str,
    pub reason: String,
}

impl CemConfig {
    /// The paper's search: candidates drawn uniformly (no transport plan), greedy. What data
    /// collection uses, so that its phase-1 data stays the paper's.
    pub fn paper() -> Self {
        Self {
            proposals: Proposals::Uniform,
            ..Self::default()
        }
    }

    /// The defaults with `candidates` per iteration and the elites scaled to match (N / 8,
    /// at least 2, as 16 of 128 by default).
    pub fn with_candidates(candidates: usize) -> Self {
        Self {
            candidates,
            elites: (candidates / 8).max(2),
            ..Self::default()
        }
    }

    /// The model evaluations a search with these settings makes: N × I, and with a lookahead
    /// the beam's predictions and each of its deeper searches ([`Plan::evaluated`]).
    pub fn evaluations(&self) -> usize {
        let first = self.candidates.saturating_mul(self.iterations);
        let ahead = &self.lookahead;
        let mut deeper = 0usize;
        for _ in 1..ahead.depth.min(3) {
            deeper = ahead.beam.saturating_mul(
                ahead
                    .candidates
                    .saturating_mul(ahead.iterations)
                    .saturating_add(deeper)
                    .saturating_add(1),
            );
        }
        first.saturating_add(deeper)
    }

    pub fn validate(&self) -> Result<(), CemError> {
        let fail = |field, reason: String| Err(CemError { field, reason });
        let within = |field, value: usize, lo: usize, hi: usize| {
            if (lo..=hi).contains(&value) {
                Ok(())
            } else {
                fail(field, format!("must be in [{lo}, {hi}], got {value}"))
            }
        };
        within("candidates", self.candidates, 1, 65_536)?;
        if self.elites == 0 || self.elites > self.candidates {
            return fail(
                "elites",
                format!(
                    "must be in [1, candidates = {}], got {}",
                    self.candidates, self.elites
                ),
            );
        }
        within("iterations", self.iterations, 1, 100)?;
        if !(self.min_std_fraction.is_finite() && (0.0..=1.0).contains(&self.min_std_fraction)) {
            return fail(
                "min_std_fraction",
                format!("must be in [0, 1], got {}", self.min_std_fraction),
            );
        }
        if !(self.guided_fraction.is_finite() && (0.0..=1.0).contains(&self.guided_fraction)) {
            return fail(
                "guided_fraction",
                format!("must be in [0, 1], got {}", self.guided_fraction),
            );
        }
        let ahead = &self.lookahead;
        within("lookahead.depth", ahead.depth, 1, 3)?;
        within("lookahead.beam", ahead.beam, 1, 16)?;
        within("lookahead.candidates", ahead.candidates, 2, 4096)?;
        within("lookahead.iterations", ahead.iterations, 1, 10)?;
        Ok(())
    }
}

/// What scores a candidate: lower is better.
#[derive(Clone, Copy)]
pub enum Scorer<'a> {
    /// The predicted region error with spill, mm ([`region_error_mm`]): mean |predicted next
    /// state − goal| over the goal's region plus the predicted spill
    /// ([`predicted_spill_cm3`]) spread over it; a model of several views (a pessimistic
    /// ensemble) scores each candidate by its worst ([`worst_view_scores`]).
    Dynamics(&'a dyn Dynamics),
    /// The value model's output (predicted change in error to the goal; it sees the goal's
    /// heights, not its region).
    Value(&'a dyn Value),
}

impl Scorer<'_> {
    /// Each candidate's score (lower is better), as CEM ranks them.
    pub fn score(&self, state: &HeightMap, goal: &Goal, actions: &[ScoopDump]) -> Vec<f64> {
        match self {
            Scorer::Dynamics(model) => {
                worst_view_scores(state, goal, &model.predict_views(state, actions))
            }
            Scorer::Value(model) => model
                .score(state, &goal.map, actions)
                .into_iter()
                .map(f64::from)
                .collect(),
        }
    }
}

/// A dynamics model's scores of its predictions from `state` (what [`Scorer::score`] ranks):
/// each prediction's region error with spill to `goal`, its predicted spill counted.
pub fn prediction_scores(state: &HeightMap, goal: &Goal, predictions: &[Prediction]) -> Vec<f64> {
    predictions
        .iter()
        .map(|p| region_error_mm(&p.next, goal, predicted_spill_cm3(state, &p.next)))
        .collect()
}

/// Each candidate's worst score over a model's views of its outcome
/// ([`Dynamics::predict_views`]): for a model of one view, [`prediction_scores`].
pub fn worst_view_scores(state: &HeightMap, goal: &Goal, views: &[Vec<Prediction>]) -> Vec<f64> {
    let mut views = views.iter().map(|v| prediction_scores(state, goal, v));
    let mut worst = views.next().unwrap_or_default();
    for scores in views {
        for (w, s) in worst.iter_mut().zip(scores) {
            *w = w.max(s);
        }
    }
    worst
}

/// The chosen action and how the search went.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Plan {
    pub action: ScoopDump,
    /// Its score: for dynamics models the predicted error with spill in mm (the action's own
    /// predicted spill; what has already spilled is the same for every candidate), the value
    /// for value models.
    pub score_mm: f64,
    /// Best score after each iteration (non-increasing).
    pub iteration_best: Vec<f64>,
    /// Candidates scored in all.
    pub evaluated: usize,
    /// The best candidates seen, best first (`top` of [`plan_top`]; just the chosen action for
    /// [`plan`]), each with its score.
    pub top: Vec<(ScoopDump, f64)>,
    /// Which sampler proposed the chosen action.
    pub proposer: Proposer,
}

/// Where a CEM candidate came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Proposer {
    /// The first iteration's draws from the transport plan toward the goal.
    Guided,
    /// The first iteration's uniform draws within bounds.
    Uniform,
    /// A later iteration's draw from the Gaussian fitted to the elites.
    Refit,
}

impl Proposer {
    pub fn name(self) -> &'static str {
        match self {
            Proposer::Guided => "guided",
            Proposer::Uniform => "uniform",
            Proposer::Refit => "refit",
        }
    }
}

/// Plans one action from `state` towards `goal`.
pub fn plan(
    state: &HeightMap,
    goal: &Goal,
    scorer: Scorer<'_>,
    space: &ActionSpace,
    config: &CemConfig,
    rng: &mut SimRng,
) -> Result<Plan, CemError> {
    plan_top(state, goal, scorer, space, config, rng, 1)
}

/// As [`plan`], and keeps the `top` best candidates seen over all iterations (an operator's
/// preview shows them side by side). The search itself is the same: the same seed picks the
/// same action whatever `top` is.
pub fn plan_top(
    state: &HeightMap,
    goal: &Goal,
    scorer: Scorer<'_>,
    space: &ActionSpace,
    config: &CemConfig,
    rng: &mut SimRng,
    top: usize,
) -> Result<Plan, CemError> {
    let never = |_: usize| false;
    let plan = plan_cancellable(state, goal, scorer, space, config, rng, top, &never)?;
    Ok(plan.expect("never cancelled"))
}

#[cfg(test)]
mod lookahead_tests {
    use super::*;
    use scoopnet_models::Oracle;
    use scoopnet_world::{SimConfig, Simulator};

    #[test]
    fn a_lookahead_counts_every_evaluation_and_picks_a_first_step_from_its_beam() {
        let config = SimConfig::default();
        let space = ActionSpace::for_config(&config);
        let state = Simulator::new(config.clone(), 1).height_map();
        let goal = scoopnet_goals::pile_task_goal(&config);
        let oracle = Oracle::new(config.clone(), 2);
        let cem = CemConfig {
            candidates: 24,
            elites: 4,
            iterations: 2,
            lookahead: Lookahead {
                depth: 2,
                beam: 3,
                candidates: 8,
                iterations: 1,
            },
            ..CemConfig::default()
        };
        let greedy = CemConfig {
            lookahead: Lookahead::default(),
            ..cem.clone()
        };
        let scorer = Scorer::Dynamics(&oracle);
        let rng = || SimRng::seed_from_u64(5);
        let ahead = plan_top(&state, &goal, scorer, &space, &cem, &mut rng(), 3).unwrap();
        let first = plan_top(&state, &goal, scorer, &space, &greedy, &mut rng(), 3).unwrap();
        // 24 × 2 first-step candidates, the beam of 3 predicted, 3 searches of 8 × 1.
        assert_eq!(ahead.evaluated, 48 + 3 + 3 * 8);
        assert_eq!(cem.evaluations(), ahead.evaluated);
        assert_eq!(greedy.evaluations(), 48);
        let beam: Vec<ScoopDump> = first.top.iter().map(|(a, _)| *a).collect();
        assert!(
            beam.contains(&ahead.action),
            "the pick is one of the greedy beam"
        );
        // Two steps deep, the line ends lower than one step can.
        assert!(
            ahead.score_mm < first.score_mm,
            "{} vs {}",
            ahead.score_mm,
            first.score_mm
        );
        assert!(ahead.top.windows(2).all(|w| w[0].1 <= w[1].1));
    }
}

/// Candidates scored per model call when a search may be cancelled: the cancellation is
/// checked between such batches, so a cancelled search stops within one batch (a fraction of
/// a second for the nets on two cores). The default N = 128 is one batch, as in [`plan`].
pub const CANCEL_CHECK_CANDIDATES: usize = 256;

/// As [`plan_top`], calling `watch` before each batch of [`CANCEL_CHECK_CANDIDATES`] with the
/// number of candidates scored so far (of `config.candidates * config.iterations`, so a caller
/// can show progress): `Ok(None)` once it answers `true` (cancelled). The same seed gives the
/// same plan as [`plan_top`] when it runs to the end.
#[allow(clippy::too_many_arguments)]
pub fn plan_cancellable(
    state: &HeightMap,
    goal: &Goal,
    scorer: Scorer<'_>,
    space: &ActionSpace,
    config: &CemConfig,
    rng: &mut SimRng,
    top: usize,
    watch: &dyn Fn(usize) -> bool,
) -> Result<Option<Plan>, CemError> {
    config.validate()?;
    match scorer {
        Scorer::Dynamics(model) if config.lookahead.depth > 1 => {
            look_ahead(state, goal, model, space, config, rng, top, watch)
        }
        _ => Ok(search(state, goal, scorer, space, config, rng, top, watch)?.map(|(p, _)| p)),
    }
}

/// The greedy search (module docs) behind [`plan_cancellable`], and who proposed each of
/// its `top`.
#[allow(clippy::too_many_arguments)]
fn search(
    state: &HeightMap,
    goal: &Goal,
    scorer: Scorer<'_>,
    space: &ActionSpace,
    config: &CemConfig,
    rng: &mut SimRng,
    top: usize,
    watch: &dyn Fn(usize) -> bool,
) -> Result<Option<(Plan, Vec<Proposer>)>, CemError> {
    let bounds = &space.bounds;
    let keep = top.max(1);
    let mut kept: Vec<(ScoopDump, f64, Proposer)> = Vec::with_capacity(keep * 2);
    let (mut candidates, guided) = propose_counted(
        state,
        goal,
        space,
        config.proposals,
        config.guided_fraction,
        config.candidates,
        rng,
    );
    let origin = |iteration: usize, k: usize| match (iteration, k < guided) {
        (0, true) => Proposer::Guided,
        (0, false) => Proposer::Uniform,
        _ => Proposer::Refit,
    };
    let mut best: Option<(f64, ScoopDump, Proposer)> = None;
    let mut iteration_best = Vec::with_capacity(config.iterations);
    let mut evaluated = 0;
    for iteration in 0..config.iterations {
        let mut scores = Vec::with_capacity(candidates.len());
        for batch in candidates.chunks(CANCEL_CHECK_CANDIDATES) {
            if watch(evaluated) {
                return Ok(None);
            }
            scores.extend(scorer.score(state, goal, batch));
            evaluated += batch.len();
        }
        let mut order: Vec<usize> = (0..candidates.len()).collect();
        order.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
        let first = order[0];
        if best
            .as_ref()
            .is_none_or(|(score, _, _)| scores[first] < *score)
        {
            best = Some((scores[first], candidates[first], origin(iteration, first)));
        }
        kept.extend(
            order
                .iter()
                .take(keep)
                .map(|&k| (candidates[k], scores[k], origin(iteration, k))),
        );
        kept.sort_by(|a, b| a.1.total_cmp(&b.1));
        kept.dedup_by(|a, b| a.0 == b.0);
        kept.truncate(keep);
        iteration_best.push(best.as_ref().map(|b| b.0).unwrap_or(f64::INFINITY));
        if iteration + 1 == config.iterations {
            break;
        }
        // Fit a diagonal Gaussian to the elites and resample within bounds.
        let elites: Vec<[f64; 9]> = order[..config.elites]
            .iter()
            .map(|&k| candidates[k].to_array())
            .collect();
        let mut mean = [0.0; 9];
        let mut std = [0.0; 9];
        for p in 0..9 {
            mean[p] = elites.iter().map(|e| e[p]).sum::<f64>() / elites.len() as f64;
            let var =
                elites.iter().map(|e| (e[p] - mean[p]).powi(2)).sum::<f64>() / elites.len() as f64;
            std[p] = var
                .sqrt()
                .max(config.min_std_fraction * (bounds.hi[p] - bounds.lo[p]));
        }
        candidates = (0..config.candidates)
            .map(|_| {
                let mut values = [0.0; 9];
                for p in 0..9 {
                    values[p] = (mean[p] + std[p] * rng.normal()).clamp(bounds.lo[p], bounds.hi[p]);
                }
                ScoopDump::from_array(values)
            })
            .collect();
    }
    let (score_mm, action, proposer) = best.expect("at least one iteration ran");
    let proposers = kept.iter().map(|k| k.2).collect();
    Ok(Some((
        Plan {
            action,
            score_mm,
            iteration_best,
            evaluated: config.candidates * config.iterations,
            top: kept.into_iter().map(|(a, s, _)| (a, s)).collect(),
            proposer,
        },
        proposers,
    )))
}

/// [`Lookahead`]: the search's best `beam` first steps, each followed by a smaller search from
/// the model's prediction of where it leads; the first step of the lowest line wins. A line's
/// score is its last predicted state's region error, with every step's predicted spill.
#[allow(clippy::too_many_arguments)]
fn look_ahead(
    state: &HeightMap,
    goal: &Goal,
    model: &dyn Dynamics,
    space: &ActionSpace,
    config: &CemConfig,
    rng: &mut SimRng,
    top: usize,
    watch: &dyn Fn(usize) -> bool,
) -> Result<Option<Plan>, CemError> {
    let ahead = &config.lookahead;
    let scorer = Scorer::Dynamics(model);
    let Some((first, proposers)) =
        search(state, goal, scorer, space, config, rng, ahead.beam, watch)?
    else {
        return Ok(None);
    };
    let deeper = CemConfig {
        candidates: ahead.candidates,
        elites: (ahead.candidates / 8).max(2),
        iterations: ahead.iterations,
        lookahead: Lookahead {
            depth: ahead.depth - 1,
            ..ahead.clone()
        },
        ..config.clone()
    };
    let beam: Vec<ScoopDump> = first.top.iter().map(|(a, _)| *a).collect();
    let next_states = model.predict(state, &beam);
    let mut evaluated = first.evaluated + beam.len();
    let mut lines = Vec::with_capacity(beam.len());
    for (action, predicted) in beam.iter().zip(&next_states) {
        let spilled = predicted_spill_cm3(state, &predicted.next);
        let offset = evaluated;
        let watch_deeper = |n: usize| watch(offset + n);
        let Some(rest) = plan_cancellable(
            &predicted.next,
            goal,
            scorer,
            space,
            &deeper,
            rng,
            1,
            &watch_deeper,
        )?
        else {
            return Ok(None);
        };
        evaluated += rest.evaluated;
        // The deeper search counts its own step's spill; add the first step's.
        let score = rest.score_mm + crate::metrics::region_spill_mm(goal, state.cell_cm(), spilled);
        lines.push((*action, score));
    }
    let mut order: Vec<usize> = (0..lines.len()).collect();
    order.sort_by(|&a, &b| lines[a].1.total_cmp(&lines[b].1));
    let (action, score_mm) = lines[order[0]];
    Ok(Some(Plan {
        action,
        score_mm,
        iteration_best: first.iteration_best,
        evaluated,
        top: order.iter().take(top.max(1)).map(|&k| lines[k]).collect(),
        proposer: proposers[order[0]],
    }))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use scoopnet_models::{Heuristic, Oracle, Prediction};
    use scoopnet_world::{SimConfig, Simulator};
    use std::sync::{Arc, Mutex};

    /// Records every action it is asked about.
    struct Spy {
        inner: Heuristic,
        seen: Mutex<Vec<ScoopDump>>,
        batches: Mutex<Vec<usize>>,
    }

    impl Dynamics for Spy {
        fn name(&self) -> &str {
            "spy"
        }
        fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
            self.seen.lock().unwrap().extend_from_slice(actions);
            self.batches.lock().unwrap().push(actions.len());
            self.inner.predict(state, actions)
        }
    }

    /// A fresh levelled tray, its action space and the pile goal.
    pub(crate) fn levelled_tray_and_pile_goal() -> (SimConfig, ActionSpace, HeightMap, Goal) {
        let config = SimConfig::default();
        let space = ActionSpace::for_config(&config);
        let state = Simulator::new(config.clone(), 1).height_map();
        let goal = scoopnet_goals::pile_task_goal(&config);
        (config, space, state, goal)
    }

    #[test]
    fn a_plan_names_the_sampler_that_proposed_its_action() {
        let (config, space, state, goal) = levelled_tray_and_pile_goal();
        let model = Heuristic::new(&config);
        let scorer = Scorer::Dynamics(&model);
        let one_round = |proposals, guided_fraction| CemConfig {
            iterations: 1,
            proposals,
            guided_fraction,
            ..CemConfig::with_candidates(32)
        };
        let rng = || SimRng::seed_from_u64(2);
        let proposer = |cem: &CemConfig| {
            plan(&state, &goal, scorer, &space, cem, &mut rng())
                .unwrap()
                .proposer
        };
        assert_eq!(
            proposer(&one_round(Proposals::Uniform, 0.75)),
            Proposer::Uniform
        );
        assert_eq!(
            proposer(&one_round(Proposals::Guided, 1.0)),
            Proposer::Guided
        );
        assert_eq!(
            proposer(&one_round(Proposals::Guided, 0.0)),
            Proposer::Uniform
        );
        // Over several iterations the refit Gaussian's draws win at least sometimes.
        let refits = (0..8)
            .filter(|&k| {
                let cem = CemConfig {
                    iterations: 4,
                    min_std_fraction: 0.005,
                    ..CemConfig::with_candidates(32)
                };
                plan(
                    &state,
                    &goal,
                    scorer,
                    &space,
                    &cem,
                    &mut SimRng::seed_from_u64(k),
                )
                .unwrap()
                .proposer
                    == Proposer::Refit
            })
            .count();
        assert!(refits > 0);
    }

    #[test]
    fn plan_top_keeps_the_best_distinct_candidates_and_picks_what_plan_picks() {
        let (config, space, state, goal) = levelled_tray_and_pile_goal();
        let model = Heuristic::new(&config);
        let cem = CemConfig::with_candidates(48);
        let rng = || SimRng::seed_from_u64(11);
        let one = plan(
            &state,
            &goal,
            Scorer::Dynamics(&model),
            &space,
            &cem,
            &mut rng(),
        )
        .unwrap();
        let top = plan_top(
            &state,
            &goal,
            Scorer::Dynamics(&model),
            &space,
            &cem,
            &mut rng(),
            5,
        )
        .unwrap();
        assert_eq!(
            one.action, top.action,
            "keeping more does not change the search"
        );
        assert_eq!(one.top, vec![(one.action, one.score_mm)]);
        assert_eq!(top.top.len(), 5);
        assert_eq!(top.top[0], (top.action, top.score_mm));
        assert!(top.top.windows(2).all(|w| w[0].1 <= w[1].1), "best first");
        for (k, (a, _)) in top.top.iter().enumerate() {
            assert!(top.top[k + 1..].iter().all(|(b, _)| b != a), "distinct");
        }
    }

    #[test]
    fn cem_never_proposes_out_of_bounds_actions_and_batches_each_iteration() {
        let (config, space, state, goal) = levelled_tray_and_pile_goal();
        let spy = Spy {
            inner: Heuristic::new(&config),
            seen: Mutex::new(Vec::new()),
            batches: Mutex::new(Vec::new()),
        };
        let cem = CemConfig {
            candidates: 64,
            elites: 8,
            iterations: 5,
            min_std_fraction: 0.0,
            ..CemConfig::default()
        };
        for seed in 0..5 {
            let plan = plan(
                &state,
                &goal,
                Scorer::Dynamics(&spy),
                &space,
                &cem,
                &mut SimRng::seed_from_u64(seed),
            )
            .unwrap();
            plan.action.validate(&space.bounds).unwrap();
            assert!(plan.iteration_best.windows(2).all(|w| w[1] <= w[0]));
        }
        for action in spy.seen.lock().unwrap().iter() {
            action.validate(&space.bounds).unwrap();
        }
        assert!(spy.batches.lock().unwrap().iter().all(|&n| n == 64));
    }

    #[test]
    fn same_seed_same_plan() {
        let (config, space, state, goal) = levelled_tray_and_pile_goal();
        let model = Heuristic::new(&config);
        let cem = CemConfig::default();
        let run = |seed| {
            let mut rng = SimRng::seed_from_u64(seed);
            plan(
                &state,
                &goal,
                Scorer::Dynamics(&model),
                &space,
                &cem,
                &mut rng,
            )
            .unwrap()
        };
        let (a, b) = (run(9), run(9));
        assert_eq!(a, b);
    }

    /// A pessimistic ensemble's candidate scores its worst member's score, and a mean one the
    /// score of its members' mean prediction.
    #[test]
    fn a_pessimistic_ensemble_scores_each_candidate_by_its_worst_member() {
        use scoopnet_models::{Ensemble, EnsembleScore};
        let (config, space, state, goal) = levelled_tray_and_pile_goal();
        let members: Vec<Arc<dyn Dynamics>> = vec![
            Arc::new(Heuristic::new(&config)),
            Arc::new(Oracle::new(config.clone(), 3)),
        ];
        let mut rng = SimRng::seed_from_u64(6);
        let actions: Vec<ScoopDump> = (0..6).map(|_| space.bounds.sample(&mut rng)).collect();
        let each: Vec<Vec<f64>> = members
            .iter()
            .map(|m| Scorer::Dynamics(m.as_ref()).score(&state, &goal, &actions))
            .collect();
        let mean = Ensemble::new(members).unwrap();
        let worst = mean.clone().scored_by(EnsembleScore::Worst);
        let got = Scorer::Dynamics(&worst).score(&state, &goal, &actions);
        for (k, g) in got.iter().enumerate() {
            assert_eq!(*g, each[0][k].max(each[1][k]));
        }
        assert!(
            (0..6).any(|k| each[0][k] != each[1][k]),
            "the members disagree somewhere"
        );
        let of_mean = prediction_scores(&state, &goal, &mean.predict(&state, &actions));
        assert_eq!(
            Scorer::Dynamics(&mean).score(&state, &goal, &actions),
            of_mean
        );
        assert!(got.iter().zip(&of_mean).any(|(w, m)| w != m));
    }

    #[test]
    fn on_the_oracle_cem_reduces_the_error_within_a_few_actions() {
        let config = SimConfig::default();
        let space = ActionSpace::for_config(&config);
        let goal = scoopnet_goals::pile_task_goal(&config);
        let mut sim = Simulator::new(config.clone(), 2);
        let oracle = Oracle::new(config.clone(), 3);
        let cem = CemConfig {
            candidates: 64,
            elites: 8,
            iterations: 3,
            ..CemConfig::default()
        };
        let mut rng = SimRng::seed_from_u64(4);
        let error =
            |sim: &Simulator| region_error_mm(&sim.height_map(), &goal, sim.tray().spilled_cm3);
        let start = error(&sim);
        for _ in 0..8 {
            let plan = plan(
                &sim.height_map(),
                &goal,
                Scorer::Dynamics(&oracle),
                &space,
                &cem,
                &mut rng,
            )
            .unwrap();
            sim.step(&plan.action).unwrap();
        }
        let end = error(&sim);
        // The region (the empty half, 1,488 cells) starts 6.7 mm from the pile's 1,000 cm³;
        // a spoonful of about 45 cm³ placed well brings it up to 0.3 mm closer.
        assert!(end < start - 1.0, "error {start} -> {end} mm");
    }

    #[test]
    fn bad_settings_name_the_field() {
        let cem = CemConfig {
            elites: 300,
            ..CemConfig::default()
        };
        let error = cem.validate().unwrap_err();
        assert_eq!(error.field, "elites");
        assert!(error.to_string().starts_with("cem.elites"), "{error}");
    }

    #[test]
    fn a_cancelled_search_stops_between_batches_and_an_uncancelled_one_is_plan_top() {
        let (config, space, state, goal) = levelled_tray_and_pile_goal();
        let heuristic = Heuristic::new(&config);
        let cem = CemConfig {
            candidates: 3 * CANCEL_CHECK_CANDIDATES,
            elites: 8,
            iterations: 4,
            ..CemConfig::default()
        };
        let scorer = Scorer::Dynamics(&heuristic);
        let calls = std::cell::Cell::new(0);
        let seen = std::cell::RefCell::new(Vec::new());
        let after_two = |evaluated: usize| {
            seen.borrow_mut().push(evaluated);
            calls.set(calls.get() + 1);
            calls.get() > 2
        };
        let mut rng = SimRng::seed_from_u64(5);
        let cancelled =
            plan_cancellable(&state, &goal, scorer, &space, &cem, &mut rng, 2, &after_two).unwrap();
        assert!(cancelled.is_none());
        assert_eq!(calls.get(), 3, "stopped at the third batch's check");
        let batch = CANCEL_CHECK_CANDIDATES;
        assert_eq!(
            *seen.borrow(),
            [0, batch, 2 * batch],
            "progress counts what was scored"
        );
        let never = |_: usize| false;
        let full = plan_cancellable(
            &state,
            &goal,
            scorer,
            &space,
            &cem,
            &mut SimRng::seed_from_u64(5),
            2,
            &never,
        )
        .unwrap()
        .unwrap();
        let top = plan_top(
            &state,
            &goal,
            scorer,
            &space,
            &cem,
            &mut SimRng::seed_from_u64(5),
            2,
        )
        .unwrap();
        assert_eq!(full, top);
    }
}
