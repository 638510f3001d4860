//! The angle of repose, measured as a lab would: pour grains from a point onto a wide floor
//! and read the slope of the heap's flanks.

use rapier3d::prelude::*;
use scoopnet_world::SimRng;
use serde::Serialize;

use crate::config::ParticleConfig;
use crate::grains::{SurfaceGrid, grain_collider, grain_tops};

/// A measured heap.
#[derive(Debug, Clone, Serialize)]
pub struct ReposeReport {
    pub grains: usize,
    /// The slope of the flanks, from a fit of height against distance from the axis between
    /// 20 % and 80 % of the heap's height.
    pub angle_deg: f64,
    pub heap_height_cm: f64,
    pub heap_radius_cm: f64,
    /// Simulated and wall-clock seconds the pour took.
    pub simulated_s: f64,
    pub wall_s: f64,
}

/// Pours `grains` grains from 12 cm above a floor (one every few steps, a thin stream) and
/// measures the heap once it has settled.
pub fn measure(particles: &ParticleConfig, grains: usize, seed: u64) -> ReposeReport {
    let clock = std::time::Instant::now();
    let mut rng = SimRng::seed_from_u64(seed);
    let mut world = PhysicsWorld::new();
    world.gravity = Vector::new(0.0, 0.0, -981.0);
    world.integration_parameters.dt = particles.dt_s;
    world.integration_parameters.num_solver_iterations = particles.solver_iterations;
    world.integration_parameters.length_unit = 1.0;
    world.insert_collider(
        ColliderBuilder::cuboid(40.0, 40.0, 1.0)
            .translation(Vector::new(0.0, 0.0, -1.0))
            .friction(particles.friction)
            .restitution(particles.restitution),
        None,
    );
    let mut handles = Vec::new();
    let every = ((0.03 / particles.dt_s).round() as usize).max(1);
    let mut steps = 0usize;
    while handles.len() < grains {
        if steps.is_multiple_of(every) {
            let jitter = |rng: &mut SimRng| rng.range(-0.3, 0.3) as f32;
            let body = RigidBodyBuilder::dynamic()
                .pose(Pose::new(
                    Vector::new(jitter(&mut rng), jitter(&mut rng), 12.0),
                    Vector::new(
                        rng.range(-3.0, 3.0) as f32,
                        rng.range(-3.0, 3.0) as f32,
                        rng.range(-3.0, 3.0) as f32,
                    ),
                ))
                .linvel(Vector::new(0.0, 0.0, -30.0))
                .linear_damping(0.1)
                .angular_damping(particles.rolling_damping);
            handles.push(world.insert(body, grain_collider(particles)).0);
        }
        world.step();
        steps += 1;
    }
    for k in 0..((3.0 / particles.dt_s) as usize) {
        world.step();
        steps += 1;
        if k % 15 == 14
            && handles
                .iter()
                .all(|&g| world.bodies.get(g).is_none_or(|b| b.is_sleeping()))
        {
            break;
        }
    }
    // The heap's surface on a 0.5 cm grid around the axis: the highest grain top per cell.
    let cell = 0.5f32;
    let n = 120usize;
    let half = n as f32 / 2.0 * cell;
    let top: Vec<f32> = grain_tops(
        handles
            .iter()
            .filter_map(|&g| world.bodies.get(g))
            .map(|body| *body.position()),
        particles,
        SurfaceGrid {
            origin: (-half, -half),
            cell,
            nx: n,
            ny: n,
            footprint: 0.0,
        },
    )
    .into_iter()
    .map(|z| z.max(0.0))
    .collect();
    let cone = Cone::measure(&top, n, cell, (half, half));
    ReposeReport {
        grains,
        angle_deg: cone.angle_deg,
        heap_height_cm: cone.height_cm,
        heap_radius_cm: cone.radius_cm,
        simulated_s: steps as f64 * f64::from(particles.dt_s),
        wall_s: clock.elapsed().as_secs_f64(),
    }
}

/// A heap's shape, read off its surface.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Cone {
    /// The slope of the flanks: a least-squares fit of the mean height per ring (one cell
    /// wide) against the distance from the axis, between 20 % and 80 % of the peak ring's.
    pub angle_deg: f64,
    /// The highest ring's mean height.
    pub height_cm: f64,
    /// The farthest ring above 5 % of that.
    pub radius_cm: f64,
}

impl Cone {
    /// Reads the heap around `axis` (cm from the grid's corner) on a square grid of
    /// `cell`-cm cells, `nx` wide, holding surface heights in cm above the floor.
    pub fn measure(top: &[f32], nx: usize, cell: f32, axis: (f32, f32)) -> Self {
        let ny = top.len() / nx.max(1);
        let rings = nx.max(ny);
        let mut sum = vec![0.0f64; rings];
        let mut count = vec![0usize; rings];
        for j in 0..ny {
            for i in 0..nx {
                let cx = (i as f32 + 0.5) * cell - axis.0;
                let cy = (j as f32 + 0.5) * cell - axis.1;
                let ring = ((cx * cx + cy * cy).sqrt() / cell) as usize;
                if ring < rings {
                    sum[ring] += f64::from(top[j * nx + i]);
                    count[ring] += 1;
                }
            }
        }
        let profile: Vec<(f64, f64)> = (0..rings)
            .filter(|&k| count[k] > 0)
            .map(|k| ((k as f64 + 0.5) * f64::from(cell), sum[k] / count[k] as f64))
            .collect();
        let peak = profile.iter().map(|p| p.1).fold(0.0, f64::max);
        let flank: Vec<(f64, f64)> = profile
            .iter()
            .copied()
            .filter(|&(_, z)| z > 0.2 * peak && z < 0.8 * peak)
            .collect();
        let radius = profile
            .iter()
            .filter(|&&(_, z)| z > 0.05 * peak)
            .map(|p| p.0)
            .fold(0.0, f64::max);
        Self {
            angle_deg: (-fit_slope(&flank)).atan().to_degrees(),
            height_cm: peak,
            radius_cm: radius,
        }
    }
}

/// The least-squares slope of `points` (0 for fewer than two).
fn fit_slope(points: &[(f64, f64)]) -> f64 {
    if points.len() < 2 {
        return 0.0;
    }
    let n = points.len() as f64;
    let (mx, my) = (
        points.iter().map(|p| p.0).sum::<f64>() / n,
        points.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    if sxx > 0.0 { sxy / sxx } else { 0.0 }
}
