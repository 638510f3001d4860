//! One module per subcommand: its clap arguments beside the code that runs it.

//!
//! The experiment side (the `lab` feature) and the cell agent (`remote`) are left out of
//! `make run`'s build; `serve` and `users` are always there.

#[cfg(feature = "lab")]
pub mod bench;
#[cfg(feature = "remote")]
pub mod cell;
#[cfg(feature = "lab")]
pub mod collect;
#[cfg(feature = "lab")]
pub mod diagnose;
#[cfg(feature = "lab")]
pub mod experiment;
#[cfg(feature = "lab")]
pub mod load;
#[cfg(feature = "lab")]
pub mod plan;
#[cfg(feature = "lab")]
pub mod record;
pub mod serve;
#[cfg(feature = "lab")]
pub mod sim;
#[cfg(feature = "lab")]
pub mod train;
pub mod users;

#[cfg(any(feature = "lab", feature = "remote"))]
use std::path::PathBuf;

#[cfg(any(feature = "lab", feature = "remote"))]
use anyhow::Context;
#[cfg(feature = "lab")]
use scoopnet_particles::ParticleConfig;
#[cfg(feature = "lab")]
use scoopnet_planner::{CemConfig, Lookahead, Proposals};
#[cfg(any(feature = "lab", feature = "remote"))]
use scoopnet_world::SimConfig;

/// The simulated worlds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum World {
    /// The height-field simulator every cell runs by default.
    HeightField,
    /// Beans as rigid grains in rapier: the physical reference.
    Particles,
}

/// The simulator options most commands share.
#[cfg(any(feature = "lab", feature = "remote"))]
#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// Simulator TOML overriding the defaults (see `scoopnet sim config`).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Seed for everything random.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

#[cfg(any(feature = "lab", feature = "remote"))]
impl SimArgs {
    pub fn load(&self) -> anyhow::Result<SimConfig> {
        match &self.config {
            Some(path) => SimConfig::from_toml_file(path)
                .with_context(|| format!("loading simulator config {}", path.display())),
            None => Ok(SimConfig::default()),
        }
    }
}

/// How CEM searches, beyond N, K and I: where its first candidates come from and whether it
/// looks ahead.
#[cfg(feature = "lab")]
#[derive(Debug, Clone, clap::Args)]
pub struct SearchArgs {
    /// Where CEM's first iteration draws its candidates: guided (mostly from a transport plan
    /// between where the media is in surplus and where the goal lacks it: scoops through the
    /// surplus toward the deficit, dumps on it; a quarter uniform) or uniform (the paper's).
    #[arg(long, value_name = "SAMPLER", default_value = "guided", value_parser = parse_proposals)]
    pub proposals: Proposals,
    /// Look this many actions ahead (1 = greedy, as the paper; 2 or 3: the best first steps
    /// are each followed by a smaller search from their predicted outcome; dynamics models
    /// only).
    #[arg(long, value_name = "STEPS", default_value_t = 1)]
    pub lookahead: usize,
}

#[cfg(feature = "lab")]
fn parse_proposals(text: &str) -> Result<Proposals, String> {
    Proposals::from_name(text).ok_or_else(|| format!("{text:?} is not one of guided, uniform"))
}

#[cfg(feature = "lab")]
impl SearchArgs {
    /// `cem` with these choices.
    pub fn apply(&self, cem: CemConfig) -> CemConfig {
        CemConfig {
            proposals: self.proposals,
            lookahead: Lookahead {
                depth: self.lookahead,
                ..cem.lookahead.clone()
            },
            ..cem
        }
    }
}

/// The particle world's settings from a TOML file (the `ParticleConfig` fields; defaults for
/// what it leaves out), or the defaults.
#[cfg(feature = "lab")]
pub fn load_particles(path: Option<&std::path::Path>) -> anyhow::Result<ParticleConfig> {
    let particles = match path {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            toml::from_str::<ParticleConfig>(&text)
                .with_context(|| format!("{}", path.display()))?
        }
        None => ParticleConfig::default(),
    };
    particles.validate()?;
    Ok(particles)
}

/// Prints a report as pretty JSON, or as an aligned key/value table.
#[cfg(feature = "lab")]
pub fn print_report(report: &impl serde::Serialize, json: bool) -> anyhow::Result<()> {
    let value = serde_json::to_value(report)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&value)?);
    } else {
        for (key, value) in value.as_object().expect("reports are objects") {
            println!("{key:>28}  {value}");
        }
    }
    Ok(())
}
