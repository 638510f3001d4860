//! Goals the beans can hold.
//!
//! Media stands no steeper than its angle of repose (32° for the default beans). A drawn goal
//! may ask for more: the paper's G stands 45 mm tall in strokes about 3 cm wide, walls near
//! 70°. No robot can make such a goal, and its error cannot tell a good attempt from a bad one.
//! So every goal is measured against the angle ([`steepness`]), and [`holdable`] finds the
//! nearest shape the media can hold at the same volume: the floor of the drawn goal's error.
//!
//! **What "holdable" means.** Between any two 8-neighbour cells of the same half (the divider
//! and the walls hold media, so no slope is asked of them) the height difference is at most
//! tan(repose) × their distance.
//!
//! **How the nearest holdable shape is found.** Per half, the linear programme
//!
//! ```text
//! minimise Σ |x − g|   subject to  |x_a − x_b| ≤ tan(repose)·d_ab  (8-neighbour pairs),
//!                                  Σ x = Σ g,  x ≥ 0
//! ```
//!
//! is solved by the primal–dual hybrid gradient method (Chambolle & Pock 2011), started from
//! the drawn goal avalanched to the angle (what the beans would do to it, a feasible point).
//! Its iterate is made exactly feasible (scaled to the volume, then avalanched to the angle with
//! the world's mass-exact relaxation), and the dual iterate gives a lower bound on the
//! programme's optimum, so each answer carries a certificate: [`Holdable::lower_bound_mm`].
//! It stops when the feasible answer is within [`GAP_TOLERANCE`] of that bound, or after
//! [`MAX_ITERATIONS`].

use scoopnet_world::{
    Goal, Half, HeightMap, Region, RelaxParams, SimConfig, SimRng, Tray, TrayGrid,
};

/// The solver stops once the feasible answer's distance is within this fraction of the dual
/// lower bound.
pub const GAP_TOLERANCE: f64 = 0.01;
/// PDHG iterations at most, per half.
pub const MAX_ITERATIONS: usize = 20_000;
/// A goal counts as holdable when no slope exceeds the angle of repose by more than this.
pub const SLOPE_TOLERANCE_DEG: f64 = 0.25;

/// How steep a goal stands.
#[derive(Debug, Clone, PartialEq)]
pub struct Steepness {
    /// The steepest slope between 8-neighbours of one half, degrees.
    pub steepest_deg: f64,
    /// The cells at either end of a slope steeper than the repose angle (beyond
    /// [`SLOPE_TOLERANCE_DEG`]).
    pub too_steep: Region,
}

/// The nearest holdable shape to a goal.
#[derive(Debug, Clone, PartialEq)]
pub struct Holdable {
    /// The goal the media can hold: the same region, heights within the angle of repose, the
    /// same volume in each half. The drawn goal itself when it was already holdable.
    pub goal: Goal,
    /// How the drawn goal stands.
    pub drawn: Steepness,
    /// The angle of repose it was measured against, degrees.
    pub repose_deg: f64,
    /// Mean |drawn − holdable| over the goal's region, mm: the floor no robot can beat on the
    /// drawn goal.
    pub distance_mm: f64,
    /// A lower bound on that distance for any holdable shape of the same volume (the dual
    /// bound of the programme), mm; `distance_mm` is at most [`GAP_TOLERANCE`] above it
    /// unless the iteration budget ran out. `None` when the region leaves out part of a half
    /// that had to change (the programme's objective is the whole half's distance).
    pub lower_bound_mm: Option<f64>,
    /// PDHG iterations spent (0 when the goal was already holdable).
    pub iterations: usize,
}

impl Holdable {
    /// Whether the drawn goal was already holdable (and so is returned unchanged).
    pub fn unchanged(&self) -> bool {
        self.iterations == 0 && self.distance_mm == 0.0
    }
}

/// The 8-neighbour pairs of floor cells in one half: `(a, b, distance in cells)`, each once.
fn neighbour_pairs(grid: &TrayGrid) -> Vec<(usize, usize, f64)> {
    let mut pairs = Vec::with_capacity(grid.len() * 4);
    for j in 0..grid.ny {
        for i in 0..grid.nx {
            let Some(half) = grid.half_of_column(i) else {
                continue;
            };
            let a = j * grid.nx + i;
            for (di, dj, d) in [
                (1isize, 0isize, 1.0),
                (0, 1, 1.0),
                (1, 1, std::f64::consts::SQRT_2),
                (-1, 1, std::f64::consts::SQRT_2),
            ] {
                let (ni, nj) = (i as isize + di, j as isize + dj);
                if ni < 0 || ni >= grid.nx as isize || nj >= grid.ny as isize {
                    continue;
                }
                let (ni, nj) = (ni as usize, nj as usize);
                if grid.half_of_column(ni) == Some(half) {
                    pairs.push((a, nj * grid.nx + ni, d));
                }
            }
        }
    }
    pairs
}

/// tan(repose) as mm of height per cell of distance.
fn max_rise_mm_per_cell(config: &SimConfig, grid: &TrayGrid) -> f64 {
    config.media.repose_deg.to_radians().tan() * grid.cell_cm * 10.0
}

/// How steep `map` stands on `config`'s tray.
pub fn steepness(config: &SimConfig, map: &HeightMap) -> Steepness {
    let grid = TrayGrid::new(&config.tray);
    let h = map.heights_mm();
    let cell_mm = grid.cell_cm * 10.0;
    let limit = (config.media.repose_deg + SLOPE_TOLERANCE_DEG).to_radians();
    let mut steep = vec![false; grid.len()];
    let mut steepest = 0.0f64;
    for (a, b, d) in neighbour_pairs(&grid) {
        let angle = (f64::from((h[a] - h[b]).abs()) / (d * cell_mm)).atan();
        steepest = steepest.max(angle);
        if angle > limit {
            steep[a] = true;
            steep[b] = true;
        }
    }
    Steepness {
        steepest_deg: steepest.to_degrees(),
        too_steep: Region::from_cells(grid.nx, grid.ny, steep).expect("grid shape"),
    }
}

/// The nearest shape to `goal` that the media can hold at the same volume (module docs).
pub fn holdable(config: &SimConfig, goal: &Goal) -> Holdable {
    let grid = TrayGrid::new(&config.tray);
    let drawn = steepness(config, &goal.map);
    if drawn.too_steep.is_empty() {
        return Holdable {
            goal: goal.clone(),
            drawn,
            repose_deg: config.media.repose_deg,
            distance_mm: 0.0,
            lower_bound_mm: Some(0.0),
            iterations: 0,
        };
    }
    let pairs = neighbour_pairs(&grid);
    let rise = max_rise_mm_per_cell(config, &grid);
    let start = avalanched(config, &goal.map, rise);
    let mut map = goal.map.clone();
    let (mut lower_sum, mut iterations, mut bounded) = (0.0, 0, true);
    for half in [Half::Left, Half::Right] {
        let cells: Vec<usize> = (0..grid.ny)
            .flat_map(|j| grid.columns(half).map(move |i| j * grid.nx + i))
            .collect();
        let steep_here = cells.iter().any(|&k| drawn.too_steep.contains(k));
        if !steep_here {
            continue;
        }
        let solved = solve_half(config, &goal.map, &start, &cells, &pairs, rise);
        for (&k, &x) in cells.iter().zip(&solved.x) {
            map.heights_mm_mut()[k] = x as f32;
        }
        lower_sum += solved.lower_bound_sum_mm;
        bounded &= cells.iter().all(|&k| goal.region.contains(k));
        iterations += solved.iterations;
    }
    let region_cells = goal.region.len().max(1) as f64;
    let holdable_goal = Goal::new(map, goal.region.clone());
    Holdable {
        distance_mm: holdable_goal.region_l1_mm(&goal.map),
        goal: holdable_goal,
        drawn,
        repose_deg: config.media.repose_deg,
        lower_bound_mm: bounded.then(|| lower_sum / region_cells),
        iterations,
    }
}

/// One half's answer.
struct HalfSolution {
    /// Heights of the half's cells, feasible.
    x: Vec<f64>,
    /// The dual lower bound on Σ|x − g| over the half, mm.
    lower_bound_sum_mm: f64,
    iterations: usize,
}

/// `map` avalanched (mass-exactly, without jitter) until no step exceeds `rise_mm` per cell.
fn avalanched(config: &SimConfig, map: &HeightMap, rise_mm: f64) -> HeightMap {
    let mut tray = Tray::from_height_map(&config.tray, map).expect("goal on the tray's grid");
    let params = RelaxParams {
        max_step_axis_mm: rise_mm,
        max_step_diag_mm: rise_mm * std::f64::consts::SQRT_2,
        jitter: 0.0,
        tolerance_mm: 0.005,
        max_sweeps: 4_000,
        interlock_mm: 0.0,
    };
    let all = tray.all_cells();
    tray.relax(&params, &mut SimRng::seed_from_u64(0), all);
    tray.height_map()
}

/// PDHG on one half (module docs). `start` is a feasible point (the avalanched goal).
fn solve_half(
    config: &SimConfig,
    goal: &HeightMap,
    start: &HeightMap,
    cells: &[usize],
    pairs: &[(usize, usize, f64)],
    rise_mm: f64,
) -> HalfSolution {
    let n = cells.len();
    let mut local = vec![usize::MAX; goal.heights_mm().len()];
    for (l, &k) in cells.iter().enumerate() {
        local[k] = l;
    }
    // Edges of this half, in local indices, with their largest rise.
    let edges: Vec<(usize, usize, f64)> = pairs
        .iter()
        .filter(|(a, _, _)| local[*a] != usize::MAX)
        .map(|&(a, b, d)| (local[a], local[b], rise_mm * d))
        .collect();
    let g: Vec<f64> = cells
        .iter()
        .map(|&k| f64::from(goal.heights_mm()[k]))
        .collect();
    let volume: f64 = g.iter().sum();
    // The volume row is scaled by w = 1/√n so that ‖K‖² ≤ 2·8 + 1.
    let w = 1.0 / (n as f64).sqrt();
    let norm_k = (2.0 * 8.0 + 1.0f64).sqrt();
    // Heights are tens of mm, duals of order 1: the primal step is the larger.
    let ratio = 10.0;
    let (tau, sigma) = (ratio / norm_k, 0.99 / (ratio * norm_k));

    let mut x: Vec<f64> = cells
        .iter()
        .map(|&k| f64::from(start.heights_mm()[k]))
        .collect();
    let mut x_bar = x.clone();
    let mut y = vec![0.0f64; edges.len()];
    let mut y_volume = 0.0f64;
    let mut kt_y = vec![0.0f64; n];
    let mut best = repair(config, goal, cells, &x, volume);
    let mut best_distance = l1(&best, &g);
    let mut lower = f64::NEG_INFINITY;
    let mut iterations = 0;
    while iterations < MAX_ITERATIONS {
        iterations += 1;
        // Dual step: y ← prox_{σG*}(y + σ K x̄), G the box |z_e| ≤ s_e and the volume row.
        for (e, &(a, b, s)) in edges.iter().enumerate() {
            let v = y[e] + sigma * (x_bar[a] - x_bar[b]);
            y[e] = v - sigma * (v / sigma).clamp(-s, s);
        }
        let sum_bar: f64 = x_bar.iter().sum();
        y_volume += sigma * (w * sum_bar - w * volume);
        // Primal step: x ← prox_{τf}(x − τ Kᵀy), f = ‖x − g‖₁ + ι{x ≥ 0}.
        kt_y.iter_mut().for_each(|c| *c = w * y_volume);
        for (e, &(a, b, _)) in edges.iter().enumerate() {
            kt_y[a] += y[e];
            kt_y[b] -= y[e];
        }
        for l in 0..n {
            let v = x[l] - tau * kt_y[l];
            let u = v - g[l];
            let shrunk = u.signum() * (u.abs() - tau).max(0.0);
            let next = (g[l] + shrunk).max(0.0);
            x_bar[l] = 2.0 * next - x[l];
            x[l] = next;
        }
        if iterations % 250 == 0 || iterations == MAX_ITERATIONS {
            lower = lower.max(dual_bound(&edges, &g, &y, &kt_y, y_volume, w, volume));
            let candidate = repair(config, goal, cells, &x, volume);
            let distance = l1(&candidate, &g);
            if distance < best_distance {
                best = candidate;
                best_distance = distance;
            }
            if best_distance - lower <= GAP_TOLERANCE * best_distance {
                break;
            }
        }
    }
    HalfSolution {
        x: best,
        lower_bound_sum_mm: lower.max(0.0),
        iterations,
    }
}

fn l1(x: &[f64], g: &[f64]) -> f64 {
    x.iter().zip(g).map(|(x, g)| (x - g).abs()).sum()
}

/// The dual function at `y` (made feasible by raising the volume dual), a lower bound on
/// the programme's optimum Σ|x − g|. `kt_y` is Kᵀy at `y`.
fn dual_bound(
    edges: &[(usize, usize, f64)],
    g: &[f64],
    y: &[f64],
    kt_y: &[f64],
    y_volume: f64,
    w: f64,
    volume: f64,
) -> f64 {
    // c = Kᵀy must be ≥ −1 everywhere for min over x ≥ 0 of Σ|x − g| + c·x to be finite;
    // adding to the volume dual adds w to every c.
    let lowest = kt_y.iter().copied().fold(f64::INFINITY, f64::min);
    let shift = ((-1.0 - lowest) / w).max(0.0);
    let y_v = y_volume + shift;
    let inner: f64 = kt_y
        .iter()
        .zip(g)
        .map(|(c, g)| {
            let c = c + w * shift;
            if c <= 1.0 { c * g } else { *g }
        })
        .sum();
    let box_term: f64 = edges.iter().zip(y).map(|((_, _, s), y)| s * y.abs()).sum();
    inner - box_term - y_v * w * volume
}

/// `x` made exactly feasible: non-negative, scaled to `volume`, and avalanched to the angle
/// (volume-exact). Returns the half's heights.
fn repair(
    config: &SimConfig,
    goal: &HeightMap,
    cells: &[usize],
    x: &[f64],
    volume: f64,
) -> Vec<f64> {
    let sum: f64 = x.iter().map(|v| v.max(0.0)).sum();
    let scale = if sum > 0.0 { volume / sum } else { 0.0 };
    let mut map = goal.clone();
    for (&k, &v) in cells.iter().zip(x) {
        map.heights_mm_mut()[k] = (v.max(0.0) * scale) as f32;
    }
    let grid = TrayGrid::new(&config.tray);
    let settled = avalanched(config, &map, max_rise_mm_per_cell(config, &grid));
    cells
        .iter()
        .map(|&k| f64::from(settled.heights_mm()[k]))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::{GlyphSpec, LIBRE_BASKERVILLE_BOLD, PileSpec, glyph_goal, pile_goal};

    fn goal_on_right(config: &SimConfig, map: HeightMap) -> Goal {
        Goal::new(map, Region::half(&TrayGrid::new(&config.tray), Half::Right))
    }

    #[test]
    fn a_goal_within_the_angle_comes_back_unchanged() {
        let config = SimConfig::default();
        let pile = goal_on_right(
            &config,
            pile_goal(&config, &PileSpec::paper_default(&config)),
        );
        let steep = steepness(&config, &pile.map);
        assert!(steep.steepest_deg < 30.0, "{}", steep.steepest_deg);
        let held = holdable(&config, &pile);
        assert!(held.unchanged());
        assert_eq!(held.goal, pile);
    }

    #[test]
    fn the_drawn_g_becomes_a_holdable_g_of_the_same_volume_near_the_lp_optimum() {
        let config = SimConfig::default();
        let drawn = glyph_goal(
            &config,
            &GlyphSpec::paper_g(&config),
            LIBRE_BASKERVILLE_BOLD,
        )
        .unwrap();
        let goal = goal_on_right(&config, drawn);
        let steep = steepness(&config, &goal.map);
        assert!(
            steep.steepest_deg > 60.0,
            "the drawn G's walls: {}",
            steep.steepest_deg
        );
        assert!(steep.too_steep.len() > 100);
        let held = holdable(&config, &goal);
        // Same volume (within 0.5 %), no slope steeper than the angle by more than 1°.
        let (before, after) = (goal.map.volume_cm3(), held.goal.map.volume_cm3());
        assert!(
            (after - before).abs() < 0.005 * before,
            "{before} -> {after} cm³"
        );
        let now = steepness(&config, &held.goal.map);
        assert!(
            now.steepest_deg <= config.media.repose_deg + 1.0,
            "{} degrees",
            now.steepest_deg
        );
        assert!(now.too_steep.is_empty());
        // Nearer than what the beans would make of it, and within the solver's certificate.
        let grid = TrayGrid::new(&config.tray);
        let rise = max_rise_mm_per_cell(&config, &grid);
        let relaxed = avalanched(&config, &goal.map, rise);
        let relaxed_distance = goal.region_l1_mm(&relaxed);
        assert!(
            held.distance_mm < relaxed_distance,
            "{} vs avalanched {relaxed_distance} mm",
            held.distance_mm
        );
        let bound = held.lower_bound_mm.expect("the region is the G's half");
        assert!(bound <= held.distance_mm + 1e-9);
        assert!(
            held.distance_mm <= (1.0 + 2.0 * GAP_TOLERANCE) * bound,
            "distance {} mm, bound {bound} mm after {} iterations",
            held.distance_mm,
            held.iterations
        );
        // Nothing moved off the half the G is on.
        for (k, &h) in held.goal.map.heights_mm().iter().enumerate() {
            if !goal.region.contains(k) {
                assert_eq!(h, goal.map.heights_mm()[k]);
            }
        }
    }

    #[test]
    fn a_single_tall_column_spreads_into_a_cone() {
        let config = SimConfig::default();
        let grid = TrayGrid::new(&config.tray);
        let mut map = HeightMap::zeros(grid.nx, grid.ny, 1.0);
        map.set(48, 24, 90.0);
        let held = holdable(&config, &goal_on_right(&config, map.clone()));
        let top = held.goal.map.max_mm();
        assert!(top < 20.0, "peak {top} mm");
        assert!((held.goal.map.volume_cm3() - map.volume_cm3()).abs() < 0.005 * 9.0);
        assert!(steepness(&config, &held.goal.map).too_steep.is_empty());
    }
}
