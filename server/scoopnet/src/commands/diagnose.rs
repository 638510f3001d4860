//! `scoopnet diagnose`: how each model ranks the actions that truly help.

use std::path::PathBuf;

use scoopnet_lab::diagnose::{DiagnoseSpec, EnsembleMember, diagnose};
use scoopnet_lab::progress_bar;
use scoopnet_planner::{CemConfig, ModelChoice};

use super::SimArgs;
use crate::goal_args::GoalArgs;

#[derive(Debug, clap::Args)]
pub struct DiagnoseArgs {
    #[command(flatten)]
    sim: SimArgs,
    /// A folder with single/, scoop-dump/ and value/ checkpoints (default: the shipped
    /// weights in assets/models).
    #[arg(long, value_name = "DIR")]
    weights: Option<PathBuf>,
    /// The models to diagnose.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "oracle,heuristic,single,scoop-dump,value"
    )]
    models: Vec<ModelChoice>,
    /// The goal (default: the pile task's goal, holding the tray's media).
    #[command(flatten)]
    goal: GoalArgs,
    /// Trajectories from fresh trays (CEM over the --drive model toward the goal).
    #[arg(long, default_value_t = DiagnoseSpec::default().trajectories)]
    trajectories: usize,
    /// The model whose CEM plans drive the trajectories: the heuristic, or a net (from
    /// --weights) to diagnose the states its own plans lead to.
    #[arg(long, value_enum, default_value = "heuristic")]
    drive: ModelChoice,
    /// States taken along each trajectory, the fresh tray first.
    #[arg(long, default_value_t = DiagnoseSpec::default().states_per_trajectory)]
    states: usize,
    /// Actions between two states.
    #[arg(long, default_value_t = DiagnoseSpec::default().stride)]
    stride: usize,
    /// Random candidate actions scored at each state.
    #[arg(long, default_value_t = DiagnoseSpec::default().candidates)]
    candidates: usize,
    /// The size of a model's top (default: CEM's elites).
    #[arg(long, default_value_t = DiagnoseSpec::default().top)]
    top: usize,
    /// Each model's own CEM search: candidates per iteration (N).
    #[arg(long, default_value_t = CemConfig::default().candidates)]
    cem_candidates: usize,
    /// Each model's own CEM search: iterations (I).
    #[arg(long, default_value_t = CemConfig::default().iterations)]
    cem_iterations: usize,
    /// Take the nets' predicted changes below this many mm as no change (0: off).
    #[arg(long, default_value_t = 0.0)]
    deadband_mm: f32,
    /// Rescale the nets' predicted changes to conserve the tray's volume (a net's predicted
    /// loss of volume is otherwise scored as spill).
    #[arg(long)]
    conserve_mass: bool,
    /// Also diagnose the mean of these dynamics models' predictions: two or more, each
    /// `model` (its weights from --weights) or `model=DIR` (e.g. nets of one kind trained
    /// with different seeds: `single=runs/a/best,single=runs/b/best`).
    #[arg(long, value_delimiter = ',', value_name = "MODEL[=DIR]")]
    ensemble: Vec<EnsembleMember>,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

pub fn run(args: DiagnoseArgs) -> anyhow::Result<()> {
    let config = args.sim.load()?;
    let goal = args.goal.resolve(&config)?.into_goal();
    let spec = DiagnoseSpec {
        trajectories: args.trajectories,
        states_per_trajectory: args.states,
        stride: args.stride,
        drive: args.drive,
        candidates: args.candidates,
        top: args.top,
        cem: CemConfig {
            candidates: args.cem_candidates,
            iterations: args.cem_iterations,
            ..CemConfig::default()
        },
        seed: args.sim.seed,
        deadband_mm: args.deadband_mm,
        conserve_mass: args.conserve_mass,
        ensemble: args.ensemble,
    };
    let bar = progress_bar(
        (spec.trajectories * spec.states_per_trajectory) as u64,
        "states",
    );
    let d = diagnose(
        &config,
        &goal,
        &args.models,
        args.weights.as_deref(),
        &spec,
        &|done, _| bar.set_position(done as u64),
    )?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&d)?);
    } else {
        print!("{}", d.table());
    }
    Ok(())
}
