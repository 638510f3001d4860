//! `scoopnet-cells`: running a cell. [`RecordedCell`] wraps any [`Cell`] (the simulator, a
//! replay, a real arm) with perception and a [`Recorder`], so that every state estimate, goal,
//! action, prediction and event lands in the cell's MCAP file as it happens.

pub mod collect;
mod session;

pub use collect::{CollectReport, CollectSpec, collect};
pub use session::{CellSessionError, RecordedCell, SessionOptions};

pub use scoopnet_recording::Recorder;
pub use scoopnet_world::Cell;
