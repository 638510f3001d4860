//! [`WithinReach`]: a dynamics model whose predictions change only what the spoon can reach.
//!
//! A scoop & dump moves beans near the sweep (the cut, its berms, the pile left ahead of
//! it, what falls off the lifted load) and near the dump point (the pour's cone and its
//! jitter), and nowhere else. A ConvNet need not know that: every net moves some volume
//! where its action cannot reach (`scoopnet diagnose`'s last column: tens of cm³ a
//! candidate), and CEM seeks out the candidates whose invented change happens to help.
//! Wrapped, a prediction keeps the model's change inside the action's reach ([`Reach`]) and
//! the state as it is outside it. What it does to planning is measured in
//! `server/lab/README.md` ("Own-plan rounds and the spoon's reach").

use scoopnet_world::{HeightMap, ScoopDump, SimConfig};

use crate::{Adjusted, Adjustment, Dynamics, Prediction};

/// How far from its path an action can change the tray, in cm: from the segment between
/// the scoop's start and end, on the side of the divider the scoop starts on (the divider
/// stops the spoon; only what it heaps over the divider's top tumbles down the other side),
/// and from the dump point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reach {
    pub scoop_cm: f64,
    pub dump_cm: f64,
    /// The divider's faces, x in cm.
    pub divider_cm: (f64, f64),
    /// How far past the divider a scoop's heap may tumble.
    pub over_divider_cm: f64,
}

impl Reach {
    /// The reach of `config`'s spoon and media, with room to spare: the widest strip the bowl
    /// sweeps (half its diagonal), plus the radius of the cone of everything the spoon can
    /// bulldoze and carry at the angle of repose (what is left ahead of the sweep, or falls
    /// off the lift), plus `SLACK_CM` for the slope's avalanches; the dump, the cone of a full
    /// load plus three standard deviations of where a pour lands, plus the same slack.
    pub fn for_config(config: &SimConfig) -> Self {
        const SLACK_CM: f64 = 3.0;
        let spoon = &config.spoon;
        let slope = config.media.repose_deg.to_radians().tan().max(1e-3);
        let cone = |volume: f64| (3.0 * volume.max(0.0) / (std::f64::consts::PI * slope)).cbrt();
        let half_width = 0.5 * spoon.bowl_width_cm.hypot(spoon.bowl_length_cm);
        let load = spoon.capacity_cm3 * (1.0 + spoon.heap_fraction);
        // The most the spoon bulldozes: a wedge as high as the bowl (`scoop.rs`), and a load.
        let front = 2.0 * half_width * spoon.bowl_depth_cm.powi(2) / (2.0 * slope) + load;
        let tray = &config.tray;
        Self {
            scoop_cm: half_width + cone(front) + SLACK_CM,
            dump_cm: cone(load) + 3.0 * config.media.pour_spread_cm + SLACK_CM,
            divider_cm: (
                tray.divider_x_cm,
                tray.divider_x_cm + tray.divider_thickness_cm,
            ),
            over_divider_cm: 2.0 * SLACK_CM,
        }
    }

    /// Whether `action` can change the cell centred at `(x, y)` cm (`scoop` alone: before
    /// the dump).
    pub fn covers(&self, action: &ScoopDump, x: f64, y: f64, scoop: bool) -> bool {
        let (lo, hi) = self.divider_cm;
        // The half the scoop runs in: a start on the divider goes to the nearer side.
        let left = action.start_x_cm < lo
            || (action.start_x_cm <= hi && action.start_x_cm - lo < hi - action.start_x_cm);
        let same_half = if left {
            x < hi + self.over_divider_cm
        } else {
            x > lo - self.over_divider_cm
        };
        let near_sweep = same_half
            && distance_to_segment(
                (x, y),
                (action.start_x_cm, action.start_y_cm),
                (action.end_x_cm, action.end_y_cm),
            ) <= self.scoop_cm;
        near_sweep || (!scoop && (x - action.dump_x_cm).hypot(y - action.dump_y_cm) <= self.dump_cm)
    }

    /// The volume `next` moves from `state` where `action` cannot reach: |next − state|
    /// summed over those cells, cm³.
    pub fn moved_outside_cm3(
        &self,
        state: &HeightMap,
        action: &ScoopDump,
        next: &HeightMap,
    ) -> f64 {
        let (now, before) = (next.heights_mm(), state.heights_mm());
        let mm: f64 = self
            .outside(state, action, false)
            .map(|k| f64::from((now[k] - before[k]).abs()))
            .sum();
        let c = f64::from(state.cell_cm());
        mm * c * c / 10.0
    }

    /// `next` with every cell `action` cannot reach put back to `state`'s height.
    pub fn restrict(
        &self,
        state: &HeightMap,
        action: &ScoopDump,
        next: &mut HeightMap,
        scoop: bool,
    ) {
        let before = state.heights_mm();
        let heights = next.heights_mm_mut();
        for k in self.outside(state, action, scoop) {
            heights[k] = before[k];
        }
    }

    /// The indices of `state`'s cells that `action` cannot reach.
    fn outside<'a>(
        &'a self,
        state: &HeightMap,
        action: &'a ScoopDump,
        scoop: bool,
    ) -> impl Iterator<Item = usize> + 'a {
        let (w, c) = (state.width(), f64::from(state.cell_cm()));
        (0..state.heights_mm().len()).filter(move |&k| {
            let (x, y) = (((k % w) as f64 + 0.5) * c, ((k / w) as f64 + 0.5) * c);
            !self.covers(action, x, y, scoop)
        })
    }
}

fn distance_to_segment(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let length2 = dx * dx + dy * dy;
    let t = if length2 > 1e-12 {
        (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / length2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p.0 - a.0 - t * dx).hypot(p.1 - a.1 - t * dy)
}

/// `inner`'s predictions with each change kept inside its action's [`Reach`] (the next
/// state, and the after-scoop state inside the sweep's part of it).
pub type WithinReach<D> = Adjusted<D, Reach>;

impl<D: Dynamics> WithinReach<D> {
    pub fn new(inner: D, reach: Reach) -> Self {
        Adjusted {
            inner,
            adjustment: reach,
        }
    }
}

impl Adjustment for Reach {
    fn adjust(&self, state: &HeightMap, actions: &[ScoopDump], predictions: &mut [Prediction]) {
        for (p, action) in predictions.iter_mut().zip(actions) {
            self.restrict(state, action, &mut p.next, false);
            if let Some(after_scoop) = &mut p.after_scoop {
                self.restrict(state, action, after_scoop, true);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Heuristic, Oracle};
    use scoopnet_world::{ActionBounds, SimRng, Simulator};

    /// The reach is the simulator's: over random actions on random beds, what the simulator
    /// changes outside it is a sliver of what it changes in all.
    #[test]
    fn the_simulator_changes_almost_nothing_outside_an_action_s_reach() {
        let config = SimConfig::default();
        let reach = Reach::for_config(&config);
        let bounds = ActionBounds::for_config(&config);
        let mut rng = SimRng::seed_from_u64(11);
        let (mut inside, mut outside) = (0.0f64, 0.0f64);
        for bed in 0..6 {
            let mut sim = Simulator::new(config.clone(), 100 + bed);
            for _ in 0..30 {
                let action = bounds.sample(&mut rng);
                let before = sim.height_map();
                sim.step(&action).expect("a bounded action runs");
                let after = sim.height_map();
                let (w, c) = (before.width(), f64::from(before.cell_cm()));
                for (k, (a, b)) in after
                    .heights_mm()
                    .iter()
                    .zip(before.heights_mm())
                    .enumerate()
                {
                    let d = f64::from((a - b).abs());
                    let (x, y) = (((k % w) as f64 + 0.5) * c, ((k / w) as f64 + 0.5) * c);
                    if reach.covers(&action, x, y, false) {
                        inside += d;
                    } else {
                        outside += d;
                    }
                }
            }
        }
        assert!(inside > 1e4, "the actions moved media: {inside}");
        // Half a sweep's strip either side, and what it leaves ahead: a part of the tray.
        assert!(reach.scoop_cm < 16.0 && reach.dump_cm < 12.0, "{reach:?}");
        assert!(
            outside < 0.001 * inside,
            "changed outside the reach: {outside} of {}",
            inside + outside
        );
    }

    /// Wrapped, a model's prediction is its own inside the reach and the state outside; the
    /// batched path agrees with the single one.
    #[test]
    fn a_wrapped_model_changes_only_what_the_action_reaches() {
        let config = SimConfig::default();
        let state = Simulator::new(config.clone(), 2).height_map();
        let reach = Reach {
            scoop_cm: 5.0,
            dump_cm: 4.0,
            divider_cm: (32.0, 33.0),
            over_divider_cm: 0.0,
        };
        let action = ScoopDump {
            start_x_cm: 10.0,
            start_y_cm: 10.0,
            start_angle_deg: 20.0,
            end_x_cm: 20.0,
            end_y_cm: 10.0,
            end_angle_deg: 30.0,
            roll_deg: 0.0,
            dump_x_cm: 48.0,
            dump_y_cm: 30.0,
        };
        let heuristic = Heuristic::new(&config);
        let raw = heuristic.predict(&state, &[action]);
        let wrapped = WithinReach::new(&heuristic, reach);
        let kept = wrapped.predict(&state, &[action]);
        let c = f64::from(state.cell_cm());
        let mut changed_inside = 0;
        for j in 0..state.height() {
            for i in 0..state.width() {
                let (x, y) = ((i as f64 + 0.5) * c, (j as f64 + 0.5) * c);
                let (s, r, k) = (
                    state.get(i, j),
                    raw[0].next.get(i, j),
                    kept[0].next.get(i, j),
                );
                if reach.covers(&action, x, y, false) {
                    assert_eq!(k, r, "inside the reach at ({i}, {j})");
                    changed_inside += usize::from(r != s);
                } else {
                    assert_eq!(k, s, "outside the reach at ({i}, {j})");
                }
            }
        }
        assert!(changed_inside > 10, "the heuristic moved media in reach");
        assert!(reach.moved_outside_cm3(&state, &action, &raw[0].next) > 1.0);
        assert_eq!(reach.moved_outside_cm3(&state, &action, &kept[0].next), 0.0);
        // The dump's cone is outside the scoop's reach: the after-scoop state has none of it.
        let scoop_only = kept[0].after_scoop.as_ref().expect("the heuristic has one");
        assert_eq!(scoop_only.get(48, 30), state.get(48, 30));
        // The oracle, truly local, hardly changes when wrapped with the simulator's reach.
        let oracle = Oracle::new(config.clone(), 3);
        let full = Reach::for_config(&config);
        let many = WithinReach::new(&oracle, full).predict_many(&[(&state, &[action][..])]);
        let alone = oracle.predict(&state, &[action]);
        let moved: f32 = alone[0]
            .next
            .heights_mm()
            .iter()
            .zip(many[0][0].next.heights_mm())
            .map(|(a, b)| (a - b).abs())
            .sum();
        assert!(moved < 1.0, "the oracle's change lost {moved} mm·cells");
    }
}
