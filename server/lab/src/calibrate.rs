//! Calibrating the height-field simulator against the particle world (`scoopnet sim
//! calibrate`).
//!
//! 1. **Collect** transitions in the particle world: fresh beds, then actions drawn as the
//!    paper's data collection draws them (half uniformly random, half the heuristic's CEM
//!    toward a random pile), each `(before, action, after)` kept with what the grains did.
//!    One file per episode, so an interrupted collection resumes where it stopped.
//! 2. **Fit** the height-field parameters (fill, capacity, heap, shed, collection angle, bowl
//!    depth, residual layer, pour spread, stickiness, repose, avalanche jitter) by the
//!    cross-entropy method, minimising the 1-step L1 between the two worlds: from each
//!    recorded `before`, the height field runs the same action and is compared with the
//!    particle world's `after`. Every candidate sees the same random draws (common random
//!    numbers), so the fit compares parameters, not luck.
//! 3. **Report** the 1-step L1 before and after on episodes the fit never saw, beside the
//!    no-change baseline, per kind of action, and what each world carried, so that what the
//!    height field cannot represent shows as the error that calibration leaves.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use anyhow::Context as _;
use scoopnet_cells::collect::random_pile;
use scoopnet_particles::{ParticleConfig, ParticleSim};
use scoopnet_planner::{ActionSpace, CemConfig, ModelChoice};
use scoopnet_world::{
    Goal, HeightMap, Physics, ScoopDump, SimConfig, SimRng, Tray, TrayGrid, scoop_dump,
};
use serde::{Deserialize, Serialize};

/// One scoop & dump in the particle world.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Transition {
    pub episode: usize,
    pub step: usize,
    /// `random` or `heuristic`.
    pub policy: String,
    pub before: HeightMap,
    pub action: ScoopDump,
    pub after: HeightMap,
    /// In the bowl over the dump point, cm³.
    pub carried_cm3: f64,
    /// Into the catch tray during this action, cm³.
    pub spilled_cm3: f64,
    pub seconds: f64,
    /// Grains in the bed when the episode began.
    pub grains: usize,
}

/// How much to collect and how hard to fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrationSpec {
    /// Fresh particle beds.
    pub episodes: usize,
    /// Actions per bed.
    pub actions_per_episode: usize,
    /// Every this-many-th episode is held out of the fit (and scores it).
    pub hold_out_every: usize,
    /// CEM over the parameters: candidates per iteration, elites, iterations.
    pub population: usize,
    pub elites: usize,
    pub iterations: usize,
    /// Height-field runs per transition and candidate (their L1s are averaged).
    pub replicates: usize,
    pub workers: usize,
    pub seed: u64,
}

impl Default for CalibrationSpec {
    fn default() -> Self {
        Self {
            episodes: 30,
            actions_per_episode: 10,
            hold_out_every: 5,
            population: 32,
            elites: 6,
            iterations: 16,
            replicates: 2,
            workers: scoopnet_planner::cores(),
            seed: 1,
        }
    }
}

impl CalibrationSpec {
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            (1..=10_000).contains(&self.episodes),
            "episodes: 1 to 10000"
        );
        anyhow::ensure!(
            (1..=200).contains(&self.actions_per_episode),
            "actions per episode: 1 to 200"
        );
        anyhow::ensure!(self.hold_out_every >= 2, "hold_out_every: at least 2");
        anyhow::ensure!(
            (2..=1024).contains(&self.population) && (1..self.population).contains(&self.elites),
            "population: 2 to 1024, elites: 1 to population − 1"
        );
        anyhow::ensure!(
            (1..=1000).contains(&self.iterations),
            "iterations: 1 to 1000"
        );
        anyhow::ensure!((1..=16).contains(&self.replicates), "replicates: 1 to 16");
        Ok(())
    }

    fn held_out(&self, episode: usize) -> bool {
        episode % self.hold_out_every == self.hold_out_every - 1
    }
}

/// A fitted parameter: its name in the TOML config, the range searched, and its values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FittedParameter {
    pub name: String,
    pub lo: f64,
    pub hi: f64,
    pub default: f64,
    pub fitted: f64,
}

/// The 1-step L1 (mm) of one predictor on a set of transitions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Scores {
    pub no_change_mm: f64,
    pub default_mm: f64,
    pub calibrated_mm: f64,
    pub transitions: usize,
}

/// Chains of consecutive held-out actions: from a recorded `before`, each predictor runs the
/// episode's next `steps` actions on its own prediction, and is compared with the grains'
/// state after the last of them (the 5-step error of the paper's Figure 5a, between worlds).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ChainScores {
    pub steps: usize,
    /// Chains scored (every start in every held-out episode with `steps` actions after it).
    pub chains: usize,
    pub no_change_mm: f64,
    pub default_mm: f64,
    pub calibrated_mm: f64,
}

/// The chain lengths the report scores held out.
pub const CHAIN_STEPS: [usize; 3] = [1, 5, 10];

/// One kind of action on the held-out transitions: the L1s and what each world carried.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KindRow {
    pub kind: String,
    pub scores: Scores,
    pub particles_carried_cm3: f64,
    pub default_carried_cm3: f64,
    pub calibrated_carried_cm3: f64,
}

/// Everything `sim calibrate` measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationReport {
    pub spec: CalibrationSpec,
    pub particles: ParticleConfig,
    pub grains: usize,
    pub train: Scores,
    pub held_out: Scores,
    /// Held out, over chains of [`CHAIN_STEPS`] actions.
    #[serde(default)]
    pub held_out_chains: Vec<ChainScores>,
    /// Held out, by kind of action.
    pub kinds: Vec<KindRow>,
    pub parameters: Vec<FittedParameter>,
    /// The fit's objective (train L1, mm) after each CEM iteration.
    pub fit_curve_mm: Vec<f64>,
    /// The particle world's time on these transitions, summed over threads, s.
    pub particle_seconds: f64,
    /// Particle-world time per action (median), s.
    pub particle_s_per_action: f64,
    pub fit_seconds: f64,
}

type Setter = fn(&mut SimConfig, f64);
/// Whether an action is of a kind the report breaks the error down by.
type ActionKind = fn(&ScoopDump) -> bool;
type Getter = fn(&SimConfig) -> f64;

/// The parameters the fit may change, with the range it searches (inside what
/// `SimConfig::validate` accepts).
const PARAMETERS: [(&str, f64, f64, Getter, Setter); 14] = [
    (
        "media.repose_deg",
        24.0,
        40.0,
        |c| c.media.repose_deg,
        |c, v| c.media.repose_deg = v,
    ),
    (
        "media.residual_layer_mm",
        0.0,
        20.0,
        |c| c.media.residual_layer_mm,
        |c, v| c.media.residual_layer_mm = v,
    ),
    (
        "media.fill_mean",
        0.3,
        1.0,
        |c| c.media.fill_mean,
        |c, v| c.media.fill_mean = v,
    ),
    (
        "media.fill_sigma",
        0.0,
        0.3,
        |c| c.media.fill_sigma,
        |c, v| c.media.fill_sigma = v,
    ),
    (
        "media.interlock_mm",
        0.0,
        8.0,
        |c| c.media.interlock_mm,
        |c, v| c.media.interlock_mm = v,
    ),
    (
        "media.pour_spread_cm",
        0.0,
        4.0,
        |c| c.media.pour_spread_cm,
        |c, v| c.media.pour_spread_cm = v,
    ),
    (
        "media.avalanche_jitter",
        0.0,
        0.9,
        |c| c.media.avalanche_jitter,
        |c, v| c.media.avalanche_jitter = v,
    ),
    (
        "spoon.capacity_cm3",
        20.0,
        120.0,
        |c| c.spoon.capacity_cm3,
        |c, v| c.spoon.capacity_cm3 = v,
    ),
    (
        "spoon.bowl_depth_cm",
        1.0,
        6.0,
        |c| c.spoon.bowl_depth_cm,
        |c, v| c.spoon.bowl_depth_cm = v,
    ),
    (
        "spoon.heap_fraction",
        0.0,
        1.0,
        |c| c.spoon.heap_fraction,
        |c, v| c.spoon.heap_fraction = v,
    ),
    (
        "spoon.full_collection_deg",
        5.0,
        60.0,
        |c| c.spoon.full_collection_deg,
        |c, v| c.spoon.full_collection_deg = v,
    ),
    (
        "spoon.shed_per_cm",
        0.0,
        0.3,
        |c| c.spoon.shed_per_cm,
        |c, v| c.spoon.shed_per_cm = v,
    ),
    (
        "spoon.back_fill_fraction",
        0.0,
        1.0,
        |c| c.spoon.back_fill_fraction,
        |c, v| c.spoon.back_fill_fraction = v,
    ),
    (
        "spoon.sticky_fraction",
        0.0,
        0.1,
        |c| c.spoon.sticky_fraction,
        |c, v| c.spoon.sticky_fraction = v,
    ),
];

/// `base` with the parameters at `unit` (each in [0, 1] over its range).
fn config_at(base: &SimConfig, unit: &[f64]) -> SimConfig {
    let mut config = base.clone();
    for (&(_, lo, hi, _, set), &u) in PARAMETERS.iter().zip(unit) {
        set(&mut config, lo + (hi - lo) * u.clamp(0.0, 1.0));
    }
    config
}

fn unit_of(config: &SimConfig) -> Vec<f64> {
    PARAMETERS
        .iter()
        .map(|&(_, lo, hi, get, _)| ((get(config) - lo) / (hi - lo)).clamp(0.0, 1.0))
        .collect()
}

/// The folder an episode's transitions are kept in.
fn episode_path(dir: &Path, episode: usize) -> PathBuf {
    dir.join(format!("episode-{episode:04}.json"))
}

/// Runs one particle episode: a fresh bed, then `spec.actions_per_episode` actions.
fn collect_episode(
    config: &SimConfig,
    particles: &ParticleConfig,
    spec: &CalibrationSpec,
    episode: usize,
    tick: &dyn Fn(),
) -> anyhow::Result<Vec<Transition>> {
    let seed = spec
        .seed
        .wrapping_mul(1_000_003)
        .wrapping_add(episode as u64);
    let mut rng = SimRng::seed_from_u64(seed ^ 0xca1b);
    let mut world = ParticleSim::new(config.clone(), particles.clone(), seed);
    let space = ActionSpace::for_config(config);
    let bounds = space.bounds;
    let heuristic = ModelChoice::Heuristic.load(config, seed, None)?;
    // The collection's policy (uniform proposals toward the pile alone, judged over the
    // tray), so that the calibration data stays what it was.
    let cem = CemConfig {
        candidates: 64,
        elites: 8,
        ..CemConfig::paper()
    };
    let goal = Goal::whole_tray(
        scoopnet_goals::pile_goal(
            config,
            &random_pile(config, config.media.initial_half.other(), &mut rng),
        ),
        &TrayGrid::new(&config.tray),
    );
    let grains = world.grain_balance().3;
    let mut out = Vec::with_capacity(spec.actions_per_episode);
    for step in 0..spec.actions_per_episode {
        let before = world.height_map();
        let (action, policy) = if rng.uniform() < 0.5 {
            (bounds.sample(&mut rng), "random")
        } else {
            let action = heuristic.next_action(&before, &goal, &space, &cem, &mut rng)?;
            (action, "heuristic")
        };
        let started = Instant::now();
        let outcome = world.step(&action)?;
        out.push(Transition {
            episode,
            step,
            policy: policy.into(),
            before,
            action,
            after: outcome.after,
            carried_cm3: outcome.scooped_cm3,
            spilled_cm3: outcome.spilled_cm3,
            seconds: started.elapsed().as_secs_f64(),
            grains,
        });
        tick();
    }
    Ok(out)
}

/// Collects the particle transitions into `dir` (one JSON file per episode; episodes already
/// there are read back, not run again). `progress(actions done, actions in all)`.
pub fn collect(
    config: &SimConfig,
    particles: &ParticleConfig,
    spec: &CalibrationSpec,
    dir: &Path,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> anyhow::Result<Vec<Transition>> {
    spec.validate()?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let total = spec.episodes * spec.actions_per_episode;
    let mut episodes: Vec<Option<Vec<Transition>>> = vec![None; spec.episodes];
    for (e, slot) in episodes.iter_mut().enumerate() {
        let path = episode_path(dir, e);
        let Ok(text) = std::fs::read_to_string(&path) else {
            continue;
        };
        match serde_json::from_str::<Vec<Transition>>(&text) {
            Ok(t) if t.len() == spec.actions_per_episode => *slot = Some(t),
            Ok(_) => tracing::warn!(path = %path.display(), "another length; collecting it again"),
            Err(e) => {
                tracing::warn!(path = %path.display(), "unreadable ({e}); collecting it again")
            }
        }
    }
    let todo: Vec<usize> = (0..spec.episodes)
        .filter(|&e| episodes[e].is_none())
        .collect();
    let done = AtomicUsize::new((spec.episodes - todo.len()) * spec.actions_per_episode);
    progress(done.load(Ordering::Relaxed), total);
    let next = AtomicUsize::new(0);
    let results = Mutex::new(Vec::new());
    let first_error = Mutex::new(None);
    std::thread::scope(|scope| {
        for _ in 0..spec.workers.clamp(1, todo.len().max(1)) {
            scope.spawn(|| {
                while let Some(&e) = todo.get(next.fetch_add(1, Ordering::Relaxed)) {
                    if first_error.lock().expect("lock").is_some() {
                        break;
                    }
                    let tick = || progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
                    let result = collect_episode(config, particles, spec, e, &tick).and_then(|t| {
                        let json = serde_json::to_vec(&t)?;
                        scoopnet_world::files::write_atomic(
                            &episode_path(dir, e),
                            &json,
                            scoopnet_world::files::Access::Default,
                        )?;
                        Ok(t)
                    });
                    match result {
                        Ok(t) => results.lock().expect("lock").push((e, t)),
                        Err(err) => {
                            first_error
                                .lock()
                                .expect("lock")
                                .get_or_insert(err.context(format!("episode {e}")));
                        }
                    }
                }
            });
        }
    });
    if let Some(e) = first_error.into_inner().expect("lock") {
        return Err(e);
    }
    for (e, t) in results.into_inner().expect("lock") {
        episodes[e] = Some(t);
    }
    Ok(episodes.into_iter().flatten().flatten().collect())
}

/// The height field's prediction of one transition under `config`, replicate `r`: the after
/// state and what it carried.
fn predict(config: &SimConfig, t: &Transition, r: usize, seed: u64) -> Option<(HeightMap, f64)> {
    let seed = seed ^ ((t.episode as u64) << 32) ^ ((t.step as u64) << 8) ^ r as u64;
    run_actions(config, &t.before, &[t], seed)
}

/// The height field under `config` from `before` through the actions of `chain` in turn, on
/// one random stream seeded by `seed`: the state after the last and what it carried.
fn run_actions(
    config: &SimConfig,
    before: &HeightMap,
    chain: &[&Transition],
    seed: u64,
) -> Option<(HeightMap, f64)> {
    let mut tray = Tray::from_height_map(&config.tray, before)?;
    let physics = Physics::new(config, &tray);
    let mut rng = SimRng::seed_from_u64(seed);
    let mut last = (before.clone(), 0.0);
    for t in chain {
        let outcome = scoop_dump(&mut tray, &t.action, &physics, &mut rng);
        last = (outcome.after, outcome.scooped_cm3);
    }
    Some(last)
}

/// The held-out episodes' chains of `steps` consecutive transitions (each in step order).
fn chains<'a>(held: &[&'a Transition], steps: usize) -> Vec<Vec<&'a Transition>> {
    let mut by_episode: std::collections::BTreeMap<usize, Vec<&Transition>> = Default::default();
    for &t in held {
        by_episode.entry(t.episode).or_default().push(t);
    }
    let mut out = Vec::new();
    for mut episode in by_episode.into_values() {
        episode.sort_by_key(|t| t.step);
        for window in episode.windows(steps) {
            // Only unbroken runs of steps: the same bed, one action after another.
            if window.windows(2).all(|w| w[1].step == w[0].step + 1) {
                out.push(window.to_vec());
            }
        }
    }
    out
}

/// Mean L1 (mm) after each chain of `config`'s height field, run from the chain's first
/// `before` through its actions on its own predictions, averaged over `replicates` runs.
fn score_chains(
    config: &SimConfig,
    chains: &[Vec<&Transition>],
    replicates: usize,
    seed: u64,
) -> f64 {
    let (mut l1, mut n) = (0.0, 0usize);
    for chain in chains {
        let (first, last) = (chain[0], chain[chain.len() - 1]);
        for r in 0..replicates {
            let seed = seed
                ^ ((first.episode as u64) << 32)
                ^ ((first.step as u64) << 8)
                ^ ((chain.len() as u64) << 20)
                ^ r as u64;
            if let Some((after, _)) = run_actions(config, &first.before, chain, seed) {
                l1 += after.mean_abs_diff_mm(&last.after);
                n += 1;
            }
        }
    }
    l1 / n.max(1) as f64
}

/// Mean 1-step L1 (mm) and mean carried volume of the height field under `config` over
/// `transitions`, each averaged over `replicates` runs.
fn score(
    config: &SimConfig,
    transitions: &[&Transition],
    replicates: usize,
    seed: u64,
) -> (f64, f64) {
    let (mut l1, mut carried, mut n) = (0.0, 0.0, 0usize);
    for t in transitions {
        for r in 0..replicates {
            if let Some((after, c)) = predict(config, t, r, seed) {
                l1 += after.mean_abs_diff_mm(&t.after);
                carried += c;
                n += 1;
            }
        }
    }
    let n = n.max(1) as f64;
    (l1 / n, carried / n)
}

fn no_change(transitions: &[&Transition]) -> f64 {
    let n = transitions.len().max(1) as f64;
    transitions
        .iter()
        .map(|t| t.before.mean_abs_diff_mm(&t.after))
        .sum::<f64>()
        / n
}

/// Scores many configurations at once on `workers` threads.
fn score_all(
    configs: &[SimConfig],
    transitions: &[&Transition],
    spec: &CalibrationSpec,
) -> Vec<f64> {
    let next = AtomicUsize::new(0);
    let out = Mutex::new(vec![f64::INFINITY; configs.len()]);
    std::thread::scope(|scope| {
        for _ in 0..spec.workers.clamp(1, configs.len().max(1)) {
            scope.spawn(|| {
                loop {
                    let k = next.fetch_add(1, Ordering::Relaxed);
                    if k >= configs.len() {
                        break;
                    }
                    let l1 = if configs[k].validate().is_ok() {
                        score(&configs[k], transitions, spec.replicates, spec.seed).0
                    } else {
                        f64::INFINITY
                    };
                    out.lock().expect("lock")[k] = l1;
                }
            });
        }
    });
    out.into_inner().expect("lock")
}

/// Fits the height-field parameters to `transitions` (the held-out episodes excluded) and
/// reports the worlds' 1-step L1 before and after. Returns the calibrated configuration.
/// `progress(iterations done, iterations)`.
pub fn fit(
    base: &SimConfig,
    particles: &ParticleConfig,
    transitions: &[Transition],
    spec: &CalibrationSpec,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> anyhow::Result<(SimConfig, CalibrationReport)> {
    spec.validate()?;
    let started = Instant::now();
    let (held, train): (Vec<&Transition>, Vec<&Transition>) =
        transitions.iter().partition(|t| spec.held_out(t.episode));
    anyhow::ensure!(
        !train.is_empty() && !held.is_empty(),
        "the fit needs transitions both to fit and to hold out ({} and {}): collect more episodes",
        train.len(),
        held.len()
    );
    // CEM over the unit cube, from the defaults.
    let d = PARAMETERS.len();
    let mut rng = SimRng::seed_from_u64(spec.seed ^ 0xf17);
    let mut mean = unit_of(base);
    let mut std = vec![0.3; d];
    let default_score = score(base, &train, spec.replicates, spec.seed).0;
    let (mut best, mut best_score) = (mean.clone(), default_score);
    let mut curve = Vec::with_capacity(spec.iterations);
    for iteration in 0..spec.iterations {
        let candidates: Vec<Vec<f64>> = (0..spec.population)
            .map(|k| {
                if k == 0 {
                    return best.clone();
                }
                (0..d)
                    .map(|i| (mean[i] + std[i] * rng.normal()).clamp(0.0, 1.0))
                    .collect()
            })
            .collect();
        let configs: Vec<SimConfig> = candidates.iter().map(|u| config_at(base, u)).collect();
        let scores = score_all(&configs, &train, spec);
        let mut order: Vec<usize> = (0..candidates.len()).collect();
        order.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
        if scores[order[0]] < best_score {
            best_score = scores[order[0]];
            best = candidates[order[0]].clone();
        }
        let elites = &order[..spec.elites];
        for i in 0..d {
            let m = elites.iter().map(|&k| candidates[k][i]).sum::<f64>() / elites.len() as f64;
            let v = elites
                .iter()
                .map(|&k| (candidates[k][i] - m).powi(2))
                .sum::<f64>()
                / elites.len() as f64;
            mean[i] = m;
            std[i] = v.sqrt().max(0.02);
        }
        curve.push(best_score);
        progress(iteration + 1, spec.iterations);
    }
    let calibrated = config_at(base, &best);
    calibrated
        .validate()
        .context("the calibrated configuration")?;
    let scores = |set: &[&Transition]| Scores {
        no_change_mm: no_change(set),
        default_mm: score(base, set, spec.replicates, spec.seed).0,
        calibrated_mm: score(&calibrated, set, spec.replicates, spec.seed).0,
        transitions: set.len(),
    };
    let held_out_chains = CHAIN_STEPS
        .iter()
        .filter_map(|&steps| {
            let set = chains(&held, steps);
            (!set.is_empty()).then(|| ChainScores {
                steps,
                chains: set.len(),
                no_change_mm: set
                    .iter()
                    .map(|c| c[0].before.mean_abs_diff_mm(&c[c.len() - 1].after))
                    .sum::<f64>()
                    / set.len() as f64,
                default_mm: score_chains(base, &set, spec.replicates, spec.seed),
                calibrated_mm: score_chains(&calibrated, &set, spec.replicates, spec.seed),
            })
        })
        .collect();
    let kinds: [(&str, ActionKind); 4] = [
        ("all held out", |_| true),
        ("open face leading (both angles > 0)", |a| {
            a.start_angle_deg > 0.0 && a.end_angle_deg > 0.0
        }),
        ("back first (both angles < 0)", |a| {
            a.start_angle_deg < 0.0 && a.end_angle_deg < 0.0
        }),
        ("angle changes sign", |a| {
            a.start_angle_deg * a.end_angle_deg <= 0.0
        }),
    ];
    let kinds = kinds
        .into_iter()
        .filter_map(|(kind, is)| {
            let set: Vec<&Transition> = held.iter().copied().filter(|t| is(&t.action)).collect();
            (!set.is_empty()).then(|| {
                let (default_mm, default_carried_cm3) =
                    score(base, &set, spec.replicates, spec.seed);
                let (calibrated_mm, calibrated_carried_cm3) =
                    score(&calibrated, &set, spec.replicates, spec.seed);
                KindRow {
                    kind: kind.into(),
                    scores: Scores {
                        no_change_mm: no_change(&set),
                        default_mm,
                        calibrated_mm,
                        transitions: set.len(),
                    },
                    particles_carried_cm3: set.iter().map(|t| t.carried_cm3).sum::<f64>()
                        / set.len() as f64,
                    default_carried_cm3,
                    calibrated_carried_cm3,
                }
            })
        })
        .collect();
    let mut seconds: Vec<f64> = transitions.iter().map(|t| t.seconds).collect();
    seconds.sort_by(f64::total_cmp);
    let report = CalibrationReport {
        spec: spec.clone(),
        particles: particles.clone(),
        grains: transitions.first().map_or(0, |t| t.grains),
        train: scores(&train),
        held_out: scores(&held),
        held_out_chains,
        kinds,
        parameters: PARAMETERS
            .iter()
            .map(|&(name, lo, hi, get, _)| FittedParameter {
                name: name.into(),
                lo,
                hi,
                default: get(base),
                fitted: get(&calibrated),
            })
            .collect(),
        fit_curve_mm: curve,
        particle_seconds: seconds.iter().sum(),
        particle_s_per_action: seconds.get(seconds.len() / 2).copied().unwrap_or(f64::NAN),
        fit_seconds: started.elapsed().as_secs_f64(),
    };
    Ok((calibrated, report))
}

/// `calibration.md`: the tables.
pub fn report_md(report: &CalibrationReport) -> String {
    use std::fmt::Write as _;
    let mut md = String::from("# Height field calibrated against the particle world\n\n");
    let s = &report.spec;
    let _ = writeln!(
        md,
        "{} particle episodes × {} actions ({} grains; median {:.1} s per action), one episode in {} \
         held out of the fit. CEM over {} parameters: {} candidates, {} elites, {} iterations, {} \
         height-field runs per transition; seed {}.\n",
        s.episodes,
        s.actions_per_episode,
        report.grains,
        report.particle_s_per_action,
        s.hold_out_every,
        report.parameters.len(),
        s.population,
        s.elites,
        s.iterations,
        s.replicates,
        s.seed
    );
    md.push_str("## 1-step L1 between the worlds (mm)\n\n| transitions | n | no change | height field, default | height field, calibrated |\n| --- | --- | --- | --- | --- |\n");
    for (name, sc) in [("fitted on", &report.train), ("held out", &report.held_out)] {
        let _ = writeln!(
            md,
            "| {name} | {} | {:.3} | {:.3} | {:.3} |",
            sc.transitions, sc.no_change_mm, sc.default_mm, sc.calibrated_mm
        );
    }
    md.push_str("\n## Held out, over chains of actions (mm)\n\nEach predictor runs the episode's next actions on its own prediction from a recorded state, and is compared with the grains after the last of them.\n\n| actions | chains | no change | height field, default | height field, calibrated |\n| --- | --- | --- | --- | --- |\n");
    for c in &report.held_out_chains {
        let _ = writeln!(
            md,
            "| {} | {} | {:.3} | {:.3} | {:.3} |",
            c.steps, c.chains, c.no_change_mm, c.default_mm, c.calibrated_mm
        );
    }
    md.push_str("\n## Held out, by kind of action\n\n| kind | n | no change | default | calibrated | carried: particles | default | calibrated (cm³) |\n| --- | --- | --- | --- | --- | --- | --- | --- |\n");
    for k in &report.kinds {
        let _ = writeln!(
            md,
            "| {} | {} | {:.3} | {:.3} | {:.3} | {:.1} | {:.1} | {:.1} |",
            k.kind,
            k.scores.transitions,
            k.scores.no_change_mm,
            k.scores.default_mm,
            k.scores.calibrated_mm,
            k.particles_carried_cm3,
            k.default_carried_cm3,
            k.calibrated_carried_cm3
        );
    }
    md.push_str("\n## Parameters\n\n| parameter | searched | default | fitted |\n| --- | --- | --- | --- |\n");
    for p in &report.parameters {
        let _ = writeln!(
            md,
            "| `{}` | {} – {} | {:.3} | {:.3} |",
            p.name, p.lo, p.hi, p.default, p.fitted
        );
    }
    let _ = writeln!(
        md,
        "\nParticle world {:.0} s (summed over threads), fit {:.0} s. The examples (`example-*.png`) show, for held-out \
         transitions: the state before, the particle world after, the default height field after, \
         the calibrated height field after, on one colour scale.",
        report.particle_seconds, report.fit_seconds
    );
    md
}

/// Writes `calibrated.toml`, `calibration.json`, `calibration.md` and a few example strips
/// into `out`.
pub fn write_all(
    base: &SimConfig,
    calibrated: &SimConfig,
    report: &CalibrationReport,
    transitions: &[Transition],
    out: &Path,
) -> anyhow::Result<()> {
    let header = "# The height-field simulator calibrated against the particle world \
                  (`scoopnet sim calibrate`; see calibration.md).\n";
    std::fs::write(
        out.join("calibrated.toml"),
        format!("{header}{}", calibrated.to_toml()),
    )?;
    std::fs::write(
        out.join("calibration.json"),
        serde_json::to_string_pretty(report)?,
    )?;
    std::fs::write(out.join("calibration.md"), report_md(report))?;
    let max_mm = (base.tray.divider_height_cm * 10.0) as f32;
    let held: Vec<&Transition> = transitions
        .iter()
        .filter(|t| report.spec.held_out(t.episode))
        .collect();
    for (k, t) in held
        .iter()
        .step_by((held.len() / 4).max(1))
        .take(4)
        .enumerate()
    {
        let (Some((default, _)), Some((fitted, _))) = (
            predict(base, t, 0, report.spec.seed),
            predict(calibrated, t, 0, report.spec.seed),
        ) else {
            continue;
        };
        let panels = [
            ("before".to_owned(), &t.before),
            ("particles".to_owned(), &t.after),
            ("default".to_owned(), &default),
            ("calibrated".to_owned(), &fitted),
        ];
        crate::images::save_strip(&panels, max_mm, 4, &out.join(format!("example-{k}.png")))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Transitions of a height-field world with other parameters stand in for the particle
    /// world: the fit must come closer to them than the defaults, on episodes it never saw.
    #[test]
    fn the_fit_recovers_a_world_with_other_parameters() {
        let base = SimConfig::default();
        let mut other = base.clone();
        other.media.residual_layer_mm = 5.0;
        other.spoon.capacity_cm3 = 110.0;
        other.media.pour_spread_cm = 3.0;
        let bounds = scoopnet_world::ActionBounds::for_config(&base);
        let mut transitions = Vec::new();
        for episode in 0..6 {
            let mut sim = scoopnet_world::Simulator::new(other.clone(), episode as u64);
            let mut rng = SimRng::seed_from_u64(episode as u64 + 100);
            for step in 0..8 {
                let before = sim.height_map();
                let mut action = bounds.sample(&mut rng);
                // Scoops that meet the media, open face leading.
                action.start_x_cm = rng.range(2.0, 20.0);
                action.start_angle_deg = rng.range(10.0, 40.0);
                action.end_angle_deg = rng.range(10.0, 40.0);
                let outcome = sim.step(&action).unwrap();
                transitions.push(Transition {
                    episode,
                    step,
                    policy: "random".into(),
                    before,
                    action,
                    after: outcome.after,
                    carried_cm3: outcome.scooped_cm3,
                    spilled_cm3: outcome.spilled_cm3,
                    seconds: 0.0,
                    grains: 0,
                });
            }
        }
        let spec = CalibrationSpec {
            episodes: 6,
            actions_per_episode: 8,
            hold_out_every: 3,
            population: 16,
            elites: 4,
            iterations: 10,
            replicates: 1,
            workers: 2,
            seed: 3,
        };
        let progress = |_, _| {};
        let run_fit = || {
            fit(
                &base,
                &ParticleConfig::default(),
                &transitions,
                &spec,
                &progress,
            )
            .unwrap()
        };
        let (calibrated, report) = run_fit();
        calibrated.validate().unwrap();
        let held = report.held_out;
        assert_eq!(held.transitions, 16);
        // The other world's own parameters, with other random draws: as close as any fit
        // can come. The fit must close at least half of the way from the defaults to it.
        let held_set: Vec<&Transition> = transitions
            .iter()
            .filter(|t| spec.held_out(t.episode))
            .collect();
        let truth = score(&other, &held_set, 2, spec.seed + 1).0;
        assert!(
            held.default_mm - held.calibrated_mm >= 0.5 * (held.default_mm - truth),
            "held out: default {} mm, calibrated {} mm, the true parameters {truth} mm",
            held.default_mm,
            held.calibrated_mm
        );
        assert!(held.default_mm < held.no_change_mm);
        // Chains of 1 and 5 actions in the two held-out episodes (8 actions each); none of 10.
        let chain_counts: Vec<(usize, usize)> = report
            .held_out_chains
            .iter()
            .map(|c| (c.steps, c.chains))
            .collect();
        assert_eq!(chain_counts, [(1, 16), (5, 8)]);
        let five = report.held_out_chains[1];
        assert!(
            five.calibrated_mm < five.default_mm && five.default_mm > held.default_mm,
            "5 actions: the error grows and the fit still helps: {five:?}"
        );
        assert!(report.fit_curve_mm.windows(2).all(|w| w[1] <= w[0]));
        let capacity = report
            .parameters
            .iter()
            .find(|p| p.name == "spoon.capacity_cm3")
            .unwrap();
        assert!(
            capacity.fitted > capacity.default,
            "the bigger bowl is found: {}",
            capacity.fitted
        );
        // Same inputs, same fit.
        let (again, _) = run_fit();
        assert_eq!(again, calibrated);
    }
}
