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
    /// the fused engine and each CPU backend of burn, then the PyTorch reference
    /// (`server/models/bench/torch_reference.py`) on the same nets, shapes and batch sizes,
    /// and the ratios: inference at batch 64 and 256, an Adam step at batch 16 (and 64 on the
    /// fused engine; several minutes). `make bench-torch` installs PyTorch and runs this.
    #[arg(long, conflicts_with_all = ["tradeoff", "cells"])]
    compare_torch: bool,
    /// The backends `--compare-torch` measures (default: all: `fused`, the fused CPU engine,
    /// and every burn CPU backend of this build: `flex`, and `ndarray` in a build with
    /// `--features ndarray`).
    #[arg(long, value_delimiter = ',', requires = "compare_torch")]
    backends: Vec<String>,
    /// The net sizes `--compare-torch` measures: `cpu` (the CPU default), `paper` (default:
    /// both).
    #[arg(long, value_delimiter = ',', requires = "compare_torch")]
    sizes: Vec<String>,
    /// Instead: this many Adam steps of the paper-size scoop & dump-net (batch 16, 48 × 64)
    /// on the training engine (the fused CPU engine; burn on a GPU when built with
    /// `--features gpu` or `cuda` and one is present; burn flex with
    /// `SCOOPNET_TRAIN_ENGINE=burn`), and the samples per second.
    #[arg(long, conflicts_with_all = ["tradeoff", "cells", "compare_torch"])]
    train_steps: Option<usize>,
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
        backends,
        sizes,
        train_steps,
        python,
    } = args;
    let config = sim.load()?;
    if let Some(steps) = train_steps {
        anyhow::ensure!(
            (1..=1_000_000).contains(&steps),
            "--train-steps must be in [1, 1000000]"
        );
        let (engine, name) = scoopnet_models::nets::training_engine();
        let seconds = scoopnet_models::nets::bench::train_steps_s(
            scoopnet_models::nets::NetKind::ScoopDump,
            &scoopnet_models::nets::NetConfig::paper(),
            [48, 64],
            scoopnet_models::nets::bench::NET_ONLY_TRAIN_BATCH,
            steps,
            &engine,
        );
        let per_step = seconds / steps as f64;
        let report = serde_json::json!({
            "device": name,
            "net": "scoop-dump, paper size (32 channels, 3 + 10 convs, 48 x 64)",
            "batch": scoopnet_models::nets::bench::NET_ONLY_TRAIN_BATCH,
            "steps": steps,
            "seconds": seconds,
            "step_s": per_step,
            "samples_per_s": scoopnet_models::nets::bench::NET_ONLY_TRAIN_BATCH as f64 / per_step,
            "paper_130k_steps_estimate_min": per_step * 130_000.0 / 60.0,
        });
        return print_report(&report, json);
    }
    if compare_torch {
        let python = match python.strip_prefix("~/") {
            Some(rest) => std::path::PathBuf::from(std::env::var("HOME")?).join(rest),
            None => std::path::PathBuf::from(python),
        };
        let measured = if backends.is_empty() {
            scoopnet_models::nets::cpu_backends().len()
        } else {
            backends.len()
        };
        let bar = indicatif::ProgressBar::new(
            (if sizes.is_empty() { 2 } else { sizes.len() } * 3 * (1 + measured)) as u64,
        );
        bar.set_style(
            indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} {msg} ({elapsed})")
                .expect("a valid template"),
        );
        let report = scoopnet_lab::bench::compare_torch(
            &config,
            &python,
            &backends,
            &sizes,
            sim.seed,
            |step| {
                bar.inc(1);
                bar.set_message(step.to_owned());
            },
        )?;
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
