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

enum Queued {
    /// A grid frame: may be dropped.
    Frame(Bytes),
    /// JSON: kept.
    Text(Bytes),
    Close(CloseFrame),
}

/// A bounded per-client queue that drops the oldest frames when full.
#[derive(Default)]
pub struct ClientQueue {
    items: Mutex<VecDeque<Queued>>,
    ready: Notify,
    /// Grid frames dropped because the client was behind.
    pub dropped: AtomicU64,
}

impl ClientQueue {
    fn push(&self, item: Queued) {
        let mut items = self.items.lock().expect("client queue");
        if items.len() >= CLIENT_QUEUE_MESSAGES {
            if let Some(k) = items.iter().position(|i| matches!(i, Queued::Frame(_))) {
                items.remove(k);
                self.dropped.fetch_add(1, Ordering::Relaxed);
            } else if matches!(item, Queued::Frame(_)) {
                self.dropped.fetch_add(1, Ordering::Relaxed);
                return;
            }
        }
        items.push_back(item);
        drop(items);
        self.ready.notify_one();
    }

    async fn pop(&self) -> Queued {
        loop {
            if let Some(item) = self.items.lock().expect("client queue").pop_front() {
                return item;
            }
            self.ready.notified().await;
        }
    }

    pub fn len(&self) -> usize {
        self.items.lock().expect("client queue").len()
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
            queue.push(Queued::Text(current.json.clone()));
            if goal_seq != Some(current.goal_seq) {
                goal_seq = Some(current.goal_seq);
                if let Some(goal) = &current.goal {
                    queue.push(Queued::Frame(goal.clone()));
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
) -> Result<(), axum::Error>
where
    Si: Sink<Message, Error = axum::Error> + Unpin + Send + 'static,
    St: Stream<Item = Result<Message, axum::Error>> + Unpin,
{
    let queue = Arc::new(ClientQueue::default());
    let writer_queue = queue.clone();
    let writer = tokio::spawn(async move {
        loop {
            let message = match writer_queue.pop().await {
                Queued::Frame(bytes) => Message::Binary(bytes),
                Queued::Text(bytes) => {
                    Message::Text(String::from_utf8(bytes.to_vec()).unwrap_or_default().into())
                }
                Queued::Close(frame) => {
                    let _ = sink.send(Message::Close(Some(frame))).await;
                    return Ok::<(), axum::Error>(());
                }
            };
            sink.send(message).await?;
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
                let beat = ServerMessage::Heartbeat(clock.heartbeat(seq));
                queue.push(Queued::Text(beat.to_json().into()));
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
) {
    let (sink, stream) = socket.split();
    if let Err(error) = live_socket(sink, stream, viewer, fleet, clock, shutdown).await {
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
            },
        })
    }

    fn viewer() -> Viewer {
        Viewer {
            user: "ada".into(),
            role: Role::Viewer,
        }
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
        let (_stream_tx, stream_rx) = mpsc::unbounded::<Result<Message, axum::Error>>();
        let (shutdown_tx, shutdown_rx) = watch::channel(false);
        let clock = ServerClock::start();
        let sink = sink_tx.sink_map_err(axum::Error::new);
        let task = tokio::spawn(live_socket(
            sink,
            stream_rx,
            viewer(),
            empty_fleet(),
            clock,
            shutdown_rx,
        ));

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
        let (stream_tx, stream_rx) = mpsc::unbounded::<Result<Message, axum::Error>>();
        let (_shutdown_tx, shutdown_rx) = watch::channel(false);
        let sink = sink_tx.sink_map_err(axum::Error::new);
        let task = tokio::spawn(live_socket(
            sink,
            stream_rx,
            viewer(),
            empty_fleet(),
            ServerClock::start(),
            shutdown_rx,
        ));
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

    #[test]
    fn a_full_queue_drops_its_oldest_frame_but_keeps_text() {
        let queue = ClientQueue::default();
        queue.push(Queued::Text(Bytes::from_static(b"state")));
        for k in 0..CLIENT_QUEUE_MESSAGES as u8 + 5 {
            queue.push(Queued::Frame(Bytes::from(vec![k])));
        }
        assert_eq!(queue.len(), CLIENT_QUEUE_MESSAGES);
        assert_eq!(queue.dropped.load(Ordering::Relaxed), 6);
        let items = queue.items.lock().unwrap();
        assert!(matches!(&items[0], Queued::Text(t) if &t[..] == b"state"));
        // The oldest frames went: the first left is frame 6, the last the newest.
        assert!(matches!(&items[1], Queued::Frame(f) if f[0] == 6));
        assert!(
            matches!(items.back(), Some(Queued::Frame(f)) if f[0] == CLIENT_QUEUE_MESSAGES as u8 + 4)
        );
    }
}
