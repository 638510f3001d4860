//! The paper's ConvNets (§4.1, §4.2) in burn: the single-net, the scoop & dump-net and the
//! value-net, their losses (§5.2) and checkpoints.
//!
//! Config → `init(&device)` → Module. Tensors carry their backend in their `Device` (burn
//! 0.22 dispatches at run time), so this code has no backend type parameter: binaries pick
//! `Device::flex()` (the default CPU backend here) and tests `Device::ndarray()`.
//!
//! Heights enter the nets divided by [`HEIGHT_SCALE_MM`] and changes leave multiplied by it, so
//! activations stay near unit scale.

pub mod bench;
mod checkpoint;
mod dynamics;
mod layers;
mod train;
mod value;

pub use checkpoint::{Checkpoint, CheckpointError, NetKind};
pub use dynamics::{
    NetDynamics, ScoopDumpNet, ScoopDumpOutput, SingleNet, scoop_dump_loss, single_loss,
};
pub use layers::{DynamicsHalf, NetConfig};
pub use train::{DynamicsTrainer, Transition, ValueSample, ValueTrainer};
pub use value::{NetValue, ValueNet, ValueNetConfig, value_loss};

pub use burn::tensor::Device;

/// The CPU backend binaries use: burn's pure-Rust `flex` (SIMD + rayon), chosen by measurement
/// (see the crate README).
pub fn cpu_device() -> Device {
    Device::flex()
}

/// Runs `init` right after seeding `device`, with no other seeded initialisation in
/// between: the backend's generator is shared, so two trainers built at once on different
/// threads would otherwise interleave their draws and lose their seeds' determinism.
pub fn seeded<T>(device: &Device, seed: u64, init: impl FnOnce() -> T) -> T {
    static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one_at_a_time = INIT.lock().unwrap_or_else(|e| e.into_inner());
    device.seed(seed);
    init()
}

/// Heights are divided by this before entering a net (mm).
pub const HEIGHT_SCALE_MM: f32 = 50.0;

#[cfg(test)]
mod tests;
