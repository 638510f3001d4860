//! `scoopnet plan`: a fresh simulated cell toward a goal with the CEM policy.

use std::path::PathBuf;

use scoopnet_lab::plan;
use scoopnet_planner::{CemConfig, ModelChoice};

use super::{SearchArgs, SimArgs};
use crate::goal_args::GoalArgs;

#[derive(Debug, clap::Args)]
pub struct PlanArgs {
    #[command(flatten)]
    sim: SimArgs,
    /// The model that scores CEM's candidates.
    #[arg(long, value_enum, default_value = "heuristic")]
    model: ModelChoice,
    /// Checkpoint folder (config.json + weights.bpk) for the single, scoop-dump and value nets
    /// (default: the shipped weights, assets/models/<model>).
    #[arg(long, value_name = "DIR")]
    weights: Option<PathBuf>,
    /// The goal (default: the pile task's Gaussian pile on the empty half).
    #[command(flatten)]
    goal: GoalArgs,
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
    #[command(flatten)]
    search: SearchArgs,
    /// Print one JSON object instead of a table: per action (and before the first) the
    /// region error with spill (`region_error_mm`: mean |h − g| over the goal's region plus
    /// the spilled volume spread over it, mm; what CEM minimises), the same to the goal as
    /// drawn (`drawn_region_error_mm`), the whole-tray error with spill (`tray_errors_mm`),
    /// the paper's plain tray L1 (`tray_l1_mm`) and the cumulative spill (`spilled_cm3`); the
    /// planning times; the region (`region`: runs of cells, and `region_description`), the
    /// goal as drawn (`goal`), its holdable shape (`holdable_goal`) and their distance
    /// (`holdable_floor_mm`), and the final true state, as grids (width, height, cell_cm,
    /// heights_mm).
    #[arg(long)]
    json: bool,
    /// Plan from the simulator's true height-map instead of what the cell perceives (three
    /// depth frames fused by perception, as a cell's state estimate); the reported errors
    /// always use the true state.
    #[arg(long)]
    true_state: bool,
    /// The world the actions run in (`particles`: beans as rigid grains in rapier, about 4 s
    /// per action; the errors are of its true state).
    #[command(flatten)]
    world: super::sim::WorldArgs,
}

pub fn run(args: PlanArgs) -> anyhow::Result<()> {
    let config = args.sim.load()?;
    let goal = args.goal.resolve(&config)?;
    let cem = args.search.apply(CemConfig {
        candidates: args.candidates,
        elites: args.elites,
        iterations: args.iterations,
        ..CemConfig::default()
    });
    let bar = indicatif::ProgressBar::new(args.actions as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} actions  {msg}  eta {eta}")
            .expect("valid template"),
    );
    let request = plan::PlanRequest {
        model: args.model,
        weights: args.weights.clone(),
        goal,
        cem,
        actions: args.actions,
        seed: args.sim.seed,
        perceived: !args.true_state,
        world: args.world.load()?,
    };
    let report = plan::run(&config, &request, |_, _, error| {
        bar.set_message(format!("region error with spill {error:.2} mm"));
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "goal {} judged on {}; the planner targets the {} goal ({:.2} mm from the drawing)",
            report.goal_name, report.region_description, report.target, report.holdable_floor_mm
        );
        println!(
            "actions | region error with spill (mm) | to the drawn goal (mm) | whole-tray error with spill (mm) | tray L1 (mm) | spilled (cm³)"
        );
        for (step, error) in report.region_error_mm.iter().enumerate() {
            println!(
                "{step:>7} | {error:28.3} | {:22.3} | {:32.3} | {:12.3} | {:13.1}",
                report.drawn_region_error_mm[step],
                report.tray_errors_mm[step],
                report.tray_l1_mm[step],
                report.spilled_cm3[step]
            );
        }
        println!(
            "planning: {:.3} s per action",
            report.mean_planning_s_per_action
        );
    }
    Ok(())
}
