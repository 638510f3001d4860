//! `scoopnet sim report`: measurements of the simulated cell from fresh seeded runs.

use std::time::Instant;

use scoopnet_perception::Perceiver;
use scoopnet_world::{ActionBounds, Cell, Half, ScoopDump, SimConfig, SimRng, Simulator, Tray};
use serde::Serialize;

/// Everything `sim report --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct SimReport {
    pub seed: u64,
    /// |tray + spoon + spilled − initial| / initial after 1000 random actions (largest seen).
    pub mass_error_rel: f64,
    pub mass_error_actions: usize,
    /// Slope of a pile poured at one point from 1000 cm³, fitted radially.
    pub repose_angle_deg: f64,
    pub configured_repose_deg: f64,
    /// Mean volume carried out by front-leading positive-angle scoops across the full half.
    pub scoop_volume_cm3: f64,
    pub spoon_capacity_cm3: f64,
    /// Mean volume carried out by negative-angle sweeps (must be 0).
    pub push_scooped_cm3: f64,
    /// Mean volume such sweeps left ahead of the spoon and in berms.
    pub push_moved_cm3: f64,
    /// Media on the empty half (and the divider's top) after 100 scoops confined to the full
    /// half whose dumps stay on that half.
    pub divider_leak_cm3: f64,
    /// Perceived vs true height-map over visible cells after 20 random actions.
    pub perception_mae_mm: PerceptionMae,
    /// Fraction of (non-divider) cells the camera sees.
    pub observed_fraction: f64,
    /// Mean per-cell difference between two runs of the same action with different seeds.
    pub noise_floor_l1_mm: f64,
    /// Medians in this build, one thread.
    pub action_ms: f64,
    pub render_ms: f64,
    pub perceive_ms: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct PerceptionMae {
    /// One noiseless frame.
    pub clean: f64,
    /// Noisy frames fused.
    pub noisy: f64,
    pub noisy_frames_fused: usize,
}

/// The median of `values` (the upper one of an even count).
pub(crate) fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Front-leading scoops through the full half, from x near the wall towards the divider.
fn half_crossing_scoop(
    rng: &mut SimRng,
    angle_lo: f64,
    angle_hi: f64,
    config: &SimConfig,
) -> ScoopDump {
    let width = config.tray.width_y_cm;
    let y = rng.range(8.0, width - 8.0);
    ScoopDump {
        start_x_cm: rng.range(2.0, 6.0),
        start_y_cm: y,
        start_angle_deg: rng.range(angle_lo, angle_hi),
        end_x_cm: rng.range(22.0, 30.0),
        end_y_cm: (y + rng.range(-4.0, 4.0)).clamp(0.0, width),
        end_angle_deg: rng.range(angle_lo, angle_hi),
        roll_deg: rng.range(0.0, 10.0),
        dump_x_cm: rng.range(40.0, 58.0),
        dump_y_cm: rng.range(10.0, width - 10.0),
    }
}

pub fn run(config: &SimConfig, seed: u64, mut progress: impl FnMut(&str)) -> SimReport {
    let mut rng = SimRng::seed_from_u64(seed);
    let bounds = ActionBounds::for_config(config);

    progress("mass conservation over 1000 random actions");
    let mass_error_actions = 1000;
    let mut sim = Simulator::new(config.clone(), rng.next_u64());
    let mut mass_error_rel: f64 = 0.0;
    let mut action_times = Vec::with_capacity(mass_error_actions);
    for _ in 0..mass_error_actions {
        let action = bounds.sample(&mut rng);
        let started = Instant::now();
        sim.step(&action).expect("sampled actions are in bounds");
        action_times.push(started.elapsed().as_secs_f64() * 1e3);
        mass_error_rel = mass_error_rel.max(sim.tray().conservation_error_rel());
    }

    progress("angle of repose of a poured pile");
    let repose_angle_deg = poured_pile_angle(config, &mut rng);

    progress("scoop volumes");
    let trials = 60;
    let (mut scooped, mut push_scooped, mut push_moved) = (0.0, 0.0, 0.0);
    for _ in 0..trials {
        let mut sim = Simulator::new(config.clone(), rng.next_u64());
        scooped += sim
            .step(&half_crossing_scoop(&mut rng, 15.0, 45.0, config))
            .unwrap()
            .scooped_cm3;
        let mut sim = Simulator::new(config.clone(), rng.next_u64());
        let outcome = sim
            .step(&half_crossing_scoop(&mut rng, -45.0, -5.0, config))
            .unwrap();
        push_scooped += outcome.scooped_cm3;
        push_moved += outcome.pushed_cm3;
    }

    progress("divider leak");
    let divider_leak_cm3 = divider_leak(config, &mut rng);

    progress("perception");
    let mut sim = Simulator::new(config.clone(), rng.next_u64());
    for _ in 0..20 {
        sim.step(&bounds.sample(&mut rng)).unwrap();
    }
    let truth = sim.height_map();
    let mut perceiver = Perceiver::new(&sim.calibration(), &sim.tray_config());
    let clean_frame = sim.render_clean();
    let clean = perceiver
        .perceive(std::slice::from_ref(&clean_frame))
        .unwrap();
    let noisy_frames_fused = 4;
    let frames: Vec<_> = (0..noisy_frames_fused).map(|_| sim.render()).collect();
    let noisy = perceiver.perceive(&frames).unwrap();
    let mut render_times = Vec::new();
    let mut perceive_times = Vec::new();
    for _ in 0..60 {
        let started = Instant::now();
        let frame = sim.render();
        render_times.push(started.elapsed().as_secs_f64() * 1e3);
        let started = Instant::now();
        let perceived = perceiver.perceive(std::slice::from_ref(&frame)).unwrap();
        perceive_times.push(started.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(perceived);
    }

    progress("noise floor");
    let noise_floor_l1_mm = noise_floor(config, &mut rng, 60);

    SimReport {
        seed,
        mass_error_rel,
        mass_error_actions,
        repose_angle_deg,
        configured_repose_deg: config.media.repose_deg,
        scoop_volume_cm3: scooped / f64::from(trials),
        spoon_capacity_cm3: config.spoon.capacity_cm3,
        push_scooped_cm3: push_scooped / f64::from(trials),
        push_moved_cm3: push_moved / f64::from(trials),
        divider_leak_cm3,
        perception_mae_mm: PerceptionMae {
            clean: clean.mean_abs_error_mm(&truth),
            noisy: noisy.mean_abs_error_mm(&truth),
            noisy_frames_fused,
        },
        observed_fraction: clean.observed_fraction(),
        noise_floor_l1_mm,
        action_ms: median(action_times),
        render_ms: median(render_times),
        perceive_ms: median(perceive_times),
    }
}

/// Pours 1000 cm³ onto the empty half in 20 portions at one point and fits the pile's flank.
pub fn poured_pile_angle(config: &SimConfig, rng: &mut SimRng) -> f64 {
    let mut tray = Tray::empty(&config.tray);
    let sim = Simulator::with_tray(config.clone(), tray.clone(), 0);
    let physics = sim.physics().clone();
    let (x_lo, x_hi) = tray.grid.x_range_cm(Half::Right);
    let (x, y) = ((x_lo + x_hi) / 2.0, config.tray.width_y_cm / 2.0);
    for _ in 0..20 {
        tray.pour(x, y, 50.0, &physics.relax, physics.repose_slope, rng);
    }
    pile_flank_angle_deg(&tray)
}

/// Least-squares slope of height against distance from the pile's centroid, over the cells
/// between 15 % and 85 % of the peak height.
pub fn pile_flank_angle_deg(tray: &Tray) -> f64 {
    let map = tray.height_map();
    let c = f64::from(map.cell_cm());
    let (mut total, mut cx, mut cy) = (0.0, 0.0, 0.0);
    for j in 0..map.height() {
        for i in 0..map.width() {
            let h = f64::from(map.get(i, j));
            total += h;
            cx += h * (i as f64 + 0.5) * c;
            cy += h * (j as f64 + 0.5) * c;
        }
    }
    let (cx, cy) = (cx / total, cy / total);
    let peak = f64::from(map.max_mm());
    let (mut n, mut sr, mut sh, mut srr, mut srh) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for j in 0..map.height() {
        for i in 0..map.width() {
            let h = f64::from(map.get(i, j));
            if h < 0.15 * peak || h > 0.85 * peak {
                continue;
            }
            let r_mm = (((i as f64 + 0.5) * c - cx).powi(2) + ((j as f64 + 0.5) * c - cy).powi(2))
                .sqrt()
                * 10.0;
            n += 1.0;
            sr += r_mm;
            sh += h;
            srr += r_mm * r_mm;
            srh += r_mm * h;
        }
    }
    let slope = -(n * srh - sr * sh) / (n * srr - sr * sr);
    slope.atan().to_degrees()
}

fn divider_leak(config: &SimConfig, rng: &mut SimRng) -> f64 {
    let full = config.media.initial_half;
    let mut sim = Simulator::new(config.clone(), rng.next_u64());
    let (x_lo, x_hi) = sim.tray().grid.x_range_cm(full);
    let width = config.tray.width_y_cm;
    // "Confined": the sweep, the pile it pushes ahead and the pour all stay clear of the
    // divider (a pushed pile stopped against the divider can rise above it and spill over,
    // as it would on a real tray).
    let (lo, hi) = match full {
        Half::Left => (x_lo + 0.5, x_hi - 10.0),
        Half::Right => (x_lo + 10.0, x_hi - 0.5),
    };
    for _ in 0..100 {
        let action = ScoopDump {
            start_x_cm: rng.range(lo, hi),
            start_y_cm: rng.range(0.5, width - 0.5),
            start_angle_deg: rng.range(-45.0, 45.0),
            end_x_cm: rng.range(lo, hi),
            end_y_cm: rng.range(0.5, width - 0.5),
            end_angle_deg: rng.range(-45.0, 45.0),
            roll_deg: rng.range(0.0, 90.0),
            dump_x_cm: rng.range(lo.max(x_lo + 3.0), hi.min(x_hi - 3.0)),
            dump_y_cm: rng.range(3.0, width - 3.0),
        };
        sim.step(&action).unwrap();
    }
    let tray = sim.tray();
    let divider_top = tray.tray_volume_cm3()
        - tray.half_volume_cm3(Half::Left)
        - tray.half_volume_cm3(Half::Right);
    tray.half_volume_cm3(full.other()) + divider_top
}

/// Mean per-cell L1 between two runs of the same action from the same state, seeds differing.
pub fn noise_floor(config: &SimConfig, rng: &mut SimRng, samples: usize) -> f64 {
    let bounds = ActionBounds::for_config(config);
    let mut sim = Simulator::new(config.clone(), rng.next_u64());
    let mut total = 0.0;
    for _ in 0..samples {
        let action = bounds.sample(rng);
        let mut a = Simulator::with_tray(config.clone(), sim.tray().clone(), rng.next_u64());
        let mut b = Simulator::with_tray(config.clone(), sim.tray().clone(), rng.next_u64());
        let after_a = a.step(&action).unwrap().after;
        let after_b = b.step(&action).unwrap().after;
        total += after_a.mean_abs_diff_mm(&after_b);
        sim.step(&action).unwrap();
    }
    total / samples as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poured_piles_stand_at_the_configured_angle_of_repose() {
        for repose_deg in [20.0, 32.0, 45.0] {
            let mut config = SimConfig::default();
            config.media.repose_deg = repose_deg;
            let measured = poured_pile_angle(&config, &mut SimRng::seed_from_u64(1));
            assert!(
                (measured - repose_deg).abs() <= 2.0,
                "configured {repose_deg}°, measured {measured}°"
            );
        }
    }

    #[test]
    fn the_heuristic_has_room_to_be_wrong_the_noise_floor_is_small() {
        let floor = noise_floor(&SimConfig::default(), &mut SimRng::seed_from_u64(2), 20);
        assert!(floor > 0.0 && floor < 0.5, "{floor} mm");
    }
}
