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

    /// Liveliness token of the agent process with `nonce`: declared while it runs (one key
    /// per process, so that the server sees which agent went).
    pub fn alive_of(&self, nonce: u64) -> String {
        format!("{}/alive/{nonce:016x}", self.prefix)
    }

    /// Every agent process's token for the cell ([`Keys::alive_of`]).
    pub fn alive(&self) -> String {
        format!("{}/alive/*", self.prefix)
    }

    /// The nonce in a token's key made by [`Keys::alive_of`].
    pub fn nonce_of_alive(key: &str) -> Option<u64> {
        let (_, hex) = key.rsplit_once("/alive/")?;
        (hex.len() == 16).then(|| u64::from_str_radix(hex, 16).ok())?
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

/// The server's liveliness token (declared by `remote::RemoteCells`).
pub const SERVER_ALIVE: &str = "scoopnet/server/alive";

/// The deepest a height-map from an agent may say the media stands, as a multiple of the
/// tray's walls (perception of a real camera overshoots a little; more is a bad message).
const HEIGHT_SLACK: f32 = 2.0;

/// Checks a height-map an agent sent against the tray the server expects for its cell: the
/// grid's shape and cell size, and every height finite and within the walls (with slack).
/// What a peer sends is input: a bad one is refused here, before any cell thread sees it.
pub fn check_height_map(map: &HeightMap, tray: &TrayConfig) -> Result<(), String> {
    let grid = scoopnet_world::TrayGrid::new(tray);
    if (map.width(), map.height()) != (grid.nx, grid.ny) {
        return Err(format!(
            "a {} × {} grid where the tray's is {} × {}",
            map.width(),
            map.height(),
            grid.nx,
            grid.ny
        ));
    }
    if (f64::from(map.cell_cm()) - grid.cell_cm).abs() > 1e-3 {
        return Err(format!(
            "{} cm cells where the tray's are {} cm",
            map.cell_cm(),
            grid.cell_cm
        ));
    }
    let wall_mm = (tray.wall_height_cm * 10.0) as f32;
    let limit = HEIGHT_SLACK * wall_mm;
    if let Some((k, h)) = map
        .heights_mm()
        .iter()
        .enumerate()
        .find(|(_, h)| !h.is_finite() || h.abs() > limit)
    {
        return Err(format!(
            "height {h} mm at cell {k}: not within ±{limit:.0} mm (the walls are {wall_mm:.0} mm)"
        ));
    }
    Ok(())
}

/// Checks a depth preview's shape: at most the camera's size, and as many values as pixels.
pub fn check_depth(width: u32, height: u32, values: usize) -> Result<(), String> {
    if width > 4096 || height > 4096 {
        return Err(format!(
            "a {width} × {height} depth image is larger than any camera's"
        ));
    }
    if values != width as usize * height as usize {
        return Err(format!(
            "{values} depth values for a {width} × {height} image"
        ));
    }
    Ok(())
}

/// The attachment on everything an agent sends (live frames, status, replies) starts with its
/// nonce (u64 LE, drawn when it starts), so that the server can tell two processes serving the
/// same cell apart and keep to the one it connected to. Live frames add their capture time
/// (µs since the Unix epoch, u64 LE); file replies add a status byte ([`FILE_OK`] or
/// [`FILE_ERR`]).
pub fn tag(nonce: u64, rest: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(8 + rest.len());
    out.extend_from_slice(&nonce.to_le_bytes());
    out.extend_from_slice(rest);
    out
}

/// The sending agent's nonce, from an attachment made by [`tag`].
pub fn tag_nonce(attachment: &[u8]) -> Option<u64> {
    Some(u64::from_le_bytes(attachment.get(..8)?.try_into().ok()?))
}

/// What follows the nonce in an attachment made by [`tag`].
pub fn tag_rest(attachment: &[u8]) -> &[u8] {
    attachment.get(8..).unwrap_or_default()
}

/// A file reply's status byte: the payload is the answer.
pub const FILE_OK: u8 = 0;
/// A file reply's status byte: the payload is the reason it failed (UTF-8).
pub const FILE_ERR: u8 = 1;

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_height_map_of_another_shape_size_or_with_bad_heights_is_refused_naming_why() {
        let tray = TrayConfig::default();
        let grid = scoopnet_world::TrayGrid::new(&tray);
        let good = HeightMap::zeros(grid.nx, grid.ny, grid.cell_cm as f32);
        assert!(check_height_map(&good, &tray).is_ok());
        let small = HeightMap::zeros(grid.nx - 1, grid.ny, grid.cell_cm as f32);
        assert!(
            check_height_map(&small, &tray)
                .unwrap_err()
                .contains("grid")
        );
        let coarse = HeightMap::zeros(grid.nx, grid.ny, 2.0 * grid.cell_cm as f32);
        assert!(
            check_height_map(&coarse, &tray)
                .unwrap_err()
                .contains("cells")
        );
        for bad in [f32::NAN, f32::INFINITY, 1.0e6, -1.0e6] {
            let mut map = good.clone();
            map.heights_mm_mut()[5] = bad;
            let e = check_height_map(&map, &tray).unwrap_err();
            assert!(e.contains("cell 5"), "{e}");
        }
        assert!(check_depth(640, 480, 640 * 480).is_ok());
        assert!(check_depth(640, 480, 10).is_err());
        assert!(check_depth(100_000, 1, 100_000).is_err());
    }

    #[test]
    fn an_agent_user_serves_its_own_cell_unless_the_server_lists_others() {
        use std::collections::BTreeMap;
        let none = BTreeMap::new();
        assert!(crate::may_serve("cell3", CellId(3), &none));
        assert!(!crate::may_serve("cell3", CellId(4), &none));
        assert!(!crate::may_serve("lab-pc", CellId(3), &none));
        let listed = BTreeMap::from([
            ("lab-pc".to_owned(), vec![3, 4]),
            ("cell5".to_owned(), vec![6]),
        ]);
        assert!(crate::may_serve("lab-pc", CellId(4), &listed));
        assert!(
            !crate::may_serve("cell5", CellId(5), &listed),
            "a listed user serves only its list"
        );
        assert!(crate::may_serve("cell5", CellId(6), &listed));
    }
}
