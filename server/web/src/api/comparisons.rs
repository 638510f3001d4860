//! Comparisons: one goal sent to several cells at once, each planning with its own model (or
//! CEM settings), approved in one step and watched side by side (the paper's Figure 5, live).
//! The run book ([`scoopnet_cells::RunBook`]) owns them with the runs they are made of; each
//! run is checked exactly as a single proposal is ([`super::runs::checked_plan`]).

use app::wire::{ComparisonInfo, ComparisonProposal, RunProposal};
use axum::Json;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use scoopnet_cells::{MAX_COMPARISON_RUNS, RunError};

use super::runs::{ShapedGoals, checked_plan, start_approved};
use super::{ApiResult, served};
use crate::WebState;
use crate::auth::{Operator, Viewer};
use crate::convert::{comparison_info, describe_goal, wire_cell};
use crate::error::{ApiFailure, ApiPath, Body};

fn info_of(state: &WebState, id: u64) -> Result<ComparisonInfo, ApiFailure> {
    let (comparison, runs) = state
        .runs
        .comparison(id)
        .ok_or(RunError::NoComparison(id))?;
    Ok(comparison_info(&comparison, &runs))
}

/// The most comparisons `GET /api/comparisons` lists (each with its runs' error series).
pub const LISTED_COMPARISONS: usize = 100;

/// The newest comparisons (at most [`LISTED_COMPARISONS`]), with their runs.
pub async fn comparisons(_: Viewer, State(state): State<WebState>) -> Json<Vec<ComparisonInfo>> {
    Json(
        state
            .runs
            .comparisons()
            .into_iter()
            .take(LISTED_COMPARISONS)
            .filter_map(|c| info_of(&state, c.id).ok())
            .collect(),
    )
}

pub async fn comparison(
    _: Viewer,
    State(state): State<WebState>,
    ApiPath(id): ApiPath<u64>,
) -> ApiResult<ComparisonInfo> {
    Ok(Json(info_of(&state, id)?))
}

/// The error of every run after every action, as CSV (a download).
pub async fn csv(
    _: Viewer,
    State(state): State<WebState>,
    ApiPath(id): ApiPath<u64>,
) -> Result<Response, ApiFailure> {
    let info = info_of(&state, id)?;
    Ok((
        [
            (header::CONTENT_TYPE, "text/csv; charset=utf-8".to_owned()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"comparison-{id}.csv\""),
            ),
        ],
        info.errors_csv(),
    )
        .into_response())
}

/// Proposes a comparison: every arm is checked as a run proposal would be (refusals name
/// `arms[k].field`), then its runs are recorded together, all or none.
pub async fn propose(
    operator: Operator,
    State(state): State<WebState>,
    Body(proposal): Body<ComparisonProposal>,
) -> ApiResult<ComparisonInfo> {
    if !(2..=MAX_COMPARISON_RUNS).contains(&proposal.arms.len()) {
        return Err(ApiFailure::invalid(
            "arms",
            format!(
                "arms: a comparison has 2 to {MAX_COMPARISON_RUNS} cells, got {}",
                proposal.arms.len()
            ),
        ));
    }
    let mut cells: Vec<u8> = proposal.arms.iter().map(|a| a.cell).collect();
    cells.sort_unstable();
    if let Some(twice) = cells.windows(2).find(|w| w[0] == w[1]) {
        return Err(ApiFailure::invalid(
            "arms",
            format!("arms: cell {} is in the comparison twice", twice[0]),
        ));
    }
    let name = match proposal.name.as_deref().map(str::trim) {
        Some(name) if name.is_empty() || name.chars().count() > 64 => {
            return Err(ApiFailure::invalid(
                "name",
                "name: 1 to 64 printable characters",
            ));
        }
        Some(name) if name.chars().any(char::is_control) => {
            return Err(ApiFailure::invalid(
                "name",
                "name: 1 to 64 printable characters",
            ));
        }
        Some(name) => name.to_owned(),
        None => {
            let models: Vec<&str> = proposal.arms.iter().map(|a| a.model.as_str()).collect();
            let goal = proposal
                .goal_name
                .clone()
                .unwrap_or_else(|| "a goal".into());
            format!("{goal}: {}", models.join(" vs "))
        }
    };
    let mut shaped = ShapedGoals::new();
    let mut plans = Vec::with_capacity(proposal.arms.len());
    for (k, arm) in proposal.arms.iter().enumerate() {
        let run = RunProposal {
            cell: arm.cell,
            model: arm.model.clone(),
            actions: proposal.actions,
            cem: arm.cem.clone(),
            seed: proposal.seed,
            goal: Some(proposal.goal.clone()),
            remainder: proposal.remainder,
            region: proposal.region.clone(),
            target: proposal.target,
            goal_name: proposal.goal_name.clone(),
        };
        let plan = checked_plan(&state, run, &mut shaped)
            .await
            .map_err(|failure| failure.within(&format!("arms[{k}]")))?;
        plans.push(plan);
    }
    let goal_label = plans
        .first()
        .map(|p| p.goal_label.clone())
        .unwrap_or_else(|| describe_goal(Some(&proposal.goal), proposal.remainder));
    let (comparison, runs) =
        state
            .runs
            .propose_comparison(name, goal_label, plans, &operator.user)?;
    tracing::info!(target: "audit", comparison = comparison.id, runs = ?comparison.runs, user = operator.user, "comparison proposed");
    Ok(Json(comparison_info(&comparison, &runs)))
}

/// Approves every proposed run of the comparison in one step and starts each on its cell. A
/// cell that does not take its run (busy with another run, say) leaves that run awaiting
/// approval, as the answer shows (and the log says why). Refused (409) when none of its runs
/// awaits approval, or none started.
pub async fn approve(
    operator: Operator,
    State(state): State<WebState>,
    ApiPath(id): ApiPath<u64>,
) -> Result<Response, ApiFailure> {
    let approved = state.runs.approve_comparison(id, &operator.user)?;
    if approved.is_empty() {
        return Err(ApiFailure::conflict(
            "state",
            format!("comparison {id} has no run awaiting approval"),
        ));
    }
    let mut refused = Vec::new();
    for run in &approved {
        let started = match served(&state, wire_cell(run.cell)) {
            Ok(served) => start_approved(&state, served, run.id, &operator.user).await,
            Err(failure) => {
                let _ = state.runs.unapprove(run.id);
                Err(failure)
            }
        };
        if let Err(failure) = started {
            refused.push(format!(
                "run {} on cell {}: {}",
                run.id, run.cell, failure.body.error
            ));
        }
    }
    tracing::info!(target: "audit", comparison = id, user = operator.user, started = approved.len() - refused.len(), refused = ?refused, "comparison approved");
    let info = info_of(&state, id)?;
    if refused.len() == approved.len() {
        return Err(ApiFailure::conflict(
            "state",
            format!("no run of comparison {id} started: {}", refused.join("; ")),
        ));
    }
    Ok(Json(info).into_response())
}

/// Withdraws every run of the comparison that still awaits approval.
pub async fn withdraw(
    operator: Operator,
    State(state): State<WebState>,
    ApiPath(id): ApiPath<u64>,
) -> ApiResult<ComparisonInfo> {
    let info = info_of(&state, id)?;
    for run in &info.runs {
        match state.runs.withdraw(run.id, &operator.user) {
            Ok(_) | Err(RunError::Refused { .. }) => {}
            Err(e) => return Err(e.into()),
        }
    }
    tracing::info!(target: "audit", comparison = id, user = operator.user, "comparison withdrawn");
    Ok(Json(info_of(&state, id)?))
}
