//! The simulator as a perfect-model oracle: the upper bound in every evaluation.

use scoopnet_world::{HeightMap, Physics, ScoopDump, SimConfig, SimRng, Tray, scoop_dump};

use crate::{Dynamics, Prediction};

/// Predicts by running the simulator itself from the given state. It knows the physics
/// exactly but not the random draws a real run will make, so on a simulated cell it is as good
/// as a model can be.
#[derive(Debug, Clone)]
pub struct Oracle {
    config: SimConfig,
    seed: u64,
}

impl Oracle {
    pub fn new(config: SimConfig, seed: u64) -> Self {
        Self { config, seed }
    }
}

impl Dynamics for Oracle {
    fn name(&self) -> &str {
        "oracle"
    }

    fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
        let Some(start) = Tray::from_height_map(&self.config.tray, state) else {
            panic!(
                "oracle: state is {}×{}, the tray is not",
                state.width(),
                state.height()
            );
        };
        let physics = Physics::new(&self.config, &start);
        actions
            .iter()
            .enumerate()
            .map(|(k, action)| {
                let mut tray = start.clone();
                let mut rng = SimRng::seed_from_u64(
                    self.seed ^ (k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
                );
                let outcome = scoop_dump(&mut tray, action, &physics, &mut rng);
                Prediction {
                    next: outcome.after,
                    after_scoop: Some(outcome.after_scoop),
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use scoopnet_world::{ActionBounds, Simulator};

    #[test]
    fn the_oracle_predicts_the_simulator_up_to_its_noise() {
        let config = SimConfig::default();
        let bounds = ActionBounds::for_config(&config);
        let mut rng = SimRng::seed_from_u64(3);
        let mut sim = Simulator::new(config.clone(), 4);
        let oracle = Oracle::new(config, 5);
        for _ in 0..10 {
            let action = bounds.sample(&mut rng);
            let predicted = oracle.predict(&sim.height_map(), &[action]).remove(0);
            let actual = sim.step(&action).unwrap().after;
            let error = predicted.next.mean_abs_diff_mm(&actual);
            assert!(error < 1.0, "{error} mm");
        }
    }
}
