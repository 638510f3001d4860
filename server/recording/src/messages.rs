//! What a cell records, and how each message is encoded: Foxglove's protobuf schemas for the
//! sensor data and grids, and two JSON-schema channels of our own (actions and events).

use std::borrow::Cow;

use foxglove::Encode;
use foxglove::messages::{
    CameraCalibration as FoxCalibration, FrameTransform, Grid, PackedElementField, Pose,
    Quaternion, RawImage, Timestamp, Vector2, Vector3, packed_element_field::NumericType,
};
use prost::Message as _;
use scoopnet_world::{CameraCalibration, CellId, DepthFrame, HeightMap, Region, ScoopDump};
use serde::{Deserialize, Serialize};

/// The topics of cell `n` (numbered from 1).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Topic {
    /// `/cellN/depth`: `foxglove.RawImage`, `16UC1`, millimetres.
    Depth,
    /// `/cellN/camera_info`: `foxglove.CameraCalibration`.
    CameraInfo,
    /// `/cellN/tf`: `foxglove.FrameTransform`, the camera in the tray frame.
    Tf,
    /// `/cellN/heightmap`: `foxglove.Grid` of float32 mm heights, the state estimate.
    HeightMap,
    /// `/cellN/heightmap/after_scoop`: `foxglove.Grid`, the state estimated between the
    /// scoop and the dump (the scoop & dump-net's intermediate target).
    AfterScoop,
    /// `/cellN/goal`: `foxglove.Grid`.
    Goal,
    /// `/cellN/goal/region`: `foxglove.Grid`, 1 in the cells the goal is judged on and 0
    /// elsewhere; written right after each goal.
    GoalRegion,
    /// `/cellN/prediction/<model>`: `foxglove.Grid`, a model's predicted next state for the
    /// chosen action.
    Prediction(String),
    /// `/cellN/action`: `scoopnet.Action` (JSON).
    Action,
    /// `/cellN/events`: `scoopnet.CellEvent` (JSON).
    Events,
}

impl Topic {
    pub fn name(&self, cell: CellId) -> String {
        let suffix = match self {
            Topic::Depth => "depth".to_owned(),
            Topic::CameraInfo => "camera_info".to_owned(),
            Topic::Tf => "tf".to_owned(),
            Topic::HeightMap => "heightmap".to_owned(),
            Topic::AfterScoop => "heightmap/after_scoop".to_owned(),
            Topic::Goal => "goal".to_owned(),
            Topic::GoalRegion => "goal/region".to_owned(),
            Topic::Prediction(model) => format!("prediction/{model}"),
            Topic::Action => "action".to_owned(),
            Topic::Events => "events".to_owned(),
        };
        format!("/cell{cell}/{suffix}")
    }

    /// Parses `/cellN/...` into the cell number and the topic; `None` for a foreign topic.
    pub fn parse(topic: &str) -> Option<(CellId, Topic)> {
        let rest = topic.strip_prefix("/cell")?;
        let (cell, suffix) = rest.split_once('/')?;
        let cell = CellId(cell.parse().ok()?);
        let topic = match suffix {
            "depth" => Topic::Depth,
            "camera_info" => Topic::CameraInfo,
            "tf" => Topic::Tf,
            "heightmap" => Topic::HeightMap,
            "heightmap/after_scoop" => Topic::AfterScoop,
            "goal" => Topic::Goal,
            "goal/region" => Topic::GoalRegion,
            "action" => Topic::Action,
            "events" => Topic::Events,
            other => Topic::Prediction(other.strip_prefix("prediction/")?.to_owned()),
        };
        Some((cell, topic))
    }

    /// The schema this topic's channel carries.
    pub fn schema(&self) -> ChannelSchema {
        match self {
            Topic::Depth => ChannelSchema::foxglove::<RawImage>(),
            Topic::CameraInfo => ChannelSchema::foxglove::<FoxCalibration>(),
            Topic::Tf => ChannelSchema::foxglove::<FrameTransform>(),
            Topic::HeightMap
            | Topic::AfterScoop
            | Topic::Goal
            | Topic::GoalRegion
            | Topic::Prediction(_) => ChannelSchema::foxglove::<Grid>(),
            Topic::Action => ChannelSchema::json(ACTION_SCHEMA_NAME, ACTION_JSON_SCHEMA),
            Topic::Events => ChannelSchema::json(EVENT_SCHEMA_NAME, EVENT_JSON_SCHEMA),
        }
    }
}

/// A channel's schema record and message encoding.
#[derive(Debug, Clone)]
pub struct ChannelSchema {
    pub name: String,
    /// `protobuf` or `jsonschema`.
    pub schema_encoding: String,
    pub data: Cow<'static, [u8]>,
    /// `protobuf` or `json`.
    pub message_encoding: String,
}

impl ChannelSchema {
    fn foxglove<T: Encode>() -> Self {
        let schema = T::get_schema().expect("Foxglove's message types carry their schema");
        Self {
            name: schema.name,
            schema_encoding: schema.encoding,
            data: schema.data,
            message_encoding: T::get_message_encoding(),
        }
    }

    fn json(name: &str, schema: &'static str) -> Self {
        Self {
            name: name.to_owned(),
            schema_encoding: "jsonschema".to_owned(),
            data: Cow::Borrowed(schema.as_bytes()),
            message_encoding: "json".to_owned(),
        }
    }
}

pub const ACTION_SCHEMA_NAME: &str = "scoopnet.Action";
pub const EVENT_SCHEMA_NAME: &str = "scoopnet.CellEvent";

/// JSON schema of [`ActionRecord`].
pub const ACTION_JSON_SCHEMA: &str = r#"{
  "title": "scoopnet.Action",
  "description": "One scoop & dump chosen for a cell: its 9 parameters (tray frame: x along the tray's length, y across, origin at the floor corner; cm and degrees), which model chose it and what it predicted.",
  "type": "object",
  "properties": {
    "episode": {"type": "integer", "description": "Episode number within the recording"},
    "index": {"type": "integer", "description": "Action number within the episode, from 0"},
    "action": {
      "type": "object",
      "properties": {
        "start_x_cm": {"type": "number"}, "start_y_cm": {"type": "number"},
        "start_angle_deg": {"type": "number", "minimum": -45, "maximum": 45},
        "end_x_cm": {"type": "number"}, "end_y_cm": {"type": "number"},
        "end_angle_deg": {"type": "number", "minimum": -45, "maximum": 45},
        "roll_deg": {"type": "number", "minimum": 0, "maximum": 90},
        "dump_x_cm": {"type": "number"}, "dump_y_cm": {"type": "number"}
      },
      "required": ["start_x_cm", "start_y_cm", "start_angle_deg", "end_x_cm", "end_y_cm", "end_angle_deg", "roll_deg", "dump_x_cm", "dump_y_cm"]
    },
    "model": {"type": "string", "description": "The policy's model: heuristic, single, scoop-dump, value, oracle or random"},
    "error_before_mm": {"type": ["number", "null"], "description": "L1 error to the goal before the action, mm"},
    "predicted_error_mm": {"type": ["number", "null"], "description": "The planner's score for this action, mm"},
    "proposer": {"type": "string", "description": "Which CEM sampler proposed the action: guided (the transport plan toward the goal), uniform, or refit (a later iteration); absent for random and hand-given actions"}
  },
  "required": ["episode", "index", "action", "model"]
}"#;

/// JSON schema of [`CellEvent`].
pub const EVENT_JSON_SCHEMA: &str = r#"{
  "title": "scoopnet.CellEvent",
  "description": "Something that happened to a cell: an episode starting or ending, a goal being set, an autonomous run approved or aborted (and by whom), an error.",
  "type": "object",
  "properties": {
    "kind": {"type": "string", "enum": ["episode_start", "episode_end", "goal_set", "run_approved", "run_aborted", "error", "server_lost", "server_back"]},
    "episode": {"type": "integer"},
    "by": {"type": ["string", "null"], "description": "The operator, for approvals and aborts"},
    "message": {"type": "string"}
  },
  "required": ["kind", "episode", "message"]
}"#;

/// The `/cellN/action` message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionRecord {
    pub episode: u32,
    pub index: u32,
    pub action: ScoopDump,
    pub model: String,
    pub error_before_mm: Option<f64>,
    pub predicted_error_mm: Option<f64>,
    /// Which CEM sampler proposed the action (`guided`, `uniform`, `refit`); none for random
    /// and hand-given actions and in recordings made before it was kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proposer: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    EpisodeStart,
    EpisodeEnd,
    GoalSet,
    RunApproved,
    RunAborted,
    Error,
    /// A cell agent lost the server (it keeps streaming and recording, and acts on nothing).
    ServerLost,
    /// A cell agent reached the server again.
    ServerBack,
}

/// The `/cellN/events` message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellEvent {
    pub kind: EventKind,
    pub episode: u32,
    pub by: Option<String>,
    pub message: String,
}

/// A decoded message of one cell.
#[derive(Debug, Clone, PartialEq)]
pub enum CellMessage {
    Depth(DepthFrame),
    CameraInfo(CameraInfo),
    Tf(scoopnet_world::Pose),
    HeightMap(HeightMap),
    AfterScoop(HeightMap),
    Goal(HeightMap),
    /// The region of the goal before it.
    GoalRegion(Region),
    Prediction {
        model: String,
        map: HeightMap,
    },
    Action(ActionRecord),
    Event(CellEvent),
}

/// The intrinsics from `/cellN/camera_info` (the pose travels on `/cellN/tf`).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraInfo {
    pub width_px: u32,
    pub height_px: u32,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
}

impl CameraInfo {
    pub fn of(c: &CameraCalibration) -> Self {
        Self {
            width_px: c.width_px,
            height_px: c.height_px,
            fx_px: c.fx_px,
            fy_px: c.fy_px,
            cx_px: c.cx_px,
            cy_px: c.cy_px,
        }
    }

    pub fn with_pose(&self, tray_from_camera: scoopnet_world::Pose) -> CameraCalibration {
        CameraCalibration {
            width_px: self.width_px,
            height_px: self.height_px,
            fx_px: self.fx_px,
            fy_px: self.fy_px,
            cx_px: self.cx_px,
            cy_px: self.cy_px,
            tray_from_camera,
        }
    }
}

/// Why a message could not be decoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    #[error("not a valid {schema} message: {message}")]
    Malformed { schema: String, message: String },
    #[error("{what}: {message}")]
    Invalid { what: &'static str, message: String },
}

fn malformed(schema: &str, e: impl std::fmt::Display) -> DecodeError {
    DecodeError::Malformed {
        schema: schema.to_owned(),
        message: e.to_string(),
    }
}

pub fn timestamp(ns: u64) -> Option<Timestamp> {
    Some(Timestamp::new(
        (ns / 1_000_000_000) as u32,
        (ns % 1_000_000_000) as u32,
    ))
}

pub fn tray_frame(cell: CellId) -> String {
    format!("cell{cell}/tray")
}

pub fn camera_frame(cell: CellId) -> String {
    format!("cell{cell}/camera")
}

/// `/cellN/depth`.
pub fn encode_depth(cell: CellId, frame: &DepthFrame, log_time_ns: u64) -> Vec<u8> {
    let mut data = Vec::with_capacity(frame.depth_mm.len() * 2);
    for d in &frame.depth_mm {
        data.extend_from_slice(&d.to_le_bytes());
    }
    RawImage {
        timestamp: timestamp(log_time_ns),
        frame_id: camera_frame(cell),
        width: frame.width_px,
        height: frame.height_px,
        encoding: "16UC1".to_owned(),
        step: frame.width_px * 2,
        data: data.into(),
    }
    .encode_to_vec()
}

/// Decodes `/cellN/depth`; `timestamp_ns` is the message's log time.
pub fn decode_depth(bytes: &[u8], timestamp_ns: u64) -> Result<DepthFrame, DecodeError> {
    let image = RawImage::decode(bytes).map_err(|e| malformed("foxglove.RawImage", e))?;
    let invalid = |message: String| DecodeError::Invalid {
        what: "depth image",
        message,
    };
    if image.encoding != "16UC1" {
        return Err(invalid(format!(
            "encoding {:?}, expected 16UC1",
            image.encoding
        )));
    }
    let (w, h) = (image.width as usize, image.height as usize);
    let step = image.step as usize;
    if step < w * 2 || image.data.len() < step * h {
        return Err(invalid(format!(
            "{} bytes for {w} × {h} pixels with a {step}-byte row step",
            image.data.len()
        )));
    }
    let mut depth_mm = Vec::with_capacity(w * h);
    for row in image.data.chunks_exact(step).take(h) {
        depth_mm.extend(
            row[..w * 2]
                .chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]])),
        );
    }
    Ok(DepthFrame {
        timestamp_ns,
        width_px: image.width,
        height_px: image.height,
        depth_mm,
    })
}

/// `/cellN/camera_info` (no distortion: the simulated camera is an ideal pinhole).
pub fn encode_camera_info(cell: CellId, c: &CameraCalibration, log_time_ns: u64) -> Vec<u8> {
    FoxCalibration {
        timestamp: timestamp(log_time_ns),
        frame_id: camera_frame(cell),
        width: c.width_px,
        height: c.height_px,
        distortion_model: "plumb_bob".to_owned(),
        d: vec![0.0; 5],
        k: vec![c.fx_px, 0.0, c.cx_px, 0.0, c.fy_px, c.cy_px, 0.0, 0.0, 1.0],
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![
            c.fx_px, 0.0, c.cx_px, 0.0, 0.0, c.fy_px, c.cy_px, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
    }
    .encode_to_vec()
}

pub fn decode_camera_info(bytes: &[u8]) -> Result<CameraInfo, DecodeError> {
    let c =
        FoxCalibration::decode(bytes).map_err(|e| malformed("foxglove.CameraCalibration", e))?;
    if c.k.len() != 9 {
        return Err(DecodeError::Invalid {
            what: "camera calibration",
            message: format!("K has {} entries, expected 9", c.k.len()),
        });
    }
    Ok(CameraInfo {
        width_px: c.width,
        height_px: c.height,
        fx_px: c.k[0],
        fy_px: c.k[4],
        cx_px: c.k[2],
        cy_px: c.k[5],
    })
}

/// Rotation matrix → unit quaternion (Shepperd's method).
fn quaternion(r: &[[f64; 3]; 3]) -> Quaternion {
    let trace = r[0][0] + r[1][1] + r[2][2];
    let (x, y, z, w);
    if trace > 0.0 {
        let s = (trace + 1.0).sqrt() * 2.0;
        w = 0.25 * s;
        x = (r[2][1] - r[1][2]) / s;
        y = (r[0][2] - r[2][0]) / s;
        z = (r[1][0] - r[0][1]) / s;
    } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
        let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt() * 2.0;
        w = (r[2][1] - r[1][2]) / s;
        x = 0.25 * s;
        y = (r[0][1] + r[1][0]) / s;
        z = (r[0][2] + r[2][0]) / s;
    } else if r[1][1] > r[2][2] {
        let s = (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt() * 2.0;
        w = (r[0][2] - r[2][0]) / s;
        x = (r[0][1] + r[1][0]) / s;
        y = 0.25 * s;
        z = (r[1][2] + r[2][1]) / s;
    } else {
        let s = (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt() * 2.0;
        w = (r[1][0] - r[0][1]) / s;
        x = (r[0][2] + r[2][0]) / s;
        y = (r[1][2] + r[2][1]) / s;
        z = 0.25 * s;
    }
    Quaternion { x, y, z, w }
}

fn rotation(q: &Quaternion) -> [[f64; 3]; 3] {
    let n = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
        .sqrt()
        .max(1e-12);
    let (x, y, z, w) = (q.x / n, q.y / n, q.z / n, q.w / n);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// `/cellN/tf`: the camera frame in the tray frame, metres.
pub fn encode_tf(
    cell: CellId,
    tray_from_camera: &scoopnet_world::Pose,
    log_time_ns: u64,
) -> Vec<u8> {
    let t = tray_from_camera.translation_cm;
    FrameTransform {
        timestamp: timestamp(log_time_ns),
        parent_frame_id: tray_frame(cell),
        child_frame_id: camera_frame(cell),
        translation: Some(Vector3 {
            x: t.x / 100.0,
            y: t.y / 100.0,
            z: t.z / 100.0,
        }),
        rotation: Some(quaternion(&tray_from_camera.rotation)),
    }
    .encode_to_vec()
}

pub fn decode_tf(bytes: &[u8]) -> Result<scoopnet_world::Pose, DecodeError> {
    let tf = FrameTransform::decode(bytes).map_err(|e| malformed("foxglove.FrameTransform", e))?;
    let t = tf.translation.unwrap_or_default();
    let q = tf.rotation.unwrap_or(Quaternion {
        x: 0.0,
        y: 0.0,
        z: 0.0,
        w: 1.0,
    });
    Ok(scoopnet_world::Pose {
        rotation: rotation(&q),
        translation_cm: scoopnet_world::Vec3::new(t.x * 100.0, t.y * 100.0, t.z * 100.0),
    })
}

const HEIGHT_FIELD: &str = "height_mm";

/// A height-map as a `foxglove.Grid` in the tray frame: origin at the floor corner, cells of
/// `cell_cm`, one float32 field `height_mm`.
pub fn encode_grid(cell: CellId, map: &HeightMap, log_time_ns: u64) -> Vec<u8> {
    let mut data = Vec::with_capacity(map.heights_mm().len() * 4);
    for h in map.heights_mm() {
        data.extend_from_slice(&h.to_le_bytes());
    }
    let cell_m = f64::from(map.cell_cm()) / 100.0;
    Grid {
        timestamp: timestamp(log_time_ns),
        frame_id: tray_frame(cell),
        pose: Some(Pose {
            position: Some(Vector3::default()),
            orientation: Some(Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            }),
        }),
        column_count: map.width() as u32,
        cell_size: Some(Vector2 {
            x: cell_m,
            y: cell_m,
        }),
        row_stride: map.width() as u32 * 4,
        cell_stride: 4,
        fields: vec![PackedElementField {
            name: HEIGHT_FIELD.to_owned(),
            offset: 0,
            r#type: NumericType::Float32 as i32,
        }],
        data: data.into(),
    }
    .encode_to_vec()
}

pub fn decode_grid(bytes: &[u8]) -> Result<HeightMap, DecodeError> {
    let grid = Grid::decode(bytes).map_err(|e| malformed("foxglove.Grid", e))?;
    let invalid = |message: String| DecodeError::Invalid {
        what: "height-map grid",
        message,
    };
    let field = grid
        .fields
        .iter()
        .find(|f| f.name == HEIGHT_FIELD && f.r#type == NumericType::Float32 as i32)
        .ok_or_else(|| invalid(format!("no float32 field {HEIGHT_FIELD:?}")))?;
    let w = grid.column_count as usize;
    let (row, stride, offset) = (
        grid.row_stride as usize,
        grid.cell_stride as usize,
        field.offset as usize,
    );
    if w == 0 || stride < 4 || offset + 4 > stride || row < w * stride {
        return Err(invalid(format!(
            "{w} columns, cell stride {stride}, row stride {row}, field offset {offset}"
        )));
    }
    let h = grid.data.len() / row;
    if h == 0 || grid.data.len() != h * row {
        return Err(invalid(format!(
            "{} bytes is not a whole number of {row}-byte rows",
            grid.data.len()
        )));
    }
    let mut heights = Vec::with_capacity(w * h);
    for r in grid.data.chunks_exact(row) {
        for i in 0..w {
            let b = &r[i * stride + offset..i * stride + offset + 4];
            heights.push(f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
        }
    }
    let cell_cm = grid.cell_size.map_or(0.0, |c| c.x * 100.0) as f32;
    if !(cell_cm.is_finite() && cell_cm > 0.0) {
        return Err(invalid(format!("cell size {cell_cm} cm")));
    }
    HeightMap::from_vec(w, h, cell_cm, heights).ok_or_else(|| invalid("shape".to_owned()))
}

/// A region as a grid of 1 (in) and 0 (out) on cells of `cell_cm`.
pub fn region_grid(region: &Region, cell_cm: f32) -> HeightMap {
    let cells = region
        .cells()
        .iter()
        .map(|&c| f32::from(u8::from(c)))
        .collect();
    HeightMap::from_vec(region.width(), region.height(), cell_cm, cells).expect("region shape")
}

/// A `/cellN/goal/region` grid back as a region (cells above ½ are in).
pub fn decode_region(bytes: &[u8]) -> Result<Region, DecodeError> {
    let grid = decode_grid(bytes)?;
    let cells = grid.heights_mm().iter().map(|&v| v > 0.5).collect();
    Ok(Region::from_cells(grid.width(), grid.height(), cells).expect("grid shape"))
}

pub fn encode_json<T: Serialize>(value: &T) -> Vec<u8> {
    serde_json::to_vec(value).expect("records serialise")
}

pub fn decode_json<T: for<'de> Deserialize<'de>>(
    schema: &str,
    bytes: &[u8],
) -> Result<T, DecodeError> {
    serde_json::from_slice(bytes).map_err(|e| malformed(schema, e))
}

impl CellMessage {
    /// Decodes a message of `topic`, logged at `log_time_ns`.
    pub fn decode(topic: &Topic, bytes: &[u8], log_time_ns: u64) -> Result<Self, DecodeError> {
        Ok(match topic {
            Topic::Depth => CellMessage::Depth(decode_depth(bytes, log_time_ns)?),
            Topic::CameraInfo => CellMessage::CameraInfo(decode_camera_info(bytes)?),
            Topic::Tf => CellMessage::Tf(decode_tf(bytes)?),
            Topic::HeightMap => CellMessage::HeightMap(decode_grid(bytes)?),
            Topic::AfterScoop => CellMessage::AfterScoop(decode_grid(bytes)?),
            Topic::Goal => CellMessage::Goal(decode_grid(bytes)?),
            Topic::GoalRegion => CellMessage::GoalRegion(decode_region(bytes)?),
            Topic::Prediction(model) => CellMessage::Prediction {
                model: model.clone(),
                map: decode_grid(bytes)?,
            },
            Topic::Action => CellMessage::Action(decode_json(ACTION_SCHEMA_NAME, bytes)?),
            Topic::Events => CellMessage::Event(decode_json(EVENT_SCHEMA_NAME, bytes)?),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use scoopnet_world::{SimConfig, Simulator};

    #[test]
    fn topics_round_trip_through_their_names() {
        for topic in [
            Topic::Depth,
            Topic::CameraInfo,
            Topic::Tf,
            Topic::HeightMap,
            Topic::AfterScoop,
            Topic::Goal,
            Topic::GoalRegion,
            Topic::Prediction("scoop-dump".into()),
            Topic::Action,
            Topic::Events,
        ] {
            assert_eq!(
                Topic::parse(&topic.name(CellId(3))),
                Some((CellId(3), topic))
            );
        }
        assert_eq!(Topic::parse("/camera/depth"), None);
        assert_eq!(Topic::parse("/cellx/depth"), None);
        assert_eq!(Topic::parse("/cell1/unknown"), None);
    }

    #[test]
    fn foxglove_schemas_have_their_well_known_names() {
        let s = Topic::Depth.schema();
        assert_eq!(
            (s.name.as_str(), s.schema_encoding.as_str()),
            ("foxglove.RawImage", "protobuf")
        );
        assert_eq!(s.message_encoding, "protobuf");
        assert_eq!(Topic::Goal.schema().name, "foxglove.Grid");
        assert_eq!(Topic::Tf.schema().name, "foxglove.FrameTransform");
        assert_eq!(
            Topic::CameraInfo.schema().name,
            "foxglove.CameraCalibration"
        );
        let a = Topic::Action.schema();
        assert_eq!(
            (a.schema_encoding.as_str(), a.message_encoding.as_str()),
            ("jsonschema", "json")
        );
        for schema in [ACTION_JSON_SCHEMA, EVENT_JSON_SCHEMA] {
            serde_json::from_str::<serde_json::Value>(schema).expect("valid JSON");
        }
    }

    #[test]
    fn the_camera_pose_survives_the_quaternion() {
        let sim = Simulator::new(SimConfig::default(), 1);
        let pose = scoopnet_world::Cell::calibration(&sim).tray_from_camera;
        let back = decode_tf(&encode_tf(CellId(1), &pose, 5)).unwrap();
        for r in 0..3 {
            for c in 0..3 {
                assert!((pose.rotation[r][c] - back.rotation[r][c]).abs() < 1e-9);
            }
        }
        assert!((pose.translation_cm.z - back.translation_cm.z).abs() < 1e-9);
    }

    #[test]
    fn malformed_payloads_are_errors_not_panics() {
        assert!(decode_grid(b"\xff\xff\xff").is_err());
        assert!(decode_depth(&[0x0a, 0x05, 1], 0).is_err());
        let mut grid = encode_grid(CellId(1), &HeightMap::zeros(4, 3, 1.0), 0);
        grid.truncate(grid.len() - 5);
        assert!(decode_grid(&grid).is_err());
        assert!(decode_json::<ActionRecord>(ACTION_SCHEMA_NAME, b"{\"episode\": 1}").is_err());
    }
}
