//! `scoopnet-cells`: running a cell. [`RecordedCell`] wraps any [`Cell`] (the simulator, a
//! replay, a real arm) with perception and a [`Recorder`], so that every state estimate, goal,
//! action, prediction and event lands in the cell's MCAP file as it happens. [`CellStatus`]
//! is a cell's state machine, [`RunBook`] owns every autonomous run, and [`runtime`] runs a cell on its own thread at the camera's
//! rate under a supervisor, publishing its live frames and state (what the server serves).

pub mod collect;
pub mod disk;
pub mod link;
pub mod runs;
pub mod runtime;
mod session;
mod status;

pub use collect::{CollectGoals, CollectReport, CollectSpec, collect};
pub use disk::{DiskUsage, RecordingsDisk};
pub use link::{CellLink, LiveCapture, LocalLink, RecordingState};
pub use runs::{Comparison, MAX_COMPARISON_RUNS, RunBook, RunError, RunPlan, RunRecord, RunState};
pub use runtime::{
    CellHandle, CellSnapshot, CellSource, LiveFrame, Planning, RuntimeOptions, Shared,
};
pub use session::{CellSessionError, RecordedCell, SessionOptions};
pub use status::{CellEventKind, CellStatus, TransitionError};

pub use scoopnet_recording::Recorder;
pub use scoopnet_world::Cell;
