//! One cell, observed and recorded: the loop a data-collection run or the server drives.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use scoopnet_perception::{Perceiver, PerceptionError};
use scoopnet_recording::{ActionRecord, CellEvent, EventKind, Recorder, RecordingError};
use scoopnet_world::{Cell, CellError, DepthFrame, Executed, Goal, HeightMap, ScoopDump};

/// Why a step of a recorded cell failed. The recording keeps everything written before it.
#[derive(Debug, thiserror::Error)]
pub enum CellSessionError {
    #[error(transparent)]
    Cell(#[from] CellError),
    #[error(transparent)]
    Perception(#[from] PerceptionError),
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// The cell acts only while it records (see [`RecordedCell::stop_recording`]).
    #[error("the cell is not recording, so it does not act")]
    NotRecording,
    /// The link to a cell on another machine is down (see [`crate::CellLink`]).
    #[error("the cell is disconnected: {0}")]
    Disconnected(String),
    /// A cell on another machine refused or failed a request; its message.
    #[error("{0}")]
    Remote(String),
    /// A goal could not be made (a collection run's random goal, say); the reason.
    #[error("goal: {0}")]
    Goal(String),
}

/// How a recorded cell observes.
#[derive(Debug, Clone)]
pub struct SessionOptions {
    /// Depth frames fused into one state estimate (all are recorded). Default 3.
    pub frames_per_estimate: usize,
    /// Live frames streamed between actions (recorded at the recorder's live rate). Default
    /// 30, one second of a 30 Hz camera.
    pub live_frames_per_action: usize,
    /// Added to the cell's frame clock to give log times (ns since the Unix epoch).
    pub epoch_ns: u64,
    /// Pace frames at the camera's rate in wall-clock time (a simulator otherwise runs as fast
    /// as it can).
    pub realtime_fps: Option<f64>,
}

impl Default for SessionOptions {
    fn default() -> Self {
        Self {
            frames_per_estimate: 3,
            live_frames_per_action: 30,
            epoch_ns: 0,
            realtime_fps: None,
        }
    }
}

/// A cell with perception and a recorder.
pub struct RecordedCell<C: Cell> {
    cell: C,
    perceiver: Perceiver,
    /// `None` while recording is stopped (a full disk or budget): the cell still streams.
    recorder: Option<Recorder>,
    options: SessionOptions,
    episode: u32,
    index: u32,
    last_time_ns: u64,
    started: Instant,
    frames: u64,
}

impl<C: Cell> RecordedCell<C> {
    /// Starts recording `cell`: its calibration goes out first.
    pub fn new(
        cell: C,
        recorder: Recorder,
        options: SessionOptions,
    ) -> Result<Self, CellSessionError> {
        let mut recorded = Self::without_recording(cell, options);
        recorded.start_recording(recorder, None)?;
        Ok(recorded)
    }

    /// A cell that streams and perceives but does not record (nor act) until
    /// [`RecordedCell::start_recording`].
    pub fn without_recording(cell: C, options: SessionOptions) -> Self {
        let perceiver = Perceiver::new(&cell.calibration(), &cell.tray_config());
        Self {
            cell,
            perceiver,
            recorder: None,
            last_time_ns: options.epoch_ns,
            options,
            episode: 0,
            index: 0,
            started: Instant::now(),
            frames: 0,
        }
    }

    pub fn cell(&self) -> &C {
        &self.cell
    }

    pub fn cell_mut(&mut self) -> &mut C {
        &mut self.cell
    }

    pub fn episode(&self) -> u32 {
        self.episode
    }

    /// Log time of the latest frame, ns.
    pub fn now_ns(&self) -> u64 {
        self.last_time_ns
    }

    fn frame(&mut self) -> Result<(DepthFrame, u64), CellSessionError> {
        let frame = self.cell.depth_frame()?;
        self.frames += 1;
        if let Some(fps) = self.options.realtime_fps {
            let due = self.started + Duration::from_secs_f64(self.frames as f64 / fps);
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
        }
        let t = self.options.epoch_ns + frame.timestamp_ns;
        self.last_time_ns = self.last_time_ns.max(t);
        if let Some(r) = self.recorder.as_mut() {
            r.tick()?;
        }
        Ok((frame, self.last_time_ns))
    }

    /// Fuses a few frames into a state estimate, recording the frames and the estimate.
    pub fn observe(&mut self) -> Result<HeightMap, CellSessionError> {
        let mut frames = Vec::with_capacity(self.options.frames_per_estimate);
        for _ in 0..self.options.frames_per_estimate.max(1) {
            let (frame, t) = self.frame()?;
            if let Some(r) = self.recorder.as_mut() {
                r.depth(&frame, t)?;
            }
            frames.push(frame);
        }
        let map = self.perceiver.perceive(&frames)?.height_map;
        if let Some(r) = self.recorder.as_mut() {
            r.height_map(&map, self.last_time_ns)?;
        }
        Ok(map)
    }

    /// Streams the live camera for a while (recorded at the live rate).
    pub fn stream(&mut self, frames: usize) -> Result<(), CellSessionError> {
        for _ in 0..frames {
            let (frame, t) = self.frame()?;
            if let Some(r) = self.recorder.as_mut() {
                r.live_depth(&frame, t)?;
            }
        }
        Ok(())
    }

    /// One live camera frame (recorded at the recorder's live rate) and what perception makes
    /// of it on its own: the server's 30 Hz stream.
    pub fn live_frame(&mut self) -> Result<(DepthFrame, HeightMap), CellSessionError> {
        let (frame, t) = self.frame()?;
        if let Some(r) = self.recorder.as_mut() {
            r.live_depth(&frame, t)?;
        }
        let map = self
            .perceiver
            .perceive(std::slice::from_ref(&frame))?
            .height_map;
        Ok((frame, map))
    }

    /// Sets a new goal outside an episode start (an operator's), recording it.
    pub fn set_goal(&mut self, goal: &Goal, by: Option<String>) -> Result<(), CellSessionError> {
        let t = self.last_time_ns;
        if let Some(r) = self.recorder.as_mut() {
            r.goal(goal, t)?;
        }
        self.event(EventKind::GoalSet, by, "goal set".to_owned())
    }

    /// Resets the tray (on a simulator) and starts episode `episode` towards `goal`; returns
    /// the first state estimate.
    pub fn start_episode(
        &mut self,
        episode: u32,
        goal: &Goal,
        reset: bool,
    ) -> Result<HeightMap, CellSessionError> {
        if reset {
            self.cell.reset_episode()?;
        }
        self.episode = episode;
        self.index = 0;
        let t = self.last_time_ns;
        self.event(EventKind::EpisodeStart, None, format!("episode {episode}"))?;
        if let Some(r) = self.recorder.as_mut() {
            r.goal(goal, t)?;
        }
        self.event(EventKind::GoalSet, None, "goal set".to_owned())?;
        self.observe()
    }

    /// Records an event in the cell's recording (made durable at once).
    pub fn event(
        &mut self,
        kind: EventKind,
        by: Option<String>,
        message: String,
    ) -> Result<(), CellSessionError> {
        let event = CellEvent {
            kind,
            episode: self.episode,
            by,
            message,
        };
        if let Some(r) = self.recorder.as_mut() {
            r.event(&event, self.last_time_ns)?;
        }
        Ok(())
    }

    /// Records the chosen action and the models' predictions for it, executes it, observes the
    /// state after the scoop (where the cell can) and after the whole action, and closes the
    /// chunk. Returns what the cell reported and the new state estimate.
    pub fn act(
        &mut self,
        action: &ScoopDump,
        model: &str,
        error_before_mm: Option<f64>,
        predicted_error_mm: Option<f64>,
        predictions: &[(&str, &HeightMap)],
    ) -> Result<(Executed, HeightMap), CellSessionError> {
        self.act_proposed(
            action,
            model,
            None,
            error_before_mm,
            predicted_error_mm,
            predictions,
        )
    }

    /// [`act`](Self::act), recording which CEM sampler proposed the action
    /// ([`ActionRecord::proposer`]).
    pub fn act_proposed(
        &mut self,
        action: &ScoopDump,
        model: &str,
        proposer: Option<&str>,
        error_before_mm: Option<f64>,
        predicted_error_mm: Option<f64>,
        predictions: &[(&str, &HeightMap)],
    ) -> Result<(Executed, HeightMap), CellSessionError> {
        if self.recorder.is_none() {
            return Err(CellSessionError::NotRecording);
        }
        let t = self.last_time_ns;
        for (name, map) in predictions {
            if let Some(r) = self.recorder.as_mut() {
                r.prediction(name, map, t)?;
            }
        }
        let record = ActionRecord {
            episode: self.episode,
            index: self.index,
            action: *action,
            model: model.to_owned(),
            error_before_mm,
            predicted_error_mm,
            proposer: proposer.map(str::to_owned),
        };
        if let Some(r) = self.recorder.as_mut() {
            r.action(&record, t)?;
        }
        let executed = match self.cell.execute(action) {
            Ok(e) => e,
            Err(e) => {
                self.event(
                    EventKind::Error,
                    None,
                    format!("action {}: {e}", self.index),
                )?;
                return Err(e.into());
            }
        };
        if let Some(frame) = &executed.after_scoop_frame {
            let t = (self.options.epoch_ns + frame.timestamp_ns).max(self.last_time_ns);
            self.last_time_ns = t;
            if let Some(r) = self.recorder.as_mut() {
                r.depth(frame, t)?;
            }
            let map = self
                .perceiver
                .perceive(std::slice::from_ref(frame))?
                .height_map;
            if let Some(r) = self.recorder.as_mut() {
                r.after_scoop(&map, t)?;
            }
        }
        self.stream(self.options.live_frames_per_action)?;
        let state = self.observe()?;
        if let Some(r) = self.recorder.as_mut() {
            r.close_chunk()?;
        }
        self.index += 1;
        Ok((executed, state))
    }

    pub fn end_episode(&mut self, message: String) -> Result<(), CellSessionError> {
        self.event(EventKind::EpisodeEnd, None, message)
    }

    /// Finishes the recording (summary and indexes) and hands back the cell.
    pub fn finish(mut self) -> Result<(C, PathBuf), CellSessionError> {
        let recorder = self.recorder.take().ok_or(CellSessionError::NotRecording)?;
        let path = recorder.finish()?;
        Ok((self.cell, path))
    }

    /// Whether the cell records (and so may act).
    pub fn is_recording(&self) -> bool {
        self.recorder.is_some()
    }

    /// The file being written, while recording.
    pub fn recording_path(&self) -> Option<&Path> {
        self.recorder.as_ref().map(|r| r.path())
    }

    /// Finishes the current recording and goes on without one: the camera still streams and
    /// perception still runs, but [`RecordedCell::act`] refuses. `None` if it was not
    /// recording; the path, or why finishing failed (the file stays readable up to its last
    /// closed chunk), otherwise.
    pub fn stop_recording(&mut self) -> Option<Result<PathBuf, RecordingError>> {
        self.recorder.take().map(Recorder::finish)
    }

    /// Records into `recorder` from here on (finishing any current recording first): the
    /// calibration goes out first, then `goal` where the cell has one, so that every file
    /// stands on its own. Returns the finished previous recording, if any.
    pub fn start_recording(
        &mut self,
        mut recorder: Recorder,
        goal: Option<&Goal>,
    ) -> Result<Option<PathBuf>, CellSessionError> {
        let previous = self.stop_recording().transpose()?;
        let t = self.last_time_ns;
        recorder.calibration(&self.cell.calibration(), t)?;
        if let Some(goal) = goal {
            recorder.goal(goal, t)?;
        }
        recorder.close_chunk()?;
        self.recorder = Some(recorder);
        Ok(previous)
    }
}
