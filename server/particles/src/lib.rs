//! `scoopnet-particles`: the physical reference world. Beans are rigid grains in
//! [rapier](https://rapier.rs) (flat rounded slabs at a bean's outline, with friction and
//! restitution, see [`ParticleConfig`]); the tray, its walls and the divider are static
//! colliders; the spoon is a kinematic bowl driven along the 9-parameter scoop & dump
//! ([`spoon`]). Grains that leave the tray fall into the catch tray and are counted as spilled.
//!
//! [`ParticleSim`] is a [`Cell`] like the height-field [`scoopnet_world::Simulator`]: its depth
//! camera renders the surface of the grains (a height field of the grains' tops) with the same
//! renderer and noise, so perception, recording, planning and the server run on it unchanged.
//! Nothing about what the media does is written down here: it is what the contacts do.
//!
//! Same seed, same outcome (the grains start from a seeded lattice; rapier steps
//! deterministically on one machine).

//!
//! Without the `rapier` feature (on by default) the crate is only [`ParticleConfig`]: a server
//! built without the particle world still reads a config that mentions it.

pub mod config;
#[cfg(feature = "rapier")]
pub mod grains;
#[cfg(feature = "rapier")]
pub mod pour;
#[cfg(feature = "rapier")]
pub mod repose;
#[cfg(feature = "rapier")]
mod sim;
#[cfg(feature = "rapier")]
pub mod spoon;

pub use config::{GrainShape, ParticleConfig, ParticleConfigError};
#[cfg(feature = "rapier")]
pub use grains::GrainWorld;
#[cfg(feature = "rapier")]
pub use sim::*;
