//! The cell thread's state while the cell is up: it takes commands between camera frames,
//! streams each frame, hands CEM jobs to the planner thread and carries out the actions of a
//! run. The one place a cell acts ([`Worker::act`]).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender, TryRecvError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use scoopnet_goals::{GoalGrid, RegionChoice, validate_goal};
use scoopnet_planner::ActionSpace;
use scoopnet_planner::metrics::{
    cell_error_mm, error_with_spill_mm, in_goal_error_mm, missing_media_cm3, volume_moved_cm3,
};
use scoopnet_recording::EventKind;
use scoopnet_world::clock::Clock;
use scoopnet_world::files::{Access, write_atomic};
use scoopnet_world::{
    ActionBounds, Goal, HeightMap, Region, ScoopDump, SimConfig, SimRng, TrayGrid,
};

use super::command::{Command, Reply};
use super::context::CellContext;
use super::planner::{Job, JobResult, run_planner};
use super::{
    ActionSummary, CommandError, Control, LiveFrame, Planning, PreviewRequest, PreviewResult,
};
use crate::link::{CellLink, LiveCapture, RecordingState};
use crate::runs::{FinalMetrics, FinalTray, RunOutcome, RunRecord};
use crate::session::CellSessionError;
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
    goal: Arc<Goal>,
    start_state: Arc<HeightMap>,
    rng: SimRng,
}

pub(super) struct Worker<'s> {
    ctx: &'s mut CellContext,
    clock: Arc<dyn Clock>,
    link: Option<Box<dyn CellLink>>,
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
    /// While the link is down: the state the cell returns to when it is back (a run comes
    /// back paused).
    disconnected_from: Option<CellStatus>,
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

impl<'s> Worker<'s> {
    /// Opens the source into a new recording and starts the planner thread.
    pub(super) fn start(ctx: &'s mut CellContext, restart: u32) -> Result<Self, String> {
        let clock = ctx.options.clock.clone();
        let (link, config) = ctx.source.open_link(ctx, restart)?;
        let space = ActionSpace::for_config(&config);
        let bounds = space.bounds;
        let (jobs, job_rx) = mpsc::channel();
        let (result_tx, results) = mpsc::channel();
        let models = ctx.shared.models.clone();
        let media_cm3 = config.media.initial_volume_cm3();
        let planner = std::thread::Builder::new()
            .name(format!("cell{}-planner", ctx.cell))
            .spawn(move || run_planner(models, space, media_cm3, job_rx, result_tx))
            .map_err(|e| format!("starting the planner thread: {e}"))?;
        tracing::info!(cell = %ctx.cell, source = ctx.source.label(), "cell started");
        let now = clock.now();
        let mut worker = Self {
            ctx,
            clock,
            link: Some(link),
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
            disconnected_from: None,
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
        // A goal kept before goals had regions is judged over the whole tray, as it was.
        let grid = TrayGrid::new(&self.config.tray);
        let parsed = serde_json::from_str::<GoalGrid>(&text)
            .map_err(|e| e.to_string())
            .and_then(|g| {
                g.into_goal(&self.config, |_| Region::floor(&grid))
                    .map_err(|e| e.to_string())
            });
        match parsed {
            Ok(goal) => {
                tracing::info!(cell = %self.ctx.cell, volume_cm3 = goal.map.volume_cm3(), region = %goal.region.describe(&grid), "goal restored from {}", path.display());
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
    fn keep_goal(&self, goal: &Goal) {
        let Some(path) = self.goal_file() else {
            return;
        };
        let written = serde_json::to_vec(&GoalGrid::from_goal(goal))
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

    /// Once a frame: the link keeps its recording going (where the cell records), and the
    /// snapshot says where it stands. A run is aborted when recording stops.
    fn maintain_recording(&mut self) {
        let goal = self.ctx.snapshot.goal.clone();
        let state = self.link().maintain_recording(goal.as_deref());
        let RecordingState { file, stopped } = state;
        if file == self.ctx.snapshot.recording && stopped == self.ctx.snapshot.recording_stopped {
            return;
        }
        if let Some(reason) = &stopped
            && self.run.is_some()
            && matches!(self.status(), CellStatus::Autonomous { .. })
        {
            let _ = self.abort("server", &format!("recording stopped: {reason}"));
        }
        self.ctx.snapshot.recording = file;
        self.ctx.snapshot.recording_stopped = stopped;
        self.ctx.publish();
    }

    /// Refuses to act while the cell does not record.
    fn ensure_recording(&self) -> Result<(), CommandError> {
        match &self.ctx.snapshot.recording_stopped {
            Some(reason) => Err(CommandError::NotRecording(reason.clone())),
            None => Ok(()),
        }
    }

    fn link(&mut self) -> &mut dyn CellLink {
        self.link
            .as_deref_mut()
            .expect("the link is open while the worker runs")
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
        let paced_by_cell = self.camera_tick().map_err(Exit::Failed)?;
        self.maintain_recording();
        self.drive_run().map_err(Exit::Failed)?;
        let period = Duration::from_secs_f64(1.0 / self.ctx.options.fps.clamp(0.1, 240.0));
        let now = self.clock.now();
        if paced_by_cell {
            // A cell with its own camera clock (an agent): look again a little before its next
            // frame is due, and take it the moment it arrives, not up to a period later.
            self.next_frame = now + period.mul_f64(0.8);
            return Ok(());
        }
        // Skip frames that were missed rather than bursting to catch up.
        self.next_frame += period;
        if self.next_frame < now {
            self.next_frame = now + period;
        }
        Ok(())
    }

    /// One live frame, published. `Ok(true)`: it came from a cell with its own camera clock.
    fn camera_tick(&mut self) -> Result<bool, String> {
        let width = self.ctx.options.depth_preview_width;
        let capture = match self.link().live_frame(width) {
            Ok(Some(capture)) => capture,
            Ok(None) => return Ok(false),
            Err(CellSessionError::Disconnected(reason)) => {
                self.link_lost(&reason);
                return Ok(false);
            }
            Err(e) => return Err(e.to_string()),
        };
        if self.disconnected_from.is_some() {
            self.link_back();
        }
        let LiveCapture {
            depth,
            height_map: map,
            captured_unix_us,
        } = capture;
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
            captured_unix_us: captured_unix_us.unwrap_or_else(|| self.clock.unix_us()),
            depth,
            height_map: map,
        };
        let paced_by_cell = captured_unix_us.is_some();
        self.ctx.live.send_replace(Some(Arc::new(live)));
        Ok(paced_by_cell)
    }

    /// A fused state estimate (recorded), kept as the cell's latest state.
    fn observe(&mut self) -> Result<Arc<HeightMap>, CommandError> {
        let observed = self.link().observe();
        let state = Arc::new(self.linked(observed)?);
        self.last_state = Some(state.clone());
        Ok(state)
    }

    /// A link call's result as a command's: a dropped link marks the cell disconnected and
    /// is [`CommandError::Disconnected`] (the cell stays up); anything else is the cell's
    /// failure.
    fn linked<T>(&mut self, result: Result<T, CellSessionError>) -> Result<T, CommandError> {
        match result {
            Ok(value) => Ok(value),
            Err(CellSessionError::Disconnected(reason)) => {
                self.link_lost(&reason);
                Err(CommandError::Disconnected(reason))
            }
            Err(CellSessionError::Remote(message)) => Err(CommandError::Failed(message)),
            Err(e) => Err(CommandError::Failed(e.to_string())),
        }
    }

    /// The link went down: the cell is `disconnected` until it is back; a live run is paused
    /// (an operator resumes it), a preview in flight is dropped.
    fn link_lost(&mut self, reason: &str) {
        if self.disconnected_from.is_some() {
            return;
        }
        let from = match self.status().clone() {
            CellStatus::Autonomous { done, total, .. } => {
                if let Some(id) = self.run.as_ref().map(|r| r.id) {
                    match self.ctx.shared.runs.set_paused(id, true) {
                        Ok(record) => self.ctx.snapshot.run = Some(record),
                        Err(e) => tracing::error!(cell = %self.ctx.cell, "pausing run {id}: {e}"),
                    }
                }
                if matches!(self.pending, Some((_, Pending::RunStep))) {
                    self.pending = None;
                    self.cancel_in_flight();
                }
                CellStatus::Autonomous {
                    done,
                    total,
                    paused: true,
                }
            }
            CellStatus::Disconnected { .. } | CellStatus::Error { .. } => return,
            _ => CellStatus::Idle,
        };
        tracing::warn!(target: "audit", cell = %self.ctx.cell, reason, "cell disconnected");
        self.disconnected_from = Some(from);
        self.ctx.snapshot.status = CellStatus::Disconnected {
            message: reason.to_owned(),
        };
        self.ctx.publish();
    }

    /// The link is back: the cell is where it was (a run stays paused until an operator
    /// resumes it). What the cell did while away is unknown, so every plan made before is
    /// stale.
    fn link_back(&mut self) {
        let Some(status) = self.disconnected_from.take() else {
            return;
        };
        tracing::info!(target: "audit", cell = %self.ctx.cell, "cell connected again");
        self.ctx.snapshot.status = status;
        self.ctx.snapshot.state_version += 1;
        self.ctx.publish();
    }

    fn goal(&self) -> Result<Arc<Goal>, CommandError> {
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

    fn set_goal(&mut self, goal: Goal, by: &str) -> Result<(), CommandError> {
        if matches!(self.status(), CellStatus::Autonomous { .. }) {
            return Err(CommandError::Transition(TransitionError {
                state: self.status().name(),
                event: "change the goal".into(),
            }));
        }
        validate_goal(&self.config, &goal.map).map_err(|e| CommandError::Invalid {
            field: format!("goal.{}", e.field),
            reason: e.reason,
        })?;
        RegionChoice::Cells(goal.region.clone())
            .resolve(&self.config, &goal.map)
            .map_err(|e| CommandError::Invalid {
                field: format!("goal.{}", e.field),
                reason: e.reason,
            })?;
        let recorded = self.link().set_goal(&goal, Some(by.to_owned()));
        self.linked(recorded)?;
        tracing::info!(target: "audit", cell = %self.ctx.cell, by, volume_cm3 = goal.map.volume_cm3(), region_cells = goal.region.len(), "goal set");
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
        let state = match self.observe() {
            Ok(state) => state,
            Err(e) => {
                // Refused, not stuck: a cell that could not observe is not previewing.
                if !matches!(e, CommandError::Disconnected(_)) {
                    let _ = self.transition(CellEventKind::Finished);
                }
                return Err(e);
            }
        };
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
        let summary = self.act(
            &action,
            "operator",
            predicted,
            &predictions,
            Some(by.to_owned()),
        )?;
        self.transition(CellEventKind::Finished)?;
        Ok(summary)
    }

    /// The cell's error with spill for what it sees ([`cell_error_mm`]): the live error,
    /// each action's errors and the run history's.
    fn error_mm(&self, state: &HeightMap, goal: &Goal) -> f64 {
        cell_error_mm(state, goal, self.config.media.initial_volume_cm3())
    }

    /// Observes, acts, observes: the one place actions happen. An action whose link drops
    /// before the answer is [`CommandError::Disconnected`], with what is known of it; it is
    /// never sent again.
    fn act(
        &mut self,
        action: &ScoopDump,
        model: &str,
        predicted_error_mm: Option<f64>,
        predictions: &[(String, HeightMap, f64)],
        by: Option<String>,
    ) -> Result<ActionSummary, CommandError> {
        let goal = self.ctx.snapshot.goal.clone();
        let before = self.observe()?;
        let error_before_mm = goal.as_ref().map(|g| self.error_mm(&before, g));
        let named: Vec<(&str, &HeightMap)> = predictions
            .iter()
            .map(|(n, m, _)| (n.as_str(), m))
            .collect();
        let acted = self
            .link()
            .act(action, model, error_before_mm, predicted_error_mm, &named);
        let after = self.linked(acted)?;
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
        let start = self.observe()?;
        let record = runs.start(id, self.error_mm(&start, &goal))?;
        self.transition(start_run)?;
        let message = format!(
            "run {}: {} actions with {}, proposed by {}",
            record.id, record.actions, record.model, record.proposed_by
        );
        let recorded =
            self.link()
                .event(EventKind::RunApproved, record.approved_by.clone(), message);
        self.linked(recorded)?;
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
            tray_error_mm: Some(error_with_spill_mm(
                state,
                &run.goal.map,
                missing_media_cm3(state, self.config.media.initial_volume_cm3()),
            )),
            l1_mm: state.mean_abs_diff_mm(&run.goal.map),
            in_goal_mm: in_goal_error_mm(state, &run.goal.map),
            volume_moved_cm3: volume_moved_cm3(&run.start_state, state),
        });
        if let Some(state) = &self.last_state {
            let tray = FinalTray {
                tray: GoalGrid::from_map(state),
                goal: GoalGrid::from_goal(&run.goal),
            };
            if let Err(e) = self.ctx.shared.runs.keep_final_tray(run.id, &tray) {
                tracing::warn!(cell = %self.ctx.cell, "keeping run {}'s final tray: {e}", run.id);
            }
        }
        match self.ctx.shared.runs.end(run.id, outcome, metrics) {
            Ok(record) => self.ctx.snapshot.run = Some(record),
            Err(e) => tracing::error!(cell = %self.ctx.cell, "ending run {}: {e}", run.id),
        }
        self.ctx.publish();
    }

    fn abort(&mut self, by: &str, reason: &str) -> Result<(), CommandError> {
        // A disconnected cell's paused run can be aborted: it comes back idle.
        match &self.disconnected_from {
            Some(from) => {
                let next = from.next(&CellEventKind::Abort)?;
                self.disconnected_from = Some(next);
            }
            None => self.transition(CellEventKind::Abort)?,
        }
        // A plan in flight is cancelled, and dropped when it arrives.
        if matches!(self.pending, Some((_, Pending::RunStep))) {
            self.pending = None;
            self.cancel_in_flight();
        }
        let id = self.run.as_ref().map_or(0, |r| r.id);
        tracing::info!(target: "audit", cell = %self.ctx.cell, by, run = id, reason, "run aborted");
        let recorded = self.link().event(
            EventKind::RunAborted,
            Some(by.to_owned()),
            format!("run {id}: {reason}"),
        );
        self.end_run(RunOutcome::Aborted {
            by: by.to_owned(),
            reason: reason.to_owned(),
        });
        match self.linked(recorded) {
            // The run ends here; the cell's recording misses the event.
            Err(CommandError::Disconnected(_)) => Ok(()),
            other => other,
        }
    }

    /// Sends the next planning job of a running, unpaused run.
    fn drive_run(&mut self) -> Result<(), String> {
        if self.pending.is_some()
            || !matches!(self.status(), CellStatus::Autonomous { paused: false, .. })
        {
            return Ok(());
        }
        let state = match self.observe() {
            Ok(state) => state,
            Err(CommandError::Disconnected(_)) => return Ok(()),
            Err(e) => return Err(e.to_string()),
        };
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
        let summary = match self.act(
            &candidate.action,
            &model,
            predicted,
            &candidate.predictions,
            None,
        ) {
            Ok(summary) => summary,
            // The run is paused (see `link_lost`); the action is not sent again.
            Err(CommandError::Disconnected(reason)) => {
                tracing::error!(cell = %self.ctx.cell, run = id, "the run's action failed: {reason}");
                return Ok(());
            }
            Err(e) => return Err(Exit::Failed(e.to_string())),
        };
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
            let recorded =
                self.link()
                    .event(EventKind::EpisodeEnd, None, format!("run {id} finished"));
            self.end_run(RunOutcome::Finished);
            match self.linked(recorded) {
                Ok(()) | Err(CommandError::Disconnected(_)) => {}
                Err(e) => return Err(Exit::Failed(e.to_string())),
            }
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
        if let Some(mut link) = self.link.take() {
            link.finish(failure);
        }
    }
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
