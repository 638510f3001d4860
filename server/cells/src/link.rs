//! What the cell runtime drives: a [`CellLink`], a cell that perceives and records where its
//! camera is. [`LocalLink`] is a [`Cell`] in this process (the simulator, a replay, a driver)
//! with perception and a recorder on this machine's recordings disk; a cell agent on another
//! machine is the same interface over the network (`scoopnet-link`'s `RemoteLink`), recording
//! on its own disk, so that a network outage loses nothing.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use scoopnet_world::clock::Clock;

use scoopnet_recording::{EventKind, Recorder, RecorderOptions};
use scoopnet_world::{Cell, CellError, CellId, Goal, HeightMap, ScoopDump, TrayConfig};
use serde::{Deserialize, Serialize};

use crate::disk::RecordingsDisk;
use crate::runtime::DepthPreview;
use crate::session::{CellSessionError, RecordedCell};

/// Where a cell's recording stands, as the cell that writes it reports it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RecordingState {
    /// The file being written (a path on the machine that writes it).
    pub file: Option<PathBuf>,
    /// Why the cell does not record (and so does not act), when it does not.
    pub stopped: Option<String>,
}

/// One live camera frame as a link delivers it.
#[derive(Debug, Clone)]
pub struct LiveCapture {
    /// The depth image, subsampled.
    pub depth: DepthPreview,
    /// What perception makes of this one frame.
    pub height_map: HeightMap,
    /// When the cell captured it, µs since the Unix epoch, where the cell says (a remote
    /// agent's clock); `None`: now.
    pub captured_unix_us: Option<u64>,
}

/// A cell as the runtime drives it: live frames, fused state estimates, goals, events and
/// actions, each recorded by the cell where the data is born.
///
/// Errors: [`CellSessionError::Disconnected`] means the link is down (the runtime shows the
/// cell `disconnected` and tries again every frame); any other error is the cell's failure.
pub trait CellLink: Send {
    /// The tray the cell's height-maps describe.
    fn tray_config(&self) -> TrayConfig;

    /// The next live frame, its depth image subsampled to at most `preview_width`; `None`
    /// when none has arrived yet (a remote cell's frames come at its own pace).
    fn live_frame(&mut self, preview_width: usize)
    -> Result<Option<LiveCapture>, CellSessionError>;

    /// A fused state estimate (recorded).
    fn observe(&mut self) -> Result<HeightMap, CellSessionError>;

    /// Records a new goal (an operator's).
    fn set_goal(&mut self, goal: &Goal, by: Option<String>) -> Result<(), CellSessionError>;

    /// Records an event.
    fn event(
        &mut self,
        kind: EventKind,
        by: Option<String>,
        message: String,
    ) -> Result<(), CellSessionError>;

    /// Records the action and its predictions, executes it and returns the state estimate
    /// after it.
    fn act(
        &mut self,
        action: &ScoopDump,
        model: &str,
        error_before_mm: Option<f64>,
        predicted_error_mm: Option<f64>,
        predictions: &[(&str, &HeightMap)],
    ) -> Result<HeightMap, CellSessionError>;

    /// Once a frame: keeps the recording going (opening, rotating and stopping files by the
    /// disk's policy where the cell records; `goal` goes into each new file) and says where it
    /// stands.
    fn maintain_recording(&mut self, goal: Option<&Goal>) -> RecordingState;

    /// The cell is going away (`failure`: why): the failure goes into the recording, and a
    /// local recording is finished.
    fn finish(&mut self, failure: Option<&str>);
}

/// How often a cell that cannot record tries again.
const RECORDING_RETRY: Duration = Duration::from_secs(10);

/// How many frames pass between checks of the open recording's size.
const SIZE_CHECK_FRAMES: u64 = 30;

/// The most names [`LocalLink`] tries for a new recording before it gives up.
const RECORDING_NAME_TRIES: u32 = 100;

/// Reopens a replay from its start when it runs out (a replay plays in a loop).
pub type Reopen = Box<dyn FnMut() -> Result<Box<dyn Cell>, String> + Send>;

/// A [`Cell`] on this machine with perception and a recorder: it opens, rotates and
/// finishes its own files on the shared [`RecordingsDisk`], `cellN-<unix s>-<restart>.mcap`.
pub struct LocalLink {
    recorded: RecordedCell<Box<dyn Cell>>,
    cell: CellId,
    disk: Arc<RecordingsDisk>,
    options: RecorderOptions,
    /// Which (re)start of the cell this is, for recording names.
    restart: u32,
    clock: Arc<dyn Clock>,
    state: RecordingState,
    /// When the open recording was started (it rotates after the policy's time).
    since: Instant,
    /// While not recording: when to try again.
    next_try: Instant,
    frames: u64,
    reopen: Option<Reopen>,
}

impl LocalLink {
    /// `clock` times rotations and retries and names the files. Nothing is recorded until
    /// the first [`CellLink::maintain_recording`].
    pub fn new(
        recorded: RecordedCell<Box<dyn Cell>>,
        cell: CellId,
        disk: Arc<RecordingsDisk>,
        options: RecorderOptions,
        restart: u32,
        clock: Arc<dyn Clock>,
    ) -> Self {
        let now = clock.now();
        Self {
            recorded,
            cell,
            disk,
            options,
            restart,
            clock,
            state: RecordingState::default(),
            since: now,
            next_try: now,
            frames: 0,
            reopen: None,
        }
    }

    /// A replay: reopened from its start when it runs out.
    pub fn looping(mut self, reopen: Reopen) -> Self {
        self.reopen = Some(reopen);
        self
    }

    /// The disk this cell records on.
    pub fn disk(&self) -> &Arc<RecordingsDisk> {
        &self.disk
    }

    /// The cell itself (an agent resets its simulator through it).
    pub fn cell_mut(&mut self) -> &mut Box<dyn Cell> {
        self.recorded.cell_mut()
    }

    /// The cell's camera calibration.
    pub fn calibration(&self) -> scoopnet_world::CameraCalibration {
        self.recorded.cell().calibration()
    }

    /// Stops recording (and so acting) for `reason`; it tries again after a while.
    pub fn stop_recording(&mut self, reason: String) {
        if let Some(finished) = self.recorded.stop_recording() {
            if let Some(path) = &self.state.file {
                self.disk.closed(path);
            }
            if let Err(e) = finished {
                tracing::error!(cell = %self.cell, "finishing the recording: {e} (the file is readable up to its last closed chunk)");
            }
        }
        tracing::error!(cell = %self.cell, "recording stopped: {reason}");
        self.state = RecordingState {
            file: None,
            stopped: Some(reason),
        };
        self.next_try = self.clock.now() + RECORDING_RETRY;
    }

    /// Starts a new recording (finishing the open one, if any).
    fn open_recording(&mut self, goal: Option<&Goal>) -> Result<(), String> {
        let (path, recorder) = self.new_recording()?;
        self.disk.opened(&path);
        let previous = match self.recorded.start_recording(recorder, goal) {
            Ok(previous) => previous,
            Err(e) => {
                self.disk.closed(&path);
                // Nothing worth keeping was written (a full disk, say): no empty file is left
                // behind for each retry.
                let _ = std::fs::remove_file(&path);
                return Err(format!("starting the recording {}: {e}", path.display()));
            }
        };
        if let Some(previous) = previous {
            self.disk.closed(&previous);
            tracing::info!(cell = %self.cell, recording = %previous.display(), "recording finished");
        }
        tracing::info!(cell = %self.cell, recording = %path.display(), "recording started");
        self.since = self.clock.now();
        self.state = RecordingState {
            file: Some(path),
            stopped: None,
        };
        Ok(())
    }

    /// A new recording `cellN-<unix s>-<restart>.mcap` (`-2`, `-3`, ... appended while the
    /// name is taken): never over another recording, even for two starts in one second or two
    /// servers on one data dir.
    fn new_recording(&self) -> Result<(PathBuf, Recorder), String> {
        let tray = self.recorded.cell().tray_config();
        let stem = format!(
            "cell{}-{}-{}",
            self.cell,
            self.clock.unix_us() / 1_000_000,
            self.restart
        );
        for k in 1..=RECORDING_NAME_TRIES {
            let name = if k == 1 {
                format!("{stem}.mcap")
            } else {
                format!("{stem}-{k}.mcap")
            };
            let path = self.disk.dir().join(name);
            match Recorder::create_new(&path, self.cell, &tray, self.options.clone()) {
                Ok(recorder) => return Ok((path, recorder)),
                Err(e) if e.already_exists() => continue,
                Err(e) => {
                    // The name was free (the file is created exclusively), so whatever is
                    // there now is this attempt's: a header cut short by a full disk.
                    let _ = std::fs::remove_file(&path);
                    return Err(format!("starting the recording: {e}"));
                }
            }
        }
        Err(format!(
            "starting the recording: {RECORDING_NAME_TRIES} names taken for {stem}"
        ))
    }

    /// A failed write stops recording, not the cell.
    fn recorded_or_stop<T>(
        &mut self,
        result: Result<T, CellSessionError>,
    ) -> Result<Option<T>, CellSessionError> {
        match result {
            Ok(value) => Ok(Some(value)),
            Err(CellSessionError::Recording(e)) => {
                self.stop_recording(format!("writing the recording failed: {e}"));
                Ok(None)
            }
            Err(e) => Err(e),
        }
    }
}

impl CellLink for LocalLink {
    fn tray_config(&self) -> TrayConfig {
        self.recorded.cell().tray_config()
    }

    fn live_frame(
        &mut self,
        preview_width: usize,
    ) -> Result<Option<LiveCapture>, CellSessionError> {
        loop {
            let frame = match self.recorded.live_frame() {
                Err(CellSessionError::Cell(CellError::Exhausted)) if self.reopen.is_some() => {
                    let reopen = self.reopen.as_mut().expect("checked");
                    let cell = reopen()
                        .map_err(|e| CellError::Camera(format!("reopening the replay: {e}")))?;
                    *self.recorded.cell_mut() = cell;
                    tracing::debug!(cell = %self.cell, "replay: starting again from the top");
                    continue;
                }
                other => other,
            };
            if let Some((frame, map)) = self.recorded_or_stop(frame)? {
                self.frames += 1;
                return Ok(Some(LiveCapture {
                    depth: DepthPreview::of(&frame, preview_width),
                    height_map: map,
                    captured_unix_us: None,
                }));
            }
        }
    }

    fn observe(&mut self) -> Result<HeightMap, CellSessionError> {
        let observed = self.recorded.observe();
        match self.recorded_or_stop(observed)? {
            Some(map) => Ok(map),
            // Recording stopped: observe again without it.
            None => self.recorded.observe(),
        }
    }

    fn set_goal(&mut self, goal: &Goal, by: Option<String>) -> Result<(), CellSessionError> {
        self.recorded.set_goal(goal, by)
    }

    fn event(
        &mut self,
        kind: EventKind,
        by: Option<String>,
        message: String,
    ) -> Result<(), CellSessionError> {
        self.recorded.event(kind, by, message)
    }

    fn act(
        &mut self,
        action: &ScoopDump,
        model: &str,
        error_before_mm: Option<f64>,
        predicted_error_mm: Option<f64>,
        predictions: &[(&str, &HeightMap)],
    ) -> Result<HeightMap, CellSessionError> {
        let (_, state) = self.recorded.act(
            action,
            model,
            error_before_mm,
            predicted_error_mm,
            predictions,
        )?;
        Ok(state)
    }

    fn maintain_recording(&mut self, goal: Option<&Goal>) -> RecordingState {
        let disk = self.disk.clone();
        let now = self.clock.now();
        if self.recorded.is_recording() {
            if disk.is_full() {
                self.stop_recording(disk.full_reason());
                return self.state.clone();
            }
            let policy = disk.policy();
            let too_old = now.duration_since(self.since) >= policy.rotate_every();
            let too_big = self.frames.is_multiple_of(SIZE_CHECK_FRAMES)
                && self
                    .recorded
                    .recording_path()
                    .and_then(|p| std::fs::metadata(p).ok())
                    .is_some_and(|m| m.len() >= policy.rotate_bytes());
            if (too_old || too_big)
                && let Err(e) = self.open_recording(goal)
            {
                self.stop_recording(e);
            }
        } else if now >= self.next_try {
            let attempt = if disk.is_full() {
                Err(disk.full_reason())
            } else {
                self.open_recording(goal)
            };
            if let Err(reason) = attempt {
                self.next_try = now + RECORDING_RETRY;
                if self.state.stopped.as_ref() != Some(&reason) {
                    tracing::error!(cell = %self.cell, "not recording: {reason}");
                }
                self.state = RecordingState {
                    file: None,
                    stopped: Some(reason),
                };
            }
        }
        self.state.clone()
    }

    fn finish(&mut self, failure: Option<&str>) {
        if let Some(message) = failure {
            let _ = self
                .recorded
                .event(EventKind::Error, None, message.to_owned());
        }
        if let Some(path) = self.state.file.take() {
            self.disk.closed(&path);
        }
        match self.recorded.stop_recording() {
            None => {}
            Some(Ok(path)) => {
                tracing::info!(cell = %self.cell, recording = %path.display(), "recording finished")
            }
            Some(Err(e)) => tracing::error!(
                cell = %self.cell,
                "finishing the recording: {e} (the file is readable up to its last closed chunk)"
            ),
        }
    }
}
