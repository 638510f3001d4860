//! Executing one scoop & dump on a tray (paper §3.1): the sweep, the lift and the pour.
//!
//! What the simulator models, so that a hand-coded heuristic is visibly imperfect:
//! - the bowl fills only up to its (noisy) capacity, and only while the open face leads;
//!   shallow positive angles collect part of what they meet and push the rest;
//! - what is not collected is bulldozed ahead of the spoon, sheds sideways into berms as the
//!   spoon travels, and is left in a pile just ahead of where the sweep ends;
//! - the tip leaves a thin residual layer, and the walls of the cut avalanche back in;
//! - lifting out spills part of a heaped load depending on the end angle;
//! - the dump pours from above into a cone at the angle of repose, jittered, and what lands
//!   outside the tray is lost to the catch tray; a little media sticks in the bowl.

use serde::{Deserialize, Serialize};

use crate::action::ScoopDump;
use crate::config::{Half, SimConfig, SpoonConfig};
use crate::heightmap::HeightMap;
use crate::rng::SimRng;
use crate::tray::{CellRect, RelaxParams, Tray};

/// Everything one scoop & dump did. Volumes in cm³.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionOutcome {
    /// The tray after the scoop and lift, before the dump (the scoop&dump-net's second target).
    pub after_scoop: HeightMap,
    /// The tray after the whole action.
    pub after: HeightMap,
    /// Media carried out of the tray in the spoon.
    pub scooped_cm3: f64,
    /// Media moved along the floor but not collected (left ahead of the spoon and in berms).
    pub pushed_cm3: f64,
    /// Media poured out at the dump location.
    pub dumped_cm3: f64,
    /// Media that fell off a heaped load while lifting, back into the tray.
    pub lift_spill_cm3: f64,
    /// Media that landed in the catch tray during this action.
    pub spilled_cm3: f64,
    /// Distance the tip travelled; shorter than asked when the divider stopped it.
    pub swept_length_cm: f64,
}

/// Derived, per-step physics parameters (cheap to rebuild from a [`SimConfig`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Physics {
    pub relax: RelaxParams,
    /// tan(angle of repose).
    pub repose_slope: f64,
    pub spoon: SpoonConfig,
    pub residual_layer_mm: f64,
    pub fill_mean: f64,
    pub fill_sigma: f64,
    pub pour_spread_cm: f64,
}

impl Physics {
    pub fn new(config: &SimConfig, tray: &Tray) -> Self {
        Self {
            relax: RelaxParams::new(&config.media, &tray.grid),
            repose_slope: config.media.repose_deg.to_radians().tan(),
            spoon: config.spoon.clone(),
            residual_layer_mm: config.media.residual_layer_mm,
            fill_mean: config.media.fill_mean,
            fill_sigma: config.media.fill_sigma,
            pour_spread_cm: config.media.pour_spread_cm,
        }
    }

    /// Width of the strip the bowl sweeps at roll `roll_deg`: its width leading at 0°, its
    /// length at 90°.
    pub fn swept_width_cm(&self, roll_deg: f64) -> f64 {
        let roll = roll_deg.to_radians();
        self.spoon.bowl_width_cm * roll.cos().abs() + self.spoon.bowl_length_cm * roll.sin().abs()
    }
}

/// Runs one (already validated) scoop & dump.
pub fn scoop_dump(
    tray: &mut Tray,
    action: &ScoopDump,
    physics: &Physics,
    rng: &mut SimRng,
) -> ActionOutcome {
    let spilled_before = tray.spilled_cm3;
    let grid = tray.grid.clone();
    let c = grid.cell_cm;
    let (tray_x, tray_y) = (grid.nx as f64 * c, grid.ny as f64 * c);
    let edge = 0.01;

    // --- Where the tip goes: it stays in the half it starts in (the divider stops it).
    let mut start = (
        action.start_x_cm.clamp(edge, tray_x - edge),
        action.start_y_cm.clamp(edge, tray_y - edge),
    );
    let half = match grid.half_of_x(start.0) {
        Some(half) => half,
        None => {
            let (left_end, right_start) = (
                grid.x_range_cm(Half::Left).1,
                grid.x_range_cm(Half::Right).0,
            );
            if start.0 - left_end < right_start - start.0 {
                start.0 = left_end - edge;
                Half::Left
            } else {
                start.0 = right_start + edge;
                Half::Right
            }
        }
    };
    let end = (
        action.end_x_cm.clamp(edge, tray_x - edge),
        action.end_y_cm.clamp(edge, tray_y - edge),
    );
    let (dx, dy) = (end.0 - start.0, end.1 - start.1);
    let length = (dx * dx + dy * dy).sqrt();
    let dir = if length > 1e-9 {
        (dx / length, dy / length)
    } else {
        (1.0, 0.0)
    };
    let (x_lo, x_hi) = grid.x_range_cm(half);
    let tip_margin = 0.5 * c;
    let mut swept_length = length;
    if dir.0 > 1e-12 {
        swept_length = swept_length.min(((x_hi - tip_margin - start.0) / dir.0).max(0.0));
    } else if dir.0 < -1e-12 {
        swept_length = swept_length.min(((x_lo + tip_margin - start.0) / dir.0).max(0.0));
    }
    let half_width = 0.5 * physics.swept_width_cm(action.roll_deg);

    // --- The cells the bowl passes over, in the order it meets them.
    let reach = swept_length + half_width + c;
    let i_range = grid.columns(half);
    let i_lo = (((start.0 - reach) / c).floor().max(i_range.start as f64)) as usize;
    let i_hi = (((start.0 + reach) / c).ceil() as usize).min(i_range.end);
    let j_lo = ((start.1 - reach) / c).floor().max(0.0) as usize;
    let j_hi = (((start.1 + reach) / c).ceil() as usize).min(grid.ny);
    let mut swept: Vec<(f64, usize)> = Vec::new();
    for j in j_lo..j_hi {
        for i in i_lo..i_hi {
            let (cx, cy) = (
                (i as f64 + 0.5) * c - start.0,
                (j as f64 + 0.5) * c - start.1,
            );
            let along = cx * dir.0 + cy * dir.1;
            let across = cx * dir.1 - cy * dir.0;
            if along >= -0.5 * c && along <= swept_length + 0.5 * c && across.abs() <= half_width {
                swept.push((along.max(0.0), tray.index(i, j)));
            }
        }
    }
    swept.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));

    // --- The sweep.
    let spoon = &physics.spoon;
    let fill = (physics.fill_mean + physics.fill_sigma * rng.normal()).clamp(0.3, 1.0);
    let bowl_capacity = spoon.capacity_cm3 * (1.0 + spoon.heap_fraction) * fill;
    let collect_factor = 1.0 - 0.35 * action.roll_deg.to_radians().sin();
    let mut bowl = 0.0;
    let mut front = 0.0;
    let mut taken_total = 0.0;
    let mut dirty = CellRect::empty();
    // The cells the bowl, its berms and its front touch: they slide at the angle of repose;
    // the rest of the bed holds its grain-scale steps (`media.interlock_mm`).
    let mut disturbed = vec![false; grid.len()];
    let mut last_along = 0.0;
    // The most the spoon can bulldoze: a wedge as high as the bowl, at the angle of repose.
    let front_max = 2.0 * half_width * spoon.bowl_depth_cm.powi(2) / (2.0 * physics.repose_slope);
    let point_at = |along: f64| (start.0 + dir.0 * along, start.1 + dir.1 * along);
    for &(along, k) in &swept {
        // Shed part of the bulldozed load into the berms on both sides.
        let travelled = along - last_along;
        last_along = along;
        if front > 0.0 && travelled > 0.0 {
            let overflow = (front - front_max).max(0.0);
            let shed = overflow + (front - overflow) * (spoon.shed_per_cm * travelled).min(0.5);
            let tip = point_at(along);
            let offset = half_width + 0.7 * c;
            let sides = [
                (tip.0 + dir.1 * offset, tip.1 - dir.0 * offset),
                (tip.0 - dir.1 * offset, tip.1 + dir.0 * offset),
            ];
            let cells: Vec<usize> = sides
                .iter()
                .filter_map(|&(x, y)| cell_in_half(tray, x, y, half))
                .collect();
            if !cells.is_empty() {
                front -= shed;
                for &kb in &cells {
                    tray.add(kb, shed / cells.len() as f64);
                    dirty.include(kb % grid.nx, kb / grid.nx);
                    disturbed[kb] = true;
                }
            }
        }
        let taken = tray.take(k, physics.residual_layer_mm);
        dirty.include(k % grid.nx, k / grid.nx);
        disturbed[k] = true;
        taken_total += taken;
        let t = if swept_length > 1e-9 {
            (along / swept_length).min(1.0)
        } else {
            0.0
        };
        let angle = action.start_angle_deg + (action.end_angle_deg - action.start_angle_deg) * t;
        if angle > 0.0 {
            let efficiency = (angle / spoon.full_collection_deg).min(1.0) * collect_factor;
            let room = (bowl_capacity - bowl).max(0.0);
            let into_bowl = (taken * efficiency).min(room);
            bowl += into_bowl;
            front += taken - into_bowl;
            // Part of the load riding ahead of the lip slides in while there is room.
            let room = (bowl_capacity - bowl).max(0.0);
            let slide = (front * 0.2 * efficiency).min(room);
            bowl += slide;
            front -= slide;
        } else {
            let room = (bowl_capacity - bowl).max(0.0);
            let into_bowl = (taken * spoon.back_fill_fraction * collect_factor).min(room);
            bowl += into_bowl;
            front += taken - into_bowl;
        }
    }
    let tip = point_at(swept_length);
    if front > 0.0 {
        let radius = (3.0 * front / (std::f64::consts::PI * physics.repose_slope)).cbrt();
        let ahead = 0.6 * radius + 0.5 * c;
        let (x, y) = (tip.0 + dir.0 * ahead, tip.1 + dir.1 * ahead);
        let (_, touched) = tray.deposit_cone(x, y, front, physics.repose_slope, Some(half));
        union(&mut dirty, touched);
        touched.mark(&mut disturbed, grid.nx);
    }
    let pushed = taken_total - bowl;
    tray.relax_disturbed(&physics.relax, rng, dirty, disturbed);

    // --- Lift out: a heaped load loses part of its heap, more when the spoon ends flat or
    // tipped forward.
    let level = spoon.capacity_cm3;
    let heap = (bowl - level).max(0.0);
    let keep_heap = 0.6 * (action.end_angle_deg / 45.0).clamp(0.0, 1.0);
    let mut lost = heap * (1.0 - keep_heap);
    if action.end_angle_deg < 0.0 {
        lost += (bowl - heap) * (-action.end_angle_deg / 45.0) * 0.8;
    }
    let lost = (lost * rng.range(0.8, 1.2)).min(bowl);
    bowl -= lost;
    if lost > 0.0 {
        let (_, touched) = tray.deposit_cone(tip.0, tip.1, lost, physics.repose_slope, Some(half));
        tray.relax(&physics.relax, rng, touched);
    }
    tray.in_spoon_cm3 += bowl;
    let after_scoop = tray.height_map();

    // --- The dump: everything in the bowl but a little that sticks.
    let load = tray.in_spoon_cm3;
    let sticky = (load * spoon.sticky_fraction * rng.range(0.5, 1.5)).min(load);
    let poured = load - sticky;
    tray.in_spoon_cm3 = sticky;
    if poured > 0.0 {
        let x = action.dump_x_cm + physics.pour_spread_cm * rng.normal();
        let y = action.dump_y_cm + physics.pour_spread_cm * rng.normal();
        let (_, touched) = tray.deposit_cone(x, y, poured, physics.repose_slope, None);
        tray.relax(&physics.relax, rng, touched);
    }

    ActionOutcome {
        after_scoop,
        after: tray.height_map(),
        scooped_cm3: bowl,
        pushed_cm3: pushed,
        dumped_cm3: poured,
        lift_spill_cm3: lost,
        spilled_cm3: tray.spilled_cm3 - spilled_before,
        swept_length_cm: swept_length,
    }
}

fn cell_in_half(tray: &Tray, x: f64, y: f64, half: Half) -> Option<usize> {
    let c = tray.grid.cell_cm;
    if x < 0.0 || y < 0.0 {
        return None;
    }
    let (i, j) = ((x / c) as usize, (y / c) as usize);
    (i < tray.grid.nx && j < tray.grid.ny && tray.grid.half_of_column(i) == Some(half))
        .then(|| tray.index(i, j))
}

fn union(rect: &mut CellRect, other: CellRect) {
    if !other.is_empty() {
        rect.include(other.i0, other.j0);
        rect.include(other.i1 - 1, other.j1 - 1);
    }
}
