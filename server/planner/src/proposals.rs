//! Where CEM's first iteration looks: candidates that move beans toward the goal.
//!
//! Drawn uniformly over the 9 parameters (the paper's sampler), about one candidate in ten
//! lowers the error: most scoop where there is nothing to take or dump where nothing is
//! wanted. The guided sampler draws most of them from a **transport plan** between the
//! *surplus* (media above the goal inside the region, and all media outside it) and the
//! *deficit* (goal above the media inside the region), on a 2 cm grid: each candidate scoops
//! through a surplus cell along the direction to its matched deficit and dumps there, its
//! scoop length sized to what the surplus holds and its angles drawn among those that
//! collect. The rest stay uniform, so the search still explores (pushes, odd angles).
//!
//! The plan is the greedy transport on sorted distances: pairs of surplus and deficit cells
//! nearest first, each moving as much as both still hold. It is the earth mover's plan when
//! the cells lie on a line and close to it on the grid; it is cheap (a few milliseconds), and
//! the candidates only need to point the right way, not to be optimal.

use scoopnet_world::{
    ActionBounds, Goal, Half, HeightMap, ROLL_RANGE_DEG, ScoopDump, SimConfig, SimRng, TrayGrid,
};
use serde::{Deserialize, Serialize};

/// Where CEM's first iteration draws its candidates.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Proposals {
    /// Mostly from the transport plan between surplus and deficit ([`TransportPlan`]), the
    /// rest uniform. The default.
    #[default]
    Guided,
    /// Uniformly within bounds (the paper's sampler).
    Uniform,
}

impl Proposals {
    pub const ALL: [Proposals; 2] = [Proposals::Guided, Proposals::Uniform];

    pub fn name(self) -> &'static str {
        match self {
            Proposals::Guided => "guided",
            Proposals::Uniform => "uniform",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == name)
    }
}

impl std::fmt::Display for Proposals {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The actions a cell may take and what the guided sampler knows of its tray and spoon.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionSpace {
    /// Every candidate lies within these.
    pub bounds: ActionBounds,
    pub grid: TrayGrid,
    /// Width of the strip the bowl sweeps with its front leading, cm.
    pub spoon_width_cm: f64,
    /// What a well-filled heaped spoon carries, cm³ (the scoop length is sized to it).
    pub spoon_load_cm3: f64,
    /// Media the tip leaves on the floor, mm (not available to a scoop).
    pub residual_mm: f64,
}

impl ActionSpace {
    pub fn for_config(config: &SimConfig) -> Self {
        let spoon = &config.spoon;
        Self {
            bounds: ActionBounds::for_config(config),
            grid: TrayGrid::new(&config.tray),
            spoon_width_cm: spoon.bowl_width_cm,
            spoon_load_cm3: spoon.capacity_cm3
                * (1.0 + spoon.heap_fraction)
                * config.media.fill_mean,
            residual_mm: config.media.residual_layer_mm,
        }
    }
}

/// Media to carry from one place to another.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Move {
    /// Centre of the surplus it comes from, tray frame, cm.
    pub from_cm: (f64, f64),
    /// Centre of the deficit it goes to, cm.
    pub to_cm: (f64, f64),
    pub volume_cm3: f64,
}

/// A transport plan from `state`'s surplus to its deficit against a goal (module docs).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TransportPlan {
    pub moves: Vec<Move>,
    /// Media the goal's region lacks, cm³.
    pub deficit_cm3: f64,
    /// Media a scoop could take that the goal does not want where it is, cm³.
    pub surplus_cm3: f64,
}

/// Cells pooled per side for the plan.
const POOL: usize = 2;

/// Surplus and deficit cells paired at most, each (the largest kept).
const MAX_PAIRED: usize = 2048;

/// One pooled cell's surplus or deficit: its volume-weighted centre and volume.
#[derive(Debug, Clone, Copy)]
struct Mass {
    x_cm: f64,
    y_cm: f64,
    volume_cm3: f64,
}

/// Surplus of cell `k` above what a scoop leaves and what the goal wants there, mm.
fn surplus_mm(state: &HeightMap, goal: &Goal, residual_mm: f64, k: usize) -> f64 {
    let h = f64::from(state.heights_mm()[k]);
    let wanted = if goal.region.contains(k) {
        f64::from(goal.map.heights_mm()[k])
    } else {
        0.0
    };
    (h - wanted.max(residual_mm)).max(0.0)
}

impl TransportPlan {
    /// The plan for `state` toward `goal` on `space`'s tray.
    pub fn new(state: &HeightMap, goal: &Goal, space: &ActionSpace) -> Self {
        let grid = &space.grid;
        let (pw, ph) = (grid.nx.div_ceil(POOL), grid.ny.div_ceil(POOL));
        let c = grid.cell_cm;
        let cm3_per_mm = grid.cm3_per_mm();
        // Pooled per half, so that no pooled cell straddles the divider: [half][pj][pi].
        let empty = Mass {
            x_cm: 0.0,
            y_cm: 0.0,
            volume_cm3: 0.0,
        };
        let mut surplus = vec![empty; 2 * pw * ph];
        let mut deficit = vec![empty; 2 * pw * ph];
        for j in 0..grid.ny {
            for i in 0..grid.nx {
                let Some(half) = grid.half_of_column(i) else {
                    continue;
                };
                let k = j * grid.nx + i;
                let p = (half as usize) * pw * ph + (j / POOL) * pw + i / POOL;
                let (x, y) = ((i as f64 + 0.5) * c, (j as f64 + 0.5) * c);
                let s = surplus_mm(state, goal, space.residual_mm, k) * cm3_per_mm;
                let d = if goal.region.contains(k) {
                    f64::from(goal.map.heights_mm()[k] - state.heights_mm()[k]).max(0.0)
                        * cm3_per_mm
                } else {
                    0.0
                };
                for (masses, v) in [(&mut surplus, s), (&mut deficit, d)] {
                    if v > 0.0 {
                        let m = &mut masses[p];
                        m.x_cm += x * v;
                        m.y_cm += y * v;
                        m.volume_cm3 += v;
                    }
                }
            }
        }
        // Net each pooled cell (one that is both gives only its difference) and keep what
        // is left, with centres.
        let mut sources = Vec::new();
        let mut sinks = Vec::new();
        for (s, d) in surplus.iter().zip(&deficit) {
            let net = s.volume_cm3 - d.volume_cm3;
            let centre = |m: &Mass| (m.x_cm / m.volume_cm3, m.y_cm / m.volume_cm3);
            if net > 1e-6 {
                let (x, y) = centre(s);
                sources.push(Mass {
                    x_cm: x,
                    y_cm: y,
                    volume_cm3: net,
                });
            } else if net < -1e-6 {
                let (x, y) = centre(d);
                sinks.push(Mass {
                    x_cm: x,
                    y_cm: y,
                    volume_cm3: -net,
                });
            }
        }
        let surplus_cm3 = sources.iter().map(|m| m.volume_cm3).sum();
        let deficit_cm3 = sinks.iter().map(|m| m.volume_cm3).sum();
        // On a very large tray only the largest surpluses and deficits are paired, so that
        // the pairs stay bounded (the default tray has at most 768 pooled cells a side).
        for masses in [&mut sources, &mut sinks] {
            if masses.len() > MAX_PAIRED {
                masses.sort_by(|p, q| q.volume_cm3.total_cmp(&p.volume_cm3));
                masses.truncate(MAX_PAIRED);
            }
        }
        // Pairs nearest first, as one sortable key each: the distance in 1/1024 cm (24 bits)
        // above the source and sink indices (20 bits each), so that the sort compares
        // integers (a few times faster than sorting tuples of floats).
        let mut pairs: Vec<u64> = Vec::with_capacity(sources.len() * sinks.len());
        for (a, s) in sources.iter().enumerate() {
            for (b, d) in sinks.iter().enumerate() {
                let distance = (s.x_cm - d.x_cm).hypot(s.y_cm - d.y_cm);
                let key = ((distance * 1024.0) as u64).min((1 << 24) - 1);
                pairs.push(key << 40 | (a as u64) << 20 | b as u64);
            }
        }
        pairs.sort_unstable();
        let mut left_s: Vec<f64> = sources.iter().map(|m| m.volume_cm3).collect();
        let mut left_d: Vec<f64> = sinks.iter().map(|m| m.volume_cm3).collect();
        let mut moves = Vec::new();
        let mut unmet = deficit_cm3;
        for key in pairs {
            let (a, b) = ((key >> 20 & 0xF_FFFF) as usize, (key & 0xF_FFFF) as usize);
            let v = left_s[a].min(left_d[b]);
            if v <= 1e-9 {
                continue;
            }
            left_s[a] -= v;
            left_d[b] -= v;
            unmet -= v;
            moves.push(Move {
                from_cm: (sources[a].x_cm, sources[a].y_cm),
                to_cm: (sinks[b].x_cm, sinks[b].y_cm),
                volume_cm3: v,
            });
            if unmet <= 1e-9 {
                break;
            }
        }
        Self {
            moves,
            deficit_cm3,
            surplus_cm3,
        }
    }

    /// Media the plan moves, cm³.
    pub fn moved_cm3(&self) -> f64 {
        self.moves.iter().map(|m| m.volume_cm3).sum()
    }

    /// Whether the plan is worth drawing from: it moves at least a tenth of a spoonful.
    pub fn is_useful(&self, space: &ActionSpace) -> bool {
        self.moved_cm3() >= 0.1 * space.spoon_load_cm3
    }

    /// One candidate drawn from the plan: a move chosen by its volume, a scoop through its
    /// surplus along the direction to its deficit, sized to what the surplus holds, and a dump
    /// at the deficit. Within `space.bounds`. `None` when the plan moves nothing.
    pub fn sample(
        &self,
        state: &HeightMap,
        goal: &Goal,
        space: &ActionSpace,
        rng: &mut SimRng,
    ) -> Option<ScoopDump> {
        let total = self.moved_cm3();
        if total <= 0.0 {
            return None;
        }
        let mut pick = rng.uniform() * total;
        let chosen = self
            .moves
            .iter()
            .find(|m| {
                pick -= m.volume_cm3;
                pick <= 0.0
            })
            .unwrap_or(self.moves.last()?);
        let (from, to) = (chosen.from_cm, chosen.to_cm);
        let grid = &space.grid;
        let c = grid.cell_cm;
        // Scoop direction: toward the deficit (random when they are close).
        let (dx, dy) = (to.0 - from.0, to.1 - from.1);
        let distance = dx.hypot(dy);
        let angle = if distance > 2.0 * c {
            dy.atan2(dx) + 0.3 * rng.normal()
        } else {
            rng.range(0.0, std::f64::consts::TAU)
        };
        let dir = (angle.cos(), angle.sin());
        // Length: what a spoonful takes of the surplus around `from` (mean over 3 cm).
        let density_mm = mean_surplus_mm(state, goal, space, from, 3.0);
        let per_cm_cm3 = space.spoon_width_cm * density_mm * 0.1;
        let needed_cm = if per_cm_cm3 > 1e-6 {
            space.spoon_load_cm3 / per_cm_cm3
        } else {
            30.0
        };
        let length = (needed_cm * rng.range(0.6, 1.4)).clamp(3.0, 30.0);
        // The path passes through `from`, starting in its half.
        let before = length * rng.range(0.2, 0.8);
        let half = grid.half_of_x(from.0).unwrap_or(Half::Left);
        let (x_lo, x_hi) = grid.x_range_cm(half);
        let margin = 0.5 * c;
        let y_hi = grid.ny as f64 * c;
        let start = (
            (from.0 - dir.0 * before).clamp(x_lo + margin, x_hi - margin),
            (from.1 - dir.1 * before).clamp(margin, y_hi - margin),
        );
        let end = (start.0 + dir.0 * length, start.1 + dir.1 * length);
        let spread = 0.7 * c;
        let action = ScoopDump {
            start_x_cm: start.0,
            start_y_cm: start.1,
            start_angle_deg: rng.range(10.0, 45.0),
            end_x_cm: end.0,
            end_y_cm: end.1,
            end_angle_deg: rng.range(20.0, 45.0),
            roll_deg: (15.0 * rng.normal())
                .abs()
                .clamp(ROLL_RANGE_DEG.0, ROLL_RANGE_DEG.1),
            dump_x_cm: to.0 + spread * rng.normal(),
            dump_y_cm: to.1 + spread * rng.normal(),
        };
        Some(space.bounds.clamp(&action))
    }
}

/// Mean surplus (mm) of the cells within `radius_cm` of `at`, in `at`'s half.
fn mean_surplus_mm(
    state: &HeightMap,
    goal: &Goal,
    space: &ActionSpace,
    at: (f64, f64),
    radius_cm: f64,
) -> f64 {
    let grid = &space.grid;
    let c = grid.cell_cm;
    let half = grid.half_of_x(at.0);
    let reach = (radius_cm / c).ceil() as isize;
    let (ci, cj) = ((at.0 / c) as isize, (at.1 / c) as isize);
    let (mut sum, mut n) = (0.0, 0usize);
    for j in cj - reach..=cj + reach {
        for i in ci - reach..=ci + reach {
            if i < 0 || j < 0 || i >= grid.nx as isize || j >= grid.ny as isize {
                continue;
            }
            let (i, j) = (i as usize, j as usize);
            let (x, y) = ((i as f64 + 0.5) * c, (j as f64 + 0.5) * c);
            if (x - at.0).hypot(y - at.1) > radius_cm || grid.half_of_column(i) != half {
                continue;
            }
            sum += surplus_mm(state, goal, space.residual_mm, j * grid.nx + i);
            n += 1;
        }
    }
    sum / n.max(1) as f64
}

/// `count` first-iteration candidates: `guided_fraction` of them from the transport plan
/// (when it moves anything), the rest uniform within bounds. The same seed, the same
/// candidates.
pub fn propose(
    state: &HeightMap,
    goal: &Goal,
    space: &ActionSpace,
    proposals: Proposals,
    guided_fraction: f64,
    count: usize,
    rng: &mut SimRng,
) -> Vec<ScoopDump> {
    propose_counted(state, goal, space, proposals, guided_fraction, count, rng).0
}

/// [`propose`], and how many of the candidates (the first ones) came from the transport plan.
pub fn propose_counted(
    state: &HeightMap,
    goal: &Goal,
    space: &ActionSpace,
    proposals: Proposals,
    guided_fraction: f64,
    count: usize,
    rng: &mut SimRng,
) -> (Vec<ScoopDump>, usize) {
    let plan = match proposals {
        Proposals::Guided => {
            Some(TransportPlan::new(state, goal, space)).filter(|p| p.is_useful(space))
        }
        Proposals::Uniform => None,
    };
    let guided = plan.as_ref().map_or(0, |_| {
        ((count as f64) * guided_fraction.clamp(0.0, 1.0)).round() as usize
    });
    let mut candidates = Vec::with_capacity(count);
    if let Some(plan) = &plan {
        for _ in 0..guided {
            match plan.sample(state, goal, space, rng) {
                Some(action) => candidates.push(action),
                None => break,
            }
        }
    }
    let from_plan = candidates.len();
    while candidates.len() < count {
        candidates.push(space.bounds.sample(rng));
    }
    (candidates, from_plan)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cem::tests::levelled_tray_and_pile_goal as pile_setup;
    use scoopnet_world::Region;

    #[test]
    fn the_plan_carries_the_pile_s_volume_from_the_full_half_to_the_pile() {
        let (_, space, state, goal) = pile_setup();
        let plan = TransportPlan::new(&state, &goal, &space);
        // The pile holds 1,000 cm³; the region (the right half) starts empty.
        assert!(
            (plan.deficit_cm3 - 1000.0).abs() < 5.0,
            "{}",
            plan.deficit_cm3
        );
        assert!(plan.surplus_cm3 > 4000.0);
        assert!((plan.moved_cm3() - plan.deficit_cm3).abs() < 1e-6);
        let divider = space.grid.divider_lo as f64 * space.grid.cell_cm;
        for m in &plan.moves {
            assert!(m.from_cm.0 < divider && m.to_cm.0 > divider, "{m:?}");
        }
    }

    #[test]
    fn guided_candidates_scoop_the_supply_dump_on_the_pile_and_stay_in_bounds() {
        let (_, space, state, goal) = pile_setup();
        let mut rng = SimRng::seed_from_u64(3);
        let candidates = propose(&state, &goal, &space, Proposals::Guided, 1.0, 200, &mut rng);
        assert_eq!(candidates.len(), 200);
        let divider = space.grid.divider_lo as f64 * space.grid.cell_cm;
        let mut near_pile = 0;
        for a in &candidates {
            a.validate(&space.bounds).unwrap();
            assert!(a.start_x_cm < divider, "scoops the full half: {a:?}");
            assert!(a.start_angle_deg > 0.0 && a.end_angle_deg > 0.0);
            if (a.dump_x_cm - 48.5).hypot(a.dump_y_cm - 24.0) < 12.0 {
                near_pile += 1;
            }
        }
        assert!(
            near_pile > 150,
            "{near_pile} of 200 dump within 12 cm of the pile"
        );
        // The same seed, the same candidates; uniform ignores the plan.
        let again = propose(
            &state,
            &goal,
            &space,
            Proposals::Guided,
            1.0,
            200,
            &mut SimRng::seed_from_u64(3),
        );
        assert_eq!(again, candidates);
        let uniform = propose(
            &state,
            &goal,
            &space,
            Proposals::Uniform,
            1.0,
            200,
            &mut SimRng::seed_from_u64(3),
        );
        assert!(uniform.iter().filter(|a| a.start_x_cm > divider).count() > 50);
    }

    #[test]
    fn a_goal_already_made_gets_uniform_candidates() {
        let (config, space, state, _) = pile_setup();
        let grid = TrayGrid::new(&config.tray);
        // The goal is the state itself, judged over the tray: nothing to move.
        let goal = Goal::new(state.clone(), Region::floor(&grid));
        let plan = TransportPlan::new(&state, &goal, &space);
        assert!(!plan.is_useful(&space));
        let mut rng = SimRng::seed_from_u64(1);
        let got = propose(&state, &goal, &space, Proposals::Guided, 0.75, 10, &mut rng);
        let mut rng = SimRng::seed_from_u64(1);
        let uniform: Vec<_> = (0..10).map(|_| space.bounds.sample(&mut rng)).collect();
        assert_eq!(got, uniform);
    }
}
