//! Training the dynamics nets: batches of recorded or simulated transitions, Adam and the
//! paper's losses (§5.2). The experiment runner (`scoopnet train`) and the planning trade-off
//! bench both train through [`DynamicsTrainer`].

use std::sync::Arc;

use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use scoopnet_world::{Goal, HeightMap, ScoopDump};

use super::dynamics::{
    Contrast, DynamicsNet, Norm, ScoreMaps, action_tensor, scoop_dump_loss, scoop_dump_loss_with,
    single_loss, single_loss_with,
};
use super::fused::{
    DynamicsBatch, DynamicsLoss, FusedDynamicsTrainer, FusedNet, FusedValue, FusedValueTrainer,
    ValueBatch,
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
    /// The goal a planner would score this action against: the one of its group of a
    /// state's candidates, for the score term ([`Contrast::score_weight`]); `None` on
    /// transitions without one (the term then does not apply to their batch).
    pub goal: Option<Arc<Goal>>,
}

/// A goal's heights (mm) and its region's weights on a planning grid (`[planes, h, w]`,
/// planar each).
type EncodedGoal = (Vec<f32>, Vec<f32>);

/// `goal` as an [`EncodedGoal`] on `grid`.
fn encode_goal(goal: &Goal, grid: grid::PlanningGrid) -> EncodedGoal {
    let map = &goal.map;
    let weights = goal
        .region
        .cells()
        .iter()
        .map(|&inside| if inside { 1.0 } else { 0.0 })
        .collect();
    let region = HeightMap::from_vec(map.width(), map.height(), map.cell_cm(), weights)
        .expect("a goal's region has its map's shape");
    (grid.encode(map), grid.encode(&region))
}

/// A batch of transitions as tensors on the net's planning grid.
struct Batch {
    before: Tensor<4>,
    actions: Tensor<4>,
    after_scoop: Tensor<4>,
    after: Tensor<4>,
    /// When every transition has a goal.
    goals: Option<ScoreMaps>,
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
        let goals = transitions
            .iter()
            .map(|t| t.goal.as_deref())
            .collect::<Option<Vec<&Goal>>>()
            .map(|goals| {
                let (mut heights, mut region) = (Vec::new(), Vec::new());
                for goal in goals {
                    let (g, r) = encode_goal(goal, grid);
                    heights.extend(g);
                    region.extend(r);
                }
                let shape = [transitions.len(), grid.planes(), h, w];
                ScoreMaps {
                    goal: Tensor::from_data(TensorData::new(heights, shape), device),
                    region: Tensor::from_data(TensorData::new(region, shape), device),
                }
            });
        Self {
            before: encoded(|t| &t.before),
            actions: action_tensor(&actions, w, h, f64::from(cell_cm), device),
            after_scoop: encoded(|t| &t.after_scoop),
            after: encoded(|t| &t.after),
            goals,
        }
    }
}

/// Where a trainer runs its steps.
#[derive(Debug, Clone)]
pub enum TrainEngine {
    /// The fused CPU engine (`nets::fused`): the forward and backward passes and Adam in
    /// plain Rust over the planning engine's kernels. The default on a CPU.
    Fused,
    /// A burn backend (its autodiff twin): the reference, and GPUs.
    Burn(Device),
}

impl From<&Device> for TrainEngine {
    fn from(device: &Device) -> Self {
        Self::Burn(device.clone())
    }
}

impl From<Device> for TrainEngine {
    fn from(device: Device) -> Self {
        Self::Burn(device)
    }
}

impl TrainEngine {
    /// The burn device checkpoints for this engine are loaded on (made autodiff by the
    /// caller): the backend's own, or flex for the fused engine.
    pub fn device(&self) -> Device {
        match self {
            Self::Fused => super::cpu_device(),
            Self::Burn(device) => device.clone(),
        }
    }
}

/// The batch tensors' data on a planning grid, for the fused engine.
fn fill_dynamics_batch(
    batch: &mut DynamicsBatch,
    transitions: &[&Transition],
    grid: grid::PlanningGrid,
) {
    let (w, h, cell_cm) = grid.dims(&transitions[0].before);
    let planes = grid.planes();
    let per_action = crate::ACTION_CHANNELS * w * h;
    batch.n = transitions.len();
    (batch.h, batch.w, batch.planes) = (h, w, planes);
    batch.state.clear();
    batch.after_scoop.clear();
    batch.after.clear();
    batch.goal.clear();
    batch.region.clear();
    for t in transitions {
        batch.state.extend(grid.encode(&t.before));
        batch.after_scoop.extend(grid.encode(&t.after_scoop));
        batch.after.extend(grid.encode(&t.after));
    }
    if transitions.iter().all(|t| t.goal.is_some()) {
        // One encoding per run of transitions sharing a goal (a state's group).
        let mut last: Option<(&Arc<Goal>, EncodedGoal)> = None;
        for goal in transitions.iter().filter_map(|t| t.goal.as_ref()) {
            if !last.as_ref().is_some_and(|(g, _)| Arc::ptr_eq(g, goal)) {
                last = Some((goal, encode_goal(goal, grid)));
            }
            let (_, (heights, region)) = last.as_ref().expect("set above");
            batch.goal.extend_from_slice(heights);
            batch.region.extend_from_slice(region);
        }
    }
    batch.actions.resize(transitions.len() * per_action, 0.0);
    for (t, out) in transitions
        .iter()
        .zip(batch.actions.chunks_exact_mut(per_action))
    {
        crate::ActionMap::write(&t.action, w, h, f64::from(cell_cm), out);
    }
}

/// A dynamics trainer's net and optimiser, on one engine.
#[allow(clippy::large_enum_variant)] // one per trainer
enum DynamicsRun {
    Burn {
        net: DynamicsNet,
        optim: ModuleOptimizer,
        device: Device,
    },
    Fused {
        trainer: FusedDynamicsTrainer,
        /// A burn net of the same shape (flex), that checkpoints are written into.
        template: DynamicsNet,
        batch: DynamicsBatch,
    },
}

impl DynamicsRun {
    /// `net` on `engine` (a net made on `device.autodiff()`, for the burn engine).
    fn new(net: DynamicsNet, engine: TrainEngine) -> Self {
        match engine {
            TrainEngine::Burn(device) => Self::Burn {
                net,
                optim: AdamConfig::new().init(),
                device: device.autodiff(),
            },
            TrainEngine::Fused => {
                let template = match net {
                    DynamicsNet::Single(net) => DynamicsNet::Single(net.valid()),
                    DynamicsNet::ScoopDump(net) => DynamicsNet::ScoopDump(net.valid()),
                };
                let fused = match &template {
                    DynamicsNet::Single(net) => FusedNet::single(net),
                    DynamicsNet::ScoopDump(net) => FusedNet::scoop_dump(net),
                };
                Self::Fused {
                    trainer: FusedDynamicsTrainer::new(fused),
                    template,
                    batch: DynamicsBatch::default(),
                }
            }
        }
    }
}

/// A single-net or scoop & dump-net being trained with Adam.
pub struct DynamicsTrainer {
    config: NetConfig,
    run: DynamicsRun,
    /// Adam's learning rate (paper: 5e-4).
    pub learning_rate: f64,
    /// The within-state error term of training steps (none by default; validation losses
    /// are always the plain L2).
    pub contrast: Contrast,
    /// The per-cell error of training steps (the paper's L2 by default; validation losses
    /// are always L2, so runs with either compare).
    pub norm: Norm,
    /// The weight of the [`volume_loss`](super::volume_loss) term of training steps (0 by
    /// default: the paper's loss).
    pub volume_weight: f32,
    steps: usize,
}

impl DynamicsTrainer {
    /// A freshly initialised net of `kind` (single or scoop & dump), its parameters drawn
    /// from `seed` (on the engine's burn device, so both engines start from the same
    /// weights), training on `engine`: [`TrainEngine::Fused`], or a burn device (`&device`;
    /// training runs on its autodiff twin).
    pub fn new(
        kind: NetKind,
        config: &NetConfig,
        engine: impl Into<TrainEngine>,
        seed: u64,
    ) -> Self {
        let engine = engine.into();
        let device = engine.device().autodiff();
        let net = super::seeded(&device, seed, || match kind {
            NetKind::Single => DynamicsNet::Single(SingleNet::new(config, &device)),
            NetKind::ScoopDump => DynamicsNet::ScoopDump(ScoopDumpNet::new(config, &device)),
            NetKind::Value => panic!("DynamicsTrainer trains dynamics nets, not the value-net"),
        });
        Self {
            config: config.clone(),
            run: DynamicsRun::new(net, engine),
            learning_rate: 5e-4,
            contrast: Contrast::default(),
            norm: Norm::L2,
            volume_weight: 0.0,
            steps: 0,
        }
    }

    /// Continues from a saved dynamics checkpoint (fresh Adam moments). The checkpoint must
    /// have been loaded onto `engine.device().autodiff()`, so that a burn engine tracks its
    /// parameters.
    pub fn from_checkpoint(checkpoint: Checkpoint, engine: impl Into<TrainEngine>) -> Option<Self> {
        let (config, net) = match checkpoint {
            Checkpoint::Single { config, net } => (config, DynamicsNet::Single(net)),
            Checkpoint::ScoopDump { config, net } => (config, DynamicsNet::ScoopDump(net)),
            Checkpoint::Value { .. } => return None,
        };
        Some(Self {
            config,
            run: DynamicsRun::new(net, engine.into()),
            learning_rate: 5e-4,
            contrast: Contrast::default(),
            norm: Norm::L2,
            volume_weight: 0.0,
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

    /// `"fused"` or `"burn"`.
    pub fn engine_name(&self) -> &'static str {
        match self.run {
            DynamicsRun::Burn { .. } => "burn",
            DynamicsRun::Fused { .. } => "fused",
        }
    }

    fn fused_loss(&self, batch: usize) -> DynamicsLoss {
        DynamicsLoss {
            norm: self.norm,
            group: self.contrast.group,
            contrast_weight: if self.contrast.applies(batch) {
                self.contrast.weight
            } else {
                0.0
            },
            score_weight: if self.contrast.scores(batch) {
                self.contrast.score_weight
            } else {
                0.0
            },
            volume_weight: self.volume_weight,
        }
    }

    /// One Adam step on `transitions` (with [`Self::contrast`], groups of consecutive
    /// transitions from one state); returns the loss before the step.
    pub fn step(&mut self, transitions: &[&Transition]) -> f32 {
        let lr = self.learning_rate;
        let loss_spec = self.fused_loss(transitions.len());
        let grid = self.config.grid();
        let value = match &mut self.run {
            DynamicsRun::Burn { net, optim, device } => {
                let batch = Batch::new(transitions, grid, device);
                let loss = burn_loss(net, batch, self.contrast, self.norm, self.volume_weight);
                let value = loss.clone().into_scalar::<f32>();
                let grads = loss.backward();
                // Modules are cheap to clone (their tensors are shared until the step
                // replaces them).
                *net = match &*net {
                    DynamicsNet::Single(n) => {
                        let grads = GradientsParams::from_grads(grads, n);
                        DynamicsNet::Single(optim.step(lr, n.clone(), grads))
                    }
                    DynamicsNet::ScoopDump(n) => {
                        let grads = GradientsParams::from_grads(grads, n);
                        DynamicsNet::ScoopDump(optim.step(lr, n.clone(), grads))
                    }
                };
                value
            }
            DynamicsRun::Fused { trainer, batch, .. } => {
                fill_dynamics_batch(batch, transitions, grid);
                trainer.step(batch, loss_spec, lr as f32)
            }
        };
        self.steps += 1;
        value
    }

    /// The loss on `transitions` without a step (no gradients kept): the plain L2.
    pub fn eval_loss(&self, transitions: &[&Transition]) -> f32 {
        match &self.run {
            DynamicsRun::Burn { net, device, .. } => {
                let inner = device.clone().inner();
                let batch = Batch::new(transitions, self.config.grid(), &inner);
                let value = match net {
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
            DynamicsRun::Fused { trainer, .. } => {
                let mut batch = DynamicsBatch::default();
                fill_dynamics_batch(&mut batch, transitions, self.config.grid());
                let plain = DynamicsLoss {
                    norm: Norm::L2,
                    group: 1,
                    contrast_weight: 0.0,
                    score_weight: 0.0,
                    volume_weight: 0.0,
                };
                trainer.loss(&batch, plain)
            }
        }
    }

    /// The net as it stands as a burn module (not tracked by autodiff).
    fn burn_net(&self) -> DynamicsNet {
        match &self.run {
            DynamicsRun::Burn { net, .. } => match net {
                DynamicsNet::Single(n) => DynamicsNet::Single(n.valid()),
                DynamicsNet::ScoopDump(n) => DynamicsNet::ScoopDump(n.valid()),
            },
            DynamicsRun::Fused {
                trainer, template, ..
            } => {
                let mut net = template.clone();
                match &mut net {
                    DynamicsNet::Single(n) => trainer.net().write_single(n),
                    DynamicsNet::ScoopDump(n) => trainer.net().write_scoop_dump(n),
                }
                net
            }
        }
    }

    /// The net as it stands, behind [`Dynamics`](crate::Dynamics), for evaluation or planning
    /// (on the fused planning engine when training on it; else on the training backend).
    pub fn dynamics(&self) -> NetDynamics {
        let engine = match &self.run {
            DynamicsRun::Burn { device, .. } => super::Engine::Burn(device.clone().inner()),
            DynamicsRun::Fused { .. } => super::Engine::Fused,
        };
        match self.burn_net() {
            DynamicsNet::Single(net) => NetDynamics::single(net, &self.config, engine),
            DynamicsNet::ScoopDump(net) => NetDynamics::scoop_dump(net, &self.config, engine),
        }
    }

    /// The net as a checkpoint, for [`Checkpoint::save`].
    pub fn checkpoint(&self) -> Checkpoint {
        match self.burn_net() {
            DynamicsNet::Single(net) => Checkpoint::Single {
                config: self.config.clone(),
                net,
            },
            DynamicsNet::ScoopDump(net) => Checkpoint::ScoopDump {
                config: self.config.clone(),
                net,
            },
        }
    }

    /// The loss of `transitions` and the gradient of every parameter, in the fused engine's
    /// packed layout (the gradient tests compare it with burn's autodiff).
    #[cfg(test)]
    pub(crate) fn fused_gradients(&mut self, transitions: &[&Transition]) -> (f32, FusedNet) {
        let loss_spec = self.fused_loss(transitions.len());
        let grid = self.config.grid();
        let DynamicsRun::Fused { trainer, batch, .. } = &mut self.run else {
            panic!("a fused trainer")
        };
        fill_dynamics_batch(batch, transitions, grid);
        trainer.gradients(batch, loss_spec)
    }
}

/// The training loss of a batch on burn.
fn burn_loss(
    net: &DynamicsNet,
    batch: Batch,
    contrast: Contrast,
    norm: Norm,
    volume_weight: f32,
) -> Tensor<1> {
    match net {
        DynamicsNet::Single(net) => single_loss_with(
            net,
            batch.before,
            batch.actions,
            batch.after,
            contrast,
            norm,
            volume_weight,
            batch.goals.as_ref(),
        ),
        DynamicsNet::ScoopDump(net) => scoop_dump_loss_with(
            net,
            batch.before,
            batch.actions,
            batch.after,
            batch.after_scoop,
            contrast,
            norm,
            volume_weight,
            batch.goals.as_ref(),
        ),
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

/// A value trainer's net and optimiser, on one engine.
#[allow(clippy::large_enum_variant)] // one per trainer
enum ValueRun {
    Burn {
        net: ValueNet,
        optim: ModuleOptimizer,
        device: Device,
    },
    Fused {
        trainer: FusedValueTrainer,
        template: ValueNet,
    },
}

impl ValueRun {
    fn new(net: ValueNet, engine: TrainEngine) -> Self {
        match engine {
            TrainEngine::Burn(device) => Self::Burn {
                net,
                optim: AdamConfig::new().init(),
                device: device.autodiff(),
            },
            TrainEngine::Fused => {
                let template = net.valid();
                Self::Fused {
                    trainer: FusedValueTrainer::new(FusedValue::new(&template)),
                    template,
                }
            }
        }
    }
}

/// The value-net being trained with Adam on L2 of the change in error (paper §5.2).
pub struct ValueTrainer {
    config: ValueNetConfig,
    run: ValueRun,
    pub learning_rate: f64,
}

impl ValueTrainer {
    /// A fresh value-net for a `width × height` state grid (pooled by `net.pool`), training
    /// on `engine` (see [`DynamicsTrainer::new`]).
    pub fn new(
        net: &NetConfig,
        width: usize,
        height: usize,
        engine: impl Into<TrainEngine>,
        seed: u64,
    ) -> Self {
        let engine = engine.into();
        let device = engine.device().autodiff();
        let config = ValueNetConfig::for_state_grid(net.clone(), width, height);
        Self {
            run: ValueRun::new(
                super::seeded(&device, seed, || config.init(&device)),
                engine,
            ),
            config,
            learning_rate: 5e-4,
        }
    }

    /// Continues from a value checkpoint loaded onto `engine.device().autodiff()`.
    pub fn from_checkpoint(checkpoint: Checkpoint, engine: impl Into<TrainEngine>) -> Option<Self> {
        let Checkpoint::Value { config, net } = checkpoint else {
            return None;
        };
        Some(Self {
            config,
            run: ValueRun::new(net, engine.into()),
            learning_rate: 5e-4,
        })
    }

    /// The batch's data, pooled to the net's grid: `[before, goal, actions]`, and the
    /// changes.
    fn data(&self, samples: &[&ValueSample]) -> ValueBatch {
        let pool = self.config.net.pool.max(1);
        let pooled = |f: fn(&ValueSample) -> &HeightMap| -> Vec<HeightMap> {
            samples
                .iter()
                .map(|s| grid::pool_mean(f(s), pool))
                .collect()
        };
        let (before, goal) = (pooled(|s| &s.before), pooled(|s| &s.goal));
        let (h, w) = (before[0].height(), before[0].width());
        let cell_cm = f64::from(samples[0].before.cell_cm()) * pool as f64;
        let per_action = crate::ACTION_CHANNELS * w * h;
        let mut actions = vec![0.0; samples.len() * per_action];
        for (s, out) in samples.iter().zip(actions.chunks_exact_mut(per_action)) {
            crate::ActionMap::write(&s.action, w, h, cell_cm, out);
        }
        ValueBatch {
            n: samples.len(),
            h,
            w,
            state: before.into_iter().flat_map(HeightMap::into_vec).collect(),
            goal: goal.into_iter().flat_map(HeightMap::into_vec).collect(),
            actions,
            change: samples.iter().map(|s| s.change_mm).collect(),
        }
    }

    fn tensors(data: &ValueBatch, device: &Device) -> ([Tensor<4>; 3], Tensor<2>) {
        let (n, h, w) = (data.n, data.h, data.w);
        let t = |v: &[f32], c: usize| {
            Tensor::from_data(TensorData::new(v.to_vec(), [n, c, h, w]), device)
        };
        let change = Tensor::from_data(TensorData::new(data.change.clone(), [n, 1]), device);
        (
            [
                t(&data.state, 1),
                t(&data.goal, 1),
                t(&data.actions, crate::ACTION_CHANNELS),
            ],
            change,
        )
    }

    /// One Adam step; returns the loss before it.
    pub fn step(&mut self, samples: &[&ValueSample]) -> f32 {
        let data = self.data(samples);
        let lr = self.learning_rate;
        match &mut self.run {
            ValueRun::Burn { net, optim, device } => {
                let ([before, goal, actions], change) = Self::tensors(&data, device);
                let loss = value_loss(net, before, goal, actions, change);
                let value = loss.clone().into_scalar::<f32>();
                let grads = GradientsParams::from_grads(loss.backward(), &*net);
                *net = optim.step(lr, net.clone(), grads);
                value
            }
            ValueRun::Fused { trainer, .. } => trainer.step(&data, lr as f32),
        }
    }

    /// The loss on `samples` without a step.
    pub fn eval_loss(&self, samples: &[&ValueSample]) -> f32 {
        let data = self.data(samples);
        match &self.run {
            ValueRun::Burn { net, device, .. } => {
                let inner = device.clone().inner();
                let ([before, goal, actions], change) = Self::tensors(&data, &inner);
                value_loss(&net.valid(), before, goal, actions, change).into_scalar::<f32>()
            }
            ValueRun::Fused { trainer, .. } => trainer.loss(&data),
        }
    }

    /// The loss and every parameter's gradient in the fused engine's layout (tests).
    #[cfg(test)]
    pub(crate) fn fused_gradients(&mut self, samples: &[&ValueSample]) -> (f32, FusedValue) {
        let data = self.data(samples);
        let ValueRun::Fused { trainer, .. } = &mut self.run else {
            panic!("a fused trainer")
        };
        trainer.gradients(&data)
    }

    pub fn checkpoint(&self) -> Checkpoint {
        let net = match &self.run {
            ValueRun::Burn { net, .. } => net.valid(),
            ValueRun::Fused { trainer, template } => {
                let mut net = template.clone();
                trainer.net().write_burn(&mut net);
                net
            }
        };
        Checkpoint::Value {
            config: self.config.clone(),
            net,
        }
    }
}

/// Replaces every float parameter of a module by its gradient (0 where it has none): the
/// gradients of a burn net shaped as the net, so the fused engine can pack them.
#[cfg(test)]
struct ToGradients<'a>(&'a GradientsParams);

#[cfg(test)]
impl burn::module::ModuleMapper for ToGradients<'_> {
    fn map_float<const D: usize>(
        &mut self,
        param: burn::module::Param<Tensor<D>>,
    ) -> burn::module::Param<Tensor<D>> {
        let value = param.val().inner();
        let grad = self
            .0
            .get::<D>(param.id)
            .unwrap_or_else(|| value.zeros_like());
        burn::module::Param::initialized(param.id, grad)
    }
}

#[cfg(test)]
impl DynamicsTrainer {
    pub(crate) fn fused_net(&self) -> &FusedNet {
        let DynamicsRun::Fused { trainer, .. } = &self.run else {
            panic!("a fused trainer")
        };
        trainer.net()
    }

    /// The loss and every parameter's gradient by burn's autodiff, packed as the fused
    /// engine packs weights (a burn trainer).
    pub(crate) fn burn_gradients(&self, transitions: &[&Transition]) -> (f32, FusedNet) {
        use burn::module::Module as _;
        let DynamicsRun::Burn { net, device, .. } = &self.run else {
            panic!("a burn trainer")
        };
        let batch = Batch::new(transitions, self.config.grid(), device);
        let loss = burn_loss(net, batch, self.contrast, self.norm, self.volume_weight);
        let value = loss.clone().into_scalar::<f32>();
        let grads = loss.backward();
        match net {
            DynamicsNet::Single(n) => {
                let grads = GradientsParams::from_grads(grads, n);
                let g = n.clone().map(&mut ToGradients(&grads));
                (value, FusedNet::single(&g))
            }
            DynamicsNet::ScoopDump(n) => {
                let grads = GradientsParams::from_grads(grads, n);
                let g = n.clone().map(&mut ToGradients(&grads));
                (value, FusedNet::scoop_dump(&g))
            }
        }
    }
}

#[cfg(test)]
impl ValueTrainer {
    /// As [`DynamicsTrainer::burn_gradients`], for the value-net.
    pub(crate) fn burn_gradients(&self, samples: &[&ValueSample]) -> (f32, FusedValue) {
        use burn::module::Module as _;
        let ValueRun::Burn { net, device, .. } = &self.run else {
            panic!("a burn trainer")
        };
        let data = self.data(samples);
        let ([before, goal, actions], change) = Self::tensors(&data, device);
        let loss = value_loss(net, before, goal, actions, change);
        let value = loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(loss.backward(), net);
        let g = net.clone().map(&mut ToGradients(&grads));
        (value, FusedValue::new(&g))
    }
}
