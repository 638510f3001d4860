//! Throughput measurements of the nets (used by `scoopnet bench`).

use std::time::Instant;

use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use scoopnet_world::{HeightMap, ScoopDump, SimRng};
use serde::Serialize;

use super::dynamics::{action_tensor, scoop_dump_loss, single_loss};
use super::{
    NetConfig, NetDynamics, NetValue, ScoopDumpNet, SingleNet, ValueNetConfig, value_loss,
};
use crate::{Dynamics, Value};

/// Forward and training throughput of the three nets at one size.
#[derive(Debug, Clone, Serialize)]
pub struct NetThroughput {
    pub config: NetConfig,
    /// Samples per second through `predict`/`score` at batch 256 (chunks of 64), 64 × 48.
    pub single_forward_samples_per_s: f64,
    pub scoop_dump_forward_samples_per_s: f64,
    pub value_forward_samples_per_s: f64,
    /// Seconds per Adam step at batch 16.
    pub single_train_step_s: f64,
    pub scoop_dump_train_step_s: f64,
    pub value_train_step_s: f64,
}

fn random(shape: [usize; 4], rng: &mut SimRng, scale: f32, device: &Device) -> Tensor<4> {
    let n = shape.iter().product();
    let values: Vec<f32> = (0..n).map(|_| rng.uniform() as f32 * scale).collect();
    Tensor::from_data(TensorData::new(values, shape), device)
}

fn time_per_call(rounds: usize, mut f: impl FnMut()) -> f64 {
    f(); // warm-up
    let started = Instant::now();
    for _ in 0..rounds {
        f();
    }
    started.elapsed().as_secs_f64() / rounds as f64
}

/// Measures one preset on `device` (inference) and `device.autodiff()` (training).
pub fn measure(
    config: &NetConfig,
    device: &Device,
    state: &HeightMap,
    actions: &[ScoopDump],
    seed: u64,
) -> NetThroughput {
    let n = actions.len() as f64;
    let single = NetDynamics::single(SingleNet::new(config, device), config, device.clone());
    let sd = NetDynamics::scoop_dump(ScoopDumpNet::new(config, device), config, device.clone());
    let value_config =
        ValueNetConfig::for_state_grid(config.clone(), state.width(), state.height());
    let value = NetValue::new(value_config.init(device), &value_config, device.clone());
    let forward =
        |model: &dyn Dynamics| n / time_per_call(1, || drop(model.predict(state, actions)));
    let single_forward_samples_per_s = forward(&single);
    let scoop_dump_forward_samples_per_s = forward(&sd);
    let value_forward_samples_per_s =
        n / time_per_call(1, || drop(value.score(state, state, actions)));

    let train = device.clone().autodiff();
    let mut rng = SimRng::seed_from_u64(seed);
    // Training runs on the net's planning grid.
    let pool = config.pool.max(1);
    let (h, w) = (state.height().div_ceil(pool), state.width().div_ceil(pool));
    let cell_cm = f64::from(state.cell_cm()) * pool as f64;
    let batch = 16;
    let s = random([batch, 1, h, w], &mut rng, 40.0, &train);
    let t = random([batch, 1, h, w], &mut rng, 40.0, &train);
    let a = action_tensor(&actions[..batch], w, h, cell_cm, &train);
    let mut optim = AdamConfig::new().init();
    let mut net = SingleNet::new(config, &train);
    let single_train_step_s = time_per_call(2, || {
        let loss = single_loss(&net, s.clone(), a.clone(), t.clone());
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(5e-4, net.clone(), grads);
    });
    let mut optim = AdamConfig::new().init();
    let mut net = ScoopDumpNet::new(config, &train);
    let scoop_dump_train_step_s = time_per_call(2, || {
        let loss = scoop_dump_loss(&net, s.clone(), a.clone(), t.clone(), s.clone());
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(5e-4, net.clone(), grads);
    });
    let mut optim = AdamConfig::new().init();
    let mut net = value_config.init(&train);
    let change: Tensor<2> = Tensor::zeros([batch, 1], &train);
    let value_train_step_s = time_per_call(2, || {
        let loss = value_loss(&net, s.clone(), t.clone(), a.clone(), change.clone());
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(5e-4, net.clone(), grads);
    });
    NetThroughput {
        config: config.clone(),
        single_forward_samples_per_s,
        scoop_dump_forward_samples_per_s,
        value_forward_samples_per_s,
        single_train_step_s,
        scoop_dump_train_step_s,
        value_train_step_s,
    }
}

/// Scoop & dump-net forward throughput on burn-ndarray, for the backend comparison
/// (ndarray is deprecated in burn 0.22 and kept only as the test and reference backend).
#[allow(deprecated)]
pub fn ndarray_scoop_dump_forward_samples_per_s(
    config: &NetConfig,
    state: &HeightMap,
    actions: &[ScoopDump],
) -> f64 {
    let device = Device::ndarray();
    let sd = NetDynamics::scoop_dump(ScoopDumpNet::new(config, &device), config, device);
    actions.len() as f64 / time_per_call(1, || drop(sd.predict(state, actions)))
}
