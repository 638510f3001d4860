//! The server's side: [`RemoteCells`], the server's one Zenoh session, and [`RemoteLink`], a
//! cell agent behind [`CellLink`].
//!
//! Faults are states, not hangs: the agent's liveliness token (gone at once when its process
//! dies, within the lease when its link goes silent) and the age of its last live frame say
//! whether it is there; every request has a deadline and gives up as soon as the token goes.
//! An action whose answer never came is reported as failed with what is known and is never
//! sent again (the agent also refuses an action id it has seen).

use std::sync::Arc;
use std::time::{Duration, Instant};

use scoopnet_cells::runtime::{CellSource, DepthPreview};
use scoopnet_cells::{CellLink, CellSessionError, LiveCapture, RecordingState, RecordingsDisk};
use scoopnet_recording::EventKind;
use scoopnet_recording::messages::{decode_depth, decode_grid};
use scoopnet_world::{CellId, Goal, HeightMap, ScoopDump, SimConfig, TrayConfig};
use zenoh::Wait as _;
use zenoh::handlers::{FifoChannel, FifoChannelHandler, RingChannel, RingChannelHandler};
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::sample::{Sample, SampleKind};

use crate::agent::SERVER_ALIVE;
use crate::ask::{self, Next, Strangers};
use crate::files::RecordingsCopier;
use crate::protocol::{
    AgentInfo, AgentStatus, Keys, Reply, Request, check_depth, check_height_map, tag_nonce,
    tag_rest,
};
use crate::sign::{Credentials, Signer, read_dictionary};
use crate::{LinkError, ZenohOptions};

/// No live frame for this long: the agent is `disconnected` even if its token stays.
const FRAME_SILENCE: Duration = Duration::from_secs(1);

/// How long a request other than an action may take.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(10);

/// How long an action may take (a real arm's scoop & dump takes tens of seconds).
const ACTION_TIMEOUT: Duration = Duration::from_secs(120);

/// After a bad message, the agent is not taken back for this long: the reason stays on the
/// cell, and an agent sending garbage at the camera's rate costs one `info` a while, not
/// thirty a second.
const REFUSAL_BACKOFF: Duration = Duration::from_secs(5);

/// How long [`CellLink::live_frame`] waits for a frame before it says there is none yet.
const FRAME_WAIT: Duration = Duration::from_millis(20);

/// The server's Zenoh session, shared by its remote cells.
pub struct RemoteCells {
    session: zenoh::Session,
    /// The dictionary's passwords, which sign the requests to each agent.
    credentials: Arc<Credentials>,
    _alive: LivelinessToken,
    copier: std::sync::Mutex<Option<RecordingsCopier>>,
    /// Which cells each agent user may serve ([`crate::may_serve`]).
    agent_cells: Arc<std::collections::BTreeMap<String, Vec<u8>>>,
}

impl std::fmt::Debug for RemoteCells {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RemoteCells")
            .field("zid", &self.session.zid())
            .finish()
    }
}

impl RemoteCells {
    /// Opens the session (listening where `options` says) and declares the server's token.
    pub fn open(options: &ZenohOptions) -> Result<Arc<Self>, LinkError> {
        let credentials = match &options.dictionary_file {
            Some(path) => read_dictionary(path)?,
            None => Credentials::new(),
        };
        let session = options.open()?;
        let alive = session.liveliness().declare_token(SERVER_ALIVE).wait()?;
        tracing::info!(zenoh = %session.zid(), listen = ?options.listen, "waiting for cell agents");
        Ok(Arc::new(Self {
            session,
            credentials: Arc::new(credentials),
            _alive: alive,
            copier: std::sync::Mutex::new(None),
            agent_cells: Arc::new(options.agent_cells.clone()),
        }))
    }

    /// Copies the finished recordings of `cells`' agents into `disk`'s folder every `every`
    /// (see [`crate::files`]), until these remote cells are dropped.
    pub fn copy_recordings(&self, cells: Vec<CellId>, disk: &Arc<RecordingsDisk>, every: Duration) {
        let copier = RecordingsCopier::start(
            self.session.clone(),
            self.credentials.clone(),
            self.agent_cells.clone(),
            cells,
            disk,
            every,
        );
        *self.copier.lock().expect("copier") = Some(copier);
    }

    /// Cell `cell` as the runtime's source: an agent expected with this tray.
    pub fn source(self: &Arc<Self>, cell: CellId, config: SimConfig) -> CellSource {
        let cells = self.clone();
        let tray = config.tray.clone();
        CellSource::Remote {
            label: format!("cell agent over zenoh ({})", Keys::new(cell).rpc()),
            config: Box::new(config),
            open: Arc::new(move || {
                RemoteLink::open(
                    &cells.session,
                    cells.credentials.clone(),
                    cell,
                    tray.clone(),
                )
                .map(|link| link.serving_only(cells.agent_cells.clone()))
                .map(|link| Box::new(link) as Box<dyn CellLink>)
                .map_err(|e| e.to_string())
            }),
        }
    }
}

/// A cell agent, as the cell runtime drives it.
pub struct RemoteLink {
    session: zenoh::Session,
    cell: CellId,
    keys: Keys,
    tray: TrayConfig,
    heightmaps: Subscriber<RingChannelHandler<Sample>>,
    depth: Subscriber<RingChannelHandler<Sample>>,
    status: Subscriber<RingChannelHandler<Sample>>,
    alive: Subscriber<FifoChannelHandler<Sample>>,
    /// The token is there and the agent answered `info` with the expected tray.
    connected: bool,
    /// Whether the token is there: the connected agent's, or (while none is) any agent's.
    token: bool,
    /// The agent processes whose tokens are there, by nonce (at most a few are remembered).
    tokens: std::collections::BTreeSet<u64>,
    /// Why the link is not usable, while it is not.
    down_reason: String,
    last_frame: Instant,
    last_depth: Option<DepthPreview>,
    last_status: AgentStatus,
    next_action: u64,
    credentials: Arc<Credentials>,
    /// Signs requests for the connected agent (from its `info`).
    signer: Option<Signer>,
    /// Which cells each agent user may serve ([`crate::may_serve`]).
    agent_cells: Arc<std::collections::BTreeMap<String, Vec<u8>>>,
    /// The nonce of the agent process this link keeps to, once connected.
    agent_nonce: Option<u64>,
    /// Other agent processes that answered for this cell, refused.
    strangers: Strangers,
    /// Not reconnected before this, after a bad message.
    refused_until: Option<Instant>,
}

impl RemoteLink {
    /// Subscribes to cell `cell`'s agent. The agent need not be up: the link starts
    /// disconnected and connects when the agent appears.
    pub fn open(
        session: &zenoh::Session,
        credentials: Arc<Credentials>,
        cell: CellId,
        tray: TrayConfig,
    ) -> Result<Self, LinkError> {
        let keys = Keys::new(cell);
        let ring = |key: String, n: usize| {
            session
                .declare_subscriber(key)
                .with(RingChannel::new(n))
                .wait()
        };
        Ok(Self {
            // Only the newest live frame is worth anything; a few slots, so that a second
            // agent's frames (set aside) cannot push this agent's out between two polls.
            heightmaps: ring(keys.live_heightmap(), 8)?,
            depth: ring(keys.live_depth(), 8)?,
            status: ring(keys.status(), 8)?,
            alive: session
                .liveliness()
                .declare_subscriber(keys.alive())
                .history(true)
                .with(FifoChannel::new(64))
                .wait()?,
            session: session.clone(),
            cell,
            keys,
            tray,
            connected: false,
            token: false,
            tokens: Default::default(),
            down_reason: "the cell's agent has not connected yet".into(),
            last_frame: Instant::now(),
            last_depth: None,
            last_status: AgentStatus::default(),
            next_action: 1,
            credentials,
            signer: None,
            agent_cells: Arc::default(),
            agent_nonce: None,
            strangers: Strangers::default(),
            refused_until: None,
        })
    }

    /// With `agent_cells` for who may serve which cell (default: user `cellN` serves N).
    pub fn serving_only(
        mut self,
        agent_cells: Arc<std::collections::BTreeMap<String, Vec<u8>>>,
    ) -> Self {
        self.agent_cells = agent_cells;
        self
    }

    /// How many other agent processes answered for this cell and were refused.
    pub fn second_agents(&self) -> usize {
        self.strangers.count()
    }

    /// Whether `attachment` comes from the agent this link keeps to; while connected, another
    /// agent's is noted and refused.
    fn sent_by_our_agent(&mut self, attachment: Option<&[u8]>, what: &str) -> bool {
        match (attachment.and_then(tag_nonce), self.agent_nonce) {
            (Some(nonce), Some(ours)) if nonce == ours => true,
            (Some(nonce), Some(_)) if self.connected => {
                self.strangers.note(self.cell, nonce, what);
                false
            }
            _ => false,
        }
    }

    /// A bad message from the agent: it is disconnected, with the reason shown on the cell.
    fn refuse(&mut self, what: &str, reason: &str) -> CellSessionError {
        let reason: String = reason.chars().take(300).collect();
        tracing::warn!(target: "audit", cell = %self.cell, what, reason, "bad message from a cell agent");
        self.down(&format!(
            "the agent sent a bad {what} ({reason}) and was disconnected"
        ));
        self.refused_until = Some(Instant::now() + REFUSAL_BACKOFF);
        self.disconnected()
    }

    /// Takes the liveliness changes; a token that came back is checked with `info` before
    /// the link is used again.
    fn poll_alive(&mut self) {
        while let Ok(Some(sample)) = self.alive.try_recv() {
            let Some(nonce) = Keys::nonce_of_alive(sample.key_expr().as_str()) else {
                continue;
            };
            if sample.kind() == SampleKind::Put {
                // Bounded: a peer cannot make the server remember many processes.
                if self.tokens.len() < 16 {
                    self.tokens.insert(nonce);
                }
            } else {
                self.tokens.remove(&nonce);
            }
        }
        // The connected agent's own token decides; another process's coming or going does not.
        self.token = match self.agent_nonce.filter(|_| self.connected) {
            Some(ours) => self.tokens.contains(&ours),
            None => !self.tokens.is_empty(),
        };
        if self.connected && !self.token {
            self.down("the cell's agent went away (its process stopped or its link dropped)");
        }
        let backing_off = self
            .refused_until
            .is_some_and(|until| Instant::now() < until);
        if self.token && !self.connected && !backing_off {
            match self.info() {
                Ok((_, info)) if info.tray != self.tray => {
                    self.down(
                        "the agent's tray differs from this server's configuration for the cell",
                    );
                }
                Ok((_, info)) if info.cell != self.cell => {
                    self.down(&format!("the agent says it is cell {}", info.cell));
                }
                Ok((_, info)) if absurd_counters(&info) => {
                    let _ = self.refuse(
                        "info",
                        &format!(
                            "counters beyond {MAX_COUNTER}: rpc {}, files {}, last action {:?}",
                            info.last_rpc, info.last_files, info.status.last_action_id
                        ),
                    );
                }
                Ok((_, info)) if !self.credentials.contains_key(&info.user) => {
                    self.down(&format!(
                        "the agent's user {:?} is not in the server's dictionary, so its \
                         requests cannot be signed",
                        info.user
                    ));
                }
                Ok((_, info)) if !crate::may_serve(&info.user, self.cell, &self.agent_cells) => {
                    let user = info.user.chars().take(64).collect::<String>();
                    tracing::warn!(target: "audit", cell = %self.cell, user, "an agent answered for a cell its user may not serve");
                    self.down(&format!(
                        "the agent's user {user:?} may not serve cell {} (user cell{} does, or \
                         list it in the server's link.agent_cells)",
                        self.cell, self.cell.0
                    ));
                }
                Ok((nonce, info)) => {
                    tracing::info!(cell = %self.cell, source = info.source, "cell agent connected");
                    self.agent_nonce = Some(nonce);
                    self.signer = Some(Signer::new(
                        &info.user,
                        &self.credentials[&info.user],
                        info.nonce,
                        info.last_rpc,
                    ));
                    self.next_action = info.status.last_action_id.map_or(1, |id| id + 1);
                    self.last_status = info.status;
                    self.connected = true;
                    self.last_frame = Instant::now();
                }
                Err(e) => self.down(&format!("the agent does not answer: {e}")),
            }
        }
    }

    fn down(&mut self, reason: &str) {
        if self.connected {
            tracing::warn!(cell = %self.cell, reason, "cell agent lost");
        }
        self.connected = false;
        reason.clone_into(&mut self.down_reason);
    }

    fn disconnected(&self) -> CellSessionError {
        CellSessionError::Disconnected(self.down_reason.clone())
    }

    /// Who answers for the cell. One agent: that one. Several (the same user's processes):
    /// the one this link kept to before, if it is among them; else none, until all but one
    /// stop.
    fn info(&mut self) -> Result<(u64, AgentInfo), String> {
        let payload = serde_json::to_vec(&Request::Info).map_err(|e| e.to_string())?;
        let asked = ask::ask(
            &self.session,
            &self.keys.rpc(),
            payload,
            None,
            REQUEST_TIMEOUT,
        )?;
        let mut infos = ask::infos(asked.all())?;
        let keep = match infos.len() {
            1 => 0,
            n => match infos
                .iter()
                .position(|(nonce, _)| Some(*nonce) == self.agent_nonce)
            {
                Some(k) => k,
                None => {
                    for (nonce, _) in &infos {
                        self.strangers.note(self.cell, *nonce, "info");
                    }
                    return Err(format!(
                        "{n} agents answer for cell {}: none is used until all but one stop",
                        self.cell.0
                    ));
                }
            },
        };
        let chosen = infos.swap_remove(keep);
        for (nonce, _) in &infos {
            self.strangers.note(self.cell, *nonce, "info");
        }
        Ok(chosen)
    }

    /// Sends `request` and waits for its answer until `timeout`, giving up as soon as the
    /// agent's token goes (when `watch`).
    fn ask(&mut self, request: &Request, timeout: Duration, watch: bool) -> Result<Reply, String> {
        let payload = serde_json::to_vec(request).map_err(|e| e.to_string())?;
        let key_expr = self.keys.rpc();
        // Everything but `info` is signed (see `crate::sign`).
        let attachment = match request {
            Request::Info => None,
            _ => Some(
                self.signer
                    .as_mut()
                    .ok_or("the agent has not said who it is yet")?
                    .sign(&key_expr, &payload),
            ),
        };
        let asked = ask::ask(&self.session, &key_expr, payload, attachment, timeout)?;
        let started = Instant::now();
        loop {
            match asked.next(Duration::from_millis(50)) {
                Next::Answer(answer) => {
                    // Another process on this cell's key: set aside (it cannot check a
                    // signature made for this agent's nonce, so it did nothing).
                    if answer.nonce != self.agent_nonce {
                        if let Some(nonce) = answer.nonce {
                            self.strangers.note(self.cell, nonce, "answer");
                        }
                        continue;
                    }
                    return match answer.payload {
                        Ok(bytes) => serde_json::from_slice(&bytes)
                            .map_err(|e| format!("a malformed answer: {e}")),
                        Err(e) => Err(format!("the agent failed: {}", String::from_utf8_lossy(&e))),
                    };
                }
                Next::Waiting => {
                    if watch {
                        self.poll_alive();
                        if !self.token {
                            return Err(self.down_reason.clone());
                        }
                    }
                }
                Next::Ended if started.elapsed() >= timeout => {
                    return Err(format!("no answer within {} s", timeout.as_secs()));
                }
                // The query ended without an answer from this agent.
                Next::Ended => {
                    return Err("no answer: the agent went away, or none serves this cell".into());
                }
            }
        }
    }

    /// A request on a connected link; a lost link is [`CellSessionError::Disconnected`].
    fn call(&mut self, request: &Request, timeout: Duration) -> Result<Reply, CellSessionError> {
        self.poll_alive();
        if !self.connected {
            return Err(self.disconnected());
        }
        match self.ask(request, timeout, true) {
            Ok(Reply::Failed { message }) => Err(CellSessionError::Remote(message)),
            Ok(reply) => Ok(reply),
            Err(reason) => {
                self.down(&reason);
                Err(self.disconnected())
            }
        }
    }

    fn state(&mut self, reply: Reply) -> Result<HeightMap, CellSessionError> {
        match reply {
            Reply::State { height_map } => match check_height_map(&height_map, &self.tray) {
                Ok(()) => Ok(height_map),
                Err(e) => Err(self.refuse("state estimate", &e)),
            },
            other => {
                let what = match other {
                    Reply::Info(_) => "info",
                    Reply::Done => "done",
                    Reply::Failed { .. } => "failure",
                    Reply::State { .. } => unreachable!("matched above"),
                };
                Err(self.refuse(
                    "answer",
                    &format!("a state estimate was asked for, it answered {what}"),
                ))
            }
        }
    }
}

/// The largest request counter or action id an agent may report: far beyond what a lifetime of
/// requests reaches, far below where adding to it overflows.
const MAX_COUNTER: u64 = 1 << 62;

/// Whether `info` reports counters no agent reaches (a peer trying to make the server's
/// counters overflow).
fn absurd_counters(info: &AgentInfo) -> bool {
    info.last_rpc > MAX_COUNTER
        || info.last_files > MAX_COUNTER
        || info
            .status
            .last_action_id
            .is_some_and(|id| id > MAX_COUNTER)
}

/// A sample's attachment.
fn attachment_of(sample: &Sample) -> Option<Vec<u8>> {
    sample.attachment().map(|a| a.to_bytes().into_owned())
}

/// The capture time an agent attaches to its live messages (µs since the Unix epoch).
fn captured_us(attachment: Option<&[u8]>) -> Option<u64> {
    Some(u64::from_le_bytes(tag_rest(attachment?).try_into().ok()?))
}

impl CellLink for RemoteLink {
    fn tray_config(&self) -> TrayConfig {
        self.tray.clone()
    }

    fn live_frame(
        &mut self,
        _preview_width: usize,
    ) -> Result<Option<LiveCapture>, CellSessionError> {
        self.poll_alive();
        if !self.connected {
            // Frames that arrived while the link was down are old.
            while let Ok(Some(_)) = self.heightmaps.try_recv() {}
            return Err(self.disconnected());
        }
        while let Ok(Some(sample)) = self.depth.try_recv() {
            if !self.sent_by_our_agent(attachment_of(&sample).as_deref(), "live depth image") {
                continue;
            }
            let frame = decode_depth(&sample.payload().to_bytes(), 0)
                .map_err(|e| e.to_string())
                .and_then(|frame| {
                    check_depth(frame.width_px, frame.height_px, frame.depth_mm.len())
                        .map(|()| frame)
                });
            match frame {
                Ok(frame) => {
                    self.last_depth = Some(DepthPreview {
                        width: frame.width_px as usize,
                        height: frame.height_px as usize,
                        mm: frame.depth_mm,
                    });
                }
                Err(e) => return Err(self.refuse("live depth image", &e)),
            }
        }
        // The newest frame of this agent among those waiting (another agent's are set aside),
        // waiting up to FRAME_WAIT for one.
        let until = Instant::now() + FRAME_WAIT;
        let mut newest = None;
        loop {
            let next = match newest {
                Some(_) => self.heightmaps.try_recv(),
                None => self
                    .heightmaps
                    .recv_timeout(until.saturating_duration_since(Instant::now())),
            };
            match next {
                Ok(Some(sample)) => {
                    if self.sent_by_our_agent(attachment_of(&sample).as_deref(), "live height-map")
                    {
                        newest = Some(sample);
                    }
                }
                Ok(None) | Err(_) => break,
            }
            if newest.is_none() && Instant::now() >= until {
                break;
            }
        }
        let Some(sample) = newest else {
            if self.last_frame.elapsed() >= FRAME_SILENCE {
                self.down(&format!(
                    "no live frame for {:.1} s",
                    self.last_frame.elapsed().as_secs_f64()
                ));
                return Err(self.disconnected());
            }
            return Ok(None);
        };
        let height_map = match decode_grid(&sample.payload().to_bytes())
            .map_err(|e| e.to_string())
            .and_then(|map| check_height_map(&map, &self.tray).map(|()| map))
        {
            Ok(map) => map,
            Err(e) => return Err(self.refuse("live height-map", &e)),
        };
        self.last_frame = Instant::now();
        let depth = self.last_depth.clone().unwrap_or(DepthPreview {
            width: 0,
            height: 0,
            mm: Vec::new(),
        });
        Ok(Some(LiveCapture {
            depth,
            height_map,
            captured_unix_us: captured_us(attachment_of(&sample).as_deref()),
        }))
    }

    fn observe(&mut self) -> Result<HeightMap, CellSessionError> {
        let reply = self.call(&Request::Observe, REQUEST_TIMEOUT)?;
        self.state(reply)
    }

    fn set_goal(&mut self, goal: &Goal, by: Option<String>) -> Result<(), CellSessionError> {
        let request = Request::SetGoal {
            goal: goal.clone(),
            by,
        };
        self.call(&request, REQUEST_TIMEOUT).map(|_| ())
    }

    fn event(
        &mut self,
        kind: EventKind,
        by: Option<String>,
        message: String,
    ) -> Result<(), CellSessionError> {
        let request = Request::Event { kind, by, message };
        self.call(&request, REQUEST_TIMEOUT).map(|_| ())
    }

    fn act(
        &mut self,
        action: &ScoopDump,
        model: &str,
        error_before_mm: Option<f64>,
        predicted_error_mm: Option<f64>,
        predictions: &[(&str, &HeightMap)],
    ) -> Result<HeightMap, CellSessionError> {
        let id = self.next_action;
        // Never sent twice: the id is used up whatever the answer.
        self.next_action += 1;
        let request = Request::Act {
            id,
            action: *action,
            model: model.to_owned(),
            error_before_mm,
            predicted_error_mm,
            predictions: predictions
                .iter()
                .map(|(name, map)| ((*name).to_owned(), (*map).clone()))
                .collect(),
        };
        match self.call(&request, ACTION_TIMEOUT) {
            Ok(reply) => self.state(reply),
            Err(CellSessionError::Disconnected(reason)) => {
                let message = format!(
                    "action {id} ({model}) was sent and the link dropped before its answer \
                     ({reason}): the cell may or may not have carried it out, and it is not \
                     sent again"
                );
                self.down_reason.clone_from(&message);
                Err(CellSessionError::Disconnected(message))
            }
            Err(e) => Err(e),
        }
    }

    fn maintain_recording(&mut self, _goal: Option<&Goal>) -> RecordingState {
        while let Ok(Some(sample)) = self.status.try_recv() {
            if !self.sent_by_our_agent(attachment_of(&sample).as_deref(), "status") {
                continue;
            }
            match serde_json::from_slice::<AgentStatus>(&sample.payload().to_bytes()) {
                Ok(status) => self.last_status = status,
                Err(e) => {
                    let _ = self.refuse("status", &e.to_string());
                }
            }
        }
        self.last_status.recording.clone()
    }

    fn finish(&mut self, failure: Option<&str>) {
        if let Some(message) = failure {
            let request = Request::Event {
                kind: EventKind::Error,
                by: None,
                message: format!("the server's runtime for this cell failed: {message}"),
            };
            let _ = self.call(&request, Duration::from_secs(2));
        }
    }
}
