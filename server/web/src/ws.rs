//! `/ws`: one socket per browser carries every cell it subscribes to.
//!
//! Binary frames carry height-maps, depth previews and goals ([`app::wire::GridFrame`]); text
//! frames carry JSON ([`ServerMessage`] out, [`ClientMessage`] in). Each socket has a bounded
//! [`ClientQueue`]: when a browser falls behind, its oldest grid frames are dropped (never its
//! state messages), so a slow viewer sees fewer frames and never stalls a cell or the server.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use app::wire::{ClientMessage, Hello, ServerMessage};
use axum::body::Bytes;
use axum::extract::ws::{CloseFrame, Message, WebSocket};
use futures_util::{Sink, SinkExt, Stream, StreamExt};
use tokio::sync::{Notify, watch};
use tokio::task::JoinHandle;

use super::auth::Viewer;
use super::fleet::{EncodedInfo, Fleet};
use super::{HEARTBEAT_PERIOD, MAX_WS_MESSAGE_BYTES, ServerClock};
use crate::convert::cell_id;

/// Messages a socket may have queued; beyond it the oldest grid frame goes.
pub const CLIENT_QUEUE_MESSAGES: usize = 32;
/// Bytes a socket may have queued; beyond it the oldest grid frames go (a 160 px depth preview
/// is 38 KB, a height-map 12 KB).
pub const CLIENT_QUEUE_BYTES: usize = 512 << 10;
/// A socket whose queued messages have not moved for this long is closed (1008).
pub const STALLED_SOCKET: Duration = Duration::from_secs(5);

/// What a queued state message is the newest state of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StateKey {
    /// A cell's `CellInfo`.
    Cell(u8),
    /// A cell's goal grid (binary).
    Goal(u8),
    /// The region of a cell's goal (binary).
    Region(u8),
    Heartbeat,
}

enum Queued {
    /// A live grid frame: may be dropped.
    Frame(Bytes),
    /// The newest state of one thing: replaces an older one of the same key still queued, so
    /// there is at most one per key.
    State {
        key: StateKey,
        bytes: Bytes,
        binary: bool,
    },
    /// JSON that is neither (the hello, errors): kept while there is room, else dropped.
    Text(Bytes),
    Close(CloseFrame),
}

impl Queued {
    fn len(&self) -> usize {
        match self {
            Queued::Frame(b) | Queued::Text(b) | Queued::State { bytes: b, .. } => b.len(),
            Queued::Close(_) => 0,
        }
    }
}

#[derive(Default)]
struct Items {
    queue: VecDeque<Queued>,
    bytes: usize,
}

/// A bounded per-client queue: at most [`CLIENT_QUEUE_MESSAGES`] messages and
/// [`CLIENT_QUEUE_BYTES`] bytes, whatever the client does. Live frames go first when it is
/// full (oldest first); state messages replace their own older copy instead of queueing.
pub struct ClientQueue {
    items: Mutex<Items>,
    ready: Notify,
    /// Messages dropped because the client was behind.
    pub dropped: AtomicU64,
    /// When the writer last took a message (or the queue was created).
    moved: Mutex<tokio::time::Instant>,
}

impl Default for ClientQueue {
    fn default() -> Self {
        Self {
            items: Mutex::default(),
            ready: Notify::new(),
            dropped: AtomicU64::new(0),
            moved: Mutex::new(tokio::time::Instant::now()),
        }
    }
}

impl ClientQueue {
    fn push(&self, item: Queued) {
        let mut items = self.items.lock().expect("client queue");
        if let Queued::State { key, .. } = &item {
            let key = *key;
            if let Some(k) = items
                .queue
                .iter()
                .position(|q| matches!(q, Queued::State { key: old, .. } if *old == key))
            {
                let old = std::mem::replace(&mut items.queue[k], item);
                items.bytes = items.bytes - old.len() + items.queue[k].len();
                drop(items);
                self.ready.notify_one();
                return;
            }
        }
        let full = |items: &Items, extra: usize| {
            items.queue.len() >= CLIENT_QUEUE_MESSAGES || items.bytes + extra > CLIENT_QUEUE_BYTES
        };
        while full(&items, item.len()) {
            let Some(k) = items
                .queue
                .iter()
                .position(|i| matches!(i, Queued::Frame(_)))
            else {
                break;
            };
            let old = items.queue.remove(k).expect("a frame");
            items.bytes -= old.len();
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
        // Only states (one per key) and the close frame may go over the bounds.
        if full(&items, item.len()) && matches!(item, Queued::Frame(_) | Queued::Text(_)) {
            self.dropped.fetch_add(1, Ordering::Relaxed);
            return;
        }
        items.bytes += item.len();
        items.queue.push_back(item);
        drop(items);
        self.ready.notify_one();
    }

    async fn pop(&self) -> Queued {
        loop {
            let popped = {
                let mut items = self.items.lock().expect("client queue");
                let popped = items.queue.pop_front();
                if let Some(item) = &popped {
                    items.bytes -= item.len();
                }
                popped
            };
            if let Some(item) = popped {
                return item;
            }
            self.ready.notified().await;
        }
    }

    /// The writer took a message (or sent it).
    fn moved(&self) {
        *self.moved.lock().expect("client queue") = tokio::time::Instant::now();
    }

    /// Whether messages are waiting and none has moved for [`STALLED_SOCKET`].
    fn stalled(&self) -> bool {
        !self.is_empty() && self.moved.lock().expect("client queue").elapsed() >= STALLED_SOCKET
    }

    pub fn len(&self) -> usize {
        self.items.lock().expect("client queue").queue.len()
    }

    /// Bytes queued.
    pub fn bytes(&self) -> usize {
        self.items.lock().expect("client queue").bytes
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Forwards one cell's frames and state into a client's queue until aborted.
fn forward(
    fleet: &Fleet,
    cell: u8,
    depth: bool,
    queue: Arc<ClientQueue>,
) -> Option<JoinHandle<()>> {
    let served = fleet.cell(cell_id(cell))?;
    let mut frames = served.frames.clone();
    let mut info = served.info.clone();
    Some(tokio::spawn(async move {
        // Current state and goal first, then every change.
        let mut goal_seq = None;
        let mut push_info = |info: &watch::Receiver<Arc<EncodedInfo>>| {
            let current = info.borrow().clone();
            queue.push(Queued::State {
                key: StateKey::Cell(cell),
                bytes: current.json.clone(),
                binary: false,
            });
            if goal_seq != Some(current.goal_seq) {
                goal_seq = Some(current.goal_seq);
                if let Some(goal) = &current.goal {
                    queue.push(Queued::State {
                        key: StateKey::Goal(cell),
                        bytes: goal.clone(),
                        binary: true,
                    });
                }
                if let Some(region) = &current.region {
                    queue.push(Queued::State {
                        key: StateKey::Region(cell),
                        bytes: region.clone(),
                        binary: true,
                    });
                }
            }
        };
        info.mark_unchanged();
        push_info(&info);
        frames.mark_changed();
        loop {
            tokio::select! {
                changed = frames.changed() => {
                    if changed.is_err() { return; }
                    let frame = frames.borrow_and_update().clone();
                    if let Some(frame) = frame {
                        queue.push(Queued::Frame(frame.height_map.clone()));
                        if depth {
                            queue.push(Queued::Frame(frame.depth.clone()));
                        }
                    }
                }
                changed = info.changed() => {
                    if changed.is_err() { return; }
                    info.borrow_and_update();
                    push_info(&info);
                }
            }
        }
    }))
}

/// Checks a subscription against the fleet, naming the bad cell.
fn check_subscription(fleet: &Fleet, cells: &[u8], depth: &[u8]) -> Result<(), String> {
    let n = fleet.cells.len();
    if let Some(bad) = cells.iter().find(|c| fleet.cell(cell_id(**c)).is_none()) {
        return Err(format!(
            "subscribe.cells: no cell {bad} (cells are 1 to {n})"
        ));
    }
    if let Some(bad) = depth.iter().find(|c| !cells.contains(c)) {
        return Err(format!(
            "subscribe.depth: cell {bad} is not in subscribe.cells"
        ));
    }
    Ok(())
}

/// Drives one browser's socket until it closes or the server shuts down.
///
/// Generic over the sink and stream so that tests can drive it with channels.
pub async fn live_socket<Si, St>(
    mut sink: Si,
    mut stream: St,
    viewer: Viewer,
    fleet: Arc<Fleet>,
    clock: ServerClock,
    mut shutdown: watch::Receiver<bool>,
    still_valid: impl Fn() -> bool + Send,
) -> Result<(), axum::Error>
where
    Si: Sink<Message, Error = axum::Error> + Unpin + Send + 'static,
    St: Stream<Item = Result<Message, axum::Error>> + Unpin,
{
    let queue = Arc::new(ClientQueue::default());
    let writer_queue = queue.clone();
    let writer = tokio::spawn(async move {
        let text = |bytes: Bytes| {
            Message::Text(String::from_utf8(bytes.to_vec()).unwrap_or_default().into())
        };
        loop {
            let message = match writer_queue.pop().await {
                Queued::Frame(bytes) => Message::Binary(bytes),
                Queued::State {
                    bytes,
                    binary: true,
                    ..
                } => Message::Binary(bytes),
                Queued::State { bytes, .. } | Queued::Text(bytes) => text(bytes),
                Queued::Close(frame) => {
                    let _ = sink.send(Message::Close(Some(frame))).await;
                    return Ok::<(), axum::Error>(());
                }
            };
            writer_queue.moved();
            sink.send(message).await?;
            writer_queue.moved();
        }
    });
    let hello = ServerMessage::Hello(Hello {
        user: viewer.user.clone(),
        role: viewer.role,
        cells: fleet.numbers(),
    });
    queue.push(Queued::Text(hello.to_json().into()));

    let mut forwarders: Vec<JoinHandle<()>> = Vec::new();
    let mut ticks = tokio::time::interval(HEARTBEAT_PERIOD);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut seq = 0;
    let result = loop {
        tokio::select! {
            _ = ticks.tick() => {
                if !still_valid() {
                    let reason = "the session ended or the account's role changed: log in again";
                    queue.push(Queued::Close(CloseFrame { code: 1008, reason: reason.into() }));
                    break Ok(());
                }
                if queue.stalled() {
                    tracing::debug!(user = viewer.user, queued = queue.len(), "closing a socket that stopped reading");
                    let reason = format!("closed: nothing was read for {} s", STALLED_SOCKET.as_secs());
                    queue.push(Queued::Close(CloseFrame { code: 1008, reason: reason.into() }));
                    break Ok(());
                }
                let beat = ServerMessage::Heartbeat(clock.heartbeat(seq));
                queue.push(Queued::State {
                    key: StateKey::Heartbeat,
                    bytes: beat.to_json().into(),
                    binary: false,
                });
                seq += 1;
            }
            incoming = stream.next() => match incoming {
                None | Some(Ok(Message::Close(_))) => break Ok(()),
                // Too large a message: say so in the close frame (1009) rather than just drop.
                Some(Err(error)) if error.to_string().contains("Space limit exceeded") => {
                    let reason = format!("message too big: the limit is {MAX_WS_MESSAGE_BYTES} bytes");
                    queue.push(Queued::Close(CloseFrame { code: 1009, reason: reason.into() }));
                    break Ok(());
                }
                Some(Err(error)) => break Err(error),
                Some(Ok(Message::Text(text))) => match ClientMessage::from_json(&text) {
                    Ok(ClientMessage::Subscribe { cells, depth }) => {
                                // A subscription is a set: a cell named twice is one forwarder.
                                let cells: std::collections::BTreeSet<u8> = cells.into_iter().collect();
                                let cells: Vec<u8> = cells.into_iter().collect();
                        match check_subscription(&fleet, &cells, &depth) {
                            Ok(()) => {
                                forwarders.drain(..).for_each(|f| f.abort());
                                for &cell in &cells {
                                    if let Some(task) = forward(&fleet, cell, depth.contains(&cell), queue.clone()) {
                                        forwarders.push(task);
                                    }
                                }
                            }
                            Err(message) => queue.push(Queued::Text(ServerMessage::Error { message }.to_json().into())),
                        }
                    }
                    Err(error) => {
                        let message = format!("bad message: {error}");
                        queue.push(Queued::Text(ServerMessage::Error { message }.to_json().into()));
                    }
                },
                Some(Ok(Message::Binary(_))) => {
                    let message = "binary messages are not accepted from browsers".to_owned();
                    queue.push(Queued::Text(ServerMessage::Error { message }.to_json().into()));
                }
                // Pings are answered by axum.
                Some(Ok(_)) => {}
            },
            _ = async { let _closing = shutdown.wait_for(|closing| *closing).await; } => {
                queue.push(Queued::Close(CloseFrame { code: 1001, reason: "server shutting down".into() }));
                break Ok(());
            }
        }
    };
    forwarders.drain(..).for_each(|f| f.abort());
    let dropped = queue.dropped.load(Ordering::Relaxed);
    if dropped > 0 {
        tracing::debug!(
            user = viewer.user,
            dropped,
            "socket closed; frames dropped while it was behind"
        );
    }
    // Give a queued close frame a moment to go out, then stop the writer.
    if tokio::time::timeout(Duration::from_secs(1), async {
        while !queue.is_empty() && !writer.is_finished() {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    })
    .await
    .is_err()
    {
        tracing::debug!("socket writer did not drain in 1 s");
    }
    writer.abort();
    result
}

/// Upgrades and runs a socket for a logged-in viewer.
pub async fn run(
    socket: WebSocket,
    viewer: Viewer,
    fleet: Arc<Fleet>,
    clock: ServerClock,
    shutdown: watch::Receiver<bool>,
    still_valid: impl Fn() -> bool + Send,
) {
    let (sink, stream) = socket.split();
    if let Err(error) = live_socket(sink, stream, viewer, fleet, clock, shutdown, still_valid).await
    {
        tracing::debug!(%error, "websocket closed with an error");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use app::wire::{Role, WIRE_VERSION};
    use futures_channel::mpsc;
    fn empty_fleet() -> Arc<Fleet> {
        let dir = std::env::temp_dir().join(format!("scoopnet-ws-{}", std::process::id()));
        let config = scoopnet_world::SimConfig::default();
        Arc::new(Fleet {
            cells: Vec::new(),
            shared: scoopnet_cells::Shared {
                models: Arc::new(scoopnet_planner::ModelRegistry::without_nets(&config, 1)),
                runs: Arc::new(scoopnet_cells::RunBook::open(&dir).unwrap()),
                disk: scoopnet_cells::RecordingsDisk::new(
                    dir.join("recordings"),
                    Default::default(),
                ),
                goals_dir: None,
            },
        })
    }

    fn viewer() -> Viewer {
        Viewer {
            user: "ada".into(),
            role: Role::Viewer,
        }
    }

    type Incoming = mpsc::UnboundedSender<Result<Message, axum::Error>>;

    /// A socket over channels: its task, what the browser sends, and the shutdown switch.
    fn spawn_socket<Si>(
        sink: Si,
        clock: ServerClock,
    ) -> (
        tokio::task::JoinHandle<Result<(), axum::Error>>,
        Incoming,
        watch::Sender<bool>,
    )
    where
        Si: Sink<Message, Error = axum::Error> + Unpin + Send + 'static,
    {
        let (stream_tx, stream_rx) = mpsc::unbounded::<Result<Message, axum::Error>>();
        let (shutdown_tx, shutdown_rx) = watch::channel(false);
        let task = tokio::spawn(live_socket(
            sink,
            stream_rx,
            viewer(),
            empty_fleet(),
            clock,
            shutdown_rx,
            || true,
        ));
        (task, stream_tx, shutdown_tx)
    }

    async fn next_text(rx: &mut mpsc::UnboundedReceiver<Message>) -> ServerMessage {
        match rx.next().await {
            Some(Message::Text(text)) => ServerMessage::from_json(&text).unwrap(),
            other => panic!("expected a text message, got {other:?}"),
        }
    }

    #[tokio::test(start_paused = true)]
    async fn socket_says_hello_sends_numbered_heartbeats_then_closes_on_shutdown() {
        let (sink_tx, mut sink_rx) = mpsc::unbounded::<Message>();
        let clock = ServerClock::start();
        let (task, _incoming, shutdown_tx) =
            spawn_socket(sink_tx.sink_map_err(axum::Error::new), clock);

        let ServerMessage::Hello(hello) = next_text(&mut sink_rx).await else {
            panic!("no hello first")
        };
        assert_eq!((hello.user.as_str(), hello.role), ("ada", Role::Viewer));
        for expected_seq in 0..3 {
            let ServerMessage::Heartbeat(beat) = next_text(&mut sink_rx).await else {
                panic!("no heartbeat")
            };
            assert_eq!(beat.seq, expected_seq);
            assert_eq!(beat.boot_id, clock.boot_id);
            assert_eq!(beat.wire_version, WIRE_VERSION);
        }
        shutdown_tx.send_replace(true);
        let close = loop {
            match sink_rx.next().await {
                Some(Message::Close(Some(frame))) => break frame,
                Some(_) => continue,
                None => panic!("no close"),
            }
        };
        assert_eq!(close.code, 1001);
        task.await.unwrap().unwrap();
    }

    #[tokio::test(start_paused = true)]
    async fn bad_messages_get_an_error_and_the_socket_stays_open() {
        let (sink_tx, mut sink_rx) = mpsc::unbounded::<Message>();
        let (task, stream_tx, _shutdown_tx) =
            spawn_socket(sink_tx.sink_map_err(axum::Error::new), ServerClock::start());
        let _hello = next_text(&mut sink_rx).await;
        stream_tx
            .unbounded_send(Ok(Message::Text(
                "{\"type\":\"subscribe\",\"cells\":[9]}".into(),
            )))
            .unwrap();
        stream_tx
            .unbounded_send(Ok(Message::Text("not json".into())))
            .unwrap();
        let mut errors = Vec::new();
        while errors.len() < 2 {
            if let ServerMessage::Error { message } = next_text(&mut sink_rx).await {
                errors.push(message);
            }
        }
        assert!(errors[0].contains("no cell 9"), "{}", errors[0]);
        assert!(errors[1].starts_with("bad message"), "{}", errors[1]);
        stream_tx.unbounded_send(Ok(Message::Close(None))).unwrap();
        task.await.unwrap().unwrap();
    }

    fn state(key: StateKey, text: &'static [u8]) -> Queued {
        Queued::State {
            key,
            bytes: Bytes::from_static(text),
            binary: false,
        }
    }

    #[test]
    fn a_full_queue_drops_its_oldest_frame_but_keeps_state() {
        let queue = ClientQueue::default();
        queue.push(state(StateKey::Cell(1), b"state"));
        for k in 0..CLIENT_QUEUE_MESSAGES as u8 + 5 {
            queue.push(Queued::Frame(Bytes::from(vec![k])));
        }
        assert_eq!(queue.len(), CLIENT_QUEUE_MESSAGES);
        assert_eq!(queue.dropped.load(Ordering::Relaxed), 6);
        let items = queue.items.lock().unwrap();
        assert!(matches!(&items.queue[0], Queued::State { bytes, .. } if &bytes[..] == b"state"));
        // The oldest frames went: the first left is frame 6, the last the newest.
        assert!(matches!(&items.queue[1], Queued::Frame(f) if f[0] == 6));
        assert!(
            matches!(items.queue.back(), Some(Queued::Frame(f)) if f[0] == CLIENT_QUEUE_MESSAGES as u8 + 4)
        );
    }

    /// Regression: a socket that never read held 46 heartbeats and ~600 cell messages though
    /// the cap was 32.
    #[test]
    fn states_replace_their_older_copy_and_every_kind_is_bounded() {
        let queue = ClientQueue::default();
        for _ in 0..1000 {
            queue.push(state(StateKey::Heartbeat, b"beat"));
            queue.push(state(StateKey::Cell(1), b"one"));
            queue.push(state(StateKey::Cell(2), b"two"));
            queue.push(Queued::Text(Bytes::from_static(b"error")));
        }
        assert_eq!(queue.len(), CLIENT_QUEUE_MESSAGES);
        let items = queue.items.lock().unwrap();
        let states = items
            .queue
            .iter()
            .filter(|i| matches!(i, Queued::State { .. }))
            .count();
        assert_eq!(states, 3, "one per key");
        drop(items);
        // Bytes: a few large frames never exceed the byte bound.
        let queue = ClientQueue::default();
        for _ in 0..10 {
            queue.push(Queued::Frame(Bytes::from(vec![
                0u8;
                CLIENT_QUEUE_BYTES / 3
            ])));
        }
        assert!(queue.bytes() <= CLIENT_QUEUE_BYTES, "{}", queue.bytes());
        assert!(queue.len() >= 2);
    }

    /// A client that stops reading is closed once nothing moves for [`STALLED_SOCKET`]; its
    /// queue stays bounded meanwhile.
    #[tokio::test(start_paused = true)]
    async fn a_socket_that_never_reads_is_closed_after_it_stalls() {
        // A zero-capacity channel nobody reads: the writer blocks on its second message.
        let (sink_tx, _never_read) = mpsc::channel::<Message>(0);
        let (task, _incoming, _shutdown_tx) =
            spawn_socket(sink_tx.sink_map_err(axum::Error::new), ServerClock::start());
        let ended = tokio::time::timeout(STALLED_SOCKET * 3, task).await;
        assert!(ended.is_ok(), "the stalled socket was not closed");
        assert!(ended.unwrap().unwrap().is_ok());
    }
}
