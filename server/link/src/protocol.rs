//! What travels between a cell agent and the server: the key expressions, and the requests and
//! replies of a cell's `rpc` queryable (JSON). Live height-maps, state estimates and depth
//! previews are Foxglove protobuf messages (`foxglove.Grid`, `foxglove.RawImage`), as in the
//! recordings, so any Zenoh or Foxglove tool can read them.

use scoopnet_cells::RecordingState;
use scoopnet_recording::EventKind;
use scoopnet_world::{CameraCalibration, CellId, Goal, HeightMap, ScoopDump, TrayConfig};
use serde::{Deserialize, Serialize};

/// The key expressions of cell `N`: `scoopnet/cell/N/...`.
#[derive(Debug, Clone)]
pub struct Keys {
    prefix: String,
}

impl Keys {
    pub fn new(cell: CellId) -> Self {
        Self {
            prefix: format!("scoopnet/cell/{}", cell.0),
        }
    }

    /// Liveliness token: declared while the agent runs.
    pub fn alive(&self) -> String {
        format!("{}/alive", self.prefix)
    }

    /// `foxglove.Grid`: the live height-map (perception of one frame), at the camera's rate.
    pub fn live_heightmap(&self) -> String {
        format!("{}/live/heightmap", self.prefix)
    }

    /// `foxglove.RawImage` (`16UC1`, mm): the live depth image, subsampled.
    pub fn live_depth(&self) -> String {
        format!("{}/live/depth", self.prefix)
    }

    /// `foxglove.Grid`: every fused state estimate.
    pub fn state(&self) -> String {
        format!("{}/state", self.prefix)
    }

    /// JSON [`AgentStatus`]: once a second and on every change.
    pub fn status(&self) -> String {
        format!("{}/status", self.prefix)
    }

    /// JSON `scoopnet.CellEvent`, as recorded.
    pub fn events(&self) -> String {
        format!("{}/events", self.prefix)
    }

    /// Queryable: a JSON [`Request`] in, a JSON [`Reply`] out.
    pub fn rpc(&self) -> String {
        format!("{}/rpc", self.prefix)
    }

    /// Queryable: a JSON [`FileRequest`] in; a JSON [`AgentFiles`] or a file's raw bytes out.
    /// Served on a thread of its own, so that copying files never delays a frame or an action.
    pub fn files(&self) -> String {
        format!("{}/files", self.prefix)
    }
}

/// What the server asks for on an agent's `files` queryable.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum FileRequest {
    /// The agent's recordings: answered with a JSON [`AgentFiles`].
    List,
    /// `len` bytes (at most [`MAX_FILE_CHUNK`]) of finished recording `name` from `offset`:
    /// answered with the raw bytes.
    Read { name: String, offset: u64, len: u64 },
}

/// The most bytes one [`FileRequest::Read`] answers.
pub const MAX_FILE_CHUNK: u64 = 1 << 20;

/// The most files an agent lists.
pub const MAX_LISTED_FILES: usize = 10_000;

/// An agent's recordings, oldest first.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct AgentFiles {
    pub files: Vec<AgentFile>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentFile {
    pub name: String,
    pub bytes: u64,
    /// Being written: not readable until it is finished.
    pub active: bool,
}

/// What the server asks a cell agent.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum Request {
    /// The agent's tray, calibration and status.
    Info,
    /// A fused state estimate (recorded).
    Observe,
    SetGoal {
        goal: Goal,
        by: Option<String>,
    },
    Event {
        kind: EventKind,
        by: Option<String>,
        message: String,
    },
    /// Record and execute action `id` (ids only grow: the agent refuses one it has already
    /// seen, so an action is never carried out twice).
    Act {
        id: u64,
        action: ScoopDump,
        model: String,
        error_before_mm: Option<f64>,
        predicted_error_mm: Option<f64>,
        predictions: Vec<(String, HeightMap)>,
    },
    /// Reset the tray (a simulator only) and observe it.
    Reset,
    StopRecording {
        reason: String,
    },
}

/// How an agent answers.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "reply", rename_all = "snake_case")]
pub enum Reply {
    Info(Box<AgentInfo>),
    State {
        height_map: HeightMap,
    },
    Done,
    /// The request was refused or failed at the cell; the message says why.
    Failed {
        message: String,
    },
}

/// Who an agent is.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AgentInfo {
    pub cell: CellId,
    /// The user the agent authenticates as: its password, in the server's dictionary, signs
    /// the server's requests (see [`crate::sign`]).
    pub user: String,
    /// Drawn when the agent starts; every signature covers it.
    pub nonce: u64,
    /// The last request counters the agent accepted on `rpc` and on `files`.
    pub last_rpc: u64,
    pub last_files: u64,
    /// What the cell runs: `simulator (seed 7)`, a driver's name.
    pub source: String,
    pub tray: TrayConfig,
    pub calibration: CameraCalibration,
    pub status: AgentStatus,
}

/// What an agent publishes about itself.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AgentStatus {
    pub recording: RecordingState,
    /// Live frames published since the agent started.
    pub frames: u64,
    /// Actions carried out since the agent started.
    pub actions: u64,
    /// The id of the last action carried out (see [`Request::Act`]).
    pub last_action_id: Option<u64>,
}
