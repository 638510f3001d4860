//! The axum router: server-side rendered pages, the built browser bundle, and `/ws`.

use std::collections::hash_map::RandomState;
use std::hash::{BuildHasher, Hasher};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use app::wire::{Heartbeat, ServerMessage, WIRE_VERSION, WS_PATH};
use axum::Router;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::{FromRef, State};
use axum::response::Response;
use axum::routing::get;
use futures_util::{Sink, SinkExt, Stream, StreamExt};
use leptos::prelude::LeptosOptions;
use leptos_axum::{LeptosRoutes, generate_route_list};
use tokio::sync::watch;

use crate::config::ServeConfig;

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
    shutdown_tx: std::sync::Arc<watch::Sender<bool>>,
}

impl FromRef<WebState> for LeptosOptions {
    fn from_ref(state: &WebState) -> Self {
        state.leptos_options.clone()
    }
}

impl WebState {
    pub fn new(config: &ServeConfig) -> Self {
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
            shutdown_tx: std::sync::Arc::new(shutdown_tx),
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

    fn heartbeat(&self, seq: u64) -> Heartbeat {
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
    Router::new()
        .route(WS_PATH, get(ws_upgrade))
        .route("/healthz", get(|| async { "ok" }))
        .leptos_routes(&state, routes, move || app::shell(options.clone()))
        .fallback(leptos_axum::file_and_error_handler::<WebState, _>(
            app::shell,
        ))
        .with_state(state)
}

async fn ws_upgrade(upgrade: WebSocketUpgrade, State(state): State<WebState>) -> Response {
    upgrade
        .max_message_size(MAX_WS_MESSAGE_BYTES)
        .on_upgrade(move |socket: WebSocket| async move {
            let (sink, stream) = socket.split();
            if let Err(error) = live_socket(sink, stream, state.clock, state.shutdown).await {
                tracing::debug!(%error, "websocket closed with an error");
            }
        })
}

/// Drives one browser's socket until it closes or the server shuts down.
///
/// Generic over the sink and stream so that tests can drive it with channels.
pub async fn live_socket<Si, St>(
    mut sink: Si,
    mut stream: St,
    clock: ServerClock,
    mut shutdown: watch::Receiver<bool>,
) -> Result<(), axum::Error>
where
    Si: Sink<Message, Error = axum::Error> + Unpin,
    St: Stream<Item = Result<Message, axum::Error>> + Unpin,
{
    let mut ticks = tokio::time::interval(HEARTBEAT_PERIOD);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut seq = 0;
    loop {
        tokio::select! {
            _ = ticks.tick() => {
                let beat = ServerMessage::Heartbeat(clock.heartbeat(seq));
                sink.send(Message::Text(beat.to_json().into())).await?;
                seq += 1;
            }
            incoming = stream.next() => match incoming {
                None | Some(Ok(Message::Close(_))) => return Ok(()),
                Some(Err(error)) => return Err(error),
                // Browsers send no control messages yet; pings are answered by axum.
                Some(Ok(_)) => {}
            },
            _ = async { let _closing = shutdown.wait_for(|closing| *closing).await; } => {
                let frame = CloseFrame { code: 1001, reason: "server shutting down".into() };
                sink.send(Message::Close(Some(frame))).await?;
                return Ok(());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use futures_channel::mpsc;

    #[tokio::test(start_paused = true)]
    async fn socket_sends_numbered_heartbeats_then_closes_on_shutdown() {
        let (sink_tx, mut sink_rx) = mpsc::unbounded::<Message>();
        let (_stream_tx, stream_rx) = mpsc::unbounded::<Result<Message, axum::Error>>();
        let (shutdown_tx, shutdown_rx) = watch::channel(false);
        let clock = ServerClock::start();
        let sink = sink_tx.sink_map_err(axum::Error::new);
        let task = tokio::spawn(live_socket(sink, stream_rx, clock, shutdown_rx));

        for expected_seq in 0..3 {
            let Some(Message::Text(text)) = sink_rx.next().await else {
                panic!("no heartbeat")
            };
            let ServerMessage::Heartbeat(beat) = ServerMessage::from_json(&text).unwrap();
            assert_eq!(beat.seq, expected_seq);
            assert_eq!(beat.boot_id, clock.boot_id);
            assert_eq!(beat.wire_version, WIRE_VERSION);
        }
        shutdown_tx.send_replace(true);
        let Some(Message::Close(Some(frame))) = sink_rx.next().await else {
            panic!("no close")
        };
        assert_eq!(frame.code, 1001);
        task.await.unwrap().unwrap();
    }

    #[tokio::test(start_paused = true)]
    async fn socket_ends_when_the_browser_closes() {
        let (sink_tx, _sink_rx) = mpsc::unbounded::<Message>();
        let (stream_tx, stream_rx) = mpsc::unbounded::<Result<Message, axum::Error>>();
        let (_shutdown_tx, shutdown_rx) = watch::channel(false);
        stream_tx.unbounded_send(Ok(Message::Close(None))).unwrap();
        let sink = sink_tx.sink_map_err(axum::Error::new);
        live_socket(sink, stream_rx, ServerClock::start(), shutdown_rx)
            .await
            .unwrap();
    }
}
