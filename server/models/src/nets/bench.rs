//! Throughput measurements of the nets (used by `scoopnet bench`).

use std::time::Instant;

use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use scoopnet_world::{HeightMap, ScoopDump, SimRng};
use serde::Serialize;

use super::dynamics::{action_tensor, scoop_dump_loss, single_loss};
use super::{
    NetConfig, NetDynamics, NetKind, NetValue, ScoopDumpNet, SingleNet, ValueNetConfig, value_loss,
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
    let planes = config.grid().planes();
    let s = random([batch, planes, h, w], &mut rng, 40.0, &train);
    let t = random([batch, planes, h, w], &mut rng, 40.0, &train);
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
    // The value-net always sees the pooled state and goal.
    let (s, t) = (s.narrow(1, 0, 1), t.narrow(1, 0, 1));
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

/// Scoop & dump-net forward throughput on burn-ndarray, for the backend comparison; `None`
/// in a build without the `ndarray` feature (ndarray is deprecated in burn 0.22).
pub fn ndarray_scoop_dump_forward_samples_per_s(
    config: &NetConfig,
    state: &HeightMap,
    actions: &[ScoopDump],
) -> Option<f64> {
    let device = super::ndarray_device()?;
    let sd = NetDynamics::scoop_dump(ScoopDumpNet::new(config, &device), config, device);
    Some(actions.len() as f64 / time_per_call(1, || drop(sd.predict(state, actions))))
}

/// One net alone, timed as `server/models/bench/torch_reference.py` times PyTorch's: forward
/// passes of the module on tensors (one shared `[1, 1, H, W]` state and goal, a batch of
/// action maps), and Adam steps at batch 16, with no action-map building or height-map
/// conversion around them.
#[derive(Debug, Clone, Serialize)]
pub struct NetOnlyThroughput {
    pub net: NetKind,
    /// The net's grid, height × width.
    pub grid: [usize; 2],
    /// Inference samples per second, by batch size.
    pub infer_samples_per_s: Vec<(usize, f64)>,
    /// Seconds per Adam step (lr 5e-4) at [`NET_ONLY_TRAIN_BATCH`].
    pub train_step_s: f64,
}

/// The training batch of [`net_only`] (and of the PyTorch reference's comparison).
pub const NET_ONLY_TRAIN_BATCH: usize = 16;

/// Rounds of [`net_only`]: timed calls after one untimed warm-up. Few, because the paper
/// nets at batch 256 take seconds per call here; the PyTorch reference is run with the same.
pub const NET_ONLY_ROUNDS: usize = 3;

/// Measures net `kind` of size `config` on `grid` (`[height, width]`, the net's own grid)
/// on `device`, inference at each of `batches`, and a training step on `device.autodiff()`.
pub fn net_only(
    kind: NetKind,
    config: &NetConfig,
    grid: [usize; 2],
    batches: &[usize],
    device: &Device,
    seed: u64,
) -> NetOnlyThroughput {
    let [h, w] = grid;
    let mut rng = SimRng::seed_from_u64(seed);
    let value_config = ValueNetConfig::new(config.clone())
        .with_height(h)
        .with_width(w);
    let forward = |device: &Device, rng: &mut SimRng, batch: usize| -> Box<dyn FnMut()> {
        let state = random([1, 1, h, w], rng, 40.0, device);
        let goal = random([1, 1, h, w], rng, 40.0, device);
        let actions = random([batch, 6, h, w], rng, 1.0, device);
        match kind {
            NetKind::Single => {
                let net = SingleNet::new(config, device);
                Box::new(move || {
                    drop(net.forward(state.clone(), actions.clone()).into_data());
                })
            }
            NetKind::ScoopDump => {
                let net = ScoopDumpNet::new(config, device);
                Box::new(move || {
                    drop(net.forward(state.clone(), actions.clone()).next.into_data());
                })
            }
            NetKind::Value => {
                let net = value_config.init(device);
                Box::new(move || {
                    drop(
                        net.forward(state.clone(), goal.clone(), actions.clone())
                            .into_data(),
                    );
                })
            }
        }
    };
    let infer_samples_per_s = batches
        .iter()
        .map(|&batch| {
            let mut f = forward(device, &mut rng, batch);
            (batch, batch as f64 / time_per_call(NET_ONLY_ROUNDS, &mut f))
        })
        .collect();

    let train = device.clone().autodiff();
    let batch = NET_ONLY_TRAIN_BATCH;
    let planes = config.grid().planes();
    let s = random([batch, planes, h, w], &mut rng, 40.0, &train);
    let t = random([batch, planes, h, w], &mut rng, 40.0, &train);
    let a = random([batch, 6, h, w], &mut rng, 1.0, &train);
    let change: Tensor<2> = Tensor::zeros([batch, 1], &train);
    let train_step_s = match kind {
        NetKind::Single => {
            let mut optim = AdamConfig::new().init();
            let mut net = SingleNet::new(config, &train);
            time_per_call(NET_ONLY_ROUNDS, || {
                let loss = single_loss(&net, s.clone(), a.clone(), t.clone());
                let grads = GradientsParams::from_grads(loss.backward(), &net);
                net = optim.step(5e-4, net.clone(), grads);
            })
        }
        NetKind::ScoopDump => {
            let mut optim = AdamConfig::new().init();
            let mut net = ScoopDumpNet::new(config, &train);
            time_per_call(NET_ONLY_ROUNDS, || {
                let loss = scoop_dump_loss(&net, s.clone(), a.clone(), t.clone(), s.clone());
                let grads = GradientsParams::from_grads(loss.backward(), &net);
                net = optim.step(5e-4, net.clone(), grads);
            })
        }
        NetKind::Value => {
            let mut optim = AdamConfig::new().init();
            let mut net = value_config.init(&train);
            time_per_call(NET_ONLY_ROUNDS, || {
                let loss = value_loss(&net, s.clone(), t.clone(), a.clone(), change.clone());
                let grads = GradientsParams::from_grads(loss.backward(), &net);
                net = optim.step(5e-4, net.clone(), grads);
            })
        }
    };
    NetOnlyThroughput {
        net: kind,
        grid,
        infer_samples_per_s,
        train_step_s,
    }
}

/// `steps` Adam steps of net `kind` at `batch` on random data of `grid`, on `engine`:
/// seconds in all, after one untimed step. What the GPU check times (2,000 paper-size scoop
/// & dump steps) and what `experiment --dry-run` extrapolates from.
pub fn train_steps_s(
    kind: NetKind,
    config: &NetConfig,
    grid: [usize; 2],
    batch: usize,
    steps: usize,
    engine: &super::TrainEngine,
) -> f64 {
    let device = match engine {
        super::TrainEngine::Fused => {
            let mut step = fused_train_step(kind, config, grid, batch, 11);
            step();
            let started = Instant::now();
            for _ in 0..steps {
                step();
            }
            return started.elapsed().as_secs_f64();
        }
        super::TrainEngine::Burn(device) => device,
    };
    let [h, w] = grid;
    let train = device.clone().autodiff();
    let mut rng = SimRng::seed_from_u64(11);
    let planes = config.grid().planes();
    let s = random([batch, planes, h, w], &mut rng, 40.0, &train);
    let t = random([batch, planes, h, w], &mut rng, 40.0, &train);
    let a = random([batch, 6, h, w], &mut rng, 1.0, &train);
    let change: Tensor<2> = Tensor::zeros([batch, 1], &train);
    let value_config = ValueNetConfig::new(config.clone())
        .with_height(h)
        .with_width(w);
    let mut optim = AdamConfig::new().init();
    let mut step: Box<dyn FnMut()> = match kind {
        NetKind::Single => {
            let mut net = SingleNet::new(config, &train);
            Box::new(move || {
                let loss = single_loss(&net, s.clone(), a.clone(), t.clone());
                let grads = GradientsParams::from_grads(loss.backward(), &net);
                net = optim.step(5e-4, net.clone(), grads);
            })
        }
        NetKind::ScoopDump => {
            let mut net = ScoopDumpNet::new(config, &train);
            Box::new(move || {
                let loss = scoop_dump_loss(&net, s.clone(), a.clone(), t.clone(), s.clone());
                let grads = GradientsParams::from_grads(loss.backward(), &net);
                net = optim.step(5e-4, net.clone(), grads);
            })
        }
        NetKind::Value => {
            let mut net = value_config.init(&train);
            Box::new(move || {
                let loss = value_loss(&net, s.clone(), t.clone(), a.clone(), change.clone());
                let grads = GradientsParams::from_grads(loss.backward(), &net);
                net = optim.step(5e-4, net.clone(), grads);
            })
        }
    };
    step();
    let started = Instant::now();
    for _ in 0..steps {
        step();
    }
    // A GPU queues work: wait for it.
    train.sync().expect("the training device finished its work");
    started.elapsed().as_secs_f64()
}

/// One Adam step (lr 5e-4) of net `kind` on the fused engine, on random data of `grid` at
/// `batch`, shaped as [`net_only`]'s burn step and the PyTorch reference's: states and
/// targets uniform in [0, 40) mm, action maps in [0, 1), the after-scoop target the state,
/// the value-net's target change 0.
fn fused_train_step(
    kind: NetKind,
    config: &NetConfig,
    grid: [usize; 2],
    batch: usize,
    seed: u64,
) -> Box<dyn FnMut()> {
    use super::fused::{
        DynamicsBatch, DynamicsLoss, FusedDynamicsTrainer, FusedNet, FusedValue, FusedValueTrainer,
        ValueBatch,
    };
    let [h, w] = grid;
    let device = super::cpu_device();
    let mut rng = SimRng::seed_from_u64(seed);
    let mut uniform = |n: usize, scale: f32| -> Vec<f32> {
        (0..n).map(|_| rng.uniform() as f32 * scale).collect()
    };
    let planes = config.grid().planes();
    let per = planes * h * w;
    let actions = uniform(batch * 6 * h * w, 1.0);
    let state = uniform(batch * per, 40.0);
    let after = uniform(batch * per, 40.0);
    let loss = DynamicsLoss {
        norm: super::Norm::L2,
        group: 1,
        contrast_weight: 0.0,
        score_weight: 0.0,
        volume_weight: 0.0,
    };
    let dynamics = |net: FusedNet| -> Box<dyn FnMut()> {
        let batch = DynamicsBatch {
            n: batch,
            h,
            w,
            planes,
            after_scoop: state.clone(),
            state: state.clone(),
            actions: actions.clone(),
            after: after.clone(),
            goal: Vec::new(),
            region: Vec::new(),
        };
        let mut trainer = FusedDynamicsTrainer::new(net);
        Box::new(move || {
            trainer.step(&batch, loss, 5e-4);
        })
    };
    match kind {
        NetKind::Single => dynamics(FusedNet::single(&SingleNet::new(config, &device))),
        NetKind::ScoopDump => dynamics(FusedNet::scoop_dump(&ScoopDumpNet::new(config, &device))),
        NetKind::Value => {
            let value_config = ValueNetConfig::new(config.clone())
                .with_height(h)
                .with_width(w);
            let batch = ValueBatch {
                n: batch,
                h,
                w,
                state: state[..batch * h * w].to_vec(),
                goal: after[..batch * h * w].to_vec(),
                actions,
                change: vec![0.0; batch],
            };
            let mut trainer = FusedValueTrainer::new(FusedValue::new(&value_config.init(&device)));
            Box::new(move || {
                trainer.step(&batch, 5e-4);
            })
        }
    }
}

/// Seconds per Adam step of net `kind` on the fused engine at each of `batches`, timed as
/// [`net_only`] times burn's ([`NET_ONLY_ROUNDS`] after a warm-up).
pub fn fused_train(
    kind: NetKind,
    config: &NetConfig,
    grid: [usize; 2],
    batches: &[usize],
    seed: u64,
) -> Vec<(usize, f64)> {
    batches
        .iter()
        .map(|&batch| {
            let mut step = fused_train_step(kind, config, grid, batch, seed);
            (batch, time_per_call(NET_ONLY_ROUNDS, &mut step))
        })
        .collect()
}

/// Inference samples per second of the fused CPU engine (`nets::fused`, what planning runs
/// on), timed as [`net_only`] times burn: one shared state (and goal), a batch of action
/// maps already drawn, [`NET_ONLY_ROUNDS`] rounds after a warm-up.
pub fn fused_infer(
    kind: NetKind,
    config: &NetConfig,
    grid: [usize; 2],
    batches: &[usize],
    seed: u64,
) -> Vec<(usize, f64)> {
    let device = super::planning_device();
    let [h, w] = grid;
    let per = crate::ACTION_CHANNELS * h * w;
    let mut rng = SimRng::seed_from_u64(seed);
    let state: Vec<f32> = (0..h * w).map(|_| rng.uniform() as f32 * 40.0).collect();
    let goal: Vec<f32> = (0..h * w).map(|_| rng.uniform() as f32 * 40.0).collect();
    type Run = Box<dyn FnMut(&[f32])>;
    let mut run: Run = match kind {
        NetKind::Single => {
            let net = super::fused::FusedNet::single(&SingleNet::new(config, &device));
            Box::new(move |maps| drop(net.predict_maps(&state, h, w, maps)))
        }
        NetKind::ScoopDump => {
            let net = super::fused::FusedNet::scoop_dump(&ScoopDumpNet::new(config, &device));
            Box::new(move |maps| drop(net.predict_maps(&state, h, w, maps)))
        }
        NetKind::Value => {
            let value_config = ValueNetConfig::new(config.clone())
                .with_height(h)
                .with_width(w);
            let net = super::fused::FusedValue::new(&value_config.init(&device));
            Box::new(move |maps| {
                let draw = |k: usize, planar: &mut [f32]| {
                    planar.copy_from_slice(&maps[k * per..(k + 1) * per]);
                };
                drop(net.score(&state, &goal, h, w, maps.len() / per, &draw));
            })
        }
    };
    batches
        .iter()
        .map(|&batch| {
            let maps: Vec<f32> = (0..batch * per).map(|_| rng.uniform() as f32).collect();
            let s = time_per_call(NET_ONLY_ROUNDS, || run(&maps));
            (batch, batch as f64 / s)
        })
        .collect()
}
