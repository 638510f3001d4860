//! The paper's ConvNets (§4.1, §4.2) in burn: the single-net, the scoop & dump-net and the
//! value-net, their losses (§5.2) and checkpoints.
//!
//! Config → `init(&device)` → Module. Tensors carry their backend in their `Device` (burn
//! 0.22 dispatches at run time), so this code has no backend type parameter: binaries and tests
//! use `Device::flex()`, the one CPU backend of a default build (the `ndarray` feature adds
//! burn-ndarray for the backend comparison).
//!
//! Heights enter the nets divided by [`HEIGHT_SCALE_MM`] and changes leave multiplied by it, so
//! activations stay near unit scale.

pub mod bench;
mod checkpoint;
mod dynamics;
mod fused;
mod layers;
mod train;
mod value;

pub use checkpoint::{Checkpoint, CheckpointError, NetKind};
pub use dynamics::{
    Contrast, Engine, NetDynamics, Norm, ScoopDumpNet, ScoopDumpOutput, ScoreMaps, SingleNet,
    contrast_loss, scoop_dump_loss, scoop_dump_loss_with, score_loss, single_loss,
    single_loss_with, volume_loss,
};
pub use layers::{COORD_PLANES, DynamicsHalf, NetConfig, coord_planes};
pub use train::{DynamicsTrainer, TrainEngine, Transition, ValueSample, ValueTrainer};
pub use value::{NetValue, ValueNet, ValueNetConfig, value_loss};

pub use burn::tensor::Device;

/// The CPU backend binaries use: burn's pure-Rust `flex` (SIMD + rayon), chosen by measurement
/// (see the crate README).
pub fn cpu_device() -> Device {
    Device::flex()
}

/// The burn backend checkpoints are loaded on for planning (the weights then move into the
/// fused engine, [`planning_engine`]): the CPU backend, flex.
pub fn planning_device() -> Device {
    Device::flex()
}

/// The engine the nets plan on: the fused CPU engine (`nets::fused`), chosen by measurement
/// (the crate README's backend table). Training stays on burn ([`training_device`]).
pub fn planning_engine() -> Engine {
    Engine::Fused
}

/// The engine the trainers run on, and its name for logs and reports: a GPU when
/// [`training_device`] finds one (burn), else the fused CPU engine (`nets::fused`: ~4× burn
/// flex here, see the crate README's backend table). `SCOOPNET_TRAIN_ENGINE=burn` trains on
/// burn's CPU backend instead (the reference).
pub fn training_engine() -> (TrainEngine, &'static str) {
    let (device, name) = training_device();
    let burn_asked = std::env::var("SCOOPNET_TRAIN_ENGINE").is_ok_and(|e| e == "burn");
    if name.starts_with("cpu") && !burn_asked {
        return (TrainEngine::Fused, "cpu (fused)");
    }
    (TrainEngine::Burn(device), name)
}

/// The burn device training runs on when it runs on burn, and its name:
/// - with the `cuda` feature and an NVIDIA device (`/dev/nvidiactl`): CUDA device 0;
/// - with the `gpu` feature and a GPU that Vulkan finds (checked by running one small op):
///   burn's wgpu backend on Vulkan;
/// - else [`cpu_device`] (flex).
///
/// `SCOOPNET_DEVICE=cpu` forces the CPU.
pub fn training_device() -> (Device, &'static str) {
    if std::env::var("SCOOPNET_DEVICE").is_ok_and(|d| d == "cpu") {
        return (cpu_device(), "cpu (flex)");
    }
    #[cfg(feature = "cuda")]
    if std::path::Path::new("/dev/nvidiactl").exists() {
        return (Device::cuda(0), "cuda:0");
    }
    #[cfg(feature = "gpu")]
    if let Some(device) = vulkan_device() {
        return (device, "vulkan (wgpu)");
    }
    (cpu_device(), "cpu (flex)")
}

/// The first GPU Vulkan offers, if one works. Without a Vulkan driver installed (no ICD
/// manifest) there is none to try; otherwise the probe runs one small op on each kind of
/// GPU, catching the panic wgpu raises when it finds no adapter.
#[cfg(feature = "gpu")]
fn vulkan_device() -> Option<Device> {
    use burn::tensor::{DeviceKind, Tensor};
    static FOUND: std::sync::OnceLock<Option<Device>> = std::sync::OnceLock::new();
    let drivers = [
        "/usr/share/vulkan/icd.d",
        "/etc/vulkan/icd.d",
        "/usr/local/share/vulkan/icd.d",
    ]
    .iter()
    .any(|dir| std::fs::read_dir(dir).is_ok_and(|mut files| files.next().is_some()));
    if !drivers {
        return None;
    }
    FOUND
        .get_or_init(|| {
            [DeviceKind::DiscreteGpu(0), DeviceKind::IntegratedGpu(0)]
                .into_iter()
                .find_map(|kind| {
                    std::panic::catch_unwind(|| {
                        let device = Device::vulkan(kind);
                        let probe: Tensor<1> = Tensor::ones([4], &device);
                        let sum = probe.sum().into_scalar::<f32>();
                        (sum == 4.0).then_some(device)
                    })
                    .ok()
                    .flatten()
                })
        })
        .clone()
}

/// The CPU backends this build has, by name, for the backend comparison (`scoopnet bench
/// --compare-torch`): flex, and burn-ndarray with the `ndarray` feature.
#[allow(deprecated)]
pub fn cpu_backends() -> Vec<(&'static str, Device)> {
    vec![
        ("flex", Device::flex()),
        #[cfg(feature = "ndarray")]
        ("ndarray", Device::ndarray()),
    ]
}

/// burn-ndarray, where the build has it (the `ndarray` feature), for the backend comparison.
pub fn ndarray_device() -> Option<Device> {
    cpu_backends()
        .into_iter()
        .find_map(|(name, device)| (name == "ndarray").then_some(device))
}

/// Runs `init` right after seeding `device`, with no other net's initialisation in between:
/// the backend's generator is shared, so two nets built at once on different threads would
/// otherwise interleave their draws and lose their seeds' determinism (see [`initialised`]).
pub fn seeded<T>(device: &Device, seed: u64, init: impl FnOnce() -> T) -> T {
    one_initialisation_at_a_time(|| {
        device.seed(seed);
        init()
    })
}

/// Builds a net and draws all its weights while no other thread initialises one. burn
/// initialises parameters lazily, at their first use, so without the drawing here a seeded
/// net's weights would be drawn at its first forward pass, outside [`seeded`], from whatever
/// another thread had left in the shared generator. Every net constructor goes through this.
/// Re-entrant: inside [`seeded`] (or another constructor) it runs on the lock its caller holds.
pub(crate) fn initialised<M: burn::module::Module>(build: impl FnOnce() -> M) -> M {
    one_initialisation_at_a_time(|| {
        let module = build();
        module.visit(&mut DrawEveryParameter);
        module
    })
}

/// Reads every float parameter, which draws the lazily initialised ones.
struct DrawEveryParameter;

impl burn::module::ModuleVisitor for DrawEveryParameter {
    fn visit_float<const D: usize>(
        &mut self,
        param: &burn::module::Param<burn::tensor::Tensor<D>>,
    ) {
        let _ = param.val();
    }
}

/// Runs `init` holding the one lock under which nets are initialised.
fn one_initialisation_at_a_time<T>(init: impl FnOnce() -> T) -> T {
    use std::cell::Cell;
    static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
    thread_local! {
        static HOLDING: Cell<bool> = const { Cell::new(false) };
    }
    if HOLDING.get() {
        return init();
    }
    /// Clears `HOLDING` even when `init` panics, so the thread can initialise again.
    struct Release;
    impl Drop for Release {
        fn drop(&mut self) {
            HOLDING.set(false);
        }
    }
    let _lock = INIT.lock().unwrap_or_else(|e| e.into_inner());
    HOLDING.set(true);
    let _release = Release;
    init()
}

/// Heights are divided by this before entering a net (mm).
pub const HEIGHT_SCALE_MM: f32 = 50.0;

#[cfg(test)]
mod tests;
#[cfg(test)]
mod train_tests;
