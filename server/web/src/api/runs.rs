//! Runs: proposals, approvals, withdrawals and the controls of a live run. The run book
//! ([`scoopnet_cells::RunBook`]) decides every transition atomically; these handlers only
//! check the request, ask, and answer with what the book then holds. None of them waits for
//! an outcome by polling: a cell updates the book before it answers a command.

use app::wire::{RunInfo, RunProposal};
use axum::Json;
use axum::extract::State;
use scoopnet_cells::runtime::Control;
use scoopnet_cells::{RunError, RunPlan, RunState};

use super::goals::goal_work;
use super::{ApiResult, cell_config, invalid_goal, served};
use crate::WebState;
use crate::auth::{Operator, Viewer};
use crate::convert::{
    CellGoalRequest, cell_goal, cell_id, cem_config, describe_goal, run_info, wire_cell,
};
use crate::error::{ApiFailure, ApiPath, Body};

/// The largest run an operator may propose.
pub const MAX_RUN_ACTIONS: u32 = 10_000;

pub async fn runs(_: Viewer, State(state): State<WebState>) -> Json<Vec<RunInfo>> {
    Json(state.runs.list().iter().map(run_info).collect())
}

fn run_of(state: &WebState, id: u64) -> Result<scoopnet_cells::RunRecord, ApiFailure> {
    state
        .runs
        .get(id)
        .ok_or_else(|| RunError::NotFound(id).into())
}

pub async fn run(
    _: Viewer,
    State(state): State<WebState>,
    ApiPath(id): ApiPath<u64>,
) -> ApiResult<RunInfo> {
    Ok(Json(run_info(&run_of(&state, id)?)))
}

/// The tray a run left and its goal (404 until it has ended, or for a run that ended before
/// trays were kept).
pub async fn tray(
    _: Viewer,
    State(state): State<WebState>,
    ApiPath(id): ApiPath<u64>,
) -> ApiResult<app::wire::RunTray> {
    run_of(&state, id)?;
    let kept = state.runs.final_tray(id).ok_or_else(|| {
        ApiFailure::not_found(
            "tray",
            format!(
                "run {id} has no final tray: it has not ended, or ended before trays were kept"
            ),
        )
    })?;
    Ok(Json(app::wire::RunTray {
        tray: crate::convert::wire_grid(kept.tray),
        goal: crate::convert::wire_grid(kept.goal),
    }))
}

pub async fn propose(
    operator: Operator,
    State(state): State<WebState>,
    Body(proposal): Body<RunProposal>,
) -> ApiResult<RunInfo> {
    let plan = checked_plan(&state, proposal, &mut Vec::new()).await?;
    let run = state.runs.propose(plan, &operator.user)?;
    tracing::info!(target: "audit", run = run.id, cell = %run.cell, user = operator.user, model = run.model, actions = run.actions, "run proposed");
    Ok(Json(run_info(&run)))
}

/// Goals already shaped for a tray config: the runs of a comparison share one goal request,
/// so cells with the same tray shape it once.
pub(super) type ShapedGoals = Vec<(scoopnet_world::SimConfig, scoopnet_goals::GoalGrid)>;

/// A proposal checked (its cell, model, actions, CEM settings, goal) and made into the plan
/// the run book records; refusals name the field. `shaped`: the goals shaped so far for this
/// same request.
pub(super) async fn checked_plan(
    state: &WebState,
    proposal: RunProposal,
    shaped: &mut ShapedGoals,
) -> Result<RunPlan, ApiFailure> {
    let served = served(state, proposal.cell)?;
    if !(1..=MAX_RUN_ACTIONS).contains(&proposal.actions) {
        return Err(ApiFailure::invalid(
            "actions",
            format!(
                "actions: must be in [1, {MAX_RUN_ACTIONS}], got {}",
                proposal.actions
            ),
        ));
    }
    let models = &state.fleet.shared.models;
    if !models.knows(&proposal.model) {
        return Err(ApiFailure::invalid(
            "model",
            format!(
                "model {} is not loaded (loaded: {})",
                proposal.model,
                models.names().join(", ")
            ),
        ));
    }
    let cem = cem_config(&proposal.cem);
    cem.validate()
        .map_err(|e| ApiFailure::invalid(&format!("cem.{}", e.field), e.to_string()))?;
    super::cells::cem_within_budget(&state.config, &proposal.cem)?;
    if !served.handle.source().can_act() {
        return Err(ApiFailure::conflict(
            "cell",
            format!("cell {} replays a recording: it cannot run", proposal.cell),
        ));
    }
    // The cell's own snapshot, not the fleet's copy of it (which follows a moment later).
    if proposal.goal.is_none() && served.handle.snapshot().borrow().goal.is_none() {
        return Err(ApiFailure::conflict(
            "goal",
            format!(
                "cell {} has no goal: set one on the cell, or give the run a goal",
                proposal.cell
            ),
        ));
    }
    if let Some(name) = &proposal.goal_name
        && (name.is_empty() || name.chars().count() > 64 || name.chars().any(char::is_control))
    {
        return Err(ApiFailure::invalid(
            "goal_name",
            "goal_name: 1 to 64 printable characters",
        ));
    }
    // A goal given with the proposal is checked now and set on the cell at approval.
    let goal = match &proposal.goal {
        Some(request) => {
            let config = cell_config(served, &state.sim_config);
            if let Some((_, grid)) = shaped.iter().find(|(c, _)| *c == config) {
                return Ok(plan_of(proposal, Some(grid.clone()), cem));
            }
            let request = CellGoalRequest {
                goal: request.clone(),
                remainder: proposal.remainder,
                region: proposal.region.clone(),
                target: proposal.target,
            };
            let shape_with = config.clone();
            let goal = goal_work(state, move || cell_goal(request, &shape_with))
                .await?
                .map_err(invalid_goal)?;
            let grid = scoopnet_goals::GoalGrid::from_goal(&goal);
            shaped.push((config, grid.clone()));
            Some(grid)
        }
        None => None,
    };
    Ok(plan_of(proposal, goal, cem))
}

fn plan_of(
    proposal: RunProposal,
    goal: Option<scoopnet_goals::GoalGrid>,
    cem: scoopnet_planner::CemConfig,
) -> RunPlan {
    RunPlan {
        cell: cell_id(proposal.cell),
        goal_label: match &proposal.goal_name {
            Some(name) => format!(
                "saved goal \u{201c}{name}\u{201d} ({})",
                describe_goal(proposal.goal.as_ref(), proposal.remainder)
            ),
            None => describe_goal(proposal.goal.as_ref(), proposal.remainder),
        },
        goal,
        model: proposal.model,
        actions: proposal.actions,
        cem,
        seed: proposal.seed,
    }
}

/// Approves a proposed run and starts it on its cell. Exactly one of a racing approval and
/// withdrawal succeeds; a run that is withdrawn or aborted first never starts.
pub async fn approve(
    operator: Operator,
    State(state): State<WebState>,
    ApiPath(id): ApiPath<u64>,
) -> ApiResult<RunInfo> {
    let served = served(&state, wire_cell(run_of(&state, id)?.cell))?;
    let run = state.runs.approve(id, &operator.user)?;
    start_approved(&state, served, id, &operator.user).await?;
    tracing::info!(target: "audit", run = id, cell = %run.cell, user = operator.user, proposed_by = run.proposed_by, "run approved");
    Ok(Json(run_info(&run_of(&state, id)?)))
}

/// Starts approved run `id` on its cell (setting the goal it was proposed with first). If
/// the cell does not take it, the run waits for approval again (unless it was stopped
/// meanwhile, which the book keeps).
pub(super) async fn start_approved(
    state: &WebState,
    served: &crate::fleet::ServedCell,
    id: u64,
    user: &str,
) -> Result<(), ApiFailure> {
    let started = async {
        if let Some(goal) = state.runs.goal_of(id) {
            let config = cell_config(served, &state.sim_config);
            // A goal proposed before goals had regions is judged over the whole tray, as it
            // was then.
            let tray = scoopnet_world::TrayGrid::new(&config.tray);
            let goal = goal
                .into_goal(&config, |_| scoopnet_world::Region::floor(&tray))
                .map_err(invalid_goal)?;
            served.handle.set_goal(goal, user).await?;
        }
        served.handle.start_run(id).await?;
        Ok::<(), ApiFailure>(())
    }
    .await;
    if started.is_err() {
        let _ = state.runs.unapprove(id);
    }
    started
}

/// Withdraws a proposed run: refused (409) once it is approved.
pub async fn withdraw(
    operator: Operator,
    State(state): State<WebState>,
    ApiPath(id): ApiPath<u64>,
) -> ApiResult<RunInfo> {
    let run = state.runs.withdraw(id, &operator.user)?;
    tracing::info!(target: "audit", run = id, user = operator.user, "proposal withdrawn");
    Ok(Json(run_info(&run)))
}

/// The cell of a run that is running or paused, or a 409 saying what the run is.
fn live_cell(state: &WebState, id: u64) -> Result<&crate::fleet::ServedCell, ApiFailure> {
    let run = run_of(state, id)?;
    if !matches!(run.state, RunState::Running | RunState::Paused) {
        return Err(ApiFailure::conflict(
            "state",
            format!("run {id} is not running (it is {})", run.state.name()),
        ));
    }
    served(state, wire_cell(run.cell))
}

async fn control_run(state: &WebState, id: u64, control: Control, by: &str) -> ApiResult<RunInfo> {
    let served = live_cell(state, id)?;
    served.handle.control(control, by).await?;
    Ok(Json(run_info(&run_of(state, id)?)))
}

pub async fn pause(
    operator: Operator,
    State(state): State<WebState>,
    ApiPath(id): ApiPath<u64>,
) -> ApiResult<RunInfo> {
    control_run(&state, id, Control::Pause, &operator.user).await
}

pub async fn resume(
    operator: Operator,
    State(state): State<WebState>,
    ApiPath(id): ApiPath<u64>,
) -> ApiResult<RunInfo> {
    control_run(&state, id, Control::Resume, &operator.user).await
}

/// Aborts a run whatever its state: a proposed one is withdrawn, an approved one that its
/// cell has not started is aborted (it never starts), a running or paused one is aborted by
/// its cell. The answer shows the run as the book has it after.
pub async fn abort(
    operator: Operator,
    State(state): State<WebState>,
    ApiPath(id): ApiPath<u64>,
) -> ApiResult<RunInfo> {
    match state.runs.stop_unstarted(id, &operator.user) {
        Ok(run) => {
            tracing::info!(target: "audit", run = id, user = operator.user, state = run.state.name(), "run stopped before it started");
            return Ok(Json(run_info(&run)));
        }
        Err(RunError::Refused { .. }) => {}
        Err(e) => return Err(e.into()),
    }
    control_run(&state, id, Control::Abort, &operator.user).await
}
