//! [`Adjusted`]: a dynamics model whose predictions pass through an [`Adjustment`] on every
//! path (one request, a batch of requests, each view), the mechanism under
//! [`ConserveVolume`](crate::ConserveVolume) and [`WithinReach`](crate::WithinReach).

use scoopnet_world::{HeightMap, ScoopDump};

use crate::{Dynamics, Prediction};

/// What an [`Adjusted`] model does to its inner model's predictions of `actions` from `state`.
pub trait Adjustment: Send + Sync {
    fn adjust(&self, state: &HeightMap, actions: &[ScoopDump], predictions: &mut [Prediction]);
}

/// `inner`'s predictions, each list adjusted by `adjustment`; the inner model's name.
#[derive(Debug, Clone)]
pub struct Adjusted<D, A> {
    pub(crate) inner: D,
    pub(crate) adjustment: A,
}

impl<D: Dynamics, A: Adjustment> Adjusted<D, A> {
    fn adjusted(
        &self,
        state: &HeightMap,
        actions: &[ScoopDump],
        mut predictions: Vec<Prediction>,
    ) -> Vec<Prediction> {
        self.adjustment.adjust(state, actions, &mut predictions);
        predictions
    }
}

impl<D: Dynamics, A: Adjustment> Dynamics for Adjusted<D, A> {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
        self.adjusted(state, actions, self.inner.predict(state, actions))
    }

    fn predict_many(&self, requests: &[(&HeightMap, &[ScoopDump])]) -> Vec<Vec<Prediction>> {
        self.inner
            .predict_many(requests)
            .into_iter()
            .zip(requests)
            .map(|(p, (state, actions))| self.adjusted(state, actions, p))
            .collect()
    }

    fn views(&self) -> usize {
        self.inner.views()
    }

    fn predict_views(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Vec<Prediction>> {
        self.inner
            .predict_views(state, actions)
            .into_iter()
            .map(|view| self.adjusted(state, actions, view))
            .collect()
    }
}
