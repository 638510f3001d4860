//! How close a tray is to its goal.
//!
//! - [`region_error_mm`]: **the error** this system scores everywhere (CEM, `plan`, the
//!   evaluation, the live error, run history and previews): the mean |h − g| over the goal's
//!   region (where the operator drew the shape) plus the media that left the tray spread over
//!   the region's cells ([`region_spill_mm`]). Media moved to a cell outside the region is
//!   neither error nor spill (a pile's supply half is dug up by every scoop, and that is not
//!   the operator's concern); media over the rim always counts, so spilling can never lower it.
//!   A cell without a catch-tray scale estimates the spill from what it sees
//!   ([`cell_error_mm`]).
//! - [`error_with_spill_mm`]: the same over the whole tray (the error before goals had regions,
//!   reported beside it as "whole-tray error with spill"); the paper's plain L1 is
//!   [`HeightMap::mean_abs_diff_mm`], reported as "tray L1".
//! - [`in_goal_error_mm`]: mean |h − g| over the cells where the goal has media, so a goal
//!   that covers a small part of the tray is not drowned out by the empty cells around it.
//! - [`sinkhorn_emd_cm`]: a 2-D earth mover's distance with height as mass, both maps
//!   normalised to unit mass (how far, on average, the media would have to move to take the
//!   goal's shape), computed with entropic Sinkhorn iterations on a pooled grid.
//! - [`volume_moved_cm3`]: how much media an action displaced.

use scoopnet_models::grid::pool_mean;
use scoopnet_world::{Goal, HeightMap};
use serde::{Deserialize, Serialize};

/// The region error with spill, mm: the mean |state − goal| over the goal's region plus
/// `spilled_cm3` (what has left the tray) spread over the region's cells.
pub fn region_error_mm(state: &HeightMap, goal: &Goal, spilled_cm3: f64) -> f64 {
    goal.region_l1_mm(state) + region_spill_mm(goal, state.cell_cm(), spilled_cm3)
}

/// `spilled_cm3` as a height spread over the cells of `goal`'s region, mm (negative volumes
/// count 0).
pub fn region_spill_mm(goal: &Goal, cell_cm: f32, spilled_cm3: f64) -> f64 {
    let c = f64::from(cell_cm);
    let cells = goal.region.len().max(1) as f64;
    spilled_cm3.max(0.0) / (cells * c * c * 0.1)
}

/// The whole-tray error with spill, mm: `state`'s L1 to `goal` over every cell plus
/// `spilled_cm3` spread evenly over the tray's cells.
pub fn error_with_spill_mm(state: &HeightMap, goal: &HeightMap, spilled_cm3: f64) -> f64 {
    state.mean_abs_diff_mm(goal) + spill_mm(state, spilled_cm3)
}

/// `spilled_cm3` as a height spread over `tray`'s cells, mm (negative volumes count 0).
pub fn spill_mm(tray: &HeightMap, spilled_cm3: f64) -> f64 {
    let c = f64::from(tray.cell_cm());
    let cells = (tray.width() * tray.height()).max(1) as f64;
    spilled_cm3.max(0.0) / (cells * c * c * 0.1)
}

/// What a prediction says leaves the tray: the drop in the tray's volume from `before` to
/// `after`, cm³ (0 when it rises). For a net this is its predicted change in total volume;
/// the heuristic, which conserves volume inside the tray, predicts none; the oracle's
/// prediction carries the simulator's spill.
pub fn predicted_spill_cm3(before: &HeightMap, after: &HeightMap) -> f64 {
    (before.volume_cm3() - after.volume_cm3()).max(0.0)
}

/// What a cell that sees only its tray can tell has left it: the media it was given
/// (`media_cm3`, the configured initial media) minus the media it sees, cm³ (0 when it sees
/// as much or more). A running cell has no catch-tray scale, so this is its spill estimate;
/// perception's volume error goes into it (a few cm³ on a levelled tray).
pub fn missing_media_cm3(state: &HeightMap, media_cm3: f64) -> f64 {
    (media_cm3 - state.volume_cm3()).max(0.0)
}

/// The region error with spill of what a cell sees ([`region_error_mm`] with
/// [`missing_media_cm3`] as the spill): the live error, run history and previews of the
/// server.
pub fn cell_error_mm(state: &HeightMap, goal: &Goal, media_cm3: f64) -> f64 {
    region_error_mm(state, goal, missing_media_cm3(state, media_cm3))
}

/// Every error of one state to a goal, as reports list them side by side.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GoalErrors {
    /// The region error with spill ([`region_error_mm`]): what is optimised and reported.
    pub region_mm: f64,
    /// The whole-tray error with spill ([`error_with_spill_mm`]).
    pub tray_with_spill_mm: f64,
    /// The paper's plain L1 over the tray.
    pub tray_l1_mm: f64,
}

impl GoalErrors {
    pub fn of(state: &HeightMap, goal: &Goal, spilled_cm3: f64) -> Self {
        Self {
            region_mm: region_error_mm(state, goal, spilled_cm3),
            tray_with_spill_mm: error_with_spill_mm(state, &goal.map, spilled_cm3),
            tray_l1_mm: state.mean_abs_diff_mm(&goal.map),
        }
    }
}

/// Goal cells count as "having media" above this height, mm.
pub const GOAL_MEDIA_MM: f32 = 0.5;

/// Mean |state − goal| in mm over the cells where the goal is above [`GOAL_MEDIA_MM`];
/// `None` for an empty goal.
pub fn in_goal_error_mm(state: &HeightMap, goal: &HeightMap) -> Option<f64> {
    assert_eq!(
        (state.width(), state.height()),
        (goal.width(), goal.height()),
        "height-map shapes differ"
    );
    let (sum, n) = state
        .heights_mm()
        .iter()
        .zip(goal.heights_mm())
        .filter(|(_, g)| **g > GOAL_MEDIA_MM)
        .fold((0.0, 0usize), |(s, n), (h, g)| {
            (s + f64::from((h - g).abs()), n + 1)
        });
    (n > 0).then(|| sum / n as f64)
}

/// Volume of media that changed place between two states, cm³: half the summed |Δh|, so
/// moving 10 cm³ from one spot to another counts 10 (media lost over the walls counts half).
pub fn volume_moved_cm3(before: &HeightMap, after: &HeightMap) -> f64 {
    let c = f64::from(before.cell_cm());
    let cm3_per_mm = c * c * 0.1;
    0.5 * before
        .heights_mm()
        .iter()
        .zip(after.heights_mm())
        .map(|(a, b)| f64::from((a - b).abs()))
        .sum::<f64>()
        * cm3_per_mm
}

/// Settings of the Sinkhorn EMD.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SinkhornConfig {
    /// State cells pooled per side before transport (2: a 2 cm grid, 768 cells for the
    /// default tray).
    pub pool: usize,
    /// Entropic regularisation ε, cm. Smaller is closer to the exact EMD and slower.
    pub epsilon_cm: f64,
    pub max_iterations: usize,
    /// Stop when every marginal is within this (unit total mass) of its target.
    pub tolerance: f64,
}

impl Default for SinkhornConfig {
    fn default() -> Self {
        Self {
            pool: 2,
            epsilon_cm: 1.0,
            max_iterations: 2_000,
            tolerance: 1e-7,
        }
    }
}

/// The earth mover's distance between `state` and `goal` with heights as mass, each
/// normalised to unit total mass, in cm (Euclidean ground cost between cell centres).
/// `None` when either map is empty. It is the debiased Sinkhorn divergence
/// OT(a, b) − ½ OT(a, a) − ½ OT(b, b), so identical maps are 0 apart despite the entropic
/// blur; at ε = 1 cm it reads a few per cent short of the exact EMD (19.3 cm for a blob
/// moved 20 cm).
pub fn sinkhorn_emd_cm(
    state: &HeightMap,
    goal: &HeightMap,
    config: &SinkhornConfig,
) -> Option<f64> {
    let (a, b) = (pool_mean(state, config.pool), pool_mean(goal, config.pool));
    let (a, b) = (support(&a)?, support(&b)?);
    let ab = transport_cost(&a, &b, config);
    let aa = transport_cost(&a, &a, config);
    let bb = transport_cost(&b, &b, config);
    Some((ab - 0.5 * aa - 0.5 * bb).max(0.0))
}

/// Cell centres (cm) and unit-total masses of the cells with media.
type Support = (Vec<(f64, f64)>, Vec<f64>);

fn support(map: &HeightMap) -> Option<Support> {
    let cell = f64::from(map.cell_cm());
    {
        let total: f64 = map
            .heights_mm()
            .iter()
            .map(|&h| f64::from(h.max(0.0)))
            .sum();
        if total <= 0.0 {
            return None;
        }
        let (mut points, mut mass) = (Vec::new(), Vec::new());
        for j in 0..map.height() {
            for i in 0..map.width() {
                let h = f64::from(map.get(i, j).max(0.0));
                if h > 0.0 {
                    points.push(((i as f64 + 0.5) * cell, (j as f64 + 0.5) * cell));
                    mass.push(h / total);
                }
            }
        }
        Some((points, mass))
    }
}

/// The entropic optimal-transport cost between two supports.
fn transport_cost((pa, ma): &Support, (pb, mb): &Support, config: &SinkhornConfig) -> f64 {
    let (n, m) = (pa.len(), pb.len());
    // cost[i * m + j] and the Gibbs kernel exp(−cost / ε).
    let mut cost = vec![0.0f64; n * m];
    for (i, p) in pa.iter().enumerate() {
        for (j, q) in pb.iter().enumerate() {
            cost[i * m + j] = ((p.0 - q.0).powi(2) + (p.1 - q.1).powi(2)).sqrt();
        }
    }
    let kernel: Vec<f64> = cost
        .iter()
        .map(|c| (-c / config.epsilon_cm).exp())
        .collect();
    let (mut u, mut v) = (vec![1.0f64; n], vec![1.0f64; m]);
    let mut kv = vec![0.0f64; n];
    let mut ktu = vec![0.0f64; m];
    for _ in 0..config.max_iterations {
        for i in 0..n {
            let row = &kernel[i * m..(i + 1) * m];
            kv[i] = row.iter().zip(&v).map(|(k, v)| k * v).sum();
            u[i] = ma[i] / kv[i].max(f64::MIN_POSITIVE);
        }
        ktu.iter_mut().for_each(|x| *x = 0.0);
        for i in 0..n {
            let row = &kernel[i * m..(i + 1) * m];
            for (t, k) in ktu.iter_mut().zip(row) {
                *t += k * u[i];
            }
        }
        for j in 0..m {
            v[j] = mb[j] / ktu[j].max(f64::MIN_POSITIVE);
        }
        // After the v update the columns are exact; check the rows.
        let row_error = (0..n)
            .map(|i| {
                let row = &kernel[i * m..(i + 1) * m];
                let r: f64 = row.iter().zip(&v).map(|(k, v)| k * v).sum::<f64>() * u[i];
                (r - ma[i]).abs()
            })
            .sum::<f64>();
        if row_error < config.tolerance {
            break;
        }
    }
    let mut total = 0.0;
    for i in 0..n {
        for j in 0..m {
            total += u[i] * kernel[i * m + j] * v[j] * cost[i * m + j];
        }
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blob(w: usize, h: usize, at: (usize, usize), size: usize, mm: f32) -> HeightMap {
        let mut map = HeightMap::zeros(w, h, 1.0);
        for j in at.1..at.1 + size {
            for i in at.0..at.0 + size {
                map.set(i, j, mm);
            }
        }
        map
    }

    #[test]
    fn the_emd_of_a_shifted_blob_is_the_shift() {
        let config = SinkhornConfig::default();
        let a = blob(64, 48, (10, 10), 6, 20.0);
        let same = sinkhorn_emd_cm(&a, &a, &config).unwrap();
        assert!(same < 1e-9, "identical maps: {same} cm");
        for shift in [8usize, 20] {
            let b = blob(64, 48, (10 + shift, 10), 6, 20.0);
            let d = sinkhorn_emd_cm(&a, &b, &config).unwrap();
            // The debiased divergence reads a few per cent short of the exact EMD.
            assert!(
                (d - shift as f64).abs() < 0.3 + 0.05 * shift as f64,
                "shift {shift}: {d} cm"
            );
        }
        // Mass, not height, is what moves: a blob twice as high is at the same distance.
        let c = blob(64, 48, (30, 10), 6, 40.0);
        let d = sinkhorn_emd_cm(&a, &c, &config).unwrap();
        assert!((d - 20.0).abs() < 1.3, "{d}");
        assert!(sinkhorn_emd_cm(&a, &HeightMap::zeros(64, 48, 1.0), &config).is_none());
    }

    #[test]
    fn the_region_error_ignores_media_moved_outside_the_region_and_counts_every_spill() {
        use scoopnet_world::Region;
        let mut map = HeightMap::zeros(8, 2, 1.0);
        map.set(6, 0, 20.0);
        // Judged on the right half (i ≥ 4): 8 cells.
        let goal = Goal::new(map, Region::from_fn(8, 2, |i, _| i >= 4));
        let mut state = HeightMap::zeros(8, 2, 1.0);
        let before = region_error_mm(&state, &goal, 0.0);
        assert_eq!(before, 20.0 / 8.0);
        // Media piled on the supply half changes nothing.
        state.set(0, 0, 40.0);
        assert_eq!(region_error_mm(&state, &goal, 0.0), before);
        // Spilled media is spread over the region's 8 cells, not the tray's 16: 1.6 cm³ is
        // 16 mm over one 1 cm² cell, 2 mm over the region.
        assert!((region_error_mm(&state, &goal, 1.6) - (before + 2.0)).abs() < 1e-9);
        // The whole-tray error sees the supply half's media.
        let all = GoalErrors::of(&state, &goal, 0.0);
        assert_eq!(all.tray_l1_mm, 60.0 / 16.0);
        assert_eq!(all.tray_with_spill_mm, all.tray_l1_mm);
        assert_eq!(all.region_mm, before);
    }

    #[test]
    fn in_goal_error_ignores_cells_outside_the_goal_and_moved_volume_counts_once() {
        let goal = blob(8, 8, (0, 0), 2, 10.0);
        let mut state = HeightMap::zeros(8, 8, 1.0);
        state.set(7, 7, 50.0); // outside the goal: not counted
        state.set(0, 0, 4.0);
        assert_eq!(in_goal_error_mm(&state, &goal), Some((6.0 + 30.0) / 4.0));
        assert_eq!(in_goal_error_mm(&state, &HeightMap::zeros(8, 8, 1.0)), None);
        let mut moved = state.clone();
        moved.set(7, 7, 0.0);
        moved.set(3, 3, 50.0);
        // 50 mm over one 1 cm² cell is 5 cm³, moved once.
        assert!((volume_moved_cm3(&state, &moved) - 5.0).abs() < 1e-9);
    }
}
