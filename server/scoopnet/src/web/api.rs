//! The JSON API under `/api`. Reading needs a login ([`Viewer`]); every change needs the
//! operator role ([`Operator`]). Each handler validates everything before it changes anything.

use std::path::Path as FsPath;

use app::wire::{
    CellInfo, ExecuteRequest, GlyphGoal, GoalRequest, Grid, MissingModel, ModelPrediction,
    ModelsInfo, PileGoal, PreviewCandidate, PreviewResponse, RecordingInfo, RunInfo, RunProposal,
    RunState,
};
use axum::Json;
use axum::body::Body as HttpBody;
use axum::extract::{Path, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use scoopnet_cells::runtime::{Control, PreviewRequest, RunSpec, recordings_in};
use scoopnet_planner::{
    GlyphSpec, GoalGrid, LIBRE_BASKERVILLE_BOLD, PileSpec, glyph_goal, pile_goal, validate_goal,
};
use scoopnet_world::{HeightMap, SimConfig};

use super::WebState;
use super::auth::{Operator, Viewer};
use super::error::{ApiFailure, Body};
use super::fleet::{ServedCell, action_info, engine_action, wire_action};
use super::runs::cem_config;

type ApiResult<T> = Result<Json<T>, ApiFailure>;

fn served(state: &WebState, cell: u8) -> Result<&ServedCell, ApiFailure> {
    state.fleet.cell(cell).ok_or_else(|| {
        ApiFailure::not_found(
            "cell",
            format!(
                "no cell {cell}: this server runs cells 1 to {}",
                state.fleet.cells.len()
            ),
        )
    })
}

fn grid(map: &HeightMap) -> Grid {
    Grid {
        width: map.width(),
        height: map.height(),
        cell_cm: map.cell_cm(),
        heights_mm: map.heights_mm().to_vec(),
    }
}

pub async fn models(_: Viewer, State(state): State<WebState>) -> Json<ModelsInfo> {
    Json(ModelsInfo {
        loaded: state.fleet.models.names(),
        missing: state
            .fleet
            .missing
            .iter()
            .map(|(model, reason)| MissingModel {
                model: model.clone(),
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
    Path(cell): Path<u8>,
) -> ApiResult<CellInfo> {
    Ok(Json(served(&state, cell)?.info.borrow().info.clone()))
}

pub async fn goal(
    _: Viewer,
    State(state): State<WebState>,
    Path(cell): Path<u8>,
) -> ApiResult<Grid> {
    let info = served(&state, cell)?.info.borrow().goal_map.clone();
    info.map(|g| Json(grid(&g)))
        .ok_or_else(|| ApiFailure::not_found("goal", format!("cell {cell} has no goal yet")))
}

/// The tray config goals are checked against: the cell's own tray.
fn cell_config(served: &ServedCell, base: &SimConfig) -> SimConfig {
    match served.handle.source() {
        scoopnet_cells::CellSource::Simulated { config, .. } => (**config).clone(),
        scoopnet_cells::CellSource::Replay { .. } => base.clone(),
    }
}

/// Builds the goal a request describes (validation of the result happens in the cell).
fn build_goal(request: GoalRequest, config: &SimConfig) -> Result<HeightMap, ApiFailure> {
    let invalid = |e: scoopnet_planner::GoalError| {
        ApiFailure::invalid(&format!("goal.{}", e.field), e.to_string())
    };
    match request {
        GoalRequest::Grid(Grid {
            width,
            height,
            cell_cm,
            heights_mm,
        }) => GoalGrid {
            width,
            height,
            cell_cm,
            heights_mm,
        }
        .into_map(config)
        .map_err(invalid),
        GoalRequest::Pile(PileGoal {
            x_cm,
            y_cm,
            sigma_cm,
            volume_cm3,
        }) => {
            let pile = PileSpec {
                x_cm,
                y_cm,
                sigma_cm,
                volume_cm3,
            };
            pile.validate(config).map_err(invalid)?;
            Ok(pile_goal(config, &pile))
        }
        GoalRequest::Glyph(GlyphGoal {
            text,
            x_cm,
            y_cm,
            size_cm,
            volume_cm3,
        }) => {
            let spec = GlyphSpec {
                text,
                x_cm,
                y_cm,
                size_cm,
                volume_cm3,
            };
            glyph_goal(config, &spec, LIBRE_BASKERVILLE_BOLD).map_err(invalid)
        }
    }
}

/// Parses a goal request naming the bad field: serde loses the path inside an internally
/// tagged enum, so the tag is read first and the rest parsed as the variant's struct.
fn parse_goal(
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

pub async fn set_goal(
    operator: Operator,
    State(state): State<WebState>,
    Path(cell): Path<u8>,
    Body(body): Body<serde_json::Map<String, serde_json::Value>>,
) -> ApiResult<CellInfo> {
    let request = parse_goal(body)?;
    let served = served(&state, cell)?;
    let config = cell_config(served, &state.sim_config);
    let goal = build_goal(request, &config)?;
    served.handle.set_goal(goal, &operator.user).await?;
    Ok(Json(served.info.borrow().info.clone()))
}

pub async fn preview(
    _viewer: Viewer,
    State(state): State<WebState>,
    Path(cell): Path<u8>,
    Body(request): Body<app::wire::PreviewRequest>,
) -> ApiResult<PreviewResponse> {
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
        error_mm: result.error_mm,
        state: grid(&result.state),
        goal: grid(&result.goal),
        candidates,
        missing_models: state.fleet.missing.iter().map(|(m, _)| m.clone()).collect(),
    }))
}

pub async fn execute(
    operator: Operator,
    State(state): State<WebState>,
    Path(cell): Path<u8>,
    Body(request): Body<ExecuteRequest>,
) -> ApiResult<app::wire::ActionInfo> {
    let served = served(&state, cell)?;
    let summary = served
        .handle
        .execute(engine_action(&request.action), &operator.user)
        .await?;
    tracing::info!(target: "audit", cell, user = operator.user, "action executed");
    Ok(Json(action_info(&summary)))
}

pub async fn restart(
    operator: Operator,
    State(state): State<WebState>,
    Path(cell): Path<u8>,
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
    Path(cell): Path<u8>,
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

pub async fn runs(_: Viewer, State(state): State<WebState>) -> Json<Vec<RunInfo>> {
    Json(state.runs.list())
}

fn run_of(state: &WebState, id: u64) -> Result<RunInfo, ApiFailure> {
    state
        .runs
        .get(id)
        .ok_or_else(|| ApiFailure::not_found("run", format!("no run {id}")))
}

pub async fn run(
    _: Viewer,
    State(state): State<WebState>,
    Path(id): Path<u64>,
) -> ApiResult<RunInfo> {
    Ok(Json(run_of(&state, id)?))
}

/// The largest run an operator may propose.
pub const MAX_RUN_ACTIONS: u32 = 10_000;

pub async fn propose(
    operator: Operator,
    State(state): State<WebState>,
    Body(proposal): Body<RunProposal>,
) -> ApiResult<RunInfo> {
    let served = served(&state, proposal.cell)?;
    if !(1..=MAX_RUN_ACTIONS).contains(&proposal.actions) {
        return Err(ApiFailure::invalid(
            "actions",
            format!(
                "actions: must be in [1, {MAX_RUN_ACTIONS}], got {}",
                proposal.actions
            ),
        ));
    }
    if !state.fleet.models.knows(&proposal.model) {
        return Err(ApiFailure::invalid(
            "model",
            format!(
                "model {} is not loaded (loaded: {})",
                proposal.model,
                state.fleet.models.names().join(", ")
            ),
        ));
    }
    let cem = cem_config(&proposal.cem);
    cem.validate()
        .map_err(|e| ApiFailure::invalid(&format!("cem.{}", e.field), e.to_string()))?;
    if !served.handle.source().can_act() {
        return Err(ApiFailure::conflict(
            "cell",
            format!("cell {} replays a recording: it cannot run", proposal.cell),
        ));
    }
    // A goal given with the proposal is checked now and set on the cell at approval.
    let goal = match &proposal.goal {
        Some(request) => {
            let config = cell_config(served, &state.sim_config);
            let map = build_goal(request.clone(), &config)?;
            validate_goal(&config, &map)
                .map_err(|e| ApiFailure::invalid(&format!("goal.{}", e.field), e.to_string()))?;
            Some(grid(&map))
        }
        None => None,
    };
    let run = state.runs.propose(&proposal, &operator.user, goal.as_ref());
    tracing::info!(target: "audit", run = run.id, cell = run.cell, user = operator.user, model = run.model, actions = run.actions, "run proposed");
    Ok(Json(run))
}

pub async fn approve(
    operator: Operator,
    State(state): State<WebState>,
    Path(id): Path<u64>,
) -> ApiResult<RunInfo> {
    let run = run_of(&state, id)?;
    if run.state != RunState::Proposed {
        return Err(ApiFailure::conflict(
            "state",
            format!("run {id} is {:?}, not awaiting approval", run.state).to_lowercase(),
        ));
    }
    let served = served(&state, run.cell)?;
    if let Some(goal) = state.runs.goal_of(id) {
        let config = cell_config(served, &state.sim_config);
        let map = build_goal(GoalRequest::Grid(goal), &config)?;
        served.handle.set_goal(map, &operator.user).await?;
    }
    served
        .handle
        .start_run(RunSpec {
            id,
            model: run.model.clone(),
            actions: run.actions,
            cem: cem_config(&run.cem),
            seed: run.seed,
            proposed_by: run.proposed_by.clone(),
            approved_by: operator.user.clone(),
        })
        .await?;
    tracing::info!(target: "audit", run = id, cell = run.cell, user = operator.user, proposed_by = run.proposed_by, "run approved");
    let run = state
        .runs
        .update(id, |r| {
            r.approved_by = Some(operator.user.clone());
            if r.state == RunState::Proposed {
                r.state = RunState::Running;
            }
        })
        .expect("the run exists");
    Ok(Json(run))
}

async fn live_run(state: &WebState, id: u64) -> Result<(RunInfo, &ServedCell), ApiFailure> {
    let run = run_of(state, id)?;
    let served = served(state, run.cell)?;
    let current = served.info.borrow().info.run.as_ref().map(|r| r.id);
    if current != Some(id) || run.state.is_over() {
        return Err(ApiFailure::conflict(
            "state",
            format!("run {id} is not running (it is {:?})", run.state).to_lowercase(),
        ));
    }
    Ok((run, served))
}

async fn control_run(state: &WebState, id: u64, control: Control, by: &str) -> ApiResult<RunInfo> {
    let (_, served) = live_run(state, id).await?;
    served.handle.control(control, by).await?;
    Ok(Json(run_of(state, id)?))
}

pub async fn pause(
    operator: Operator,
    State(state): State<WebState>,
    Path(id): Path<u64>,
) -> ApiResult<RunInfo> {
    control_run(&state, id, Control::Pause, &operator.user).await
}

pub async fn resume(
    operator: Operator,
    State(state): State<WebState>,
    Path(id): Path<u64>,
) -> ApiResult<RunInfo> {
    control_run(&state, id, Control::Resume, &operator.user).await
}

/// Aborts a running run, or withdraws a proposed one.
pub async fn abort(
    operator: Operator,
    State(state): State<WebState>,
    Path(id): Path<u64>,
) -> ApiResult<RunInfo> {
    let run = run_of(&state, id)?;
    if run.state == RunState::Proposed {
        tracing::info!(target: "audit", run = id, user = operator.user, "proposal withdrawn");
        let run = state
            .runs
            .update(id, |r| {
                r.state = RunState::Aborted;
                r.message = Some(format!("withdrawn before approval ({})", operator.user));
            })
            .expect("the run exists");
        return Ok(Json(run));
    }
    let (_, served) = live_run(&state, id).await?;
    served
        .handle
        .control(Control::Abort, &operator.user)
        .await?;
    // The cell's monitor folds the outcome in; wait for it so the answer shows it.
    let mut info = served.info.clone();
    let _ = tokio::time::timeout(std::time::Duration::from_secs(2), async {
        loop {
            if state.runs.get(id).is_some_and(|r| r.state.is_over()) {
                break;
            }
            if info.changed().await.is_err() {
                break;
            }
        }
    })
    .await;
    Ok(Json(run_of(&state, id)?))
}

fn recording_cell(name: &str) -> Option<u8> {
    name.strip_prefix("cell")?
        .split(|c: char| !c.is_ascii_digit())
        .next()?
        .parse()
        .ok()
}

pub async fn recordings(_: Viewer, State(state): State<WebState>) -> ApiResult<Vec<RecordingInfo>> {
    let dir = state.recordings_dir();
    let active: Vec<String> = state
        .fleet
        .cells
        .iter()
        .filter_map(|c| c.info.borrow().info.recording.clone())
        .collect();
    let files = recordings_in(&dir)
        .map_err(|e| ApiFailure::internal(format!("listing {}: {e}", dir.display())))?;
    let mut out: Vec<RecordingInfo> = files
        .iter()
        .filter_map(|path| {
            let meta = std::fs::metadata(path).ok()?;
            let name = path.file_name()?.to_string_lossy().into_owned();
            Some(RecordingInfo {
                cell: recording_cell(&name),
                bytes: meta.len(),
                modified_unix_ms: meta
                    .modified()
                    .ok()
                    .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                    .map_or(0, |d| d.as_millis() as u64),
                active: active.contains(&name),
                name,
            })
        })
        .collect();
    out.sort_by(|a, b| {
        b.modified_unix_ms
            .cmp(&a.modified_unix_ms)
            .then(a.name.cmp(&b.name))
    });
    Ok(Json(out))
}

/// A recording's name must be a plain `*.mcap` file name: no separators, no `..`.
fn safe_name(name: &str) -> bool {
    name.ends_with(".mcap")
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

pub async fn download(
    _: Viewer,
    State(state): State<WebState>,
    Path(name): Path<String>,
) -> Result<Response, ApiFailure> {
    if !safe_name(&name) {
        return Err(ApiFailure::invalid(
            "name",
            format!("{name:?} is not a recording name"),
        ));
    }
    let path = state.recordings_dir().join(&name);
    let file = tokio::fs::File::open(&path)
        .await
        .map_err(|_| ApiFailure::not_found("name", format!("no recording {name}")))?;
    let length = file.metadata().await.map(|m| m.len()).unwrap_or(0);
    let stream = tokio_util::io::ReaderStream::new(file);
    let mut response = HttpBody::from_stream(stream).into_response();
    let headers = response.headers_mut();
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/octet-stream"),
    );
    headers.insert(header::CONTENT_LENGTH, HeaderValue::from(length));
    if let Ok(value) = HeaderValue::from_str(&format!("attachment; filename=\"{name}\"")) {
        headers.insert(header::CONTENT_DISPOSITION, value);
    }
    Ok(response)
}

impl WebState {
    pub fn recordings_dir(&self) -> std::path::PathBuf {
        recordings_dir(&self.config.data_dir)
    }

    fn goals_dir(&self) -> std::path::PathBuf {
        self.config.data_dir.join("goals")
    }
}

/// `GET /api/recordings/NAME/heightmaps`: the recording's state estimates, as binary
/// height-map grid frames one after another (seq = index, capture time = log time), for the
/// replay scrubber.
pub async fn recording_heightmaps(
    _: Viewer,
    State(state): State<WebState>,
    Path(name): Path<String>,
) -> Result<Response, ApiFailure> {
    if !safe_name(&name) {
        return Err(ApiFailure::invalid(
            "name",
            format!("{name:?} is not a recording name"),
        ));
    }
    let path = state.recordings_dir().join(&name);
    if !path.is_file() {
        return Err(ApiFailure::not_found(
            "name",
            format!("no recording {name}"),
        ));
    }
    let bytes = tokio::task::spawn_blocking(move || heightmap_frames(&path))
        .await
        .map_err(|e| ApiFailure::internal(e.to_string()))?
        .map_err(|e| ApiFailure::new(StatusCode::UNPROCESSABLE_ENTITY, Some("name"), e))?;
    let mut response = bytes.into_response();
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/octet-stream"),
    );
    Ok(response)
}

/// The most state estimates one replay request returns.
pub const MAX_REPLAY_FRAMES: usize = 20_000;

fn heightmap_frames(path: &FsPath) -> Result<Vec<u8>, String> {
    use scoopnet_recording::{CellMessage, RecordingReader, Topic};
    let mut reader = RecordingReader::open(path).map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    let mut seq = 0u64;
    // A recording still being written ends in an unfinished chunk: stop there.
    while let Some(Ok(raw)) = reader.next() {
        if raw.topic().is_none_or(|(_, t)| t != Topic::HeightMap) {
            continue;
        }
        let Ok((cell, CellMessage::HeightMap(map))) = raw.decode(reader.path()) else {
            continue;
        };
        let frame = app::wire::GridFrame {
            kind: app::wire::GridKind::HeightMap,
            cell: cell as u8,
            seq,
            width: map.width() as u16,
            height: map.height() as u16,
            cell_cm: map.cell_cm(),
            captured_us: raw.log_time_ns / 1000,
            values: app::wire::GridValues::F32(map.into_vec()),
        };
        out.extend_from_slice(&frame.encode());
        seq += 1;
        if seq as usize >= MAX_REPLAY_FRAMES {
            break;
        }
    }
    Ok(out)
}

/// `GET /api/tray`: the grid goals are drawn on, and how much media a tray holds.
pub async fn tray(_: Viewer, State(state): State<WebState>) -> Json<app::wire::TrayInfo> {
    let sim = &state.sim_config;
    let grid = scoopnet_world::HeightMap::zeros(
        (sim.tray.length_x_cm / sim.tray.cell_cm).round() as usize,
        (sim.tray.width_y_cm / sim.tray.cell_cm).round() as usize,
        sim.tray.cell_cm as f32,
    );
    Json(app::wire::TrayInfo {
        width: grid.width(),
        height: grid.height(),
        cell_cm: grid.cell_cm(),
        wall_mm: (sim.tray.wall_height_cm * 10.0) as f32,
        divider_x_cm: sim.tray.divider_x_cm,
        media_volume_cm3: sim.media.initial_mass_g / sim.media.bulk_density_g_cm3,
    })
}

/// A goal name: 1 to 64 letters, digits, `-`, `_` or `.` (not leading).
fn goal_name_ok(name: &str) -> bool {
    (1..=64).contains(&name.len())
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

fn goal_path(state: &WebState, name: &str) -> Result<std::path::PathBuf, ApiFailure> {
    if !goal_name_ok(name) {
        return Err(ApiFailure::invalid(
            "name",
            format!("goal name {name:?}: 1 to 64 letters, digits, '-', '_' or '.'"),
        ));
    }
    Ok(state.goals_dir().join(format!("{name}.json")))
}

/// `GET /api/goals`: the saved goals, by name.
pub async fn goals(
    _: Viewer,
    State(state): State<WebState>,
) -> ApiResult<Vec<app::wire::SavedGoal>> {
    let dir = state.goals_dir();
    let mut out = Vec::new();
    if let Ok(entries) = std::fs::read_dir(&dir) {
        for path in entries.filter_map(|e| e.ok().map(|e| e.path())) {
            let Some(name) = path
                .file_name()
                .and_then(|n| n.to_str())
                .and_then(|n| n.strip_suffix(".json"))
            else {
                continue;
            };
            let Ok(grid) = std::fs::read(&path)
                .map_err(|e| e.to_string())
                .and_then(|b| serde_json::from_slice::<Grid>(&b).map_err(|e| e.to_string()))
            else {
                continue;
            };
            let modified_unix_ms = std::fs::metadata(&path)
                .and_then(|m| m.modified())
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_millis() as u64);
            out.push(app::wire::SavedGoal {
                name: name.to_owned(),
                volume_cm3: grid.volume_cm3(),
                max_mm: grid.max_mm(),
                modified_unix_ms,
            });
        }
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(Json(out))
}

pub async fn saved_goal(
    _: Viewer,
    State(state): State<WebState>,
    Path(name): Path<String>,
) -> ApiResult<Grid> {
    let path = goal_path(&state, &name)?;
    let bytes = std::fs::read(&path)
        .map_err(|_| ApiFailure::not_found("name", format!("no goal {name}")))?;
    serde_json::from_slice(&bytes)
        .map(Json)
        .map_err(|e| ApiFailure::internal(format!("goal {name}: {e}")))
}

/// `PUT /api/goals/NAME`: saves a grid (validated against the tray) under a name.
pub async fn save_goal(
    operator: Operator,
    State(state): State<WebState>,
    Path(name): Path<String>,
    Body(grid): Body<Grid>,
) -> ApiResult<app::wire::SavedGoal> {
    let path = goal_path(&state, &name)?;
    let map = build_goal(GoalRequest::Grid(grid), &state.sim_config)?;
    validate_goal(&state.sim_config, &map)
        .map_err(|e| ApiFailure::invalid(&format!("goal.{}", e.field), e.to_string()))?;
    let grid = self::grid(&map);
    let write = || -> std::io::Result<()> {
        std::fs::create_dir_all(state.goals_dir())?;
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_vec(&grid).expect("a grid serialises"))?;
        std::fs::rename(&tmp, &path)
    };
    write().map_err(|e| ApiFailure::internal(format!("saving goal {name}: {e}")))?;
    tracing::info!(target: "audit", user = operator.user, goal = name, "goal saved");
    Ok(Json(app::wire::SavedGoal {
        name,
        volume_cm3: grid.volume_cm3(),
        max_mm: grid.max_mm(),
        modified_unix_ms: super::runs::unix_ms(),
    }))
}

/// `POST /api/goals/render`: the grid a goal request describes (a glyph in Libre Baskerville
/// Bold, a pile), validated, without setting it anywhere: the designer adds it to its canvas.
pub async fn render_goal(
    _: Viewer,
    State(state): State<WebState>,
    Body(body): Body<serde_json::Map<String, serde_json::Value>>,
) -> ApiResult<Grid> {
    let request = parse_goal(body)?;
    let map = build_goal(request, &state.sim_config)?;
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

pub fn recordings_dir(data_dir: &FsPath) -> std::path::PathBuf {
    data_dir.join("recordings")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recording_names_are_plain_mcap_files() {
        assert!(safe_name("cell3-1765584000-0.mcap"));
        assert!(!safe_name("../users.toml"));
        assert!(!safe_name("..mcap"));
        assert!(!safe_name("a/b.mcap"));
        assert!(!safe_name("cell1.txt"));
        assert_eq!(recording_cell("cell12-1-0.mcap"), Some(12));
        assert_eq!(recording_cell("other.mcap"), None);
    }
}
