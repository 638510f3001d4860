//! `scoopnet cell`: one cell as its own process (a cell agent), joined to a server over Zenoh.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use scoopnet_cells::{LocalLink, RecordedCell, RecordingsDisk, SessionOptions};
use scoopnet_link::ZenohOptions;
use scoopnet_link::agent::AgentOptions;
use scoopnet_recording::RecorderOptions;
use scoopnet_recording::retention::RetentionPolicy;
use scoopnet_world::clock::{Clock, SystemClock};
use scoopnet_world::{CellId, Simulator};

use super::SimArgs;

#[derive(Debug, clap::Args)]
pub struct CellArgs {
    #[command(flatten)]
    sim: SimArgs,
    /// The cell's number (the server serves it when its `remote_cells` lists it).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u8).range(1..=16))]
    cell: u8,
    /// The server's Zenoh endpoint (its `server.link.listen`), retried until it answers:
    /// `tcp/HOST:PORT`, or `tls/HOST:PORT` for an encrypted link (with `--link-ca`).
    #[arg(long, value_name = "ENDPOINT", default_value = "tcp/127.0.0.1:7447")]
    connect: Vec<String>,
    /// For `tls/` endpoints: the CA certificate (PEM) that signed the server's link
    /// certificate; the server's name or address must be in that certificate.
    #[arg(long, value_name = "FILE")]
    link_ca: Option<PathBuf>,
    /// The user name this agent authenticates with (default: `cellN`).
    #[arg(long)]
    user: Option<String>,
    /// A file holding the agent's password (its first line), as in the server's dictionary.
    #[arg(long, value_name = "FILE", env = "SCOOPNET_CELL_PASSWORD_FILE")]
    password_file: PathBuf,
    /// Where the cell's recordings go (`cellN-<unix s>-0.mcap`), next to the camera.
    #[arg(long, value_name = "DIR", default_value = "data/cell-recordings")]
    recordings: PathBuf,
    /// Camera frames per second.
    #[arg(long, default_value_t = 30.0)]
    fps: f64,
    /// Live depth frames recorded per second, beside every frame of a state estimate.
    #[arg(long, default_value_t = 0.5)]
    record_live_hz: f64,
    /// A link silent this long is dropped (ms).
    #[arg(long, default_value_t = 1000)]
    lease_ms: u64,
}

pub fn run(args: CellArgs) -> anyhow::Result<()> {
    let config = args.sim.load()?;
    let cell = CellId(args.cell);
    let password = std::fs::read_to_string(&args.password_file)
        .with_context(|| format!("reading the password file {}", args.password_file.display()))?;
    let password = password.lines().next().unwrap_or("").trim().to_owned();
    anyhow::ensure!(
        !password.is_empty(),
        "the password file {} is empty",
        args.password_file.display()
    );
    anyhow::ensure!(
        args.fps.is_finite() && (0.5..=120.0).contains(&args.fps),
        "--fps: must be in [0.5, 120], got {}",
        args.fps
    );
    let zenoh = ZenohOptions {
        connect: args.connect.clone(),
        user: Some(
            args.user
                .clone()
                .unwrap_or_else(|| format!("cell{}", args.cell)),
        ),
        password: Some(password),
        lease_ms: args.lease_ms,
        tls_ca: args.link_ca.clone(),
        ..Default::default()
    };
    std::fs::create_dir_all(&args.recordings)
        .with_context(|| format!("creating {}", args.recordings.display()))?;
    let disk = RecordingsDisk::with_janitor(
        args.recordings.clone(),
        RetentionPolicy::default(),
        std::time::Duration::from_secs(10),
    );
    let seed = args.sim.seed;
    let clock: Arc<dyn Clock> = Arc::new(SystemClock);
    let session = SessionOptions {
        live_frames_per_action: 0,
        epoch_ns: clock.unix_us() * 1000,
        ..SessionOptions::default()
    };
    let recorded = RecordedCell::without_recording(
        Box::new(Simulator::new(config, seed)) as Box<dyn scoopnet_cells::Cell>,
        session,
    );
    let recorder = RecorderOptions {
        live_depth_hz: args.record_live_hz,
        ..Default::default()
    };
    let link = LocalLink::new(recorded, cell, disk, recorder, 0, clock);
    let mut options = AgentOptions::new(cell, format!("simulator (seed {seed})"), zenoh);
    options.fps = args.fps;

    // SIGINT or SIGTERM stops the agent between frames; its recording is finished cleanly.
    let stop = Arc::new(AtomicBool::new(false));
    let signals = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the signal handler")?;
    let flag = stop.clone();
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            signals.block_on(super::serve::shutdown_signal());
            tracing::info!("stopping: finishing the recording");
            flag.store(true, Ordering::Relaxed);
        })?;
    scoopnet_link::agent::run(link, &options, &stop)?;
    Ok(())
}
