//! Goals: the tray they are drawn on, the saved-goal store, rendering a goal request to a
//! grid, and the font glyph goals are set in.

use app::wire::{GoalRequest, Grid, Remainder, SavedGoal, TrayInfo};
use axum::Json;
use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use scoopnet_goals::{GoalStore, LIBRE_BASKERVILLE_BOLD, StoreError};

use super::{ApiResult, invalid_goal};
use crate::WebState;
use crate::auth::{Operator, Viewer};
use crate::convert::{goal_grid, goal_map, grid, saved_goal, wire_grid};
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

/// A goal request for a cell and the `remainder` key beside it (where the media its shape
/// does not hold goes; default: levelled over the source half).
pub(super) fn parse_cell_goal(
    mut body: serde_json::Map<String, serde_json::Value>,
) -> Result<(GoalRequest, Remainder), ApiFailure> {
    let rule = match body.remove("remainder") {
        None => Remainder::default(),
        Some(value) => serde_json::from_value(value).map_err(|e| {
            ApiFailure::invalid(
                "remainder",
                format!("remainder: {e} (source_half, whole_tray or none)"),
            )
        })?,
    };
    Ok((parse_goal(body)?, rule))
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
