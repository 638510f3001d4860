//! Foxglove live (`[server.foxglove] enabled = true`): every cell's live stream over the
//! Foxglove SDK's WebSocket protocol, with the recordings' topics and schemas
//! (`/cellN/heightmap` and `/cellN/goal` as `foxglove.Grid` in the `cellN_tray` frame), so the
//! Foxglove app opens a live cell with the layout it uses for a recording.
//!
//! The SDK's server (the `foxglove` crate's `WebSocketServer`) listens on a port of its own on
//! 127.0.0.1 only, and is never the door: clients connect to `/foxglove` on this server, which
//! checks the login as for every page (the session cookie, or `?token=` for the Foxglove app,
//! which cannot carry this site's cookie; `POST /api/foxglove/token` issues one), refuses a
//! client over [`FoxgloveConfig::max_clients`], and relays the WebSocket both ways. Viewers and
//! operators alike only read: the SDK server offers no client publishing or services.
//!
//! Bounded: the SDK keeps at most [`BACKLOG`] messages per client and drops the oldest for a
//! slow one; the relay holds one message at a time and closes a client that has not taken a
//! message for [`STALLED_AFTER`]; client messages are at most [`MAX_CLIENT_MESSAGE_BYTES`].

use std::sync::{Arc, OnceLock};
use std::time::Duration;

use axum::extract::ws::{Message as AxumMessage, WebSocket, WebSocketUpgrade};
use axum::http::{HeaderMap, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use foxglove::{ChannelBuilder, Context, PartialMetadata, RawChannel, Schema};
use futures_util::{SinkExt, StreamExt};
use scoopnet_cells::{CellSnapshot, LiveFrame};
use scoopnet_recording::Topic;
use scoopnet_recording::messages::encode_grid;
use scoopnet_world::CellId;
use serde::{Deserialize, Serialize};
use tokio::sync::{Semaphore, watch};
use tokio_tungstenite::tungstenite::Message as WsMessage;

use crate::WebState;
use crate::error::ApiFailure;
use crate::fleet::Fleet;

/// Where `/foxglove` is served.
pub const FOXGLOVE_PATH: &str = "/foxglove";

/// The subprotocols the SDK's server speaks, newest first.
pub const SUBPROTOCOLS: [&str; 2] = ["foxglove.sdk.v1.1", "foxglove.sdk.v1"];

/// Messages the SDK queues per client before it drops the oldest.
pub const BACKLOG: usize = 64;

/// A client that has not taken a message for this long is closed.
pub const STALLED_AFTER: Duration = Duration::from_secs(5);

/// The largest message a Foxglove client may send (subscriptions are small JSON).
pub const MAX_CLIENT_MESSAGE_BYTES: usize = 64 * 1024;

/// How often the goal grids are sent again (the protocol has no latched topics: a client that
/// subscribes later gets the goal within this time).
const GOAL_EVERY: Duration = Duration::from_secs(2);

/// `[server.foxglove]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FoxgloveConfig {
    /// Serve the live cells at `/foxglove`. Default false.
    pub enabled: bool,
    /// Foxglove clients connected at once (more get 503).
    pub max_clients: usize,
}

impl Default for FoxgloveConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            max_clients: 8,
        }
    }
}

/// The running Foxglove live server: the SDK's context (its channels live as long as it does)
/// and server (known once it listens), and the client slots.
pub struct FoxgloveLive {
    _context: Arc<Context>,
    server: OnceLock<foxglove::WebSocketServerHandle>,
    clients: Arc<Semaphore>,
}

impl FoxgloveLive {
    /// Starts the SDK's server on a loopback port and one publisher per cell. Call inside the
    /// tokio runtime; the port is known a moment later ([`FoxgloveLive::port`]).
    pub fn start(fleet: &Fleet, config: &FoxgloveConfig) -> Arc<Self> {
        let context = Context::new();
        let live = Arc::new(Self {
            _context: context.clone(),
            server: OnceLock::new(),
            clients: Arc::new(Semaphore::new(config.max_clients)),
        });
        for cell in &fleet.cells {
            match CellChannels::new(&context, cell.handle.cell()) {
                Ok(channels) => {
                    tokio::spawn(publish(
                        channels,
                        cell.handle.live(),
                        cell.handle.snapshot(),
                    ));
                }
                Err(e) => tracing::error!(cell = %cell.handle.cell(), "foxglove channels: {e}"),
            }
        }
        let starting = live.clone();
        tokio::spawn(async move {
            let server = foxglove::WebSocketServer::new()
                .name("scoopnet")
                .bind("127.0.0.1", 0)
                .message_backlog_size(BACKLOG)
                .context(&context)
                .start()
                .await;
            match server {
                Ok(handle) => {
                    let port = handle.port();
                    let _ = starting.server.set(handle);
                    tracing::info!(
                        port,
                        "foxglove live: the SDK server listens on loopback; clients connect to {FOXGLOVE_PATH}"
                    );
                }
                Err(e) => tracing::error!("foxglove live could not start: {e}"),
            }
        });
        live
    }

    /// The SDK server's loopback port, once it listens.
    pub fn port(&self) -> Option<u16> {
        self.server.get().map(foxglove::WebSocketServerHandle::port)
    }
}

/// One cell's channels on the SDK's context.
struct CellChannels {
    cell: CellId,
    height_map: Arc<RawChannel>,
    goal: Arc<RawChannel>,
    goal_region: Arc<RawChannel>,
}

impl CellChannels {
    fn new(context: &Arc<Context>, cell: CellId) -> Result<Self, foxglove::FoxgloveError> {
        let channel = |topic: Topic| {
            let schema = topic.schema();
            ChannelBuilder::new(topic.name(cell))
                .message_encoding(schema.message_encoding)
                .schema(Schema::new(
                    schema.name,
                    schema.schema_encoding,
                    schema.data,
                ))
                .context(context)
                .build_raw()
        };
        Ok(Self {
            cell,
            height_map: channel(Topic::HeightMap)?,
            goal: channel(Topic::Goal)?,
            goal_region: channel(Topic::GoalRegion)?,
        })
    }
}

/// Logs each live frame of a cell as `/cellN/heightmap`, and its goal as `/cellN/goal` (its
/// region as `/cellN/goal/region`) on every change and every [`GOAL_EVERY`]; until the cell
/// stops.
async fn publish(
    channels: CellChannels,
    mut live: watch::Receiver<Option<Arc<LiveFrame>>>,
    mut snapshot: watch::Receiver<Arc<CellSnapshot>>,
) {
    let mut goal_timer = tokio::time::interval(GOAL_EVERY);
    loop {
        tokio::select! {
            changed = live.changed() => {
                if changed.is_err() {
                    return;
                }
                let frame = live.borrow_and_update().clone();
                if let Some(frame) = frame.filter(|_| channels.height_map.has_sinks()) {
                    let at_ns = frame.captured_unix_us * 1000;
                    let grid = encode_grid(channels.cell, &frame.height_map, at_ns);
                    channels.height_map.log_with_meta(&grid, PartialMetadata { log_time: Some(at_ns) });
                }
            }
            changed = snapshot.changed() => {
                if changed.is_err() {
                    return;
                }
                snapshot.mark_unchanged();
                publish_goal(&channels, &snapshot);
            }
            _ = goal_timer.tick() => publish_goal(&channels, &snapshot),
        }
    }
}

fn publish_goal(channels: &CellChannels, snapshot: &watch::Receiver<Arc<CellSnapshot>>) {
    let Some(goal) = snapshot.borrow().goal.clone() else {
        return;
    };
    let at_ns = scoopnet_world::clock::unix_us() * 1000;
    let meta = || PartialMetadata {
        log_time: Some(at_ns),
    };
    if channels.goal.has_sinks() {
        let grid = encode_grid(channels.cell, &goal.map, at_ns);
        channels.goal.log_with_meta(&grid, meta());
    }
    if channels.goal_region.has_sinks() {
        let region = scoopnet_recording::messages::region_grid(&goal.region, goal.map.cell_cm());
        let grid = encode_grid(channels.cell, &region, at_ns);
        channels.goal_region.log_with_meta(&grid, meta());
    }
}

/// The `token` query parameter, if any.
pub(crate) fn query_token(uri: &Uri) -> Option<String> {
    uri.query()?
        .split('&')
        .filter_map(|pair| pair.split_once('='))
        .find(|(name, _)| *name == "token")
        .map(|(_, value)| value.to_owned())
}

/// `GET /foxglove`: a Foxglove client's WebSocket, after the login check, relayed to the SDK's
/// server.
pub async fn upgrade(
    upgrade: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>,
    axum::extract::State(state): axum::extract::State<WebState>,
    headers: HeaderMap,
    uri: Uri,
) -> Response {
    let Some(live) = state.foxglove.clone() else {
        return ApiFailure::not_found(
            "path",
            "Foxglove live is off: set [server.foxglove] enabled = true",
        )
        .into_response();
    };
    let token = query_token(&uri);
    let viewer = match crate::auth::viewer_of(&state, &headers, token.as_deref()) {
        Ok(viewer) => viewer,
        Err(refusal) => return refusal.into_response(),
    };
    let upgrade = match upgrade {
        Ok(upgrade) => upgrade,
        Err(rejection) => return rejection.into_response(),
    };
    let offered: Vec<String> = headers
        .get_all(axum::http::header::SEC_WEBSOCKET_PROTOCOL)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(|p| p.trim().to_owned())
        .collect();
    let Some(protocol) = SUBPROTOCOLS
        .iter()
        .find(|p| offered.iter().any(|o| o == *p))
    else {
        return ApiFailure::new(
            StatusCode::BAD_REQUEST,
            Some("sec-websocket-protocol"),
            format!("offer one of the subprotocols {SUBPROTOCOLS:?}"),
        )
        .into_response();
    };
    let Some(port) = live.port() else {
        return ApiFailure::new(
            StatusCode::SERVICE_UNAVAILABLE,
            Some("foxglove"),
            "Foxglove live is starting; try again in a moment",
        )
        .into_response();
    };
    let Ok(slot) = live.clients.clone().try_acquire_owned() else {
        return ApiFailure::new(
            StatusCode::SERVICE_UNAVAILABLE,
            Some("foxglove"),
            "as many Foxglove clients as server.foxglove.max_clients are connected already",
        )
        .into_response();
    };
    let shutdown = state.shutdown.clone();
    // Checked every second: removing the account (or, for a cookie, logging out) closes the
    // relay, as it closes `/ws`.
    let still_valid = move || crate::auth::viewer_of(&state, &headers, token.as_deref()).is_ok();
    tracing::info!(user = viewer.user, "foxglove client connected");
    upgrade
        .protocols([*protocol])
        .max_message_size(MAX_CLIENT_MESSAGE_BYTES)
        .on_upgrade(move |socket| async move {
            let _slot = slot;
            if let Err(e) = relay(socket, port, protocol, shutdown, still_valid).await {
                tracing::debug!("foxglove relay ended: {e}");
            }
            tracing::info!(user = viewer.user, "foxglove client disconnected");
        })
}

/// Relays one client's WebSocket to the SDK's server and back, until either side closes, the
/// server shuts down, the client's session ends (`still_valid`), or the client stalls for
/// [`STALLED_AFTER`].
async fn relay(
    client: WebSocket,
    port: u16,
    protocol: &str,
    mut shutdown: watch::Receiver<bool>,
    still_valid: impl Fn() -> bool + Send,
) -> anyhow::Result<()> {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let mut request = format!("ws://127.0.0.1:{port}/").into_client_request()?;
    request.headers_mut().insert(
        axum::http::header::SEC_WEBSOCKET_PROTOCOL,
        axum::http::HeaderValue::from_str(protocol)?,
    );
    let (upstream, _) = tokio_tungstenite::connect_async(request).await?;
    let (mut up_tx, mut up_rx) = upstream.split();
    let (mut client_tx, mut client_rx) = client.split();
    let to_client = async {
        while let Some(message) = up_rx.next().await {
            let message = match message? {
                WsMessage::Text(text) => AxumMessage::Text(text.as_str().into()),
                WsMessage::Binary(bytes) => AxumMessage::Binary(bytes),
                WsMessage::Ping(bytes) => AxumMessage::Ping(bytes),
                WsMessage::Pong(bytes) => AxumMessage::Pong(bytes),
                WsMessage::Close(_) => break,
                WsMessage::Frame(_) => continue,
            };
            match tokio::time::timeout(STALLED_AFTER, client_tx.send(message)).await {
                Ok(sent) => sent?,
                Err(_) => anyhow::bail!("the client took no message for {STALLED_AFTER:?}"),
            }
        }
        anyhow::Ok(())
    };
    let to_server = async {
        while let Some(message) = client_rx.next().await {
            let message = match message? {
                AxumMessage::Text(text) => WsMessage::Text(text.as_str().into()),
                AxumMessage::Binary(bytes) => WsMessage::Binary(bytes),
                AxumMessage::Ping(bytes) => WsMessage::Ping(bytes),
                AxumMessage::Pong(bytes) => WsMessage::Pong(bytes),
                AxumMessage::Close(_) => break,
            };
            up_tx.send(message).await?;
        }
        anyhow::Ok(())
    };
    let session_ended = async {
        let mut every = tokio::time::interval(Duration::from_secs(1));
        loop {
            every.tick().await;
            if !still_valid() {
                return;
            }
        }
    };
    tokio::select! {
        result = to_client => result,
        result = to_server => result,
        _ = shutdown.wait_for(|stopping| *stopping) => Ok(()),
        () = session_ended => anyhow::bail!("the session ended"),
    }
}
