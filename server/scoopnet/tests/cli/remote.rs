//! Cells on their own processes: seven `scoopnet cell` agents and `scoopnet serve
//! --remote-cells` on loopback. A peer with the wrong password is refused; an agent killed
//! with SIGKILL in the middle of a run is `disconnected` within 2 s, its run pauses and the
//! other six keep streaming; restarted, it is live again within 5 s, the operator resumes and
//! the run finishes; the killed agent's recording of the run reads cleanly, and the server has
//! copied it (recovered, when the kill left it without a summary): listed, downloadable and
//! replayable.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::{Value, json};

const CELLS: u8 = 7;
/// A quarter of the agents' 30 Hz over 2 s: every cell's stream flows through the server.
const MIN_FRAMES_IN_2_S: u32 = 15;
/// Actions in the run that is interrupted: enough that it is still going when its agent is
/// killed after two, few enough to finish on a loaded CI machine (CI's run of 40 did 36 in
/// 120 s beside the particle tests, about 3.3 s an action).
const RUN_ACTIONS: u64 = 12;

/// Kills its processes when dropped, so that a failed assertion leaves nothing running.
struct Processes(Vec<Child>);

impl Drop for Processes {
    fn drop(&mut self) {
        for child in &mut self.0 {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

type Served = (Child, SocketAddr, Arc<Mutex<Vec<String>>>);

/// Starts `scoopnet serve` with every cell remote, its link listening on a free port: returns
/// it, its address, its log and the link's port. The port is free when [`free_port`] looks,
/// but a test running beside this one may take it before the server binds it; the server
/// then exits, and another port is tried.
fn serve_on_a_free_port(dir: &Path) -> (Served, u16) {
    let mut failures = Vec::new();
    for _ in 0..3 {
        let port = free_port();
        match try_serve(dir, port) {
            Ok(served) => return (served, port),
            Err(e) => failures.push(format!("port {port}: {e}")),
        }
    }
    panic!("the server does not listen:\n{}", failures.join("\n"))
}

/// [`try_serve`], which must listen.
fn serve(dir: &Path, port: u16) -> Served {
    try_serve(dir, port).unwrap_or_else(|e| panic!("{e}"))
}

/// Starts `scoopnet serve` with every cell remote and its link on `port`; returns it, its
/// address and its log (drained on a thread of its own, so that it never blocks on a pipe),
/// or, when it does not come to listen, why and its log.
fn try_serve(dir: &Path, port: u16) -> Result<Served, String> {
    let cells: Vec<String> = (1..=CELLS).map(|c| c.to_string()).collect();
    let mut server = Command::new(env!("CARGO_BIN_EXE_scoopnet"))
        .current_dir(dir)
        .args(["serve", "--addr", "127.0.0.1:0", "--data-dir", "data"])
        .arg("--weights")
        .arg(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../assets/models"))
        .arg("--remote-cells")
        .arg(cells.join(","))
        .arg("--link-listen")
        .arg(format!("tcp/127.0.0.1:{port}"))
        .arg("--link-dictionary")
        .arg("agents.txt")
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stderr(Stdio::piped())
        .spawn()
        .expect("starts scoopnet serve");
    let log: Arc<Mutex<Vec<String>>> = Arc::default();
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    {
        let log = log.clone();
        let stderr = server.stderr.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if let Some(rest) = line.split("listening on http://").nth(1) {
                    let addr: String = rest
                        .chars()
                        .take_while(|c| c.is_ascii_digit() || *c == '.' || *c == ':')
                        .collect();
                    let _ = addr_tx.send(addr);
                }
                log.lock().unwrap().push(line);
            }
        });
    }
    match addr_rx.recv_timeout(Duration::from_secs(60)) {
        Ok(addr) => Ok((server, addr.parse().unwrap(), log)),
        Err(e) => {
            let _ = server.kill();
            let status = server.wait().ok();
            // The reader thread may still be draining what the server wrote before it exited.
            std::thread::sleep(Duration::from_millis(200));
            let log = log.lock().unwrap().join("\n");
            Err(format!(
                "the server does not listen ({e}; exit status {status:?}); its log:\n{log}"
            ))
        }
    }
}

fn agent(dir: &Path, cell: u8, port: u16, password_file: &Path) -> Child {
    let log = std::fs::File::create(dir.join(format!("agent{cell}.log"))).unwrap();
    Command::new(env!("CARGO_BIN_EXE_scoopnet"))
        .current_dir(dir)
        .args([
            "cell",
            "--cell",
            &cell.to_string(),
            "--seed",
            &cell.to_string(),
        ])
        .arg("--connect")
        .arg(format!("tcp/127.0.0.1:{port}"))
        .arg("--password-file")
        .arg(password_file)
        .arg("--recordings")
        .arg(format!("agent{cell}"))
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stderr(log)
        .spawn()
        .expect("starts scoopnet cell")
}

struct Api {
    addr: SocketAddr,
    cookie: String,
    runtime: tokio::runtime::Runtime,
}

impl Api {
    fn send(&self, method: &str, path: &str, body: Option<&Value>) -> (u16, Value) {
        let origin = format!("http://{}", self.addr);
        let body = body.map(|b| b.to_string());
        let response = self
            .runtime
            .block_on(scoopnet_web::client::http(
                self.addr,
                method,
                path,
                &[("cookie", &self.cookie), ("origin", &origin)],
                body.as_deref().map(str::as_bytes),
            ))
            .unwrap();
        let json = serde_json::from_str(&response.text()).unwrap_or(Value::Null);
        (response.status, json)
    }

    fn get(&self, path: &str) -> Value {
        let (status, json) = self.send("GET", path, None);
        assert_eq!(status, 200, "GET {path}: {json}");
        json
    }

    /// Polls `path` until `done` holds, for at most `within`; returns the value and when.
    fn wait(
        &self,
        path: &str,
        within: Duration,
        what: &str,
        done: impl Fn(&Value) -> bool,
    ) -> (Value, Duration) {
        let started = Instant::now();
        loop {
            let value = self.get(path);
            if done(&value) {
                return (value, started.elapsed());
            }
            assert!(
                started.elapsed() < within,
                "{what}: not within {within:?}; last {path}: {value}"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Height-map frames per cell over `seconds` of the websocket.
    fn frames_per_cell(&self, seconds: f64) -> [u32; CELLS as usize] {
        use futures_util::{SinkExt, StreamExt};
        use tokio_tungstenite::tungstenite::Message;
        let origin = format!("http://{}", self.addr);
        self.runtime.block_on(async {
            let mut socket =
                scoopnet_web::client::websocket(self.addr, Some(&self.cookie), Some(&origin))
                    .await
                    .unwrap();
            let subscribe = app::wire::ClientMessage::Subscribe {
                cells: (1..=CELLS).collect(),
                depth: Vec::new(),
            };
            socket
                .send(Message::Text(subscribe.to_json().into()))
                .await
                .unwrap();
            let mut counts = [0u32; CELLS as usize];
            let until = tokio::time::Instant::now() + Duration::from_secs_f64(seconds);
            while let Ok(Some(Ok(message))) = tokio::time::timeout_at(until, socket.next()).await {
                if let Message::Binary(bytes) = message
                    && let Ok(frame) = app::wire::GridFrame::decode(&bytes)
                    && frame.kind == app::wire::GridKind::HeightMap
                {
                    counts[usize::from(frame.cell) - 1] += 1;
                }
            }
            counts
        })
    }
}

fn state(cell: &Value) -> String {
    cell["status"]["state"].as_str().unwrap_or("?").to_owned()
}

#[test]
fn seven_agents_serve_their_cells_and_a_killed_one_pauses_its_run_until_it_is_back() {
    let dir = std::env::temp_dir().join(format!("scoopnet-remote-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let mut dictionary = String::new();
    let mut passwords = Vec::new();
    for cell in 1..=CELLS {
        let password = format!("secret-{cell}-{}", std::process::id());
        dictionary.push_str(&format!("cell{cell}:{password}\n"));
        let file = dir.join(format!("cell{cell}.password"));
        std::fs::write(&file, &password).unwrap();
        passwords.push(file);
    }
    std::fs::write(dir.join("agents.txt"), dictionary).unwrap();
    let wrong = dir.join("wrong.password");
    std::fs::write(&wrong, "not-the-password").unwrap();

    let ((server, addr, log), port) = serve_on_a_free_port(&dir);
    let mut processes = Processes(vec![server]);
    let password = log
        .lock()
        .unwrap()
        .iter()
        .find_map(|l| {
            l.split("with password ")
                .nth(1)
                .and_then(|rest| rest.split_whitespace().next())
                .map(str::to_owned)
        })
        .expect("the first start's operator password in the log");
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let cookie = runtime
        .block_on(scoopnet_web::client::login(addr, "operator", &password))
        .unwrap();
    let api = Api {
        addr,
        cookie,
        runtime,
    };

    // No agent yet: every cell says so.
    let (cell1, _) = api.wait(
        "/api/cells/1",
        Duration::from_secs(10),
        "cell 1 disconnected",
        |c| state(c) == "disconnected",
    );
    assert!(
        cell1["source"].as_str().unwrap().contains("zenoh"),
        "{cell1}"
    );

    // A peer with the wrong password is refused: cell 7 stays disconnected.
    processes.0.push(agent(&dir, 7, port, &wrong));
    std::thread::sleep(Duration::from_secs(3));
    assert_eq!(state(&api.get("/api/cells/7")), "disconnected");
    let mut rogue = processes.0.pop().unwrap();
    let _ = rogue.kill();
    let _ = rogue.wait();

    // The seven agents join.
    let started = Instant::now();
    let mut agents: Vec<usize> = Vec::new();
    for cell in 1..=CELLS {
        agents.push(processes.0.len());
        processes
            .0
            .push(agent(&dir, cell, port, &passwords[usize::from(cell) - 1]));
    }
    for cell in 1..=CELLS {
        api.wait(
            &format!("/api/cells/{cell}"),
            Duration::from_secs(30),
            "agents live",
            |c| state(c) == "idle",
        );
    }
    eprintln!(
        "seven agents live after {:.1} s",
        started.elapsed().as_secs_f64()
    );
    // The agents' cameras run at 30 Hz, 60 frames in 2 s. On two cores shared with seven
    // agents, the server and the other CLI tests (particle collection, the quick experiment),
    // 17–21 came through per cell; at least a quarter of the rate must.
    let frames = api.frames_per_cell(2.0);
    assert!(
        frames.iter().all(|&n| n >= MIN_FRAMES_IN_2_S),
        "every cell streams at its rate through the server: {frames:?} frames in 2 s"
    );

    // A run on cell 3, killed in its middle.
    let cem = json!({"candidates": 32, "elites": 4, "iterations": 2});
    let pile = json!({"kind": "pile", "x_cm": 12, "y_cm": 20, "sigma_cm": 4, "volume_cm3": 400});
    let proposal = json!({"cell": 3, "model": "heuristic", "actions": RUN_ACTIONS, "cem": cem, "goal": pile, "seed": 3});
    let (status, run) = api.send("POST", "/api/runs", Some(&proposal));
    assert_eq!(status, 200, "{run}");
    let id = run["id"].as_u64().unwrap();
    let run_path = format!("/api/runs/{id}");
    let (status, approved) = api.send("POST", &format!("{run_path}/approve"), Some(&json!({})));
    assert_eq!(status, 200, "{approved}");
    api.wait(&run_path, Duration::from_secs(30), "two actions", |r| {
        r["done"].as_u64().unwrap_or(0) >= 2
    });
    let victim = &mut processes.0[agents[2]];
    victim.kill().unwrap();
    victim.wait().unwrap();
    let (cell3, seen_after) = api.wait(
        "/api/cells/3",
        Duration::from_secs(2),
        "disconnected within 2 s",
        |c| state(c) == "disconnected",
    );
    eprintln!(
        "disconnected after {:.2} s: {cell3}",
        seen_after.as_secs_f64()
    );
    let (paused, _) = api.wait(&run_path, Duration::from_secs(2), "the run paused", |r| {
        r["state"] == "paused"
    });
    let done_at_kill = paused["done"].as_u64().unwrap();
    assert!(done_at_kill < RUN_ACTIONS, "{paused}");
    let frames = api.frames_per_cell(2.0);
    for (k, &n) in frames.iter().enumerate() {
        if k == 2 {
            // A new subscriber gets the cell's last frame, and nothing after it.
            assert!(n <= 1, "the killed cell streams nothing: {frames:?}");
        } else {
            assert!(
                n >= MIN_FRAMES_IN_2_S,
                "the other six keep streaming: {frames:?}"
            );
        }
    }
    // Resuming is refused while the cell is away.
    let (status, _) = api.send("POST", &format!("{run_path}/resume"), Some(&json!({})));
    assert_ne!(status, 200, "a disconnected cell's run cannot resume");

    // Back: live within 5 s, still paused until the operator resumes; then it finishes.
    processes.0[agents[2]] = agent(&dir, 3, port, &passwords[2]);
    let (back, after) = api.wait(
        "/api/cells/3",
        Duration::from_secs(5),
        "live again within 5 s",
        |c| state(c) == "autonomous" || state(c) == "idle",
    );
    eprintln!("live again after {:.2} s: {back}", after.as_secs_f64());
    assert_eq!(back["status"]["paused"], true, "{back}");
    let (status, resumed) = api.send("POST", &format!("{run_path}/resume"), Some(&json!({})));
    assert_eq!(status, 200, "{resumed}");
    let (finished, _) = api.wait(
        &run_path,
        Duration::from_secs(180),
        "the run finishes",
        |r| r["state"] == "finished",
    );
    assert_eq!(finished["done"], RUN_ACTIONS, "{finished}");

    // A restarted server finds the running agents again.
    let old = &mut processes.0[0];
    let _ = std::process::Command::new("kill")
        .args(["-TERM", &old.id().to_string()])
        .status();
    assert!(old.wait().unwrap().success(), "the server stops cleanly");
    let (server, addr, _) = serve(&dir, port);
    processes.0[0] = server;
    let cookie = api
        .runtime
        .block_on(scoopnet_web::client::login(addr, "operator", &password))
        .unwrap();
    let api = Api {
        addr,
        cookie,
        ..api
    };
    for cell in 1..=CELLS {
        api.wait(
            &format!("/api/cells/{cell}"),
            Duration::from_secs(10),
            "found again after a server restart",
            |c| state(c) == "idle",
        );
    }

    // The killed agent's recording reads cleanly up to the kill, with the run's actions.
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir.join("agent3"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    assert_eq!(files.len(), 2, "one file per agent start: {files:?}");
    let killed = scoopnet_recording::inspect(&files[0]).expect("the killed agent's file reads");
    let actions: u32 = killed.episodes.iter().map(|e| e.actions).sum();
    assert!(
        actions as u64 >= done_at_kill.min(2),
        "{actions} actions in {}",
        files[0].display()
    );

    // The server has copied it: listed, downloadable byte for byte, and replayable.
    let name = files[0].file_name().unwrap().to_string_lossy().into_owned();
    let (listed, after) = api.wait(
        "/api/recordings",
        Duration::from_secs(30),
        "the killed agent's recording copied to the server",
        |r| {
            r["files"]
                .as_array()
                .is_some_and(|files| files.iter().any(|f| f["name"] == name.as_str()))
        },
    );
    eprintln!(
        "copied to the server {:.1} s after its restart",
        after.as_secs_f64()
    );
    let entry = listed["files"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["name"] == name.as_str())
        .unwrap();
    assert_eq!(entry["cell"], 3, "{entry}");
    assert_eq!(entry["active"], false, "{entry}");
    let origin = format!("http://{}", api.addr);
    let download = |path: &str| {
        api.runtime
            .block_on(scoopnet_web::client::http(
                api.addr,
                "GET",
                path,
                &[("cookie", &api.cookie), ("origin", &origin)],
                None,
            ))
            .unwrap()
    };
    let copy = download(&format!("/api/recordings/{name}"));
    assert_eq!(copy.status, 200);
    if scoopnet_recording::retention::summary(&files[0])
        .unwrap()
        .is_some()
    {
        assert!(
            copy.body == std::fs::read(&files[0]).unwrap(),
            "the server's copy is the agent's file, byte for byte"
        );
    } else {
        // Killed before its summary: the server keeps its recovery, finished and indexed, with
        // every action the agent recorded.
        let recovered = dir.join("copy.mcap");
        std::fs::write(&recovered, &copy.body).unwrap();
        let summary = scoopnet_recording::inspect(&recovered).unwrap();
        assert!(summary.complete, "the copy is finished");
        let copied: u32 = summary.episodes.iter().map(|e| e.actions).sum();
        assert_eq!(copied, actions, "every recorded action is in the copy");
    }
    let replay = download(&format!("/api/recordings/{name}/heightmaps"));
    assert_eq!(replay.status, 200);
    let mut estimates = 0;
    let mut rest = &replay.body[..];
    while rest.len() >= app::wire::GRID_HEADER_BYTES {
        // Height-maps and goals are f32 grids: a frame is its header and width × height × 4.
        let (width, height) = (
            u16::from_le_bytes([rest[12], rest[13]]),
            u16::from_le_bytes([rest[14], rest[15]]),
        );
        let size = app::wire::GRID_HEADER_BYTES + usize::from(width) * usize::from(height) * 4;
        let frame = app::wire::GridFrame::decode(&rest[..size.min(rest.len())]).unwrap();
        estimates += usize::from(frame.kind == app::wire::GridKind::HeightMap);
        rest = &rest[size..];
    }
    assert!(rest.is_empty(), "whole frames only");
    assert!(
        estimates as u64 > done_at_kill.min(2),
        "the copy replays its state estimates: {estimates}"
    );
    // Copied once: the server's folder holds no partial file.
    let leftovers: Vec<_> = std::fs::read_dir(dir.join("data/recordings"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".part"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    drop(processes);
    std::fs::remove_dir_all(&dir).unwrap();
}
