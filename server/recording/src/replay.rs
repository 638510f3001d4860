//! [`ReplayCell`]: a recording standing in for a live cell.

use std::collections::VecDeque;
use std::path::Path;
use std::time::{Duration, Instant};

use scoopnet_world::{
    CameraCalibration, Cell, CellError, CellId, DepthFrame, Executed, ScoopDump, TrayConfig,
};

use crate::RecordingError;
use crate::messages::{ActionRecord, CameraInfo, CellMessage, Topic};
use crate::reader::RecordingReader;

/// How fast a replay serves its frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Pacing {
    /// At the recorded intervals: `depth_frame` waits as a camera would.
    RealTime,
    /// Every frame as soon as it is asked for.
    AsFastAsPossible,
}

enum Item {
    Depth(DepthFrame),
    Action(ActionRecord),
}

/// Serves one cell of a recording through [`Cell`]: its recorded depth frames in order (so
/// perception runs on them exactly as on a live camera), its calibration and tray, and its
/// recorded actions. A replay cannot do other actions than the recorded ones: `execute`
/// moves on to the next recorded action and returns that.
pub struct ReplayCell {
    reader: RecordingReader,
    cell: CellId,
    calibration: CameraCalibration,
    tray: TrayConfig,
    queue: VecDeque<(u64, Item)>,
    pacing: Pacing,
    /// Wall clock and log time of the first frame served.
    clock: Option<(Instant, u64)>,
    frames: u64,
}

impl ReplayCell {
    /// Opens cell `cell` of `path` (by default the cell the file's metadata names).
    pub fn open(path: &Path, cell: Option<CellId>, pacing: Pacing) -> Result<Self, RecordingError> {
        let unusable = |reason: String| RecordingError::Unusable {
            path: path.to_owned(),
            reason,
        };
        let mut reader = RecordingReader::open(path)?;
        let metadata = reader.read_metadata()?.clone();
        let tray_json = metadata
            .tray_json
            .ok_or_else(|| unusable("no scoopnet metadata record with the tray".into()))?;
        let tray: TrayConfig = serde_json::from_str(&tray_json)
            .map_err(|e| unusable(format!("the tray in its metadata: {e}")))?;
        let cell = cell
            .or(metadata.cell)
            .ok_or_else(|| unusable("no cell number given or in its metadata".into()))?;
        let mut replay = Self {
            reader,
            cell,
            calibration: CameraCalibration {
                width_px: 0,
                height_px: 0,
                fx_px: 0.0,
                fy_px: 0.0,
                cx_px: 0.0,
                cy_px: 0.0,
                tray_from_camera: scoopnet_world::Pose::IDENTITY,
            },
            tray,
            queue: VecDeque::new(),
            pacing,
            clock: None,
            frames: 0,
        };
        // The calibration comes before the first frame; read on until both halves are in.
        let (mut info, mut pose): (Option<CameraInfo>, _) = (None, None);
        while info.is_none() || pose.is_none() {
            match replay.read_one()? {
                Some(CellMessage::CameraInfo(i)) => info = Some(i),
                Some(CellMessage::Tf(p)) => pose = Some(p),
                Some(_) => {}
                None => {
                    return Err(unusable(format!(
                        "cell {cell} has no camera_info and tf before its stream ends"
                    )));
                }
            }
        }
        replay.calibration = info
            .expect("read above")
            .with_pose(pose.expect("read above"));
        Ok(replay)
    }

    pub fn cell(&self) -> CellId {
        self.cell
    }

    /// Depth frames served so far.
    pub fn frames_served(&self) -> u64 {
        self.frames
    }

    /// Reads the next message of this cell, queueing depth frames and actions.
    fn read_one(&mut self) -> Result<Option<CellMessage>, RecordingError> {
        loop {
            let Some(raw) = self.reader.next().transpose()? else {
                return Ok(None);
            };
            let Some((cell, topic)) = raw.topic() else {
                continue;
            };
            if cell != self.cell
                || !matches!(
                    topic,
                    Topic::Depth | Topic::Action | Topic::CameraInfo | Topic::Tf
                )
            {
                continue;
            }
            let (_, message) = raw.decode(self.reader.path())?;
            match &message {
                CellMessage::Depth(frame) => self
                    .queue
                    .push_back((raw.log_time_ns, Item::Depth(frame.clone()))),
                CellMessage::Action(action) => self
                    .queue
                    .push_back((raw.log_time_ns, Item::Action(action.clone()))),
                _ => {}
            }
            return Ok(Some(message));
        }
    }

    fn fill(&mut self) -> Result<bool, RecordingError> {
        while self.queue.is_empty() {
            if self.read_one()?.is_none() {
                return Ok(false);
            }
        }
        Ok(true)
    }

    fn pace(&mut self, log_time_ns: u64) {
        let (wall, t0) = *self.clock.get_or_insert((Instant::now(), log_time_ns));
        if self.pacing == Pacing::RealTime {
            let due = wall + Duration::from_nanos(log_time_ns.saturating_sub(t0));
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
        }
    }

    /// The next recorded action, without moving past it (`None` when none is left).
    pub fn peek_action(&mut self) -> Result<Option<ActionRecord>, RecordingError> {
        let mut k = 0;
        loop {
            while k >= self.queue.len() {
                if self.read_one()?.is_none() {
                    return Ok(None);
                }
            }
            if let (_, Item::Action(a)) = &self.queue[k] {
                return Ok(Some(a.clone()));
            }
            k += 1;
        }
    }
}

fn camera_error(e: RecordingError) -> CellError {
    CellError::Camera(e.to_string())
}

impl Cell for ReplayCell {
    fn calibration(&self) -> CameraCalibration {
        self.calibration.clone()
    }

    fn tray_config(&self) -> TrayConfig {
        self.tray.clone()
    }

    /// Skips to the next recorded action and returns it (whatever `requested` was).
    fn execute(&mut self, requested: &ScoopDump) -> Result<Executed, CellError> {
        loop {
            if !self.fill().map_err(camera_error)? {
                return Err(CellError::Exhausted);
            }
            if let Some((t, Item::Action(record))) = self.queue.pop_front() {
                self.pace(t);
                if record.action != *requested {
                    tracing::debug!(
                        cell = %self.cell,
                        "replay: the recorded action differs from the requested one"
                    );
                }
                return Ok(Executed {
                    action: record.action,
                    truth: None,
                    after_scoop_frame: None,
                });
            }
        }
    }

    /// The next recorded depth frame (recorded actions in between are passed over).
    fn depth_frame(&mut self) -> Result<DepthFrame, CellError> {
        loop {
            if !self.fill().map_err(camera_error)? {
                return Err(CellError::Exhausted);
            }
            if let Some((t, Item::Depth(frame))) = self.queue.pop_front() {
                self.pace(t);
                self.frames += 1;
                return Ok(frame);
            }
        }
    }

    /// A recording goes on as it was recorded: nothing to reset.
    fn reset_episode(&mut self) -> Result<(), CellError> {
        Ok(())
    }
}
