//! `scoopnet-web`: the web layer over the engine. The axum router serves server-side rendered
//! pages, the built browser bundle, the JSON API under `/api` and the live socket at `/ws`;
//! the engine (cells, runs, models) never depends on anything here.
//!
//! | module | what |
//! | --- | --- |
//! | [`auth`] | logins, sessions (HttpOnly SameSite=Strict cookies), roles, the Origin check ([`auth::check_origin`]), the login rate limit ([`auth::LoginLimiter`]) |
//! | [`api`] | the JSON routes: cells, runs, recordings, goals |
//! | [`ws`] | `/ws`: subscriptions, binary grid frames, bounded per-client queues |
//! | [`fleet`] | the served cells and their encoded publications (the frame encoder) |
//! | [`convert`] | every wire ↔ engine conversion |
//! | [`error`] | JSON errors naming the field; body size limit |
//! | [`config`] | `[server]` settings from TOML |
//! | [`users`] | operator accounts (users TOML, Argon2id) |
//! | [`client`], [`load`] | the loopback client of the tests and the load benchmark |
//!
//! Runs are persisted by their owner, [`scoopnet_cells::RunBook`], not here.
//!
//! ```no_run
//! # async fn demo() -> anyhow::Result<()> {
//! use scoopnet_planner::ModelRegistry;
//! use scoopnet_world::SimConfig;
//! let config = scoopnet_web::config::ServeConfig::default();
//! let models = ModelRegistry::load(&SimConfig::default(), None, 1).batched(7);
//! let state = scoopnet_web::start(&config, SimConfig::default(), models)?;
//! let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
//! scoopnet_web::serve(listener, state, std::future::pending()).await?;
//! # Ok(()) }
//! ```

#![recursion_limit = "256"]

pub mod api;
pub mod auth;
pub mod client;
pub mod config;
pub mod convert;
pub mod error;
pub mod fleet;
pub mod foxglove;
pub mod load;
pub mod tls;
pub mod users;
pub mod ws;

use std::collections::hash_map::RandomState;
use std::hash::{BuildHasher, Hasher};
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use app::wire::{Heartbeat, WIRE_VERSION, WS_PATH};
use axum::Router;
use axum::extract::ws::WebSocketUpgrade;
use axum::extract::{DefaultBodyLimit, FromRef, State};
use axum::response::Response;
use axum::routing::{get, post};
use leptos::prelude::LeptosOptions;
use leptos_axum::{LeptosRoutes, generate_route_list};
use scoopnet_cells::RunBook;
use scoopnet_planner::ModelRegistry;
use scoopnet_world::SimConfig;
use scoopnet_world::clock::{unix_ms, unix_us};
use tokio::sync::watch;

use crate::config::ServeConfig;
use auth::{LoginLimiter, Sessions, Viewer};
use fleet::Fleet;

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
    /// The accounts, re-read when `users.toml` changes.
    pub accounts: Arc<users::Accounts>,
    /// Replay streams being read (bounded: [`api::recordings::REPLAY_STREAMS`]).
    pub replay_streams: Arc<tokio::sync::Semaphore>,
    /// Goals being shaped (completed, judged, made holdable) off the async threads (bounded:
    /// [`api::goals::GOAL_WORK_AT_ONCE`]).
    pub goal_work: Arc<tokio::sync::Semaphore>,
    pub login_limiter: Arc<LoginLimiter>,
    /// The Foxglove live server, when `[server.foxglove] enabled`.
    pub foxglove: Option<Arc<foxglove::FoxgloveLive>>,
}

impl FromRef<WebState> for LeptosOptions {
    fn from_ref(state: &WebState) -> Self {
        state.leptos_options.clone()
    }
}

impl WebState {
    /// Whether the server answers over HTTPS (`server.tls_cert`).
    pub fn https(&self) -> bool {
        self.config.tls_cert.is_some()
    }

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
            accounts: Arc::new(users::Accounts::new(config.users_file())),
            replay_streams: Arc::new(tokio::sync::Semaphore::new(api::recordings::REPLAY_STREAMS)),
            goal_work: Arc::new(tokio::sync::Semaphore::new(api::goals::GOAL_WORK_AT_ONCE)),
            login_limiter: Arc::new(LoginLimiter::default()),
            config: Arc::new(config.clone()),
            sim_config: Arc::new(sim_config),
            foxglove: None,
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
        hasher.write_u64(unix_us());
        Self {
            started: Instant::now(),
            boot_id: hasher.finish(),
        }
    }

    pub(crate) fn heartbeat(&self, seq: u64) -> Heartbeat {
        Heartbeat {
            wire_version: WIRE_VERSION,
            server_time_ms: unix_ms(),
            uptime_s: self.started.elapsed().as_secs_f64(),
            boot_id: self.boot_id,
            seq,
        }
    }
}

/// Builds the whole HTTP surface. The built bundle is served from `site_root/pkg`.
pub fn router(state: WebState) -> Router {
    use api::{cells, comparisons, goals, recordings, runs};
    let routes = generate_route_list(app::App);
    let options = state.leptos_options.clone();
    let api = Router::new()
        .route("/login", post(auth::login))
        .route("/login/form", post(auth::login_form))
        .route("/logout", post(auth::logout))
        .route("/foxglove/token", post(auth::foxglove_token))
        .route("/me", get(auth::me))
        .route("/models", get(cells::models))
        .route("/cells", get(cells::cells))
        .route("/cells/{cell}", get(cells::cell))
        .route("/cells/{cell}/goal", get(cells::goal).put(cells::set_goal))
        .route("/cells/{cell}/preview", post(cells::preview))
        .route("/cells/{cell}/execute", post(cells::execute))
        .route("/cells/{cell}/restart", post(cells::restart))
        .route("/cells/{cell}/fault", post(cells::fault))
        .route("/runs", get(runs::runs).post(runs::propose))
        .route("/runs/{id}", get(runs::run))
        .route("/runs/{id}/tray", get(runs::tray))
        .route("/runs/{id}/approve", post(runs::approve))
        .route("/runs/{id}/withdraw", post(runs::withdraw))
        .route("/runs/{id}/pause", post(runs::pause))
        .route("/runs/{id}/resume", post(runs::resume))
        .route("/runs/{id}/abort", post(runs::abort))
        .route(
            "/comparisons",
            get(comparisons::comparisons).post(comparisons::propose),
        )
        .route("/comparisons/{id}", get(comparisons::comparison))
        .route("/comparisons/{id}/errors.csv", get(comparisons::csv))
        .route("/comparisons/{id}/approve", post(comparisons::approve))
        .route("/comparisons/{id}/withdraw", post(comparisons::withdraw))
        .route("/recordings", get(recordings::recordings))
        .route("/recordings/{name}", get(recordings::download))
        .route(
            "/recordings/{name}/heightmaps",
            get(recordings::recording_heightmaps),
        )
        .route(
            "/recordings/{name}/perceived",
            get(recordings::recording_perceived),
        )
        .route("/tray", get(goals::tray))
        .route("/goals", get(goals::goals))
        .route("/goals/render", post(goals::render_goal))
        .route("/goals/holdable", post(goals::holdable_goal))
        .route(
            "/goals/{name}",
            get(goals::saved_goal_grid).put(goals::save_goal),
        )
        .fallback(|| async { error::ApiFailure::not_found("path", "no such API route") })
        .layer(DefaultBodyLimit::max(error::MAX_BODY_BYTES));
    Router::new()
        .nest("/api", api)
        .route(WS_PATH, get(ws_upgrade))
        .route(foxglove::FOXGLOVE_PATH, get(foxglove::upgrade))
        .route("/healthz", get(|| async { "ok" }))
        .route(
            "/assets/fonts/LibreBaskerville-Bold.ttf",
            get(api::goals::font),
        )
        .leptos_routes_with_context(&state, routes, provide_request_context, move || {
            app::shell(options.clone())
        })
        .fallback(leptos_axum::file_and_error_handler_with_context::<
            WebState,
            _,
        >(provide_request_context, app::shell))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            auth::require_session,
        ))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            auth::check_origin,
        ))
        .layer(axum::middleware::from_fn_with_state(
            state.https(),
            security_headers,
        ))
        .with_state(state)
}

/// This request's Content-Security-Policy nonce: the page's inline scripts (the hydration
/// bootstrap, streamed resources) carry it, and nothing else inline runs.
#[derive(Debug, Clone)]
struct CspNonce(String);

impl CspNonce {
    fn new() -> Self {
        let mut bytes = [0u8; 16];
        // Without randomness the nonce is still unguessable enough to be unique per page, but
        // a server without a working RNG cannot log anyone in anyway (see `auth`).
        if getrandom::fill(&mut bytes).is_err() {
            let t = scoopnet_world::clock::unix_us();
            bytes[..8].copy_from_slice(&t.to_le_bytes());
        }
        Self(bytes.iter().map(|b| format!("{b:02x}")).collect())
    }

    /// The policy: scripts from the server or with this nonce (and WebAssembly compiled from
    /// the server's bundle), styles from the server (inline style attributes allowed),
    /// connections (fetch, `/ws`) to the server only, no plugins, no framing, forms posting
    /// only to the server.
    fn policy(&self) -> String {
        format!(
            "default-src 'self'; script-src 'self' 'nonce-{}' 'wasm-unsafe-eval'; \
             style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; \
             connect-src 'self'; font-src 'self'; object-src 'none'; base-uri 'self'; \
             form-action 'self'; frame-ancestors 'none'",
            self.0
        )
    }
}

/// Hands the request's [`CspNonce`] to Leptos, so the scripts it renders carry the nonce the
/// `Content-Security-Policy` header names, and its cookies to the app (the saved theme).
fn provide_request_context() {
    let Some(parts) = leptos::prelude::use_context::<axum::http::request::Parts>() else {
        return;
    };
    if let Some(CspNonce(value)) = parts.extensions.get::<CspNonce>().cloned() {
        leptos::prelude::provide_context(leptos::nonce::Nonce::from_value(value));
    }
    let cookies = parts
        .headers
        .get_all(axum::http::header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .collect::<Vec<_>>()
        .join("; ");
    leptos::prelude::provide_context(app::RequestCookies(cookies));
}

/// Headers on every answer: a Content-Security-Policy with a fresh nonce, no framing by other
/// sites (clickjacking), no content sniffing, no referrer leaving the server.
async fn security_headers(
    State(https): State<bool>,
    mut request: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    use axum::http::{HeaderValue, StatusCode, header};
    let nonce = CspNonce::new();
    let policy = HeaderValue::from_str(&nonce.policy()).expect("a policy of ascii");
    request.extensions_mut().insert(nonce);
    let bundle = request.uri().path().starts_with("/pkg/");
    let mut response = next.run(request).await;
    let status = response.status();
    let headers = response.headers_mut();
    // The bundle's names do not change between builds: browsers keep it and revalidate
    // (Last-Modified, 304) instead of downloading 1.5 MB again. It is served gzipped when
    // the browser accepts it (`make site` writes the .gz files beside it).
    if bundle && (status.is_success() || status == StatusCode::NOT_MODIFIED) {
        headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    }
    headers.insert(header::CONTENT_SECURITY_POLICY, policy);
    headers.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    headers.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    headers.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("same-origin"),
    );
    if https {
        headers.insert(
            header::STRICT_TRANSPORT_SECURITY,
            HeaderValue::from_static(tls::HSTS),
        );
    }
    response
}

/// How long a shutdown waits for requests in flight before it drops their connections.
const SHUTDOWN_DRAIN: Duration = Duration::from_secs(2);

/// Serves the router on `listener` (a `TcpListener`, or a [`tls::TlsListener`] for HTTPS;
/// with client addresses, for the login rate limit) until
/// `shutdown` resolves. Then: open sockets are told to close, the cells stop at once (runs
/// aborted, searches cancelled, so a preview in flight is answered rather than waited for),
/// requests still open after [`SHUTDOWN_DRAIN`] are dropped, and it returns once every cell has
/// finished its recording.
pub async fn serve<L>(
    listener: L,
    state: WebState,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()>
where
    L: axum::serve::Listener<Addr = SocketAddr>,
{
    use axum::serve::ListenerExt as _;
    let fleet = state.fleet.clone();
    let closing = state.clone();
    let began = Arc::new(tokio::sync::Notify::new());
    let signal = began.clone();
    let server = axum::serve(
        // (`tap_io` gives any listener's connections their address as `ConnectInfo`.)
        listener.tap_io(|_| ()),
        router(state).into_make_service_with_connect_info::<SocketAddr>(),
    )
    .with_graceful_shutdown(async move {
        shutdown.await;
        closing.begin_shutdown();
        signal.notify_one();
    });
    let mut server = std::pin::pin!(server.into_future());
    let served = tokio::select! {
        result = &mut server => Some(result),
        () = began.notified() => None,
    };
    // The cells stop now, not after the last request: a preview in flight is cancelled and
    // answered, so its connection closes instead of holding the shutdown for minutes.
    let cells = tokio::task::spawn_blocking(move || fleet.shutdown());
    let result = match served {
        Some(result) => result,
        None => match tokio::time::timeout(SHUTDOWN_DRAIN, &mut server).await {
            Ok(result) => result,
            Err(_) => {
                tracing::warn!(
                    "requests still open {} s after the shutdown began: dropping them",
                    SHUTDOWN_DRAIN.as_secs()
                );
                Ok(())
            }
        },
    };
    // Every recording is finished before this returns.
    let _ = cells.await;
    result
}

async fn ws_upgrade(
    upgrade: WebSocketUpgrade,
    viewer: Viewer,
    State(state): State<WebState>,
    headers: axum::http::HeaderMap,
) -> Response {
    let (fleet, clock, shutdown) = (state.fleet.clone(), state.clock, state.shutdown.clone());
    let as_viewer = viewer.clone();
    // Checked every heartbeat: a logout or a change of the account's role closes the socket.
    let still_valid = move || auth::session_still_valid(&state, &headers, &as_viewer);
    upgrade
        .max_message_size(MAX_WS_MESSAGE_BYTES)
        .on_upgrade(move |socket| ws::run(socket, viewer, fleet, clock, shutdown, still_valid))
}

/// What a server runs: its cells' sources, from the config (`remote`: a remote cell's source,
/// from the session the cell agents of `remote_cells` join).
fn cell_sources(
    config: &ServeConfig,
    sim: &SimConfig,
    remote: &dyn Fn(scoopnet_world::CellId) -> Option<scoopnet_cells::CellSource>,
) -> Vec<scoopnet_cells::CellSource> {
    use scoopnet_cells::CellSource;
    if !config.replay.is_empty() {
        return config
            .replay
            .iter()
            .map(|path| CellSource::Replay {
                path: path.clone(),
                cell: None,
            })
            .collect();
    }
    (1..=config.cells)
        .map(|n| {
            let remote = config
                .remote_cells
                .contains(&n)
                .then(|| remote(scoopnet_world::CellId(n)))
                .flatten();
            match remote {
                Some(source) => source,
                None if config.particle_cells.contains(&n) => {
                    particle_source(sim, config, config.seed + u64::from(n))
                }
                None => CellSource::Simulated {
                    config: Box::new(sim.clone()),
                    seed: config.seed + u64::from(n),
                },
            }
        })
        .collect()
}

/// A cell on the particle world (the `particles` feature; without it the config is refused).
#[cfg(feature = "particles")]
fn particle_source(sim: &SimConfig, config: &ServeConfig, seed: u64) -> scoopnet_cells::CellSource {
    let (world, particles) = (sim.clone(), config.particles.clone());
    scoopnet_cells::CellSource::Driver {
        label: format!("particle world (seed {seed})"),
        config: Box::new(sim.clone()),
        open: Arc::new(move || {
            Ok(Box::new(scoopnet_particles::ParticleSim::new(
                world.clone(),
                particles.clone(),
                seed,
            )) as Box<dyn scoopnet_world::Cell>)
        }),
    }
}

#[cfg(not(feature = "particles"))]
fn particle_source(_: &SimConfig, _: &ServeConfig, _: u64) -> scoopnet_cells::CellSource {
    unreachable!("ServeConfig::validate refuses particle cells in a build without them")
}

/// How often the agents of remote cells are asked for recordings this server has not copied.
#[cfg(feature = "remote")]
const COPY_RECORDINGS_EVERY: Duration = Duration::from_secs(5);

/// How often the recordings folder is swept by the retention policy.
const JANITOR_EVERY: Duration = Duration::from_secs(10);

/// Starts the cells and builds the state every handler shares. Call inside the tokio runtime.
pub fn start(
    config: &ServeConfig,
    sim: SimConfig,
    models: ModelRegistry,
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
    let runs_dir = config.data_dir.join("runs");
    let runs = Arc::new(
        RunBook::open(&runs_dir)
            .with_context(|| format!("opening the run history in {}", runs_dir.display()))?,
    );
    let options = scoopnet_cells::RuntimeOptions {
        fps: config.fps,
        recorder: scoopnet_recording::RecorderOptions {
            live_depth_hz: config.record_live_depth_hz,
            ..Default::default()
        },
        ..Default::default()
    };
    let disk = scoopnet_cells::RecordingsDisk::with_janitor(
        api::recordings::recordings_dir(&config.data_dir),
        config.recordings.clone(),
        JANITOR_EVERY,
    );
    let shared = scoopnet_cells::Shared {
        models: Arc::new(models),
        runs: runs.clone(),
        disk: disk.clone(),
        goals_dir: Some(config.data_dir.join("cells")),
    };
    #[cfg(feature = "remote")]
    let remote = if config.remote_cells.is_empty() {
        None
    } else {
        let remote = scoopnet_link::remote::RemoteCells::open(&config.link)
            .context("opening the link for the remote cells (server.link)")?;
        tracing::info!(cells = ?config.remote_cells, listen = ?config.link.listen, "cells served by agents");
        let cells = config
            .remote_cells
            .iter()
            .map(|&n| scoopnet_world::CellId(n))
            .collect();
        remote.copy_recordings(cells, &disk, COPY_RECORDINGS_EVERY);
        Some(remote)
    };
    #[cfg(feature = "remote")]
    let remote = |id| remote.as_ref().map(|r| r.source(id, sim.clone()));
    #[cfg(not(feature = "remote"))]
    let remote = |_| None;
    let fleet = Arc::new(Fleet::start(
        cell_sources(config, &sim, &remote),
        shared,
        &options,
    ));
    let foxglove = config
        .foxglove
        .enabled
        .then(|| foxglove::FoxgloveLive::start(&fleet, &config.foxglove));
    let mut state = WebState::new(config, sim, fleet, runs);
    state.foxglove = foxglove;
    Ok(state)
}
