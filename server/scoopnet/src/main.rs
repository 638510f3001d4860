//! `scoopnet`: the command-line entry point. It parses the command line and hands each
//! subcommand to its module in [`commands`]; the work itself is in the `scoopnet-web` and
//! `scoopnet-lab` crates.
//!
//! Run `scoopnet --help` for the subcommands; `make run` builds the browser bundle and runs
//! `scoopnet serve`, which serves the app on http://127.0.0.1:3000.

mod commands;
#[cfg(feature = "lab")]
mod goal_args;

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use tracing_subscriber::EnvFilter;

/// scoopnet: teach robots to shape granular media with a spoon.
///
/// Hosts the learned models and the planner for seven cells (robot arm, spoon, tray of beans,
/// depth camera) and serves the operators' web app.
///
/// `make run` builds only `serve` and `users` (the embedded default, in half the build time);
/// `cargo build --release -p scoopnet` builds every subcommand.
#[derive(Debug, Parser)]
#[command(version, about, long_about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

// Parsed once per process: the size of its largest variant costs nothing (and without the
// lab's variants, `serve`'s arguments are the largest by far).
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
enum Command {
    /// Serve the web app and its websocket API.
    Serve(commands::serve::ServeArgs),
    #[cfg(feature = "remote")]
    /// Run one cell as its own process, as on a robot's controller PC: the cell (a simulator
    /// here), its perception and its recordings, joined to `scoopnet serve --remote-cells`
    /// over Zenoh (authenticated by user name and password). Stops cleanly on Ctrl-C or
    /// SIGTERM.
    Cell(commands::cell::CellArgs),
    #[cfg(feature = "lab")]
    /// Run a fresh simulated cell toward a goal with the CEM policy and report the error
    /// after each action.
    Plan(commands::plan::PlanArgs),
    #[cfg(feature = "lab")]
    /// Measure model and planner throughput on this machine (and the heuristic's error).
    Bench(commands::bench::BenchArgs),
    #[cfg(feature = "lab")]
    /// Load-test the server on loopback: start `scoopnet serve` with simulated cells, connect
    /// websocket viewers that subscribe to every cell, and report frames per second, capture-to-
    /// arrival latency (p50/p90/p99), each cell's frame rate and longest gap, and the server's
    /// CPU and memory; then stop it with SIGTERM. Bounded: it ends after the warm-up and
    /// `--seconds`.
    Load(commands::load::LoadArgs),
    #[cfg(feature = "lab")]
    /// The simulated cell: print its configuration, measure it, render it.
    Sim {
        #[command(subcommand)]
        command: commands::sim::SimCommand,
    },
    #[cfg(feature = "lab")]
    /// Collect training data as in the paper (§6.3): simulated cells in parallel, each running
    /// CEM over a model toward random goal piles, one MCAP file per cell per episode.
    /// Resumable: rerun the same command after an interruption.
    Collect(commands::collect::CollectArgs),
    #[cfg(feature = "lab")]
    /// Train a dynamics net from recordings: pre-training on the heuristic's predictions from
    /// recorded states, then the recorded transitions (Adam, the paper's losses). Writes
    /// losses.csv, checkpoint/ (resumable: rerun the same command) and final/.
    Train(commands::train::TrainArgs),
    #[cfg(feature = "lab")]
    /// The paper's experiments end to end: collect phase 1 (heuristic), train a scoop &
    /// dump-net, collect phase 2 with it, train the single-, scoop & dump- and value-nets on
    /// both, then evaluate them (as `scoopnet eval`). Resumable: rerun the same command.
    Experiment(commands::experiment::ExperimentArgs),
    #[cfg(feature = "lab")]
    /// Evaluate the models: (a) multi-step prediction error on recorded test episodes, then
    /// the pile and letter-G tasks (or the goal given) on fresh simulated trays. Writes CSV,
    /// JSON, SVG plots like the paper's Figure 5 and report.md.
    Eval(commands::experiment::EvalArgs),
    #[cfg(feature = "lab")]
    /// Why a model plans as it does: along trajectories toward a goal, score the same random
    /// candidate actions with each model and with the truth (the simulator, stepped), and
    /// report how each model ranks the actions that truly help, and what its best candidate
    /// and its own CEM pick truly do.
    Diagnose(commands::diagnose::DiagnoseArgs),
    /// Operator accounts in the users file (Argon2id hashes).
    Users {
        /// The users file (default: `serve`'s, users.toml in its data dir `data`).
        #[arg(
            long,
            value_name = "FILE",
            default_value = "data/users.toml",
            global = true
        )]
        file: PathBuf,
        #[command(subcommand)]
        command: commands::users::UsersCommand,
    },
    #[cfg(feature = "lab")]
    /// MCAP recordings of cells (Foxglove schemas): record, inspect, export, recover.
    Record {
        #[command(subcommand)]
        command: commands::record::RecordCommand,
    },
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
        )
        // Logs go to stderr, so `--json` output on stdout stays parseable.
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Serve(args) => commands::serve::run(args),
        #[cfg(feature = "remote")]
        Command::Cell(args) => commands::cell::run(args),
        #[cfg(feature = "lab")]
        Command::Plan(args) => commands::plan::run(args),
        #[cfg(feature = "lab")]
        Command::Bench(args) => commands::bench::run(args),
        #[cfg(feature = "lab")]
        Command::Load(args) => commands::load::run(args),
        #[cfg(feature = "lab")]
        Command::Sim { command } => commands::sim::run(command),
        #[cfg(feature = "lab")]
        Command::Collect(args) => commands::collect::run(args),
        #[cfg(feature = "lab")]
        Command::Train(args) => commands::train::run(args),
        #[cfg(feature = "lab")]
        Command::Experiment(args) => commands::experiment::run(args),
        #[cfg(feature = "lab")]
        Command::Eval(args) => commands::experiment::eval(args),
        #[cfg(feature = "lab")]
        Command::Diagnose(args) => commands::diagnose::run(args),
        Command::Users { file, command } => commands::users::run(&file, command),
        #[cfg(feature = "lab")]
        Command::Record { command } => commands::record::run(command),
    }
}
