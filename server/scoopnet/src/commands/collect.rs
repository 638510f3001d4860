//! `scoopnet collect`: the paper's data collection on simulated cells in parallel.

use std::path::PathBuf;

use scoopnet_lab::progress_bar;
use scoopnet_planner::ModelChoice;

use super::{SimArgs, print_report};

#[derive(Debug, clap::Args)]
pub struct CollectArgs {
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
    model: ModelChoice,
    /// Checkpoint folder for a net model.
    #[arg(long, value_name = "DIR")]
    weights: Option<PathBuf>,
    /// CEM candidates per iteration.
    #[arg(long, default_value_t = 128)]
    candidates: usize,
    /// The episodes' goals: `paper` (a pile at a corner or the centre of each half in turn,
    /// judged over the whole tray; candidates drawn uniformly, as the paper collects) or
    /// `operator` (random piles, letters and strokes on either half or across both, each
    /// judged on its region and planned for as its holdable shape, by the default guided CEM).
    #[arg(long, value_enum, default_value = "paper")]
    goals: GoalsArg,
    /// Share of actions drawn uniformly at random instead of planned (0 to 1).
    #[arg(long, default_value_t = 0.0)]
    explore: f64,
    /// Live depth frames streamed per action (recorded at 2 Hz).
    #[arg(long, default_value_t = 30)]
    live_frames: usize,
    /// The world the cells run (`particles`: beans as rigid grains; about 4 s per action).
    #[command(flatten)]
    world: super::sim::WorldArgs,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum GoalsArg {
    Paper,
    Operator,
}

pub fn run(args: CollectArgs) -> anyhow::Result<()> {
    let config = args.sim.load()?;
    anyhow::ensure!(
        (0.0..=1.0).contains(&args.explore),
        "--explore must be in [0, 1], got {}",
        args.explore
    );
    // A net serves one batch at a time: one copy per core keeps the cores busy.
    let copies = if args.model.is_net() {
        scoopnet_planner::cores()
    } else {
        1
    };
    let models =
        args.model
            .load_dynamics_copies(&config, args.sim.seed, args.weights.as_deref(), copies)?;
    let models: Vec<&dyn scoopnet_models::Dynamics> = models.iter().map(|m| m.as_ref()).collect();
    // The paper's collection: candidates drawn uniformly toward the pile alone; operators'
    // goals with the planner a server uses.
    let (goals, base) = match args.goals {
        GoalsArg::Paper => (
            scoopnet_cells::CollectGoals::PaperPiles,
            scoopnet_planner::CemConfig::paper(),
        ),
        GoalsArg::Operator => (
            scoopnet_cells::CollectGoals::Operator(Default::default()),
            scoopnet_planner::CemConfig::default(),
        ),
    };
    let cem = scoopnet_planner::CemConfig {
        candidates: args.candidates,
        elites: (args.candidates / 8).max(2),
        ..base
    };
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
        goals,
    };
    let bar = progress_bar(spec.total_actions(), "collecting");
    let started = std::time::Instant::now();
    let world = args.world.load()?;
    let make_world = |seed| world.fresh(&config, seed) as Box<dyn scoopnet_world::Cell>;
    let report = scoopnet_cells::collect::collect_in(&config, &spec, &models, &make_world, &|n| {
        bar.set_position(n)
    })?;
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
