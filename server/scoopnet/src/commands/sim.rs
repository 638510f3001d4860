//! `scoopnet sim`: the simulated cell's configuration, report and renderings.

use std::path::PathBuf;

use anyhow::Context;
use scoopnet_lab::{images, particle_report, sim_report};
use scoopnet_particles::ParticleConfig;
use scoopnet_world::{ActionBounds, Cell, SimConfig, SimRng, Simulator};

use super::{SimArgs, print_report};

/// The simulated worlds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum World {
    /// The height-field simulator every cell runs by default.
    HeightField,
    /// Beans as rigid grains in rapier: the physical reference.
    Particles,
}

#[derive(Debug, clap::Subcommand)]
pub enum SimCommand {
    /// Print the default simulator configuration as TOML (a starting point for --config).
    Config,
    /// Measure the simulator (conservation, angle of repose, scoop volumes, divider leak,
    /// perception error, noise floor, timings) from fresh seeded runs.
    ///
    /// `--world particles` measures the particle world instead (beans as rigid grains in
    /// rapier): its grains, the angle of repose measured by pouring, scoop volumes, divider
    /// leak, mass, perception and the time per action.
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
    },
    /// Write PNGs of the height-map (colour map, legend in mm), the depth image and each
    /// action's action map (line red to green, blue dump dot, angle bars) for a few seeded
    /// random actions.
    Render {
        #[command(flatten)]
        sim: SimArgs,
        /// Output folder (created if missing).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Random actions to run; one set of images is written before and after each.
        #[arg(long, default_value_t = 3)]
        actions: usize,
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
        } => {
            let config = sim.load()?;
            let particles = match particles {
                Some(path) => {
                    let text = std::fs::read_to_string(&path)
                        .with_context(|| format!("reading {}", path.display()))?;
                    toml::from_str::<ParticleConfig>(&text)
                        .with_context(|| format!("{}", path.display()))?
                }
                None => ParticleConfig::default(),
            };
            particles.validate()?;
            let bar = indicatif::ProgressBar::new_spinner();
            bar.enable_steady_tick(std::time::Duration::from_millis(120));
            let report =
                particle_report::run(&config, &particles, sim.seed, trials, actions, |step| {
                    bar.set_message(step.to_owned())
                });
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
        SimCommand::Render { sim, out, actions } => {
            let config = sim.load()?;
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let mut simulator = Simulator::new(config.clone(), sim.seed);
            let bounds = ActionBounds::for_config(&config);
            let mut rng = SimRng::seed_from_u64(sim.seed ^ 0x5eed);
            let max_mm = (config.tray.divider_height_cm * 10.0) as f32;
            for step in 0..=actions {
                if step > 0 {
                    let action = bounds.sample(&mut rng);
                    let outcome = simulator.step(&action)?;
                    let action_map = scoopnet_models::ActionMap::render(
                        &action,
                        simulator.tray().grid.nx,
                        simulator.tray().grid.ny,
                        simulator.tray().grid.cell_cm,
                    );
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
                    &simulator.height_map(),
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
