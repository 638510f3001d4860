//! `scoopnet sim report --world particles`: the particle world measured with the height-field
//! report's fields where they apply, plus what only a particle world has (its grains, the
//! measured angle of repose, wall corrections).

use std::time::Instant;

use scoopnet_particles::{ParticleConfig, ParticleSim, pour, repose};
use scoopnet_perception::Perceiver;
use scoopnet_world::{ActionBounds, Cell, Half, ScoopDump, SimConfig, SimRng};
use serde::Serialize;

use crate::sim_report::{PerceptionMae, median};

/// Everything `sim report --world particles --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct ParticleReport {
    pub seed: u64,
    pub grains: usize,
    /// The bulk volume each grain stands for.
    pub grain_bulk_cm3: f64,
    /// The settled bed's surface volume / the configured media volume.
    pub bed_volume_ratio: f64,
    /// Grains in the tray + spilled + wiped from the spoon − the initial count, after the
    /// random actions (must be 0).
    pub mass_error_grains: i64,
    pub mass_error_actions: usize,
    /// Measured by pouring [`REPOSE_GRAINS`] grains onto a floor and fitting the heap's flanks.
    pub repose_angle_deg: f64,
    /// One spoonful (a front scoop of a fresh bed) poured on the empty half's bare floor.
    pub pour: pour::PourReport,
    /// [`HEAP_SPOONFULS`] spoonfuls poured at one point of the empty half: the cone they make.
    pub heap: pour::HeapReport,
    /// Mean volume carried out by front-leading positive-angle scoops across a fresh bed.
    pub scoop_volume_cm3: f64,
    pub spoon_capacity_cm3: f64,
    /// Mean volume carried out and moved by negative-angle sweeps.
    pub push_scooped_cm3: f64,
    pub push_moved_cm3: f64,
    /// Media on the empty half after scoops confined to the full half (well clear of the
    /// divider).
    pub divider_leak_cm3: f64,
    /// Spilled over the rim in the random actions.
    pub spilled_cm3: f64,
    /// Perceived vs true surface over visible cells after the random actions.
    pub perception_mae_mm: PerceptionMae,
    pub observed_fraction: f64,
    /// Grains put back out of a wall, the divider or the floor (see `GrainWorld`), per action.
    pub wall_corrections_per_action: f64,
    /// Medians in this build, one thread: a uniformly random scoop & dump with its settling
    /// (many sweep empty ground); one that meets the bed (the scoops, sweeps and in-half
    /// actions above, on a full half); a fresh bed.
    pub action_ms: f64,
    pub bed_action_ms: f64,
    pub bed_action_max_ms: f64,
    pub fill_ms: f64,
    pub render_ms: f64,
    pub perceive_ms: f64,
    /// With `--check-sleeping`: what per-grain sleeping changes.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sleeping: Option<SleepingCheck>,
}

/// How many grains the angle of repose is measured with: a heap of 500 beans read 34.6–40.3°
/// over four seeds (it is only 14 grains across its radius), of 1,500 31.9–33.4°.
pub const REPOSE_GRAINS: usize = 1500;

/// How many spoonfuls the heap measurement pours at one point.
pub const HEAP_SPOONFULS: usize = 20;

/// Per-grain sleeping against simulating every grain throughout, on the front scoops across
/// fresh beds. The two differ as any two numerically different runs of the grains do (the
/// media is chaotic at the grain scale), so the floor for the difference is two runs with
/// every grain awake whose time steps differ by 3 %.
#[derive(Debug, Clone, Serialize)]
pub struct SleepingCheck {
    pub actions: usize,
    /// Mean L1 between the after-maps: sleeping vs all awake.
    pub sleeping_l1_mm: f64,
    /// Mean L1 between the after-maps of the two all-awake runs (the floor).
    pub floor_l1_mm: f64,
    /// Sleeping / all awake, summed over the actions: volume scooped and pushed.
    pub scooped_ratio: f64,
    pub pushed_ratio: f64,
    /// All-awake seconds / sleeping seconds.
    pub speedup: f64,
}

/// Runs `action` on a fresh bed from `seed` under `particles`; returns the outcome and the
/// seconds it took.
fn timed_on_fresh_bed(
    config: &SimConfig,
    particles: &ParticleConfig,
    seed: u64,
    action: &ScoopDump,
) -> (scoopnet_world::ActionOutcome, f64) {
    let mut sim = ParticleSim::new(config.clone(), particles.clone(), seed);
    let started = Instant::now();
    let outcome = sim.step(action).expect("in bounds");
    (outcome, started.elapsed().as_secs_f64())
}

/// Reruns the front scoops with every grain awake throughout (an awake margin larger than the
/// tray), twice, the second with a 3 % shorter time step.
fn check_sleeping(
    config: &SimConfig,
    particles: &ParticleConfig,
    scoops: &[(u64, ScoopDump)],
) -> SleepingCheck {
    let awake = ParticleConfig {
        awake_margin_cm: 1000.0,
        ..particles.clone()
    };
    let awake_finer = ParticleConfig {
        dt_s: awake.dt_s * 0.97,
        ..awake.clone()
    };
    let (mut l1, mut floor) = (0.0, 0.0);
    let (mut scooped, mut scooped_awake, mut pushed, mut pushed_awake) = (0.0, 0.0, 0.0, 0.0);
    let (mut seconds, mut seconds_awake) = (0.0, 0.0);
    for (seed, action) in scoops {
        let (sleeping, t) = timed_on_fresh_bed(config, particles, *seed, action);
        let (reference, t_awake) = timed_on_fresh_bed(config, &awake, *seed, action);
        let (finer, _) = timed_on_fresh_bed(config, &awake_finer, *seed, action);
        l1 += sleeping.after.mean_abs_diff_mm(&reference.after);
        floor += finer.after.mean_abs_diff_mm(&reference.after);
        scooped += sleeping.scooped_cm3;
        scooped_awake += reference.scooped_cm3;
        pushed += sleeping.pushed_cm3;
        pushed_awake += reference.pushed_cm3;
        seconds += t;
        seconds_awake += t_awake;
    }
    let n = scoops.len().max(1) as f64;
    SleepingCheck {
        actions: scoops.len(),
        sleeping_l1_mm: l1 / n,
        floor_l1_mm: floor / n,
        scooped_ratio: scooped / scooped_awake.max(1e-9),
        pushed_ratio: pushed / pushed_awake.max(1e-9),
        speedup: seconds_awake / seconds.max(1e-9),
    }
}

fn across_the_half(rng: &mut SimRng, angle: (f64, f64), config: &SimConfig) -> ScoopDump {
    let width = config.tray.width_y_cm;
    let y = rng.range(10.0, width - 10.0);
    ScoopDump {
        start_x_cm: rng.range(3.0, 7.0),
        start_y_cm: y,
        start_angle_deg: rng.range(angle.0, angle.1),
        end_x_cm: rng.range(20.0, 26.0),
        end_y_cm: (y + rng.range(-3.0, 3.0)).clamp(0.0, width),
        end_angle_deg: rng.range(angle.0, angle.1),
        roll_deg: rng.range(0.0, 10.0),
        dump_x_cm: rng.range(42.0, 54.0),
        dump_y_cm: rng.range(12.0, width - 12.0),
    }
}

/// Measures the particle world: `trials` fresh beds per scoop kind and `actions` random ones;
/// with `sleeping_check`, also the front scoops with every grain awake ([`SleepingCheck`]:
/// three more runs of each, the slowest part).
pub fn run(
    config: &SimConfig,
    particles: &ParticleConfig,
    seed: u64,
    trials: usize,
    actions: usize,
    sleeping_check: bool,
    mut progress: impl FnMut(&str),
) -> ParticleReport {
    let mut rng = SimRng::seed_from_u64(seed);
    let bounds = ActionBounds::for_config(config);

    progress("angle of repose: pouring grains on a floor");
    let repose = repose::measure(particles, REPOSE_GRAINS, rng.next_u64());

    progress("one spoonful poured on the bare floor");
    let pour = pour::one_spoonful(config, particles, rng.next_u64());
    let heap_seed = rng.next_u64();
    let heap = pour::heap_of_spoonfuls(config, particles, heap_seed, HEAP_SPOONFULS, |k| {
        progress(&format!(
            "a heap: spoonful {k} of {HEAP_SPOONFULS} poured at one point"
        ))
    });

    progress("scoops and sweeps on fresh beds");
    let (mut scooped, mut push_scooped, mut push_moved) = (0.0, 0.0, 0.0);
    let mut fill_times = Vec::new();
    let mut bed_times = Vec::new();
    let mut timed = |sim: &mut ParticleSim, action: &ScoopDump| {
        let started = Instant::now();
        let outcome = sim.step(action).expect("in bounds");
        bed_times.push(started.elapsed().as_secs_f64() * 1e3);
        outcome
    };
    let fresh_from = |bed: u64, fill_times: &mut Vec<f64>| {
        let started = Instant::now();
        let sim = ParticleSim::new(config.clone(), particles.clone(), bed);
        fill_times.push(started.elapsed().as_secs_f64() * 1e3);
        sim
    };
    let fresh =
        |rng: &mut SimRng, fill_times: &mut Vec<f64>| fresh_from(rng.next_u64(), fill_times);
    let mut front_scoops = Vec::new();
    for _ in 0..trials {
        let bed = rng.next_u64();
        let mut sim = fresh_from(bed, &mut fill_times);
        let action = across_the_half(&mut rng, (15.0, 45.0), config);
        scooped += timed(&mut sim, &action).scooped_cm3;
        front_scoops.push((bed, action));
        let mut sim = fresh(&mut rng, &mut fill_times);
        let outcome = timed(&mut sim, &across_the_half(&mut rng, (-45.0, -5.0), config));
        push_scooped += outcome.scooped_cm3;
        push_moved += outcome.pushed_cm3;
    }

    progress("divider leak: scoops confined to the full half");
    let mut sim = fresh(&mut rng, &mut fill_times);
    let full = config.media.initial_half;
    let (x_lo, x_hi) = match full {
        Half::Left => (1.0, config.tray.divider_x_cm - 12.0),
        Half::Right => (
            config.tray.divider_x_cm + config.tray.divider_thickness_cm + 12.0,
            config.tray.length_x_cm - 1.0,
        ),
    };
    for _ in 0..trials {
        let width = config.tray.width_y_cm;
        let action = ScoopDump {
            start_x_cm: rng.range(x_lo, x_hi),
            start_y_cm: rng.range(4.0, width - 4.0),
            start_angle_deg: rng.range(-45.0, 45.0),
            end_x_cm: rng.range(x_lo, x_hi),
            end_y_cm: rng.range(4.0, width - 4.0),
            end_angle_deg: rng.range(-45.0, 45.0),
            roll_deg: rng.range(0.0, 90.0),
            dump_x_cm: rng.range(x_lo + 3.0, x_hi - 3.0),
            dump_y_cm: rng.range(8.0, width - 8.0),
        };
        timed(&mut sim, &action);
    }
    let map = sim.height_map();
    let grid = scoopnet_world::TrayGrid::new(&config.tray);
    let other = grid.columns(full.other());
    let c = grid.cell_cm;
    let divider_leak_cm3: f64 = (0..grid.ny)
        .flat_map(|j| other.clone().map(move |i| (i, j)))
        .map(|(i, j)| f64::from(map.get(i, j)) * c * c / 10.0)
        .sum();

    progress("random actions: mass, timings, perception");
    let mut sim = fresh(&mut rng, &mut fill_times);
    let bed_volume_ratio = sim.height_map().volume_cm3() / config.media.initial_volume_cm3();
    let mut action_times = Vec::new();
    for _ in 0..actions {
        let action = bounds.sample(&mut rng);
        let started = Instant::now();
        sim.step(&action).expect("sampled actions are in bounds");
        action_times.push(started.elapsed().as_secs_f64() * 1e3);
    }
    let (in_tray, spilled, in_spoon, initial) = sim.grain_balance();
    let truth = sim.height_map();
    let mut perceiver = Perceiver::new(&sim.calibration(), &sim.tray_config());
    let noisy_frames_fused = 4;
    let frames: Vec<_> = (0..noisy_frames_fused).map(|_| sim.render()).collect();
    let noisy = perceiver.perceive(&frames).expect("frames perceive");
    // Without a noise generator the renderer is exact.
    let mut clean_renderer = scoopnet_world::DepthRenderer::new(&config.camera, &config.tray);
    let clean_frame = clean_renderer.render(
        &scoopnet_world::Tray::from_height_map(&config.tray, &truth).expect("the tray's grid"),
        0,
        None,
    );
    let clean = perceiver
        .perceive(std::slice::from_ref(&clean_frame))
        .expect("a frame perceives");
    let (mut render_times, mut perceive_times) = (Vec::new(), Vec::new());
    for _ in 0..30 {
        let started = Instant::now();
        let frame = sim.render();
        render_times.push(started.elapsed().as_secs_f64() * 1e3);
        let started = Instant::now();
        std::hint::black_box(perceiver.perceive(std::slice::from_ref(&frame)).ok());
        perceive_times.push(started.elapsed().as_secs_f64() * 1e3);
    }
    let sleeping = sleeping_check.then(|| {
        progress("sleeping check: the front scoops again with every grain awake");
        check_sleeping(config, particles, &front_scoops)
    });
    let trials = trials.max(1) as f64;
    ParticleReport {
        seed,
        grains: initial,
        grain_bulk_cm3: sim.grains().volume_of(1),
        bed_volume_ratio,
        mass_error_grains: (in_tray + spilled + in_spoon) as i64 - initial as i64,
        mass_error_actions: actions,
        repose_angle_deg: repose.angle_deg,
        pour,
        heap,
        scoop_volume_cm3: scooped / trials,
        spoon_capacity_cm3: config.spoon.capacity_cm3,
        push_scooped_cm3: push_scooped / trials,
        push_moved_cm3: push_moved / trials,
        divider_leak_cm3,
        spilled_cm3: sim.spilled_cm3(),
        perception_mae_mm: PerceptionMae {
            clean: clean.mean_abs_error_mm(&truth),
            noisy: noisy.mean_abs_error_mm(&truth),
            noisy_frames_fused,
        },
        observed_fraction: clean.observed_fraction(),
        wall_corrections_per_action: sim.grains().corrections as f64 / actions.max(1) as f64,
        action_ms: median(action_times),
        bed_action_max_ms: bed_times.iter().copied().fold(0.0, f64::max),
        bed_action_ms: median(bed_times),
        fill_ms: median(fill_times),
        render_ms: median(render_times),
        perceive_ms: median(perceive_times),
        sleeping,
    }
}
