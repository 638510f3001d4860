//! Cells: what runs here, goals, previews with every model, single actions, restarts.

use app::wire::{
    CellGoal, CellInfo, ExecuteRequest, MissingModel, ModelPrediction, ModelsInfo,
    PreviewCandidate, PreviewResponse, Role,
};
use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use scoopnet_cells::runtime::{Control, PreviewRequest};

use super::goals::{goal_work, parse_cell_goal};
use super::{ApiResult, cell_config, invalid_goal, served};
use crate::WebState;
use crate::auth::{Operator, Viewer};
use crate::convert::{
    action_info, cell_goal, cem_config, engine_action, grid, holdability, region_mask, wire_action,
};
use crate::error::{ApiFailure, ApiPath, Body};

pub async fn models(_: Viewer, State(state): State<WebState>) -> Json<ModelsInfo> {
    let models = &state.fleet.shared.models;
    Json(ModelsInfo {
        loaded: models.names(),
        missing: models
            .missing()
            .iter()
            .map(|(model, reason)| MissingModel {
                model: model.name().to_owned(),
                reason: reason.clone(),
            })
            .collect(),
    })
}

pub async fn cells(_: Viewer, State(state): State<WebState>) -> Json<Vec<CellInfo>> {
    Json(
        state
            .fleet
            .cells
            .iter()
            .map(|c| c.info.borrow().info.clone())
            .collect(),
    )
}

pub async fn cell(
    _: Viewer,
    State(state): State<WebState>,
    ApiPath(cell): ApiPath<u8>,
) -> ApiResult<CellInfo> {
    Ok(Json(served(&state, cell)?.info.borrow().info.clone()))
}

/// `GET /api/cells/N/goal`: the cell's goal, the region it is judged on and how it stands
/// against the angle of repose (worked out once per goal, then kept).
pub async fn goal(
    _: Viewer,
    State(state): State<WebState>,
    ApiPath(cell): ApiPath<u8>,
) -> ApiResult<CellGoal> {
    let served = served(&state, cell)?;
    // The cell's own snapshot: a goal just set is there as soon as the PUT answered.
    let (goal, goal_seq) = {
        let snapshot = served.handle.snapshot();
        let snapshot = snapshot.borrow();
        (snapshot.goal.clone(), snapshot.goal_seq)
    };
    let goal =
        goal.ok_or_else(|| ApiFailure::not_found("goal", format!("cell {cell} has no goal yet")))?;
    let config = cell_config(served, &state.sim_config);
    let held = match served.holdable.cached(goal_seq) {
        Some(held) => held,
        None => {
            let (goal, config) = (goal.clone(), config.clone());
            let held = goal_work(&state, move || {
                holdability(&scoopnet_goals::holdable(&config, &goal))
            })
            .await?;
            served.holdable.keep(goal_seq, held.clone());
            held
        }
    };
    Ok(Json(CellGoal {
        goal: grid(&goal.map),
        region: region_mask(&goal.region),
        region_description: goal
            .region
            .describe(&scoopnet_world::TrayGrid::new(&config.tray)),
        holdable: held,
    }))
}

pub async fn set_goal(
    operator: Operator,
    State(state): State<WebState>,
    ApiPath(cell): ApiPath<u8>,
    Body(body): Body<serde_json::Map<String, serde_json::Value>>,
) -> ApiResult<CellInfo> {
    let request = parse_cell_goal(body)?;
    let served = served(&state, cell)?;
    let config = cell_config(served, &state.sim_config);
    let goal = goal_work(&state, move || cell_goal(request, &config))
        .await?
        .map_err(invalid_goal)?;
    served.handle.set_goal(goal, &operator.user).await?;
    Ok(Json(served.info.borrow().info.clone()))
}

/// The largest preview a viewer may ask for: candidates per iteration and iterations (about
/// a minute of the scoop & dump-net on two cores). Operators are held to the configured
/// budget instead ([`cem_within_budget`]).
pub const VIEWER_MAX_CANDIDATES: usize = 1024;
pub const VIEWER_MAX_ITERATIONS: usize = 5;

/// Refuses a search larger than `server.operator_cem_evaluations` (candidates × iterations):
/// an operator's preview, or each action's search of a run.
pub fn cem_within_budget(
    config: &crate::config::ServeConfig,
    cem: &app::wire::CemSettings,
) -> Result<(), ApiFailure> {
    let asked = cem.evaluations();
    let budget = config.operator_cem_evaluations;
    if asked > budget {
        let ahead = if cem.lookahead.depth > 1 {
            format!(
                " with a lookahead {} deep over a beam of {}",
                cem.lookahead.depth, cem.lookahead.beam
            )
        } else {
            String::new()
        };
        return Err(ApiFailure::invalid(
            "cem",
            format!(
                "cem: {} candidates × {} iterations{ahead} = {asked} model evaluations, over \
                 the server's budget of {budget} per search (server.operator_cem_evaluations)",
                cem.candidates, cem.iterations
            ),
        ));
    }
    Ok(())
}

pub async fn preview(
    viewer: Viewer,
    State(state): State<WebState>,
    ApiPath(cell): ApiPath<u8>,
    Body(request): Body<app::wire::PreviewRequest>,
) -> ApiResult<PreviewResponse> {
    if viewer.role != Role::Operator {
        let cem = &request.cem;
        for (field, got, most) in [
            ("cem.candidates", cem.candidates, VIEWER_MAX_CANDIDATES),
            ("cem.iterations", cem.iterations, VIEWER_MAX_ITERATIONS),
        ] {
            if got > most {
                return Err(ApiFailure::invalid(
                    field,
                    format!("{field}: a viewer's preview takes at most {most}, got {got}"),
                ));
            }
        }
        // A lookahead multiplies the work: the whole search is held to the same bound.
        let most = VIEWER_MAX_CANDIDATES * VIEWER_MAX_ITERATIONS;
        if cem.evaluations() > most {
            return Err(ApiFailure::invalid(
                "cem.lookahead",
                format!(
                    "cem: a viewer's preview takes at most {most} model evaluations, this one {}",
                    cem.evaluations()
                ),
            ));
        }
    }
    cem_within_budget(&state.config, &request.cem)?;
    let served = served(&state, cell)?;
    let result = served
        .handle
        .preview(PreviewRequest {
            model: request.model.clone(),
            cem: cem_config(&request.cem),
            top: request.top,
            seed: request.seed,
        })
        .await?;
    let candidates = result
        .candidates
        .iter()
        .map(|c| PreviewCandidate {
            action: wire_action(&c.action),
            score: c.score.is_finite().then_some(c.score),
            predictions: c
                .predictions
                .iter()
                .map(|(model, map, error_mm)| ModelPrediction {
                    model: model.clone(),
                    error_mm: *error_mm,
                    grid: grid(map),
                })
                .collect(),
            value_score: c.value_score,
        })
        .collect();
    Ok(Json(PreviewResponse {
        cell,
        model: request.model,
        elapsed_ms: result.elapsed_ms,
        state_version: result.state_version,
        error_mm: result.error_mm,
        state: grid(&result.state),
        goal: grid(&result.goal.map),
        region: region_mask(&result.goal.region),
        candidates,
        missing_models: state
            .fleet
            .shared
            .models
            .missing()
            .iter()
            .map(|(m, _)| m.name().to_owned())
            .collect(),
    }))
}

pub async fn execute(
    operator: Operator,
    State(state): State<WebState>,
    ApiPath(cell): ApiPath<u8>,
    Body(request): Body<ExecuteRequest>,
) -> ApiResult<app::wire::ActionInfo> {
    let served = served(&state, cell)?;
    let summary = served
        .handle
        .execute(
            engine_action(&request.action),
            &operator.user,
            request.planned_for,
        )
        .await?;
    tracing::info!(target: "audit", cell, user = operator.user, "action executed");
    Ok(Json(action_info(&summary)))
}

pub async fn restart(
    operator: Operator,
    State(state): State<WebState>,
    ApiPath(cell): ApiPath<u8>,
) -> ApiResult<CellInfo> {
    let served = served(&state, cell)?;
    served
        .handle
        .control(Control::Restart, &operator.user)
        .await?;
    Ok(Json(served.info.borrow().info.clone()))
}

/// Fault injection (only with `fault_injection = true`): the cell's thread panics.
pub async fn fault(
    operator: Operator,
    State(state): State<WebState>,
    ApiPath(cell): ApiPath<u8>,
) -> Result<StatusCode, ApiFailure> {
    if !state.config.fault_injection {
        return Err(ApiFailure::not_found(
            "fault_injection",
            "fault injection is off (server.fault_injection = false)",
        ));
    }
    let served = served(&state, cell)?;
    tracing::warn!(target: "audit", cell, user = operator.user, "fault injected");
    served.handle.inject_panic();
    Ok(StatusCode::ACCEPTED)
}
