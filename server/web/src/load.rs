//! `scoopnet load`: the server's load benchmark, on loopback only and bounded in time.
//!
//! Starts `scoopnet serve` as a child process (simulated cells at their frame rate, a fresh
//! data dir and users file), connects `viewers` websocket clients that subscribe to every cell,
//! and for `seconds` measures what they receive: frames per second, the latency from camera
//! capture to arrival (the frame header's capture time against the clock here), the cells'
//! own frame rate and longest gap (a stall), and the server's CPU and resident memory from
//! `/proc`. Then it stops the server with SIGTERM and checks that it exits cleanly.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use scoopnet_world::clock::unix_us;

use anyhow::Context as _;
use futures_util::{SinkExt, StreamExt};
use serde::Serialize;
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio_tungstenite::tungstenite::Message;

use app::wire::{ClientMessage, GRID_HEADER_BYTES, GridKind};

/// What to load the server with.
#[derive(Debug, Clone, Serialize)]
pub struct LoadSpec {
    pub cells: u8,
    pub viewers: usize,
    /// Measured seconds (after the warm-up).
    pub seconds: f64,
    pub warmup_seconds: f64,
    pub fps: f64,
    /// Also run the hostile mix during the measured window (see [`Hostile`]).
    pub hostile: bool,
    /// The cells are agents: one `scoopnet cell` process per cell, joined to the server over
    /// Zenoh on loopback, instead of simulators in the server's process.
    pub remote: bool,
}

/// The hostile mix `--hostile` adds beside the normal viewers: sockets that subscribe to
/// every cell and never read, sockets that name every cell thousands of times in one
/// subscription, and a burst of wrong logins every second. All on loopback, all ending with
/// the window.
#[derive(Debug, Clone, Serialize)]
pub struct Hostile {
    pub unread_sockets: usize,
    pub duplicate_subscribers: usize,
    /// Each duplicate subscriber names every cell this many times.
    pub duplicates_per_cell: usize,
    /// Wrong logins sent at once, once a second.
    pub login_burst: usize,
    /// Logins sent, and how they were answered.
    pub logins_sent: u64,
    pub logins_refused_429_503: u64,
    pub logins_checked_401: u64,
    /// Unread sockets the server closed (stalled) before the window ended.
    pub unread_closed_by_server: u64,
}

impl Default for Hostile {
    fn default() -> Self {
        Self {
            unread_sockets: 100,
            duplicate_subscribers: 10,
            duplicates_per_cell: 2_000,
            login_burst: 30,
            logins_sent: 0,
            logins_refused_429_503: 0,
            logins_checked_401: 0,
            unread_closed_by_server: 0,
        }
    }
}

impl Default for LoadSpec {
    fn default() -> Self {
        Self {
            cells: 7,
            viewers: 50,
            seconds: 60.0,
            warmup_seconds: 5.0,
            fps: 30.0,
            hostile: false,
            remote: false,
        }
    }
}

/// Latency percentiles, ms.
#[derive(Debug, Clone, Serialize)]
pub struct Latency {
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

/// One cell as the viewers saw it.
#[derive(Debug, Clone, Serialize)]
pub struct CellLoad {
    pub cell: u8,
    /// Frames the cell produced per second (from the sequence numbers).
    pub produced_fps: f64,
    /// Longest capture-time gap between two consecutive frames of the cell, ms: a stall shows
    /// up here (at 30 Hz a smooth cell stays near 33 ms).
    pub max_gap_ms: f64,
}

/// What `scoopnet load` prints.
#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    pub spec: LoadSpec,
    /// Height-map frames received by all viewers, per second.
    pub frames_per_s: f64,
    /// Per viewer: the lowest and the mean frames per second.
    pub viewer_fps_min: f64,
    pub viewer_fps_mean: f64,
    /// Share of produced frames that reached the viewers (the rest were dropped for slow
    /// readers, as designed).
    pub delivered_share: f64,
    pub latency: Latency,
    pub cells: Vec<CellLoad>,
    /// Server CPU over the measured window, in cores (this machine has `cores`).
    pub server_cpu_cores: f64,
    /// With remote cells: each agent's CPU over the window, in cores (each runs its cell's
    /// simulator, camera, perception and recorder).
    pub agent_cpu_cores: Option<Vec<f64>>,
    /// The benchmark's own CPU (the viewers), in cores: it shares the machine.
    pub client_cpu_cores: f64,
    pub cores: usize,
    /// Server resident memory, MB: after the warm-up, at the end, and the peak.
    pub server_rss_start_mb: f64,
    pub server_rss_end_mb: f64,
    pub server_rss_peak_mb: f64,
    /// The server exited 0 on SIGTERM within 20 s.
    pub clean_shutdown: bool,
    /// What the cells recorded, MB per second of the server's life (all cells).
    pub recorded_mb_per_s: f64,
    /// The hostile mix and how the server answered it, with `--hostile`.
    pub hostile: Option<Hostile>,
}

/// A socket that subscribes to every cell and never reads; true if the server closed it.
async fn unread_socket(addr: SocketAddr, cookie: String, cells: u8, end: Instant) -> bool {
    let origin = format!("http://{addr}");
    let Ok(mut socket) = crate::client::websocket(addr, Some(&cookie), Some(&origin)).await else {
        return false;
    };
    let subscribe = ClientMessage::Subscribe {
        cells: (1..=cells).collect(),
        depth: (1..=cells).collect(),
    };
    if socket
        .send(Message::Text(subscribe.to_json().into()))
        .await
        .is_err()
    {
        return false;
    }
    tokio::time::sleep_until(end.into()).await;
    // Whatever is buffered is read only now: a close frame from the server shows it gave up.
    let drained = tokio::time::timeout(Duration::from_secs(2), async {
        while let Some(message) = socket.next().await {
            match message {
                Ok(Message::Close(_)) | Err(_) => return true,
                Ok(_) => {}
            }
        }
        true
    })
    .await;
    drained.unwrap_or(false)
}

/// A socket whose one subscription names every cell `copies` times; it reads what it gets.
async fn duplicate_subscriber(
    addr: SocketAddr,
    cookie: String,
    cells: u8,
    copies: usize,
    end: Instant,
) {
    let origin = format!("http://{addr}");
    let Ok(mut socket) = crate::client::websocket(addr, Some(&cookie), Some(&origin)).await else {
        return;
    };
    let subscribe = ClientMessage::Subscribe {
        cells: (1..=cells)
            .cycle()
            .take(usize::from(cells) * copies)
            .collect(),
        depth: Vec::new(),
    };
    let _ = socket.send(Message::Text(subscribe.to_json().into())).await;
    let _ = tokio::time::timeout(end.saturating_duration_since(Instant::now()), async {
        while socket.next().await.is_some() {}
    })
    .await;
}

/// Bursts of wrong logins, once a second until `end`: (sent, refused 429/503, checked 401).
async fn login_bursts(addr: SocketAddr, burst: usize, end: Instant) -> (u64, u64, u64) {
    let (mut sent, mut refused, mut checked) = (0, 0, 0);
    let mut round = 0u64;
    while Instant::now() < end {
        let bodies: Vec<String> = (0..burst)
            .map(|k| {
                serde_json::json!({"username": format!("intruder{round}-{k}"), "password": "not the password"})
                    .to_string()
            })
            .collect();
        let origin = format!("http://{addr}");
        let answers = futures_util::future::join_all(bodies.iter().map(|body| {
            let headers = [("origin", origin.as_str())];
            async move {
                crate::client::http(addr, "POST", "/api/login", &headers, Some(body.as_bytes()))
                    .await
                    .map(|a| a.status)
            }
        }))
        .await;
        for status in answers.into_iter().flatten() {
            sent += 1;
            match status {
                429 | 503 => refused += 1,
                401 => checked += 1,
                _ => {}
            }
        }
        round += 1;
        tokio::time::sleep(
            Duration::from_secs(1).min(end.saturating_duration_since(Instant::now())),
        )
        .await;
    }
    (sent, refused, checked)
}

fn folder_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|entries| {
            entries
                .filter_map(|e| e.ok()?.metadata().ok())
                .map(|m| m.len())
                .sum()
        })
        .unwrap_or(0)
}

/// CPU seconds (user + system) of a process, from `/proc/<pid>/stat`.
fn cpu_seconds(pid: &str) -> anyhow::Result<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))?;
    // The command name may hold spaces; fields count from after its closing parenthesis.
    let after = stat
        .rsplit_once(')')
        .map(|(_, rest)| rest)
        .ok_or_else(|| anyhow::anyhow!("odd /proc/{pid}/stat"))?;
    let fields: Vec<&str> = after.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of the whole line, 12 and 13 after the name.
    let ticks: f64 = fields[11].parse::<f64>()? + fields[12].parse::<f64>()?;
    Ok(ticks / clock_ticks())
}

fn clock_ticks() -> f64 {
    std::process::Command::new("getconf")
        .arg("CLK_TCK")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(100.0)
}

fn rss_mb(pid: &str) -> anyhow::Result<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))?;
    let kb: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| anyhow::anyhow!("no VmRSS in /proc/{pid}/status"))?;
    Ok(kb / 1024.0)
}

fn percentile(sorted: &[u32], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let k = ((sorted.len() - 1) as f64 * q).round() as usize;
    f64::from(sorted[k]) / 1000.0
}

/// What one viewer saw in the measured window.
#[derive(Default)]
struct Seen {
    frames: u64,
    latencies_us: Vec<u32>,
    cells: Vec<Option<Track>>,
}

/// One cell's frames at one viewer: first and last (seq, capture µs), and the longest capture
/// gap between consecutive sequence numbers.
#[derive(Clone, Copy)]
struct Track {
    first: (u64, u64),
    last: (u64, u64),
    max_gap_us: u64,
}

async fn viewer(
    addr: SocketAddr,
    cookie: String,
    cells: u8,
    start: Instant,
    end: Instant,
) -> anyhow::Result<Seen> {
    let origin = format!("http://{addr}");
    let mut socket = crate::client::websocket(addr, Some(&cookie), Some(&origin)).await?;
    let subscribe = ClientMessage::Subscribe {
        cells: (1..=cells).collect(),
        depth: Vec::new(),
    };
    socket
        .send(Message::Text(subscribe.to_json().into()))
        .await?;
    let mut seen = Seen {
        cells: vec![None; usize::from(cells)],
        ..Seen::default()
    };
    loop {
        let now = Instant::now();
        if now >= end {
            break;
        }
        let Ok(message) = tokio::time::timeout(end - now, socket.next()).await else {
            break;
        };
        let Some(message) = message else {
            anyhow::bail!("the server closed a viewer's socket");
        };
        let Message::Binary(bytes) = message? else {
            continue;
        };
        if Instant::now() < start
            || bytes.len() < GRID_HEADER_BYTES
            || bytes[2] != GridKind::HeightMap as u8
        {
            continue;
        }
        let cell = usize::from(bytes[3]).wrapping_sub(1);
        let seq = u64::from_le_bytes(bytes[4..12].try_into().expect("8 bytes"));
        let captured = u64::from_le_bytes(bytes[24..32].try_into().expect("8 bytes"));
        seen.frames += 1;
        seen.latencies_us
            .push(unix_us().saturating_sub(captured).min(u64::from(u32::MAX)) as u32);
        if let Some(slot) = seen.cells.get_mut(cell) {
            *slot = Some(match *slot {
                None => Track {
                    first: (seq, captured),
                    last: (seq, captured),
                    max_gap_us: 0,
                },
                Some(track) => {
                    let (last_seq, last_t) = track.last;
                    let gap = if seq == last_seq + 1 {
                        track.max_gap_us.max(captured.saturating_sub(last_t))
                    } else {
                        track.max_gap_us
                    };
                    Track {
                        first: track.first,
                        last: (seq, captured),
                        max_gap_us: gap,
                    }
                }
            });
        }
    }
    let _ = socket.close(None).await;
    Ok(seen)
}

/// Writes a users file and config for the child server; returns (config path, password).
fn prepare(dir: &Path, spec: &LoadSpec) -> anyhow::Result<(PathBuf, String)> {
    std::fs::create_dir_all(dir)?;
    let users_file = dir.join("users.toml");
    let password = crate::users::random_password()?;
    let mut users = crate::users::Users::default();
    users.add("bench", crate::users::Role::Viewer, &password, true)?;
    users.save(&users_file)?;
    let config = dir.join("serve.toml");
    let mut text = format!(
        "[server]\naddr = \"127.0.0.1:0\"\nusers_file = {:?}\ndata_dir = {:?}\ncells = {}\nfps = {}\n",
        users_file.display().to_string(),
        dir.join("data").display().to_string(),
        spec.cells,
        spec.fps
    );
    if spec.remote {
        let mut dictionary = String::new();
        for cell in 1..=spec.cells {
            let secret = crate::users::random_password()?;
            dictionary.push_str(&format!("cell{cell}:{secret}\n"));
            std::fs::write(dir.join(format!("cell{cell}.password")), secret)?;
        }
        let dictionary_file = dir.join("agents.txt");
        std::fs::write(&dictionary_file, dictionary)?;
        let port = std::net::TcpListener::bind("127.0.0.1:0")?
            .local_addr()?
            .port();
        let cells: Vec<String> = (1..=spec.cells).map(|c| c.to_string()).collect();
        text.push_str(&format!(
            "remote_cells = [{}]\n\n[server.link]\nlisten = [\"tcp/127.0.0.1:{port}\"]\ndictionary_file = {:?}\n",
            cells.join(", "),
            dictionary_file.display().to_string()
        ));
    }
    std::fs::write(&config, text)?;
    Ok((config, password))
}

/// One `scoopnet cell` per cell, connecting where `config`'s `[server.link]` listens.
fn start_agents(
    spec: &LoadSpec,
    dir: &Path,
    config: &Path,
) -> anyhow::Result<Vec<tokio::process::Child>> {
    let text = std::fs::read_to_string(config)?;
    let endpoint = text
        .split("listen = [\"")
        .nth(1)
        .and_then(|rest| rest.split('"').next())
        .context("the link's endpoint in the benchmark's config")?
        .to_owned();
    let exe = std::env::current_exe().context("finding this executable")?;
    (1..=spec.cells)
        .map(|cell| {
            tokio::process::Command::new(&exe)
                .args([
                    "cell",
                    "--cell",
                    &cell.to_string(),
                    "--seed",
                    &cell.to_string(),
                ])
                .args(["--connect", &endpoint, "--fps", &spec.fps.to_string()])
                .arg("--password-file")
                .arg(dir.join(format!("cell{cell}.password")))
                .arg("--recordings")
                .arg(dir.join("data/recordings"))
                .env("RUST_LOG", "warn")
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .kill_on_drop(true)
                .spawn()
                .with_context(|| format!("starting the agent of cell {cell}"))
        })
        .collect()
}

/// Runs the benchmark (inside a tokio runtime); `progress(seconds_done, seconds_total)` is called once a second.
pub async fn run(
    spec: &LoadSpec,
    dir: &Path,
    progress: impl Fn(u64, u64),
) -> anyhow::Result<LoadReport> {
    anyhow::ensure!((1..=16).contains(&spec.cells), "--cells must be in [1, 16]");
    anyhow::ensure!(
        (1..=500).contains(&spec.viewers),
        "--viewers must be in [1, 500]"
    );
    anyhow::ensure!(
        spec.seconds > 0.0 && spec.seconds <= 600.0,
        "--seconds must be in (0, 600]"
    );
    let (config, password) = prepare(dir, spec)?;
    let exe = std::env::current_exe().context("finding this executable")?;
    let mut child = tokio::process::Command::new(exe)
        .args(["serve", "--config"])
        .arg(&config)
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .context("starting the server")?;
    let pid = child.id().context("the server's pid")?.to_string();
    let mut lines = BufReader::new(child.stderr.take().expect("piped")).lines();
    let addr: SocketAddr = tokio::time::timeout(Duration::from_secs(120), async {
        while let Some(line) = lines.next_line().await? {
            if let Some(rest) = line.split("listening on http://").nth(1) {
                let addr: String = rest
                    .chars()
                    .take_while(|c| c.is_ascii_digit() || *c == '.' || *c == ':')
                    .collect();
                return Ok(addr.parse()?);
            }
        }
        anyhow::bail!("the server exited before listening")
    })
    .await
    .context("the server did not start listening within 120 s")??;
    // Keep draining its log so it never blocks on a full pipe.
    let drain = tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
    let agents = if spec.remote {
        start_agents(spec, dir, &config)?
    } else {
        Vec::new()
    };
    let agent_pids: Vec<String> = agents
        .iter()
        .filter_map(|a| a.id().map(|id| id.to_string()))
        .collect();

    let served_from = Instant::now();
    let cookie = crate::client::login(addr, "bench", &password).await?;
    let start = Instant::now() + Duration::from_secs_f64(spec.warmup_seconds);
    let end = start + Duration::from_secs_f64(spec.seconds);
    let viewers: Vec<_> = (0..spec.viewers)
        .map(|_| tokio::spawn(viewer(addr, cookie.clone(), spec.cells, start, end)))
        .collect();
    let mut hostile = spec.hostile.then(Hostile::default);
    let mut hostile_tasks = None;
    if let Some(mix) = &hostile {
        let unread: Vec<_> = (0..mix.unread_sockets)
            .map(|_| tokio::spawn(unread_socket(addr, cookie.clone(), spec.cells, end)))
            .collect();
        let duplicates: Vec<_> = (0..mix.duplicate_subscribers)
            .map(|_| {
                tokio::spawn(duplicate_subscriber(
                    addr,
                    cookie.clone(),
                    spec.cells,
                    mix.duplicates_per_cell,
                    end,
                ))
            })
            .collect();
        let logins = tokio::spawn(async move {
            tokio::time::sleep_until(start.into()).await;
            login_bursts(addr, Hostile::default().login_burst, end).await
        });
        hostile_tasks = Some((unread, duplicates, logins));
    }

    tokio::time::sleep_until(start.into()).await;
    let (cpu0, own0) = (cpu_seconds(&pid)?, cpu_seconds("self")?);
    let agents0: Vec<f64> = agent_pids
        .iter()
        .map(|p| cpu_seconds(p))
        .collect::<anyhow::Result<_>>()
        .context("an agent stopped during the warm-up")?;
    let rss_start = rss_mb(&pid)?;
    let mut rss_peak = rss_start;
    let total_s = spec.seconds.ceil() as u64;
    let mut done_s = 0;
    while Instant::now() < end {
        tokio::time::sleep(
            Duration::from_secs(1).min(end.saturating_duration_since(Instant::now())),
        )
        .await;
        rss_peak = rss_peak.max(rss_mb(&pid)?);
        done_s += 1;
        progress(done_s.min(total_s), total_s);
    }
    let window = spec.seconds;
    let server_cpu_cores = (cpu_seconds(&pid)? - cpu0) / window;
    let client_cpu_cores = (cpu_seconds("self")? - own0) / window;
    let agent_cpu_cores = if spec.remote {
        let mut cores = Vec::new();
        for (p, before) in agent_pids.iter().zip(&agents0) {
            cores.push(
                (cpu_seconds(p).context("an agent stopped during the window")? - before) / window,
            );
        }
        Some(cores)
    } else {
        None
    };
    let rss_end = rss_mb(&pid)?;

    let mut seen = Vec::new();
    for task in viewers {
        seen.push(task.await.context("a viewer task")??);
    }
    if let (Some(mix), Some((unread, duplicates, logins))) = (hostile.as_mut(), hostile_tasks) {
        for task in unread {
            mix.unread_closed_by_server += u64::from(task.await.unwrap_or(false));
        }
        for task in duplicates {
            let _ = task.await;
        }
        let (sent, refused, checked) = logins.await.unwrap_or_default();
        (
            mix.logins_sent,
            mix.logins_refused_429_503,
            mix.logins_checked_401,
        ) = (sent, refused, checked);
    }

    // Stop the server the way an operator's init system would.
    let clean_shutdown = std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .is_ok_and(|s| s.success())
        && tokio::time::timeout(Duration::from_secs(20), child.wait())
            .await
            .is_ok_and(|status| status.is_ok_and(|s| s.success()));
    drain.abort();
    for pid in &agent_pids {
        let _ = std::process::Command::new("kill")
            .args(["-TERM", pid])
            .status();
    }
    for mut agent in agents {
        let _ = tokio::time::timeout(Duration::from_secs(10), agent.wait()).await;
    }
    let recorded_mb_per_s = folder_bytes(&dir.join("data/recordings")) as f64
        / 1e6
        / served_from.elapsed().as_secs_f64();

    let frames: u64 = seen.iter().map(|s| s.frames).sum();
    let fps: Vec<f64> = seen.iter().map(|s| s.frames as f64 / window).collect();
    let mut latencies: Vec<u32> = seen
        .iter()
        .flat_map(|s| s.latencies_us.iter().copied())
        .collect();
    latencies.sort_unstable();
    let cells: Vec<CellLoad> = (0..usize::from(spec.cells))
        .map(|k| {
            let per_viewer: Vec<_> = seen.iter().filter_map(|s| s.cells[k]).collect();
            let produced_fps = per_viewer
                .iter()
                .map(|t| {
                    (t.last.0 - t.first.0) as f64 / ((t.last.1 - t.first.1).max(1) as f64 / 1e6)
                })
                .fold(f64::NAN, f64::max);
            let max_gap_ms = per_viewer
                .iter()
                .map(|t| t.max_gap_us as f64 / 1000.0)
                .fold(0.0, f64::max);
            CellLoad {
                cell: k as u8 + 1,
                produced_fps,
                max_gap_ms,
            }
        })
        .collect();
    let produced: f64 =
        cells.iter().map(|c| c.produced_fps).sum::<f64>() * window * spec.viewers as f64;
    Ok(LoadReport {
        spec: spec.clone(),
        frames_per_s: frames as f64 / window,
        viewer_fps_min: fps.iter().copied().fold(f64::INFINITY, f64::min),
        viewer_fps_mean: fps.iter().sum::<f64>() / fps.len().max(1) as f64,
        delivered_share: frames as f64 / produced.max(1.0),
        latency: Latency {
            p50_ms: percentile(&latencies, 0.50),
            p90_ms: percentile(&latencies, 0.90),
            p99_ms: percentile(&latencies, 0.99),
            max_ms: percentile(&latencies, 1.0),
        },
        cells,
        server_cpu_cores,
        agent_cpu_cores,
        client_cpu_cores,
        cores: scoopnet_planner::cores(),
        server_rss_start_mb: rss_start,
        server_rss_end_mb: rss_end,
        server_rss_peak_mb: rss_peak,
        clean_shutdown,
        recorded_mb_per_s,
        hostile,
    })
}
