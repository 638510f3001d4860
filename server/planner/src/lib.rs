//! `scoopnet-planner`: the greedy cross-entropy-method policy of the paper (§5.1), with
//! candidates proposed toward the goal ([`proposals`]) and an optional short lookahead, the
//! goal metrics of the evaluation, and the model registry. Goals arrive as
//! [`scoopnet_world::Goal`]s (heights and the region they are judged on; `scoopnet-goals`
//! makes them).
//!
//! The planner sees models only through [`scoopnet_models::Dynamics`] and
//! [`scoopnet_models::Value`]; the candidates of an iteration go to the model in batches of up to
//! [`CANCEL_CHECK_CANDIDATES`] (one batch at the default N = 128), and a search can be cancelled
//! between batches ([`plan_cancellable`]).
//!
//! ```
//! use scoopnet_models::Oracle;
//! use scoopnet_planner::metrics::region_error_mm;
//! use scoopnet_planner::{ActionSpace, CemConfig, Scorer, plan};
//! use scoopnet_world::{SimConfig, SimRng, Simulator};
//!
//! let config = SimConfig::default();
//! let sim = Simulator::new(config.clone(), 1);
//! let goal = scoopnet_goals::pile_task_goal(&config);
//! let oracle = Oracle::new(config.clone(), 2);
//! let cem = CemConfig { candidates: 32, elites: 4, iterations: 2, ..CemConfig::default() };
//! let space = ActionSpace::for_config(&config);
//! let best = plan(&sim.height_map(), &goal, Scorer::Dynamics(&oracle), &space, &cem, &mut SimRng::seed_from_u64(3)).unwrap();
//! assert!(best.score_mm < region_error_mm(&sim.height_map(), &goal, 0.0));
//! ```

mod cem;
pub mod metrics;
pub mod proposals;
pub mod registry;

pub use cem::{
    CANCEL_CHECK_CANDIDATES, CemConfig, CemError, Lookahead, Plan, Proposer, Scorer, plan,
    plan_cancellable, plan_top, prediction_scores, worst_view_scores,
};
pub use proposals::{ActionSpace, Proposals, TransportPlan};
pub use registry::{LoadedModel, ModelChoice, ModelRegistry, RANDOM, cores};
