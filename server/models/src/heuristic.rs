//! The hand-coded baseline (paper §4.3).
//!
//! Draw a line from start to end; remove all media within w/2 of it (nothing before the start
//! or after the end); split the removed volume by the sign of the scoop angle interpolated at
//! each cell into scooped (c, angle > 0) and pushed (p, angle ≤ 0); add a narrow Gaussian of
//! volume p at the end point and one of volume c at the dump point.

use scoopnet_world::{HeightMap, ScoopDump, SimConfig};

use crate::{Dynamics, Prediction};

/// Knobs of the heuristic.
#[derive(Debug, Clone, PartialEq)]
pub struct HeuristicParams {
    /// w: the scoop's width. Default: the spoon's bowl width (6 cm).
    pub scoop_width_cm: f64,
    /// σ of the "narrow" Gaussians. Default 1.5 cm.
    pub gaussian_sigma_cm: f64,
}

/// The heuristic baseline model.
#[derive(Debug, Clone)]
pub struct Heuristic {
    pub params: HeuristicParams,
}

impl Heuristic {
    pub fn new(config: &SimConfig) -> Self {
        Self::with_params(HeuristicParams {
            scoop_width_cm: config.spoon.bowl_width_cm,
            gaussian_sigma_cm: 1.5,
        })
    }

    pub fn with_params(params: HeuristicParams) -> Self {
        Self { params }
    }

    /// One prediction.
    pub fn predict_one(&self, state: &HeightMap, action: &ScoopDump) -> Prediction {
        let mut map = state.clone();
        let (w, h) = (map.width(), map.height());
        let c = f64::from(map.cell_cm());
        let cm3_per_mm = c * c * 0.1;
        let (sx, sy) = (action.start_x_cm, action.start_y_cm);
        let (dx, dy) = (action.end_x_cm - sx, action.end_y_cm - sy);
        let length = (dx * dx + dy * dy).sqrt();
        let (ux, uy) = if length > 1e-9 {
            (dx / length, dy / length)
        } else {
            (1.0, 0.0)
        };
        let half_width = 0.5 * self.params.scoop_width_cm;
        let reach = length + half_width + c;
        let i0 = ((sx.min(action.end_x_cm) - half_width) / c)
            .floor()
            .max(0.0) as usize;
        let i1 = (((sx.max(action.end_x_cm) + half_width) / c).ceil().max(0.0) as usize).min(w);
        let j0 = ((sy.min(action.end_y_cm) - half_width) / c)
            .floor()
            .max(0.0) as usize;
        let j1 = (((sy.max(action.end_y_cm) + half_width) / c).ceil().max(0.0) as usize).min(h);
        debug_assert!(reach > 0.0);
        let (mut scooped, mut pushed) = (0.0, 0.0);
        let heights = map.heights_mm_mut();
        for j in j0..j1 {
            for i in i0..i1 {
                let (px, py) = ((i as f64 + 0.5) * c - sx, (j as f64 + 0.5) * c - sy);
                let along = px * ux + py * uy;
                let across = px * uy - py * ux;
                if along < 0.0 || along > length || across.abs() > half_width {
                    continue;
                }
                let k = j * w + i;
                let volume = f64::from(heights[k]) * cm3_per_mm;
                heights[k] = 0.0;
                let t = if length > 1e-9 { along / length } else { 0.0 };
                let angle =
                    action.start_angle_deg + (action.end_angle_deg - action.start_angle_deg) * t;
                if angle > 0.0 {
                    scooped += volume;
                } else {
                    pushed += volume;
                }
            }
        }
        let after_scoop = map.clone();
        let sigma = self.params.gaussian_sigma_cm;
        add_gaussian(&mut map, action.end_x_cm, action.end_y_cm, sigma, pushed);
        add_gaussian(&mut map, action.dump_x_cm, action.dump_y_cm, sigma, scooped);
        Prediction {
            next: map,
            after_scoop: Some(after_scoop),
        }
    }
}

/// Adds a Gaussian bump of exactly `volume_cm3` (renormalised over the cells inside the map).
fn add_gaussian(map: &mut HeightMap, x_cm: f64, y_cm: f64, sigma_cm: f64, volume_cm3: f64) {
    if volume_cm3 <= 0.0 {
        return;
    }
    let (w, h) = (map.width(), map.height());
    let c = f64::from(map.cell_cm());
    let radius = 3.5 * sigma_cm;
    let i0 = ((x_cm - radius) / c).floor().max(0.0) as usize;
    let i1 = (((x_cm + radius) / c).ceil().max(0.0) as usize).min(w);
    let j0 = ((y_cm - radius) / c).floor().max(0.0) as usize;
    let j1 = (((y_cm + radius) / c).ceil().max(0.0) as usize).min(h);
    let inv_two_sigma_sq = 1.0 / (2.0 * sigma_cm * sigma_cm);
    let (cols, rows) = (i1.saturating_sub(i0), j1.saturating_sub(j0));
    if cols == 0 || rows == 0 {
        return;
    }
    let mut weights = vec![0.0f64; cols * rows];
    let mut total = 0.0;
    for j in j0..j1 {
        for i in i0..i1 {
            let (px, py) = ((i as f64 + 0.5) * c - x_cm, (j as f64 + 0.5) * c - y_cm);
            let weight = (-(px * px + py * py) * inv_two_sigma_sq).exp();
            weights[(j - j0) * cols + (i - i0)] = weight;
            total += weight;
        }
    }
    if total <= 0.0 {
        return;
    }
    let mm_per_weight = volume_cm3 / total / (c * c * 0.1);
    let heights = map.heights_mm_mut();
    for j in j0..j1 {
        for i in i0..i1 {
            heights[j * w + i] += (weights[(j - j0) * cols + (i - i0)] * mm_per_weight) as f32;
        }
    }
}

impl Dynamics for Heuristic {
    fn name(&self) -> &str {
        "heuristic"
    }

    fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
        actions
            .iter()
            .map(|action| self.predict_one(state, action))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use scoopnet_world::Simulator;

    fn straight(angle: f64) -> ScoopDump {
        ScoopDump {
            start_x_cm: 5.0,
            start_y_cm: 24.0,
            start_angle_deg: angle,
            end_x_cm: 25.0,
            end_y_cm: 24.0,
            end_angle_deg: angle,
            roll_deg: 0.0,
            dump_x_cm: 48.0,
            dump_y_cm: 24.0,
        }
    }

    #[test]
    fn a_positive_scoop_clears_a_strip_and_moves_its_volume_to_the_dump() {
        let sim = Simulator::new(SimConfig::default(), 1);
        let state = sim.height_map();
        let p = Heuristic::new(&SimConfig::default()).predict_one(&state, &straight(30.0));
        let scoop = p.after_scoop.unwrap();
        // The 6 cm strip along y = 24 from x = 5 to 25 is empty; beside and beyond it is not.
        assert_eq!(scoop.get(15, 24), 0.0);
        assert_eq!(scoop.get(15, 21), 0.0);
        assert_eq!(scoop.get(15, 26), 0.0);
        assert!(scoop.get(15, 20) > 30.0 && scoop.get(15, 27) > 30.0);
        assert!(scoop.get(3, 24) > 30.0 && scoop.get(27, 24) > 30.0);
        // Volume is conserved, and all of it went to the dump (angle > 0).
        assert!((p.next.volume_cm3() - state.volume_cm3()).abs() < 0.5);
        let removed = state.volume_cm3() - scoop.volume_cm3();
        let around_dump: f64 = (40..57)
            .flat_map(|i| (16..33).map(move |j| (i, j)))
            .map(|(i, j)| f64::from(p.next.get(i, j)))
            .sum::<f64>()
            * 0.1;
        assert!(
            (around_dump - removed).abs() < 1.0,
            "{around_dump} vs {removed}"
        );
    }

    #[test]
    fn a_negative_sweep_leaves_its_volume_at_the_end_point() {
        let sim = Simulator::new(SimConfig::default(), 1);
        let state = sim.height_map();
        let p = Heuristic::new(&SimConfig::default()).predict_one(&state, &straight(-30.0));
        assert!(p.next.get(25, 24) > state.get(25, 24) + 50.0);
        assert_eq!(p.next.get(48, 24), 0.0);
    }

    #[test]
    fn a_wide_gaussian_still_deposits_all_its_volume() {
        let sim = Simulator::new(SimConfig::default(), 1);
        let state = sim.height_map();
        let wide = Heuristic::with_params(HeuristicParams {
            scoop_width_cm: 6.0,
            gaussian_sigma_cm: 5.0,
        });
        let p = wide.predict_one(&state, &straight(30.0));
        assert!((p.next.volume_cm3() - state.volume_cm3()).abs() < 0.5);
    }
}
