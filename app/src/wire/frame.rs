//! Binary grid frames: height-maps, depth previews, predictions and goals on `/ws`, and the
//! replay's height-maps over HTTP.

use serde::{Deserialize, Serialize};

use super::WIRE_VERSION;

/// What a binary grid frame carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GridKind {
    /// A cell's live height-map: f32 mm per cell.
    HeightMap = 1,
    /// A downsampled depth image: u16 mm per pixel (0 = no return).
    Depth = 2,
    /// A model's predicted height-map (previews): f32 mm per cell.
    Prediction = 3,
    /// A cell's goal: f32 mm per cell.
    Goal = 4,
    /// Where a cell's goal is judged: f32 1 in the region's cells, 0 elsewhere; sent with
    /// each goal, the same `seq`.
    Region = 5,
}

impl GridKind {
    fn from_u8(v: u8) -> Option<Self> {
        Some(match v {
            1 => GridKind::HeightMap,
            2 => GridKind::Depth,
            3 => GridKind::Prediction,
            4 => GridKind::Goal,
            5 => GridKind::Region,
            _ => return None,
        })
    }

    /// Bytes per value: 4 (f32) for maps, 2 (u16) for depth.
    pub fn value_bytes(self) -> usize {
        match self {
            GridKind::Depth => 2,
            _ => 4,
        }
    }
}

/// Length of a grid frame's header in bytes.
pub const GRID_HEADER_BYTES: usize = 32;

/// The largest grid a frame may carry (a 640 × 480 depth image).
pub const MAX_GRID_VALUES: usize = 640 * 480;

/// One binary websocket frame: a small versioned header, then the grid as raw little-endian
/// values, row-major (row 0 first).
///
/// | offset | type | field |
/// | --- | --- | --- |
/// | 0 | u16 | `WIRE_VERSION` |
/// | 2 | u8 | kind ([`GridKind`]) |
/// | 3 | u8 | cell number (1–7; 0 = not a cell's) |
/// | 4 | u64 | sequence number of this kind for this cell |
/// | 12 | u16 | width |
/// | 14 | u16 | height |
/// | 16 | f32 | cell size, cm (pixel pitch for depth: 0) |
/// | 20 | u32 | reserved, 0 |
/// | 24 | u64 | capture time, µs since the Unix epoch (0 = not a capture) |
/// | 32 | f32 or u16 × width × height | the values |
#[derive(Debug, Clone, PartialEq)]
pub struct GridFrame {
    pub kind: GridKind,
    pub cell: u8,
    pub seq: u64,
    pub width: u16,
    pub height: u16,
    pub cell_cm: f32,
    /// When the camera frame behind it was taken, µs since the Unix epoch.
    pub captured_us: u64,
    pub values: GridValues,
}

#[derive(Debug, Clone, PartialEq)]
pub enum GridValues {
    F32(Vec<f32>),
    U16(Vec<u16>),
}

/// Why a binary frame was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FrameError {
    TooShort(usize),
    Version(u16),
    Kind(u8),
    Size { expected: usize, got: usize },
    TooLarge(usize),
}

impl std::fmt::Display for FrameError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FrameError::TooShort(n) => write!(
                f,
                "grid frame of {n} bytes is shorter than its {GRID_HEADER_BYTES}-byte header"
            ),
            FrameError::Version(v) => write!(
                f,
                "grid frame has wire version {v}, this side speaks {WIRE_VERSION}"
            ),
            FrameError::Kind(k) => write!(f, "grid frame has unknown kind {k}"),
            FrameError::Size { expected, got } => write!(
                f,
                "grid frame should have {expected} bytes of values, has {got}"
            ),
            FrameError::TooLarge(n) => {
                write!(f, "grid of {n} values is larger than {MAX_GRID_VALUES}")
            }
        }
    }
}

impl std::error::Error for FrameError {}

impl GridFrame {
    /// The frame's bytes.
    pub fn encode(&self) -> Vec<u8> {
        let n = usize::from(self.width) * usize::from(self.height);
        let mut out = Vec::with_capacity(GRID_HEADER_BYTES + n * self.kind.value_bytes());
        out.extend_from_slice(&WIRE_VERSION.to_le_bytes());
        out.push(self.kind as u8);
        out.push(self.cell);
        out.extend_from_slice(&self.seq.to_le_bytes());
        out.extend_from_slice(&self.width.to_le_bytes());
        out.extend_from_slice(&self.height.to_le_bytes());
        out.extend_from_slice(&self.cell_cm.to_le_bytes());
        out.extend_from_slice(&0u32.to_le_bytes());
        out.extend_from_slice(&self.captured_us.to_le_bytes());
        match &self.values {
            GridValues::F32(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
            GridValues::U16(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
        }
        out
    }

    /// Parses and checks a frame: version, kind, and exactly width × height values.
    pub fn decode(bytes: &[u8]) -> Result<Self, FrameError> {
        if bytes.len() < GRID_HEADER_BYTES {
            return Err(FrameError::TooShort(bytes.len()));
        }
        let u16_at = |k: usize| u16::from_le_bytes([bytes[k], bytes[k + 1]]);
        let version = u16_at(0);
        if version != WIRE_VERSION {
            return Err(FrameError::Version(version));
        }
        let kind = GridKind::from_u8(bytes[2]).ok_or(FrameError::Kind(bytes[2]))?;
        let seq = u64::from_le_bytes(bytes[4..12].try_into().expect("8 bytes"));
        let (width, height) = (u16_at(12), u16_at(14));
        let cell_cm = f32::from_le_bytes(bytes[16..20].try_into().expect("4 bytes"));
        let captured_us = u64::from_le_bytes(bytes[24..32].try_into().expect("8 bytes"));
        let n = usize::from(width) * usize::from(height);
        if n > MAX_GRID_VALUES {
            return Err(FrameError::TooLarge(n));
        }
        let body = &bytes[GRID_HEADER_BYTES..];
        let expected = n * kind.value_bytes();
        if body.len() != expected {
            return Err(FrameError::Size {
                expected,
                got: body.len(),
            });
        }
        let values = match kind.value_bytes() {
            2 => GridValues::U16(
                body.chunks_exact(2)
                    .map(|b| u16::from_le_bytes([b[0], b[1]]))
                    .collect(),
            ),
            _ => GridValues::F32(
                body.chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
            ),
        };
        Ok(Self {
            kind,
            cell: bytes[3],
            seq,
            width,
            height,
            cell_cm,
            captured_us,
            values,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_frames_round_trip_and_bad_ones_say_why() {
        let map = GridFrame {
            kind: GridKind::HeightMap,
            cell: 3,
            seq: 99,
            width: 4,
            height: 2,
            cell_cm: 1.0,
            captured_us: 1_765_584_000_123_456,
            values: GridValues::F32(vec![0.0, 1.5, 2.0, 3.25, 4.0, 5.0, 6.0, 7.0]),
        };
        let bytes = map.encode();
        assert_eq!(bytes.len(), GRID_HEADER_BYTES + 8 * 4);
        assert_eq!(&bytes[..2], &WIRE_VERSION.to_le_bytes());
        assert_eq!(
            &bytes[GRID_HEADER_BYTES..GRID_HEADER_BYTES + 4],
            &0f32.to_le_bytes()
        );
        assert_eq!(GridFrame::decode(&bytes).unwrap(), map);
        let depth = GridFrame {
            kind: GridKind::Depth,
            values: GridValues::U16(vec![1, 2, 3, 4, 5, 6, 7, 65535]),
            ..map.clone()
        };
        assert_eq!(GridFrame::decode(&depth.encode()).unwrap(), depth);
        assert_eq!(
            GridFrame::decode(&bytes[..10]),
            Err(FrameError::TooShort(10))
        );
        assert_eq!(
            GridFrame::decode(&bytes[..bytes.len() - 1]),
            Err(FrameError::Size {
                expected: 32,
                got: 31
            })
        );
        let mut wrong = bytes.clone();
        wrong[2] = 9;
        assert_eq!(GridFrame::decode(&wrong), Err(FrameError::Kind(9)));
        wrong = bytes.clone();
        wrong[0] = 0xFF;
        assert!(matches!(
            GridFrame::decode(&wrong),
            Err(FrameError::Version(_))
        ));
        wrong = bytes;
        wrong[12..16].copy_from_slice(&[0xFF, 0xFF, 0xFF, 0xFF]);
        assert!(matches!(
            GridFrame::decode(&wrong),
            Err(FrameError::TooLarge(_))
        ));
    }
}
