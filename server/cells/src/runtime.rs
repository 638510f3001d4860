//! The cell runtime: each cell runs on its own OS thread, which streams the camera at its frame
//! rate (depth frame → perception → height-map), records everything, and carries out what
//! operators ask for. Planning runs on a second thread per cell, so the camera never waits for
//! CEM; concurrent CEM requests from several cells meet in the models' shared batches
//! ([`scoopnet_models::BatchedDynamics`]).
//!
//! ```text
//!   commands ──► cell thread ──(job)──► planner thread
//!                  │   ▲                    │
//!                  │   └─────(plan)─────────┘
//!                  ├──► live:     watch<LiveFrame>     (30 Hz)
//!                  └──► snapshot: watch<CellSnapshot>  (on every change)
//! ```
//!
//! A supervisor wraps the cell thread: a panic or an error marks the cell `error`, writes the
//! error into its recording and finishes the file; the other cells never notice. A restart
//! opens the source again into a new recording.
//!
//! Publication is latest-value (`tokio::sync::watch`): a slow reader skips values, and the
//! cell never waits for a reader.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender, TryRecvError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use scoopnet_models::{Dynamics, Value};
use scoopnet_planner::{CemConfig, CemError, Scorer, plan_top, validate_goal};
use scoopnet_recording::{EventKind, Pacing, Recorder, RecorderOptions, ReplayCell};
use scoopnet_world::{
    ActionBounds, Cell, CellError, DepthFrame, HeightMap, ScoopDump, SimConfig, SimRng, Simulator,
};
use serde::Serialize;
use tokio::sync::{oneshot, watch};

use crate::session::{CellSessionError, RecordedCell, SessionOptions};
use crate::status::{CellEventKind, CellStatus, TransitionError};

/// Where a cell's frames and actions come from.
#[derive(Debug, Clone)]
pub enum CellSource {
    /// A simulated tray and camera.
    Simulated { config: Box<SimConfig>, seed: u64 },
    /// A recording, played back in a loop at the runtime's frame rate. It can be previewed but
    /// not acted on.
    Replay { path: PathBuf, cell: Option<u32> },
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
        }
    }

    /// Whether actions can be executed (a replay can only show what was recorded).
    pub fn can_act(&self) -> bool {
        matches!(self, CellSource::Simulated { .. })
    }

    /// What the UI and the log call it.
    pub fn label(&self) -> String {
        match self {
            CellSource::Simulated { seed, .. } => format!("simulator (seed {seed})"),
            CellSource::Replay { path, .. } => format!("replay of {}", path.display()),
        }
    }
}

/// The models a runtime plans with. Shared by every cell.
pub struct ModelSet {
    /// Dynamics models by name (`heuristic`, `oracle`, `single`, `scoop-dump`).
    pub dynamics: Vec<Arc<dyn Dynamics>>,
    /// The value-net, when its weights loaded.
    pub value: Option<Arc<dyn Value>>,
}

impl ModelSet {
    /// Every model a run or preview may name: the dynamics models, the value-net, `random`.
    pub fn names(&self) -> Vec<String> {
        let mut names: Vec<String> = self.dynamics.iter().map(|m| m.name().to_owned()).collect();
        if let Some(value) = &self.value {
            names.push(value.name().to_owned());
        }
        names.push(RANDOM.to_owned());
        names
    }

    fn scorer(&self, model: &str) -> Option<Scorer<'_>> {
        if let Some(m) = self.dynamics.iter().find(|m| m.name() == model) {
            return Some(Scorer::Dynamics(m.as_ref()));
        }
        self.value
            .as_ref()
            .filter(|v| v.name() == model)
            .map(|v| Scorer::Value(v.as_ref()))
    }

    /// Whether `model` names a model of this set.
    pub fn knows(&self, model: &str) -> bool {
        model == RANDOM || self.scorer(model).is_some()
    }
}

/// The policy that needs no model: uniformly random actions.
pub const RANDOM: &str = "random";

/// How the runtime runs its cells.
#[derive(Debug, Clone)]
pub struct RuntimeOptions {
    /// Camera frames per second. Default 30.
    pub fps: f64,
    /// The live depth preview is subsampled to at most this width. Default 160.
    pub depth_preview_width: usize,
    /// Where each cell's MCAP files go (`cellN-<unix s>-<restart>.mcap`).
    pub recordings_dir: PathBuf,
    pub recorder: RecorderOptions,
    /// Depth frames fused into each state estimate. Default 3.
    pub frames_per_estimate: usize,
    /// The snapshot's live error is refreshed at most this often. Default 500 ms.
    pub error_refresh: Duration,
}

impl Default for RuntimeOptions {
    fn default() -> Self {
        Self {
            fps: 30.0,
            depth_preview_width: 160,
            recordings_dir: PathBuf::from("recordings"),
            recorder: RecorderOptions::default(),
            frames_per_estimate: 3,
            error_refresh: Duration::from_millis(500),
        }
    }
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
    pub error_before_mm: Option<f64>,
    pub error_after_mm: Option<f64>,
    /// What the choosing model predicted the error would be (dynamics models only).
    pub predicted_error_mm: Option<f64>,
    pub by: Option<String>,
}

/// What an autonomous run is asked to do.
#[derive(Debug, Clone, Serialize)]
pub struct RunSpec {
    pub id: u64,
    pub model: String,
    pub actions: u32,
    pub cem: CemConfig,
    pub seed: u64,
    pub proposed_by: String,
    pub approved_by: String,
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum RunOutcome {
    Finished,
    Aborted { by: String, reason: String },
    Failed { message: String },
}

/// A run's live progress, and its outcome once it ended.
#[derive(Debug, Clone, Serialize)]
pub struct RunProgress {
    pub spec: RunSpec,
    pub done: u32,
    pub paused: bool,
    /// L1 to the goal before the first action, mm.
    pub start_error_mm: f64,
    /// L1 to the goal after each action, mm.
    pub errors_mm: Vec<f64>,
    pub started_unix_ms: u64,
    pub ended_unix_ms: Option<u64>,
    pub outcome: Option<RunOutcome>,
    /// The state when it ended (for final metrics).
    #[serde(skip)]
    pub final_state: Option<Arc<HeightMap>>,
    #[serde(skip)]
    pub goal: Option<Arc<HeightMap>>,
    #[serde(skip)]
    pub start_state: Option<Arc<HeightMap>>,
}

/// Everything about a cell except the live stream. Republished on every change.
#[derive(Debug, Clone, Serialize)]
pub struct CellSnapshot {
    pub cell: u32,
    pub source: String,
    pub can_act: bool,
    pub status: CellStatus,
    /// Bumped on every new goal.
    pub goal_seq: u64,
    #[serde(skip)]
    pub goal: Option<Arc<HeightMap>>,
    /// L1 of the live height-map to the goal, mm (refreshed every half second).
    pub error_mm: Option<f64>,
    /// Actions executed since the server started.
    pub actions: u64,
    pub last_action: Option<ActionSummary>,
    /// The current run, or the last one until another starts.
    pub run: Option<RunProgress>,
    pub recording: Option<PathBuf>,
    /// Restarts after an error.
    pub restarts: u32,
}

/// Why a command was refused or failed. The server maps each to a 4xx or 5xx answer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CommandError {
    #[error(transparent)]
    Transition(#[from] TransitionError),
    #[error(transparent)]
    Cem(#[from] CemError),
    #[error("{field}: {reason}")]
    Invalid { field: String, reason: String },
    #[error("cell has no goal yet: set one first")]
    NoGoal,
    #[error("{0}")]
    CannotAct(String),
    #[error("model {0} is not loaded on this server")]
    UnknownModel(String),
    #[error("{0}")]
    Failed(String),
    #[error("the cell stopped before it answered")]
    Gone,
}

type Reply<T> = oneshot::Sender<Result<T, CommandError>>;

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
    /// Each dynamics model's predicted next height-map and its L1 to the goal.
    pub predictions: Vec<(String, HeightMap, f64)>,
    /// The value-net's score of the candidate, when it is loaded.
    pub value_score: Option<f64>,
}

/// A preview: the state it planned from and the best candidates.
#[derive(Debug, Clone)]
pub struct PreviewResult {
    pub state: HeightMap,
    pub goal: HeightMap,
    pub error_mm: f64,
    pub candidates: Vec<PreviewCandidate>,
    pub elapsed_ms: f64,
}

enum Command {
    SetGoal {
        goal: HeightMap,
        by: String,
        reply: Reply<()>,
    },
    Preview {
        request: PreviewRequest,
        reply: Reply<PreviewResult>,
    },
    Execute {
        action: ScoopDump,
        by: String,
        reply: Reply<ActionSummary>,
    },
    StartRun {
        spec: RunSpec,
        reply: Reply<()>,
    },
    Control {
        control: Control,
        by: String,
        reply: Reply<()>,
    },
    InjectPanic,
    Shutdown,
}

impl Command {
    /// Answers a command that cannot run in the error state.
    fn refuse(self, status: &CellStatus) {
        let refused = |event: &str| {
            CommandError::Transition(TransitionError {
                state: status.name(),
                event: event.to_owned(),
            })
        };
        match self {
            Command::SetGoal { reply, .. }
            | Command::StartRun { reply, .. }
            | Command::Control { reply, .. } => {
                let _ = reply.send(Err(refused("do that")));
            }
            Command::Preview { reply, .. } => {
                let _ = reply.send(Err(refused("preview")));
            }
            Command::Execute { reply, .. } => {
                let _ = reply.send(Err(refused("execute")));
            }
            Command::InjectPanic | Command::Shutdown => {}
        }
    }
}

/// A handle on one running cell. Dropping it does not stop the cell; [`CellHandle::shutdown`]
/// does.
pub struct CellHandle {
    cell: u32,
    source: CellSource,
    commands: Sender<Command>,
    live: watch::Receiver<Option<Arc<LiveFrame>>>,
    snapshot: watch::Receiver<Arc<CellSnapshot>>,
    thread: std::sync::Mutex<Option<JoinHandle<()>>>,
}

impl CellHandle {
    /// Starts cell `cell` (numbered from 1) from `source`.
    pub fn spawn(
        cell: u32,
        source: CellSource,
        models: Arc<ModelSet>,
        options: RuntimeOptions,
    ) -> Self {
        let (commands, inbox) = mpsc::channel();
        let (live_tx, live) = watch::channel(None);
        let snapshot0 = CellSnapshot {
            cell,
            source: source.label(),
            can_act: source.can_act(),
            status: CellStatus::Idle,
            goal_seq: 0,
            goal: None,
            error_mm: None,
            actions: 0,
            last_action: None,
            run: None,
            recording: None,
            restarts: 0,
        };
        let (snapshot_tx, snapshot) = watch::channel(Arc::new(snapshot0.clone()));
        let supervisor = Supervisor {
            cell,
            source: source.clone(),
            models,
            options,
            inbox,
            live: live_tx,
            snapshot_tx,
            snapshot: snapshot0,
        };
        let thread = std::thread::Builder::new()
            .name(format!("cell{cell}"))
            .spawn(move || supervisor.run())
            .expect("spawning a cell thread");
        Self {
            cell,
            source,
            commands,
            live,
            snapshot,
            thread: std::sync::Mutex::new(Some(thread)),
        }
    }

    pub fn cell(&self) -> u32 {
        self.cell
    }

    pub fn source(&self) -> &CellSource {
        &self.source
    }

    /// The live stream: the newest frame (none before the first).
    pub fn live(&self) -> watch::Receiver<Option<Arc<LiveFrame>>> {
        self.live.clone()
    }

    /// The cell's state, goal, run and last action.
    pub fn snapshot(&self) -> watch::Receiver<Arc<CellSnapshot>> {
        self.snapshot.clone()
    }

    async fn ask<T>(&self, make: impl FnOnce(Reply<T>) -> Command) -> Result<T, CommandError> {
        let (reply, answer) = oneshot::channel();
        self.commands
            .send(make(reply))
            .map_err(|_| CommandError::Gone)?;
        answer.await.map_err(|_| CommandError::Gone)?
    }

    /// Sets the goal (validated against the cell's tray).
    pub async fn set_goal(&self, goal: HeightMap, by: &str) -> Result<(), CommandError> {
        let by = by.to_owned();
        self.ask(|reply| Command::SetGoal { goal, by, reply }).await
    }

    /// Plans from a fresh state estimate without acting.
    pub async fn preview(&self, request: PreviewRequest) -> Result<PreviewResult, CommandError> {
        self.ask(|reply| Command::Preview { request, reply }).await
    }

    /// Executes one action (validated against the tray's bounds).
    pub async fn execute(
        &self,
        action: ScoopDump,
        by: &str,
    ) -> Result<ActionSummary, CommandError> {
        let by = by.to_owned();
        self.ask(|reply| Command::Execute { action, by, reply })
            .await
    }

    /// Starts an approved run.
    pub async fn start_run(&self, spec: RunSpec) -> Result<(), CommandError> {
        self.ask(|reply| Command::StartRun { spec, reply }).await
    }

    /// Pauses, resumes or aborts the run, or restarts a failed cell (which opens the source
    /// again into a new recording); `by` is audited.
    pub async fn control(&self, control: Control, by: &str) -> Result<(), CommandError> {
        let by = by.to_owned();
        self.ask(|reply| Command::Control { control, by, reply })
            .await
    }

    /// Makes the cell thread panic (fault-injection tests of the supervisor).
    pub fn inject_panic(&self) {
        let _ = self.commands.send(Command::InjectPanic);
    }

    /// Stops the cell: aborts its run, finishes its recording, and joins its thread.
    /// Blocking; call from a blocking context.
    pub fn shutdown(&self) {
        let _ = self.commands.send(Command::Shutdown);
        let thread = self.thread.lock().expect("cell thread handle").take();
        if let Some(thread) = thread {
            let _ = thread.join();
        }
    }
}

fn unix_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0)
}

fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "panic".to_owned())
}

/// Owns the cell thread: runs a [`Worker`] and contains its failures.
struct Supervisor {
    cell: u32,
    source: CellSource,
    models: Arc<ModelSet>,
    options: RuntimeOptions,
    inbox: Receiver<Command>,
    live: watch::Sender<Option<Arc<LiveFrame>>>,
    snapshot_tx: watch::Sender<Arc<CellSnapshot>>,
    snapshot: CellSnapshot,
}

enum Exit {
    Shutdown,
    Failed(String),
}

impl Supervisor {
    fn publish(&self) {
        self.snapshot_tx
            .send_replace(Arc::new(self.snapshot.clone()));
    }

    fn run(mut self) {
        let mut restart = 0u32;
        loop {
            let message = match Worker::start(&mut self, restart) {
                Ok(mut worker) => {
                    let outcome = catch_unwind(AssertUnwindSafe(|| worker.run()));
                    let exit = match outcome {
                        Ok(exit) => exit,
                        Err(payload) => Exit::Failed(format!(
                            "cell thread panicked: {}",
                            panic_message(payload.as_ref())
                        )),
                    };
                    match exit {
                        Exit::Shutdown => {
                            worker.finish(None);
                            return;
                        }
                        Exit::Failed(message) => {
                            worker.finish(Some(&message));
                            message
                        }
                    }
                }
                Err(message) => message,
            };
            tracing::error!(cell = self.cell, "cell failed: {message}");
            self.snapshot.status = CellStatus::Error { message };
            if let Some(run) = self.snapshot.run.as_mut().filter(|r| r.outcome.is_none()) {
                run.outcome = Some(RunOutcome::Failed {
                    message: "the cell failed".into(),
                });
                run.ended_unix_ms = Some(unix_us() / 1000);
            }
            self.publish();
            // In the error state only a restart or a shutdown does anything.
            loop {
                match self.inbox.recv() {
                    Ok(Command::Control {
                        control: Control::Restart,
                        by,
                        reply,
                    }) => {
                        tracing::info!(target: "audit", cell = self.cell, by, "cell restarted");
                        restart += 1;
                        self.snapshot.restarts = restart;
                        self.snapshot.status = CellStatus::Idle;
                        let _ = reply.send(Ok(()));
                        break;
                    }
                    Ok(Command::Shutdown) | Err(_) => return,
                    Ok(other) => other.refuse(&self.snapshot.status),
                }
            }
        }
    }
}

/// A job for the planner thread.
struct Job {
    id: u64,
    state: Arc<HeightMap>,
    goal: Arc<HeightMap>,
    model: String,
    cem: CemConfig,
    top: usize,
    seed: u64,
    /// Previews want every model's prediction of every candidate.
    preview: bool,
}

struct JobResult {
    id: u64,
    outcome: Result<PreviewResult, CommandError>,
}

/// The cell thread's state while the cell is up.
struct Worker<'s> {
    sup: &'s mut Supervisor,
    recorded: Option<RecordedCell<Box<dyn Cell>>>,
    config: SimConfig,
    bounds: ActionBounds,
    jobs: Option<Sender<Job>>,
    results: Receiver<JobResult>,
    planner: Option<JoinHandle<()>>,
    next_job: u64,
    /// The job in flight and who waits for it.
    pending: Option<(u64, Pending)>,
    frame_seq: u64,
    last_state: Option<Arc<HeightMap>>,
    last_error_refresh: Instant,
    run_rng: SimRng,
}

enum Pending {
    Preview(Reply<PreviewResult>),
    RunStep,
}

fn run_planner(
    models: Arc<ModelSet>,
    bounds: ActionBounds,
    jobs: Receiver<Job>,
    results: Sender<JobResult>,
) {
    for job in jobs {
        let id = job.id;
        let outcome = catch_unwind(AssertUnwindSafe(|| plan_job(&models, &bounds, job)))
            .unwrap_or_else(|payload| {
                Err(CommandError::Failed(format!(
                    "planning panicked: {}",
                    panic_message(payload.as_ref())
                )))
            });
        if results.send(JobResult { id, outcome }).is_err() {
            return;
        }
    }
}

fn plan_job(
    models: &ModelSet,
    bounds: &ActionBounds,
    job: Job,
) -> Result<PreviewResult, CommandError> {
    let started = Instant::now();
    let mut rng = SimRng::seed_from_u64(job.seed);
    let (state, goal) = (job.state.as_ref(), job.goal.as_ref());
    let top: Vec<(ScoopDump, f64)> = if job.model == RANDOM {
        (0..job.top.max(1))
            .map(|_| (bounds.sample(&mut rng), f64::NAN))
            .collect()
    } else {
        let scorer = models
            .scorer(&job.model)
            .ok_or_else(|| CommandError::UnknownModel(job.model.clone()))?;
        plan_top(state, goal, scorer, bounds, &job.cem, &mut rng, job.top)?.top
    };
    let actions: Vec<ScoopDump> = top.iter().map(|(a, _)| *a).collect();
    let mut candidates: Vec<PreviewCandidate> = top
        .iter()
        .map(|&(action, score)| PreviewCandidate {
            action,
            score,
            predictions: Vec::new(),
            value_score: None,
        })
        .collect();
    // A run step wants only the choosing model's prediction (to record and report).
    for model in &models.dynamics {
        if !job.preview && model.name() != job.model {
            continue;
        }
        for (candidate, prediction) in candidates.iter_mut().zip(model.predict(state, &actions)) {
            let error = prediction.next.mean_abs_diff_mm(goal);
            candidate
                .predictions
                .push((model.name().to_owned(), prediction.next, error));
        }
    }
    if job.preview
        && let Some(value) = &models.value
    {
        for (candidate, score) in candidates
            .iter_mut()
            .zip(value.score(state, goal, &actions))
        {
            candidate.value_score = Some(f64::from(score));
        }
    }
    Ok(PreviewResult {
        state: state.clone(),
        goal: goal.clone(),
        error_mm: state.mean_abs_diff_mm(goal),
        candidates,
        elapsed_ms: started.elapsed().as_secs_f64() * 1e3,
    })
}

impl<'s> Worker<'s> {
    fn start(sup: &'s mut Supervisor, restart: u32) -> Result<Self, String> {
        let (cell, config) = sup.source.open()?;
        let started_s = unix_us() / 1_000_000;
        let path = sup
            .options
            .recordings_dir
            .join(format!("cell{}-{started_s}-{restart}.mcap", sup.cell));
        let recorder = Recorder::create(
            &path,
            sup.cell,
            &cell.tray_config(),
            sup.options.recorder.clone(),
        )
        .map_err(|e| format!("starting the recording: {e}"))?;
        let session = SessionOptions {
            frames_per_estimate: sup.options.frames_per_estimate,
            live_frames_per_action: 0,
            epoch_ns: unix_us() * 1000,
            realtime_fps: None,
        };
        let recorded = RecordedCell::new(cell, recorder, session).map_err(|e| e.to_string())?;
        let bounds = ActionBounds::for_tray(&config.tray);
        let (jobs, job_rx) = mpsc::channel();
        let (result_tx, results) = mpsc::channel();
        let models = sup.models.clone();
        let planner_bounds = bounds;
        let planner = std::thread::Builder::new()
            .name(format!("cell{}-planner", sup.cell))
            .spawn(move || run_planner(models, planner_bounds, job_rx, result_tx))
            .map_err(|e| format!("starting the planner thread: {e}"))?;
        sup.snapshot.recording = Some(path.clone());
        sup.publish();
        tracing::info!(cell = sup.cell, source = sup.source.label(), recording = %path.display(), "cell started");
        let run_rng = SimRng::seed_from_u64(u64::from(sup.cell) ^ 0x5EED);
        Ok(Self {
            sup,
            recorded: Some(recorded),
            config,
            bounds,
            jobs: Some(jobs),
            results,
            planner: Some(planner),
            next_job: 0,
            pending: None,
            frame_seq: 0,
            last_state: None,
            last_error_refresh: Instant::now(),
            run_rng,
        })
    }

    fn recorded(&mut self) -> &mut RecordedCell<Box<dyn Cell>> {
        self.recorded
            .as_mut()
            .expect("the recording is open while the worker runs")
    }

    fn status(&self) -> &CellStatus {
        &self.sup.snapshot.status
    }

    /// Moves the state machine, or says why not.
    fn transition(&mut self, event: CellEventKind) -> Result<(), CommandError> {
        let next = self.sup.snapshot.status.next(&event)?;
        self.sup.snapshot.status = next;
        self.sup.publish();
        Ok(())
    }

    fn run(&mut self) -> Exit {
        let period = Duration::from_secs_f64(1.0 / self.sup.options.fps.clamp(0.1, 240.0));
        let mut next_tick = Instant::now();
        loop {
            // Commands arrive any time; wait for them until the next frame is due.
            let wait = next_tick.saturating_duration_since(Instant::now());
            match self.sup.inbox.recv_timeout(wait) {
                Ok(command) => {
                    if let Err(exit) = self.handle(command) {
                        return exit;
                    }
                    continue;
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => return Exit::Shutdown,
            }
            if let Err(exit) = self.poll_planner() {
                return exit;
            }
            if let Err(e) = self.camera_tick() {
                return Exit::Failed(e);
            }
            if let Err(e) = self.drive_run() {
                return Exit::Failed(e);
            }
            // Skip ticks that were missed rather than bursting to catch up.
            next_tick += period;
            let now = Instant::now();
            if next_tick < now {
                next_tick = now + period;
            }
        }
    }

    fn camera_tick(&mut self) -> Result<(), String> {
        let (frame, map) = match self.recorded().live_frame() {
            Ok(ok) => ok,
            Err(CellSessionError::Cell(CellError::Exhausted))
                if matches!(self.sup.source, CellSource::Replay { .. }) =>
            {
                // A replay plays in a loop: open the file again from its start.
                let (cell, _) = self.sup.source.open()?;
                *self.recorded().cell_mut() = cell;
                tracing::debug!(cell = self.sup.cell, "replay: starting again from the top");
                return Ok(());
            }
            Err(e) => return Err(e.to_string()),
        };
        self.frame_seq += 1;
        if self.last_error_refresh.elapsed() >= self.sup.options.error_refresh
            && let Some(goal) = &self.sup.snapshot.goal
        {
            self.last_error_refresh = Instant::now();
            self.sup.snapshot.error_mm = Some(map.mean_abs_diff_mm(goal));
            self.sup.publish();
        }
        let live = LiveFrame {
            seq: self.frame_seq,
            captured_unix_us: unix_us(),
            depth: DepthPreview::of(&frame, self.sup.options.depth_preview_width),
            height_map: map,
        };
        self.sup.live.send_replace(Some(Arc::new(live)));
        Ok(())
    }

    /// A fused state estimate (recorded), kept as the cell's latest state.
    fn observe(&mut self) -> Result<Arc<HeightMap>, String> {
        let state = Arc::new(self.recorded().observe().map_err(|e| e.to_string())?);
        self.last_state = Some(state.clone());
        Ok(state)
    }

    fn goal(&self) -> Result<Arc<HeightMap>, CommandError> {
        self.sup.snapshot.goal.clone().ok_or(CommandError::NoGoal)
    }

    fn cannot_act(&self) -> Result<(), CommandError> {
        if self.sup.source.can_act() {
            Ok(())
        } else {
            Err(CommandError::CannotAct(format!(
                "cell {} is a {}: it can be previewed but not acted on",
                self.sup.cell,
                self.sup.source.label()
            )))
        }
    }

    fn send_job(&mut self, job: Job, pending: Pending) -> Result<(), String> {
        let id = job.id;
        self.jobs
            .as_ref()
            .expect("the planner runs while the worker runs")
            .send(job)
            .map_err(|_| "the planner thread stopped".to_owned())?;
        self.pending = Some((id, pending));
        Ok(())
    }

    /// Carries out one command. `Err` ends the worker.
    fn handle(&mut self, command: Command) -> Result<(), Exit> {
        match command {
            Command::Shutdown => return Err(Exit::Shutdown),
            Command::InjectPanic => {
                panic!("fault injection: cell {} asked to panic", self.sup.cell)
            }
            Command::Control { control, by, reply } => {
                let _ = reply.send(self.control(control, &by));
            }
            Command::SetGoal { goal, by, reply } => {
                let result = self.set_goal(goal, &by);
                let failed = result.as_ref().err().and_then(|e| match e {
                    CommandError::Failed(m) => Some(m.clone()),
                    _ => None,
                });
                let _ = reply.send(result);
                if let Some(message) = failed {
                    return Err(Exit::Failed(message));
                }
            }
            Command::Preview { request, reply } => match self.preview_job(request) {
                Ok(job) => {
                    if let Err(message) = self.send_job(job, Pending::Preview(reply)) {
                        return Err(Exit::Failed(message));
                    }
                }
                Err(e) => {
                    let _ = reply.send(Err(e));
                }
            },
            Command::Execute { action, by, reply } => match self.execute(action, &by) {
                Ok(summary) => {
                    let _ = reply.send(Ok(summary));
                }
                Err(CommandError::Failed(message)) => {
                    let _ = reply.send(Err(CommandError::Failed(message.clone())));
                    return Err(Exit::Failed(message));
                }
                Err(e) => {
                    let _ = reply.send(Err(e));
                }
            },
            Command::StartRun { spec, reply } => {
                let result = self.start_run(spec);
                let _ = reply.send(result);
            }
        }
        Ok(())
    }

    fn control(&mut self, control: Control, by: &str) -> Result<(), CommandError> {
        let (event, verb) = match control {
            Control::Abort => return self.abort(by, "aborted by an operator"),
            Control::Pause => (CellEventKind::Pause, "run paused"),
            Control::Resume => (CellEventKind::Resume, "run resumed"),
            // Only the supervisor's error state takes a restart; this refuses it by name.
            Control::Restart => (CellEventKind::Restart, "cell restarted"),
        };
        self.transition(event)?;
        tracing::info!(target: "audit", cell = self.sup.cell, by, "{verb}");
        self.sync_run_paused();
        Ok(())
    }

    fn set_goal(&mut self, goal: HeightMap, by: &str) -> Result<(), CommandError> {
        if matches!(self.status(), CellStatus::Autonomous { .. }) {
            return Err(CommandError::Transition(TransitionError {
                state: self.status().name(),
                event: "change the goal".into(),
            }));
        }
        validate_goal(&self.config, &goal).map_err(|e| CommandError::Invalid {
            field: format!("goal.{}", e.field),
            reason: e.reason,
        })?;
        self.recorded()
            .set_goal(&goal, Some(by.to_owned()))
            .map_err(|e| CommandError::Failed(e.to_string()))?;
        tracing::info!(target: "audit", cell = self.sup.cell, by, volume_cm3 = goal.volume_cm3(), "goal set");
        let goal = Arc::new(goal);
        self.sup.snapshot.error_mm = self.last_state.as_ref().map(|s| s.mean_abs_diff_mm(&goal));
        self.sup.snapshot.goal = Some(goal);
        self.sup.snapshot.goal_seq += 1;
        self.sup.publish();
        Ok(())
    }

    fn preview_job(&mut self, request: PreviewRequest) -> Result<Job, CommandError> {
        request.cem.validate()?;
        if !self.sup.models.knows(&request.model) {
            return Err(CommandError::UnknownModel(request.model));
        }
        if !(1..=16).contains(&request.top) {
            return Err(CommandError::Invalid {
                field: "top".into(),
                reason: format!("must be in [1, 16], got {}", request.top),
            });
        }
        let goal = self.goal()?;
        self.transition(CellEventKind::Preview)?;
        let state = self.observe().map_err(CommandError::Failed)?;
        self.next_job += 1;
        Ok(Job {
            id: self.next_job,
            state,
            goal,
            model: request.model,
            cem: request.cem,
            top: request.top,
            seed: request.seed,
            preview: true,
        })
    }

    fn execute(&mut self, action: ScoopDump, by: &str) -> Result<ActionSummary, CommandError> {
        self.cannot_act()?;
        action
            .validate(&self.bounds)
            .map_err(|e| CommandError::Invalid {
                field: format!("action.{}", e.field),
                reason: e.to_string(),
            })?;
        self.transition(CellEventKind::Execute)?;
        let result = self.act(&action, "operator", None, &[], Some(by.to_owned()));
        match result {
            Ok(summary) => {
                self.transition(CellEventKind::Finished)?;
                Ok(summary)
            }
            Err(message) => Err(CommandError::Failed(message)),
        }
    }

    /// Observes, acts, observes: the one place actions happen.
    fn act(
        &mut self,
        action: &ScoopDump,
        model: &str,
        predicted_error_mm: Option<f64>,
        predictions: &[(String, HeightMap, f64)],
        by: Option<String>,
    ) -> Result<ActionSummary, String> {
        let goal = self.sup.snapshot.goal.clone();
        let before = self.observe()?;
        let error_before_mm = goal.as_ref().map(|g| before.mean_abs_diff_mm(g));
        let named: Vec<(&str, &HeightMap)> = predictions
            .iter()
            .map(|(n, m, _)| (n.as_str(), m))
            .collect();
        let (_, after) = self
            .recorded()
            .act(action, model, error_before_mm, predicted_error_mm, &named)
            .map_err(|e| e.to_string())?;
        let error_after_mm = goal.as_ref().map(|g| after.mean_abs_diff_mm(g));
        self.last_state = Some(Arc::new(after));
        let summary = ActionSummary {
            index: self.sup.snapshot.actions,
            action: *action,
            model: model.to_owned(),
            error_before_mm,
            error_after_mm,
            predicted_error_mm,
            by,
        };
        self.sup.snapshot.actions += 1;
        self.sup.snapshot.error_mm = error_after_mm;
        self.sup.snapshot.last_action = Some(summary.clone());
        self.sup.publish();
        Ok(summary)
    }

    fn start_run(&mut self, spec: RunSpec) -> Result<(), CommandError> {
        self.cannot_act()?;
        spec.cem.validate()?;
        if !self.sup.models.knows(&spec.model) {
            return Err(CommandError::UnknownModel(spec.model));
        }
        let goal = self.goal()?;
        self.transition(CellEventKind::StartRun {
            total: spec.actions,
        })?;
        let start = self.observe().map_err(CommandError::Failed)?;
        let message = format!(
            "run {}: {} actions with {}, proposed by {}",
            spec.id, spec.actions, spec.model, spec.proposed_by
        );
        self.recorded()
            .event(
                EventKind::RunApproved,
                Some(spec.approved_by.clone()),
                message,
            )
            .map_err(|e| CommandError::Failed(e.to_string()))?;
        self.run_rng = SimRng::seed_from_u64(spec.seed);
        self.sup.snapshot.run = Some(RunProgress {
            done: 0,
            paused: false,
            start_error_mm: start.mean_abs_diff_mm(&goal),
            errors_mm: Vec::new(),
            started_unix_ms: unix_us() / 1000,
            ended_unix_ms: None,
            outcome: None,
            final_state: None,
            goal: Some(goal),
            start_state: Some(start),
            spec,
        });
        self.sup.publish();
        Ok(())
    }

    fn sync_run_paused(&mut self) {
        let paused = matches!(self.status(), CellStatus::Autonomous { paused: true, .. });
        if let Some(run) = self.sup.snapshot.run.as_mut() {
            run.paused = paused;
        }
        self.sup.publish();
    }

    fn end_run(&mut self, outcome: RunOutcome) {
        let state = self.last_state.clone();
        if let Some(run) = self
            .sup
            .snapshot
            .run
            .as_mut()
            .filter(|r| r.outcome.is_none())
        {
            run.outcome = Some(outcome);
            run.ended_unix_ms = Some(unix_us() / 1000);
            run.final_state = state;
            run.paused = false;
        }
        self.sup.publish();
    }

    fn abort(&mut self, by: &str, reason: &str) -> Result<(), CommandError> {
        self.transition(CellEventKind::Abort)?;
        // A plan in flight is dropped when it arrives.
        if matches!(self.pending, Some((_, Pending::RunStep))) {
            self.pending = None;
        }
        let id = self
            .sup
            .snapshot
            .run
            .as_ref()
            .map(|r| r.spec.id)
            .unwrap_or(0);
        tracing::info!(target: "audit", cell = self.sup.cell, by, run = id, reason, "run aborted");
        self.recorded()
            .event(
                EventKind::RunAborted,
                Some(by.to_owned()),
                format!("run {id}: {reason}"),
            )
            .map_err(|e| CommandError::Failed(e.to_string()))?;
        self.end_run(RunOutcome::Aborted {
            by: by.to_owned(),
            reason: reason.to_owned(),
        });
        Ok(())
    }

    /// Sends the next planning job of a running, unpaused run.
    fn drive_run(&mut self) -> Result<(), String> {
        if self.pending.is_some()
            || !matches!(self.status(), CellStatus::Autonomous { paused: false, .. })
        {
            return Ok(());
        }
        let Some(run) = self.sup.snapshot.run.as_ref() else {
            return Ok(());
        };
        let (model, cem) = (run.spec.model.clone(), run.spec.cem.clone());
        let goal = self.goal().map_err(|e| e.to_string())?;
        let state = self.observe()?;
        self.next_job += 1;
        let seed = self.run_rng.next_u64();
        let job = Job {
            id: self.next_job,
            state,
            goal,
            model,
            cem,
            top: 1,
            seed,
            preview: false,
        };
        self.send_job(job, Pending::RunStep)
    }

    /// Takes a finished plan, if one is waiting.
    fn poll_planner(&mut self) -> Result<(), Exit> {
        let result = match self.results.try_recv() {
            Ok(result) => result,
            Err(TryRecvError::Empty) => return Ok(()),
            Err(TryRecvError::Disconnected) => {
                return Err(Exit::Failed("the planner thread stopped".into()));
            }
        };
        let Some((id, pending)) = self.pending.take() else {
            return Ok(());
        };
        if id != result.id {
            // An aborted run's plan: drop it, keep waiting for ours.
            self.pending = Some((id, pending));
            return Ok(());
        }
        match pending {
            Pending::Preview(reply) => {
                let _ = self.transition(CellEventKind::Finished);
                if let Err(CommandError::Failed(message)) = &result.outcome {
                    let message = message.clone();
                    let _ = reply.send(result.outcome);
                    return Err(Exit::Failed(message));
                }
                let _ = reply.send(result.outcome);
            }
            Pending::RunStep => {
                // Paused or aborted since the plan was asked for: drop it (a resumed run
                // plans again from the state it finds).
                if !matches!(self.status(), CellStatus::Autonomous { paused: false, .. }) {
                    return Ok(());
                }
                let plan = match result.outcome {
                    Ok(plan) => plan,
                    Err(e) => {
                        self.end_run(RunOutcome::Failed {
                            message: e.to_string(),
                        });
                        return Err(Exit::Failed(format!("run step: {e}")));
                    }
                };
                let candidate = &plan.candidates[0];
                let model = self
                    .sup
                    .snapshot
                    .run
                    .as_ref()
                    .map(|r| r.spec.model.clone())
                    .unwrap_or_default();
                let predicted = candidate.predictions.first().map(|p| p.2);
                let summary = self
                    .act(
                        &candidate.action,
                        &model,
                        predicted,
                        &candidate.predictions,
                        None,
                    )
                    .map_err(Exit::Failed)?;
                if let Some(run) = self.sup.snapshot.run.as_mut() {
                    run.done += 1;
                    run.errors_mm
                        .push(summary.error_after_mm.unwrap_or(f64::NAN));
                }
                self.transition(CellEventKind::ActionDone)
                    .map_err(|e| Exit::Failed(e.to_string()))?;
                if matches!(self.status(), CellStatus::Idle) {
                    let id = self
                        .sup
                        .snapshot
                        .run
                        .as_ref()
                        .map(|r| r.spec.id)
                        .unwrap_or(0);
                    self.recorded()
                        .end_episode(format!("run {id} finished"))
                        .map_err(|e| Exit::Failed(e.to_string()))?;
                    self.end_run(RunOutcome::Finished);
                } else {
                    self.sup.publish();
                }
            }
        }
        Ok(())
    }

    /// Stops the planner and finishes the recording, noting a failure in it first.
    fn finish(&mut self, failure: Option<&str>) {
        if failure.is_none() && matches!(self.status(), CellStatus::Autonomous { .. }) {
            let _ = self.abort("server", "server shutting down");
        }
        self.jobs = None;
        if let Some(planner) = self.planner.take() {
            // The planner finishes its current job (at most one CEM) and exits.
            let _ = planner.join();
        }
        let Some(mut recorded) = self.recorded.take() else {
            return;
        };
        if let Some(message) = failure {
            let _ = recorded.event(EventKind::Error, None, message.to_owned());
        }
        match recorded.finish() {
            Ok((_, path)) => {
                tracing::info!(cell = self.sup.cell, recording = %path.display(), "recording finished")
            }
            Err(e) => tracing::error!(
                cell = self.sup.cell,
                "finishing the recording: {e} (the file is readable up to its last closed chunk)"
            ),
        }
    }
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
mod tests {
    use super::*;

    #[test]
    fn depth_previews_subsample_to_the_width_limit() {
        let frame = DepthFrame {
            timestamp_ns: 0,
            width_px: 640,
            height_px: 480,
            depth_mm: (0..640 * 480).map(|k| (k % 640) as u16).collect(),
        };
        let preview = DepthPreview::of(&frame, 160);
        assert_eq!((preview.width, preview.height), (160, 120));
        assert_eq!(preview.mm.len(), 160 * 120);
        // Every 4th column of every 4th row.
        assert_eq!(&preview.mm[..3], &[0, 4, 8]);
        assert_eq!(preview.mm[160], 0);
        let odd = DepthFrame {
            width_px: 5,
            height_px: 3,
            depth_mm: vec![1; 15],
            ..frame
        };
        let small = DepthPreview::of(&odd, 2);
        assert_eq!((small.width, small.height), (2, 1));
    }
}
