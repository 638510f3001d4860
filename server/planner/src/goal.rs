//! Goal height-maps.

use scoopnet_world::{HeightMap, SimConfig, TrayGrid};
use serde::{Deserialize, Serialize};

/// A Gaussian pile goal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PileSpec {
    /// Centre, tray frame, cm.
    pub x_cm: f64,
    pub y_cm: f64,
    /// Spread, cm.
    pub sigma_cm: f64,
    /// Volume of media in the pile, cm³.
    pub volume_cm3: f64,
}

impl PileSpec {
    /// The pile task's default: centred on the empty half, σ = 6 cm, 1000 cm³ (about a fifth of
    /// the media; 44 mm high, its flanks below the angle of repose).
    pub fn paper_default(config: &SimConfig) -> Self {
        let grid = TrayGrid::new(&config.tray);
        let (lo, hi) = grid.x_range_cm(config.media.initial_half.other());
        Self {
            x_cm: (lo + hi) / 2.0,
            y_cm: config.tray.width_y_cm / 2.0,
            sigma_cm: 6.0,
            volume_cm3: 1000.0,
        }
    }
}

/// The pile task's goal (paper §5.3): a Gaussian pile on the empty half and no media anywhere
/// else, so every bean scooped off the full half and every bean poured into the pile brings
/// the tray closer.
pub fn pile_goal(config: &SimConfig, pile: &PileSpec) -> HeightMap {
    let grid = TrayGrid::new(&config.tray);
    let c = grid.cell_cm;
    let mut goal = HeightMap::zeros(grid.nx, grid.ny, c as f32);
    // The pile stays on the half its centre is on.
    let pile_half = grid.half_of_x(pile.x_cm);
    let mut weights = vec![0.0f64; grid.len()];
    let mut total = 0.0;
    for j in 0..grid.ny {
        for i in 0..grid.nx {
            if grid.half_of_column(i) != pile_half {
                continue;
            }
            let (dx, dy) = (
                (i as f64 + 0.5) * c - pile.x_cm,
                (j as f64 + 0.5) * c - pile.y_cm,
            );
            let w = (-(dx * dx + dy * dy) / (2.0 * pile.sigma_cm * pile.sigma_cm)).exp();
            weights[j * grid.nx + i] = w;
            total += w;
        }
    }
    let heights = goal.heights_mm_mut();
    for j in 0..grid.ny {
        for i in 0..grid.nx {
            let k = j * grid.nx + i;
            let pile_mm = if total > 0.0 {
                weights[k] / total * pile.volume_cm3 / grid.cm3_per_mm()
            } else {
                0.0
            };
            heights[k] = pile_mm as f32;
        }
    }
    goal
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pile_goal_is_a_gaussian_of_the_given_volume_on_the_empty_half() {
        let config = SimConfig::default();
        let spec = PileSpec::paper_default(&config);
        let goal = pile_goal(&config, &spec);
        assert!((goal.volume_cm3() - spec.volume_cm3).abs() < 0.5);
        assert_eq!(goal.get(10, 24), 0.0, "the full half is to be emptied");
        let peak = goal.get(48, 24);
        assert!((40.0..48.0).contains(&peak), "{peak}");
        assert_eq!(goal.get(32, 24), 0.0, "nothing on the divider");
    }
}
