//! The spoon: a kinematic bowl (floor, back and two side walls, open at the tip and on top)
//! driven along the 9-parameter scoop & dump.
//!
//! In the bowl's frame the tip's lower edge is the origin, +x points from the handle to the
//! tip, +z out of the bowl. How the parameters drive it:
//! - **descend** above `start`, the bowl pitched by the start angle, and lower the tip to the
//!   floor;
//! - **sweep** the tip along the floor to `end` (kept in the half it starts in, as the divider
//!   stops an arm), the angle going linearly to the end angle. A positive angle pitches the tip
//!   down and leads with the open face, which fills; a negative one travels back first with the
//!   tip raised, so the bowl's back pushes. `roll` turns the bowl about the vertical against
//!   the direction of travel: 0° leads with the tip, 90° with a side;
//! - **lift** straight up, tilting the bowl back by 15° so that it holds its load;
//! - **move** the tip's lip above the dump point, 5 cm over the walls;
//! - **pour** by tipping the bowl 120° about the lip, on an axis set by `roll` (0°: out over
//!   the tip, 90°: over a side wall), then hold;
//! - **leave** out of the camera's view.
//!
//! Nothing here decides what the media does: filling, pushing, spilling and the pour are the
//! grains' contacts with the bowl.

use rapier3d::prelude::*;
use scoopnet_world::{Half, HeightMap, ScoopDump, SimConfig, SpoonConfig, TrayGrid};

use crate::config::ParticleConfig;

/// Thickness of the bowl's floor and walls.
const SHELL_CM: f32 = 0.4;

/// The pour leaves the lip this far above the highest thing under the bowl (media, a wall,
/// the divider): low, as a careful arm pours, so the load lands around the dump point. From
/// the transit height (13–15 cm up) the grains slid out at some 80 cm/s and landed 5 cm beyond
/// the lip.
const POUR_CLEARANCE_CM: f32 = 3.0;

/// How far beyond the lip a pour from [`POUR_CLEARANCE_CM`] lands (the poured grains'
/// centroid, measured on the bare floor: 2.2–2.4 cm).
const POUR_THROW_CM: f32 = 2.0;

/// How high the lip must be to pour at `dump` (x, y): [`POUR_CLEARANCE_CM`] above the highest
/// point within `reach` of it (the bowl turns over the lip within that circle), counting the
/// media's surface, the divider's top and, if the circle leaves the interior, the walls' top.
fn pour_height(dump: (f32, f32), reach: f32, surface: &HeightMap, sim: &SimConfig) -> f32 {
    let tray = &sim.tray;
    let (lx, ly) = (tray.length_x_cm as f32, tray.width_y_cm as f32);
    let wall = tray.wall_height_cm as f32;
    if dump.0 - reach < 0.0 || dump.0 + reach > lx || dump.1 - reach < 0.0 || dump.1 + reach > ly {
        return wall + POUR_CLEARANCE_CM;
    }
    let (dx, dt) = (tray.divider_x_cm as f32, tray.divider_thickness_cm as f32);
    let mut top: f32 = if dump.0 + reach > dx && dump.0 - reach < dx + dt {
        tray.divider_height_cm as f32
    } else {
        0.0
    };
    let c = surface.cell_cm();
    for j in 0..surface.height() {
        for i in 0..surface.width() {
            let (cx, cy) = ((i as f32 + 0.5) * c, (j as f32 + 0.5) * c);
            if (cx - dump.0).hypot(cy - dump.1) <= reach {
                // Thickness above the floor (on the divider, above its top).
                let on_divider = cx > dx && cx < dx + dt;
                let base = if on_divider {
                    tray.divider_height_cm as f32
                } else {
                    0.0
                };
                top = top.max(base + surface.get(i, j) / 10.0);
            }
        }
    }
    (top + POUR_CLEARANCE_CM).min(wall + POUR_CLEARANCE_CM)
}

/// The height of the bowl's walls: a box that holds [`ParticleConfig::bowl_box_fill`] × the
/// spoon's level capacity (a real bowl is rounded, so a box as deep as the spoon would hold
/// three times too much), and at least a grain's thickness.
fn wall_height(spoon: &SpoonConfig, particles: &ParticleConfig) -> f32 {
    let box_depth = f64::from(particles.bowl_box_fill) * spoon.capacity_cm3
        / (spoon.bowl_length_cm * spoon.bowl_width_cm);
    let thickness = 2.0 * particles.grain_radius_cm;
    (box_depth as f32).clamp(thickness, (spoon.bowl_depth_cm as f32).max(thickness))
}

/// The bowl's colliders, in the body's frame (see the module docs).
pub fn bowl_colliders(spoon: &SpoonConfig, particles: &ParticleConfig) -> Vec<ColliderBuilder> {
    let (l, w) = (spoon.bowl_length_cm as f32, spoon.bowl_width_cm as f32);
    let d = wall_height(spoon, particles);
    let t = SHELL_CM;
    let cuboid = |centre: Vector, half: Vector| {
        ColliderBuilder::cuboid(half.x, half.y, half.z)
            .translation(centre)
            .friction(particles.spoon_friction)
            .restitution(particles.restitution)
            .density(1.0)
    };
    vec![
        // Floor, back, sides.
        cuboid(
            Vector::new(-l / 2.0, 0.0, t / 2.0),
            Vector::new(l / 2.0, w / 2.0, t / 2.0),
        ),
        cuboid(
            Vector::new(-l - t / 2.0, 0.0, d / 2.0),
            Vector::new(t / 2.0, w / 2.0 + t, d / 2.0),
        ),
        cuboid(
            Vector::new(-l / 2.0, w / 2.0 + t / 2.0, d / 2.0),
            Vector::new(l / 2.0, t / 2.0, d / 2.0),
        ),
        cuboid(
            Vector::new(-l / 2.0, -w / 2.0 - t / 2.0, d / 2.0),
            Vector::new(l / 2.0, t / 2.0, d / 2.0),
        ),
    ]
}

/// The sphere around the bowl at `pose` in which grains must be simulated: the bowl's
/// half-diagonal plus `margin_cm`.
pub fn bowl_focus(
    spoon: &SpoonConfig,
    particles: &ParticleConfig,
    pose: &Pose,
    margin_cm: f32,
) -> (Vector, f32) {
    let (l, w, d) = (
        spoon.bowl_length_cm as f32,
        spoon.bowl_width_cm as f32,
        wall_height(spoon, particles),
    );
    let middle = *pose * Vector::new(-l / 2.0, 0.0, d / 2.0);
    let half_diagonal = (l * l + w * w + d * d).sqrt() / 2.0;
    (middle, half_diagonal + margin_cm)
}

/// Whether `p` lies inside the bowl at `pose` (between its floor, back and side walls, below
/// their top): a grain it holds.
pub fn in_bowl(spoon: &SpoonConfig, particles: &ParticleConfig, pose: &Pose, p: Vector) -> bool {
    let (l, w, d) = (
        spoon.bowl_length_cm as f32,
        spoon.bowl_width_cm as f32,
        wall_height(spoon, particles),
    );
    let q = pose.inverse() * p;
    let r = particles.grain_radius_cm;
    (-l..=r).contains(&q.x) && q.y.abs() <= 0.5 * w && (0.0..=d + r).contains(&q.z)
}

/// One key pose of the spoon, and when (s from the action's start) it is reached.
#[derive(Debug, Clone, Copy)]
pub struct Key {
    pub at_s: f32,
    pub pose: Pose,
}

/// The phases' ends, in seconds from the action's start.
#[derive(Debug, Clone, Copy)]
pub struct Phases {
    /// The sweep is over and the bowl is out of the media: the after-scoop state.
    pub lifted_s: f32,
    /// Over the dump point, before the pour: what is in the bowl now was carried.
    pub over_dump_s: f32,
    pub poured_s: f32,
    pub left_s: f32,
    /// How high the lip was for the pour (cm above the floor): what the media under it
    /// stays below.
    pub pour_lip_z_cm: f32,
}

/// What the sweep actually did.
#[derive(Debug, Clone, Copy)]
pub struct Sweep {
    pub length_cm: f32,
    /// Where the tip went along the floor.
    pub from: Vector,
    pub to: Vector,
}

/// The bowl's orientation: heading `yaw` (rad, about +z), then `pitch` (rad, about the bowl's
/// +y: positive tips the tip down).
fn orientation(yaw: f32, pitch: f32) -> Rotation {
    Rotation::from_rotation_z(yaw) * Rotation::from_rotation_y(pitch)
}

/// The spoon's key poses for `action` on `sim`'s tray, whose media's surface is `surface`
/// (it sets how low the pour goes).
pub fn trajectory(
    action: &ScoopDump,
    sim: &SimConfig,
    particles: &ParticleConfig,
    grid: &TrayGrid,
    surface: &HeightMap,
) -> (Vec<Key>, Phases, Sweep) {
    let tray = &sim.tray;
    let (lx, ly) = (tray.length_x_cm as f32, tray.width_y_cm as f32);
    let above = tray.wall_height_cm as f32 + 3.0;
    // The descent starts just above the media.
    let approach = (tray.divider_height_cm as f32 + 2.0).min(above);
    let speed = particles.spoon_speed_cm_s;
    let l = sim.spoon.bowl_length_cm as f32;
    // The tip stays in the half it starts in.
    let start_x = action.start_x_cm as f32;
    let half = grid.half_of_x(f64::from(start_x)).unwrap_or(Half::Left);
    let (x_lo, x_hi) = grid.x_range_cm(half);
    // A grain's width from the walls and the divider: an arm stops when the media between
    // the bowl and a wall resists, it does not squeeze grains through it.
    let margin = 2.0 * (particles.core_half_extents_cm().0 + particles.grain_radius_cm) + 0.3;
    let clamp_x = |x: f32| x.clamp(x_lo as f32 + margin, x_hi as f32 - margin);
    let start = Vector::new(
        clamp_x(start_x),
        (action.start_y_cm as f32).clamp(margin, ly - margin),
        0.0,
    );
    let end = Vector::new(
        clamp_x(action.end_x_cm as f32),
        (action.end_y_cm as f32).clamp(margin, ly - margin),
        0.0,
    );
    let travel = end - start;
    let length = travel.length();
    let heading = if length > 1e-4 {
        travel.y.atan2(travel.x)
    } else {
        0.0
    };
    let roll = (action.roll_deg as f32).to_radians();
    let pose_at = |tip: Vector, angle_deg: f32| {
        let a = angle_deg.to_radians();
        // Leading with the tip (a ≥ 0) or with the back (a < 0, travelling back first).
        let (yaw, pitch) = if a >= 0.0 {
            (heading - roll, a)
        } else {
            (heading - roll + std::f32::consts::PI, a)
        };
        let rotation = orientation(yaw, pitch);
        // The bowl's lowest point rides 1 mm above the floor.
        let lowest = [
            Vector::ZERO,
            Vector::new(-l, 0.0, 0.0),
            Vector::new(-l, 0.0, wall_height(&sim.spoon, particles)),
            Vector::new(0.0, 0.0, wall_height(&sim.spoon, particles)),
        ]
        .iter()
        .map(|p| (rotation * *p).z)
        .fold(f32::INFINITY, f32::min);
        Pose::from_parts(tip + Vector::new(0.0, 0.0, 0.1 - lowest), rotation)
    };
    let (a0, a1) = (action.start_angle_deg as f32, action.end_angle_deg as f32);
    let mut keys = Vec::new();
    let mut t = 0.0;
    let mut push = |keys: &mut Vec<Key>, dt: f32, pose: Pose| {
        t += dt.max(0.05);
        keys.push(Key { at_s: t, pose });
        t
    };
    // Start above the start point, then descend.
    let over_start = pose_at(start, a0);
    keys.push(Key {
        at_s: 0.0,
        pose: Pose::from_parts(
            over_start.translation + Vector::new(0.0, 0.0, approach),
            over_start.rotation,
        ),
    });
    push(&mut keys, approach / speed, over_start);
    // The sweep, in small steps so the angle turns smoothly.
    let pieces = ((length / 1.0).ceil() as usize).clamp(1, 60);
    for k in 1..=pieces {
        let f = k as f32 / pieces as f32;
        let tip = start + travel * f;
        push(
            &mut keys,
            length / pieces as f32 / speed,
            pose_at(tip, a0 + (a1 - a0) * f),
        );
    }
    // Lift, tilting back to hold the load.
    let last = keys.last().expect("keys").pose;
    let yaw_last = {
        let a = a1.to_radians();
        if a >= 0.0 {
            heading - roll
        } else {
            heading - roll + std::f32::consts::PI
        }
    };
    let hold = orientation(yaw_last, (-15f32).to_radians());
    let lifted_at = Vector::new(last.translation.x, last.translation.y, above + 2.0);
    let lifted_s = push(
        &mut keys,
        (above / speed).max(0.6),
        Pose::from_parts(lifted_at, hold),
    );
    // Over the dump point: the lip the load leaves over (the tip's for roll 0°, the side
    // wall's top for 90°, between them for the rest) above it.
    let dump = Vector::new(
        (action.dump_x_cm as f32).clamp(-5.0, lx + 5.0),
        (action.dump_y_cm as f32).clamp(-5.0, ly + 5.0),
        above + 2.0,
    );
    let w = sim.spoon.bowl_width_cm as f32;
    let lip = Vector::new(
        -0.5 * l + 0.5 * l * roll.cos(),
        -0.5 * w * roll.sin(),
        wall_height(&sim.spoon, particles) * roll.sin(),
    );
    let over_dump = Pose::from_parts(dump - hold * lip, hold);
    let over_dump_s = push(
        &mut keys,
        ((over_dump.translation - lifted_at).length() / (2.0 * speed)).max(0.3),
        over_dump,
    );
    // Down to just above what is under the bowl, then pour: tip 120° about the lip, on the
    // axis `roll` chooses (0°: the bowl's y, out over the tip; 90°: its x, over a side), so the
    // load leaves from above the dump point and the bowl turns up and over it.
    // The load slides off the lip and lands [`POUR_THROW_CM`] beyond it: the arm aims short.
    let out = hold * Vector::new(roll.cos(), -roll.sin(), 0.0);
    let out = Vector::new(out.x, out.y, 0.0).normalize_or_zero();
    let dump = dump - out * POUR_THROW_CM;
    // The bowl turns over the lip within its length (and half its width) of it.
    let reach = l.hypot(0.5 * w) + 1.0;
    let low = pour_height((dump.x, dump.y), reach, surface, sim);
    let dump = Vector::new(dump.x, dump.y, low.min(dump.z));
    let lowered = Pose::from_parts(dump - hold * lip, hold);
    push(
        &mut keys,
        (over_dump.translation.z - lowered.translation.z) / speed,
        lowered,
    );
    let over_dump = lowered;
    let axis = hold * Vector::new(roll.sin(), roll.cos(), 0.0);
    // In 20° steps, so that the lip stays where it is while the bowl turns.
    let mut poured_pose = over_dump;
    for k in 1..=6 {
        let turned =
            Rotation::from_axis_angle(axis.normalize(), (20.0 * k as f32).to_radians()) * hold;
        poured_pose = Pose::from_parts(dump - turned * lip, turned);
        push(&mut keys, 0.7 / 6.0, poured_pose);
    }
    let poured_s = push(&mut keys, 0.5, poured_pose);
    // Then it leaves (out of the media's way: not simulated).
    let left_s = poured_s;
    (
        keys,
        Phases {
            lifted_s,
            over_dump_s,
            poured_s,
            left_s,
            pour_lip_z_cm: dump.z,
        },
        Sweep {
            length_cm: length,
            from: start,
            to: end,
        },
    )
}

/// The pose at `t_s` along `keys` (held at the ends).
pub fn pose_at(keys: &[Key], t_s: f32) -> Pose {
    match keys.iter().position(|k| k.at_s >= t_s) {
        None => keys.last().expect("keys").pose,
        Some(0) => keys[0].pose,
        Some(k) => {
            let (a, b) = (keys[k - 1], keys[k]);
            let f = ((t_s - a.at_s) / (b.at_s - a.at_s).max(1e-6)).clamp(0.0, 1.0);
            a.pose.lerp(&b.pose, f)
        }
    }
}
