//! `scoopnet-goals`: every goal a cell can be given, in one place. Shapes (Gaussian piles,
//! text in Libre Baskerville Bold, drawn grids), their validation against a tray, goal files
//! (16-bit grey PNG in mm, JSON grids), completing a shape so the goal holds the tray's media
//! ([`Remainder`], [`complete_goal`]), the region a goal is judged on ([`RegionChoice`],
//! [`shape_region`]), the nearest shape the beans can hold ([`holdable`]) and the server's
//! saved-goal store.
//!
//! The planner takes a goal as a plain [`scoopnet_world::Goal`] (heights and a region): nothing
//! here is needed to plan, and no font library is linked into the planner.
//!
//! ```
//! use scoopnet_goals::{PileSpec, Remainder, complete_goal, pile_goal, shape_region, validate_goal};
//! use scoopnet_world::{Half, Region, SimConfig, TrayGrid};
//!
//! let config = SimConfig::default();
//! let shape = pile_goal(&config, &PileSpec::paper_default(&config));
//! assert!(validate_goal(&config, &shape).is_ok());
//! assert!((shape.volume_cm3() - 1000.0).abs() < 1.0);
//! // Every goal a cell is given holds the tray's media: here the rest is levelled over
//! // the half the media starts in.
//! let goal = complete_goal(&config, &shape, Remainder::SourceHalf).unwrap();
//! assert!((goal.volume_cm3() - config.media.initial_volume_cm3()).abs() < 1.0);
//! // The pile is judged on the half it stands in; the other half is its supply.
//! let grid = TrayGrid::new(&config.tray);
//! assert_eq!(shape_region(&config, &shape), Region::half(&grid, Half::Right));
//! ```

pub mod files;
pub mod holdable;
pub mod random;
mod region;
mod remainder;
mod shapes;
pub mod store;

pub use files::{
    GoalOptions, GoalSource, ResolvedGoal, Target, g_task, g_task_goal, load_goal_file, pile_task,
    pile_task_goal,
};
pub use holdable::{Holdable, Steepness, holdable, steepness};
pub use random::{GoalMix, Placement, RandomGoal, ShapeKind, random_goal, random_goals};
pub use region::{RegionChoice, SHAPE_MEDIA_MM, shape_goal, shape_region};
pub use remainder::{OVERFULL_TOLERANCE, Remainder, complete_goal};
pub use shapes::{
    GlyphSpec, GoalError, GoalGrid, LIBRE_BASKERVILLE_BOLD, PileSpec, glyph_goal, pile_goal,
    validate_goal,
};
pub use store::{GoalStore, SavedGoal, StoreError};
