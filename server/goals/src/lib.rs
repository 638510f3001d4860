//! `scoopnet-goals`: every goal a cell can be given, in one place. Shapes (Gaussian piles,
//! text in Libre Baskerville Bold, drawn grids), their validation against a tray, goal files
//! (16-bit grey PNG in mm, JSON grids) and the server's saved-goal store.
//!
//! The planner takes a goal as a plain [`scoopnet_world::HeightMap`]: nothing here is needed
//! to plan, and no font library is linked into the planner.
//!
//! ```
//! use scoopnet_goals::{PileSpec, pile_goal, validate_goal};
//! use scoopnet_world::SimConfig;
//!
//! let config = SimConfig::default();
//! let goal = pile_goal(&config, &PileSpec::paper_default(&config));
//! assert!(validate_goal(&config, &goal).is_ok());
//! assert!((goal.volume_cm3() - 1000.0).abs() < 1.0);
//! ```

pub mod files;
mod shapes;
pub mod store;

pub use files::{GoalSource, load_goal_file, paper_pile};
pub use shapes::{
    GlyphSpec, GoalError, GoalGrid, LIBRE_BASKERVILLE_BOLD, PileSpec, glyph_goal, pile_goal,
    validate_goal,
};
pub use store::{GoalStore, SavedGoal, StoreError};
