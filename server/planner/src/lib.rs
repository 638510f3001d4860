//! `scoopnet-planner`: the greedy cross-entropy-method policy of the paper (§5.1), the goal
//! metrics of the evaluation, and the model registry. Goals arrive as plain height-maps
//! (`scoopnet-goals` makes them).
//!
//! The planner sees models only through [`scoopnet_models::Dynamics`] and
//! [`scoopnet_models::Value`]; the candidates of an iteration go to the model in batches of up to
//! [`CANCEL_CHECK_CANDIDATES`] (one batch at the default N = 128), and a search can be cancelled
//! between batches ([`plan_cancellable`]).
//!
//! ```
//! use scoopnet_models::Oracle;
//! use scoopnet_goals::{PileSpec, pile_goal};
//! use scoopnet_planner::{CemConfig, Scorer, plan};
//! use scoopnet_world::{ActionBounds, SimConfig, SimRng, Simulator};
//!
//! let config = SimConfig::default();
//! let sim = Simulator::new(config.clone(), 1);
//! let goal = pile_goal(&config, &PileSpec::paper_default(&config));
//! let oracle = Oracle::new(config.clone(), 2);
//! let cem = CemConfig { candidates: 32, elites: 4, iterations: 2, ..CemConfig::default() };
//! let bounds = ActionBounds::for_config(&config);
//! let best = plan(&sim.height_map(), &goal, Scorer::Dynamics(&oracle), &bounds, &cem, &mut SimRng::seed_from_u64(3)).unwrap();
//! assert!(best.score_mm < sim.height_map().mean_abs_diff_mm(&goal));
//! ```

mod cem;
pub mod metrics;
pub mod registry;

pub use cem::{
    CANCEL_CHECK_CANDIDATES, CemConfig, CemError, Plan, Scorer, plan, plan_cancellable, plan_top,
    prediction_scores,
};
pub use registry::{LoadedModel, ModelChoice, ModelRegistry, RANDOM, cores};
