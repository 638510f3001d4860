//! `scoopnet-models`: what predicts the outcome of a scoop & dump.
//!
//! Every model sits behind [`Dynamics`] (predict the next height-maps for a batch of candidate
//! actions from one state) or [`Value`] (score candidates against a goal directly), so the
//! planner never sees how a model works. Here: the paper's hand-coded [`Heuristic`] (§4.3)
//! and the simulator itself as a perfect-model [`Oracle`], plus the [`ActionMap`] encoding
//! (§3.1) that the ConvNets read.
//!
//! ```
//! use scoopnet_models::{Dynamics, Heuristic};
//! use scoopnet_world::{ScoopDump, SimConfig, Simulator};
//!
//! let sim = Simulator::new(SimConfig::default(), 1);
//! let heuristic = Heuristic::new(&SimConfig::default());
//! let action = ScoopDump {
//!     start_x_cm: 5.0, start_y_cm: 24.0, start_angle_deg: 30.0,
//!     end_x_cm: 25.0, end_y_cm: 24.0, end_angle_deg: 30.0,
//!     roll_deg: 0.0, dump_x_cm: 48.0, dump_y_cm: 24.0,
//! };
//! let predicted = heuristic.predict(&sim.height_map(), &[action]);
//! assert!(predicted[0].next.get(48, 24) > 0.0);
//! ```

mod action_map;
mod adjust;
mod batch;
mod conserve;
mod ensemble;
pub mod grid;
mod heuristic;
pub mod nets;
mod oracle;
mod reach;

pub use action_map::{ACTION_CHANNELS, ActionMap};
pub use adjust::{Adjusted, Adjustment};
pub use batch::{BatchStats, BatchedDynamics};
pub use conserve::{ConserveVolume, KeepVolume, conserve_volume};
pub use ensemble::{Ensemble, EnsembleScore};
pub use heuristic::{Heuristic, HeuristicParams};
pub use oracle::Oracle;
pub use reach::{Reach, WithinReach};

use scoopnet_world::{HeightMap, ScoopDump};

/// One model's prediction for one candidate action.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    /// The predicted state after the whole scoop & dump.
    pub next: HeightMap,
    /// The predicted state after the scoop, before the dump, where the model has one.
    pub after_scoop: Option<HeightMap>,
}

/// A model of the dynamics: from one state, the next state for each candidate action.
pub trait Dynamics: Send + Sync {
    /// Short name used on the command line and in logs (`heuristic`, `oracle`, ...).
    fn name(&self) -> &str;

    /// Predicts the outcome of each action from `state`. All candidates go through the model
    /// as one batch; the result has one entry per action, in order.
    fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction>;

    /// Several requests, each a state and its candidates, at once: one result list per
    /// request. A net runs them through shared batches; the default just loops.
    fn predict_many(&self, requests: &[(&HeightMap, &[ScoopDump])]) -> Vec<Vec<Prediction>> {
        requests
            .iter()
            .map(|(state, actions)| self.predict(state, actions))
            .collect()
    }

    /// How many views of each outcome [`Dynamics::predict_views`] gives: 1 unless the model
    /// is an ensemble planned by its worst member ([`EnsembleScore::Worst`]).
    fn views(&self) -> usize {
        1
    }

    /// What a planner ranks each candidate by: one prediction list per view of the outcome
    /// (`views` of them), each candidate scored by its worst view. For one view, [`predict`].
    ///
    /// [`predict`]: Dynamics::predict
    fn predict_views(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Vec<Prediction>> {
        vec![self.predict(state, actions)]
    }
}

/// A borrowed model is a model (so a wrapper such as [`ConserveVolume`] can borrow one).
impl<M: Dynamics + ?Sized> Dynamics for &M {
    fn name(&self) -> &str {
        (**self).name()
    }

    fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
        (**self).predict(state, actions)
    }

    fn predict_many(&self, requests: &[(&HeightMap, &[ScoopDump])]) -> Vec<Vec<Prediction>> {
        (**self).predict_many(requests)
    }

    fn views(&self) -> usize {
        (**self).views()
    }

    fn predict_views(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Vec<Prediction>> {
        (**self).predict_views(state, actions)
    }
}

/// A shared model is a model (so a server can batch whichever nets it loaded).
impl<M: Dynamics + ?Sized> Dynamics for std::sync::Arc<M> {
    fn name(&self) -> &str {
        (**self).name()
    }

    fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
        (**self).predict(state, actions)
    }

    fn predict_many(&self, requests: &[(&HeightMap, &[ScoopDump])]) -> Vec<Vec<Prediction>> {
        (**self).predict_many(requests)
    }

    fn views(&self) -> usize {
        (**self).views()
    }

    fn predict_views(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Vec<Prediction>> {
        (**self).predict_views(state, actions)
    }
}

/// A model that scores actions against a goal directly (the paper's value-net): the predicted
/// change in mean absolute error to the goal, negative when the action helps.
pub trait Value: Send + Sync {
    fn name(&self) -> &str;

    fn score(&self, state: &HeightMap, goal: &HeightMap, actions: &[ScoopDump]) -> Vec<f32>;
}
