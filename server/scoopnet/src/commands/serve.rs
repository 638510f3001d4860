//! `scoopnet serve`: the web app, its API and the cells (seven simulated ones by default).

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use scoopnet_planner::ModelRegistry;
use scoopnet_web::config::ConfigFile;
use scoopnet_world::SimConfig;

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// TOML configuration file; its `[server]` table sets the defaults for the flags below.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Address to listen on, e.g. 127.0.0.1:3000 (port 0 picks a free port).
    #[arg(long, value_name = "HOST:PORT")]
    addr: Option<SocketAddr>,
    /// Folder with the built browser bundle (`pkg/scoopnet.js`, `pkg/scoopnet_bg.wasm`).
    #[arg(long, value_name = "DIR", env = "SCOOPNET_SITE_ROOT")]
    site_root: Option<PathBuf>,
    /// Model weights: a folder with single/, scoop-dump/ and value/ checkpoints (default:
    /// the shipped weights in assets/models).
    #[arg(long, value_name = "DIR")]
    weights: Option<PathBuf>,
    /// Run one cell per recording instead of the simulated cells (each file plays in a loop).
    #[arg(long, value_name = "FILE", num_args = 1..)]
    replay: Vec<PathBuf>,
    /// The server's state goes here: accounts, sessions, recordings, run history, saved goals
    /// (default: the config's data_dir, `data`).
    #[arg(long, value_name = "DIR")]
    data_dir: Option<PathBuf>,
    /// The accounts file (default: users.toml in the data dir).
    #[arg(long, value_name = "FILE")]
    users: Option<PathBuf>,
    /// These cells are served by cell agents (`scoopnet cell --cell N`) that connect to
    /// `--link-listen`, instead of simulators in this process.
    #[arg(long, value_name = "N,N,...", value_delimiter = ',')]
    remote_cells: Vec<u8>,
    /// Where the agents connect (default: the config's server.link.listen,
    /// tcp/127.0.0.1:7447).
    #[arg(long, value_name = "ENDPOINT")]
    link_listen: Vec<String>,
    /// The agents' `user:password` lines (server.link.dictionary_file).
    #[arg(long, value_name = "FILE")]
    link_dictionary: Option<PathBuf>,
    /// For `tls/` link endpoints: the server's link certificate (PEM) and its key
    /// (server.link.tls_cert, tls_key); agents verify it with `scoopnet cell --link-ca`.
    #[arg(long, value_name = "FILE", requires = "link_tls_key")]
    link_tls_cert: Option<PathBuf>,
    #[arg(long, value_name = "FILE", requires = "link_tls_cert")]
    link_tls_key: Option<PathBuf>,
    /// Serve HTTPS with this certificate chain (PEM, leaf first; server.tls_cert): the
    /// session cookie becomes `Secure` and answers carry HSTS.
    #[arg(long, value_name = "FILE", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The HTTPS certificate's private key (PEM; server.tls_key).
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Agent user USER may serve these cells (repeatable; server.link.agent_cells). Without
    /// it, user `cellN` serves cell N and nothing else.
    #[arg(long, value_name = "USER=N,N,...")]
    agent_cells: Vec<String>,
    /// These cells run the particle world (beans as rigid grains in rapier; about 2 s of a
    /// core per action) instead of the height-field simulator.
    #[arg(long, value_name = "N,N,...", value_delimiter = ',')]
    particle_cells: Vec<u8>,
    /// `particles`: every cell that is not remote runs the particle world.
    #[arg(long, value_enum)]
    world: Option<super::World>,
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    let mut config = match &args.config {
        Some(path) => ConfigFile::load(path)?,
        None => ConfigFile::default(),
    }
    .server;
    if let Some(addr) = args.addr {
        config.addr = addr;
    }
    if let Some(site_root) = args.site_root {
        config.site_root = site_root;
    }
    if let Some(data_dir) = args.data_dir {
        config.data_dir = data_dir;
    }
    if let Some(users) = args.users {
        config.users = Some(users);
    }
    if !args.replay.is_empty() {
        config.replay = args.replay;
    }
    if !args.remote_cells.is_empty() {
        config.remote_cells = args.remote_cells;
    }
    if !args.particle_cells.is_empty() {
        config.particle_cells = args.particle_cells;
    }
    if args.world == Some(super::World::Particles) {
        config.particle_cells = (1..=config.cells)
            .filter(|n| !config.remote_cells.contains(n))
            .collect();
    }
    if !args.link_listen.is_empty() {
        config.link.listen = args.link_listen;
    }
    if let Some(file) = args.link_dictionary {
        config.link.dictionary_file = Some(file);
    }
    if args.link_tls_cert.is_some() {
        config.link.tls_cert = args.link_tls_cert;
        config.link.tls_key = args.link_tls_key;
    }
    if args.tls_cert.is_some() {
        config.tls_cert = args.tls_cert;
        config.tls_key = args.tls_key;
    }
    for entry in &args.agent_cells {
        let (user, cells) = entry
            .split_once('=')
            .with_context(|| format!("--agent-cells {entry:?}: USER=N,N,... expected"))?;
        let cells = cells
            .split(',')
            .map(|n| {
                n.trim()
                    .parse::<u8>()
                    .ok()
                    .filter(|n| (1..=7).contains(n))
                    .with_context(|| format!("--agent-cells {entry:?}: {n:?} is not a cell 1 to 7"))
            })
            .collect::<anyhow::Result<Vec<u8>>>()?;
        config
            .link
            .agent_cells
            .insert(user.trim().to_owned(), cells);
    }
    config.validate().map_err(anyhow::Error::msg)?;
    if !config
        .site_root
        .join("pkg")
        .join("scoopnet_bg.wasm")
        .exists()
    {
        tracing::warn!(
            site_root = %config.site_root.display(),
            "no browser bundle found; pages render but will not hydrate (run `make site`)"
        );
    }
    let sim = match &config.sim_config {
        Some(path) => SimConfig::from_toml_file(path)
            .with_context(|| format!("server.sim_config {}", path.display()))?,
        None => SimConfig::default(),
    };

    let users_file = config.users_file();
    let (users, first_password) = scoopnet_web::users::Users::ensure_initial(&users_file)?;
    if let Some(password) = first_password {
        tracing::warn!(
            file = %users_file.display(),
            "created account `operator` with password {password} (shown only now; change it with `scoopnet users add operator --role operator --replace`)"
        );
    }
    tracing::info!(accounts = users.users.len(), "users loaded");
    let models = ModelRegistry::load(&sim, args.weights.as_deref(), config.seed);
    if models.missing().is_empty() {
        tracing::info!(models = ?models.names(), "models loaded");
    } else {
        for (model, why) in models.missing() {
            tracing::warn!(model = model.name(), "not loaded: {why}");
        }
        tracing::warn!(
            models = ?models.names(),
            "serving without the nets above: run `scoopnet experiment --ship assets/models` or pass --weights"
        );
    }
    let cells = if config.replay.is_empty() {
        usize::from(config.cells)
    } else {
        config.replay.len()
    };
    let models = models.batched(cells);
    let runtime = tokio::runtime::Runtime::new().context("starting the tokio runtime")?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(config.addr)
            .await
            .with_context(|| format!("binding {}", config.addr))?;
        let local_addr = listener.local_addr()?;
        // Read before anything starts: a bad certificate is an error at once.
        let tls = match (&config.tls_cert, &config.tls_key) {
            (Some(cert), Some(key)) => Some(scoopnet_web::tls::server_config(cert, key)?),
            _ => None,
        };
        let state = scoopnet_web::start(&config, sim, models)?;
        let fleet = state.fleet.clone();
        let scheme = if tls.is_some() { "https" } else { "http" };
        tracing::info!(
            boot_id = format!("{:016x}", state.boot_id()),
            cells = fleet.cells.len(),
            data = %config.data_dir.display(),
            "listening on {scheme}://{local_addr}"
        );
        let shutdown = async {
            shutdown_signal().await;
            tracing::info!("shutting down: closing sockets, stopping runs, finishing recordings");
        };
        match tls {
            Some(tls) => {
                let listener = scoopnet_web::tls::TlsListener::new(listener, tls)?;
                scoopnet_web::serve(listener, state, shutdown).await
            }
            None => scoopnet_web::serve(listener, state, shutdown).await,
        }
        .context("serving")?;
        tokio::task::spawn_blocking(move || fleet.shutdown())
            .await
            .context("stopping the cells")?;
        tracing::info!("stopped");
        Ok(())
    })
}

pub(crate) async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(_) => std::future::pending().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = terminate => {}
    }
}
