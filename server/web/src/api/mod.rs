//! The JSON API under `/api`. Reading needs a login ([`Viewer`]); every change needs the
//! operator role ([`Operator`]). Each handler validates everything before it changes anything.
//!
//! | module | routes |
//! | --- | --- |
//! | [`cells`] | `/models`, `/cells`, a cell's goal, preview, execute, restart, fault |
//! | [`runs`] | `/runs`: propose, approve, withdraw, pause, resume, abort, history |
//! | [`comparisons`] | `/comparisons`: one goal on several cells and models, approved in one step; CSV |
//! | [`recordings`] | `/recordings`: list, download, a recording's height-maps |
//! | [`goals`] | `/tray`, `/goals`: saved goals, rendering, the font |

pub mod cells;
pub mod comparisons;
pub mod goals;
pub mod recordings;
pub mod runs;

use axum::Json;
use scoopnet_world::SimConfig;

use super::WebState;
use super::error::ApiFailure;
use super::fleet::ServedCell;
use crate::convert::cell_id;

type ApiResult<T> = Result<Json<T>, ApiFailure>;

/// Cell `cell` of the fleet, or a 404 naming the cells there are.
fn served(state: &WebState, cell: u8) -> Result<&ServedCell, ApiFailure> {
    state.fleet.cell(cell_id(cell)).ok_or_else(|| {
        ApiFailure::not_found(
            "cell",
            format!(
                "no cell {cell}: this server runs cells 1 to {}",
                state.fleet.cells.len()
            ),
        )
    })
}

/// The tray config goals are checked against: the cell's own tray.
fn cell_config(served: &ServedCell, base: &SimConfig) -> SimConfig {
    served
        .handle
        .source()
        .sim_config()
        .cloned()
        .unwrap_or_else(|| base.clone())
}

/// A goal the tray does not take, as a 422 naming the field.
fn invalid_goal(e: scoopnet_goals::GoalError) -> ApiFailure {
    ApiFailure::invalid(&format!("goal.{}", e.field), e.to_string())
}
