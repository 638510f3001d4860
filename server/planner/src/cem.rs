//! Greedy CEM: sample N actions uniformly within bounds, score them, keep the best K, fit a
//! diagonal Gaussian, resample N (clamped to bounds), for I iterations; return the best seen.

use crate::metrics::{error_with_spill_mm, predicted_spill_cm3};
use scoopnet_models::{Dynamics, Prediction, Value};
use scoopnet_world::{ActionBounds, HeightMap, ScoopDump, SimRng};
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
}

impl Default for CemConfig {
    fn default() -> Self {
        Self {
            candidates: 128,
            elites: 16,
            iterations: 3,
            min_std_fraction: 0.02,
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
    /// The defaults with `candidates` per iteration and the elites scaled to match (N / 8,
    /// at least 2, as 16 of 128 by default).
    pub fn with_candidates(candidates: usize) -> Self {
        Self {
            candidates,
            elites: (candidates / 8).max(2),
            ..Self::default()
        }
    }

    pub fn validate(&self) -> Result<(), CemError> {
        let fail = |field, reason: String| Err(CemError { field, reason });
        if !(1..=65_536).contains(&self.candidates) {
            return fail(
                "candidates",
                format!("must be in [1, 65536], got {}", self.candidates),
            );
        }
        if self.elites == 0 || self.elites > self.candidates {
            return fail(
                "elites",
                format!(
                    "must be in [1, candidates = {}], got {}",
                    self.candidates, self.elites
                ),
            );
        }
        if !(1..=100).contains(&self.iterations) {
            return fail(
                "iterations",
                format!("must be in [1, 100], got {}", self.iterations),
            );
        }
        if !(self.min_std_fraction.is_finite() && (0.0..=1.0).contains(&self.min_std_fraction)) {
            return fail(
                "min_std_fraction",
                format!("must be in [0, 1], got {}", self.min_std_fraction),
            );
        }
        Ok(())
    }
}

/// What scores a candidate: lower is better.
#[derive(Clone, Copy)]
pub enum Scorer<'a> {
    /// The predicted error with spill, mm ([`error_with_spill_mm`]): mean |predicted next
    /// state − goal| plus the predicted spill ([`predicted_spill_cm3`]) over the tray.
    Dynamics(&'a dyn Dynamics),
    /// The value model's output (predicted change in error to the goal).
    Value(&'a dyn Value),
}

impl Scorer<'_> {
    /// Each candidate's score (lower is better), as CEM ranks them.
    pub fn score(&self, state: &HeightMap, goal: &HeightMap, actions: &[ScoopDump]) -> Vec<f64> {
        match self {
            Scorer::Dynamics(model) => {
                prediction_scores(state, goal, &model.predict(state, actions))
            }
            Scorer::Value(model) => model
                .score(state, goal, actions)
                .into_iter()
                .map(f64::from)
                .collect(),
        }
    }
}

/// A dynamics model's scores of its predictions from `state` (what [`Scorer::score`] ranks):
/// each prediction's error with spill to `goal`, its predicted spill counted.
pub fn prediction_scores(
    state: &HeightMap,
    goal: &HeightMap,
    predictions: &[Prediction],
) -> Vec<f64> {
    predictions
        .iter()
        .map(|p| error_with_spill_mm(&p.next, goal, predicted_spill_cm3(state, &p.next)))
        .collect()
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
}

/// Plans one action from `state` towards `goal`.
pub fn plan(
    state: &HeightMap,
    goal: &HeightMap,
    scorer: Scorer<'_>,
    bounds: &ActionBounds,
    config: &CemConfig,
    rng: &mut SimRng,
) -> Result<Plan, CemError> {
    plan_top(state, goal, scorer, bounds, config, rng, 1)
}

/// As [`plan`], and keeps the `top` best candidates seen over all iterations (an operator's
/// preview shows them side by side). The search itself is the same: the same seed picks the
/// same action whatever `top` is.
pub fn plan_top(
    state: &HeightMap,
    goal: &HeightMap,
    scorer: Scorer<'_>,
    bounds: &ActionBounds,
    config: &CemConfig,
    rng: &mut SimRng,
    top: usize,
) -> Result<Plan, CemError> {
    let never = |_: usize| false;
    let plan = plan_cancellable(state, goal, scorer, bounds, config, rng, top, &never)?;
    Ok(plan.expect("never cancelled"))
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
    goal: &HeightMap,
    scorer: Scorer<'_>,
    bounds: &ActionBounds,
    config: &CemConfig,
    rng: &mut SimRng,
    top: usize,
    watch: &dyn Fn(usize) -> bool,
) -> Result<Option<Plan>, CemError> {
    config.validate()?;
    let keep = top.max(1);
    let mut kept: Vec<(ScoopDump, f64)> = Vec::with_capacity(keep * 2);
    let mut candidates: Vec<ScoopDump> =
        (0..config.candidates).map(|_| bounds.sample(rng)).collect();
    let mut best: Option<(f64, ScoopDump)> = None;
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
            .is_none_or(|(score, _)| scores[first] < *score)
        {
            best = Some((scores[first], candidates[first]));
        }
        kept.extend(order.iter().take(keep).map(|&k| (candidates[k], scores[k])));
        kept.sort_by(|a, b| a.1.total_cmp(&b.1));
        kept.dedup_by(|a, b| a.0 == b.0);
        kept.truncate(keep);
        iteration_best.push(best.as_ref().map(|(s, _)| *s).unwrap_or(f64::INFINITY));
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
    let (score_mm, action) = best.expect("at least one iteration ran");
    Ok(Some(Plan {
        action,
        score_mm,
        iteration_best,
        evaluated: config.candidates * config.iterations,
        top: kept,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use scoopnet_models::{Heuristic, Oracle, Prediction};
    use scoopnet_world::{SimConfig, Simulator};
    use std::sync::Mutex;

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

    /// A fresh levelled tray, its action bounds and the pile goal.
    fn levelled_tray_and_pile_goal() -> (SimConfig, ActionBounds, HeightMap, HeightMap) {
        let config = SimConfig::default();
        let bounds = ActionBounds::for_config(&config);
        let state = Simulator::new(config.clone(), 1).height_map();
        let goal = scoopnet_goals::pile_task_goal(&config);
        (config, bounds, state, goal)
    }

    #[test]
    fn plan_top_keeps_the_best_distinct_candidates_and_picks_what_plan_picks() {
        let (config, bounds, state, goal) = levelled_tray_and_pile_goal();
        let model = Heuristic::new(&config);
        let cem = CemConfig::with_candidates(48);
        let rng = || SimRng::seed_from_u64(11);
        let one = plan(
            &state,
            &goal,
            Scorer::Dynamics(&model),
            &bounds,
            &cem,
            &mut rng(),
        )
        .unwrap();
        let top = plan_top(
            &state,
            &goal,
            Scorer::Dynamics(&model),
            &bounds,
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
        let (config, bounds, state, goal) = levelled_tray_and_pile_goal();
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
        };
        for seed in 0..5 {
            let plan = plan(
                &state,
                &goal,
                Scorer::Dynamics(&spy),
                &bounds,
                &cem,
                &mut SimRng::seed_from_u64(seed),
            )
            .unwrap();
            plan.action.validate(&bounds).unwrap();
            assert!(plan.iteration_best.windows(2).all(|w| w[1] <= w[0]));
        }
        for action in spy.seen.lock().unwrap().iter() {
            action.validate(&bounds).unwrap();
        }
        assert!(spy.batches.lock().unwrap().iter().all(|&n| n == 64));
    }

    #[test]
    fn same_seed_same_plan() {
        let (config, bounds, state, goal) = levelled_tray_and_pile_goal();
        let model = Heuristic::new(&config);
        let cem = CemConfig::default();
        let run = |seed| {
            let mut rng = SimRng::seed_from_u64(seed);
            plan(
                &state,
                &goal,
                Scorer::Dynamics(&model),
                &bounds,
                &cem,
                &mut rng,
            )
            .unwrap()
        };
        let (a, b) = (run(9), run(9));
        assert_eq!(a, b);
    }

    #[test]
    fn on_the_oracle_cem_reduces_the_error_within_a_few_actions() {
        let config = SimConfig::default();
        let bounds = ActionBounds::for_config(&config);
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
        let start = sim.height_map().mean_abs_diff_mm(&goal);
        for _ in 0..8 {
            let plan = plan(
                &sim.height_map(),
                &goal,
                Scorer::Dynamics(&oracle),
                &bounds,
                &cem,
                &mut rng,
            )
            .unwrap();
            sim.step(&plan.action).unwrap();
        }
        let end = sim.height_map().mean_abs_diff_mm(&goal);
        // The goal holds all the media, so each action can gain little (the scoop leaves a
        // trench in the source half that the goal levels): 6.51 → 6.34 mm in 8 actions.
        assert!(end < start - 0.1, "error {start} -> {end} mm");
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
        let (config, bounds, state, goal) = levelled_tray_and_pile_goal();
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
        let cancelled = plan_cancellable(
            &state, &goal, scorer, &bounds, &cem, &mut rng, 2, &after_two,
        )
        .unwrap();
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
            &bounds,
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
            &bounds,
            &cem,
            &mut SimRng::seed_from_u64(5),
            2,
        )
        .unwrap();
        assert_eq!(full, top);
    }
}
