//! The interface a cell implements: the simulator now, a real arm-and-camera driver later.

use crate::action::{ActionError, ScoopDump};
use crate::camera::{CameraCalibration, DepthFrame};
use crate::config::TrayConfig;
use crate::scoop::ActionOutcome;

/// A cell's number, from 1 (`cell3` in topics, file names and logs).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(transparent)]
pub struct CellId(pub u8);

impl CellId {
    /// The `n`-th cell of a list, numbered from 1 (`None` past 255).
    pub fn nth(index: usize) -> Option<Self> {
        u8::try_from(index + 1).ok().map(Self)
    }

    /// Its place in a list of cells numbered from 1 (`None` for cell 0).
    pub fn index(self) -> Option<usize> {
        usize::from(self.0).checked_sub(1)
    }
}

impl std::str::FromStr for CellId {
    type Err = std::num::ParseIntError;

    /// A cell number as topics and metadata write it (`3`).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        s.parse().map(Self)
    }
}

impl std::fmt::Display for CellId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// Why a cell could not do what it was asked.
#[derive(Debug, thiserror::Error)]
pub enum CellError {
    #[error(transparent)]
    InvalidAction(#[from] ActionError),
    #[error("the arm failed: {0}")]
    Arm(String),
    #[error("the camera failed: {0}")]
    Camera(String),
    #[error("the cell's source has no more data")]
    Exhausted,
}

/// An executed action, and (from a simulator only) what really happened.
#[derive(Debug, Clone)]
pub struct Executed {
    pub action: ScoopDump,
    /// Ground truth; `None` on real hardware.
    pub truth: Option<ActionOutcome>,
    /// A depth frame taken between the scoop and the dump, the spoon lifted out of view (the
    /// scoop & dump-net's intermediate state); `None` where the cell cannot take one.
    pub after_scoop_frame: Option<DepthFrame>,
}

/// A robot cell: an arm with a spoon over a tray, and a depth camera looking at it.
pub trait Cell: Send {
    /// The depth camera's intrinsics and its pose in the tray frame.
    fn calibration(&self) -> CameraCalibration;

    /// The tray's geometry, for perception.
    fn tray_config(&self) -> TrayConfig;

    /// Performs one scoop & dump and returns when the arm is out of the camera's view again.
    fn execute(&mut self, action: &ScoopDump) -> Result<Executed, CellError>;

    /// The next depth frame (the camera runs at its frame rate).
    fn depth_frame(&mut self) -> Result<DepthFrame, CellError>;

    /// Puts the tray back to the start of an episode (a person does it on a real cell).
    fn reset_episode(&mut self) -> Result<(), CellError>;
}

/// A boxed cell is a cell, so a runtime can hold simulators, replays and real arms alike.
impl<C: Cell + ?Sized> Cell for Box<C> {
    fn calibration(&self) -> CameraCalibration {
        (**self).calibration()
    }

    fn tray_config(&self) -> TrayConfig {
        (**self).tray_config()
    }

    fn execute(&mut self, action: &ScoopDump) -> Result<Executed, CellError> {
        (**self).execute(action)
    }

    fn depth_frame(&mut self) -> Result<DepthFrame, CellError> {
        (**self).depth_frame()
    }

    fn reset_episode(&mut self) -> Result<(), CellError> {
        (**self).reset_episode()
    }
}
