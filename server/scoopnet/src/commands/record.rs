//! `scoopnet record`: MCAP recordings of cells: record, inspect, export, recover.

use std::path::PathBuf;

use scoopnet_lab::progress_bar;

use super::{SimArgs, print_report};

#[derive(Debug, clap::Subcommand)]
pub enum RecordCommand {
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

pub fn run(command: RecordCommand) -> anyhow::Result<()> {
    use scoopnet_lab::record;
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
            let epoch_ns = epoch_ns.unwrap_or_else(|| scoopnet_world::clock::unix_us() * 1000);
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
