//! The single-net and the scoop & dump-net, their losses, and [`NetDynamics`], which puts
//! either behind the [`Dynamics`](crate::Dynamics) trait.

use std::sync::Mutex;

use burn::prelude::*;
use scoopnet_world::{HeightMap, ScoopDump};

use super::HEIGHT_SCALE_MM;
use super::fused::FusedNet;
use super::layers::{DynamicsHalf, NetConfig};
use crate::{ACTION_CHANNELS, ActionMap, Dynamics, Prediction, grid};

/// The per-cell error a dynamics net is fitted with (in units of [`HEIGHT_SCALE_MM`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Norm {
    /// Mean square, the paper's: the best prediction is the mean of what may happen.
    #[default]
    L2,
    /// Mean absolute: the best prediction is the median, and a cell's error counts as the
    /// planner's L1 to the goal counts it.
    L1,
}

impl Norm {
    pub fn error(self, prediction: Tensor<4>, target: Tensor<4>) -> Tensor<1> {
        let residual = (prediction - target) / HEIGHT_SCALE_MM;
        match self {
            Norm::L2 => residual.powi_scalar(2).mean(),
            Norm::L1 => residual.abs().mean(),
        }
    }
}

/// The part of a batch's error that tells candidates apart: with every `group` consecutive
/// samples sharing one state (different actions from it), the mean square of each sample's
/// residual less its group's mean residual (in units of [`HEIGHT_SCALE_MM`]).
///
/// A planner ranks a state's candidates against one goal, so an error every action from the
/// state shares cancels in the ranking; one that varies with the action does not (`scoopnet
/// diagnose` measures both). The plain L2 weights the two alike; adding this term weights the
/// second more. A `group` of 1, or one that does not divide the batch, gives 0.
///
/// # Shapes
/// prediction and target `[batch, planes, H, W]`, `batch` a multiple of `group`.
pub fn contrast_loss(prediction: Tensor<4>, target: Tensor<4>, group: usize) -> Tensor<1> {
    let [batch, planes, h, w] = prediction.dims();
    let residual = (prediction - target) / HEIGHT_SCALE_MM;
    if group <= 1 || !batch.is_multiple_of(group) {
        return residual.sum() * 0.0;
    }
    let grouped = residual.reshape([batch / group, group, planes * h * w]);
    let centred = grouped.clone() - grouped.mean_dim(1);
    centred.powi_scalar(2).mean()
}

/// The error in each predicted map's total: the mean over the batch of the square of each
/// sample's mean residual (in units of [`HEIGHT_SCALE_MM`]), so, up to the grid's area, of its
/// error in the tray's volume.
///
/// A planner counts a net's predicted drop in volume as spill
/// (`scoopnet_planner::metrics::predicted_spill_cm3`), so a net that loses a few cubic
/// centimetres wherever it moves beans is scored as spilling on every scoop and is steered
/// away from moving anything. The per-cell loss barely sees that: 40 cm³ over a 48 × 64 cm
/// tray is 0.13 mm a cell.
///
/// # Shapes
/// prediction and target `[batch, planes, H, W]`.
pub fn volume_loss(prediction: Tensor<4>, target: Tensor<4>) -> Tensor<1> {
    let [batch, planes, h, w] = prediction.dims();
    let residual = (prediction - target) / HEIGHT_SCALE_MM;
    residual
        .reshape([batch, planes * h * w])
        .mean_dim(1)
        .powi_scalar(2)
        .mean()
}

/// The part of a batch's error that changes a planner's pick: with every `group` consecutive
/// samples sharing one state and one goal, the mean square of each sample's error in the
/// planner's score less its group's mean error (in units of [`HEIGHT_SCALE_MM`]).
///
/// The score is what CEM ranks a state's candidates by
/// (`scoopnet_planner::metrics::region_error_mm` with the predicted spill): the mean
/// |map − goal| over the goal's region, plus the drop in the map's total from the state before
/// (the spill) spread over the region's cells. Each sample's error is its predicted map's
/// score less its true map's; an error every candidate of a state shares leaves their ranking
/// as it is and cancels here. The term is a mean over the batch's samples, so with candidates
/// that differ by a tenth of a millimetre it is about 1/1000 of the per-cell L2: weights of
/// hundreds make it count.
///
/// # Shapes
/// prediction, target and before `[batch, planes, H, W]` mm; `maps` the goal heights and
/// region weights (1 in the region, 0 outside; a pooled cell's share of the region) of each
/// sample on the same grid. `batch` a multiple of `group`; a `group` of 1, or one that does
/// not divide the batch, gives 0.
pub fn score_loss(
    prediction: Tensor<4>,
    target: Tensor<4>,
    before: Tensor<4>,
    maps: &ScoreMaps,
    group: usize,
) -> Tensor<1> {
    let [batch, planes, h, w] = prediction.dims();
    let cells = planes * h * w;
    if group <= 1 || !batch.is_multiple_of(group) {
        return prediction.sum() * 0.0;
    }
    let flat = |t: Tensor<4>| t.reshape([batch, cells]);
    let region = flat(maps.region.clone());
    let area = region.clone().sum_dim(1).clamp_min(1e-6); // [batch, 1]
    let goal = flat(maps.goal.clone());
    let before = flat(before.expand([batch, planes, h, w]));
    let score = |map: Tensor<2>| {
        let off = ((map.clone() - goal.clone()) / HEIGHT_SCALE_MM).abs() * region.clone();
        let spill =
            burn::tensor::activation::relu((before.clone() - map).sum_dim(1) / HEIGHT_SCALE_MM);
        (off.sum_dim(1) + spill) / area.clone() // [batch, 1]
    };
    let error = score(flat(prediction)) - score(flat(target));
    let grouped = error.reshape([batch / group, group]);
    let centred = grouped.clone() - grouped.mean_dim(1);
    centred.powi_scalar(2).mean()
}

/// Each sample's goal for [`score_loss`], on the net's planning grid.
#[derive(Debug, Clone)]
pub struct ScoreMaps {
    /// `[batch, planes, H, W]` mm.
    pub goal: Tensor<4>,
    /// `[batch, planes, H, W]`: 1 in the goal's region, 0 outside.
    pub region: Tensor<4>,
}

/// How [`DynamicsTrainer`](super::DynamicsTrainer) weights the within-state error: batches
/// of groups of `group` transitions from one state, and the loss plus `weight` × the
/// [`contrast_loss`] of each predicted map and `score_weight` × the [`score_loss`] of the
/// next state (which needs each transition's goal).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contrast {
    pub group: usize,
    pub weight: f32,
    pub score_weight: f32,
}

impl Default for Contrast {
    /// None: the paper's plain L2.
    fn default() -> Self {
        Self {
            group: 1,
            weight: 0.0,
            score_weight: 0.0,
        }
    }
}

impl Contrast {
    fn groups(&self, batch: usize) -> bool {
        self.group > 1 && batch.is_multiple_of(self.group)
    }

    pub(crate) fn applies(&self, batch: usize) -> bool {
        self.weight > 0.0 && self.groups(batch)
    }

    /// Whether the score term applies to a batch of `batch`.
    pub(crate) fn scores(&self, batch: usize) -> bool {
        self.score_weight > 0.0 && self.groups(batch)
    }
}

/// The single-net: one [`DynamicsHalf`] predicting the whole change.
#[derive(Module, Debug)]
pub struct SingleNet {
    pub(crate) half: DynamicsHalf,
}

impl SingleNet {
    pub fn new(config: &NetConfig, device: &Device) -> Self {
        super::initialised(|| Self {
            half: DynamicsHalf::new(config, config.grid().planes(), device),
        })
    }

    /// # Shapes
    /// state `[batch or 1, planes, H, W]` mm on the planning grid (a batch of 1 is shared by
    /// every action; planes: [`NetConfig::grid`]), actions `[batch, 6, H, W]` → next state
    /// `[batch, planes, H, W]` mm.
    pub fn forward(&self, state_mm: Tensor<4>, actions: Tensor<4>) -> Tensor<4> {
        let [batch, _, h, w] = actions.dims();
        let planes = state_mm.dims()[1];
        let features = self.half.state_features(state_mm.clone() / HEIGHT_SCALE_MM); // [1|batch, c, H, W]
        let change = self.half.forward_with_features(features, actions) * HEIGHT_SCALE_MM; // [batch, planes, H, W]
        state_mm.expand([batch, planes, h, w]) + change
    }
}

/// The paper's single-net loss: L2 on the next state (in units of [`HEIGHT_SCALE_MM`]).
pub fn single_loss(
    net: &SingleNet,
    state_mm: Tensor<4>,
    actions: Tensor<4>,
    next_mm: Tensor<4>,
) -> Tensor<1> {
    single_loss_with(
        net,
        state_mm,
        actions,
        next_mm,
        Contrast::default(),
        Norm::L2,
        0.0,
        None,
    )
}

/// [`single_loss`] in `norm`, plus `contrast.weight` × the [`contrast_loss`] of the next
/// state, `volume_weight` × its [`volume_loss`] and, with `goals`, `contrast.score_weight` ×
/// its [`score_loss`].
#[allow(clippy::too_many_arguments)] // the net, its three maps, and the loss's four knobs
pub fn single_loss_with(
    net: &SingleNet,
    state_mm: Tensor<4>,
    actions: Tensor<4>,
    next_mm: Tensor<4>,
    contrast: Contrast,
    norm: Norm,
    volume_weight: f32,
    goals: Option<&ScoreMaps>,
) -> Tensor<1> {
    let batch = actions.dims()[0];
    let next = net.forward(state_mm.clone(), actions);
    let mut loss = norm.error(next.clone(), next_mm.clone());
    if volume_weight > 0.0 {
        loss = loss + volume_loss(next.clone(), next_mm.clone()) * volume_weight;
    }
    if let Some(goals) = goals.filter(|_| contrast.scores(batch)) {
        let score = score_loss(
            next.clone(),
            next_mm.clone(),
            state_mm,
            goals,
            contrast.group,
        );
        loss = loss + score * contrast.score_weight;
    }
    if !contrast.applies(batch) {
        return loss;
    }
    loss + contrast_loss(next, next_mm, contrast.group) * contrast.weight
}

/// The scoop & dump-net: a scoop half, then a dump half that sees the state after the
/// predicted scoop and the scoop's summed change in mass.
#[derive(Module, Debug)]
pub struct ScoopDumpNet {
    pub(crate) scoop: DynamicsHalf,
    pub(crate) dump: DynamicsHalf,
}

/// Both outputs of the scoop & dump-net, in mm.
#[derive(Debug, Clone)]
pub struct ScoopDumpOutput {
    /// `[batch, planes, H, W]`: input + the scoop's change.
    pub after_scoop: Tensor<4>,
    /// `[batch, planes, H, W]`: input + both changes.
    pub next: Tensor<4>,
}

impl ScoopDumpNet {
    pub fn new(config: &NetConfig, device: &Device) -> Self {
        super::initialised(|| Self {
            scoop: DynamicsHalf::new(config, config.grid().planes(), device),
            // The state after the scoop, and the scoop's mean change.
            dump: DynamicsHalf::new(config, config.grid().planes() + 1, device),
        })
    }

    /// The second half reads the first half's change through `detach`, and `next` adds the
    /// detached change: so the next-state loss trains only the dump half, and the scoop half
    /// learns only from the intermediate-state loss (paper §5.2).
    ///
    /// # Shapes
    /// state `[batch or 1, planes, H, W]` mm on the planning grid, actions
    /// `[batch, 6, H, W]`.
    pub fn forward(&self, state_mm: Tensor<4>, actions: Tensor<4>) -> ScoopDumpOutput {
        let [batch, _, h, w] = actions.dims();
        let planes = state_mm.dims()[1];
        let state = state_mm.clone() / HEIGHT_SCALE_MM; // [1|batch, planes, H, W]
        let features = self.scoop.state_features(state.clone());
        let scoop_change = self.scoop.forward_with_features(features, actions.clone()); // [batch, planes, H, W]
        let state = state.expand([batch, planes, h, w]);
        let after_scoop = (state.clone() + scoop_change.clone()) * HEIGHT_SCALE_MM;
        let scoop_change = scoop_change.detach();
        // The summed change in mass, as a mean per cell, tiled over the map.
        let mass = (scoop_change.clone().sum_dims(&[1, 2, 3]) / (planes * h * w) as f32)
            .expand([batch, 1, h, w]);
        let dump_input = Tensor::cat(vec![state.clone() + scoop_change.clone(), mass], 1); // [batch, planes + 1, H, W]
        let dump_change = self.dump.forward(dump_input, actions); // [batch, planes, H, W]
        let next = (state + scoop_change + dump_change) * HEIGHT_SCALE_MM;
        ScoopDumpOutput { after_scoop, next }
    }
}

/// The scoop & dump-net loss: L2 on the next state plus an equal-weight L2 on the state after
/// the scoop.
pub fn scoop_dump_loss(
    net: &ScoopDumpNet,
    state_mm: Tensor<4>,
    actions: Tensor<4>,
    next_mm: Tensor<4>,
    after_scoop_mm: Tensor<4>,
) -> Tensor<1> {
    scoop_dump_loss_with(
        net,
        state_mm,
        actions,
        next_mm,
        after_scoop_mm,
        Contrast::default(),
        Norm::L2,
        0.0,
        None,
    )
}

/// [`scoop_dump_loss`] in `norm`, plus `contrast.weight` × the [`contrast_loss`] and
/// `volume_weight` × the [`volume_loss`] of both predicted states and, with `goals`,
/// `contrast.score_weight` × the [`score_loss`] of the next state (the one the planner
/// scores).
#[allow(clippy::too_many_arguments)] // the net, its four maps, and the loss's four knobs
pub fn scoop_dump_loss_with(
    net: &ScoopDumpNet,
    state_mm: Tensor<4>,
    actions: Tensor<4>,
    next_mm: Tensor<4>,
    after_scoop_mm: Tensor<4>,
    contrast: Contrast,
    norm: Norm,
    volume_weight: f32,
    goals: Option<&ScoreMaps>,
) -> Tensor<1> {
    let batch = actions.dims()[0];
    let out = net.forward(state_mm.clone(), actions);
    let mut loss = norm.error(out.next.clone(), next_mm.clone())
        + norm.error(out.after_scoop.clone(), after_scoop_mm.clone());
    if volume_weight > 0.0 {
        loss = loss
            + (volume_loss(out.next.clone(), next_mm.clone())
                + volume_loss(out.after_scoop.clone(), after_scoop_mm.clone()))
                * volume_weight;
    }
    if let Some(goals) = goals.filter(|_| contrast.scores(batch)) {
        let score = score_loss(
            out.next.clone(),
            next_mm.clone(),
            state_mm,
            goals,
            contrast.group,
        );
        loss = loss + score * contrast.score_weight;
    }
    if !contrast.applies(batch) {
        return loss;
    }
    let within = contrast_loss(out.next, next_mm, contrast.group)
        + contrast_loss(out.after_scoop, after_scoop_mm, contrast.group);
    loss + within * contrast.weight
}

/// Where a [`NetDynamics`] runs its forward passes.
#[derive(Debug, Clone)]
pub enum Engine {
    /// The fused CPU inference engine (`nets::fused`): what planning uses.
    Fused,
    /// A burn backend: tests, the backend comparison, and GPUs.
    Burn(Device),
}

impl From<Device> for Engine {
    fn from(device: Device) -> Self {
        Self::Burn(device)
    }
}

/// A trained dynamics net behind [`Dynamics`].
pub struct NetDynamics {
    engine: Running,
    name: &'static str,
    /// The net's planning grid ([`NetConfig::grid`]).
    grid: grid::PlanningGrid,
    /// Candidates per forward pass on a burn backend.
    pub chunk: usize,
}

// Built once per model load: the variants' size difference costs nothing.
#[allow(clippy::large_enum_variant)]
enum Running {
    Fused(FusedNet),
    Burn {
        net: Mutex<DynamicsNet>,
        device: Device,
    },
}

// Built once per checkpoint load: the variants' size difference costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub(crate) enum DynamicsNet {
    Single(SingleNet),
    ScoopDump(ScoopDumpNet),
}

impl NetDynamics {
    fn new(net: DynamicsNet, config: &NetConfig, engine: Engine, name: &'static str) -> Self {
        let engine = match engine {
            Engine::Fused => Running::Fused(match &net {
                DynamicsNet::Single(net) => FusedNet::single(net),
                DynamicsNet::ScoopDump(net) => FusedNet::scoop_dump(net),
            }),
            // On the engine's device, wherever the net was loaded.
            Engine::Burn(device) => Running::Burn {
                net: Mutex::new(match net {
                    DynamicsNet::Single(n) => DynamicsNet::Single(n.to_device(&device)),
                    DynamicsNet::ScoopDump(n) => DynamicsNet::ScoopDump(n.to_device(&device)),
                }),
                device,
            },
        };
        Self {
            engine,
            name,
            grid: config.grid(),
            chunk: 64,
        }
    }

    /// `config` is the one `net` was built with (its planning grid matters here).
    pub fn single(net: SingleNet, config: &NetConfig, engine: impl Into<Engine>) -> Self {
        Self::new(
            DynamicsNet::Single(net.valid()),
            config,
            engine.into(),
            "single",
        )
    }

    /// `config` is the one `net` was built with (its planning grid matters here).
    pub fn scoop_dump(net: ScoopDumpNet, config: &NetConfig, engine: impl Into<Engine>) -> Self {
        Self::new(
            DynamicsNet::ScoopDump(net.valid()),
            config,
            engine.into(),
            "scoop-dump",
        )
    }

    /// Predictions on the fused engine: `requests` encoded on the planning grid, run, and
    /// decoded back to each state's grid.
    fn predict_fused(
        &self,
        net: &FusedNet,
        requests: &[(&HeightMap, &[ScoopDump])],
    ) -> Vec<Vec<Prediction>> {
        let Some((first, _)) = requests.first() else {
            return Vec::new();
        };
        let (w, h, c) = self.grid.dims(first);
        let encoded: Vec<Vec<f32>> = requests
            .iter()
            .map(|(state, _)| self.grid.encode(state))
            .collect();
        let states: Vec<&[f32]> = encoded.iter().map(Vec::as_slice).collect();
        let samples = tagged(requests);
        let decode =
            |r: usize, values: &[f32]| self.grid.decode(requests[r].0, &encoded[r], values);
        let mut out: Vec<Vec<Prediction>> = requests
            .iter()
            .map(|(_, a)| Vec::with_capacity(a.len()))
            .collect();
        let predictions = net.predict(&states, h, w, f64::from(c), &samples);
        for (&(r, _), p) in samples.iter().zip(predictions) {
            out[r].push(Prediction {
                next: decode(r, &p.next),
                after_scoop: p.after_scoop.map(|s| decode(r, &s)),
            });
        }
        out
    }
}

/// Every candidate of `requests`, tagged with its request's index.
fn tagged(requests: &[(&HeightMap, &[ScoopDump])]) -> Vec<(usize, ScoopDump)> {
    requests
        .iter()
        .enumerate()
        .flat_map(|(r, (_, actions))| actions.iter().map(move |a| (r, *a)))
        .collect()
}

/// A height-map as a `[1, 1, H, W]` tensor.
pub fn height_map_tensor(map: &HeightMap, device: &Device) -> Tensor<4> {
    let data = TensorData::new(map.heights_mm().to_vec(), [1, 1, map.height(), map.width()]);
    Tensor::from_data(data, device)
}

/// Action maps of `actions` as a `[n, 6, H, W]` tensor.
pub fn action_tensor(
    actions: &[ScoopDump],
    width: usize,
    height: usize,
    cell_cm: f64,
    device: &Device,
) -> Tensor<4> {
    let per = ACTION_CHANNELS * width * height;
    let mut data = vec![0.0f32; actions.len() * per];
    for (action, out) in actions.iter().zip(data.chunks_exact_mut(per)) {
        ActionMap::write(action, width, height, cell_cm, out);
    }
    Tensor::from_data(
        TensorData::new(data, [actions.len(), ACTION_CHANNELS, height, width]),
        device,
    )
}

/// Splits a `[n, planes, H, W]` tensor into its `n` samples, each `[planes, H, W]` planar.
fn samples_of(tensor: Tensor<4>) -> Vec<Vec<f32>> {
    let [n, planes, h, w] = tensor.dims();
    let values = tensor.into_data().try_to_vec::<f32>().expect("f32 tensor");
    values
        .chunks_exact(planes * h * w)
        .take(n)
        .map(<[f32]>::to_vec)
        .collect()
}

impl Dynamics for NetDynamics {
    fn name(&self) -> &str {
        self.name
    }

    /// Runs the net on the planning grid; predictions come back at `state`'s resolution (see
    /// [`grid::PlanningGrid`]).
    fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
        let (net, device) = match &self.engine {
            Running::Fused(net) => return self.predict_fused(net, &[(state, actions)]).remove(0),
            Running::Burn { net, device } => (net.lock().expect("net lock"), device),
        };
        let (w, h, c) = self.grid.dims(state);
        let encoded = self.grid.encode(state);
        let planes = self.grid.planes();
        let state_tensor =
            Tensor::from_data(TensorData::new(encoded.clone(), [1, planes, h, w]), device);
        let decode = |tensor: Tensor<4>| -> Vec<HeightMap> {
            samples_of(tensor)
                .iter()
                .map(|p| self.grid.decode(state, &encoded, p))
                .collect()
        };
        let mut out = Vec::with_capacity(actions.len());
        for chunk in actions.chunks(self.chunk.max(1)) {
            let action_maps = action_tensor(chunk, w, h, f64::from(c), device);
            match &*net {
                DynamicsNet::Single(net) => {
                    let next = net.forward(state_tensor.clone(), action_maps);
                    out.extend(decode(next).into_iter().map(|next| Prediction {
                        next,
                        after_scoop: None,
                    }));
                }
                DynamicsNet::ScoopDump(net) => {
                    let o = net.forward(state_tensor.clone(), action_maps);
                    let scoops = decode(o.after_scoop);
                    let nexts = decode(o.next);
                    out.extend(nexts.into_iter().zip(scoops).map(|(next, s)| Prediction {
                        next,
                        after_scoop: Some(s),
                    }));
                }
            }
        }
        out
    }

    /// On a burn backend, candidates of different states share batches: each sample carries
    /// its own state (the state branch then runs per sample rather than once per state). The
    /// fused engine runs each state's branch once.
    fn predict_many(&self, requests: &[(&HeightMap, &[ScoopDump])]) -> Vec<Vec<Prediction>> {
        let (net, device) = match &self.engine {
            Running::Fused(net) => return self.predict_fused(net, requests),
            Running::Burn { .. } if requests.len() == 1 => {
                return vec![self.predict(requests[0].0, requests[0].1)];
            }
            Running::Burn { net, device } => (net.lock().expect("net lock"), device),
        };
        let Some((first, _)) = requests.first() else {
            return Vec::new();
        };
        let (w, h, c) = self.grid.dims(first);
        let planes = self.grid.planes();
        let encoded: Vec<Vec<f32>> = requests
            .iter()
            .map(|(state, _)| self.grid.encode(state))
            .collect();
        let samples = tagged(requests);
        let decode =
            |r: usize, values: &[f32]| self.grid.decode(requests[r].0, &encoded[r], values);
        let mut out: Vec<Vec<Prediction>> = requests
            .iter()
            .map(|(_, a)| Vec::with_capacity(a.len()))
            .collect();
        for chunk in samples.chunks(self.chunk.max(1)) {
            let states: Vec<f32> = chunk
                .iter()
                .flat_map(|(r, _)| encoded[*r].iter().copied())
                .collect();
            let state_tensor =
                Tensor::from_data(TensorData::new(states, [chunk.len(), planes, h, w]), device);
            let actions: Vec<ScoopDump> = chunk.iter().map(|(_, a)| *a).collect();
            let action_maps = action_tensor(&actions, w, h, f64::from(c), device);
            let (nexts, scoops) = match &*net {
                DynamicsNet::Single(net) => {
                    (samples_of(net.forward(state_tensor, action_maps)), None)
                }
                DynamicsNet::ScoopDump(net) => {
                    let o = net.forward(state_tensor, action_maps);
                    (samples_of(o.next), Some(samples_of(o.after_scoop)))
                }
            };
            let mut scoops = scoops.map(Vec::into_iter);
            for (&(r, _), next) in chunk.iter().zip(nexts) {
                let after_scoop = scoops
                    .as_mut()
                    .and_then(|s| s.next())
                    .map(|s| decode(r, &s));
                out[r].push(Prediction {
                    next: decode(r, &next),
                    after_scoop,
                });
            }
        }
        out
    }
}
