//! Training the dynamics nets: batches of recorded or simulated transitions, Adam and the
//! paper's losses (§5.2). The experiment runner (`scoopnet train`) and the planning trade-off
//! bench both train through [`DynamicsTrainer`].

use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use scoopnet_world::{HeightMap, ScoopDump};

use super::dynamics::{
    Contrast, DynamicsNet, Norm, action_tensor, scoop_dump_loss, scoop_dump_loss_with, single_loss,
    single_loss_with,
};
use super::{
    Checkpoint, NetConfig, NetDynamics, NetKind, ScoopDumpNet, SingleNet, ValueNet, ValueNetConfig,
    value_loss,
};
use crate::grid;

/// One scoop & dump as the nets learn it: the state before, the action, the state after the
/// scoop (before the dump) and the state after the whole action, all on the 1 cm state grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    pub before: HeightMap,
    pub action: ScoopDump,
    pub after_scoop: HeightMap,
    pub after: HeightMap,
}

fn stack(maps: Vec<HeightMap>, device: &Device) -> Tensor<4> {
    let (w, h) = (maps[0].width(), maps[0].height());
    let n = maps.len();
    let data: Vec<f32> = maps.into_iter().flat_map(HeightMap::into_vec).collect();
    Tensor::from_data(TensorData::new(data, [n, 1, h, w]), device)
}

/// A batch of transitions as tensors on the net's planning grid.
struct Batch {
    before: Tensor<4>,
    actions: Tensor<4>,
    after_scoop: Tensor<4>,
    after: Tensor<4>,
}

impl Batch {
    fn new(transitions: &[&Transition], grid: grid::PlanningGrid, device: &Device) -> Self {
        let (w, h, cell_cm) = grid.dims(&transitions[0].before);
        let encoded = |f: fn(&Transition) -> &HeightMap| {
            let data: Vec<f32> = transitions.iter().flat_map(|t| grid.encode(f(t))).collect();
            let shape = [transitions.len(), grid.planes(), h, w];
            Tensor::from_data(TensorData::new(data, shape), device)
        };
        let actions: Vec<ScoopDump> = transitions.iter().map(|t| t.action).collect();
        Self {
            before: encoded(|t| &t.before),
            actions: action_tensor(&actions, w, h, f64::from(cell_cm), device),
            after_scoop: encoded(|t| &t.after_scoop),
            after: encoded(|t| &t.after),
        }
    }
}

/// A single-net or scoop & dump-net being trained with Adam.
pub struct DynamicsTrainer {
    config: NetConfig,
    net: DynamicsNet,
    optim: ModuleOptimizer,
    device: Device,
    /// Adam's learning rate (paper: 5e-4).
    pub learning_rate: f64,
    /// The within-state error term of training steps (none by default; validation losses
    /// are always the plain L2).
    pub contrast: Contrast,
    /// The per-cell error of training steps (the paper's L2 by default; validation losses
    /// are always L2, so runs with either compare).
    pub norm: Norm,
    steps: usize,
}

impl DynamicsTrainer {
    /// A freshly initialised net of `kind` (single or scoop & dump), its parameters drawn
    /// from `seed`. `device` is the inference device; training runs on its autodiff twin.
    pub fn new(kind: NetKind, config: &NetConfig, device: &Device, seed: u64) -> Self {
        let device = device.clone().autodiff();
        let net = super::seeded(&device, seed, || match kind {
            NetKind::Single => DynamicsNet::Single(SingleNet::new(config, &device)),
            NetKind::ScoopDump => DynamicsNet::ScoopDump(ScoopDumpNet::new(config, &device)),
            NetKind::Value => panic!("DynamicsTrainer trains dynamics nets, not the value-net"),
        });
        Self {
            config: config.clone(),
            net,
            optim: AdamConfig::new().init(),
            device,
            learning_rate: 5e-4,
            contrast: Contrast::default(),
            norm: Norm::L2,
            steps: 0,
        }
    }

    /// Continues from a saved dynamics checkpoint (fresh Adam moments). The checkpoint must
    /// have been loaded onto `device.autodiff()`, so that its parameters are tracked.
    pub fn from_checkpoint(checkpoint: Checkpoint, device: &Device) -> Option<Self> {
        let device = device.clone().autodiff();
        let (config, net) = match checkpoint {
            Checkpoint::Single { config, net } => (config, DynamicsNet::Single(net)),
            Checkpoint::ScoopDump { config, net } => (config, DynamicsNet::ScoopDump(net)),
            Checkpoint::Value { .. } => return None,
        };
        Some(Self {
            config,
            net,
            optim: AdamConfig::new().init(),
            device,
            learning_rate: 5e-4,
            contrast: Contrast::default(),
            norm: Norm::L2,
            steps: 0,
        })
    }

    pub fn config(&self) -> &NetConfig {
        &self.config
    }

    /// Adam steps taken so far.
    pub fn steps(&self) -> usize {
        self.steps
    }

    fn loss(&self, batch: Batch) -> Tensor<1> {
        match &self.net {
            DynamicsNet::Single(net) => single_loss_with(
                net,
                batch.before,
                batch.actions,
                batch.after,
                self.contrast,
                self.norm,
            ),
            DynamicsNet::ScoopDump(net) => scoop_dump_loss_with(
                net,
                batch.before,
                batch.actions,
                batch.after,
                batch.after_scoop,
                self.contrast,
                self.norm,
            ),
        }
    }

    /// One Adam step on `transitions` (with [`Self::contrast`], groups of consecutive
    /// transitions from one state); returns the loss before the step.
    pub fn step(&mut self, transitions: &[&Transition]) -> f32 {
        let batch = Batch::new(transitions, self.config.grid(), &self.device);
        let loss = self.loss(batch);
        let value = loss.clone().into_scalar::<f32>();
        let grads = loss.backward();
        let lr = self.learning_rate;
        // Modules are cheap to clone (their tensors are shared until the step replaces them).
        self.net = match &self.net {
            DynamicsNet::Single(net) => {
                let grads = GradientsParams::from_grads(grads, net);
                DynamicsNet::Single(self.optim.step(lr, net.clone(), grads))
            }
            DynamicsNet::ScoopDump(net) => {
                let grads = GradientsParams::from_grads(grads, net);
                DynamicsNet::ScoopDump(self.optim.step(lr, net.clone(), grads))
            }
        };
        self.steps += 1;
        value
    }

    /// The loss on `transitions` without a step (no gradients kept).
    pub fn eval_loss(&self, transitions: &[&Transition]) -> f32 {
        let inner = self.device.clone().inner();
        let batch = Batch::new(transitions, self.config.grid(), &inner);
        let value = match &self.net {
            DynamicsNet::Single(net) => {
                single_loss(&net.valid(), batch.before, batch.actions, batch.after)
            }
            DynamicsNet::ScoopDump(net) => scoop_dump_loss(
                &net.valid(),
                batch.before,
                batch.actions,
                batch.after,
                batch.after_scoop,
            ),
        };
        value.into_scalar::<f32>()
    }

    /// The net as it stands, behind [`Dynamics`](crate::Dynamics), for evaluation or planning.
    pub fn dynamics(&self) -> NetDynamics {
        let device = self.device.clone().inner();
        match &self.net {
            DynamicsNet::Single(net) => NetDynamics::single(net.valid(), &self.config, device),
            DynamicsNet::ScoopDump(net) => {
                NetDynamics::scoop_dump(net.valid(), &self.config, device)
            }
        }
    }

    /// The net as a checkpoint, for [`Checkpoint::save`].
    pub fn checkpoint(&self) -> Checkpoint {
        match &self.net {
            DynamicsNet::Single(net) => Checkpoint::Single {
                config: self.config.clone(),
                net: net.valid(),
            },
            DynamicsNet::ScoopDump(net) => Checkpoint::ScoopDump {
                config: self.config.clone(),
                net: net.valid(),
            },
        }
    }
}

/// One value-net example: from `before`, `action` changed the mean absolute error to `goal`
/// by `change_mm` (negative when it helped).
#[derive(Debug, Clone, PartialEq)]
pub struct ValueSample {
    pub before: HeightMap,
    pub goal: HeightMap,
    pub action: ScoopDump,
    pub change_mm: f32,
}

impl ValueSample {
    /// The example a transition toward `goal` makes.
    pub fn new(before: &HeightMap, action: ScoopDump, after: &HeightMap, goal: &HeightMap) -> Self {
        let change = after.mean_abs_diff_mm(goal) - before.mean_abs_diff_mm(goal);
        Self {
            before: before.clone(),
            goal: goal.clone(),
            action,
            change_mm: change as f32,
        }
    }
}

/// The value-net being trained with Adam on L2 of the change in error (paper §5.2).
pub struct ValueTrainer {
    config: ValueNetConfig,
    net: ValueNet,
    optim: ModuleOptimizer,
    device: Device,
    pub learning_rate: f64,
}

impl ValueTrainer {
    /// A fresh value-net for a `width × height` state grid (pooled by `net.pool`).
    pub fn new(net: &NetConfig, width: usize, height: usize, device: &Device, seed: u64) -> Self {
        let device = device.clone().autodiff();
        let config = ValueNetConfig::for_state_grid(net.clone(), width, height);
        Self {
            net: super::seeded(&device, seed, || config.init(&device)),
            config,
            optim: AdamConfig::new().init(),
            device,
            learning_rate: 5e-4,
        }
    }

    /// Continues from a value checkpoint loaded onto `device.autodiff()`.
    pub fn from_checkpoint(checkpoint: Checkpoint, device: &Device) -> Option<Self> {
        let Checkpoint::Value { config, net } = checkpoint else {
            return None;
        };
        Some(Self {
            config,
            net,
            optim: AdamConfig::new().init(),
            device: device.clone().autodiff(),
            learning_rate: 5e-4,
        })
    }

    fn tensors(&self, samples: &[&ValueSample], device: &Device) -> [Tensor<4>; 3] {
        let pool = self.config.net.pool.max(1);
        let before = stack(
            samples
                .iter()
                .map(|s| grid::pool_mean(&s.before, pool))
                .collect(),
            device,
        );
        let goal = stack(
            samples
                .iter()
                .map(|s| grid::pool_mean(&s.goal, pool))
                .collect(),
            device,
        );
        let [_, _, h, w] = before.dims();
        let cell_cm = f64::from(samples[0].before.cell_cm()) * pool as f64;
        let actions: Vec<ScoopDump> = samples.iter().map(|s| s.action).collect();
        [before, goal, action_tensor(&actions, w, h, cell_cm, device)]
    }

    fn change(samples: &[&ValueSample], device: &Device) -> Tensor<2> {
        let values: Vec<f32> = samples.iter().map(|s| s.change_mm).collect();
        Tensor::from_data(TensorData::new(values, [samples.len(), 1]), device)
    }

    /// One Adam step; returns the loss before it.
    pub fn step(&mut self, samples: &[&ValueSample]) -> f32 {
        let [before, goal, actions] = self.tensors(samples, &self.device);
        let loss = value_loss(
            &self.net,
            before,
            goal,
            actions,
            Self::change(samples, &self.device),
        );
        let value = loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(loss.backward(), &self.net);
        self.net = self.optim.step(self.learning_rate, self.net.clone(), grads);
        value
    }

    /// The loss on `samples` without a step.
    pub fn eval_loss(&self, samples: &[&ValueSample]) -> f32 {
        let inner = self.device.clone().inner();
        let [before, goal, actions] = self.tensors(samples, &inner);
        value_loss(
            &self.net.valid(),
            before,
            goal,
            actions,
            Self::change(samples, &inner),
        )
        .into_scalar::<f32>()
    }

    pub fn checkpoint(&self) -> Checkpoint {
        Checkpoint::Value {
            config: self.config.clone(),
            net: self.net.valid(),
        }
    }
}
