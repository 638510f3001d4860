//! The cell agent: one cell, its perception and its recordings, on the machine its camera is
//! on, joined to the server over Zenoh (`scoopnet cell`).
//!
//! One thread does everything, in the cell's order: between camera frames it answers the
//! requests waiting on its queryable (a bounded queue: a flood is refused, not buffered), then
//! takes a frame, publishes it (live messages are dropped on a slow link, never queued) and
//! keeps its recording going. State estimates, events and status are published reliably.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use scoopnet_cells::{CellLink, LocalLink};
use scoopnet_recording::messages::{encode_depth, encode_grid};
use scoopnet_recording::{CellEvent, EventKind};
use scoopnet_world::{CellId, DepthFrame, Goal, HeightMap};
use zenoh::Wait as _;
use zenoh::handlers::FifoChannel;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;

use crate::files::FileServer;
use crate::protocol::{AgentInfo, AgentStatus, Keys, Reply, Request, tag};
use crate::sign::Verifier;
use crate::{LinkError, ZenohOptions};

/// How an agent runs.
#[derive(Debug, Clone)]
pub struct AgentOptions {
    pub cell: CellId,
    /// What the cell is, for the server's UI (`simulator (seed 7)`).
    pub source: String,
    pub zenoh: ZenohOptions,
    /// Camera frames per second. Default 30.
    pub fps: f64,
    /// The live depth preview is subsampled to at most this width. Default 160.
    pub depth_preview_width: usize,
    /// Requests waiting beyond this many are refused by Zenoh's queue. Default 16.
    pub request_queue: usize,
    /// The status is republished at least this often. Default 1 s.
    pub status_every: Duration,
}

impl AgentOptions {
    pub fn new(cell: CellId, source: String, zenoh: ZenohOptions) -> Self {
        Self {
            cell,
            source,
            zenoh,
            fps: 30.0,
            depth_preview_width: 160,
            request_queue: 16,
            status_every: Duration::from_secs(1),
        }
    }
}

pub use crate::protocol::SERVER_ALIVE;

/// Runs the agent until `stop` is set: `link` is the cell with its perception and recorder.
/// Returns after finishing the recording.
pub fn run(
    mut link: LocalLink,
    options: &AgentOptions,
    stop: &AtomicBool,
) -> Result<(), LinkError> {
    let (Some(user), Some(password)) = (&options.zenoh.user, &options.zenoh.password) else {
        return Err(LinkError::Config(
            "a cell agent needs a user and a password: they sign in to the server, and the \
             server's requests are checked against them"
                .into(),
        ));
    };
    let verifier = Arc::new(Mutex::new(Verifier::new(user, password)?));
    let nonce = verifier.lock().expect("verifier").nonce();
    let session = options.zenoh.open()?;
    let keys = Keys::new(options.cell);
    let _alive = session
        .liveliness()
        .declare_token(keys.alive_of(nonce))
        .wait()?;
    let live = |key: String| {
        session
            .declare_publisher(key)
            .congestion_control(CongestionControl::Drop)
            .express(true)
            .wait()
    };
    let reliable = |key: String| {
        session
            .declare_publisher(key)
            .congestion_control(CongestionControl::Block)
            .wait()
    };
    let live_heightmap = live(keys.live_heightmap())?;
    let live_depth = live(keys.live_depth())?;
    let state_pub = reliable(keys.state())?;
    let status_pub = reliable(keys.status())?;
    let events_pub = reliable(keys.events())?;
    let rpc = session
        .declare_queryable(keys.rpc())
        .with(FifoChannel::new(options.request_queue.max(1)))
        .wait()?;
    // Finished recordings, for the server to copy: on a thread of their own.
    let _files = FileServer::start(&session, &keys, link.disk().clone(), verifier.clone())?;
    let server = session
        .liveliness()
        .declare_subscriber(SERVER_ALIVE)
        .history(true)
        .with(FifoChannel::new(16))
        .wait()?;
    tracing::info!(cell = %options.cell, zenoh = %session.zid(), connect = ?options.zenoh.connect, "cell agent up");

    let mut agent = Agent {
        cell: options.cell,
        source: options.source.clone(),
        goal: None,
        status: AgentStatus::default(),
        server_seen: false,
    };
    let period = Duration::from_secs_f64(1.0 / options.fps.clamp(0.1, 240.0));
    let mut next_frame = Instant::now();
    let mut status_sent = Instant::now() - options.status_every;
    let mut published_status = None;
    let started = Instant::now();
    let mut warned_alone = false;
    while !stop.load(Ordering::Relaxed) {
        // The server's presence, for the recording and the log.
        while let Ok(Some(sample)) = server.try_recv() {
            let back = sample.kind() == SampleKind::Put;
            if back != agent.server_seen {
                agent.server_seen = back;
                let (kind, message) = if back {
                    (EventKind::ServerBack, "the server is connected")
                } else {
                    (EventKind::ServerLost, "the server is gone")
                };
                tracing::info!(cell = %options.cell, "{message}");
                let _ = link.event(kind, None, message.to_owned());
            }
        }
        if !agent.server_seen && !warned_alone && started.elapsed() > Duration::from_secs(5) {
            warned_alone = true;
            tracing::warn!(cell = %options.cell, connect = ?options.zenoh.connect, "no server after 5 s: is it running, and are this agent's user and password in its dictionary?");
        }
        // Requests first, in their order; each is answered before the next frame.
        while let Ok(Some(query)) = rpc.try_recv() {
            let reply = match query.payload().map(|p| p.to_bytes()) {
                Some(bytes) => match serde_json::from_slice::<Request>(&bytes) {
                    // `info` changes nothing: it is how the server learns what to sign with.
                    Ok(Request::Info) => {
                        let mut reply =
                            agent.handle(&mut link, Request::Info, &state_pub, &events_pub);
                        if let Reply::Info(info) = &mut reply {
                            let verifier = verifier.lock().expect("verifier");
                            info.user.clone_from(user);
                            info.nonce = verifier.nonce();
                            info.last_rpc = verifier.last(&keys.rpc());
                            info.last_files = verifier.last(&keys.files());
                        }
                        reply
                    }
                    Ok(request) => {
                        let attachment = query.attachment().map(|a| a.to_bytes());
                        let checked = verifier.lock().expect("verifier").verify(
                            &keys.rpc(),
                            &bytes,
                            attachment.as_deref(),
                        );
                        match checked {
                            Ok(()) => agent.handle(&mut link, request, &state_pub, &events_pub),
                            Err(message) => {
                                tracing::warn!(cell = %options.cell, "{message}");
                                Reply::Failed { message }
                            }
                        }
                    }
                    Err(e) => Reply::Failed {
                        message: format!("a malformed request: {e}"),
                    },
                },
                None => Reply::Failed {
                    message: "a request without a payload".into(),
                },
            };
            let bytes = serde_json::to_vec(&reply).expect("replies serialise");
            if let Err(e) = query
                .reply(query.key_expr().clone(), bytes)
                .attachment(tag(nonce, &[]))
                .wait()
            {
                tracing::warn!(cell = %options.cell, "answering a request: {e}");
            }
        }
        // A frame when one is due.
        let now = Instant::now();
        if now >= next_frame {
            match link.live_frame(options.depth_preview_width) {
                Ok(Some(capture)) => {
                    let t_ns = unix_ns();
                    let attachment = tag(nonce, &(t_ns / 1000).to_le_bytes());
                    let grid = encode_grid(options.cell, &capture.height_map, t_ns);
                    let depth = DepthFrame {
                        timestamp_ns: t_ns,
                        width_px: capture.depth.width as u32,
                        height_px: capture.depth.height as u32,
                        depth_mm: capture.depth.mm,
                    };
                    let image = encode_depth(options.cell, &depth, t_ns);
                    let _ = live_heightmap
                        .put(grid)
                        .attachment(attachment.clone())
                        .wait();
                    let _ = live_depth.put(image).attachment(attachment).wait();
                    agent.status.frames += 1;
                }
                Ok(None) => {}
                Err(e) => {
                    // The camera failed: say so where the server sees it, and stop.
                    let message = format!("the cell failed: {e}");
                    let _ = events_pub
                        .put(
                            serde_json::to_vec(&agent.event(EventKind::Error, &message))
                                .expect("events serialise"),
                        )
                        .wait();
                    link.finish(Some(&message));
                    return Err(LinkError::Config(message));
                }
            }
            next_frame += period;
            if next_frame < now {
                next_frame = now + period;
            }
            agent.status.recording = link.maintain_recording(agent.goal.as_ref());
            if published_status.as_ref() != Some(&agent.status)
                || status_sent.elapsed() >= options.status_every
            {
                let bytes = serde_json::to_vec(&agent.status).expect("status serialises");
                let _ = status_pub.put(bytes).attachment(tag(nonce, &[])).wait();
                published_status = Some(agent.status.clone());
                status_sent = Instant::now();
            }
        }
        // Wait for the next frame or the next request, whichever comes first.
        let wait = next_frame.saturating_duration_since(Instant::now());
        if !wait.is_zero() {
            std::thread::sleep(wait.min(Duration::from_millis(5)));
        }
    }
    tracing::info!(cell = %options.cell, "cell agent stopping");
    link.finish(None);
    Ok(())
}

/// What the agent keeps besides its link.
struct Agent {
    cell: CellId,
    source: String,
    /// The goal each new recording starts with.
    goal: Option<Goal>,
    status: AgentStatus,
    server_seen: bool,
}

impl Agent {
    fn event(&self, kind: EventKind, message: &str) -> CellEvent {
        CellEvent {
            kind,
            episode: 0,
            by: None,
            message: message.to_owned(),
        }
    }

    fn handle(
        &mut self,
        link: &mut LocalLink,
        request: Request,
        state_pub: &zenoh::pubsub::Publisher<'_>,
        events_pub: &zenoh::pubsub::Publisher<'_>,
    ) -> Reply {
        let failed = |e: &dyn std::fmt::Display| Reply::Failed {
            message: e.to_string(),
        };
        let publish_state = |map: &HeightMap| {
            let _ = state_pub.put(encode_grid(self.cell, map, unix_ns())).wait();
        };
        match request {
            Request::Info => Reply::Info(Box::new(AgentInfo {
                cell: self.cell,
                // Filled in by the caller, which holds the verifier.
                user: String::new(),
                nonce: 0,
                last_rpc: 0,
                last_files: 0,
                source: self.source.clone(),
                tray: link.tray_config(),
                calibration: link.calibration(),
                status: self.status.clone(),
            })),
            Request::Observe => match link.observe() {
                Ok(height_map) => {
                    publish_state(&height_map);
                    Reply::State { height_map }
                }
                Err(e) => failed(&e),
            },
            Request::SetGoal { goal, by } => match link.set_goal(&goal, by) {
                Ok(()) => {
                    self.goal = Some(goal);
                    Reply::Done
                }
                Err(e) => failed(&e),
            },
            Request::Event { kind, by, message } => {
                let event = CellEvent {
                    kind,
                    episode: 0,
                    by: by.clone(),
                    message: message.clone(),
                };
                let _ = events_pub
                    .put(serde_json::to_vec(&event).expect("events serialise"))
                    .wait();
                match link.event(kind, by, message) {
                    Ok(()) => Reply::Done,
                    Err(e) => failed(&e),
                }
            }
            Request::Act {
                id,
                action,
                model,
                error_before_mm,
                predicted_error_mm,
                predictions,
            } => {
                if self.status.last_action_id.is_some_and(|last| id <= last) {
                    return Reply::Failed {
                        message: format!(
                            "action {id} refused: this agent has carried out action {} already \
                             (ids only grow, so that no action is carried out twice)",
                            self.status.last_action_id.unwrap_or_default()
                        ),
                    };
                }
                if self.status.recording.stopped.is_some() {
                    return Reply::Failed {
                        message: format!(
                            "not recording, so not acting: {}",
                            self.status.recording.stopped.clone().unwrap_or_default()
                        ),
                    };
                }
                self.status.last_action_id = Some(id);
                let named: Vec<(&str, &HeightMap)> =
                    predictions.iter().map(|(n, m)| (n.as_str(), m)).collect();
                match link.act(&action, &model, error_before_mm, predicted_error_mm, &named) {
                    Ok(height_map) => {
                        self.status.actions += 1;
                        publish_state(&height_map);
                        Reply::State { height_map }
                    }
                    Err(e) => failed(&e),
                }
            }
            Request::Reset => {
                if let Err(e) = link.cell_mut().reset_episode() {
                    return failed(&e);
                }
                match link.observe() {
                    Ok(height_map) => {
                        publish_state(&height_map);
                        Reply::State { height_map }
                    }
                    Err(e) => failed(&e),
                }
            }
            Request::StopRecording { reason } => {
                link.stop_recording(reason);
                self.status.recording = link.maintain_recording(self.goal.as_ref());
                Reply::Done
            }
        }
    }
}

fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

#[cfg(test)]
mod tests {
    use scoopnet_world::{ActionBounds, SimConfig, SimRng};

    use super::*;

    #[test]
    fn an_action_id_is_carried_out_once_and_only_while_recording() {
        let dir = std::env::temp_dir().join(format!("scoopnet-agent-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let config = SimConfig::default();
        let bounds = ActionBounds::for_config(&config);
        let mut link = crate::loopback::simulated_link(&dir, 1);
        // A session of its own, on no endpoint: nothing leaves this process.
        let session = ZenohOptions::default().open().unwrap();
        let state = session.declare_publisher("test/state").wait().unwrap();
        let events = session.declare_publisher("test/events").wait().unwrap();
        let mut agent = Agent {
            cell: CellId(1),
            source: "test".into(),
            goal: None,
            status: AgentStatus::default(),
            server_seen: true,
        };
        let mut rng = SimRng::seed_from_u64(3);
        let act = |id: u64, rng: &mut SimRng| Request::Act {
            id,
            action: bounds.sample(rng),
            model: "heuristic".into(),
            error_before_mm: None,
            predicted_error_mm: None,
            predictions: Vec::new(),
        };
        let refused = |reply: Reply| match reply {
            Reply::Failed { message } => message,
            other => panic!("expected a refusal, got {other:?}"),
        };
        // Not recording yet: refused, and the id is not used up.
        agent.status.recording.stopped = Some("the disk is full".into());
        let message = refused(agent.handle(&mut link, act(1, &mut rng), &state, &events));
        assert!(message.contains("not recording"), "{message}");
        agent.status.recording = link.maintain_recording(None);
        assert!(agent.status.recording.file.is_some());
        assert!(matches!(
            agent.handle(&mut link, act(1, &mut rng), &state, &events),
            Reply::State { .. }
        ));
        for id in [1, 0] {
            let message = refused(agent.handle(&mut link, act(id, &mut rng), &state, &events));
            assert!(message.contains("refused"), "{message}");
        }
        assert!(matches!(
            agent.handle(&mut link, act(5, &mut rng), &state, &events),
            Reply::State { .. }
        ));
        assert_eq!(
            (agent.status.actions, agent.status.last_action_id),
            (2, Some(5))
        );
        link.finish(None);
        let recording = agent.status.recording.file.clone().unwrap();
        let summary = scoopnet_recording::inspect(&recording).unwrap();
        assert!(summary.complete);
        assert_eq!(summary.episodes.iter().map(|e| e.actions).sum::<u32>(), 2);
        drop(session);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
