//! The cell runtime: each cell runs on its own OS thread, which streams the camera at its frame
//! rate (depth frame → perception → height-map), records everything, and carries out what
//! operators ask for. Planning runs on a second thread per cell, so the camera never waits for
//! CEM; concurrent CEM requests from several cells meet in the models' shared batches
//! ([`scoopnet_models::BatchedDynamics`]).
//!
//! ```text
//!   CellHandle ──commands──► worker (cell thread) ──(job)──► planner thread
//!                              │   ▲                            │
//!                              │   └────────(plan)──────────────┘
//!                              ├──► live:     watch<LiveFrame>     (30 Hz)
//!                              ├──► snapshot: watch<CellSnapshot>  (on every change)
//!                              └──► RunBook:  the runs it carries out
//! ```
//!
//! | module | what |
//! | --- | --- |
//! | [`handle`] | [`CellHandle`]: spawning a cell, asking it things, its publications |
//! | `command` | the commands a cell's thread takes, with their answers' channels |
//! | `context` | what the cell thread works with and publishes |
//! | `supervisor` | owns the cell thread: a panic or error marks the cell `error`, writes the error into its recording and finishes the file; a restart opens the source again into a new recording |
//! | `worker` | the cell thread's loop while the cell is up: commands, camera ticks, runs |
//! | `planner` | the planner thread: CEM jobs from the worker, answered with candidates |
//!
//! Publication is latest-value (`tokio::sync::watch`): a slow reader skips values, and the
//! cell never waits for a reader.

mod command;
mod context;
mod handle;
mod planner;
mod supervisor;
mod worker;

pub use handle::CellHandle;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use scoopnet_planner::{CemConfig, CemError, ModelRegistry};
use scoopnet_recording::{Pacing, RecorderOptions, ReplayCell};
use scoopnet_world::clock::{Clock, SystemClock};
use scoopnet_world::{Cell, CellId, DepthFrame, Goal, HeightMap, ScoopDump, SimConfig, Simulator};
use serde::Serialize;

use crate::disk::RecordingsDisk;
use crate::link::{CellLink, LocalLink};
use crate::runs::{RunBook, RunError, RunRecord};
use crate::session::{RecordedCell, SessionOptions};
use crate::status::{CellStatus, TransitionError};

/// Opens a cell driver: what [`CellSource::Driver`] calls on every (re)start.
pub type OpenCell = Arc<dyn Fn() -> Result<Box<dyn Cell>, String> + Send + Sync>;

/// Opens the link to a cell that perceives and records elsewhere: what
/// [`CellSource::Remote`] calls on every (re)start.
pub type OpenLink = Arc<dyn Fn() -> Result<Box<dyn CellLink>, String> + Send + Sync>;

/// Where a cell's frames and actions come from.
#[derive(Clone)]
pub enum CellSource {
    /// A simulated tray and camera.
    Simulated { config: Box<SimConfig>, seed: u64 },
    /// A recording, played back in a loop at the runtime's frame rate. It can be previewed but
    /// not acted on.
    Replay { path: PathBuf, cell: Option<CellId> },
    /// Any other [`Cell`]: a hardware driver, or a scripted cell in tests. `config` describes
    /// its tray (goals and action bounds are checked against it).
    Driver {
        label: String,
        config: Box<SimConfig>,
        open: OpenCell,
    },
    /// A cell agent on another machine (`scoopnet cell`): it perceives and records where its
    /// camera is, and the link carries state estimates, events and actions. `config`
    /// describes its tray.
    Remote {
        label: String,
        config: Box<SimConfig>,
        open: OpenLink,
    },
}

impl std::fmt::Debug for CellSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.label())
    }
}

impl CellSource {
    fn open(&self) -> Result<(Box<dyn Cell>, SimConfig), String> {
        match self {
            CellSource::Simulated { config, seed } => Ok((
                Box::new(Simulator::new((**config).clone(), *seed)),
                (**config).clone(),
            )),
            CellSource::Replay { path, cell } => {
                let replay = ReplayCell::open(path, *cell, Pacing::AsFastAsPossible)
                    .map_err(|e| e.to_string())?;
                let config = SimConfig {
                    tray: replay.tray_config(),
                    ..SimConfig::default()
                };
                Ok((Box::new(replay), config))
            }
            CellSource::Driver { config, open, .. } => Ok((open()?, (**config).clone())),
            CellSource::Remote { label, .. } => {
                Err(format!("{label} is a link, not a cell in this process"))
            }
        }
    }

    /// The link the cell runtime drives: a remote cell's, or a cell in this process with
    /// perception and a recorder on the shared disk.
    fn open_link(
        &self,
        ctx: &context::CellContext,
        restart: u32,
    ) -> Result<(Box<dyn CellLink>, SimConfig), String> {
        if let CellSource::Remote { config, open, .. } = self {
            return Ok((open()?, (**config).clone()));
        }
        let (cell, config) = self.open()?;
        let clock = ctx.options.clock.clone();
        let session = SessionOptions {
            frames_per_estimate: ctx.options.frames_per_estimate,
            live_frames_per_action: 0,
            epoch_ns: clock.unix_us() * 1000,
            realtime_fps: None,
        };
        let link = LocalLink::new(
            RecordedCell::without_recording(cell, session),
            ctx.cell,
            ctx.shared.disk.clone(),
            ctx.options.recorder.clone(),
            restart,
            clock,
        );
        let link = match self {
            CellSource::Replay { .. } => {
                let source = self.clone();
                link.looping(Box::new(move || source.open().map(|(cell, _)| cell)))
            }
            _ => link,
        };
        Ok((Box::new(link), config))
    }

    /// Whether actions can be executed (a replay can only show what was recorded).
    pub fn can_act(&self) -> bool {
        !matches!(self, CellSource::Replay { .. })
    }

    /// The simulator settings of the cell's tray, where the source knows them (a replay's
    /// tray comes from its file).
    pub fn sim_config(&self) -> Option<&SimConfig> {
        match self {
            CellSource::Simulated { config, .. }
            | CellSource::Driver { config, .. }
            | CellSource::Remote { config, .. } => Some(config),
            CellSource::Replay { .. } => None,
        }
    }

    /// What the UI and the log call it.
    pub fn label(&self) -> String {
        match self {
            CellSource::Simulated { seed, .. } => format!("simulator (seed {seed})"),
            CellSource::Replay { path, .. } => format!("replay of {}", path.display()),
            CellSource::Driver { label, .. } | CellSource::Remote { label, .. } => label.clone(),
        }
    }
}

/// How the runtime runs its cells.
#[derive(Clone)]
pub struct RuntimeOptions {
    /// Camera frames per second. Default 30.
    pub fps: f64,
    /// The live depth preview is subsampled to at most this width. Default 160.
    pub depth_preview_width: usize,
    pub recorder: RecorderOptions,
    /// Depth frames fused into each state estimate. Default 3.
    pub frames_per_estimate: usize,
    /// The snapshot's live error is refreshed at most this often. Default 500 ms.
    pub error_refresh: Duration,
    /// Where the cell reads the time: the system clock, or a manual one in tests.
    pub clock: Arc<dyn Clock>,
}

impl std::fmt::Debug for RuntimeOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RuntimeOptions")
            .field("fps", &self.fps)
            .field("depth_preview_width", &self.depth_preview_width)
            .field("recorder", &self.recorder)
            .field("frames_per_estimate", &self.frames_per_estimate)
            .field("error_refresh", &self.error_refresh)
            .finish_non_exhaustive()
    }
}

impl Default for RuntimeOptions {
    fn default() -> Self {
        Self {
            fps: 30.0,
            depth_preview_width: 160,
            recorder: RecorderOptions::default(),
            frames_per_estimate: 3,
            error_refresh: Duration::from_millis(500),
            clock: Arc::new(SystemClock),
        }
    }
}

/// What every cell of a runtime shares: the models, the run book and the recordings' disk.
#[derive(Clone)]
pub struct Shared {
    pub models: Arc<ModelRegistry>,
    pub runs: Arc<RunBook>,
    /// Where each cell's MCAP files go (`cellN-<unix s>-<restart>.mcap`), and their budget.
    pub disk: Arc<RecordingsDisk>,
    /// Where each cell keeps its goal across server restarts (`cellN-goal.json`, a JSON
    /// goal grid written atomically on every new goal); `None`: goals live in memory only.
    pub goals_dir: Option<std::path::PathBuf>,
}

/// One camera frame as the live stream carries it.
#[derive(Debug, Clone)]
pub struct LiveFrame {
    /// Frames since the cell (re)started, from 1.
    pub seq: u64,
    /// Wall-clock capture time, µs since the Unix epoch.
    pub captured_unix_us: u64,
    /// What perception makes of this one frame.
    pub height_map: HeightMap,
    /// The depth image subsampled to at most [`RuntimeOptions::depth_preview_width`].
    pub depth: DepthPreview,
}

/// A subsampled depth image, mm (0 = no return).
#[derive(Debug, Clone, PartialEq)]
pub struct DepthPreview {
    pub width: usize,
    pub height: usize,
    pub mm: Vec<u16>,
}

impl DepthPreview {
    /// Every `stride`-th pixel of every `stride`-th row, stride chosen so the width ≤ `max_width`.
    pub fn of(frame: &DepthFrame, max_width: usize) -> Self {
        let (w, h) = (frame.width_px as usize, frame.height_px as usize);
        let stride = w.div_ceil(max_width.max(1)).max(1);
        let (width, height) = (w.div_ceil(stride), h.div_ceil(stride));
        let mut mm = Vec::with_capacity(width * height);
        for v in (0..h).step_by(stride) {
            let row = &frame.depth_mm[v * w..(v + 1) * w];
            mm.extend(row.iter().step_by(stride));
        }
        Self { width, height, mm }
    }
}

/// The result of one action on a cell.
#[derive(Debug, Clone, Serialize)]
pub struct ActionSummary {
    pub index: u64,
    pub action: ScoopDump,
    /// The model that chose it (or `operator` for a hand-picked action).
    pub model: String,
    /// The error with spill before and after the action, mm (with a goal).
    pub error_before_mm: Option<f64>,
    pub error_after_mm: Option<f64>,
    /// What the choosing model predicted the error with spill would be (dynamics models
    /// only).
    pub predicted_error_mm: Option<f64>,
    pub by: Option<String>,
}

/// Everything about a cell except the live stream. Republished on every change.
#[derive(Debug, Clone, Serialize)]
pub struct CellSnapshot {
    pub cell: CellId,
    pub source: String,
    pub can_act: bool,
    pub status: CellStatus,
    /// Bumped on every new goal.
    pub goal_seq: u64,
    /// Bumped on every action and every new goal: a preview made at one version is stale at
    /// the next, and executing its candidate is refused ([`CommandError::Stale`]).
    pub state_version: u64,
    #[serde(skip)]
    pub goal: Option<Arc<Goal>>,
    /// The region error with spill of the live height-map to the goal, mm (refreshed every
    /// half second; [`scoopnet_planner::metrics::cell_error_mm`]).
    pub error_mm: Option<f64>,
    /// Actions executed since the server started.
    pub actions: u64,
    pub last_action: Option<ActionSummary>,
    /// The current run, or the last one until another starts, as the run book has it.
    pub run: Option<RunRecord>,
    pub recording: Option<PathBuf>,
    /// Why the cell does not record (and so does not act), when it does not: a full budget or
    /// disk, or a recording that could not be written. It records again on its own once it can.
    pub recording_stopped: Option<String>,
    /// Restarts after an error.
    pub restarts: u32,
    /// The search the cell's planner is running now (a preview, or a run's next action), with
    /// its progress; `None` while it plans nothing.
    pub planning: Option<Planning>,
}

/// A search in progress on a cell's planner, as operators watch it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Planning {
    pub model: String,
    /// A preview (an operator waits for it), or a run's next action.
    pub preview: bool,
    /// Candidates scored so far, of `total` (candidates × iterations).
    pub evaluated: usize,
    pub total: usize,
    pub started_unix_ms: u64,
}

/// Why a command was refused or failed. The server maps each to a 4xx or 5xx answer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CommandError {
    #[error(transparent)]
    Transition(#[from] TransitionError),
    #[error(transparent)]
    Cem(#[from] CemError),
    #[error(transparent)]
    Run(#[from] RunError),
    #[error("{field}: {reason}")]
    Invalid { field: String, reason: String },
    #[error("cell has no goal yet: set one first")]
    NoGoal,
    #[error("{0}")]
    CannotAct(String),
    #[error("not recording, so not acting: {0}")]
    NotRecording(String),
    #[error("model {0} is not loaded on this server")]
    UnknownModel(String),
    #[error("{0}")]
    Failed(String),
    #[error("the cell stopped before it answered")]
    Gone,
    /// The link to the cell dropped: the cell is `disconnected` until it is back.
    #[error("the cell is disconnected: {0}")]
    Disconnected(String),
    #[error("cancelled: nobody waits for the answer any more")]
    Cancelled,
    #[error(
        "the plan is stale: it was made at state {planned_for}, and the cell has acted or \
         changed its goal since (state {now}); preview again"
    )]
    Stale { planned_for: u64, now: u64 },
}

/// What an operator can do to a run or a failed cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    Pause,
    Resume,
    Abort,
    /// Leave the error state.
    Restart,
}

/// What an operator asks a preview for.
#[derive(Debug, Clone)]
pub struct PreviewRequest {
    pub model: String,
    pub cem: CemConfig,
    pub top: usize,
    pub seed: u64,
}

/// One candidate of a preview, with every model's view of it.
#[derive(Debug, Clone)]
pub struct PreviewCandidate {
    pub action: ScoopDump,
    /// The planning model's score (predicted L1 in mm, or the value).
    pub score: f64,
    /// Each dynamics model's predicted next height-map and its region error with spill.
    pub predictions: Vec<(String, HeightMap, f64)>,
    /// The value-net's score of the candidate, when it is loaded.
    pub value_score: Option<f64>,
}

/// A preview: the state it planned from and the best candidates.
#[derive(Debug, Clone)]
pub struct PreviewResult {
    /// The cell's [`CellSnapshot::state_version`] the plan was made at.
    pub state_version: u64,
    /// The model that planned.
    pub model: String,
    pub state: HeightMap,
    pub goal: Goal,
    pub error_mm: f64,
    pub candidates: Vec<PreviewCandidate>,
    pub elapsed_ms: f64,
}

/// Where a cell's recordings are, for listing: every `cell*.mcap` in `dir`.
pub fn recordings_in(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = match std::fs::read_dir(dir) {
        Ok(entries) => entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
            .collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(e) => return Err(e),
    };
    files.sort();
    Ok(files)
}

#[cfg(test)]
mod tests;
