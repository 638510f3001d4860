//! `scoopnet load`: the loopback load benchmark of the server.

use std::path::PathBuf;

use anyhow::Context;
use scoopnet_lab::progress_bar;

use super::print_report;

#[derive(Debug, clap::Args)]
pub struct LoadArgs {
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
    /// Also run the hostile mix during the window: 100 sockets that never read, 10 that name
    /// every cell 2,000 times in one subscription, 30 wrong logins a second.
    #[arg(long)]
    hostile: bool,
    /// Run the cells as agents (`scoopnet cell` processes joined over Zenoh on loopback) and
    /// report each agent's CPU beside the server's.
    #[arg(long)]
    remote: bool,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

pub fn run(args: LoadArgs) -> anyhow::Result<()> {
    let spec = scoopnet_web::load::LoadSpec {
        cells: args.cells,
        viewers: args.viewers,
        seconds: args.seconds,
        hostile: args.hostile,
        remote: args.remote,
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
    let bar = progress_bar(args.seconds.ceil() as u64, "load");
    let report = runtime.block_on(scoopnet_web::load::run(&spec, &dir, |done, total| {
        bar.set_length(total);
        bar.set_position(done);
    }));
    bar.finish_and_clear();
    if temporary {
        let _ = std::fs::remove_dir_all(&dir);
    }
    print_report(&report?, args.json)
}
