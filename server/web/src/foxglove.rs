//! Foxglove live (`[server.foxglove] enabled = true`): every cell's live stream over the
//! Foxglove WebSocket protocol (v1), with the recordings' topics and schemas (`/cellN/heightmap`
//! and `/cellN/goal` as `foxglove.Grid` in the `cellN_tray` frame), so the Foxglove app opens a
//! live cell with the layout it uses for a recording.
//!
//! The cells log to a Foxglove SDK context; its one sink is the [`Hub`], which speaks the
//! protocol to the clients of `/foxglove` on this server itself. There is no other port (the
//! SDK's own WebSocket server is not used, since any process on the machine could open its
//! loopback port without a login): `/foxglove` checks the login as every page does (the session
//! cookie, or `?token=` for the Foxglove app, which cannot carry this site's cookie;
//! `POST /api/foxglove/token` issues one) and refuses a client over
//! [`FoxgloveConfig::max_clients`]. Viewers and operators alike only read: no client
//! publishing, services or parameters.
//!
//! Bounded: at most [`BACKLOG`] messages wait per client (more are dropped for a slow one); a
//! client that has not taken a message for [`STALLED_AFTER`] is closed; client messages are at
//! most [`MAX_CLIENT_MESSAGE_BYTES`]; a client holds at most one subscription per channel.

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::extract::ws::{Message as AxumMessage, WebSocket, WebSocketUpgrade};
use axum::http::{HeaderMap, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use foxglove::websocket::ws_protocol::client::ClientMessage;
use foxglove::websocket::ws_protocol::server::advertise::advertise_channels;
use foxglove::websocket::ws_protocol::server::{MessageData, ServerInfo, Unadvertise};
use foxglove::websocket::ws_protocol::{BinaryMessage as _, JsonMessage as _};
use foxglove::{
    ChannelBuilder, ChannelId, Context, PartialMetadata, RawChannel, Schema, Sink, SinkId,
};
use futures_util::{SinkExt, StreamExt};
use scoopnet_cells::{CellSnapshot, LiveFrame};
use scoopnet_recording::Topic;
use scoopnet_recording::messages::encode_grid;
use scoopnet_world::CellId;
use serde::{Deserialize, Serialize};
use tokio::sync::{Semaphore, watch};

use crate::WebState;
use crate::error::ApiFailure;
use crate::fleet::Fleet;

/// Where `/foxglove` is served.
pub const FOXGLOVE_PATH: &str = "/foxglove";

/// The subprotocols `/foxglove` speaks: v1 of the Foxglove WebSocket protocol, under its
/// current name and its older one.
pub const SUBPROTOCOLS: [&str; 2] = ["foxglove.sdk.v1", "foxglove.websocket.v1"];

/// Messages queued per client; beyond, messages are dropped for that client.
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

/// The running Foxglove live server: the SDK's context (its channels live as long as it
/// does), the [`Hub`] that speaks the protocol to the clients of `/foxglove`, and the client
/// slots.
pub struct FoxgloveLive {
    _context: Arc<Context>,
    hub: Arc<Hub>,
    clients: Arc<Semaphore>,
}

impl FoxgloveLive {
    /// Puts the hub on a context of its own and starts one publisher per cell. Call inside the
    /// tokio runtime.
    pub fn start(fleet: &Fleet, config: &FoxgloveConfig) -> Arc<Self> {
        let context = Context::new();
        let hub = Hub::new(&context);
        context.add_sink(hub.clone());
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
        tracing::info!("foxglove live: clients connect to {FOXGLOVE_PATH}");
        Arc::new(Self {
            _context: context,
            hub,
            clients: Arc::new(Semaphore::new(config.max_clients)),
        })
    }
}

/// The Foxglove WebSocket protocol (v1) for the clients of `/foxglove`, as a sink of the SDK's
/// context: it advertises the context's channels, subscribes the context to a channel while a
/// client wants it (so that an unwatched cell costs no encoding), and hands each message to the
/// clients subscribed to its channel. Read only: clients cannot publish, call services or set
/// parameters. There is no port of its own; the only way in is `/foxglove`, after the login.
pub struct Hub {
    id: SinkId,
    /// This server run's session id (Foxglove drops what it cached from another session).
    session: String,
    context: std::sync::Weak<Context>,
    state: Mutex<HubState>,
    /// Held around a change of subscriptions and the context call that follows it, so that
    /// one client's unsubscribing cannot undo another's subscribing in between. (Never taken
    /// by a `Sink` callback, and `state` is never held across the context call.)
    subscribing: Mutex<()>,
}

#[derive(Default)]
struct HubState {
    channels: BTreeMap<u64, Arc<RawChannel>>,
    clients: Vec<Arc<HubClient>>,
}

/// One connected client: its subscriptions (channel → its subscription id, at most one per
/// channel) and its outgoing queue ([`BACKLOG`] messages; more are dropped for a slow client).
struct HubClient {
    subscriptions: Mutex<HashMap<ChannelId, u32>>,
    out: tokio::sync::mpsc::Sender<AxumMessage>,
}

impl Hub {
    fn new(context: &Arc<Context>) -> Arc<Self> {
        Arc::new(Self {
            id: SinkId::next(),
            session: format!("{:x}", scoopnet_world::clock::unix_us()),
            context: Arc::downgrade(context),
            state: Mutex::default(),
            subscribing: Mutex::new(()),
        })
    }

    /// A new client: its queue, and the greeting (server info and every channel) queued first.
    fn join(&self) -> (Arc<HubClient>, tokio::sync::mpsc::Receiver<AxumMessage>) {
        let (out, queue) = tokio::sync::mpsc::channel(BACKLOG);
        let client = Arc::new(HubClient {
            subscriptions: Mutex::default(),
            out,
        });
        let mut state = self.state.lock().expect("hub");
        let info = ServerInfo::new("scoopnet").with_session_id(self.session.clone());
        let _ = client
            .out
            .try_send(AxumMessage::Text(info.to_string().into()));
        let advertise = advertise_channels(state.channels.values());
        let _ = client
            .out
            .try_send(AxumMessage::Text(advertise.to_string().into()));
        state.clients.push(client.clone());
        (client, queue)
    }

    /// A client went away: its subscriptions end with it.
    fn leave(&self, client: &Arc<HubClient>) {
        let _subscribing = self.subscribing.lock().expect("hub subscriptions");
        let channels: Vec<ChannelId> = {
            let mut state = self.state.lock().expect("hub");
            state.clients.retain(|c| !Arc::ptr_eq(c, client));
            client
                .subscriptions
                .lock()
                .expect("subscriptions")
                .keys()
                .copied()
                .collect()
        };
        self.unsubscribe_unwatched(&channels);
    }

    /// What `client` sent: subscriptions and unsubscriptions; anything else is not offered.
    fn handle(&self, client: &HubClient, text: &str) {
        let _subscribing = self.subscribing.lock().expect("hub subscriptions");
        match ClientMessage::parse_json(text) {
            Ok(ClientMessage::Subscribe(subscribe)) => {
                let mut added = Vec::new();
                {
                    let state = self.state.lock().expect("hub");
                    let mut subscriptions = client.subscriptions.lock().expect("subscriptions");
                    for subscription in subscribe.subscriptions {
                        let id = ChannelId::new(subscription.channel_id);
                        if state.channels.contains_key(&subscription.channel_id) {
                            subscriptions.insert(id, subscription.id);
                            added.push(id);
                        }
                    }
                }
                if let Some(context) = self.context.upgrade() {
                    context.subscribe_channels(self.id, &added);
                }
            }
            Ok(ClientMessage::Unsubscribe(unsubscribe)) => {
                let removed: Vec<ChannelId> = {
                    let mut subscriptions = client.subscriptions.lock().expect("subscriptions");
                    let gone: Vec<ChannelId> = subscriptions
                        .iter()
                        .filter(|(_, id)| unsubscribe.subscription_ids.contains(id))
                        .map(|(channel, _)| *channel)
                        .collect();
                    for channel in &gone {
                        subscriptions.remove(channel);
                    }
                    gone
                };
                self.unsubscribe_unwatched(&removed);
            }
            Ok(_) => tracing::debug!("foxglove client: a request this server does not offer"),
            Err(e) => tracing::debug!("foxglove client: a message that does not parse: {e}"),
        }
    }

    /// The channels of `channels` that no client watches any more stop being encoded.
    fn unsubscribe_unwatched(&self, channels: &[ChannelId]) {
        let unwatched: Vec<ChannelId> = {
            let state = self.state.lock().expect("hub");
            channels
                .iter()
                .copied()
                .filter(|channel| {
                    !state.clients.iter().any(|c| {
                        c.subscriptions
                            .lock()
                            .expect("subscriptions")
                            .contains_key(channel)
                    })
                })
                .collect()
        };
        if let Some(context) = self.context.upgrade() {
            context.unsubscribe_channels(self.id, &unwatched);
        }
    }

    fn broadcast(&self, message: &str) {
        for client in &self.state.lock().expect("hub").clients {
            let _ = client
                .out
                .try_send(AxumMessage::Text(message.to_owned().into()));
        }
    }
}

impl Sink for Hub {
    fn id(&self) -> SinkId {
        self.id
    }

    fn log(
        &self,
        channel: &RawChannel,
        msg: &[u8],
        metadata: &foxglove::Metadata,
    ) -> Result<(), foxglove::FoxgloveError> {
        for client in &self.state.lock().expect("hub").clients {
            let subscription = client
                .subscriptions
                .lock()
                .expect("subscriptions")
                .get(&channel.id())
                .copied();
            if let Some(subscription) = subscription {
                let data = MessageData::new(subscription, metadata.log_time, msg).to_bytes();
                // A full queue: this client is slow, and this message is dropped for it.
                let _ = client.out.try_send(AxumMessage::Binary(data.into()));
            }
        }
        Ok(())
    }

    fn add_channels(&self, channels: &[&Arc<RawChannel>]) -> Option<Vec<ChannelId>> {
        {
            let mut state = self.state.lock().expect("hub");
            for channel in channels {
                state
                    .channels
                    .insert(u64::from(channel.id()), Arc::clone(channel));
            }
        }
        self.broadcast(&advertise_channels(channels.iter().copied()).to_string());
        None
    }

    fn remove_channel(&self, channel: &RawChannel) {
        let id = channel.id();
        {
            let mut state = self.state.lock().expect("hub");
            state.channels.remove(&u64::from(id));
            for client in &state.clients {
                client
                    .subscriptions
                    .lock()
                    .expect("subscriptions")
                    .remove(&id);
            }
        }
        self.broadcast(&Unadvertise::new([u64::from(id)]).to_string());
    }

    fn auto_subscribe(&self) -> bool {
        false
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
                    let at_ns = frame.captured_unix_us.saturating_mul(1000);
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
            if let Err(e) = serve_client(socket, &live.hub, shutdown, still_valid).await {
                tracing::debug!("foxglove client ended: {e}");
            }
            tracing::info!(user = viewer.user, "foxglove client disconnected");
        })
}

/// Serves one client: the hub's messages out, its subscriptions in, until either side closes,
/// the server shuts down, the client's session ends (`still_valid`), or the client has taken
/// no message for [`STALLED_AFTER`].
async fn serve_client(
    socket: WebSocket,
    hub: &Hub,
    mut shutdown: watch::Receiver<bool>,
    still_valid: impl Fn() -> bool + Send,
) -> anyhow::Result<()> {
    let (client, mut queue) = hub.join();
    // However this ends (the future dropped at shutdown included), the client leaves.
    struct Leaving<'a>(&'a Hub, Arc<HubClient>);
    impl Drop for Leaving<'_> {
        fn drop(&mut self) {
            self.0.leave(&self.1);
        }
    }
    let leaving = Leaving(hub, client.clone());
    let (mut to_client, mut from_client) = socket.split();
    let sending = async {
        while let Some(message) = queue.recv().await {
            match tokio::time::timeout(STALLED_AFTER, to_client.send(message)).await {
                Ok(sent) => sent?,
                Err(_) => anyhow::bail!("the client took no message for {STALLED_AFTER:?}"),
            }
        }
        anyhow::Ok(())
    };
    let receiving = async {
        while let Some(message) = from_client.next().await {
            match message? {
                AxumMessage::Text(text) => hub.handle(&client, text.as_str()),
                AxumMessage::Close(_) => break,
                // Client publishing is not offered; pings are answered by axum.
                _ => {}
            }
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
    let result = tokio::select! {
        result = sending => result,
        result = receiving => result,
        _ = shutdown.wait_for(|stopping| *stopping) => Ok(()),
        () = session_ended => Err(anyhow::anyhow!("the session ended")),
    };
    drop(leaving);
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    fn text(message: Option<AxumMessage>) -> serde_json::Value {
        match message {
            Some(AxumMessage::Text(text)) => serde_json::from_str(text.as_str()).unwrap(),
            other => panic!("expected a text message, got {other:?}"),
        }
    }

    #[test]
    fn the_hub_greets_sends_only_what_a_client_subscribed_to_and_drops_for_a_slow_one() {
        let context = Context::new();
        let hub = Hub::new(&context);
        context.add_sink(hub.clone());
        let channel = ChannelBuilder::new("/cell1/heightmap")
            .message_encoding("json")
            .context(&context)
            .build_raw()
            .unwrap();
        let id = u64::from(channel.id());
        let (client, mut queue) = hub.join();
        assert_eq!(text(queue.try_recv().ok())["op"], "serverInfo");
        let advertise = text(queue.try_recv().ok());
        assert_eq!(advertise["op"], "advertise");
        assert_eq!(advertise["channels"][0]["topic"], "/cell1/heightmap");
        assert!(!channel.has_sinks(), "nobody watches: nothing is encoded");

        // Unknown channels and requests that are not offered change nothing.
        hub.handle(
            &client,
            r#"{"op":"subscribe","subscriptions":[{"id":1,"channelId":999999}]}"#,
        );
        hub.handle(&client, r#"{"op":"getParameters","parameterNames":[]}"#);
        hub.handle(&client, "not json at all");
        assert!(!channel.has_sinks());
        hub.handle(
            &client,
            &format!(r#"{{"op":"subscribe","subscriptions":[{{"id":3,"channelId":{id}}}]}}"#),
        );
        assert!(channel.has_sinks());
        channel.log(b"frame");
        match queue.try_recv() {
            Ok(AxumMessage::Binary(bytes)) => {
                assert_eq!(bytes[0], 1, "messageData");
                assert_eq!(u32::from_le_bytes(bytes[1..5].try_into().unwrap()), 3);
                assert_eq!(&bytes[13..], b"frame");
            }
            other => panic!("expected a frame, got {other:?}"),
        }
        // A client that reads nothing: its queue stays at the backlog, the logger never waits.
        for _ in 0..BACKLOG + 50 {
            channel.log(b"frame");
        }
        assert_eq!(queue.len(), BACKLOG);
        while queue.try_recv().is_ok() {}
        hub.handle(&client, r#"{"op":"unsubscribe","subscriptionIds":[3]}"#);
        assert!(!channel.has_sinks(), "unsubscribed: encoding stops");
        channel.log(b"frame");
        assert!(queue.try_recv().is_err());
        hub.handle(
            &client,
            &format!(r#"{{"op":"subscribe","subscriptions":[{{"id":4,"channelId":{id}}}]}}"#),
        );
        hub.leave(&client);
        assert!(!channel.has_sinks(), "a client that left watches nothing");
    }
}
