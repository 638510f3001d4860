//! `scoopnet experiment` and `scoopnet eval`: the paper's experiments end to end, and the
//! evaluation alone.

use std::path::PathBuf;

use anyhow::Context;
use scoopnet_lab::progress_bar;
use scoopnet_planner::ModelChoice;

use super::SimArgs;
use crate::goal_args::GoalArgs;

#[derive(Debug, clap::Args)]
pub struct ExperimentArgs {
    #[command(flatten)]
    sim: SimArgs,
    /// How much data, training and evaluation: quick (minutes), default (the shipped CPU
    /// weights, under 3 h on 2 cores), paper (the paper's sizes, for a GPU).
    #[arg(long, value_enum, default_value = "default")]
    profile: scoopnet_lab::experiment::ProfileName,
    /// Output folder: data/, nets/, eval/, profile.toml, experiment.json.
    #[arg(long, value_name = "DIR", required_unless_present_any = ["print_profile", "dry_run"])]
    out: Option<PathBuf>,
    /// Also copy the final weights, with provenance.json and the evaluation, here (e.g.
    /// assets/models). With more than one training seed they ship only if the scoop &
    /// dump-net beats the heuristic on both tasks at every seed (see --ship-anyway).
    #[arg(long, value_name = "DIR")]
    ship: Option<PathBuf>,
    /// With --ship: ship the weights even when the scoop & dump-net does not win at every
    /// seed (provenance.json says so).
    #[arg(long, requires = "ship")]
    ship_anyway: bool,
    /// Print the profile as TOML and exit.
    #[arg(long)]
    print_profile: bool,
    /// Run nothing: measure a little of each stage's work on this machine and its training
    /// device (about a minute), and print each stage's estimated time.
    #[arg(long)]
    dry_run: bool,
    /// With --dry-run: print the estimate as JSON.
    #[arg(long, requires = "dry_run")]
    json: bool,
    /// A profile as TOML (start from `--print-profile`) in place of --profile.
    #[arg(long, value_name = "FILE")]
    profile_file: Option<PathBuf>,
    /// Training seeds of the nets (overrides the profile's `train_seeds`). After the
    /// evaluation, seeds 2.. retrain the scoop & dump-, single- and value-nets on the same data,
    /// plan the pile and G tasks with them against the heuristic and score them by the
    /// multi-step test (`eval/seeds.csv`, a section of report.md, `train_seeds` in
    /// provenance.json); 1 skips that study.
    #[arg(long, value_name = "N")]
    train_seeds: Option<u32>,
}

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    #[command(flatten)]
    sim: SimArgs,
    #[command(flatten)]
    search: super::SearchArgs,
    /// Runs, actions and CEM settings of this profile's evaluation.
    #[arg(long, value_enum, default_value = "default")]
    profile: scoopnet_lab::experiment::ProfileName,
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
    models: Vec<ModelChoice>,
    /// Only these of the paper's tasks (default: both).
    #[arg(long = "task", value_enum, value_delimiter = ',')]
    tasks: Vec<PaperTask>,
    /// Instead of the pile and G tasks, one task with this goal.
    #[command(flatten)]
    goal: GoalArgs,
    /// Instead of the pile and G tasks, the held-out set: 8 beds (the default one, other
    /// angles of repose, masses and scoop fills) each with a random goal no training or
    /// tuning used (default: 3 runs × 60 actions of the heuristic, scoop & dump-net,
    /// single-net and oracle; `out/heldout.md`).
    #[arg(long, conflicts_with_all = ["data", "calibrated", "tasks"])]
    held_out: bool,
    /// The world the task runs act in (`particles`: the particle world, which no model was
    /// trained on; there `oracle` is the height-field simulator planning as a model).
    #[command(flatten)]
    world: super::sim::WorldArgs,
    /// A height-field config calibrated to the world (`scoopnet sim calibrate`'s
    /// calibrated.toml): each task also runs that simulator as a model, named `calibrated`.
    #[arg(long, value_name = "FILE")]
    calibrated: Option<PathBuf>,
    /// Plan on the simulator's true height-map instead of the perceived one (what a cell's
    /// camera and perception make of it), to measure what perception costs each model.
    #[arg(long)]
    true_state: bool,
    /// Plan with the single- and scoop & dump-nets' predictions rescaled to keep the tray's
    /// volume: a net's error in the volume is otherwise scored as spill, which steers a net
    /// that loses media where it moves beans away from moving them (the nets then foresee no
    /// spill; what spills still counts in every error).
    #[arg(long)]
    conserve_volume: bool,
    /// Plan with the single- and scoop & dump-nets' predictions kept inside each action's
    /// reach (near the sweep and the dump point, as far as the simulator's spoon and pour can
    /// move beans): a change a net predicts where the spoon never goes, such as beans
    /// appearing in the goal's half from a scoop and dump in the other, is dropped.
    #[arg(long)]
    within_reach: bool,
    /// Output folder.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
}

/// One of the paper's two tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum PaperTask {
    /// The pile on the empty half.
    Pile,
    /// The letter G on the empty half, planned for as its holdable shape.
    G,
}

impl PaperTask {
    fn is(self, task: &scoopnet_lab::experiment::Task) -> bool {
        task.name.eq_ignore_ascii_case(match self {
            Self::Pile => "pile",
            Self::G => "G",
        })
    }
}

/// One progress bar per stage, in a shared MultiProgress. Without a terminal (a run in the
/// background) each stage logs its progress every 30 s instead.
pub(super) fn stage_bars() -> impl Fn(&str, u64, u64) + Sync {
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

pub fn run(args: ExperimentArgs) -> anyhow::Result<()> {
    use scoopnet_lab::experiment::{self, Profile};
    let profile = match &args.profile_file {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing profile {}", path.display()))?
        }
        None => Profile::get(args.profile),
    };
    let profile = Profile {
        train_seeds: args.train_seeds.unwrap_or(profile.train_seeds),
        ..profile
    };
    if args.print_profile {
        print!("{}", toml::to_string(&profile)?);
        return Ok(());
    }
    let config = args.sim.load()?;
    if args.dry_run {
        let estimate = experiment::estimate::estimate(&config, &profile, args.sim.seed, |what| {
            tracing::info!("measuring {what}")
        })?;
        if args.json {
            println!("{}", serde_json::to_string_pretty(&estimate)?);
        } else {
            println!("{}", estimate.table());
        }
        return Ok(());
    }
    let out = args
        .out
        .context("--out DIR is needed to run the experiment")?;
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let progress = stage_bars();
    let (results, log) = experiment::run(&config, &profile, args.sim.seed, &out, &progress)?;
    let study = if profile.train_seeds > 1 {
        let tasks = experiment::paper_tasks(&config)?;
        Some(experiment::seeds::run(
            &config,
            &profile,
            args.sim.seed,
            &out,
            &tasks,
            &results,
            &progress,
        )?)
    } else {
        None
    };
    if let Some(ship) = &args.ship {
        let wins = study
            .as_ref()
            .is_none_or(|s| s.wins_at_every_seed("scoop-dump", &["pile", "G"]));
        if wins || args.ship_anyway {
            experiment::ship(&out, ship, &command, &log, &results, study.as_ref())?;
            tracing::info!(to = %ship.display(), wins, "weights shipped with provenance.json");
        } else {
            tracing::warn!(
                "not shipping: the scoop & dump-net does not beat the heuristic on the pile and \
                 the G at every training seed (eval/report.md, \"Training seeds\"); \
                 --ship-anyway ships it regardless"
            );
        }
    }
    println!("{}", std::fs::read_to_string(out.join("eval/report.md"))?);
    Ok(())
}

pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    use scoopnet_lab::experiment::{self, Profile, Task, Weights};
    let config = args.sim.load()?;
    let mut spec = Profile::get(args.profile).eval;
    spec.seed = args.sim.seed;
    spec.runs = args.runs.unwrap_or(spec.runs);
    spec.actions = args.actions.unwrap_or(spec.actions);
    spec.world = args.world.load()?;
    spec.perceived = !args.true_state;
    spec.cem = args.search.apply(spec.cem.clone());
    if args.held_out {
        anyhow::ensure!(!args.goal.is_set(), "--held-out brings its own goals");
        spec.runs = args.runs.unwrap_or(3);
        spec.actions = args.actions.unwrap_or(60);
        let models = if args.models.is_empty() {
            vec![
                ModelChoice::Heuristic,
                ModelChoice::ScoopDump,
                ModelChoice::Single,
                ModelChoice::Oracle,
            ]
        } else {
            args.models.clone()
        };
        let mut weights = args
            .weights
            .as_deref()
            .map(Weights::in_dir)
            .unwrap_or_default();
        weights.conserve_volume = args.conserve_volume;
        weights.within_reach = args.within_reach;
        let progress = stage_bars();
        experiment::heldout::run(&config, &models, &weights, &spec, &args.out, &progress)?;
        println!("{}", std::fs::read_to_string(args.out.join("heldout.md"))?);
        return Ok(());
    }
    anyhow::ensure!(
        args.tasks.is_empty() || !args.goal.is_set(),
        "--task picks among the paper's tasks; a goal given (--goal, --glyph, --pile) replaces them"
    );
    let mut tasks = if args.goal.is_set() {
        let goal = args.goal.resolve(&config)?;
        vec![Task {
            name: goal.name.clone(),
            goal,
            models: experiment::pile_models(),
        }]
    } else {
        let mut tasks = experiment::paper_tasks(&config)?;
        if !args.tasks.is_empty() {
            tasks.retain(|t| args.tasks.iter().any(|k| k.is(t)));
        }
        tasks
    };
    if !args.models.is_empty() {
        for task in &mut tasks {
            task.models.retain(|m| args.models.contains(m));
        }
    }
    let mut weights = args
        .weights
        .as_deref()
        .map(Weights::in_dir)
        .unwrap_or_default();
    weights.conserve_volume = args.conserve_volume;
    weights.within_reach = args.within_reach;
    if let Some(path) = &args.calibrated {
        weights.calibrated = Some(
            scoopnet_world::SimConfig::from_toml_file(path)
                .with_context(|| format!("the calibrated config {}", path.display()))?,
        );
    }
    let files = scoopnet_lab::experiment::mcap_files(&args.data)?;
    let dataset = if files.is_empty() {
        None
    } else {
        Some(scoopnet_recording::Dataset::load(&files)?)
    };
    let defaults = scoopnet_lab::train::TrainConfig::default();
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
