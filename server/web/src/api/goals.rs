//! Goals: the tray they are drawn on, the saved-goal store, rendering a goal request to a
//! grid, and the font glyph goals are set in.

use app::wire::{GoalRequest, Grid, HoldableGoal, SavedGoal, TrayInfo};
use axum::Json;
use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use scoopnet_goals::{GoalStore, LIBRE_BASKERVILLE_BOLD, StoreError};

use super::{ApiResult, invalid_goal};
use crate::WebState;
use crate::auth::{Operator, Viewer};
use crate::convert::{
    CellGoalRequest, goal_grid, goal_map, grid, holdability, region_choice, region_mask, remainder,
    saved_goal, wire_grid,
};
use crate::error::{ApiFailure, ApiPath, Body};

impl From<StoreError> for ApiFailure {
    fn from(error: StoreError) -> Self {
        let message = error.to_string();
        match error {
            StoreError::BadName { .. } => ApiFailure::invalid("name", message),
            StoreError::NotFound { .. } => ApiFailure::not_found("name", message),
            StoreError::Invalid(e) => invalid_goal(e),
            StoreError::Corrupt { .. } | StoreError::Io { .. } => ApiFailure::internal(message),
        }
    }
}

impl WebState {
    /// The saved goals, in `data_dir/goals`.
    fn goal_store(&self) -> GoalStore {
        GoalStore::new(self.config.data_dir.join("goals"))
    }
}

/// Goals shaped at once off the async threads (completing, judging and projecting a goal to
/// its holdable shape is up to a second or two of work each); more are refused as busy.
pub const GOAL_WORK_AT_ONCE: usize = 2;

/// Runs `work` (a goal computation) on a blocking thread, holding one of
/// [`GOAL_WORK_AT_ONCE`] permits; refused at once (503) when all are taken.
pub(super) async fn goal_work<T: Send + 'static>(
    state: &WebState,
    work: impl FnOnce() -> T + Send + 'static,
) -> Result<T, ApiFailure> {
    let permit = state.goal_work.clone().try_acquire_owned().map_err(|_| {
        ApiFailure::new(
            StatusCode::SERVICE_UNAVAILABLE,
            None,
            "the server is shaping other goals: try again in a moment".to_owned(),
        )
    })?;
    tokio::task::spawn_blocking(move || {
        let _permit = permit;
        work()
    })
    .await
    .map_err(|e| ApiFailure::internal(format!("shaping a goal: {e}")))
}

/// A goal request for a cell and the keys beside it: `remainder` (where the media its shape
/// does not hold goes; default: levelled over the source half), `region` (where it is
/// judged; default `auto`) and `target` (`drawn`, the default, or `holdable`).
pub(super) fn parse_cell_goal(
    mut body: serde_json::Map<String, serde_json::Value>,
) -> Result<CellGoalRequest, ApiFailure> {
    fn key<T: serde::de::DeserializeOwned + Default>(
        body: &mut serde_json::Map<String, serde_json::Value>,
        name: &str,
        allowed: &str,
    ) -> Result<T, ApiFailure> {
        match body.remove(name) {
            None => Ok(T::default()),
            Some(value) => serde_path_to_error::deserialize(value).map_err(|e| {
                let path = e.path().to_string();
                let field = if path == "." {
                    name.to_owned()
                } else {
                    format!("{name}.{path}")
                };
                ApiFailure::invalid(&field, format!("{field}: {} ({allowed})", e.inner()))
            }),
        }
    }
    let remainder = key(&mut body, "remainder", "source_half, whole_tray or none")?;
    let region = key(
        &mut body,
        "region",
        "auto, left_half, right_half, whole_tray or {\"cells\": {width, height, runs}}",
    )?;
    let target = key(&mut body, "target", "drawn or holdable")?;
    Ok(CellGoalRequest {
        goal: parse_goal(body)?,
        remainder,
        region,
        target,
    })
}

/// Parses a goal request naming the bad field: serde loses the path inside an internally
/// tagged enum, so the tag is read first and the rest parsed as the variant's struct.
pub(super) fn parse_goal(
    mut body: serde_json::Map<String, serde_json::Value>,
) -> Result<GoalRequest, ApiFailure> {
    fn variant<T: serde::de::DeserializeOwned>(
        rest: serde_json::Map<String, serde_json::Value>,
    ) -> Result<T, ApiFailure> {
        serde_path_to_error::deserialize(serde_json::Value::Object(rest)).map_err(|e| {
            let field = e.path().to_string();
            ApiFailure::new(
                StatusCode::BAD_REQUEST,
                Some(&field),
                format!("{field}: {}", e.inner()),
            )
        })
    }
    let kinds = "grid, pile or glyph";
    match body.remove("kind") {
        Some(serde_json::Value::String(kind)) => match kind.as_str() {
            "grid" => variant(body).map(GoalRequest::Grid),
            "pile" => variant(body).map(GoalRequest::Pile),
            "glyph" => variant(body).map(GoalRequest::Glyph),
            other => Err(ApiFailure::new(
                StatusCode::BAD_REQUEST,
                Some("kind"),
                format!("kind: {other:?} is not {kinds}"),
            )),
        },
        _ => Err(ApiFailure::new(
            StatusCode::BAD_REQUEST,
            Some("kind"),
            format!("kind: missing; one of {kinds}"),
        )),
    }
}

/// `GET /api/tray`: the grid goals are drawn on, and how much media a tray holds.
pub async fn tray(_: Viewer, State(state): State<WebState>) -> Json<TrayInfo> {
    let sim = &state.sim_config;
    let grid = scoopnet_world::HeightMap::zeros(
        (sim.tray.length_x_cm / sim.tray.cell_cm).round() as usize,
        (sim.tray.width_y_cm / sim.tray.cell_cm).round() as usize,
        sim.tray.cell_cm as f32,
    );
    Json(TrayInfo {
        width: grid.width(),
        height: grid.height(),
        cell_cm: grid.cell_cm(),
        wall_mm: (sim.tray.wall_height_cm * 10.0) as f32,
        divider_x_cm: sim.tray.divider_x_cm,
        media_volume_cm3: sim.media.initial_mass_g / sim.media.bulk_density_g_cm3,
        source_is_left: sim.media.initial_half == scoopnet_world::Half::Left,
    })
}

/// `GET /api/goals`: the saved goals, by name.
pub async fn goals(_: Viewer, State(state): State<WebState>) -> ApiResult<Vec<SavedGoal>> {
    let store = state.goal_store();
    let list = tokio::task::spawn_blocking(move || store.list())
        .await
        .map_err(|e| ApiFailure::internal(e.to_string()))?;
    Ok(Json(list.into_iter().map(saved_goal).collect()))
}

pub async fn saved_goal_grid(
    _: Viewer,
    State(state): State<WebState>,
    ApiPath(name): ApiPath<String>,
) -> ApiResult<Grid> {
    Ok(Json(wire_grid(state.goal_store().load(&name)?)))
}

/// `PUT /api/goals/NAME`: saves a grid (validated against the tray) under a name.
pub async fn save_goal(
    operator: Operator,
    State(state): State<WebState>,
    ApiPath(name): ApiPath<String>,
    Body(grid): Body<Grid>,
) -> ApiResult<SavedGoal> {
    GoalStore::check_name(&name)?;
    let saved = state
        .goal_store()
        .save(&name, goal_grid(grid), &state.sim_config)?;
    tracing::info!(target: "audit", user = operator.user, goal = name, "goal saved");
    Ok(Json(saved_goal(saved)))
}

/// `POST /api/goals/render`: the grid a goal request describes (a glyph in Libre Baskerville
/// Bold, a pile), validated, without setting it anywhere: the designer adds it to its canvas.
pub async fn render_goal(
    _: Viewer,
    State(state): State<WebState>,
    Body(body): Body<serde_json::Map<String, serde_json::Value>>,
) -> ApiResult<Grid> {
    let request = parse_goal(body)?;
    let map = goal_map(request, &state.sim_config).map_err(invalid_goal)?;
    Ok(Json(grid(&map)))
}

/// `POST /api/goals/holdable`: a goal request's shape (with the `remainder` and `region` keys
/// a cell goal takes), the region it would be judged on, where it stands steeper than the
/// media's angle of repose, and the nearest shape the media can hold at the same volume.
pub async fn holdable_goal(
    _: Viewer,
    State(state): State<WebState>,
    Body(body): Body<serde_json::Map<String, serde_json::Value>>,
) -> ApiResult<HoldableGoal> {
    let request = parse_cell_goal(body)?;
    let config = state.sim_config.clone();
    let answer = goal_work(&state, move || {
        let shape = goal_map(request.goal, &config)?;
        let region = region_choice(request.region)?;
        let drawn =
            scoopnet_goals::shape_goal(&config, &shape, remainder(request.remainder), &region)?;
        let held = scoopnet_goals::holdable(&config, &drawn);
        let grid_of = scoopnet_world::TrayGrid::new(&config.tray);
        Ok::<_, scoopnet_goals::GoalError>(HoldableGoal {
            shape: grid(&shape),
            region: region_mask(&drawn.region),
            region_description: drawn.region.describe(&grid_of),
            holdable: holdability(&held),
        })
    })
    .await?
    .map_err(invalid_goal)?;
    Ok(Json(answer))
}

/// `GET /assets/fonts/LibreBaskerville-Bold.ttf`: the font glyph goals are set in (OFL).
pub async fn font() -> Response {
    let mut response = LIBRE_BASKERVILLE_BOLD.into_response();
    let headers = response.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static("font/ttf"));
    headers.insert(
        header::CACHE_CONTROL,
        HeaderValue::from_static("public, max-age=86400"),
    );
    response
}
