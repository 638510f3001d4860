//! The worlds a planning run, an evaluation or a calibration acts in, as the lab sees them:
//! the [`Cell`] interface a cell's runtime uses, plus what only an experiment may look at
//! (the true state and the catch tray).

use scoopnet_particles::{ParticleConfig, ParticleSim};
use scoopnet_world::{
    ActionError, ActionOutcome, Cell, HeightMap, ScoopDump, SimConfig, Simulator,
};
use serde::{Deserialize, Serialize};

/// Which world a run acts in.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WorldChoice {
    /// The height-field simulator (what every model was trained on).
    #[default]
    HeightField,
    /// Beans as rigid grains in rapier, with these settings.
    Particles(ParticleConfig),
}

impl WorldChoice {
    pub fn name(&self) -> &'static str {
        match self {
            WorldChoice::HeightField => "height-field",
            WorldChoice::Particles(_) => "particles",
        }
    }

    /// A fresh episode of this world (the initial media levelled in its half), its random
    /// streams drawn from `seed`.
    pub fn fresh(&self, config: &SimConfig, seed: u64) -> Box<dyn TrueWorld> {
        match self {
            WorldChoice::HeightField => Box::new(Simulator::new(config.clone(), seed)),
            WorldChoice::Particles(particles) => {
                Box::new(ParticleSim::new(config.clone(), particles.clone(), seed))
            }
        }
    }
}

/// A world an experiment acts in: a [`Cell`] whose true state it may read.
pub trait TrueWorld: Cell {
    /// The true height-map (media thickness, mm).
    fn true_state(&self) -> HeightMap;
    /// The media in the catch tray since the episode began, cm³.
    fn spilled_cm3(&self) -> f64;
    /// Validates and runs one scoop & dump, returning what truly happened (no frames).
    fn act(&mut self, action: &ScoopDump) -> Result<ActionOutcome, ActionError>;
}

impl TrueWorld for Simulator {
    fn true_state(&self) -> HeightMap {
        self.height_map()
    }

    fn spilled_cm3(&self) -> f64 {
        self.tray().spilled_cm3
    }

    fn act(&mut self, action: &ScoopDump) -> Result<ActionOutcome, ActionError> {
        self.step(action)
    }
}

impl TrueWorld for ParticleSim {
    fn true_state(&self) -> HeightMap {
        self.height_map()
    }

    fn spilled_cm3(&self) -> f64 {
        ParticleSim::spilled_cm3(self)
    }

    fn act(&mut self, action: &ScoopDump) -> Result<ActionOutcome, ActionError> {
        self.step(action)
    }
}
