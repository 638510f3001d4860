//! Data collection (paper §6.3) on several simulated cells in parallel (the height-field
//! simulator by default; any world behind [`Cell`] with [`collect_in`]).
//!
//! Each cell works in *groups* of two episodes: the tray starts levelled (3.75 kg in one half),
//! the first episode's goal is a pile on the empty half, the second's on the other half, and
//! then the tray is reset. A goal pile sits at one of the four corners or the centre of its
//! half, drawn at random. Every episode is one MCAP file, written as `….mcap.partial` and
//! renamed when it is finished, so an interrupted run resumes at the first group that is not
//! complete, replaying it from its own seed: nothing is duplicated or lost.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use scoopnet_goals::{GoalMix, PileSpec, pile_goal, random_goal};
use scoopnet_models::Dynamics;
use scoopnet_planner::{ActionSpace, CemConfig, Scorer, plan};
use scoopnet_recording::{Recorder, RecorderOptions};
use scoopnet_world::{Cell, CellId, Goal, Half, SimConfig, SimRng, Simulator, TrayGrid};

use crate::{CellSessionError, RecordedCell, SessionOptions};

/// What a collection run does.
#[derive(Debug, Clone)]
pub struct CollectSpec {
    /// Cells run in parallel (paper: 7).
    pub cells: u32,
    /// Groups of two episodes per cell.
    pub groups_per_cell: u32,
    /// Scoop & dumps per episode (paper: 75).
    pub actions_per_episode: u32,
    pub seed: u64,
    pub out_dir: PathBuf,
    pub cem: CemConfig,
    /// The share of actions drawn uniformly at random instead of planned (0 = the paper's
    /// pure policy). Random actions show the models what the policy never tries, such as a
    /// scoop through an empty region.
    pub explore: f64,
    pub session: SessionOptions,
    pub recorder: RecorderOptions,
    /// The goals episodes work toward.
    pub goals: CollectGoals,
}

/// The goals of a collection run's episodes.
#[derive(Debug, Clone, Default, PartialEq)]
pub enum CollectGoals {
    /// The paper's: a pile at a corner or the centre of the empty half, then of the other,
    /// judged over the whole tray (module docs).
    #[default]
    PaperPiles,
    /// Goals of the kinds operators draw ([`scoopnet_goals::random_goal`]: piles, glyphs and
    /// strokes on either half or across both, each judged on its region and planned for as
    /// its holdable shape), a new one for each episode.
    Operator(GoalMix),
}

impl CollectSpec {
    pub fn total_actions(&self) -> u64 {
        u64::from(self.cells)
            * u64::from(self.groups_per_cell)
            * 2
            * u64::from(self.actions_per_episode)
    }
}

/// What a collection run did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CollectReport {
    /// Episodes recorded by this run.
    pub episodes_recorded: u32,
    /// Episodes found complete from an earlier run and kept.
    pub episodes_kept: u32,
    pub actions: u64,
    pub files: Vec<PathBuf>,
    /// Actions recorded by this run, by the sampler that proposed them (`random` for the
    /// exploration's uniform actions).
    pub proposers: std::collections::BTreeMap<String, u64>,
}

/// `out/cellN/episode-NNNN.mcap`.
pub fn episode_path(out_dir: &Path, cell: CellId, episode: u32) -> PathBuf {
    out_dir
        .join(format!("cell{cell}"))
        .join(format!("episode-{episode:04}.mcap"))
}

fn partial(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".partial");
    PathBuf::from(name)
}

/// A goal pile on `half`: at a corner or the centre, σ 6 cm, 1000 cm³.
pub fn random_pile(config: &SimConfig, half: Half, rng: &mut SimRng) -> PileSpec {
    let grid = TrayGrid::new(&config.tray);
    let (lo, hi) = grid.x_range_cm(half);
    let width = config.tray.width_y_cm;
    let margin = 10.0;
    let (x, y) = match rng.below(5) {
        0 => (lo + margin, margin),
        1 => (hi - margin, margin),
        2 => (lo + margin, width - margin),
        3 => (hi - margin, width - margin),
        _ => ((lo + hi) / 2.0, width / 2.0),
    };
    PileSpec {
        x_cm: x,
        y_cm: y,
        sigma_cm: 6.0,
        volume_cm3: 1000.0,
    }
}

fn seed_for(seed: u64, cell: CellId, group: u32) -> u64 {
    let mut rng = SimRng::seed_from_u64(seed ^ (u64::from(cell.0) << 32) ^ u64::from(group));
    rng.next_u64()
}

/// Runs every cell's groups in parallel threads, planning with CEM over a model: cell `n`
/// uses `models[(n - 1) % models.len()]`, so one copy of a net per core keeps the cores busy
/// (a net serves one batch at a time). `progress` gets the number of actions done so far
/// (kept episodes count at once).
pub fn collect(
    config: &SimConfig,
    spec: &CollectSpec,
    models: &[&dyn Dynamics],
    progress: &(dyn Fn(u64) + Sync),
) -> Result<CollectReport, CellSessionError> {
    let height_field = |seed| Box::new(Simulator::new(config.clone(), seed)) as Box<dyn Cell>;
    collect_in(config, spec, models, &height_field, progress)
}

/// Makes a fresh tray (the media levelled in its half) from a seed.
pub type MakeWorld<'a> = dyn Fn(u64) -> Box<dyn Cell> + Sync + 'a;

/// [`collect`] in another world: each group of episodes starts on `make_world(its seed)`
/// (the particle world, say).
pub fn collect_in(
    config: &SimConfig,
    spec: &CollectSpec,
    models: &[&dyn Dynamics],
    make_world: &MakeWorld<'_>,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<CollectReport, CellSessionError> {
    assert!(!models.is_empty(), "collect needs at least one model");
    let done = AtomicU64::new(0);
    let results: Vec<Result<CellResult, CellSessionError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..spec.cells as usize)
            .map_while(CellId::nth)
            .map(|cell| {
                let done = &done;
                let model = models[cell.index().expect("numbered from 1") % models.len()];
                scope.spawn(move || {
                    collect_cell(config, spec, cell, model, make_world, &|n| {
                        progress(done.fetch_add(n, Ordering::Relaxed) + n)
                    })
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a collection thread panicked"))
            .collect()
    });
    let mut report = CollectReport {
        episodes_recorded: 0,
        episodes_kept: 0,
        actions: 0,
        files: Vec::new(),
        proposers: Default::default(),
    };
    for r in results {
        let r = r?;
        for (name, n) in r.proposers {
            *report.proposers.entry(name).or_default() += n;
        }
        report.episodes_recorded += r.recorded;
        report.episodes_kept += r.kept;
        report.actions += r.actions;
        report.files.extend(r.files);
    }
    report.files.sort();
    Ok(report)
}

struct CellResult {
    recorded: u32,
    kept: u32,
    actions: u64,
    files: Vec<PathBuf>,
    proposers: std::collections::BTreeMap<String, u64>,
}

fn collect_cell(
    config: &SimConfig,
    spec: &CollectSpec,
    cell: CellId,
    model: &dyn Dynamics,
    make_world: &MakeWorld<'_>,
    progress: &dyn Fn(u64),
) -> Result<CellResult, CellSessionError> {
    let io = |path: &Path, e| {
        CellSessionError::Recording(scoopnet_recording::RecordingError::Io {
            path: path.to_owned(),
            source: e,
        })
    };
    let mut result = CellResult {
        recorded: 0,
        kept: 0,
        actions: 0,
        files: Vec::new(),
        proposers: Default::default(),
    };
    let space = ActionSpace::for_config(config);
    let bounds = space.bounds;
    let per_episode = u64::from(spec.actions_per_episode);
    for group in 0..spec.groups_per_cell {
        let episodes = [2 * group, 2 * group + 1];
        let paths = episodes.map(|e| episode_path(&spec.out_dir, cell, e));
        for p in &paths {
            let partial = partial(p);
            if partial.exists() {
                std::fs::remove_file(&partial).map_err(|e| io(&partial, e))?;
            }
        }
        if paths.iter().all(|p| p.exists()) {
            result.kept += 2;
            result.files.extend(paths);
            progress(2 * per_episode);
            continue;
        }
        // Redo the whole group from its seed (an episode alone cannot be: its start state is
        // where the previous episode left the tray).
        for p in &paths {
            if p.exists() {
                std::fs::remove_file(p).map_err(|e| io(p, e))?;
            }
        }
        let seed = seed_for(spec.seed, cell, group);
        let mut rng = SimRng::seed_from_u64(seed ^ 0x601);
        let mut simulator = Some(make_world(seed));
        let halves = [config.media.initial_half.other(), config.media.initial_half];
        for (k, (&episode, path)) in episodes.iter().zip(&paths).enumerate() {
            let goal = match &spec.goals {
                // The paper's goal: the pile alone, judged over the whole tray.
                CollectGoals::PaperPiles => Goal::whole_tray(
                    pile_goal(config, &random_pile(config, halves[k], &mut rng)),
                    &TrayGrid::new(&config.tray),
                ),
                CollectGoals::Operator(mix) => random_goal(config, mix, &mut rng)
                    .map_err(|e| CellSessionError::Goal(e.to_string()))?
                    .goal
                    .into_goal(),
            };
            let tmp = partial(path);
            let recorder = Recorder::create(&tmp, cell, &config.tray, spec.recorder.clone())?;
            let mut session = SessionOptions {
                epoch_ns: spec.session.epoch_ns + u64::from(episode) * 3_600_000_000_000,
                ..spec.session.clone()
            };
            session.realtime_fps = None;
            let mut recorded = RecordedCell::new(
                simulator
                    .take()
                    .expect("the simulator comes back after each episode"),
                recorder,
                session,
            )?;
            let mut state = recorded.start_episode(episode, &goal, false)?;
            for _ in 0..spec.actions_per_episode {
                let error_before = state.mean_abs_diff_mm(&goal.map);
                let (action, policy, score, proposer) = if rng.uniform() < spec.explore {
                    (bounds.sample(&mut rng), "random", None, None)
                } else {
                    let planned = plan(
                        &state,
                        &goal,
                        Scorer::Dynamics(model),
                        &space,
                        &spec.cem,
                        &mut rng,
                    )
                    .expect("collection CEM settings are validated up front");
                    (
                        planned.action,
                        model.name(),
                        Some(planned.score_mm),
                        Some(planned.proposer.name()),
                    )
                };
                *result
                    .proposers
                    .entry(proposer.unwrap_or("random").to_owned())
                    .or_default() += 1;
                let predicted = model.predict(&state, &[action]).remove(0).next;
                let (_, next) = recorded.act_proposed(
                    &action,
                    policy,
                    proposer,
                    Some(error_before),
                    score,
                    &[(model.name(), &predicted)],
                )?;
                state = next;
                result.actions += 1;
                progress(1);
            }
            recorded.end_episode(format!("{} actions", spec.actions_per_episode))?;
            let (sim, tmp_path) = recorded.finish()?;
            simulator = Some(sim);
            std::fs::rename(&tmp_path, path).map_err(|e| io(path, e))?;
            result.recorded += 1;
            result.files.push(path.clone());
        }
    }
    Ok(result)
}
