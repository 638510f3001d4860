//! The cell thread's state while the cell is up: it takes commands between camera frames,
//! streams each frame, hands CEM jobs to the planner thread and carries out the actions of a
//! run. The one place a cell acts ([`Worker::act`]).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender, TryRecvError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use scoopnet_goals::{GoalGrid, validate_goal};
use scoopnet_planner::metrics::{cell_error_mm, in_goal_error_mm, volume_moved_cm3};
use scoopnet_recording::{EventKind, Recorder};
use scoopnet_world::clock::Clock;
use scoopnet_world::files::{Access, write_atomic};
use scoopnet_world::{ActionBounds, Cell, CellError, HeightMap, ScoopDump, SimConfig, SimRng};

use super::command::{Command, Reply};
use super::context::CellContext;
use super::planner::{Job, JobResult, run_planner};
use super::{
    ActionSummary, CellSource, CommandError, Control, DepthPreview, LiveFrame, Planning,
    PreviewRequest, PreviewResult,
};
use crate::runs::{FinalMetrics, RunOutcome, RunRecord};
use crate::session::{CellSessionError, RecordedCell, SessionOptions};
use crate::status::{CellEventKind, CellStatus, TransitionError};

/// Why the worker stopped.
pub(super) enum Exit {
    Shutdown,
    Failed(String),
}

/// Who waits for the planner's answer.
enum Pending {
    Preview(Reply<PreviewResult>),
    RunStep,
}

/// The run the cell is carrying out: what the run book said at its start, and what the cell
/// needs to drive it and to measure how it ended.
struct ActiveRun {
    id: u64,
    model: String,
    cem: scoopnet_planner::CemConfig,
    goal: Arc<HeightMap>,
    start_state: Arc<HeightMap>,
    rng: SimRng,
}

pub(super) struct Worker<'s> {
    ctx: &'s mut CellContext,
    clock: Arc<dyn Clock>,
    recorded: Option<RecordedCell<Box<dyn Cell>>>,
    config: SimConfig,
    bounds: ActionBounds,
    jobs: Option<Sender<Job>>,
    results: Receiver<JobResult>,
    planner: Option<JoinHandle<()>>,
    next_job: u64,
    /// The job in flight and who waits for it.
    pending: Option<(u64, Pending)>,
    /// The job the planner works on (which may be one whose answer nobody waits for any
    /// more): its cancellation flag and progress.
    in_flight: Option<InFlight>,
    frame_seq: u64,
    next_frame: Instant,
    last_state: Option<Arc<HeightMap>>,
    /// The last preview answered (its candidates, for the prediction of an executed one).
    last_preview: Option<PreviewResult>,
    last_error_refresh: Instant,
    run: Option<ActiveRun>,
    /// Which (re)start of the cell this is, for recording names.
    restart: u32,
    /// When the open recording was started (it rotates after the policy's time).
    recording_since: Instant,
    /// While not recording: when to try to record again.
    next_recording_try: Instant,
}

/// What the worker holds of the job on the planner thread.
struct InFlight {
    cancel: Arc<AtomicBool>,
    progress: Arc<AtomicUsize>,
    /// When its progress was last published.
    published: Instant,
}

/// How often a search's progress is republished while it runs.
const PROGRESS_PERIOD: Duration = Duration::from_millis(200);

/// How often a cell that cannot record tries again.
const RECORDING_RETRY: Duration = Duration::from_secs(10);

/// How many frames pass between checks of the open recording's size.
const SIZE_CHECK_FRAMES: u64 = 30;

impl<'s> Worker<'s> {
    /// Opens the source into a new recording and starts the planner thread.
    pub(super) fn start(ctx: &'s mut CellContext, restart: u32) -> Result<Self, String> {
        let clock = ctx.options.clock.clone();
        let (cell, config) = ctx.source.open()?;
        let session = SessionOptions {
            frames_per_estimate: ctx.options.frames_per_estimate,
            live_frames_per_action: 0,
            epoch_ns: clock.unix_us() * 1000,
            realtime_fps: None,
        };
        let recorded = RecordedCell::without_recording(cell, session);
        let bounds = ActionBounds::for_config(&config);
        let (jobs, job_rx) = mpsc::channel();
        let (result_tx, results) = mpsc::channel();
        let models = ctx.shared.models.clone();
        let media_cm3 = config.media.initial_volume_cm3();
        let planner = std::thread::Builder::new()
            .name(format!("cell{}-planner", ctx.cell))
            .spawn(move || run_planner(models, bounds, media_cm3, job_rx, result_tx))
            .map_err(|e| format!("starting the planner thread: {e}"))?;
        tracing::info!(cell = %ctx.cell, source = ctx.source.label(), "cell started");
        let now = clock.now();
        let mut worker = Self {
            ctx,
            clock,
            recorded: Some(recorded),
            config,
            bounds,
            jobs: Some(jobs),
            results,
            planner: Some(planner),
            next_job: 0,
            pending: None,
            in_flight: None,
            frame_seq: 0,
            next_frame: now,
            last_state: None,
            last_preview: None,
            last_error_refresh: now,
            run: None,
            restart,
            recording_since: now,
            next_recording_try: now,
        };
        if worker.ctx.snapshot.goal.is_none() {
            worker.restore_goal();
        }
        // A cell that cannot record still streams, and says why it does not act.
        worker.maintain_recording();
        Ok(worker)
    }

    /// Where this cell keeps its goal across restarts.
    fn goal_file(&self) -> Option<std::path::PathBuf> {
        let dir = self.ctx.shared.goals_dir.as_ref()?;
        Some(dir.join(format!("cell{}-goal.json", self.ctx.cell.0)))
    }

    /// The goal the cell had when the server last stopped, if it kept one that still fits the
    /// tray (one that does not is left in place and logged).
    fn restore_goal(&mut self) {
        let Some(path) = self.goal_file() else {
            return;
        };
        let text = match std::fs::read_to_string(&path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return,
            Err(e) => {
                tracing::warn!(cell = %self.ctx.cell, "reading the kept goal {}: {e}", path.display());
                return;
            }
        };
        match GoalGrid::parse(&text, &self.config) {
            Ok(goal) => {
                tracing::info!(cell = %self.ctx.cell, volume_cm3 = goal.volume_cm3(), "goal restored from {}", path.display());
                self.ctx.snapshot.goal = Some(Arc::new(goal));
                self.ctx.snapshot.goal_seq += 1;
                self.ctx.snapshot.state_version += 1;
                self.ctx.publish();
            }
            Err(e) => {
                tracing::warn!(cell = %self.ctx.cell, "the kept goal {} does not fit this tray ({e}); the cell starts without one", path.display());
            }
        }
    }

    /// Keeps `goal` for the next start (logged, not refused, when it cannot be written).
    fn keep_goal(&self, goal: &HeightMap) {
        let Some(path) = self.goal_file() else {
            return;
        };
        let written = serde_json::to_vec(&GoalGrid::from_map(goal))
            .map_err(std::io::Error::other)
            .and_then(|bytes| {
                if let Some(dir) = path.parent() {
                    std::fs::create_dir_all(dir)?;
                }
                write_atomic(&path, &bytes, Access::Default)
            });
        if let Err(e) = written {
            tracing::error!(cell = %self.ctx.cell, "keeping the goal in {}: {e} (it is lost on a restart)", path.display());
        }
    }

    /// Starts a new recording (finishing the open one, if any): on a start, on rotation, and
    /// when recording becomes possible again.
    fn open_recording(&mut self) -> Result<(), String> {
        let tray = self.recorded().cell().tray_config();
        let (path, recorder) = new_recording(self.ctx, &tray, self.clock.unix_us(), self.restart)?;
        let disk = self.ctx.shared.disk.clone();
        disk.opened(&path);
        let goal = self.ctx.snapshot.goal.clone();
        let previous = self.recorded().start_recording(recorder, goal.as_deref());
        let previous = match previous {
            Ok(previous) => previous,
            Err(e) => {
                disk.closed(&path);
                return Err(format!("starting the recording {}: {e}", path.display()));
            }
        };
        if let Some(previous) = previous {
            disk.closed(&previous);
            tracing::info!(cell = %self.ctx.cell, recording = %previous.display(), "recording finished");
        }
        tracing::info!(cell = %self.ctx.cell, recording = %path.display(), "recording started");
        self.recording_since = self.clock.now();
        self.ctx.snapshot.recording = Some(path);
        self.ctx.snapshot.recording_stopped = None;
        self.ctx.publish();
        Ok(())
    }

    /// Stops recording (and so acting): a live run is aborted, the open file finished as far
    /// as it can be. The camera keeps streaming; [`Worker::maintain_recording`] tries again.
    fn stop_recording(&mut self, reason: String) {
        if self.run.is_some() && matches!(self.status(), CellStatus::Autonomous { .. }) {
            let _ = self.abort("server", &format!("recording stopped: {reason}"));
        }
        if let Some(finished) = self.recorded().stop_recording() {
            let path = self.ctx.snapshot.recording.clone();
            if let Some(path) = &path {
                self.ctx.shared.disk.closed(path);
            }
            if let Err(e) = finished {
                tracing::error!(cell = %self.ctx.cell, "finishing the recording: {e} (the file is readable up to its last closed chunk)");
            }
        }
        tracing::error!(cell = %self.ctx.cell, "recording stopped: {reason}");
        self.ctx.snapshot.recording = None;
        self.ctx.snapshot.recording_stopped = Some(reason);
        self.next_recording_try = self.clock.now() + RECORDING_RETRY;
        self.ctx.publish();
    }

    /// Once a frame: stops recording when the recordings are full, rotates the open file by
    /// the retention policy (so old idle hours can be deleted while the cell runs), and starts
    /// recording again when it can.
    fn maintain_recording(&mut self) {
        let disk = self.ctx.shared.disk.clone();
        let now = self.clock.now();
        if self.recorded().is_recording() {
            if disk.is_full() {
                self.stop_recording(disk.full_reason());
                return;
            }
            let policy = disk.policy();
            let too_old = now.duration_since(self.recording_since) >= policy.rotate_every();
            let too_big = self.frame_seq.is_multiple_of(SIZE_CHECK_FRAMES)
                && self
                    .recorded()
                    .recording_path()
                    .and_then(|p| std::fs::metadata(p).ok())
                    .is_some_and(|m| m.len() >= policy.rotate_bytes());
            if (too_old || too_big)
                && let Err(e) = self.open_recording()
            {
                self.stop_recording(e);
            }
        } else if now >= self.next_recording_try {
            let attempt = if disk.is_full() {
                Err(disk.full_reason())
            } else {
                self.open_recording()
            };
            if let Err(reason) = attempt {
                self.next_recording_try = now + RECORDING_RETRY;
                if self.ctx.snapshot.recording_stopped.as_ref() != Some(&reason) {
                    tracing::error!(cell = %self.ctx.cell, "not recording: {reason}");
                    self.ctx.snapshot.recording_stopped = Some(reason);
                    self.ctx.publish();
                }
            }
        }
    }

    /// Refuses to act while the cell does not record.
    fn ensure_recording(&self) -> Result<(), CommandError> {
        match &self.ctx.snapshot.recording_stopped {
            Some(reason) => Err(CommandError::NotRecording(reason.clone())),
            None => Ok(()),
        }
    }

    fn recorded(&mut self) -> &mut RecordedCell<Box<dyn Cell>> {
        self.recorded
            .as_mut()
            .expect("the recording is open while the worker runs")
    }

    fn status(&self) -> &CellStatus {
        &self.ctx.snapshot.status
    }

    /// Moves the state machine, or says why not.
    fn transition(&mut self, event: CellEventKind) -> Result<(), CommandError> {
        let next = self.ctx.snapshot.status.next(&event)?;
        self.ctx.snapshot.status = next;
        self.ctx.publish();
        Ok(())
    }

    /// The cell thread's loop: commands whenever they come, a frame whenever one is due.
    pub(super) fn run(&mut self) -> Exit {
        loop {
            // Commands arrive any time; wait for them until the next frame is due.
            let wait = self.next_frame.saturating_duration_since(self.clock.now());
            match self.ctx.inbox.recv_timeout(wait) {
                Ok(command) => {
                    if let Err(exit) = self.handle(command) {
                        return exit;
                    }
                    continue;
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => return Exit::Shutdown,
            }
            if let Err(exit) = self.frame() {
                return exit;
            }
        }
    }

    /// One frame period's work: a finished plan, a camera frame, the run's next job.
    pub(super) fn frame(&mut self) -> Result<(), Exit> {
        // A preview whose asker went away (the HTTP request was dropped, an operator pressed
        // Cancel) stops planning, and the cell takes the next preview at once: the planner's
        // answer to the cancelled job, a batch later, is dropped as no one's.
        if matches!(&self.pending, Some((_, Pending::Preview(reply))) if reply.is_closed()) {
            self.cancel_in_flight();
            self.pending = None;
            let _ = self.transition(CellEventKind::Finished);
        }
        self.publish_progress();
        self.poll_planner(None)?;
        self.camera_tick().map_err(Exit::Failed)?;
        self.maintain_recording();
        self.drive_run().map_err(Exit::Failed)?;
        // Skip frames that were missed rather than bursting to catch up.
        let period = Duration::from_secs_f64(1.0 / self.ctx.options.fps.clamp(0.1, 240.0));
        self.next_frame += period;
        let now = self.clock.now();
        if self.next_frame < now {
            self.next_frame = now + period;
        }
        Ok(())
    }

    fn camera_tick(&mut self) -> Result<(), String> {
        let (frame, map) = match self.recorded().live_frame() {
            Ok(ok) => ok,
            Err(CellSessionError::Cell(CellError::Exhausted))
                if matches!(self.ctx.source, CellSource::Replay { .. }) =>
            {
                // A replay plays in a loop: open the file again from its start.
                let (cell, _) = self.ctx.source.open()?;
                *self.recorded().cell_mut() = cell;
                tracing::debug!(cell = %self.ctx.cell, "replay: starting again from the top");
                return Ok(());
            }
            Err(CellSessionError::Recording(e)) => {
                // A full disk or a failed write stops recording, not the cell.
                self.stop_recording(format!("writing the recording failed: {e}"));
                return Ok(());
            }
            Err(e) => return Err(e.to_string()),
        };
        self.frame_seq += 1;
        let now = self.clock.now();
        if now.duration_since(self.last_error_refresh) >= self.ctx.options.error_refresh
            && let Some(goal) = &self.ctx.snapshot.goal
        {
            self.last_error_refresh = now;
            self.ctx.snapshot.error_mm = Some(self.error_mm(&map, goal));
            self.ctx.publish();
        }
        let live = LiveFrame {
            seq: self.frame_seq,
            captured_unix_us: self.clock.unix_us(),
            depth: DepthPreview::of(&frame, self.ctx.options.depth_preview_width),
            height_map: map,
        };
        self.ctx.live.send_replace(Some(Arc::new(live)));
        Ok(())
    }

    /// A fused state estimate (recorded), kept as the cell's latest state.
    fn observe(&mut self) -> Result<Arc<HeightMap>, String> {
        let state = match self.recorded().observe() {
            Ok(state) => state,
            Err(CellSessionError::Recording(e)) => {
                self.stop_recording(format!("writing the recording failed: {e}"));
                self.recorded().observe().map_err(|e| e.to_string())?
            }
            Err(e) => return Err(e.to_string()),
        };
        let state = Arc::new(state);
        self.last_state = Some(state.clone());
        Ok(state)
    }

    fn goal(&self) -> Result<Arc<HeightMap>, CommandError> {
        self.ctx.snapshot.goal.clone().ok_or(CommandError::NoGoal)
    }

    fn cannot_act(&self) -> Result<(), CommandError> {
        if self.ctx.source.can_act() {
            Ok(())
        } else {
            Err(CommandError::CannotAct(format!(
                "cell {} is a {}: it can be previewed but not acted on",
                self.ctx.cell,
                self.ctx.source.label()
            )))
        }
    }

    /// Stops the planner's current search (within one batch of candidates).
    fn cancel_in_flight(&mut self) {
        if let Some(job) = self.in_flight.take() {
            job.cancel.store(true, Ordering::Relaxed);
        }
        self.planning_done();
    }

    /// The search in flight has ended (answered or cancelled): the snapshot says so.
    fn planning_done(&mut self) {
        if self.ctx.snapshot.planning.take().is_some() {
            self.ctx.publish();
        }
    }

    /// Republishes the search's progress while it runs, a few times a second.
    fn publish_progress(&mut self) {
        let (Some(job), Some(planning)) = (&mut self.in_flight, &mut self.ctx.snapshot.planning)
        else {
            return;
        };
        let now = self.clock.now();
        let evaluated = job.progress.load(Ordering::Relaxed);
        if evaluated != planning.evaluated && now.duration_since(job.published) >= PROGRESS_PERIOD {
            planning.evaluated = evaluated;
            job.published = now;
            self.ctx.publish();
        }
    }

    fn send_job(&mut self, job: Job, pending: Pending) -> Result<(), String> {
        let id = job.id;
        self.in_flight = Some(InFlight {
            cancel: job.cancel.clone(),
            progress: job.progress.clone(),
            published: self.clock.now(),
        });
        self.ctx.snapshot.planning = Some(Planning {
            model: job.model.clone(),
            preview: job.preview,
            evaluated: 0,
            total: job.total(),
            started_unix_ms: self.clock.unix_us() / 1000,
        });
        self.ctx.publish();
        self.jobs
            .as_ref()
            .expect("the planner runs while the worker runs")
            .send(job)
            .map_err(|_| "the planner thread stopped".to_owned())?;
        self.pending = Some((id, pending));
        Ok(())
    }

    /// Carries out one command. `Err` ends the worker.
    pub(super) fn handle(&mut self, command: Command) -> Result<(), Exit> {
        match command {
            Command::Shutdown => return Err(Exit::Shutdown),
            Command::InjectPanic => {
                panic!("fault injection: cell {} asked to panic", self.ctx.cell)
            }
            Command::Control { control, by, reply } => {
                let _ = reply.send(self.control(control, &by));
            }
            Command::SetGoal { goal, by, reply } => {
                let result = self.set_goal(goal, &by);
                answer_or_fail(reply, result)?;
            }
            Command::Preview { request, reply } => match self.preview_job(request) {
                Ok(job) => self
                    .send_job(job, Pending::Preview(reply))
                    .map_err(Exit::Failed)?,
                Err(e) => {
                    let _ = reply.send(Err(e));
                }
            },
            Command::Execute {
                action,
                by,
                planned_for,
                reply,
            } => {
                let result = self.execute(action, &by, planned_for);
                answer_or_fail(reply, result)?;
            }
            Command::StartRun { id, reply } => {
                let _ = reply.send(self.start_run(id));
            }
        }
        Ok(())
    }

    fn control(&mut self, control: Control, by: &str) -> Result<(), CommandError> {
        let (event, paused, verb) = match control {
            Control::Abort => return self.abort(by, "aborted by an operator"),
            Control::Pause => (CellEventKind::Pause, true, "run paused"),
            Control::Resume => (CellEventKind::Resume, false, "run resumed"),
            // Only the supervisor's error state takes a restart; this refuses it by name.
            Control::Restart => {
                self.transition(CellEventKind::Restart)?;
                return Ok(());
            }
        };
        self.transition(event)?;
        tracing::info!(target: "audit", cell = %self.ctx.cell, by, "{verb}");
        if let Some(id) = self.run.as_ref().map(|r| r.id) {
            let record = self.ctx.shared.runs.set_paused(id, paused)?;
            self.ctx.snapshot.run = Some(record);
            self.ctx.publish();
        }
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
        tracing::info!(target: "audit", cell = %self.ctx.cell, by, volume_cm3 = goal.volume_cm3(), "goal set");
        self.keep_goal(&goal);
        let goal = Arc::new(goal);
        self.ctx.snapshot.error_mm = self.last_state.as_ref().map(|s| self.error_mm(s, &goal));
        self.ctx.snapshot.goal = Some(goal);
        self.ctx.snapshot.goal_seq += 1;
        self.ctx.snapshot.state_version += 1;
        self.ctx.publish();
        Ok(())
    }

    fn preview_job(&mut self, request: PreviewRequest) -> Result<Job, CommandError> {
        request.cem.validate()?;
        if !self.ctx.shared.models.knows(&request.model) {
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
            state_version: self.ctx.snapshot.state_version,
            state,
            goal,
            model: request.model,
            cem: request.cem,
            top: request.top,
            seed: request.seed,
            preview: true,
            cancel: Arc::default(),
            progress: Arc::default(),
        })
    }

    fn execute(
        &mut self,
        action: ScoopDump,
        by: &str,
        planned_for: Option<u64>,
    ) -> Result<ActionSummary, CommandError> {
        let now = self.ctx.snapshot.state_version;
        if let Some(planned_for) = planned_for.filter(|v| *v != now) {
            return Err(CommandError::Stale { planned_for, now });
        }
        self.cannot_act()?;
        self.ensure_recording()?;
        action
            .validate(&self.bounds)
            .map_err(|e| CommandError::Invalid {
                field: format!("action.{}", e.field),
                reason: e.to_string(),
            })?;
        // A candidate of the current preview: its planning model's prediction goes with it
        // (into the summary and the recording), as for a run's actions.
        let candidate = self
            .last_preview
            .as_ref()
            .filter(|p| planned_for == Some(p.state_version))
            .and_then(|p| {
                // Equal up to float parsing: a browser's JSON parser may round the last bit.
                let close = |a: &ScoopDump| {
                    a.to_array()
                        .iter()
                        .zip(action.to_array())
                        .all(|(x, y)| (x - y).abs() <= 1e-9 * (1.0 + x.abs()))
                };
                let c = p.candidates.iter().find(|c| close(&c.action))?;
                let predicted = c.predictions.iter().find(|m| m.0 == p.model).map(|m| m.2);
                Some((predicted, c.predictions.clone()))
            });
        let (predicted, predictions) = candidate.unwrap_or_default();
        self.transition(CellEventKind::Execute)?;
        let summary = self
            .act(
                &action,
                "operator",
                predicted,
                &predictions,
                Some(by.to_owned()),
            )
            .map_err(CommandError::Failed)?;
        self.transition(CellEventKind::Finished)?;
        Ok(summary)
    }

    /// The cell's error with spill for what it sees ([`cell_error_mm`]): the live error,
    /// each action's errors and the run history's.
    fn error_mm(&self, state: &HeightMap, goal: &HeightMap) -> f64 {
        cell_error_mm(state, goal, self.config.media.initial_volume_cm3())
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
        let goal = self.ctx.snapshot.goal.clone();
        let before = self.observe()?;
        let error_before_mm = goal.as_ref().map(|g| self.error_mm(&before, g));
        let named: Vec<(&str, &HeightMap)> = predictions
            .iter()
            .map(|(n, m, _)| (n.as_str(), m))
            .collect();
        let (_, after) = self
            .recorded()
            .act(action, model, error_before_mm, predicted_error_mm, &named)
            .map_err(|e| e.to_string())?;
        let error_after_mm = goal.as_ref().map(|g| self.error_mm(&after, g));
        self.last_state = Some(Arc::new(after));
        let summary = ActionSummary {
            index: self.ctx.snapshot.actions,
            action: *action,
            model: model.to_owned(),
            error_before_mm,
            error_after_mm,
            predicted_error_mm,
            by,
        };
        self.ctx.snapshot.actions += 1;
        self.ctx.snapshot.state_version += 1;
        self.ctx.snapshot.error_mm = error_after_mm;
        self.ctx.snapshot.last_action = Some(summary.clone());
        self.ctx.publish();
        Ok(summary)
    }

    /// Starts approved run `id`. The run book's [`crate::RunBook::start`] is the gate: a
    /// run withdrawn or aborted since its approval is refused here and never acts.
    fn start_run(&mut self, id: u64) -> Result<(), CommandError> {
        self.cannot_act()?;
        self.ensure_recording()?;
        let runs = self.ctx.shared.runs.clone();
        let record = runs.get(id).ok_or(crate::runs::RunError::NotFound(id))?;
        record.cem.validate()?;
        if !self.ctx.shared.models.knows(&record.model) {
            return Err(CommandError::UnknownModel(record.model));
        }
        let goal = self.goal()?;
        let start_run = CellEventKind::StartRun {
            total: record.actions,
        };
        // The cell's state must allow a run before anything is observed or recorded.
        self.status().next(&start_run)?;
        let start = self.observe().map_err(CommandError::Failed)?;
        let record = runs.start(id, self.error_mm(&start, &goal))?;
        self.transition(start_run)?;
        let message = format!(
            "run {}: {} actions with {}, proposed by {}",
            record.id, record.actions, record.model, record.proposed_by
        );
        self.recorded()
            .event(EventKind::RunApproved, record.approved_by.clone(), message)
            .map_err(|e| CommandError::Failed(e.to_string()))?;
        self.run = Some(ActiveRun {
            id,
            model: record.model.clone(),
            cem: record.cem.clone(),
            goal,
            start_state: start,
            rng: SimRng::seed_from_u64(record.seed),
        });
        self.ctx.snapshot.run = Some(record);
        self.ctx.publish();
        Ok(())
    }

    /// Ends the active run in the run book, with the metrics of the state it left.
    fn end_run(&mut self, outcome: RunOutcome) {
        let Some(run) = self.run.take() else {
            return;
        };
        let metrics = self.last_state.as_ref().map(|state| FinalMetrics {
            error_mm: Some(self.error_mm(state, &run.goal)),
            l1_mm: state.mean_abs_diff_mm(&run.goal),
            in_goal_mm: in_goal_error_mm(state, &run.goal),
            volume_moved_cm3: volume_moved_cm3(&run.start_state, state),
        });
        match self.ctx.shared.runs.end(run.id, outcome, metrics) {
            Ok(record) => self.ctx.snapshot.run = Some(record),
            Err(e) => tracing::error!(cell = %self.ctx.cell, "ending run {}: {e}", run.id),
        }
        self.ctx.publish();
    }

    fn abort(&mut self, by: &str, reason: &str) -> Result<(), CommandError> {
        self.transition(CellEventKind::Abort)?;
        // A plan in flight is cancelled, and dropped when it arrives.
        if matches!(self.pending, Some((_, Pending::RunStep))) {
            self.pending = None;
            self.cancel_in_flight();
        }
        let id = self.run.as_ref().map_or(0, |r| r.id);
        tracing::info!(target: "audit", cell = %self.ctx.cell, by, run = id, reason, "run aborted");
        let recorded = self.recorded().event(
            EventKind::RunAborted,
            Some(by.to_owned()),
            format!("run {id}: {reason}"),
        );
        self.end_run(RunOutcome::Aborted {
            by: by.to_owned(),
            reason: reason.to_owned(),
        });
        recorded.map_err(|e| CommandError::Failed(e.to_string()))
    }

    /// Sends the next planning job of a running, unpaused run.
    fn drive_run(&mut self) -> Result<(), String> {
        if self.pending.is_some()
            || !matches!(self.status(), CellStatus::Autonomous { paused: false, .. })
        {
            return Ok(());
        }
        let state = self.observe()?;
        let Some(run) = self.run.as_mut() else {
            return Ok(());
        };
        self.next_job += 1;
        let job = Job {
            id: self.next_job,
            state_version: self.ctx.snapshot.state_version,
            state,
            goal: run.goal.clone(),
            model: run.model.clone(),
            cem: run.cem.clone(),
            top: 1,
            seed: run.rng.next_u64(),
            preview: false,
            cancel: Arc::default(),
            progress: Arc::default(),
        };
        self.send_job(job, Pending::RunStep)
    }

    /// Takes a finished plan if one is waiting (or arrives within `wait`).
    pub(super) fn poll_planner(&mut self, wait: Option<Duration>) -> Result<(), Exit> {
        let received = match wait {
            // Only a job in flight is worth waiting for.
            Some(wait) if self.pending.is_some() => self
                .results
                .recv_timeout(wait)
                .map_err(|e| e == RecvTimeoutError::Disconnected),
            _ => self
                .results
                .try_recv()
                .map_err(|e| e == TryRecvError::Disconnected),
        };
        let result = match received {
            Ok(result) => result,
            Err(false) => return Ok(()),
            Err(true) => return Err(Exit::Failed("the planner thread stopped".into())),
        };
        let Some((id, pending)) = self.pending.take() else {
            return Ok(());
        };
        if id == result.id {
            self.in_flight = None;
            self.planning_done();
        }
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
                if let Ok(preview) = &result.outcome {
                    self.last_preview = Some(preview.clone());
                }
                let _ = reply.send(result.outcome);
                Ok(())
            }
            Pending::RunStep => self.run_step(result.outcome),
        }
    }

    /// Carries out a run's planned action.
    fn run_step(&mut self, plan: Result<PreviewResult, CommandError>) -> Result<(), Exit> {
        // Paused or aborted since the plan was asked for: drop it (a resumed run plans again
        // from the state it finds).
        if !matches!(self.status(), CellStatus::Autonomous { paused: false, .. }) {
            return Ok(());
        }
        let Some((id, model)) = self.run.as_ref().map(|r| (r.id, r.model.clone())) else {
            return Ok(());
        };
        let plan = match plan {
            Ok(plan) => plan,
            Err(e) => {
                self.end_run(RunOutcome::Failed {
                    message: e.to_string(),
                });
                return Err(Exit::Failed(format!("run step: {e}")));
            }
        };
        let candidate = &plan.candidates[0];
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
        let record: Result<RunRecord, _> = self
            .ctx
            .shared
            .runs
            .progress(id, summary.error_after_mm.unwrap_or(f64::NAN));
        match record {
            Ok(record) => self.ctx.snapshot.run = Some(record),
            Err(e) => tracing::error!(cell = %self.ctx.cell, "run {id}: {e}"),
        }
        self.transition(CellEventKind::ActionDone)
            .map_err(|e| Exit::Failed(e.to_string()))?;
        if matches!(self.status(), CellStatus::Idle) {
            self.recorded()
                .end_episode(format!("run {id} finished"))
                .map_err(|e| Exit::Failed(e.to_string()))?;
            self.end_run(RunOutcome::Finished);
        } else {
            self.ctx.publish();
        }
        Ok(())
    }

    /// Stops the planner and finishes the recording, noting a failure in it first.
    pub(super) fn finish(&mut self, failure: Option<&str>) {
        if failure.is_none() && matches!(self.status(), CellStatus::Autonomous { .. }) {
            let _ = self.abort("server", "server shutting down");
        }
        self.jobs = None;
        self.cancel_in_flight();
        if let Some(planner) = self.planner.take() {
            // The planner stops its current search within one batch and exits.
            let _ = planner.join();
        }
        let Some(mut recorded) = self.recorded.take() else {
            return;
        };
        if let Some(message) = failure {
            let _ = recorded.event(EventKind::Error, None, message.to_owned());
        }
        if let Some(path) = self.ctx.snapshot.recording.clone() {
            self.ctx.shared.disk.closed(&path);
        }
        match recorded.stop_recording() {
            None => {}
            Some(Ok(path)) => {
                tracing::info!(cell = %self.ctx.cell, recording = %path.display(), "recording finished")
            }
            Some(Err(e)) => tracing::error!(
                cell = %self.ctx.cell,
                "finishing the recording: {e} (the file is readable up to its last closed chunk)"
            ),
        }
    }
}

/// The most names [`new_recording`] tries before it gives up.
const RECORDING_NAME_TRIES: u32 = 100;

/// A new recording `cellN-<unix s>-<restart>.mcap` (`-2`, `-3`, ... appended while the name is
/// taken): never over another recording, even for two starts in one second or two servers on
/// one data dir.
fn new_recording(
    ctx: &CellContext,
    tray: &scoopnet_world::TrayConfig,
    unix_us: u64,
    restart: u32,
) -> Result<(std::path::PathBuf, Recorder), String> {
    let stem = format!("cell{}-{}-{restart}", ctx.cell, unix_us / 1_000_000);
    for k in 1..=RECORDING_NAME_TRIES {
        let name = if k == 1 {
            format!("{stem}.mcap")
        } else {
            format!("{stem}-{k}.mcap")
        };
        let path = ctx.shared.disk.dir().join(name);
        match Recorder::create_new(&path, ctx.cell, tray, ctx.options.recorder.clone()) {
            Ok(recorder) => return Ok((path, recorder)),
            Err(e) if e.already_exists() => continue,
            Err(e) => return Err(format!("starting the recording: {e}")),
        }
    }
    Err(format!(
        "starting the recording: {RECORDING_NAME_TRIES} names taken for {stem}"
    ))
}

/// Sends a command's answer; a `Failed` answer also ends the worker (the cell goes to error).
fn answer_or_fail<T>(reply: Reply<T>, result: Result<T, CommandError>) -> Result<(), Exit> {
    let failed = match &result {
        Err(CommandError::Failed(message)) => Some(message.clone()),
        _ => None,
    };
    let _ = reply.send(result);
    failed.map_or(Ok(()), |message| Err(Exit::Failed(message)))
}
