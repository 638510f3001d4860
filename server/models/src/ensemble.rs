//! [`Ensemble`]: several dynamics models as one.
//!
//! A planner that optimises against one learned model finds the candidates that model
//! overrates and picks them; nets trained alike from different seeds overrate different
//! candidates. Each candidate's prediction is the cell-wise mean of the members' (after the
//! dump, and after the scoop where every member predicts one). How a planner scores a
//! candidate is the ensemble's [`EnsembleScore`]: the mean prediction's error, or
//! (pessimistically) the worst member's, so that only a candidate every member rates well
//! rates well.

use std::sync::Arc;

use scoopnet_world::{HeightMap, ScoopDump};

use crate::{Dynamics, Prediction};

/// How a planner scores an ensemble's candidates.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EnsembleScore {
    /// The mean prediction's score.
    #[default]
    Mean,
    /// The worst member's score: each member's prediction is a view
    /// ([`Dynamics::predict_views`]).
    Worst,
}

/// The mean prediction of `members` (at least one; all on one grid), scored as `score` says.
#[derive(Clone)]
pub struct Ensemble {
    members: Vec<Arc<dyn Dynamics>>,
    score: EnsembleScore,
}

impl std::fmt::Debug for Ensemble {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ensemble")
            .field("members", &self.members.len())
            .field("score", &self.score)
            .field("name", &self.name())
            .finish()
    }
}

impl Ensemble {
    /// `None` for no members. Scored by the mean prediction; see [`Ensemble::scored_by`].
    pub fn new(members: Vec<Arc<dyn Dynamics>>) -> Option<Self> {
        (!members.is_empty()).then_some(Self {
            members,
            score: EnsembleScore::Mean,
        })
    }

    pub fn scored_by(self, score: EnsembleScore) -> Self {
        Self { score, ..self }
    }

    pub fn score(&self) -> EnsembleScore {
        self.score
    }

    pub fn len(&self) -> usize {
        self.members.len()
    }

    pub fn is_empty(&self) -> bool {
        self.members.is_empty()
    }

    /// Each candidate's mean over `each` (one prediction list per member, in the same order).
    fn mean(each: Vec<Vec<Prediction>>) -> Vec<Prediction> {
        let n = each.len() as f32;
        let mut members = each.into_iter();
        let Some(mut out) = members.next() else {
            return Vec::new();
        };
        for member in members {
            for (sum, p) in out.iter_mut().zip(member) {
                add(&mut sum.next, &p.next);
                // One member without an after-scoop state leaves the mean without one.
                sum.after_scoop = match (sum.after_scoop.take(), &p.after_scoop) {
                    (Some(mut s), Some(q)) => {
                        add(&mut s, q);
                        Some(s)
                    }
                    _ => None,
                };
            }
        }
        for p in &mut out {
            scale(&mut p.next, 1.0 / n);
            if let Some(s) = &mut p.after_scoop {
                scale(s, 1.0 / n);
            }
        }
        out
    }
}

fn add(sum: &mut HeightMap, map: &HeightMap) {
    for (s, v) in sum.heights_mm_mut().iter_mut().zip(map.heights_mm()) {
        *s += v;
    }
}

fn scale(map: &mut HeightMap, factor: f32) {
    for v in map.heights_mm_mut() {
        *v *= factor;
    }
}

impl Dynamics for Ensemble {
    /// The first member's name: an ensemble of scoop & dump-nets plans as `scoop-dump`.
    fn name(&self) -> &str {
        self.members[0].name()
    }

    fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
        Self::mean(
            self.members
                .iter()
                .map(|m| m.predict(state, actions))
                .collect(),
        )
    }

    fn predict_many(&self, requests: &[(&HeightMap, &[ScoopDump])]) -> Vec<Vec<Prediction>> {
        let mut each: Vec<_> = self
            .members
            .iter()
            .map(|m| m.predict_many(requests).into_iter())
            .collect();
        (0..requests.len())
            .map(|_| {
                Self::mean(
                    each.iter_mut()
                        .map(|m| m.next().expect("one list per request"))
                        .collect(),
                )
            })
            .collect()
    }

    fn views(&self) -> usize {
        match self.score {
            EnsembleScore::Mean => 1,
            EnsembleScore::Worst => self.members.len(),
        }
    }

    fn predict_views(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Vec<Prediction>> {
        match self.score {
            EnsembleScore::Mean => vec![self.predict(state, actions)],
            EnsembleScore::Worst => self
                .members
                .iter()
                .map(|m| m.predict(state, actions))
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use scoopnet_world::{ActionBounds, SimConfig, SimRng, Simulator};

    use super::*;
    use crate::Heuristic;

    /// A model that predicts the state raised by `mm` everywhere (after the scoop, by half).
    struct Raise(f32, bool);

    impl Dynamics for Raise {
        fn name(&self) -> &str {
            "raise"
        }

        fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
            let raised = |by: f32| {
                let mut m = state.clone();
                m.heights_mm_mut().iter_mut().for_each(|v| *v += by);
                m
            };
            actions
                .iter()
                .map(|_| Prediction {
                    next: raised(self.0),
                    after_scoop: self.1.then(|| raised(self.0 / 2.0)),
                })
                .collect()
        }
    }

    #[test]
    fn an_ensemble_predicts_its_members_mean_after_the_scoop_and_after_the_dump() {
        let state = Simulator::new(SimConfig::default(), 1).height_map();
        let bounds = ActionBounds::for_config(&SimConfig::default());
        let mut rng = SimRng::seed_from_u64(2);
        let actions: Vec<ScoopDump> = (0..3).map(|_| bounds.sample(&mut rng)).collect();
        let ensemble = Ensemble::new(vec![
            Arc::new(Raise(1.0, true)),
            Arc::new(Raise(2.0, true)),
            Arc::new(Raise(6.0, true)),
        ])
        .unwrap();
        let expected = Raise(3.0, true).predict(&state, &actions);
        let many = ensemble.predict_many(&[(&state, &actions[..]), (&state, &actions[..1])]);
        assert_eq!(many[1].len(), 1);
        for got in [ensemble.predict(&state, &actions), many[0].clone()] {
            for (g, e) in got.iter().zip(&expected) {
                assert!(g.next.mean_abs_diff_mm(&e.next) < 1e-4);
                let (gs, es) = (g.after_scoop.as_ref(), e.after_scoop.as_ref());
                assert!(gs.unwrap().mean_abs_diff_mm(es.unwrap()) < 1e-4);
            }
        }
        assert_eq!(ensemble.name(), "raise");
        assert_eq!(ensemble.len(), 3);
        // A member without an after-scoop state leaves the mean without one.
        let mixed = Ensemble::new(vec![
            Arc::new(Raise(1.0, true)),
            Arc::new(Raise(3.0, false)),
        ])
        .unwrap();
        let p = mixed.predict(&state, &actions[..1]).remove(0);
        assert!(p.after_scoop.is_none());
        let mut two = state.clone();
        two.heights_mm_mut().iter_mut().for_each(|v| *v += 2.0);
        assert!(p.next.mean_abs_diff_mm(&two) < 1e-4);
        // One member: that member.
        let heuristic = Heuristic::new(&SimConfig::default());
        let alone = Ensemble::new(vec![Arc::new(heuristic.clone())]).unwrap();
        assert_eq!(
            alone.predict(&state, &actions),
            heuristic.predict(&state, &actions)
        );
        assert!(Ensemble::new(Vec::new()).is_none());
    }

    #[test]
    fn a_pessimistic_ensemble_shows_each_member_as_a_view_and_a_mean_one_its_mean() {
        let state = Simulator::new(SimConfig::default(), 1).height_map();
        let bounds = ActionBounds::for_config(&SimConfig::default());
        let actions = [bounds.sample(&mut SimRng::seed_from_u64(4))];
        let members: Vec<Arc<dyn Dynamics>> =
            vec![Arc::new(Raise(1.0, true)), Arc::new(Raise(5.0, false))];
        let mean = Ensemble::new(members.clone()).unwrap();
        assert_eq!((mean.score(), mean.views()), (EnsembleScore::Mean, 1));
        assert_eq!(
            mean.predict_views(&state, &actions),
            vec![mean.predict(&state, &actions)]
        );
        let worst = mean.scored_by(EnsembleScore::Worst);
        assert_eq!(worst.views(), 2);
        let views = worst.predict_views(&state, &actions);
        assert_eq!(views[0], Raise(1.0, true).predict(&state, &actions));
        assert_eq!(views[1], Raise(5.0, false).predict(&state, &actions));
        // Its own prediction is still the mean.
        let mut three = state.clone();
        three.heights_mm_mut().iter_mut().for_each(|v| *v += 3.0);
        assert!(
            worst.predict(&state, &actions)[0]
                .next
                .mean_abs_diff_mm(&three)
                < 1e-4
        );
        // Wrappers pass the views through.
        let shared: Arc<dyn Dynamics> = Arc::new(worst);
        assert_eq!(shared.views(), 2);
        let conserved = crate::ConserveVolume::new(shared.clone());
        assert_eq!(conserved.predict_views(&state, &actions).len(), 2);
        let batched = crate::BatchedDynamics::new(shared, 2);
        assert_eq!(batched.predict_views(&state, &actions), views);
    }
}
