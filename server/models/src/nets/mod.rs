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

/// The backend planning (inference) runs on, chosen by measurement (`scoopnet bench
/// --compare-torch`, release, this 2-core machine): burn-ndarray runs the CPU-default scoop &
/// dump-net's forward pass at 1.14–1.21× flex (443 against 366 samples/s at batch 64), and
/// its predictions agree with flex's to 1e-5 mm (test). Training stays on flex
/// ([`training_device`]), where ndarray's backward pass is 13× slower.
#[allow(deprecated)]
pub fn planning_device() -> Device {
    Device::ndarray()
}

/// Where training runs: the first CUDA device when this build has the `gpu` feature and the
/// machine has an NVIDIA device (`/dev/nvidiactl`), else [`cpu_device`]. `SCOOPNET_DEVICE=cpu`
/// forces the CPU. Returns the device and its name for logs and reports.
pub fn training_device() -> (Device, &'static str) {
    let forced_cpu = std::env::var("SCOOPNET_DEVICE").is_ok_and(|d| d == "cpu");
    #[cfg(feature = "gpu")]
    if !forced_cpu && std::path::Path::new("/dev/nvidiactl").exists() {
        return (Device::cuda(0), "cuda:0");
    }
    let _ = forced_cpu;
    (cpu_device(), "cpu (flex)")
}

/// The CPU backends this build has, by name, for the backend comparison (`scoopnet bench
/// --compare-torch`).
#[allow(deprecated)]
pub fn cpu_backends() -> Vec<(&'static str, Device)> {
    vec![("flex", Device::flex()), ("ndarray", Device::ndarray())]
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
