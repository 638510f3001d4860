//! `scoopnet-cells`: running a cell. [`RecordedCell`] wraps any [`Cell`] (the simulator, a
//! replay, a real arm) with perception and a [`Recorder`], so that every state estimate, goal,
//! action, prediction and event lands in the cell's MCAP file as it happens. [`CellStatus`]
//! is a cell's state machine and [`Latest`] the latest-value slot it publishes through (the
//! server's cell runtime is built on both).

pub mod collect;
mod latest;
mod session;
mod status;

pub use collect::{CollectReport, CollectSpec, collect};
pub use latest::Latest;
pub use session::{CellSessionError, RecordedCell, SessionOptions};
pub use status::{CellEventKind, CellStatus, TransitionError};

pub use scoopnet_recording::Recorder;
pub use scoopnet_world::Cell;
