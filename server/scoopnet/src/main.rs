//! `scoopnet`: the command-line entry point.
//!
//! Run `scoopnet --help` for the subcommands; `make run` builds the browser bundle and runs
//! `scoopnet serve`, which serves the app on http://127.0.0.1:3000.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use scoopnet::config::ConfigFile;
use scoopnet::{images, plan, sim_report};
use scoopnet::{progress_bar, web};
use scoopnet_planner::CemConfig;
use scoopnet_world::{ActionBounds, Cell, SimConfig, SimRng, Simulator};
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
    /// Run a fresh simulated cell toward a goal with the CEM policy and report the error
    /// after each action.
    Plan(PlanArgs),
    /// Measure model and planner throughput on this machine (and the heuristic's error).
    Bench {
        #[command(flatten)]
        sim: SimArgs,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
        /// Instead: train scoop & dump-nets of several widths and planning grids for the same
        /// number of steps on simulated transitions, and report each one's held-out error and
        /// CEM time at several candidate counts (takes tens of minutes).
        #[arg(long)]
        tradeoff: bool,
        /// Adam steps per net size in `--tradeoff`.
        #[arg(long, default_value_t = 600, requires = "tradeoff")]
        steps: usize,
        /// Instead: this many cells planning at once with one scoop & dump-net, shared as
        /// it is, one copy per core, and behind the cross-cell batcher.
        #[arg(long, conflicts_with = "tradeoff")]
        cells: Option<usize>,
    },
    /// Load-test the server on loopback: start `scoopnet serve` with simulated cells, connect
    /// websocket viewers that subscribe to every cell, and report frames per second, capture-to-
    /// arrival latency (p50/p90/p99), each cell's frame rate and longest gap, and the server's
    /// CPU and memory; then stop it with SIGTERM. Bounded: it ends after the warm-up and
    /// `--seconds`.
    Load(LoadArgs),
    /// The simulated cell: print its configuration, measure it, render it.
    Sim {
        #[command(subcommand)]
        command: SimCommand,
    },
    /// Collect training data as in the paper (§6.3): simulated cells in parallel, each running
    /// CEM over a model toward random goal piles, one MCAP file per cell per episode.
    /// Resumable: rerun the same command after an interruption.
    Collect(CollectArgs),
    /// Train a dynamics net from recordings: pre-training on the heuristic's predictions from
    /// recorded states, then the recorded transitions (Adam, the paper's losses). Writes
    /// losses.csv, checkpoint/ (resumable: rerun the same command) and final/.
    Train(TrainArgs),
    /// The paper's experiments end to end: collect phase 1 (heuristic), train a scoop &
    /// dump-net, collect phase 2 with it, train the single-, scoop & dump- and value-nets on
    /// both, then evaluate them (as `scoopnet eval`). Resumable: rerun the same command.
    Experiment(ExperimentArgs),
    /// Evaluate the models: (a) multi-step prediction error on recorded test episodes, then
    /// the pile and letter-G tasks (or the goal given) on fresh simulated trays. Writes CSV,
    /// JSON, SVG plots like the paper's Figure 5 and report.md.
    Eval(EvalArgs),
    /// Operator accounts in the users file (Argon2id hashes).
    Users {
        /// The users file (default: the server config's, users.toml).
        #[arg(long, value_name = "FILE", default_value = "users.toml", global = true)]
        file: PathBuf,
        #[command(subcommand)]
        command: UsersCommand,
    },
    /// MCAP recordings of cells (Foxglove schemas): record, inspect, export, recover.
    Record {
        #[command(subcommand)]
        command: RecordCommand,
    },
}

#[derive(Debug, clap::Args)]
struct CollectArgs {
    #[command(flatten)]
    sim: SimArgs,
    /// Output folder: cellN/episode-NNNN.mcap.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Cells in parallel.
    #[arg(long, default_value_t = 7)]
    cells: u32,
    /// Groups of two episodes per cell (a goal on each half, then the tray is reset).
    #[arg(long, default_value_t = 5)]
    groups: u32,
    /// Scoop & dumps per episode.
    #[arg(long, default_value_t = 75)]
    actions_per_episode: u32,
    /// The policy's model: phase 1 uses the heuristic, phase 2 a trained scoop & dump-net.
    #[arg(long, value_enum, default_value = "heuristic")]
    model: plan::ModelChoice,
    /// Checkpoint folder for a net model.
    #[arg(long, value_name = "DIR")]
    weights: Option<PathBuf>,
    /// CEM candidates per iteration.
    #[arg(long, default_value_t = 128)]
    candidates: usize,
    /// Share of actions drawn uniformly at random instead of planned (0 to 1).
    #[arg(long, default_value_t = 0.0)]
    explore: f64,
    /// Live depth frames streamed per action (recorded at 2 Hz).
    #[arg(long, default_value_t = 30)]
    live_frames: usize,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, clap::Args)]
struct ExperimentArgs {
    #[command(flatten)]
    sim: SimArgs,
    /// How much data, training and evaluation: quick (minutes), default (the shipped CPU
    /// weights, under 3 h on 2 cores), paper (the paper's sizes, for a GPU).
    #[arg(long, value_enum, default_value = "default")]
    profile: scoopnet::experiment::ProfileName,
    /// Output folder: data/, nets/, eval/, profile.toml, experiment.json.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Also copy the final weights, with provenance.json, here (e.g. assets/models).
    #[arg(long, value_name = "DIR")]
    ship: Option<PathBuf>,
    /// Print the profile as TOML and exit.
    #[arg(long)]
    print_profile: bool,
    /// A profile as TOML (start from `--print-profile`) in place of --profile.
    #[arg(long, value_name = "FILE")]
    profile_file: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
struct EvalArgs {
    #[command(flatten)]
    sim: SimArgs,
    /// Runs, actions and CEM settings of this profile's evaluation.
    #[arg(long, value_enum, default_value = "default")]
    profile: scoopnet::experiment::ProfileName,
    /// A folder with single/, scoop-dump/ and value/ checkpoints (default: the shipped
    /// weights in assets/models).
    #[arg(long, value_name = "DIR")]
    weights: Option<PathBuf>,
    /// Recordings whose test episodes feed the multi-step test (split by episode as
    /// `scoopnet train` splits them, with its default seed and fractions). None: skip it.
    #[arg(long, value_name = "DIR")]
    data: Vec<PathBuf>,
    /// Runs per model (overrides the profile).
    #[arg(long)]
    runs: Option<usize>,
    /// Actions per run (overrides the profile).
    #[arg(long)]
    actions: Option<usize>,
    /// Only these models (default: all of each task's).
    #[arg(long, value_enum, value_delimiter = ',')]
    models: Vec<plan::ModelChoice>,
    /// Instead of the pile and G tasks, one task with this goal.
    #[command(flatten)]
    goal: scoopnet::goals::GoalArgs,
    /// Output folder.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
}

#[derive(Debug, clap::Args)]
struct TrainArgs {
    /// Which net.
    #[arg(long, value_enum)]
    model: TrainModel,
    /// Output folder.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Training settings (TOML; see `scoopnet train --print-config`).
    #[arg(long = "train-config", value_name = "FILE")]
    train_config: Option<PathBuf>,
    /// Simulator TOML (the heuristic used for pre-training reads its geometry).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Print the default training settings as TOML and exit.
    #[arg(long)]
    print_config: bool,
    /// Recordings: MCAP files, or folders searched for them.
    recordings: Vec<PathBuf>,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum TrainModel {
    Single,
    ScoopDump,
    Value,
}

#[derive(Debug, Subcommand)]
enum RecordCommand {
    /// Record one simulated cell running CEM over the heuristic toward the paper's pile goal:
    /// depth frames, calibration, state estimates, goal, predictions, actions and events.
    Sim {
        #[command(flatten)]
        sim: SimArgs,
        /// Scoop & dumps to run.
        #[arg(long, default_value_t = 20)]
        actions: usize,
        /// Output MCAP file.
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
        /// Actions per episode (the tray is reset between episodes).
        #[arg(long, default_value_t = 75)]
        episode_actions: usize,
        /// Run the camera at its real frame rate (30 Hz) instead of as fast as possible.
        #[arg(long)]
        realtime: bool,
        /// Log time of the first frame, ns since the Unix epoch (default: now). Fix it for
        /// byte-identical recordings from the same seed.
        #[arg(long)]
        epoch_ns: Option<u64>,
        /// Live depth frames recorded per second (every frame of a state estimate is kept).
        #[arg(long, default_value_t = 2.0)]
        live_hz: f64,
        /// CEM candidates per iteration.
        #[arg(long, default_value_t = 64)]
        candidates: usize,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Print a recording's topics (schema, encoding, message count), time range and episodes.
    Inspect {
        file: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Write the height-maps as 16-bit PNG in mm (heightmap-NNNN.png, time order) and the
    /// actions as actions.csv.
    Export {
        file: PathBuf,
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
    },
    /// Write a complete, indexed copy of a crashed or damaged recording: everything up to the
    /// last intact chunk.
    Recover { input: PathBuf, output: PathBuf },
}

#[derive(Debug, Subcommand)]
enum UsersCommand {
    /// Add an account; the password is read from the first line of stdin.
    Add {
        name: String,
        #[arg(long, value_enum)]
        role: scoopnet::users::Role,
        /// Change an existing account's password and role.
        #[arg(long)]
        replace: bool,
    },
    /// List the accounts and their roles.
    List,
}

#[derive(Debug, Subcommand)]
enum SimCommand {
    /// Print the default simulator configuration as TOML (a starting point for --config).
    Config,
    /// Measure the simulator (conservation, angle of repose, scoop volumes, divider leak,
    /// perception error, noise floor, timings) from fresh seeded runs.
    Report {
        #[command(flatten)]
        sim: SimArgs,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Write PNGs of the height-map (colour map, legend in mm), the depth image and each
    /// action's action map (line red to green, blue dump dot, angle bars) for a few seeded
    /// random actions.
    Render {
        #[command(flatten)]
        sim: SimArgs,
        /// Output folder (created if missing).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Random actions to run; one set of images is written before and after each.
        #[arg(long, default_value_t = 3)]
        actions: usize,
    },
}

#[derive(Debug, clap::Args)]
struct PlanArgs {
    #[command(flatten)]
    sim: SimArgs,
    /// The model that scores CEM's candidates.
    #[arg(long, value_enum, default_value = "heuristic")]
    model: plan::ModelChoice,
    /// Checkpoint folder (config.json + weights.bpk) for the single, scoop-dump and value nets
    /// (default: the shipped weights, assets/models/<model>).
    #[arg(long, value_name = "DIR")]
    weights: Option<PathBuf>,
    /// The goal (default: the pile task's Gaussian pile on the empty half).
    #[command(flatten)]
    goal: scoopnet::goals::GoalArgs,
    /// Scoop & dump actions to run.
    #[arg(long, default_value_t = 20)]
    actions: usize,
    /// CEM: candidates per iteration (N).
    #[arg(long, default_value_t = CemConfig::default().candidates)]
    candidates: usize,
    /// CEM: elites the Gaussian is fitted to (K).
    #[arg(long, default_value_t = CemConfig::default().elites)]
    elites: usize,
    /// CEM: iterations (I).
    #[arg(long, default_value_t = CemConfig::default().iterations)]
    iterations: usize,
    /// Print one JSON object (errors_mm, planning times) instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, clap::Args)]
struct SimArgs {
    /// Simulator TOML overriding the defaults (see `scoopnet sim config`).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Seed for everything random.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

impl SimArgs {
    fn load(&self) -> anyhow::Result<SimConfig> {
        match &self.config {
            Some(path) => SimConfig::from_toml_file(path)
                .with_context(|| format!("loading simulator config {}", path.display())),
            None => Ok(SimConfig::default()),
        }
    }
}

#[derive(Debug, clap::Args)]
struct LoadArgs {
    /// Simulated cells the server runs.
    #[arg(long, default_value_t = 7)]
    cells: u8,
    /// Websocket viewers, each subscribed to every cell.
    #[arg(long, default_value_t = 50)]
    viewers: usize,
    /// Measured seconds, after a 5 s warm-up.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Scratch folder for the server's users file, recordings and run history (default: a
    /// fresh temporary folder, removed afterwards).
    #[arg(long, value_name = "DIR")]
    dir: Option<PathBuf>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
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
    /// Model weights: a folder with single/, scoop-dump/ and value/ checkpoints (default:
    /// the shipped weights in assets/models).
    #[arg(long, value_name = "DIR")]
    weights: Option<PathBuf>,
    /// Run one cell per recording instead of the simulated cells (each file plays in a loop).
    #[arg(long, value_name = "FILE", num_args = 1..)]
    replay: Vec<PathBuf>,
    /// Recordings and run history go here (default: the config's data_dir, `data`).
    #[arg(long, value_name = "DIR")]
    data_dir: Option<PathBuf>,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
        )
        // Logs go to stderr, so `--json` output on stdout stays parseable.
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Serve(args) => serve(args),
        Command::Sim { command } => sim(command),
        Command::Load(args) => load(args),
        Command::Record { command } => record(command),
        Command::Collect(args) => collect(args),
        Command::Train(args) => train(args),
        Command::Experiment(args) => experiment(args),
        Command::Users { file, command } => users(&file, command),
        Command::Eval(args) => eval(args),
        Command::Plan(args) => plan_command(args),
        Command::Bench {
            sim,
            json,
            cells: Some(cells),
            ..
        } => {
            let config = sim.load()?;
            anyhow::ensure!((1..=64).contains(&cells), "--cells must be in [1, 64]");
            let report = scoopnet::bench::cells(&config, sim.seed, cells, 3);
            print_report(&report, json)
        }
        Command::Bench {
            sim,
            json,
            tradeoff: true,
            steps,
            ..
        } => {
            let config = sim.load()?;
            let spec = scoopnet::tradeoff::TradeoffSpec {
                steps,
                ..Default::default()
            };
            let report = scoopnet::tradeoff::run(&config, &spec, sim.seed);
            print_report(&report, json)
        }
        Command::Bench { sim, json, .. } => {
            let config = sim.load()?;
            let spinner = indicatif::ProgressBar::new_spinner();
            spinner.set_message("benchmarking models and CEM");
            spinner.enable_steady_tick(std::time::Duration::from_millis(120));
            let report = scoopnet::bench::run(&config, sim.seed);
            spinner.finish_and_clear();
            print_report(&report, json)
        }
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
    if let Some(data_dir) = args.data_dir {
        config.data_dir = data_dir;
    }
    if !args.replay.is_empty() {
        config.replay = args.replay;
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

    let (users, first_password) = scoopnet::users::Users::ensure_initial(&config.users_file)?;
    if let Some(password) = first_password {
        tracing::warn!(
            file = %config.users_file.display(),
            "created account `operator` with password {password} (shown only now; change it with `scoopnet users add operator --role operator --replace`)"
        );
    }
    tracing::info!(accounts = users.users.len(), "users loaded");
    let hosted = plan::HostedModels::load(&sim, args.weights.as_deref(), config.seed);
    if hosted.missing.is_empty() {
        tracing::info!(models = ?hosted.names(), "models loaded");
    } else {
        for (model, why) in &hosted.missing {
            tracing::warn!(model = model.name(), "not loaded: {why}");
        }
        tracing::warn!(
            models = ?hosted.names(),
            "serving without the nets above: run `scoopnet experiment --ship assets/models` or pass --weights"
        );
    }
    let cells = if config.replay.is_empty() {
        usize::from(config.cells)
    } else {
        config.replay.len()
    };
    let (models, missing) = hosted.into_model_set(cells);
    let runtime = tokio::runtime::Runtime::new().context("starting the tokio runtime")?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(config.addr)
            .await
            .with_context(|| format!("binding {}", config.addr))?;
        let local_addr = listener.local_addr()?;
        let state = web::start(&config, sim, models, missing)?;
        let fleet = state.fleet.clone();
        tracing::info!(
            boot_id = format!("{:016x}", state.boot_id()),
            cells = fleet.cells.len(),
            data = %config.data_dir.display(),
            "listening on http://{local_addr}"
        );
        web::serve(listener, state, async {
            shutdown_signal().await;
            tracing::info!("shutting down: closing sockets, stopping runs, finishing recordings");
        })
        .await
        .context("serving")?;
        tokio::task::spawn_blocking(move || fleet.shutdown())
            .await
            .context("stopping the cells")?;
        tracing::info!("stopped");
        Ok(())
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

fn sim(command: SimCommand) -> anyhow::Result<()> {
    match command {
        SimCommand::Config => {
            print!("{}", SimConfig::default().to_toml());
            Ok(())
        }
        SimCommand::Report { sim, json } => {
            let config = sim.load()?;
            let spinner = indicatif::ProgressBar::new_spinner();
            spinner.enable_steady_tick(std::time::Duration::from_millis(120));
            let report = sim_report::run(&config, sim.seed, |step| {
                spinner.set_message(step.to_owned())
            });
            spinner.finish_and_clear();
            print_report(&report, json)
        }
        SimCommand::Render { sim, out, actions } => {
            let config = sim.load()?;
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let mut simulator = Simulator::new(config.clone(), sim.seed);
            let bounds = ActionBounds::for_tray(&config.tray);
            let mut rng = SimRng::seed_from_u64(sim.seed ^ 0x5eed);
            let max_mm = (config.tray.divider_height_cm * 10.0) as f32;
            for step in 0..=actions {
                if step > 0 {
                    let action = bounds.sample(&mut rng);
                    let outcome = simulator.step(&action)?;
                    let action_map = scoopnet_models::ActionMap::render(
                        &action,
                        simulator.tray().grid.nx,
                        simulator.tray().grid.ny,
                        simulator.tray().grid.cell_cm,
                    );
                    images::save_action_map(
                        &action_map,
                        8,
                        &out.join(format!("action-{step:02}.png")),
                    )?;
                    images::save_height_map(
                        &outcome.after_scoop,
                        max_mm,
                        8,
                        &out.join(format!("heightmap-{step:02}-scoop.png")),
                    )?;
                }
                images::save_height_map(
                    &simulator.height_map(),
                    max_mm,
                    8,
                    &out.join(format!("heightmap-{step:02}.png")),
                )?;
                let frame = simulator.depth_frame()?;
                images::save_depth_preview(&frame, &out.join(format!("depth-{step:02}.png")))?;
                images::save_depth_mm(&frame, &out.join(format!("depth-{step:02}-mm.png")))?;
            }
            println!("wrote {} actions' images to {}", actions, out.display());
            Ok(())
        }
    }
}

/// Prints a report as pretty JSON, or as an aligned key/value table.
fn collect(args: CollectArgs) -> anyhow::Result<()> {
    let config = args.sim.load()?;
    anyhow::ensure!(
        (0.0..=1.0).contains(&args.explore),
        "--explore must be in [0, 1], got {}",
        args.explore
    );
    // A net serves one batch at a time: one copy per core keeps the cores busy.
    let copies = if args.model.is_net() {
        plan::cores()
    } else {
        1
    };
    let models =
        args.model
            .load_dynamics_copies(&config, args.sim.seed, args.weights.as_deref(), copies)?;
    let models: Vec<&dyn scoopnet_models::Dynamics> = models.iter().map(|m| m.as_ref()).collect();
    let cem = scoopnet_planner::CemConfig::with_candidates(args.candidates);
    cem.validate()?;
    let spec = scoopnet_cells::CollectSpec {
        cells: args.cells,
        groups_per_cell: args.groups,
        actions_per_episode: args.actions_per_episode,
        seed: args.sim.seed,
        out_dir: args.out,
        cem,
        explore: args.explore,
        session: scoopnet_cells::SessionOptions {
            live_frames_per_action: args.live_frames,
            epoch_ns: 1_765_584_000_000_000_000,
            ..Default::default()
        },
        recorder: Default::default(),
    };
    let bar = progress_bar(spec.total_actions(), "collecting");
    let started = std::time::Instant::now();
    let report = scoopnet_cells::collect(&config, &spec, &models, &|n| bar.set_position(n))?;
    bar.finish_and_clear();
    tracing::info!(
        recorded = report.episodes_recorded,
        kept = report.episodes_kept,
        actions = report.actions,
        seconds = started.elapsed().as_secs_f64(),
        "collection done"
    );
    print_report(&report, args.json)
}

fn users(file: &std::path::Path, command: UsersCommand) -> anyhow::Result<()> {
    use scoopnet::users::Users;
    match command {
        UsersCommand::Add {
            name,
            role,
            replace,
        } => {
            let mut line = String::new();
            std::io::stdin()
                .read_line(&mut line)
                .context("reading the password from stdin")?;
            let password = line.trim_end_matches(['\r', '\n']);
            let mut users = Users::load(file)?.unwrap_or_default();
            users.add(&name, role, password, replace)?;
            users.save(file)?;
            tracing::info!(user = name, ?role, file = %file.display(), "account saved");
        }
        UsersCommand::List => {
            let users = Users::load(file)?
                .with_context(|| format!("no users file at {}", file.display()))?;
            for user in &users.users {
                println!("{}\t{:?}", user.name, user.role);
            }
        }
    }
    Ok(())
}

/// One progress bar per stage, in a shared MultiProgress. Without a terminal (a run in the
/// background) each stage logs its progress every 30 s instead.
fn stage_bars() -> impl Fn(&str, u64, u64) + Sync {
    use std::io::IsTerminal as _;
    let terminal = std::io::stderr().is_terminal();
    let multi = indicatif::MultiProgress::new();
    let bars: std::sync::Mutex<Vec<(String, indicatif::ProgressBar, std::time::Instant)>> =
        Default::default();
    move |stage: &str, done: u64, total: u64| {
        let mut bars = bars.lock().expect("progress lock");
        let k = match bars.iter().position(|(s, _, _)| s == stage) {
            Some(k) => k,
            None => {
                let bar = multi.add(progress_bar(total, stage.to_string()));
                bars.push((stage.to_string(), bar, std::time::Instant::now()));
                bars.len() - 1
            }
        };
        let (_, bar, logged) = &mut bars[k];
        bar.set_length(total);
        bar.set_position(done);
        let finished = done >= total;
        if !terminal && (finished || logged.elapsed().as_secs() >= 30) {
            *logged = std::time::Instant::now();
            let eta = bar.eta().as_secs();
            tracing::info!(stage, done, total, eta_s = eta, "progress");
        }
        if finished {
            bar.finish();
        }
    }
}

fn experiment(args: ExperimentArgs) -> anyhow::Result<()> {
    use scoopnet::experiment::{self, Profile};
    let profile = match &args.profile_file {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing profile {}", path.display()))?
        }
        None => Profile::get(args.profile),
    };
    if args.print_profile {
        print!("{}", toml::to_string(&profile)?);
        return Ok(());
    }
    let config = args.sim.load()?;
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let progress = stage_bars();
    let (results, log) = experiment::run(&config, &profile, args.sim.seed, &args.out, &progress)?;
    if let Some(ship) = &args.ship {
        experiment::ship(&args.out, ship, &command, &log, &results)?;
        tracing::info!(to = %ship.display(), "weights shipped with provenance.json");
    }
    println!(
        "{}",
        std::fs::read_to_string(args.out.join("eval/report.md"))?
    );
    Ok(())
}

fn eval(args: EvalArgs) -> anyhow::Result<()> {
    use scoopnet::experiment::{self, Profile, Task, Weights};
    let config = args.sim.load()?;
    let mut spec = Profile::get(args.profile).eval;
    spec.seed = args.sim.seed;
    spec.runs = args.runs.unwrap_or(spec.runs);
    spec.actions = args.actions.unwrap_or(spec.actions);
    let mut tasks = if args.goal.is_set() {
        let (name, goal) = args.goal.resolve(&config)?;
        vec![Task {
            name,
            goal,
            models: experiment::pile_models(),
        }]
    } else {
        experiment::paper_tasks(&config)?
    };
    if !args.models.is_empty() {
        for task in &mut tasks {
            task.models.retain(|m| args.models.contains(m));
        }
    }
    let weights = args
        .weights
        .as_deref()
        .map(Weights::in_dir)
        .unwrap_or_default();
    let files = scoopnet::experiment::mcap_files(&args.data)?;
    let dataset = if files.is_empty() {
        None
    } else {
        Some(scoopnet_recording::Dataset::load(&files)?)
    };
    let defaults = scoopnet::train::TrainConfig::default();
    let test: Vec<&scoopnet_recording::Episode> = match &dataset {
        Some(d) => d
            .split(
                defaults.validation_fraction,
                defaults.test_fraction,
                defaults.seed,
            )
            .test
            .iter()
            .map(|&e| &d.episodes[e])
            .collect(),
        None => Vec::new(),
    };
    let progress = stage_bars();
    experiment::evaluate(
        &config, &tasks, &test, &weights, &spec, &args.out, &progress,
    )?;
    println!("{}", std::fs::read_to_string(args.out.join("report.md"))?);
    Ok(())
}

fn train(args: TrainArgs) -> anyhow::Result<()> {
    use scoopnet::train::TrainConfig;
    if args.print_config {
        print!("{}", toml::to_string(&TrainConfig::default())?);
        return Ok(());
    }
    let config = match &args.train_config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?
        }
        None => TrainConfig::default(),
    };
    let sim = SimArgs {
        config: args.config.clone(),
        seed: config.seed,
    }
    .load()?;
    let recordings = scoopnet::experiment::mcap_files(&args.recordings)?;
    anyhow::ensure!(
        !recordings.is_empty(),
        "no .mcap recordings in {:?}",
        args.recordings
    );
    let kind = match args.model {
        TrainModel::Single => scoopnet_models::nets::NetKind::Single,
        TrainModel::ScoopDump => scoopnet_models::nets::NetKind::ScoopDump,
        TrainModel::Value => scoopnet_models::nets::NetKind::Value,
    };
    let bar = progress_bar(
        (config.pretrain_steps + config.train_steps) as u64,
        "training",
    );
    let report = scoopnet::train::train(
        &sim,
        kind,
        &config,
        &recordings,
        &args.out,
        |step, _, loss| {
            bar.set_position(step as u64);
            bar.set_message(format!("training, loss {loss:.5}"));
        },
    )?;
    bar.finish_and_clear();
    print_report(&report, args.json)
}

fn record(command: RecordCommand) -> anyhow::Result<()> {
    use scoopnet::record;
    match command {
        RecordCommand::Sim {
            sim,
            actions,
            out,
            episode_actions,
            realtime,
            epoch_ns,
            live_hz,
            candidates,
            json,
        } => {
            let config = sim.load()?;
            let epoch_ns = epoch_ns.unwrap_or_else(|| {
                std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_nanos() as u64)
            });
            let spec = record::RecordSimSpec {
                actions,
                seed: sim.seed,
                out,
                episode_actions,
                session: scoopnet_cells::SessionOptions {
                    epoch_ns,
                    realtime_fps: realtime.then_some(config.camera.fps),
                    ..Default::default()
                },
                recorder: scoopnet_recording::RecorderOptions {
                    live_depth_hz: live_hz,
                    ..Default::default()
                },
                cem: scoopnet_planner::CemConfig::with_candidates(candidates),
            };
            let bar = progress_bar(actions as u64, "recording");
            let report = record::record_sim(&config, &spec, |k| bar.set_position(k as u64))?;
            bar.finish_and_clear();
            print_report(&report, json)
        }
        RecordCommand::Inspect { file, json } => {
            let summary = scoopnet_recording::inspect(&file)?;
            if json {
                return print_report(&summary, true);
            }
            println!(
                "{}: {} messages, {:.1} s{}",
                summary.path.display(),
                summary.messages,
                summary.duration_s,
                if summary.complete {
                    ""
                } else {
                    " (unfinished: the recorder did not close it; see `record recover`)"
                }
            );
            println!("{:<32} {:<40} {:>8}", "topic", "schema", "messages");
            for t in &summary.topics {
                println!(
                    "{:<32} {:<40} {:>8}",
                    t.topic,
                    format!("{} ({})", t.schema_name, t.message_encoding),
                    t.messages
                );
            }
            for e in &summary.episodes {
                println!(
                    "cell {} episode {}: {} actions, {:.1} s{}",
                    e.cell,
                    e.episode,
                    e.actions,
                    (e.end_ns - e.start_ns) as f64 / 1e9,
                    if e.ended { "" } else { " (not ended)" }
                );
            }
            Ok(())
        }
        RecordCommand::Export { file, out } => {
            let report = record::export(&file, &out)?;
            print_report(&report, false)
        }
        RecordCommand::Recover { input, output } => {
            let report = scoopnet_recording::recover(&input, &output)?;
            print_report(&report, false)
        }
    }
}

fn load(args: LoadArgs) -> anyhow::Result<()> {
    let spec = scoopnet::load::LoadSpec {
        cells: args.cells,
        viewers: args.viewers,
        seconds: args.seconds,
        ..Default::default()
    };
    let (dir, temporary) = match args.dir {
        Some(dir) => (dir, false),
        None => (
            std::env::temp_dir().join(format!("scoopnet-load-{}", std::process::id())),
            true,
        ),
    };
    let runtime = tokio::runtime::Runtime::new().context("starting the tokio runtime")?;
    let report = runtime.block_on(scoopnet::load::run(&spec, &dir));
    if temporary {
        let _ = std::fs::remove_dir_all(&dir);
    }
    print_report(&report?, args.json)
}

fn print_report(report: &impl serde::Serialize, json: bool) -> anyhow::Result<()> {
    let value = serde_json::to_value(report)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&value)?);
    } else {
        for (key, value) in value.as_object().expect("reports are objects") {
            println!("{key:>28}  {value}");
        }
    }
    Ok(())
}

fn plan_command(args: PlanArgs) -> anyhow::Result<()> {
    let config = args.sim.load()?;
    let (goal_name, goal) = args.goal.resolve(&config)?;
    let cem = CemConfig {
        candidates: args.candidates,
        elites: args.elites,
        iterations: args.iterations,
        ..CemConfig::default()
    };
    let bar = indicatif::ProgressBar::new(args.actions as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} actions  {msg}  eta {eta}")
            .expect("valid template"),
    );
    let request = plan::PlanRequest {
        model: args.model,
        weights: args.weights.clone(),
        goal_name,
        goal,
        cem,
        actions: args.actions,
        seed: args.sim.seed,
    };
    let report = plan::run(&config, &request, |_, _, error| {
        bar.set_message(format!("error {error:.2} mm"));
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        for (step, error) in report.errors_mm.iter().enumerate() {
            println!("after {step:>3} actions: {error:7.3} mm");
        }
        println!(
            "planning: {:.3} s per action",
            report.mean_planning_s_per_action
        );
    }
    Ok(())
}
