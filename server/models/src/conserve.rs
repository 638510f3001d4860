//! [`ConserveVolume`]: a dynamics model whose predictions keep the tray's volume.
//!
//! A planner counts a model's predicted drop in the tray's volume as spill
//! (`scoopnet_planner::metrics::predicted_spill_cm3`). For the simulator that is what leaves
//! the tray; for a net it is mostly the net's own error in the volume (`scoopnet diagnose`
//! measures it: tens of cm³ a candidate), which then penalises every candidate that moves
//! beans in proportion to how many. Wrapped, the net's predicted change keeps its shape and
//! loses its net volume, so it predicts no spill either: what truly spills is then only the
//! evaluation's to count.

use scoopnet_world::{HeightMap, ScoopDump};

use crate::{Adjusted, Adjustment, Dynamics, Prediction};

/// `inner`'s predictions with each change from the state rescaled to conserve the tray's
/// volume ([`conserve_volume`]); the after-scoop state is dropped (it has no volume to keep).
pub type ConserveVolume<D> = Adjusted<D, KeepVolume>;

/// The adjustment of [`ConserveVolume`].
#[derive(Debug, Clone, Copy)]
pub struct KeepVolume;

impl<D: Dynamics> ConserveVolume<D> {
    pub fn new(inner: D) -> Self {
        Adjusted {
            inner,
            adjustment: KeepVolume,
        }
    }
}

impl Adjustment for KeepVolume {
    fn adjust(&self, state: &HeightMap, _: &[ScoopDump], predictions: &mut [Prediction]) {
        for p in predictions {
            conserve_volume(state, &mut p.next);
            p.after_scoop = None;
        }
    }
}

/// Rescales `next − state` so that it sums to 0: its rises and its falls each to their mean,
/// so the change keeps its shape. A change with only rises or only falls is left as it is.
pub fn conserve_volume(state: &HeightMap, next: &mut HeightMap) {
    let (mut rise, mut fall) = (0.0f64, 0.0f64);
    for (h, s) in next.heights_mm().iter().zip(state.heights_mm()) {
        let d = f64::from(h - s);
        if d > 0.0 {
            rise += d;
        } else {
            fall -= d;
        }
    }
    if rise <= 0.0 || fall <= 0.0 {
        return;
    }
    let mean = (rise + fall) / 2.0;
    let (up, down) = ((mean / rise) as f32, (mean / fall) as f32);
    for (h, s) in next.heights_mm_mut().iter_mut().zip(state.heights_mm()) {
        let d = *h - s;
        *h = s + d * if d > 0.0 { up } else { down };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Heuristic;
    use scoopnet_world::{ActionBounds, SimConfig, SimRng, Simulator};

    #[test]
    fn conserving_volume_keeps_the_change_s_shape_and_zeroes_its_sum() {
        let config = SimConfig::default();
        let state = Simulator::new(config, 1).height_map();
        let mut next = state.clone();
        // 30 mm taken from one cell, 10 mm added to each of two: 10 mm lost in all.
        next.heights_mm_mut()[100] -= 30.0;
        next.heights_mm_mut()[500] += 10.0;
        next.heights_mm_mut()[900] += 10.0;
        conserve_volume(&state, &mut next);
        assert!((next.volume_cm3() - state.volume_cm3()).abs() < 1e-3);
        let d = |i: usize| next.heights_mm()[i] - state.heights_mm()[i];
        assert!((d(100) + 25.0).abs() < 1e-3, "{}", d(100));
        assert!((d(500) - 12.5).abs() < 1e-3 && (d(900) - 12.5).abs() < 1e-3);
        // No change stays no change.
        let mut same = state.clone();
        conserve_volume(&state, &mut same);
        assert_eq!(same, state);
    }

    /// A model that loses a tenth of whatever it moves, wrapped: its batched and unbatched
    /// predictions keep the volume.
    struct Leaky(Heuristic);

    impl Dynamics for Leaky {
        fn name(&self) -> &str {
            "leaky"
        }

        fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
            let mut out = self.0.predict(state, actions);
            for p in &mut out {
                for (h, s) in p.next.heights_mm_mut().iter_mut().zip(state.heights_mm()) {
                    if *h < *s {
                        *h = s - (s - *h) * 1.1;
                    }
                }
            }
            out
        }
    }

    #[test]
    fn a_wrapped_model_predicts_no_change_in_volume() {
        let config = SimConfig::default();
        let state = Simulator::new(config.clone(), 2).height_map();
        let bounds = ActionBounds::for_config(&config);
        let mut rng = SimRng::seed_from_u64(3);
        let actions: Vec<_> = (0..8).map(|_| bounds.sample(&mut rng)).collect();
        let leaky = Leaky(Heuristic::new(&config));
        let lost: f64 = leaky
            .predict(&state, &actions)
            .iter()
            .map(|p| state.volume_cm3() - p.next.volume_cm3())
            .sum();
        assert!(lost > 10.0, "the leaky model loses media: {lost} cm³");
        let kept = ConserveVolume::new(leaky);
        let one = kept.predict(&state, &actions);
        let many = kept.predict_many(&[(&state, &actions[..4]), (&state, &actions[4..])]);
        assert_eq!(one.len(), 8);
        for p in one.iter().chain(many.iter().flatten()) {
            assert!((p.next.volume_cm3() - state.volume_cm3()).abs() < 0.05);
        }
        assert_eq!(many.concat(), one);
    }
}
