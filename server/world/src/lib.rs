//! `scoopnet-world`: the simulated cell. A height-field tray of pinto beans with a divider,
//! the spoon's scoop & dump, and a rendered depth camera, behind the [`Cell`] interface.
//!
//! ```
//! use scoopnet_world::{Cell, ScoopDump, SimConfig, Simulator};
//!
//! let mut sim = Simulator::new(SimConfig::default(), 7);
//! let before = sim.tray().tray_volume_cm3();
//! let outcome = sim.step(&ScoopDump {
//!     start_x_cm: 5.0, start_y_cm: 24.0, start_angle_deg: 30.0,
//!     end_x_cm: 25.0, end_y_cm: 24.0, end_angle_deg: 30.0,
//!     roll_deg: 0.0, dump_x_cm: 48.0, dump_y_cm: 24.0,
//! }).unwrap();
//! assert!(outcome.scooped_cm3 > 20.0);
//! assert!(sim.tray().conservation_error_rel() < 1e-9);
//! let frame = sim.depth_frame().unwrap();
//! assert_eq!(frame.depth_mm.len(), 640 * 480);
//! # let _ = before;
//! ```

mod action;
mod camera;
mod cell;
pub mod clock;
mod config;
pub mod files;
mod geometry;
mod goal;
mod heightmap;
mod rng;
mod scoop;
mod sim;
mod tray;

pub use action::{
    ANGLE_RANGE_DEG, ActionBounds, ActionError, PARAMETER_NAMES, ROLL_RANGE_DEG, ScoopDump,
};
pub use camera::{CameraCalibration, DepthFrame, DepthRenderer};
pub use cell::{Cell, CellError, CellId, Executed};
pub use config::{
    CameraConfig, ConfigError, DepthNoiseConfig, Half, MediaConfig, SimConfig, SpoonConfig,
    TrayConfig,
};
pub use geometry::{Pose, Vec3};
pub use goal::{Goal, Region, RegionError};
pub use heightmap::HeightMap;
pub use rng::SimRng;
pub use scoop::{ActionOutcome, Physics, scoop_dump};
pub use sim::Simulator;
pub use tray::{CellRect, RelaxParams, Tray, TrayGrid};
