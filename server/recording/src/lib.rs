//! `scoopnet-recording`: every cell's stream in MCAP, readable by Foxglove, Rerun and the
//! `mcap` tools, and by the rest of scoopnet.
//!
//! - [`Recorder`] writes one cell's depth frames, calibration, state estimates, goals,
//!   predictions, actions and events, with Foxglove's protobuf schemas ([`messages`]), zstd
//!   chunks closed at least every second and at every action boundary.
//! - [`RecordingReader`] streams a file's messages and names the file and byte offset of any
//!   damage; [`recover`] rewrites a crashed or damaged file as a complete, indexed one.
//! - [`inspect`] summarises a file (topics, counts, time range, episodes).
//! - [`ReplayCell`] stands in for a live cell, serving recorded depth frames through the same
//!   [`Cell`](scoopnet_world::Cell) interface as the simulator.
//! - [`Dataset`] turns recordings into training transitions, split by episode.

pub mod dataset;
pub mod messages;
mod reader;
mod recover;
mod replay;
pub mod retention;
mod summary;
mod writer;

use std::path::{Path, PathBuf};

pub use dataset::{Dataset, DatasetTransition, Episode, Split};
pub use messages::{ActionRecord, CellEvent, CellMessage, EventKind, Topic};
pub use reader::{ChannelInfo, Ending, RawMessage, RecordingMetadata, RecordingReader};
pub use recover::{RecoveryReport, recover};
pub use replay::{Pacing, ReplayCell};
pub use summary::{EpisodeSummary, RecordingSummary, TopicSummary, inspect};
pub use writer::{METADATA_NAME, Recorder, RecorderOptions};

/// What can go wrong with a recording, always naming the file (and the byte offset, where the
/// file itself is at fault).
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} is not an MCAP file: {reason}")]
    NotMcap { path: PathBuf, reason: String },
    #[error("{path}: damaged at byte offset {offset}: {reason}")]
    Corrupt {
        path: PathBuf,
        offset: u64,
        reason: String,
    },
    #[error("{path}: writing failed: {source}")]
    Write {
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error("{path}: {reason}")]
    Unusable { path: PathBuf, reason: String },
}

impl RecordingError {
    /// Whether this is [`Recorder::create_new`] finding its file already there.
    pub fn already_exists(&self) -> bool {
        matches!(self, Self::Io { source, .. } if source.kind() == std::io::ErrorKind::AlreadyExists)
    }

    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_owned(),
            source,
        }
    }

    pub(crate) fn write(path: &Path, source: mcap::McapError) -> Self {
        Self::Write {
            path: path.to_owned(),
            source,
        }
    }
}
