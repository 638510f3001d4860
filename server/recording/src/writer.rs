//! [`Recorder`]: one cell's stream into an MCAP file, crash-safe up to the last closed chunk.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use mcap::records::{MessageHeader, Metadata};
use mcap::{WriteOptions, Writer};
use scoopnet_world::{CameraCalibration, CellId, DepthFrame, Goal, HeightMap, TrayConfig};

use crate::RecordingError;
use crate::messages::{
    ActionRecord, CellEvent, Topic, encode_camera_info, encode_depth, encode_grid, encode_json,
    encode_tf,
};

/// The metadata record naming the cell and its tray geometry (replay needs it for perception).
pub const METADATA_NAME: &str = "scoopnet";

/// How a recorder closes chunks and how much of the live stream it keeps.
#[derive(Debug, Clone)]
pub struct RecorderOptions {
    /// A chunk is closed at least this often (and at every action boundary). Default 1 s.
    pub max_chunk_age: Duration,
    /// Live depth frames kept per second, beside every frame used for a state estimate.
    /// Default 2.
    pub live_depth_hz: f64,
    /// zstd level. Default 3.
    pub zstd_level: u32,
}

impl Default for RecorderOptions {
    fn default() -> Self {
        Self {
            max_chunk_age: Duration::from_secs(1),
            live_depth_hz: 2.0,
            zstd_level: 3,
        }
    }
}

/// Records one cell (numbered from 1) into one MCAP file: zstd chunks, message and chunk
/// indexes and a summary when [`Recorder::finish`] runs. Until then the file is readable up to
/// its last closed chunk (see [`crate::recover`]).
pub struct Recorder {
    path: PathBuf,
    cell: CellId,
    writer: Writer<BufWriter<File>>,
    channels: BTreeMap<Topic, u16>,
    sequence: u32,
    chunk_opened: Option<Instant>,
    options: RecorderOptions,
    last_live_depth_ns: Option<u64>,
    finished: bool,
}

impl Recorder {
    /// Creates (truncates) `path` and writes the header and the cell's metadata.
    pub fn create(
        path: &Path,
        cell: CellId,
        tray: &TrayConfig,
        options: RecorderOptions,
    ) -> Result<Self, RecordingError> {
        Self::open(path, cell, tray, options, false)
    }

    /// As [`Recorder::create`], but never replaces a file: an existing `path` is an
    /// [`std::io::ErrorKind::AlreadyExists`] error (see [`RecordingError::already_exists`]), so
    /// two recorders can never write over each other's recording.
    pub fn create_new(
        path: &Path,
        cell: CellId,
        tray: &TrayConfig,
        options: RecorderOptions,
    ) -> Result<Self, RecordingError> {
        Self::open(path, cell, tray, options, true)
    }

    fn open(
        path: &Path,
        cell: CellId,
        tray: &TrayConfig,
        options: RecorderOptions,
        new: bool,
    ) -> Result<Self, RecordingError> {
        let io = |e: std::io::Error| RecordingError::io(path, e);
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| RecordingError::Unusable {
                path: dir.to_owned(),
                reason: format!("creating the recordings folder: {e}"),
            })?;
        }
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create(!new)
            .create_new(new)
            .truncate(!new)
            .open(path)
            .map_err(io)?;
        let mcap = |e: mcap::McapError| RecordingError::write(path, e);
        let mut writer = WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(options.zstd_level)
            .profile("")
            .library(format!("scoopnet {}", env!("CARGO_PKG_VERSION")))
            // Chunks close by time and at action boundaries; this bounds a chunk's memory.
            .chunk_size(Some(8 << 20))
            .create(BufWriter::new(file))
            .map_err(mcap)?;
        let mut metadata = BTreeMap::new();
        metadata.insert("cell".to_owned(), cell.to_string());
        metadata.insert(
            "tray".to_owned(),
            serde_json::to_string(tray).expect("tray config serialises"),
        );
        metadata.insert("version".to_owned(), "1".to_owned());
        writer
            .write_metadata(&Metadata {
                name: METADATA_NAME.to_owned(),
                metadata,
            })
            .map_err(mcap)?;
        writer.flush().map_err(mcap)?;
        Ok(Self {
            path: path.to_owned(),
            cell,
            writer,
            channels: BTreeMap::new(),
            sequence: 0,
            chunk_opened: None,
            options,
            last_live_depth_ns: None,
            finished: false,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn cell(&self) -> CellId {
        self.cell
    }

    fn channel(&mut self, topic: &Topic) -> Result<u16, RecordingError> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let schema = topic.schema();
        let mcap = |e| RecordingError::write(&self.path, e);
        let schema_id = self
            .writer
            .add_schema(&schema.name, &schema.schema_encoding, &schema.data)
            .map_err(mcap)?;
        let id = self
            .writer
            .add_channel(
                schema_id,
                &topic.name(self.cell),
                &schema.message_encoding,
                &BTreeMap::new(),
            )
            .map_err(mcap)?;
        self.channels.insert(topic.clone(), id);
        Ok(id)
    }

    fn write(
        &mut self,
        topic: &Topic,
        log_time_ns: u64,
        data: &[u8],
    ) -> Result<(), RecordingError> {
        let channel_id = self.channel(topic)?;
        self.sequence = self.sequence.wrapping_add(1);
        let header = MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        self.writer
            .write_to_known_channel(&header, data)
            .map_err(|e| RecordingError::write(&self.path, e))?;
        let opened = *self.chunk_opened.get_or_insert_with(Instant::now);
        if opened.elapsed() >= self.options.max_chunk_age {
            self.close_chunk()?;
        }
        Ok(())
    }

    /// Closes the open chunk and flushes it to the file: everything written so far survives a
    /// crash from here on. Called at every action boundary.
    pub fn close_chunk(&mut self) -> Result<(), RecordingError> {
        self.writer
            .flush()
            .map_err(|e| RecordingError::write(&self.path, e))?;
        self.chunk_opened = None;
        Ok(())
    }

    /// Closes the open chunk if it is older than the configured age (for a cell loop to call
    /// when it has nothing to write).
    pub fn tick(&mut self) -> Result<(), RecordingError> {
        match self.chunk_opened {
            Some(t) if t.elapsed() >= self.options.max_chunk_age => self.close_chunk(),
            _ => Ok(()),
        }
    }

    /// A depth frame that went into a state estimate: always recorded.
    pub fn depth(&mut self, frame: &DepthFrame, log_time_ns: u64) -> Result<(), RecordingError> {
        let data = encode_depth(self.cell, frame, log_time_ns);
        self.write(&Topic::Depth, log_time_ns, &data)
    }

    /// A frame of the live stream: recorded at [`RecorderOptions::live_depth_hz`]. Returns
    /// whether it was kept.
    pub fn live_depth(
        &mut self,
        frame: &DepthFrame,
        log_time_ns: u64,
    ) -> Result<bool, RecordingError> {
        let period_ns = (1e9 / self.options.live_depth_hz.max(1e-6)) as u64;
        if let Some(last) = self.last_live_depth_ns
            && log_time_ns < last.saturating_add(period_ns)
        {
            return Ok(false);
        }
        self.last_live_depth_ns = Some(log_time_ns);
        self.depth(frame, log_time_ns)?;
        Ok(true)
    }

    /// The camera's intrinsics (`/camera_info`) and pose (`/tf`).
    pub fn calibration(
        &mut self,
        calibration: &CameraCalibration,
        log_time_ns: u64,
    ) -> Result<(), RecordingError> {
        let info = encode_camera_info(self.cell, calibration, log_time_ns);
        self.write(&Topic::CameraInfo, log_time_ns, &info)?;
        let tf = encode_tf(self.cell, &calibration.tray_from_camera, log_time_ns);
        self.write(&Topic::Tf, log_time_ns, &tf)
    }

    /// A state estimate.
    pub fn height_map(&mut self, map: &HeightMap, log_time_ns: u64) -> Result<(), RecordingError> {
        self.grid(&Topic::HeightMap, map, log_time_ns)
    }

    /// The state estimated between the scoop and the dump.
    pub fn after_scoop(&mut self, map: &HeightMap, log_time_ns: u64) -> Result<(), RecordingError> {
        self.grid(&Topic::AfterScoop, map, log_time_ns)
    }

    /// A new goal: its heights on `/goal`, then its region on `/goal/region`.
    pub fn goal(&mut self, goal: &Goal, log_time_ns: u64) -> Result<(), RecordingError> {
        self.grid(&Topic::Goal, &goal.map, log_time_ns)?;
        let region = crate::messages::region_grid(&goal.region, goal.map.cell_cm());
        self.grid(&Topic::GoalRegion, &region, log_time_ns)
    }

    /// `model`'s predicted next state for the chosen action.
    pub fn prediction(
        &mut self,
        model: &str,
        map: &HeightMap,
        log_time_ns: u64,
    ) -> Result<(), RecordingError> {
        self.grid(&Topic::Prediction(model.to_owned()), map, log_time_ns)
    }

    fn grid(
        &mut self,
        topic: &Topic,
        map: &HeightMap,
        log_time_ns: u64,
    ) -> Result<(), RecordingError> {
        let data = encode_grid(self.cell, map, log_time_ns);
        self.write(topic, log_time_ns, &data)
    }

    pub fn action(
        &mut self,
        record: &ActionRecord,
        log_time_ns: u64,
    ) -> Result<(), RecordingError> {
        self.write(&Topic::Action, log_time_ns, &encode_json(record))
    }

    pub fn event(&mut self, event: &CellEvent, log_time_ns: u64) -> Result<(), RecordingError> {
        self.write(&Topic::Events, log_time_ns, &encode_json(event))?;
        // Events are rare and matter (approvals, aborts, errors): make them durable now.
        self.close_chunk()
    }

    /// Writes the summary (indexes, statistics) and closes the file.
    pub fn finish(mut self) -> Result<PathBuf, RecordingError> {
        self.finish_in_place()?;
        Ok(self.path.clone())
    }

    fn finish_in_place(&mut self) -> Result<(), RecordingError> {
        if !self.finished {
            self.finished = true;
            self.writer
                .finish()
                .map_err(|e| RecordingError::write(&self.path, e))?;
        }
        Ok(())
    }
}

impl Drop for Recorder {
    /// A recorder dropped without [`Recorder::finish`] (an error unwinding a cell) still
    /// writes its summary, so the file is complete.
    fn drop(&mut self) {
        if let Err(e) = self.finish_in_place() {
            tracing::error!("{e}");
        }
    }
}
