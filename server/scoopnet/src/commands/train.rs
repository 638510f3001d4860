//! `scoopnet train`: a net from recordings.

use std::path::PathBuf;

use anyhow::Context;
use scoopnet_lab::progress_bar;

use super::{SimArgs, print_report};

#[derive(Debug, clap::Args)]
pub struct TrainArgs {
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
pub enum TrainModel {
    Single,
    ScoopDump,
    Value,
}

pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    use scoopnet_lab::train::TrainConfig;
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
    let recordings = scoopnet_lab::experiment::mcap_files(&args.recordings)?;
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
    let report = scoopnet_lab::train::train(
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
