//! `scoopnet sim`: the simulated cell's configuration, report and renderings.

use std::path::PathBuf;

use anyhow::Context;
use scoopnet_lab::calibrate::{self, CalibrationSpec};
use scoopnet_lab::worlds::WorldChoice;
use scoopnet_lab::{images, particle_report, sim_report};
use scoopnet_world::{ActionBounds, SimConfig, SimRng};

use super::experiment::stage_bars;
use super::{SimArgs, load_particles, print_report};

pub use super::World;

/// Which world, and the particle world's settings.
#[derive(Debug, Clone, clap::Args)]
pub struct WorldArgs {
    /// Which world to act in.
    #[arg(long, value_enum, default_value_t = World::HeightField)]
    pub world: World,
    /// The particle world's settings (TOML, the `ParticleConfig` fields; defaults for what it
    /// leaves out).
    #[arg(long, value_name = "FILE")]
    pub particles: Option<PathBuf>,
}

impl WorldArgs {
    pub fn load(&self) -> anyhow::Result<WorldChoice> {
        Ok(match self.world {
            World::HeightField => WorldChoice::HeightField,
            World::Particles => WorldChoice::Particles(load_particles(self.particles.as_deref())?),
        })
    }
}

#[derive(Debug, clap::Subcommand)]
pub enum SimCommand {
    /// Print the default simulator configuration as TOML (a starting point for --config).
    Config,
    /// Measure the simulator (conservation, angle of repose, scoop volumes, divider leak,
    /// perception error, noise floor, timings) from fresh seeded runs.
    ///
    /// `--world particles` measures the particle world instead (beans as rigid grains in
    /// rapier): its grains, the angle of repose measured by pouring, where one spoonful lands
    /// on the bare floor, the cone twenty spoonfuls make at one point, scoop volumes, divider
    /// leak, mass, perception and the time per action (a few minutes).
    Report {
        #[command(flatten)]
        sim: SimArgs,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
        /// Which world to measure.
        #[arg(long, value_enum, default_value_t = World::HeightField)]
        world: World,
        /// The particle world's settings (TOML, the `ParticleConfig` fields; defaults for
        /// what it leaves out).
        #[arg(long, value_name = "FILE")]
        particles: Option<PathBuf>,
        /// Particle world: fresh beds per scoop kind, and confined scoops.
        #[arg(long, default_value_t = 4)]
        trials: usize,
        /// Particle world: random actions for mass, timing and perception.
        #[arg(long, default_value_t = 10)]
        actions: usize,
        /// Particle world: rerun the front scoops with every grain awake throughout, and
        /// report what per-grain sleeping changes (the after-maps' L1 against that of two
        /// all-awake runs, volumes scooped and pushed, the speed-up). Minutes more.
        #[arg(long)]
        check_sleeping: bool,
    },
    /// Write PNGs of the height-map (colour map, legend in mm), the depth image and each
    /// action's action map (line red to green, blue dump dot, angle bars) for a few seeded
    /// random actions, in either world.
    Render {
        #[command(flatten)]
        sim: SimArgs,
        #[command(flatten)]
        world: WorldArgs,
        /// Output folder (created if missing).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Random actions to run; one set of images is written before and after each.
        #[arg(long, default_value_t = 3)]
        actions: usize,
    },
    /// Calibrate the height-field simulator against the particle world: collect particle
    /// transitions (fresh beds; half random actions, half the heuristic's CEM toward a random
    /// pile; one file per episode in OUT/transitions, so a rerun resumes), fit the height
    /// field's parameters to them by CEM on the 1-step L1, and report that L1 before and
    /// after on held-out episodes.
    ///
    /// Writes OUT/calibrated.toml (a full simulator config: `--config` for any command,
    /// `eval --calibrated`), OUT/calibration.json and .md, and OUT/example-*.png (before,
    /// particles after, default and calibrated height field after).
    Calibrate {
        #[command(flatten)]
        sim: SimArgs,
        /// The particle world's settings (TOML, the `ParticleConfig` fields).
        #[arg(long, value_name = "FILE")]
        particles: Option<PathBuf>,
        /// Output folder (created if missing).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Fresh particle beds to collect.
        #[arg(long, default_value_t = CalibrationSpec::default().episodes)]
        episodes: usize,
        /// Actions per bed.
        #[arg(long, default_value_t = CalibrationSpec::default().actions_per_episode)]
        actions: usize,
        /// Every this-many-th episode is held out of the fit, to score it.
        #[arg(long, default_value_t = CalibrationSpec::default().hold_out_every)]
        hold_out_every: usize,
        /// CEM iterations of the fit.
        #[arg(long, default_value_t = CalibrationSpec::default().iterations)]
        iterations: usize,
        /// CEM candidates per iteration.
        #[arg(long, default_value_t = CalibrationSpec::default().population)]
        population: usize,
        /// Threads (particle episodes and fit candidates run in parallel).
        #[arg(long, default_value_t = CalibrationSpec::default().workers)]
        workers: usize,
    },
}

pub fn run(command: SimCommand) -> anyhow::Result<()> {
    match command {
        SimCommand::Config => {
            print!("{}", SimConfig::default().to_toml());
            Ok(())
        }
        SimCommand::Report {
            sim,
            json,
            world: World::Particles,
            particles,
            trials,
            actions,
            check_sleeping,
        } => {
            let config = sim.load()?;
            let particles = load_particles(particles.as_deref())?;
            let bar = indicatif::ProgressBar::new_spinner();
            bar.enable_steady_tick(std::time::Duration::from_millis(120));
            let report = particle_report::run(
                &config,
                &particles,
                sim.seed,
                trials,
                actions,
                check_sleeping,
                |step| bar.set_message(step.to_owned()),
            );
            bar.finish_and_clear();
            print_report(&report, json)
        }
        SimCommand::Report { sim, json, .. } => {
            let config = sim.load()?;
            let spinner = indicatif::ProgressBar::new_spinner();
            spinner.enable_steady_tick(std::time::Duration::from_millis(120));
            let report = sim_report::run(&config, sim.seed, |step| {
                spinner.set_message(step.to_owned())
            });
            spinner.finish_and_clear();
            print_report(&report, json)
        }
        SimCommand::Calibrate {
            sim,
            particles,
            out,
            episodes,
            actions,
            hold_out_every,
            iterations,
            population,
            workers,
        } => {
            let config = sim.load()?;
            let particles = load_particles(particles.as_deref())?;
            let spec = CalibrationSpec {
                episodes,
                actions_per_episode: actions,
                hold_out_every,
                iterations,
                population,
                elites: (population / 5).max(1),
                workers,
                seed: sim.seed,
                ..CalibrationSpec::default()
            };
            spec.validate()?;
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let bars = stage_bars();
            let transitions = calibrate::collect(
                &config,
                &particles,
                &spec,
                &out.join("transitions"),
                &|done, total| bars("particle actions", done as u64, total as u64),
            )?;
            let (calibrated, report) =
                calibrate::fit(&config, &particles, &transitions, &spec, &|done, total| {
                    bars("fit", done as u64, total as u64)
                })?;
            calibrate::write_all(&config, &calibrated, &report, &transitions, &out)?;
            println!("{}", calibrate::report_md(&report));
            println!("wrote {}", out.join("calibrated.toml").display());
            Ok(())
        }
        SimCommand::Render {
            sim,
            world,
            out,
            actions,
        } => {
            let config = sim.load()?;
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let mut simulator = world.load()?.fresh(&config, sim.seed);
            let bounds = ActionBounds::for_config(&config);
            let mut rng = SimRng::seed_from_u64(sim.seed ^ 0x5eed);
            let max_mm = (config.tray.divider_height_cm * 10.0) as f32;
            for step in 0..=actions {
                if step > 0 {
                    let action = bounds.sample(&mut rng);
                    let outcome = simulator.act(&action)?;
                    let grid = scoopnet_world::TrayGrid::new(&config.tray);
                    let action_map =
                        scoopnet_models::ActionMap::render(&action, grid.nx, grid.ny, grid.cell_cm);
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
                    &simulator.true_state(),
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
