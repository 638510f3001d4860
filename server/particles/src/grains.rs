//! The tray as rigid bodies: static floor, walls and divider; the grains; the spoon as a
//! kinematic bowl. Units are centimetres, grams and seconds (gravity 981 cm/s², down −z);
//! the tray frame is the height-field world's (origin at the interior floor corner).

use rapier3d::prelude::*;
use scoopnet_world::{HeightMap, SimConfig, SimRng, TrayGrid};

use crate::config::{GrainShape, ParticleConfig};

/// The media has settled once its surface changes by less than this (mean, mm) in 0.2 s. (A
/// bed of grains never quite stops: a few surface grains keep rocking by a grain's height.)
pub const SETTLED_MM: f64 = 0.12;

/// Grains below this height are off the tray: fallen over a wall into the catch tray.
const SPILL_Z_CM: f32 = -1.0;

/// The physics of one tray.
pub struct GrainWorld {
    pub(crate) world: PhysicsWorld,
    pub(crate) grains: Vec<RigidBodyHandle>,
    pub(crate) spoon: RigidBodyHandle,
    pub(crate) sim: SimConfig,
    pub(crate) particles: ParticleConfig,
    /// The bulk volume each grain stands for (the initial media's volume / the grain count).
    pub(crate) grain_bulk_cm3: f64,
    /// Grains that fell into the catch tray (removed from the world).
    pub(crate) spilled: usize,
    /// Per grain (as `grains`): whether it is on the divider's left (updated only while it
    /// is above the divider's top, where it may cross).
    left_of_divider: Vec<bool>,
    /// Grains put back on their side of a wall, the divider or the floor (see
    /// [`GrainWorld::keep_out_of_walls`]).
    pub corrections: u64,
    /// Which grains the solver moves, while the spoon acts (see [`Activity`]).
    activity: Option<Activity>,
    grid: TrayGrid,
    base_mm: Vec<f64>,
}

/// A grain that moved less than this in a check interval (1 cm/s on average), and is slower
/// than [`REST_CM_S`] at the check, is at rest. A settled bed's grains rock by up to 0.2 mm
/// per interval (99th percentile; a few rock by 2 mm). Lower thresholds let those rocking
/// grains wake their neighbours, whose waking jolts wake theirs, until the whole bed is awake.
const REST_CM: f32 = 0.1;
const REST_CM_S: f32 = 3.0;
/// Grains are sorted into awake, held and out every this long (simulated seconds).
pub const ACTIVITY_CHECK_S: f32 = 0.1;

/// Grains binned in cubes, for "which grains are within r of p" queries.
struct SpatialHash {
    cell: f32,
    bins: std::collections::HashMap<(i32, i32, i32), Vec<usize>>,
}

impl SpatialHash {
    fn new(positions: &[Vector], cell: f32) -> Self {
        let mut hash = Self {
            cell,
            bins: std::collections::HashMap::new(),
        };
        for (k, &p) in positions.iter().enumerate() {
            hash.bins.entry(hash.key(p)).or_default().push(k);
        }
        hash
    }

    fn key(&self, p: Vector) -> (i32, i32, i32) {
        (
            (p.x / self.cell).floor() as i32,
            (p.y / self.cell).floor() as i32,
            (p.z / self.cell).floor() as i32,
        )
    }

    /// Calls `out` with the index of every position within `r` of `p`.
    fn within(&self, positions: &[Vector], p: Vector, r: f32, out: &mut dyn FnMut(usize)) {
        let span = (r / self.cell).ceil() as i32;
        let (i, j, l) = self.key(p);
        for di in -span..=span {
            for dj in -span..=span {
                for dl in -span..=span {
                    for &k in self
                        .bins
                        .get(&(i + di, j + dj, l + dl))
                        .into_iter()
                        .flatten()
                    {
                        if (positions[k] - p).length_squared() <= r * r {
                            out(k);
                        }
                    }
                }
            }
        }
    }
}

/// Per-grain sleeping, which rapier cannot do here: it puts whole islands to sleep, and a bed
/// is one island that never rests while anything in it moves. While the spoon acts, every
/// [`ACTIVITY_CHECK_S`] each grain is put in one of three states:
/// - **awake** (dynamic): within the focus (the bowl and a margin around where it will be
///   before the next check), or it moved since the last check, or a moving grain may reach
///   it before the next one (a grain's length plus the mover's speed × the interval);
/// - **held** (fixed): at rest, and within a grain's length of an awake grain, so that awake
///   grains lean on it as on the grains it stands for;
/// - **out** (disabled): at rest and out of every awake grain's reach. It costs nothing.
///
/// This is a physics engine's sleeping, per grain and with waking by contact, so the solver
/// spends its steps where the media moves: a sweep wakes the few hundred grains around the
/// bowl and the avalanche behind it, a pour the grains it lands on. When the spoon is done,
/// [`GrainWorld::release`] makes every grain dynamic again, asleep.
struct Activity {
    /// Spheres (centre, radius) in which every grain is awake.
    focus: Vec<(Vector, f32)>,
    steps: usize,
    every: usize,
    /// Per grain (as `grains`): where it was at the last check.
    last: Vec<Vector>,
    /// Grains that moved in the last interval.
    moving: usize,
}

/// Where the spoon waits, out of the camera's way.
pub(crate) fn parked_pose(sim: &SimConfig) -> Pose {
    Pose::from_translation(Vector::new(
        -20.0,
        sim.tray.width_y_cm as f32 * 0.5,
        sim.tray.wall_height_cm as f32 + 30.0,
    ))
}

/// A bean's core is a rectangle; rapier's round cuboid needs some thickness, so it gets this
/// (a thousandth of the grain's).
const CORE_THICKNESS_CM: f32 = 0.0003;

/// One grain's collider (see [`GrainShape`]), in its body's frame.
pub fn grain_collider(particles: &ParticleConfig) -> ColliderBuilder {
    let (w, h) = particles.core_half_extents_cm();
    let r = particles.grain_radius_cm;
    match particles.grain_shape {
        GrainShape::Capsule => ColliderBuilder::capsule_z(h, r),
        GrainShape::Bean => ColliderBuilder::round_cuboid(w, CORE_THICKNESS_CM, h, r),
        GrainShape::Cuboid => ColliderBuilder::cuboid(w + r, r, h + r),
        GrainShape::TwinCapsule => ColliderBuilder::compound(
            [-w, w]
                .map(|x| {
                    (
                        Pose::from_translation(Vector::new(x, 0.0, 0.0)),
                        SharedShape::capsule_z(h, r),
                    )
                })
                .to_vec(),
        ),
    }
    .density(particles.density_g_cm3)
    .friction(particles.friction)
    .restitution(particles.restitution)
}

/// Points on the grain's core (in its body's frame), spaced at most half a radius apart along
/// its length: the grain is these points' spheres, closely enough for a height-map.
fn core_points(particles: &ParticleConfig) -> Vec<Vector> {
    let (w, h) = particles.core_half_extents_cm();
    let r = particles.grain_radius_cm;
    let steps = |half: f32| ((2.0 * half / (0.5 * r)).ceil() as usize).max(1);
    let (nx, nz) = (if w > 0.0 { steps(w) } else { 0 }, steps(h));
    let mut points = Vec::with_capacity((nx + 1) * (nz + 1));
    for a in 0..=nx {
        for b in 0..=nz {
            let x = if nx == 0 {
                0.0
            } else {
                -w + 2.0 * w * a as f32 / nx as f32
            };
            points.push(Vector::new(x, 0.0, -h + 2.0 * h * b as f32 / nz as f32));
        }
    }
    points
}

/// A horizontal grid to read a surface on: `nx × ny` square cells of `cell` cm from `origin`
/// (x, y of the first cell's corner).
#[derive(Debug, Clone, Copy)]
pub(crate) struct SurfaceGrid {
    pub origin: (f32, f32),
    pub cell: f32,
    pub nx: usize,
    pub ny: usize,
    /// A cell counts a grain whose outline comes within this of its centre, so that the gaps
    /// between a surface's grains read as the surface, as a depth camera's footprint does.
    pub footprint: f32,
}

/// The top of the highest grain over each cell of `grid` (−∞ where there is none), from the
/// grains' poses.
pub(crate) fn grain_tops(
    poses: impl Iterator<Item = Pose>,
    particles: &ParticleConfig,
    grid: SurfaceGrid,
) -> Vec<f32> {
    let points = core_points(particles);
    let r = particles.grain_radius_cm;
    let c = grid.cell;
    let reach = r + grid.footprint;
    let mut top = vec![f32::NEG_INFINITY; grid.nx * grid.ny];
    for pose in poses {
        for local in &points {
            let p = pose * *local;
            let (px, py) = (p.x - grid.origin.0, p.y - grid.origin.1);
            let (i_lo, i_hi) = (
                ((px - reach) / c).floor().max(0.0) as usize,
                (((px + reach) / c).ceil().max(0.0) as usize).min(grid.nx),
            );
            let (j_lo, j_hi) = (
                ((py - reach) / c).floor().max(0.0) as usize,
                (((py + reach) / c).ceil().max(0.0) as usize).min(grid.ny),
            );
            for j in j_lo..j_hi {
                for i in i_lo..i_hi {
                    let (cx, cy) = ((i as f32 + 0.5) * c, (j as f32 + 0.5) * c);
                    let d = ((cx - px).powi(2) + (cy - py).powi(2)).sqrt();
                    if d > reach {
                        continue;
                    }
                    let d = (d - grid.footprint).max(0.0);
                    let z = p.z + (r * r - d * d).max(0.0).sqrt();
                    let k = j * grid.nx + i;
                    top[k] = top[k].max(z);
                }
            }
        }
    }
    top
}

impl GrainWorld {
    /// The tray with its initial media levelled in the configured half: grains dropped from a
    /// seeded jittered lattice and settled.
    pub fn new(sim: &SimConfig, particles: &ParticleConfig, seed: u64) -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, 0.0, -981.0);
        world.integration_parameters.dt = particles.dt_s;
        world.integration_parameters.num_solver_iterations = particles.solver_iterations;
        world.integration_parameters.length_unit = 1.0;
        let tray = &sim.tray;
        let (lx, ly) = (tray.length_x_cm as f32, tray.width_y_cm as f32);
        let (wall_h, wall_t) = (tray.wall_height_cm as f32, tray.wall_thickness_cm as f32);
        let fixed = |world: &mut PhysicsWorld, centre: Vector, half: Vector| {
            world.insert_collider(
                ColliderBuilder::cuboid(half.x, half.y, half.z)
                    .translation(centre)
                    .friction(particles.friction)
                    .restitution(particles.restitution),
                None,
            );
        };
        // The floor (only under the interior: what passes a wall falls off), walls, divider.
        fixed(
            &mut world,
            Vector::new(lx / 2.0, ly / 2.0, -1.0),
            Vector::new(lx / 2.0, ly / 2.0, 1.0),
        );
        for (centre, half) in [
            (
                Vector::new(-wall_t / 2.0, ly / 2.0, wall_h / 2.0),
                Vector::new(wall_t / 2.0, ly / 2.0 + wall_t, wall_h / 2.0),
            ),
            (
                Vector::new(lx + wall_t / 2.0, ly / 2.0, wall_h / 2.0),
                Vector::new(wall_t / 2.0, ly / 2.0 + wall_t, wall_h / 2.0),
            ),
            (
                Vector::new(lx / 2.0, -wall_t / 2.0, wall_h / 2.0),
                Vector::new(lx / 2.0 + wall_t, wall_t / 2.0, wall_h / 2.0),
            ),
            (
                Vector::new(lx / 2.0, ly + wall_t / 2.0, wall_h / 2.0),
                Vector::new(lx / 2.0 + wall_t, wall_t / 2.0, wall_h / 2.0),
            ),
        ] {
            fixed(&mut world, centre, half);
        }
        let (dx, dt, dh) = (
            tray.divider_x_cm as f32,
            tray.divider_thickness_cm as f32,
            tray.divider_height_cm as f32,
        );
        fixed(
            &mut world,
            Vector::new(dx + dt / 2.0, ly / 2.0, dh / 2.0),
            Vector::new(dt / 2.0, ly / 2.0, dh / 2.0),
        );

        let spoon =
            world.insert_body(RigidBodyBuilder::kinematic_position_based().pose(parked_pose(sim)));
        for collider in crate::spoon::bowl_colliders(&sim.spoon, particles) {
            world.insert_collider(collider, Some(spoon));
        }

        let grid = TrayGrid::new(tray);
        let base_mm = grid.base_mm();
        let mut grains = Self {
            world,
            grains: Vec::new(),
            spoon,
            sim: sim.clone(),
            particles: particles.clone(),
            grain_bulk_cm3: 0.0,
            spilled: 0,
            left_of_divider: Vec::new(),
            corrections: 0,
            activity: None,
            grid,
            base_mm,
        };
        grains.fill(seed);
        grains
    }

    /// Drops the initial media into its half and lets it settle.
    fn fill(&mut self, seed: u64) {
        let mut rng = SimRng::seed_from_u64(seed ^ 0x9e37_79b9_7f4a_7c15);
        let tray = &self.sim.tray;
        let (x_lo, x_hi) = self.grid.x_range_cm(self.sim.media.initial_half);
        let volume = self.sim.media.initial_volume_cm3();
        // The grain count that holds the media at the grains' packing.
        let count = (volume * f64::from(self.particles.solid_fraction)
            / self.particles.grain_volume_cm3())
        .round()
        .max(1.0) as usize;
        self.grain_bulk_cm3 = volume / count as f64;
        // A lattice with room for a grain in any orientation, filled layer by layer.
        let length = self.particles.grain_length_cm();
        let pitch = length + 0.05;
        let (nx, ny) = (
            (((x_hi - x_lo) as f32 - pitch) / pitch).floor().max(1.0) as usize,
            ((tray.width_y_cm as f32 - pitch) / pitch).floor().max(1.0) as usize,
        );
        for k in 0..count {
            let layer = k / (nx * ny);
            let (i, j) = (k % nx, (k / nx) % ny);
            let jitter = |rng: &mut SimRng| (rng.uniform() as f32 - 0.5) * 0.1;
            let position = Vector::new(
                x_lo as f32 + pitch * (i as f32 + 1.0) + jitter(&mut rng),
                pitch * (j as f32 + 1.0) + jitter(&mut rng),
                0.5 * length + 0.05 + pitch * layer as f32,
            );
            let axis = Vector::new(
                rng.range(-1.0, 1.0) as f32,
                rng.range(-1.0, 1.0) as f32,
                rng.range(-1.0, 1.0) as f32,
            );
            let body = RigidBodyBuilder::dynamic()
                .pose(Pose::new(position, axis))
                .linear_damping(0.1)
                .angular_damping(self.particles.rolling_damping);
            let collider = grain_collider(&self.particles);
            let (handle, _) = self.world.insert(body, collider);
            self.grains.push(handle);
            self.left_of_divider
                .push(position.x < (tray.divider_x_cm + 0.5 * tray.divider_thickness_cm) as f32);
        }
        // Fall and settle, then level the top gently: a few seconds of simulated time.
        self.settle(4.0);
    }

    /// Steps until the surface stops changing (its mean change over 0.2 s is under
    /// [`SETTLED_MM`], checked from 0.4 s on), or under per-grain sleeping until no grain
    /// moves, or `max_s` passed; returns the simulated seconds.
    pub fn settle(&mut self, max_s: f32) -> f32 {
        let dt = self.particles.dt_s;
        let steps = (max_s / dt).ceil() as usize;
        let every = ((0.2 / dt).round() as usize).max(1);
        let below = self.sim.tray.wall_height_cm as f32;
        let mut last = self.height_map(below);
        for k in 0..steps {
            self.step();
            let at_rest = self
                .activity
                .as_ref()
                .is_some_and(|a| a.steps > 0 && a.moving == 0);
            if at_rest {
                return (k + 1) as f32 * dt;
            }
            if k % every == every - 1 {
                let now = self.height_map(below);
                let change = now.mean_abs_diff_mm(&last);
                if (k + 1) as f32 * dt >= 0.4 && change < SETTLED_MM {
                    return (k + 1) as f32 * dt;
                }
                last = now;
            }
        }
        max_s
    }

    /// One physics step; grains that fell off the tray go to the catch tray.
    pub fn step(&mut self) {
        self.world.step();
        self.keep_out_of_walls();
        self.spilled += self.remove_where(|p| p.z < SPILL_Z_CM);
        if let Some(activity) = &mut self.activity {
            activity.steps += 1;
            if activity.steps.is_multiple_of(activity.every) {
                self.sort_by_activity();
            }
        }
    }

    /// Starts per-grain sleeping (see [`Activity`]): from now until [`GrainWorld::release`],
    /// only grains in `focus` or near moving grains are simulated. Every grain is at rest now.
    pub fn begin_activity(&mut self, focus: Vec<(Vector, f32)>) {
        let every = ((ACTIVITY_CHECK_S / self.particles.dt_s).round() as usize).max(1);
        let last = self.grain_positions().collect();
        self.activity = Some(Activity {
            focus,
            steps: 0,
            every,
            last,
            moving: 0,
        });
        self.sort_by_activity();
    }

    /// Where grains must be awake from now on (the spoon's neighbourhood); none once it left.
    pub fn set_focus(&mut self, focus: Vec<(Vector, f32)>) {
        if let Some(activity) = &mut self.activity {
            activity.focus = focus;
        }
    }

    /// Ends per-grain sleeping: every grain dynamic again, asleep (they are at rest).
    pub fn release(&mut self) {
        self.activity = None;
        for &g in &self.grains {
            if let Some(body) = self.world.bodies.get_mut(g)
                && (!body.is_enabled() || !body.is_dynamic())
            {
                body.set_enabled(true);
                body.set_body_type(RigidBodyType::Dynamic, false);
                body.sleep();
            }
        }
    }

    /// One check of [`Activity`]: sorts every grain into awake, held or out.
    fn sort_by_activity(&mut self) {
        let Some(activity) = &mut self.activity else {
            return;
        };
        let interval = activity.every as f32 * self.particles.dt_s;
        let reach = self.particles.grain_length_cm() + 0.2;
        let n = self.grains.len();
        let mut position = Vec::with_capacity(n);
        let mut speed = Vec::with_capacity(n);
        let mut awake = vec![false; n];
        let mut moving = vec![false; n];
        for (k, &g) in self.grains.iter().enumerate() {
            let body = &self.world.bodies[g];
            let p = body.translation();
            let v = body.linvel().length();
            let live = body.is_enabled() && body.is_dynamic();
            moving[k] = live && ((p - activity.last[k]).length() > REST_CM || v > REST_CM_S);
            awake[k] = moving[k]
                || activity
                    .focus
                    .iter()
                    .any(|&(c, r)| (p - c).length_squared() <= r * r);
            position.push(p);
            speed.push(v);
        }
        let hash = SpatialHash::new(&position, reach);
        let around = |p: Vector, r: f32, out: &mut dyn FnMut(usize)| {
            hash.within(&position, p, r, out);
        };
        // Moving grains wake what they may reach before the next check.
        let mut woken = awake.clone();
        for k in (0..n).filter(|&k| moving[k]) {
            around(position[k], reach + speed[k] * interval, &mut |m| {
                woken[m] = true
            });
        }
        let awake = woken;
        // Grains within a grain's length of an awake one are held, the rest are out.
        let mut held = vec![false; n];
        for k in (0..n).filter(|&k| awake[k]) {
            around(position[k], reach, &mut |m| held[m] = !awake[m]);
        }
        for (k, &g) in self.grains.iter().enumerate() {
            let body = &mut self.world.bodies[g];
            if awake[k] {
                if !body.is_enabled() {
                    body.set_enabled(true);
                }
                if !body.is_dynamic() {
                    body.set_body_type(RigidBodyType::Dynamic, true);
                }
            } else if held[k] {
                if !body.is_enabled() {
                    body.set_enabled(true);
                }
                if body.is_dynamic() {
                    body.set_body_type(RigidBodyType::Fixed, false);
                }
            } else if body.is_enabled() {
                body.set_enabled(false);
            }
        }
        activity.moving = moving.iter().filter(|&&m| m).count();
        activity.last = position;
    }

    /// Drops `gone` from the grain list and the lists aligned with it (divider sides, last
    /// positions), with one mask.
    fn forget(&mut self, gone: &[RigidBodyHandle]) {
        let keep: Vec<bool> = self.grains.iter().map(|g| !gone.contains(g)).collect();
        let mut kept = keep.iter().copied();
        self.left_of_divider.retain(|_| kept.next().unwrap_or(true));
        if let Some(activity) = &mut self.activity {
            let mut kept = keep.iter().copied();
            activity.last.retain(|_| kept.next().unwrap_or(true));
        }
        let mut kept = keep.iter().copied();
        self.grains.retain(|_| kept.next().unwrap_or(true));
    }

    /// Walls, divider and floor are impenetrable. Rapier's contacts are soft, and a kinematic
    /// spoon pushes with unbounded force, so grains squeezed between the bowl and a wall can
    /// be pressed through it (a real arm stops, or its grains pile up). After each step, a
    /// grain whose centre is inside a wall's slab below its top is put back on the side it
    /// came from, with its velocity into the wall removed: a position projection, as
    /// position-based solvers do. Counted in [`GrainWorld::corrections`].
    fn keep_out_of_walls(&mut self) {
        let tray = &self.sim.tray;
        let r = self.particles.grain_radius_cm;
        let (lx, ly) = (tray.length_x_cm as f32, tray.width_y_cm as f32);
        let wall_h = tray.wall_height_cm as f32;
        let (dx, dt, dh) = self.divider();
        for (handle, left) in self.grains.iter().zip(self.left_of_divider.iter_mut()) {
            let Some(body) = self.world.bodies.get_mut(*handle) else {
                continue;
            };
            if body.is_sleeping() || !body.is_enabled() || !body.is_dynamic() {
                continue;
            }
            let mut p = body.translation();
            let mut v = body.linvel();
            let before = p;
            if p.z < dh {
                if *left && p.x > dx - 0.5 * r {
                    p.x = dx - r;
                    v.x = v.x.min(0.0);
                } else if !*left && p.x < dx + dt + 0.5 * r {
                    p.x = dx + dt + r;
                    v.x = v.x.max(0.0);
                }
            } else {
                *left = p.x < dx + 0.5 * dt;
            }
            if p.z < wall_h {
                let inside = |x: f32, hi: f32| x > -r && x < hi + r;
                if inside(p.x, lx) && inside(p.y, ly) {
                    p.x = p.x.clamp(0.5 * r, lx - 0.5 * r);
                    p.y = p.y.clamp(0.5 * r, ly - 0.5 * r);
                    p.z = p.z.max(0.5 * r);
                }
            }
            if p != before {
                body.set_translation(p, true);
                body.set_linvel(v, true);
                self.corrections += 1;
            }
        }
    }

    /// The divider's left face, thickness and height.
    fn divider(&self) -> (f32, f32, f32) {
        let tray = &self.sim.tray;
        (
            tray.divider_x_cm as f32,
            tray.divider_thickness_cm as f32,
            tray.divider_height_cm as f32,
        )
    }

    /// Grains below the divider's top that are on the other side from where they last were
    /// above it: grains that passed through the divider (0 unless the projection failed).
    pub fn through_divider(&self) -> usize {
        let (dx, dt, dh) = self.divider();
        self.grains
            .iter()
            .zip(&self.left_of_divider)
            .filter_map(|(&g, &left)| self.world.bodies.get(g).map(|b| (b.translation(), left)))
            .filter(|(p, left)| p.z < dh && (p.x < dx + 0.5 * dt) != *left)
            .count()
    }

    /// Grains the solver moves, holds fixed, and has left out (see [`Activity`]); between
    /// actions every grain is dynamic.
    pub fn solver_states(&self) -> (usize, usize, usize) {
        let (mut dynamic, mut fixed, mut out) = (0, 0, 0);
        for body in self.grains.iter().filter_map(|&g| self.world.bodies.get(g)) {
            if !body.is_enabled() {
                out += 1;
            } else if body.is_dynamic() {
                dynamic += 1;
            } else {
                fixed += 1;
            }
        }
        (dynamic, fixed, out)
    }

    /// The grains in the world (the tray and the spoon).
    pub fn grain_count(&self) -> usize {
        self.grains.len()
    }

    /// The grain centres.
    pub fn grain_positions(&self) -> impl Iterator<Item = Vector> + '_ {
        self.grains
            .iter()
            .filter_map(|&g| self.world.bodies.get(g).map(|b| b.translation()))
    }

    /// The grains' poses.
    pub fn poses(&self) -> impl Iterator<Item = Pose> + '_ {
        self.grains
            .iter()
            .filter_map(|&g| self.world.bodies.get(g).map(|b| *b.position()))
    }

    /// Removes the grains whose centre satisfies `gone` (fallen off the tray; left in a
    /// spoon that is wiped); returns how many.
    pub fn remove_where(&mut self, gone: impl Fn(Vector) -> bool) -> usize {
        let removed: Vec<RigidBodyHandle> = self
            .grains
            .iter()
            .copied()
            .filter(|&g| {
                self.world
                    .bodies
                    .get(g)
                    .is_some_and(|b| gone(b.translation()))
            })
            .collect();
        for handle in &removed {
            self.world.remove_body(*handle);
        }
        if !removed.is_empty() {
            self.forget(&removed);
        }
        removed.len()
    }

    /// The media's surface as a height-map: over each cell, the top of the highest grain
    /// below `below_z_cm` (grains above it, in the spoon, are not the tray's), as thickness
    /// above the floor (on the divider, above its top).
    pub fn height_map(&self, below_z_cm: f32) -> HeightMap {
        let grid = &self.grid;
        let poses = self
            .grains
            .iter()
            .filter_map(|&g| self.world.bodies.get(g))
            .map(|body| *body.position())
            .filter(|pose| pose.translation.z <= below_z_cm);
        let c = grid.cell_cm as f32;
        let top = grain_tops(
            poses,
            &self.particles,
            SurfaceGrid {
                origin: (0.0, 0.0),
                cell: c,
                nx: grid.nx,
                ny: grid.ny,
                footprint: 0.35 * c,
            },
        );
        let heights: Vec<f32> = top
            .iter()
            .zip(&self.base_mm)
            .map(|(&t, &base)| {
                if t.is_finite() {
                    (t * 10.0 - base as f32).max(0.0)
                } else {
                    0.0
                }
            })
            .collect();
        HeightMap::from_vec(grid.nx, grid.ny, grid.cell_cm as f32, heights)
            .expect("the grid's size")
    }

    /// The bulk volume of `grains` grains.
    pub fn volume_of(&self, grains: usize) -> f64 {
        grains as f64 * self.grain_bulk_cm3
    }
}
