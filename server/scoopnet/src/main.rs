//! `scoopnet`: the command-line entry point.
//!
//! Run `scoopnet --help` for the subcommands; `make run` builds the browser bundle and runs
//! `scoopnet serve`, which serves the app on http://127.0.0.1:3000.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use scoopnet::config::ConfigFile;
use scoopnet::web::{self, WebState};
use tracing_subscriber::EnvFilter;

/// scoopnet: teach robots to shape granular media with a spoon.
///
/// Hosts the learned models and the planner for seven cells (robot arm, spoon, tray of beans,
/// depth camera) and serves the operators' web app.
#[derive(Debug, Parser)]
#[command(version, about, long_about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Serve the web app and its websocket API.
    Serve(ServeArgs),
}

#[derive(Debug, clap::Args)]
struct ServeArgs {
    /// TOML configuration file; its `[server]` table sets the defaults for the flags below.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Address to listen on, e.g. 127.0.0.1:3000 (port 0 picks a free port).
    #[arg(long, value_name = "HOST:PORT")]
    addr: Option<SocketAddr>,
    /// Folder with the built browser bundle (`pkg/scoopnet.js`, `pkg/scoopnet_bg.wasm`).
    #[arg(long, value_name = "DIR", env = "SCOOPNET_SITE_ROOT")]
    site_root: Option<PathBuf>,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
        )
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Serve(args) => serve(args),
    }
}

fn serve(args: ServeArgs) -> anyhow::Result<()> {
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

    let runtime = tokio::runtime::Runtime::new().context("starting the tokio runtime")?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(config.addr)
            .await
            .with_context(|| format!("binding {}", config.addr))?;
        let local_addr = listener.local_addr()?;
        let state = WebState::new(&config);
        let shutdown_state = state.clone();
        tracing::info!(
            boot_id = format!("{:016x}", state.boot_id()),
            "listening on http://{local_addr}"
        );
        axum::serve(listener, web::router(state))
            .with_graceful_shutdown(async move {
                shutdown_signal().await;
                tracing::info!("shutting down");
                shutdown_state.begin_shutdown();
            })
            .await
            .context("serving")
    })
}

async fn shutdown_signal() {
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
