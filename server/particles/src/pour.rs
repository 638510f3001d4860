//! How spoonfuls land, measured with the real spoon in the tray: one poured onto the empty
//! half's bare floor (how far its grains go from the dump point), and many poured at one
//! point (whether they make a cone, and how steep).

use std::time::Instant;

use scoopnet_world::{Half, ScoopDump, SimConfig, SimRng, TrayGrid};
use serde::Serialize;

use crate::grains::{SurfaceGrid, grain_tops};
use crate::repose::Cone;
use crate::{ParticleConfig, ParticleSim};

/// Where one spoonful's grains landed.
#[derive(Debug, Clone, Serialize)]
pub struct PourReport {
    /// Grains that arrived in the empty half (the poured ones: the divider keeps the rest out).
    pub grains: usize,
    pub volume_cm3: f64,
    /// The share of the poured volume whose grains' centres lie within 6 cm of the dump point
    /// (horizontally); grains spilled or left in the spoon count as outside.
    pub within_6cm: f64,
    /// The median and 90th-percentile grain's distance from the dump point.
    pub median_cm: f64,
    pub p90_cm: f64,
    /// How far the poured grains' centroid lies from the dump point.
    pub centroid_offset_cm: f64,
    pub wall_s: f64,
}

/// Many spoonfuls poured at one point of the empty half.
#[derive(Debug, Clone, Serialize)]
pub struct HeapReport {
    pub spoonfuls: usize,
    /// The media in the empty half at the end.
    pub poured_cm3: f64,
    /// The heap, read on a 0.5 cm grid around the poured grains' centroid.
    pub cone: Cone,
    pub wall_s: f64,
}

/// The centre of the empty half: where the pours go.
pub fn dump_point(config: &SimConfig) -> (f64, f64) {
    let grid = TrayGrid::new(&config.tray);
    let (lo, hi) = grid.x_range_cm(config.media.initial_half.other());
    (0.5 * (lo + hi), 0.5 * config.tray.width_y_cm)
}

/// A front-leading scoop across the full half toward the divider at `y`, dumped at `dump`.
fn front_scoop(rng: &mut SimRng, config: &SimConfig, y: f64, dump: (f64, f64)) -> ScoopDump {
    let grid = TrayGrid::new(&config.tray);
    let (lo, hi) = grid.x_range_cm(config.media.initial_half);
    // From near the far wall to 6–12 cm short of the divider, whichever side that is.
    let towards_divider = if config.media.initial_half == Half::Left {
        1.0
    } else {
        -1.0
    };
    let (far, near) = if towards_divider > 0.0 {
        (lo, hi)
    } else {
        (hi, lo)
    };
    ScoopDump {
        start_x_cm: far + towards_divider * rng.range(3.0, 7.0),
        start_y_cm: y,
        start_angle_deg: rng.range(25.0, 40.0),
        end_x_cm: near - towards_divider * rng.range(6.0, 12.0),
        end_y_cm: y + rng.range(-2.0, 2.0),
        end_angle_deg: rng.range(25.0, 40.0),
        roll_deg: 0.0,
        dump_x_cm: dump.0,
        dump_y_cm: dump.1,
    }
}

/// The grains now in the empty half, as (x, y).
fn in_empty_half(sim: &ParticleSim) -> Vec<(f64, f64)> {
    let grid = TrayGrid::new(&sim.config().tray);
    let (lo, hi) = grid.x_range_cm(sim.config().media.initial_half.other());
    sim.grains()
        .grain_positions()
        .filter(|p| f64::from(p.x) >= lo && f64::from(p.x) <= hi)
        .map(|p| (f64::from(p.x), f64::from(p.y)))
        .collect()
}

/// One spoonful from a fresh bed (`seed`), poured on the empty half's bare floor.
pub fn one_spoonful(config: &SimConfig, particles: &ParticleConfig, seed: u64) -> PourReport {
    let started = Instant::now();
    let mut sim = ParticleSim::new(config.clone(), particles.clone(), seed);
    let mut rng = SimRng::seed_from_u64(seed).fork();
    let dump = dump_point(config);
    let action = front_scoop(&mut rng, config, 0.5 * config.tray.width_y_cm, dump);
    sim.step(&action).expect("the scoop is in bounds");
    let landed = in_empty_half(&sim);
    let mut distances: Vec<f64> = landed
        .iter()
        .map(|&(x, y)| (x - dump.0).hypot(y - dump.1))
        .collect();
    distances.sort_by(f64::total_cmp);
    // Grains spilled over a wall or left in the spoon were poured too, and landed nowhere near
    // the dump point: they count against the share.
    let (_, spilled, in_spoon, _) = sim.grain_balance();
    let poured = distances.len() + spilled + in_spoon;
    let n = distances.len();
    let quantile = |q: f64| {
        if n == 0 {
            0.0
        } else {
            distances[((q * (n - 1) as f64).round() as usize).min(n - 1)]
        }
    };
    let (cx, cy) = centroid(&landed).unwrap_or(dump);
    PourReport {
        grains: n,
        volume_cm3: sim.grains().volume_of(n),
        within_6cm: if poured == 0 {
            0.0
        } else {
            distances.iter().filter(|&&d| d <= 6.0).count() as f64 / poured as f64
        },
        median_cm: quantile(0.5),
        p90_cm: quantile(0.9),
        centroid_offset_cm: (cx - dump.0).hypot(cy - dump.1),
        wall_s: started.elapsed().as_secs_f64(),
    }
}

/// `spoonfuls` spoonfuls from across the full half (at spread-out places along it), all
/// poured at the empty half's centre; `progress` hears of each.
pub fn heap_of_spoonfuls(
    config: &SimConfig,
    particles: &ParticleConfig,
    seed: u64,
    spoonfuls: usize,
    mut progress: impl FnMut(usize),
) -> HeapReport {
    let started = Instant::now();
    let mut sim = ParticleSim::new(config.clone(), particles.clone(), seed);
    let mut rng = SimRng::seed_from_u64(seed).fork();
    let dump = dump_point(config);
    let width = config.tray.width_y_cm;
    // Lanes across the half, visited in a shuffled order, so that the bed is not dug out in
    // one place.
    let mut lanes: Vec<usize> = (0..spoonfuls).collect();
    for k in (1..lanes.len()).rev() {
        let other = ((rng.uniform() * (k + 1) as f64) as usize).min(k);
        lanes.swap(k, other);
    }
    for (k, &lane) in lanes.iter().enumerate() {
        let y = 8.0 + (width - 16.0) * (lane as f64 + 0.5) / spoonfuls as f64;
        let action = front_scoop(&mut rng, config, y, dump);
        sim.step(&action).expect("the scoop is in bounds");
        progress(k + 1);
    }
    let landed = in_empty_half(&sim);
    let grid = TrayGrid::new(&config.tray);
    let (lo, hi) = grid.x_range_cm(config.media.initial_half.other());
    let cell = 0.5f32;
    let surface = SurfaceGrid {
        origin: (lo as f32, 0.0),
        cell,
        nx: ((hi - lo) as f32 / cell).floor() as usize,
        ny: (width as f32 / cell).floor() as usize,
        footprint: 0.0,
    };
    let wall = config.tray.wall_height_cm as f32;
    let top: Vec<f32> = grain_tops(
        sim.grains()
            .poses()
            .filter(|pose| pose.translation.z <= wall && f64::from(pose.translation.x) >= lo),
        particles,
        surface,
    )
    .into_iter()
    .map(|z| z.max(0.0))
    .collect();
    let (cx, cy) = centroid(&landed).unwrap_or(dump);
    let cone = Cone::measure(&top, surface.nx, cell, ((cx - lo) as f32, cy as f32));
    HeapReport {
        spoonfuls,
        poured_cm3: sim.grains().volume_of(landed.len()),
        cone,
        wall_s: started.elapsed().as_secs_f64(),
    }
}

fn centroid(points: &[(f64, f64)]) -> Option<(f64, f64)> {
    if points.is_empty() {
        return None;
    }
    let n = points.len() as f64;
    Some((
        points.iter().map(|p| p.0).sum::<f64>() / n,
        points.iter().map(|p| p.1).sum::<f64>() / n,
    ))
}
