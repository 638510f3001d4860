//! `scoopnet bench`: model and planner throughput, the size/speed trade-off, and cells planning
//! at once.

use super::{SimArgs, print_report};

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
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
    /// Instead: every net (single, scoop & dump, value) at the CPU-default and paper sizes on
    /// each CPU backend of burn, then the PyTorch reference
    /// (`server/models/bench/torch_reference.py`) on the same nets, shapes and batch sizes,
    /// and the ratios: inference at batch 64 and 256, an Adam step at batch 16 (several
    /// minutes). `make bench-torch` installs PyTorch and runs this.
    #[arg(long, conflicts_with_all = ["tradeoff", "cells"])]
    compare_torch: bool,
    /// The Python with PyTorch for `--compare-torch`.
    #[arg(
        long,
        env = "SCOOPNET_TORCH_PYTHON",
        default_value = "~/.cache/scoopnet-tools/torch-venv/bin/python"
    )]
    python: String,
}

pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    let BenchArgs {
        sim,
        json,
        tradeoff,
        steps,
        cells,
        compare_torch,
        python,
    } = args;
    let config = sim.load()?;
    if compare_torch {
        let python = match python.strip_prefix("~/") {
            Some(rest) => std::path::PathBuf::from(std::env::var("HOME")?).join(rest),
            None => std::path::PathBuf::from(python),
        };
        let bar = indicatif::ProgressBar::new(2 * 3 * 3);
        bar.set_style(
            indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} {msg} ({elapsed})")
                .expect("a valid template"),
        );
        let report = scoopnet_lab::bench::compare_torch(&config, &python, sim.seed, |step| {
            bar.inc(1);
            bar.set_message(step.to_owned());
        })?;
        bar.finish_and_clear();
        if json {
            println!("{}", serde_json::to_string_pretty(&report)?);
        } else {
            print!("{}", report.table());
        }
        return Ok(());
    }
    if let Some(cells) = cells {
        anyhow::ensure!((1..=64).contains(&cells), "--cells must be in [1, 64]");
        let report = scoopnet_lab::bench::cells(&config, sim.seed, cells, 3);
        return print_report(&report, json);
    }
    if tradeoff {
        let spec = scoopnet_lab::tradeoff::TradeoffSpec {
            steps,
            ..Default::default()
        };
        let report = scoopnet_lab::tradeoff::run(&config, &spec, sim.seed);
        return print_report(&report, json);
    }
    let spinner = indicatif::ProgressBar::new_spinner();
    spinner.set_message("benchmarking models and CEM");
    spinner.enable_steady_tick(std::time::Duration::from_millis(120));
    let report = scoopnet_lab::bench::run(&config, sim.seed);
    spinner.finish_and_clear();
    print_report(&report, json)
}
