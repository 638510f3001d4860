//! The link's trust boundaries, over real Zenoh sessions on loopback: the transport's access
//! control by authenticated user, a second agent for a served cell, and every kind of
//! malformed message an agent can send.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use scoopnet_cells::{CellLink, CellSessionError, LocalLink, RecordedCell, SessionOptions};
use scoopnet_recording::RecorderOptions;
use scoopnet_recording::messages::{encode_depth, encode_grid};
use scoopnet_recording::retention::RetentionPolicy;
use scoopnet_world::clock::SystemClock;
use scoopnet_world::{
    ActionBounds, Cell as _, CellId, DepthFrame, HeightMap, SimConfig, SimRng, Simulator, TrayGrid,
};
use zenoh::Wait as _;
use zenoh::handlers::FifoChannel;
use zenoh::query::QueryTarget;

use crate::ZenohOptions;
use crate::agent::{AgentOptions, SERVER_ALIVE};
use crate::protocol::{AgentInfo, AgentStatus, Keys, Reply, Request, tag};
use crate::remote::RemoteLink;
use crate::sign::read_dictionary;
use scoopnet_cells::RecordingsDisk;

/// Cell 1 as a simulator (seed `seed`) with perception and a recorder writing into `dir`: what
/// an agent runs, for the link's tests.
pub(crate) fn simulated_link(dir: &std::path::Path, seed: u64) -> LocalLink {
    let recorded = RecordedCell::without_recording(
        Box::new(Simulator::new(SimConfig::default(), seed)) as Box<dyn scoopnet_cells::Cell>,
        SessionOptions::default(),
    );
    let disk = RecordingsDisk::new(dir.to_owned(), RetentionPolicy::default());
    LocalLink::new(
        recorded,
        CellId(1),
        disk,
        RecorderOptions::default(),
        0,
        Arc::new(SystemClock),
    )
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A server endpoint on loopback and a dictionary with users `cell1` and `cell2`.
struct Net {
    dir: PathBuf,
    port: u16,
    dictionary: PathBuf,
}

impl Net {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("scoopnet-link-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let dictionary = dir.join("agents.txt");
        std::fs::write(&dictionary, "cell1:pw-one\ncell2:pw-two\n").unwrap();
        Self {
            dir,
            port: free_port(),
            dictionary,
        }
    }

    fn server(&self) -> zenoh::Session {
        ZenohOptions {
            listen: vec![format!("tcp/127.0.0.1:{}", self.port)],
            dictionary_file: Some(self.dictionary.clone()),
            ..Default::default()
        }
        .open()
        .unwrap()
    }

    fn agent_options(&self, user: &str) -> ZenohOptions {
        let password = if user == "cell1" { "pw-one" } else { "pw-two" };
        ZenohOptions {
            connect: vec![format!("tcp/127.0.0.1:{}", self.port)],
            user: Some(user.into()),
            password: Some(password.into()),
            ..Default::default()
        }
    }

    fn remote_link(&self, session: &zenoh::Session) -> RemoteLink {
        let credentials = Arc::new(read_dictionary(&self.dictionary).unwrap());
        RemoteLink::open(session, credentials, CellId(1), SimConfig::default().tray).unwrap()
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Calls `f` until it gives something, for at most `within`.
fn wait_for<T>(within: Duration, what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    let started = Instant::now();
    loop {
        if let Some(value) = f() {
            return value;
        }
        assert!(started.elapsed() < within, "{what}: not within {within:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn the_transport_drops_what_an_agent_sends_under_another_cells_keys() {
    let net = Net::new("acl");
    let server = net.server();
    // As the server's links subscribe: each cell's keys on their own.
    let subscribe = |cell: u8| {
        server
            .declare_subscriber(Keys::new(CellId(cell)).live_heightmap())
            .with(FifoChannel::new(256))
            .wait()
            .unwrap()
    };
    let (heard_1, heard_2) = (subscribe(1), subscribe(2));
    // An agent with cell 2's credentials, trying to be cell 1 as well.
    let agent = net.agent_options("cell2").open().unwrap();
    let answer = |query: zenoh::query::Query| {
        let _ = query.reply(query.key_expr().clone(), "here").wait();
    };
    let _own = agent
        .declare_queryable(Keys::new(CellId(2)).rpc())
        .callback(answer)
        .wait()
        .unwrap();
    let _other = agent
        .declare_queryable(Keys::new(CellId(1)).rpc())
        .callback(answer)
        .wait()
        .unwrap();
    let _own_token = agent
        .liveliness()
        .declare_token(Keys::new(CellId(2)).alive_of(2))
        .wait()
        .unwrap();
    let _other_token = agent
        .liveliness()
        .declare_token(Keys::new(CellId(1)).alive_of(1))
        .wait()
        .unwrap();
    let mut keys = Vec::new();
    wait_for(Duration::from_secs(10), "cell 2's own frame", || {
        for cell in [1, 2] {
            agent
                .put(Keys::new(CellId(cell)).live_heightmap(), "frame")
                .wait()
                .unwrap();
        }
        for heard in [&heard_1, &heard_2] {
            while let Ok(Some(sample)) = heard.try_recv() {
                keys.push(sample.key_expr().as_str().to_owned());
            }
        }
        keys.iter().any(|k| k.contains("/2/")).then_some(())
    });
    // A while longer: cell 1's frames never arrive.
    let until = Instant::now() + Duration::from_millis(300);
    while Instant::now() < until {
        agent
            .put(Keys::new(CellId(1)).live_heightmap(), "frame")
            .wait()
            .unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }
    for heard in [&heard_1, &heard_2] {
        while let Ok(Some(sample)) = heard.try_recv() {
            keys.push(sample.key_expr().as_str().to_owned());
        }
    }
    assert!(
        keys.iter().all(|k| k == "scoopnet/cell/2/live/heightmap"),
        "only cell 2's frames reach the server: {keys:?}"
    );
    let answers = |key: String| {
        let replies = server
            .get(key)
            .target(QueryTarget::All)
            .timeout(Duration::from_secs(2))
            .wait()
            .unwrap();
        std::iter::from_fn(|| replies.recv().ok()).count()
    };
    assert_eq!(answers(Keys::new(CellId(2)).rpc()), 1, "its own queryable");
    assert_eq!(
        answers(Keys::new(CellId(1)).rpc()),
        0,
        "cell 1's queryable was never declared on the server"
    );
    let tokens = |key: String| {
        let replies = server
            .liveliness()
            .get(key)
            .timeout(Duration::from_secs(1))
            .wait()
            .unwrap();
        std::iter::from_fn(|| replies.recv().ok()).count()
    };
    assert_eq!(tokens(Keys::new(CellId(2)).alive()), 1);
    assert_eq!(tokens(Keys::new(CellId(1)).alive()), 0);
    // The server's own token still reaches the agent.
    let _alive = server
        .liveliness()
        .declare_token(SERVER_ALIVE)
        .wait()
        .unwrap();
    wait_for(
        Duration::from_secs(5),
        "the server's token at the agent",
        || {
            let replies = agent
                .liveliness()
                .get(SERVER_ALIVE)
                .timeout(Duration::from_millis(500))
                .wait()
                .unwrap();
            replies.recv().ok().map(|_| ())
        },
    );
}

/// A cell agent on a thread of its own, recording into `dir`.
struct RunningAgent {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    dir: PathBuf,
}

impl RunningAgent {
    fn start(net: &Net, name: &str, seed: u64) -> Self {
        let dir = net.dir.join(name);
        std::fs::create_dir_all(&dir).unwrap();
        let link = simulated_link(&dir, seed);
        let mut options = AgentOptions::new(
            CellId(1),
            format!("agent {name}"),
            net.agent_options("cell1"),
        );
        options.fps = 15.0;
        let stop = Arc::new(AtomicBool::new(false));
        let stopping = stop.clone();
        let thread = std::thread::spawn(move || {
            crate::agent::run(link, &options, &stopping).unwrap();
        });
        Self {
            stop,
            thread: Some(thread),
            dir,
        }
    }

    /// Stops the agent; the actions in its recordings.
    fn stop(mut self) -> u32 {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.take().unwrap().join().unwrap();
        std::fs::read_dir(&self.dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
            .map(|p| {
                scoopnet_recording::inspect(&p)
                    .unwrap()
                    .episodes
                    .iter()
                    .map(|e| e.actions)
                    .sum::<u32>()
            })
            .sum()
    }
}

impl Drop for RunningAgent {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

#[test]
fn a_second_agent_for_a_served_cell_is_refused_until_the_first_is_gone() {
    let net = Net::new("second");
    let server = net.server();
    let mut link = net.remote_link(&server);
    let first = RunningAgent::start(&net, "first", 1);
    wait_for(Duration::from_secs(15), "the first agent's frames", || {
        link.live_frame(160).ok().flatten()
    });
    // The same cell's credentials on a second process (a copy started by mistake).
    let second = RunningAgent::start(&net, "second", 2);
    wait_for(Duration::from_secs(15), "the second agent refused", || {
        let frame = link.live_frame(160);
        assert!(frame.is_ok(), "the link stays up: {:?}", frame.err());
        (link.second_agents() >= 1).then_some(())
    });
    let config = SimConfig::default();
    let action = ActionBounds::for_config(&config).sample(&mut SimRng::seed_from_u64(5));
    let state = link
        .act(&action, "heuristic", None, None, &[])
        .expect("the first agent acts");
    let grid = TrayGrid::new(&config.tray);
    assert_eq!((state.width(), state.height()), (grid.nx, grid.ny));
    assert!(link.live_frame(160).is_ok());
    assert_eq!(first.stop(), 1, "the first agent carried out the action");
    // The first one gone (its own token gone, the second's still there): the link does not
    // stay on a dead agent; the remaining one is checked and serves the cell from here on.
    wait_for(Duration::from_secs(15), "the second agent serving", || {
        link.live_frame(160).ok().flatten()
    });
    let action = ActionBounds::for_config(&config).sample(&mut SimRng::seed_from_u64(6));
    link.act(&action, "heuristic", None, None, &[])
        .expect("the remaining agent acts");
    link.finish(None);
    assert_eq!(
        second.stop(),
        1,
        "the second agent carried out only the action after"
    );
}

/// A hand-written agent for cell 1 (user `cell1`): it answers `info` truthfully and
/// everything else with `answer`, and publishes whatever the test says.
struct FakeAgent {
    session: zenoh::Session,
    nonce: u64,
    answer: Arc<Mutex<Vec<u8>>>,
    _token: zenoh::liveliness::LivelinessToken,
    _rpc: zenoh::query::Queryable<()>,
}

impl FakeAgent {
    fn start(net: &Net) -> Self {
        Self::with_last_rpc(net, 0)
    }

    /// One that says it has accepted `last_rpc` requests already.
    fn with_last_rpc(net: &Net, last_rpc: u64) -> Self {
        let session = net.agent_options("cell1").open().unwrap();
        let keys = Keys::new(CellId(1));
        let nonce = 0x5eed_f00d;
        let answer: Arc<Mutex<Vec<u8>>> = Arc::default();
        let answering = answer.clone();
        let sim = Simulator::new(SimConfig::default(), 1);
        let info = AgentInfo {
            cell: CellId(1),
            user: "cell1".into(),
            nonce,
            last_rpc,
            last_files: 0,
            source: "a fake agent".into(),
            tray: SimConfig::default().tray,
            calibration: sim.calibration(),
            status: AgentStatus::default(),
        };
        let rpc = session
            .declare_queryable(keys.rpc())
            .callback(move |query| {
                let request = query
                    .payload()
                    .and_then(|p| serde_json::from_slice::<Request>(&p.to_bytes()).ok());
                let bytes = match request {
                    Some(Request::Info) => {
                        serde_json::to_vec(&Reply::Info(Box::new(info.clone()))).unwrap()
                    }
                    _ => answering.lock().unwrap().clone(),
                };
                let _ = query
                    .reply(query.key_expr().clone(), bytes)
                    .attachment(tag(nonce, &[]))
                    .wait();
            })
            .wait()
            .unwrap();
        let token = session
            .liveliness()
            .declare_token(keys.alive_of(nonce))
            .wait()
            .unwrap();
        Self {
            session,
            nonce,
            answer,
            _token: token,
            _rpc: rpc,
        }
    }

    fn publish(&self, key: String, bytes: Vec<u8>) {
        let captured_us = 1_700_000_000_000_000u64;
        self.session
            .put(key, bytes)
            .attachment(tag(self.nonce, &captured_us.to_le_bytes()))
            .wait()
            .unwrap();
    }

    fn good_frame(&self) {
        let tray = SimConfig::default().tray;
        let grid = TrayGrid::new(&tray);
        let map = HeightMap::zeros(grid.nx, grid.ny, grid.cell_cm as f32);
        self.publish(
            Keys::new(CellId(1)).live_heightmap(),
            encode_grid(CellId(1), &map, 1),
        );
    }
}

/// What the link says after a bad message: the disconnection's reason.
fn reason(result: Result<impl std::fmt::Debug, CellSessionError>) -> Option<String> {
    match result {
        Err(CellSessionError::Disconnected(reason)) => Some(reason),
        _ => None,
    }
}

#[test]
fn every_kind_of_malformed_message_disconnects_the_agent_naming_it() {
    let net = Net::new("malformed");
    let server = net.server();
    let agent = FakeAgent::start(&net);
    let tray = SimConfig::default().tray;
    let grid = TrayGrid::new(&tray);
    let keys = Keys::new(CellId(1));
    let small = encode_grid(
        CellId(1),
        &HeightMap::zeros(grid.nx - 3, grid.ny, grid.cell_cm as f32),
        1,
    );
    let mut nan = HeightMap::zeros(grid.nx, grid.ny, grid.cell_cm as f32);
    nan.heights_mm_mut()[7] = f32::NAN;
    let nan = encode_grid(CellId(1), &nan, 1);
    let depth = |width: u32, height: u32, values: usize| {
        let frame = DepthFrame {
            timestamp_ns: 1,
            width_px: width,
            height_px: height,
            depth_mm: vec![500; values],
        };
        encode_depth(CellId(1), &frame, 1)
    };
    let state = |map: HeightMap| serde_json::to_vec(&Reply::State { height_map: map }).unwrap();
    // Live messages: (what, key, bytes, the words the reason must have).
    let live: Vec<(&str, String, Vec<u8>, &str)> = vec![
        (
            "a height-map of another shape",
            keys.live_heightmap(),
            small,
            "bad live height-map",
        ),
        ("a NaN height", keys.live_heightmap(), nan, "cell 7"),
        (
            "bytes that are no grid",
            keys.live_heightmap(),
            b"\xff\x00garbage".to_vec(),
            "bad live height-map",
        ),
        (
            "a depth image with too few values",
            keys.live_depth(),
            depth(64, 48, 10),
            "bad live depth image",
        ),
        (
            "a depth image larger than any camera",
            keys.live_depth(),
            depth(100_000, 1, 100_000),
            "larger than any camera",
        ),
        (
            "a status that is no JSON",
            keys.status(),
            b"{not json".to_vec(),
            "bad status",
        ),
    ];
    for (what, key, bytes, expected) in live {
        // A fresh link each time: a refused agent is not taken back for a while.
        let mut link = net.remote_link(&server);
        wait_for(Duration::from_secs(15), "connected", || {
            agent.good_frame();
            link.live_frame(160).ok().flatten()
        });
        let message = wait_for(Duration::from_secs(5), what, || {
            agent.publish(key.clone(), bytes.clone());
            std::thread::sleep(Duration::from_millis(30));
            let _ = link.maintain_recording(None);
            reason(link.live_frame(160))
        });
        assert!(message.contains(expected), "{what}: {message}");
        // It stays disconnected, good frames or not, with the reason shown.
        agent.good_frame();
        let again = reason(link.live_frame(160)).expect("still disconnected");
        assert!(again.contains(expected), "{what}: {again}");
    }
    // Answers: (what, the answer to `observe`, the words the reason must have).
    let answers: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "a state estimate of another shape",
            state(HeightMap::zeros(grid.nx, grid.ny + 1, grid.cell_cm as f32)),
            "bad state estimate",
        ),
        (
            "a state estimate with an absurd height",
            state({
                let mut map = HeightMap::zeros(grid.nx, grid.ny, grid.cell_cm as f32);
                map.heights_mm_mut()[0] = 1e9;
                map
            }),
            "not within",
        ),
        (
            "an answer of the wrong kind",
            serde_json::to_vec(&Reply::Done).unwrap(),
            "it answered done",
        ),
        (
            "an answer that is no JSON",
            b"[1, 2".to_vec(),
            "malformed answer",
        ),
    ];
    for (what, answer, expected) in answers {
        *agent.answer.lock().unwrap() = answer;
        let mut link = net.remote_link(&server);
        wait_for(Duration::from_secs(15), "connected", || {
            agent.good_frame();
            link.live_frame(160).ok().flatten()
        });
        let message = reason(link.observe()).unwrap_or_else(|| panic!("{what}: not refused"));
        assert!(message.contains(expected), "{what}: {message}");
    }
    // Counters near overflow, in `info`: refused before anything is signed with them.
    drop(agent);
    let absurd = FakeAgent::with_last_rpc(&net, u64::MAX);
    let mut link = net.remote_link(&server);
    let message = wait_for(Duration::from_secs(15), "absurd counters refused", || {
        absurd.good_frame();
        reason(link.live_frame(160)).filter(|m| m.contains("counters"))
    });
    assert!(message.contains("bad info"), "{message}");
}

/// A CA, a link certificate it signed for 127.0.0.1 and its key, as PEM files: (ca, cert, key).
fn certificates(dir: &std::path::Path, name: &str) -> (PathBuf, PathBuf, PathBuf) {
    let ca_key = rcgen::KeyPair::generate().unwrap();
    let mut ca_params = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
    ca_params.distinguished_name.push(
        rcgen::DnType::CommonName,
        format!("scoopnet link CA {name}"),
    );
    let ca = rcgen::CertifiedIssuer::self_signed(ca_params, ca_key).unwrap();
    let key = rcgen::KeyPair::generate().unwrap();
    let params = rcgen::CertificateParams::new(vec!["127.0.0.1".to_owned()]).unwrap();
    let cert = params.signed_by(&key, &ca).unwrap();
    let paths = (
        dir.join(format!("{name}-ca.pem")),
        dir.join(format!("{name}-cert.pem")),
        dir.join(format!("{name}-key.pem")),
    );
    std::fs::write(&paths.0, ca.pem()).unwrap();
    std::fs::write(&paths.1, cert.pem()).unwrap();
    std::fs::write(&paths.2, key.serialize_pem()).unwrap();
    paths
}

#[test]
fn an_agent_joins_over_tls_only_when_it_trusts_the_servers_certificate() {
    let net = Net::new("tls");
    let (ca, cert, key) = certificates(&net.dir, "link");
    let (other_ca, _, _) = certificates(&net.dir, "other");
    let endpoint = format!("tls/127.0.0.1:{}", net.port);
    let server = ZenohOptions {
        listen: vec![endpoint.clone()],
        dictionary_file: Some(net.dictionary.clone()),
        tls_cert: Some(cert),
        tls_key: Some(key),
        ..Default::default()
    }
    .open()
    .unwrap();
    let heard = server
        .declare_subscriber(Keys::new(CellId(1)).live_heightmap())
        .with(FifoChannel::new(64))
        .wait()
        .unwrap();
    let agent = |ca: &PathBuf| ZenohOptions {
        connect: vec![endpoint.clone()],
        tls_ca: Some(ca.clone()),
        ..net.agent_options("cell1")
    };
    // A peer that does not trust the server's certificate never joins.
    if let Ok(stranger) = agent(&other_ca).open() {
        let until = Instant::now() + Duration::from_secs(2);
        while Instant::now() < until {
            stranger
                .put(Keys::new(CellId(1)).live_heightmap(), "stranger")
                .wait()
                .unwrap();
            std::thread::sleep(Duration::from_millis(50));
        }
        assert!(
            heard.try_recv().unwrap().is_none(),
            "nothing arrives from a peer that refused the server's certificate"
        );
    }
    let trusted = agent(&ca).open().unwrap();
    let sample = wait_for(Duration::from_secs(10), "a frame over TLS", || {
        trusted
            .put(Keys::new(CellId(1)).live_heightmap(), "over tls")
            .wait()
            .unwrap();
        heard.try_recv().ok().flatten()
    });
    assert_eq!(&*sample.payload().to_bytes(), b"over tls");
    // A tls/ endpoint without its side's files is a configuration error that says so.
    let no_files = ZenohOptions {
        listen: vec!["tls/127.0.0.1:0".into()],
        ..Default::default()
    };
    let e = no_files.config().unwrap_err().to_string();
    assert!(e.contains("tls_cert"), "{e}");
    let no_ca = ZenohOptions {
        connect: vec![endpoint.clone()],
        ..Default::default()
    };
    let e = no_ca.config().unwrap_err().to_string();
    assert!(e.contains("tls_ca"), "{e}");
    let missing = ZenohOptions {
        tls_ca: Some(net.dir.join("absent.pem")),
        ..Default::default()
    };
    let e = missing.config().unwrap_err().to_string();
    assert!(e.contains("absent.pem"), "{e}");
}
