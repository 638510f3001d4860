//! The axum router: server-side rendered pages, the built browser bundle, the JSON API
//! under `/api`, and the live socket at `/ws`.
//!
//! | module | what |
//! | --- | --- |
//! | [`auth`] | logins, sessions (HttpOnly SameSite=Strict cookies), roles, Origin check, login rate limit |
//! | [`api`] | the JSON routes: cells, goals, previews, actions, runs, recordings |
//! | [`ws`] | `/ws`: subscriptions, binary grid frames, bounded per-client queues |
//! | [`fleet`] | the cells and their encoded publications |
//! | [`runs`] | the run book (proposals, approvals, history on disk) |
//! | [`error`] | JSON errors naming the field; body size limit |

pub mod api;
pub mod auth;
pub mod error;
pub mod fleet;
pub mod runs;
pub mod ws;

use std::collections::hash_map::RandomState;
use std::hash::{BuildHasher, Hasher};
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use app::wire::{Heartbeat, WIRE_VERSION, WS_PATH};
use axum::Router;
use axum::extract::ws::WebSocketUpgrade;
use axum::extract::{DefaultBodyLimit, FromRef, State};
use axum::response::Response;
use axum::routing::{get, post};
use leptos::prelude::LeptosOptions;
use leptos_axum::{LeptosRoutes, generate_route_list};
use scoopnet_world::SimConfig;
use tokio::sync::watch;

use crate::config::ServeConfig;
use auth::{LoginLimiter, Sessions, Viewer};
use fleet::Fleet;
use runs::RunBook;

/// The largest websocket message the server accepts from a browser.
pub const MAX_WS_MESSAGE_BYTES: usize = 64 * 1024;

/// How often each socket gets a heartbeat.
pub const HEARTBEAT_PERIOD: Duration = Duration::from_secs(1);

/// Shared state of every request handler. Cheap to clone.
#[derive(Clone)]
pub struct WebState {
    leptos_options: LeptosOptions,
    clock: ServerClock,
    shutdown: watch::Receiver<bool>,
    shutdown_tx: Arc<watch::Sender<bool>>,
    pub config: Arc<ServeConfig>,
    /// The simulator settings the cells run with (goals are checked against its tray).
    pub sim_config: Arc<SimConfig>,
    pub fleet: Arc<Fleet>,
    pub runs: Arc<RunBook>,
    pub sessions: Arc<Sessions>,
    pub login_limiter: Arc<LoginLimiter>,
}

impl FromRef<WebState> for LeptosOptions {
    fn from_ref(state: &WebState) -> Self {
        state.leptos_options.clone()
    }
}

impl WebState {
    pub fn new(
        config: &ServeConfig,
        sim_config: SimConfig,
        fleet: Arc<Fleet>,
        runs: Arc<RunBook>,
    ) -> Self {
        let leptos_options = LeptosOptions::builder()
            .output_name("scoopnet")
            .site_root(config.site_root.to_string_lossy().into_owned())
            .site_pkg_dir("pkg")
            .site_addr(config.addr)
            .build();
        let (shutdown_tx, shutdown) = watch::channel(false);
        Self {
            leptos_options,
            clock: ServerClock::start(),
            shutdown,
            shutdown_tx: Arc::new(shutdown_tx),
            sessions: Arc::new(Sessions::open(
                Some(config.data_dir.join("sessions.json")),
                Duration::from_secs(config.session_hours * 3600),
            )),
            login_limiter: Arc::new(LoginLimiter::default()),
            config: Arc::new(config.clone()),
            sim_config: Arc::new(sim_config),
            fleet,
            runs,
        }
    }

    /// Tells every open websocket to close; call before graceful shutdown.
    pub fn begin_shutdown(&self) {
        self.shutdown_tx.send_replace(true);
    }

    /// This process's identifier, as sent in heartbeats.
    pub fn boot_id(&self) -> u64 {
        self.clock.boot_id
    }
}

/// When and as which instance this server process started.
#[derive(Clone, Copy, Debug)]
pub struct ServerClock {
    started: Instant,
    boot_id: u64,
}

impl ServerClock {
    pub fn start() -> Self {
        // RandomState is seeded from the OS: a fresh value per process.
        let mut hasher = RandomState::new().build_hasher();
        hasher.write_u128(
            SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .unwrap_or_default()
                .as_nanos(),
        );
        Self {
            started: Instant::now(),
            boot_id: hasher.finish(),
        }
    }

    pub(crate) fn heartbeat(&self, seq: u64) -> Heartbeat {
        let server_time_ms = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|since| since.as_millis() as u64)
            .unwrap_or(0);
        Heartbeat {
            wire_version: WIRE_VERSION,
            server_time_ms,
            uptime_s: self.started.elapsed().as_secs_f64(),
            boot_id: self.boot_id,
            seq,
        }
    }
}

/// Builds the whole HTTP surface. The built bundle is served from `site_root/pkg`.
pub fn router(state: WebState) -> Router {
    let routes = generate_route_list(app::App);
    let options = state.leptos_options.clone();
    let api = Router::new()
        .route("/login", post(auth::login))
        .route("/logout", post(auth::logout))
        .route("/me", get(auth::me))
        .route("/models", get(api::models))
        .route("/cells", get(api::cells))
        .route("/cells/{cell}", get(api::cell))
        .route("/cells/{cell}/goal", get(api::goal).put(api::set_goal))
        .route("/cells/{cell}/preview", post(api::preview))
        .route("/cells/{cell}/execute", post(api::execute))
        .route("/cells/{cell}/restart", post(api::restart))
        .route("/cells/{cell}/fault", post(api::fault))
        .route("/runs", get(api::runs).post(api::propose))
        .route("/runs/{id}", get(api::run))
        .route("/runs/{id}/approve", post(api::approve))
        .route("/runs/{id}/pause", post(api::pause))
        .route("/runs/{id}/resume", post(api::resume))
        .route("/runs/{id}/abort", post(api::abort))
        .route("/recordings", get(api::recordings))
        .route("/recordings/{name}", get(api::download))
        .route(
            "/recordings/{name}/heightmaps",
            get(api::recording_heightmaps),
        )
        .route("/tray", get(api::tray))
        .route("/goals", get(api::goals))
        .route("/goals/render", post(api::render_goal))
        .route("/goals/{name}", get(api::saved_goal).put(api::save_goal))
        .fallback(|| async { error::ApiFailure::not_found("path", "no such API route") })
        .layer(DefaultBodyLimit::max(error::MAX_BODY_BYTES));
    Router::new()
        .nest("/api", api)
        .route(WS_PATH, get(ws_upgrade))
        .route("/healthz", get(|| async { "ok" }))
        .route("/assets/fonts/LibreBaskerville-Bold.ttf", get(api::font))
        .leptos_routes(&state, routes, move || app::shell(options.clone()))
        .fallback(leptos_axum::file_and_error_handler::<WebState, _>(
            app::shell,
        ))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            auth::check_origin,
        ))
        .with_state(state)
}

/// Serves the router on `listener` (with client addresses, for the login rate limit) until
/// `shutdown` resolves; open sockets are told to close first.
pub async fn serve(
    listener: tokio::net::TcpListener,
    state: WebState,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let closing = state.clone();
    axum::serve(
        listener,
        router(state).into_make_service_with_connect_info::<SocketAddr>(),
    )
    .with_graceful_shutdown(async move {
        shutdown.await;
        closing.begin_shutdown();
    })
    .await
}

async fn ws_upgrade(
    upgrade: WebSocketUpgrade,
    viewer: Viewer,
    State(state): State<WebState>,
) -> Response {
    let (fleet, clock, shutdown) = (state.fleet.clone(), state.clock, state.shutdown.clone());
    upgrade
        .max_message_size(MAX_WS_MESSAGE_BYTES)
        .on_upgrade(move |socket| ws::run(socket, viewer, fleet, clock, shutdown))
}

/// What a server runs: its cells' sources, from the config.
pub fn cell_sources(config: &ServeConfig, sim: &SimConfig) -> Vec<scoopnet_cells::CellSource> {
    use scoopnet_cells::CellSource;
    if config.replay.is_empty() {
        (1..=u64::from(config.cells))
            .map(|n| CellSource::Simulated {
                config: Box::new(sim.clone()),
                seed: config.seed + n,
            })
            .collect()
    } else {
        config
            .replay
            .iter()
            .map(|path| CellSource::Replay {
                path: path.clone(),
                cell: None,
            })
            .collect()
    }
}

/// Starts the cells and builds the state every handler shares. Call inside the tokio runtime.
pub fn start(
    config: &ServeConfig,
    sim: SimConfig,
    models: scoopnet_cells::ModelSet,
    missing: Vec<(String, String)>,
) -> anyhow::Result<WebState> {
    use anyhow::Context as _;
    config.validate().map_err(anyhow::Error::msg)?;
    for path in &config.replay {
        // Open each once here so that a bad file is a clear start-up error, not a failed cell.
        scoopnet_recording::ReplayCell::open(
            path,
            None,
            scoopnet_recording::Pacing::AsFastAsPossible,
        )
        .with_context(|| format!("--replay {}", path.display()))?;
    }
    let runs = Arc::new(
        RunBook::open(&config.data_dir.join("runs")).with_context(|| {
            format!(
                "opening the run history in {}",
                config.data_dir.join("runs").display()
            )
        })?,
    );
    let options = scoopnet_cells::RuntimeOptions {
        fps: config.fps,
        recordings_dir: api::recordings_dir(&config.data_dir),
        recorder: scoopnet_recording::RecorderOptions {
            live_depth_hz: config.record_live_depth_hz,
            ..Default::default()
        },
        ..Default::default()
    };
    let fleet = Arc::new(Fleet::start(
        cell_sources(config, &sim),
        Arc::new(models),
        missing,
        &options,
        runs.clone(),
    ));
    Ok(WebState::new(config, sim, fleet, runs))
}
