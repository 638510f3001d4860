//! One module per subcommand: its clap arguments beside the code that runs it.

pub mod bench;
pub mod cell;
pub mod collect;
pub mod diagnose;
pub mod experiment;
pub mod load;
pub mod plan;
pub mod record;
pub mod serve;
pub mod sim;
pub mod train;
pub mod users;

use std::path::PathBuf;

use anyhow::Context;
use scoopnet_particles::ParticleConfig;
use scoopnet_planner::{CemConfig, Lookahead, Proposals};
use scoopnet_world::SimConfig;

/// The simulator options most commands share.
#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// Simulator TOML overriding the defaults (see `scoopnet sim config`).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Seed for everything random.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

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

fn parse_proposals(text: &str) -> Result<Proposals, String> {
    Proposals::from_name(text).ok_or_else(|| format!("{text:?} is not one of guided, uniform"))
}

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
