//! The single-net and the scoop & dump-net, their losses, and [`NetDynamics`], which puts
//! either behind the [`Dynamics`](crate::Dynamics) trait.

use std::sync::Mutex;

use burn::prelude::*;
use scoopnet_world::{HeightMap, ScoopDump};

use super::HEIGHT_SCALE_MM;
use super::fused::FusedNet;
use super::layers::{DynamicsHalf, NetConfig};
use crate::{ACTION_CHANNELS, ActionMap, Dynamics, Prediction, grid};

fn mse(prediction: Tensor<4>, target: Tensor<4>) -> Tensor<1> {
    ((prediction - target) / HEIGHT_SCALE_MM)
        .powi_scalar(2)
        .mean()
}

/// The single-net: one [`DynamicsHalf`] predicting the whole change.
#[derive(Module, Debug)]
pub struct SingleNet {
    pub(crate) half: DynamicsHalf,
}

impl SingleNet {
    pub fn new(config: &NetConfig, device: &Device) -> Self {
        Self {
            half: DynamicsHalf::new(config, 1, device),
        }
    }

    /// # Shapes
    /// state `[batch or 1, 1, H, W]` mm (a batch of 1 is shared by every action), actions
    /// `[batch, 6, H, W]` → next state `[batch, 1, H, W]` mm.
    pub fn forward(&self, state_mm: Tensor<4>, actions: Tensor<4>) -> Tensor<4> {
        let [batch, _, h, w] = actions.dims();
        let features = self.half.state_features(state_mm.clone() / HEIGHT_SCALE_MM); // [1|batch, c, H, W]
        let change = self.half.forward_with_features(features, actions) * HEIGHT_SCALE_MM; // [batch, 1, H, W]
        state_mm.expand([batch, 1, h, w]) + change
    }
}

/// The paper's single-net loss: L2 on the next state (in units of [`HEIGHT_SCALE_MM`]).
pub fn single_loss(
    net: &SingleNet,
    state_mm: Tensor<4>,
    actions: Tensor<4>,
    next_mm: Tensor<4>,
) -> Tensor<1> {
    mse(net.forward(state_mm, actions), next_mm)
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
    /// `[batch, 1, H, W]`: input + the scoop's change.
    pub after_scoop: Tensor<4>,
    /// `[batch, 1, H, W]`: input + both changes.
    pub next: Tensor<4>,
}

impl ScoopDumpNet {
    pub fn new(config: &NetConfig, device: &Device) -> Self {
        Self {
            scoop: DynamicsHalf::new(config, 1, device),
            dump: DynamicsHalf::new(config, 2, device),
        }
    }

    /// The second half reads the first half's change through `detach`, and `next` adds the
    /// detached change: so the next-state loss trains only the dump half, and the scoop half
    /// learns only from the intermediate-state loss (paper §5.2).
    ///
    /// # Shapes
    /// state `[batch or 1, 1, H, W]` mm, actions `[batch, 6, H, W]`.
    pub fn forward(&self, state_mm: Tensor<4>, actions: Tensor<4>) -> ScoopDumpOutput {
        let [batch, _, h, w] = actions.dims();
        let state = state_mm.clone() / HEIGHT_SCALE_MM; // [1|batch, 1, H, W]
        let features = self.scoop.state_features(state.clone());
        let scoop_change = self.scoop.forward_with_features(features, actions.clone()); // [batch, 1, H, W]
        let state = state.expand([batch, 1, h, w]);
        let after_scoop = (state.clone() + scoop_change.clone()) * HEIGHT_SCALE_MM;
        let scoop_change = scoop_change.detach();
        // The summed change in mass, as a mean per cell, tiled over the map.
        let mass =
            (scoop_change.clone().sum_dims(&[2, 3]) / (h * w) as f32).expand([batch, 1, h, w]);
        let dump_input = Tensor::cat(vec![state.clone() + scoop_change.clone(), mass], 1); // [batch, 2, H, W]
        let dump_change = self.dump.forward(dump_input, actions); // [batch, 1, H, W]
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
    let out = net.forward(state_mm, actions);
    mse(out.next, next_mm) + mse(out.after_scoop, after_scoop_mm)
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
    /// The net's planning grid ([`NetConfig::pool`]).
    pool: usize,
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
            pool: config.pool.max(1),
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

    /// Predictions on the fused engine: `requests` pooled to the planning grid, run, and
    /// refined back to each state's grid.
    fn predict_fused(
        &self,
        net: &FusedNet,
        requests: &[(&HeightMap, &[ScoopDump])],
    ) -> Vec<Vec<Prediction>> {
        let coarse: Vec<HeightMap> = requests
            .iter()
            .map(|(state, _)| grid::pool_mean(state, self.pool))
            .collect();
        let Some(first) = coarse.first() else {
            return Vec::new();
        };
        let (w, h, c) = (first.width(), first.height(), first.cell_cm());
        let states: Vec<&[f32]> = coarse.iter().map(HeightMap::heights_mm).collect();
        let samples = tagged(requests);
        let map = |r: usize, values: Vec<f32>| -> HeightMap {
            let coarse_map =
                HeightMap::from_vec(w, h, c, values.into_iter().map(|v| v.max(0.0)).collect())
                    .expect("shape");
            if self.pool == 1 {
                coarse_map
            } else {
                grid::apply_coarse_change(requests[r].0, &coarse[r], &coarse_map, self.pool)
            }
        };
        let mut out: Vec<Vec<Prediction>> = requests
            .iter()
            .map(|(_, a)| Vec::with_capacity(a.len()))
            .collect();
        let predictions = net.predict(&states, h, w, f64::from(c), &samples);
        for (&(r, _), p) in samples.iter().zip(predictions) {
            out[r].push(Prediction {
                next: map(r, p.next),
                after_scoop: p.after_scoop.map(|s| map(r, s)),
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

/// Splits a `[n, 1, H, W]` tensor into height-maps (negative heights clamped to 0).
pub fn height_maps_from(tensor: Tensor<4>, cell_cm: f32) -> Vec<HeightMap> {
    let [n, _, h, w] = tensor.dims();
    let values = tensor.into_data().try_to_vec::<f32>().expect("f32 tensor");
    values
        .chunks_exact(h * w)
        .take(n)
        .map(|chunk| {
            HeightMap::from_vec(w, h, cell_cm, chunk.iter().map(|v| v.max(0.0)).collect())
                .expect("shape")
        })
        .collect()
}

impl Dynamics for NetDynamics {
    fn name(&self) -> &str {
        self.name
    }

    /// Runs the net on the planning grid; predictions come back at `state`'s resolution (the
    /// coarse change added to the fine state, see [`crate::grid`]).
    fn predict(&self, state: &HeightMap, actions: &[ScoopDump]) -> Vec<Prediction> {
        let (net, device) = match &self.engine {
            Running::Fused(net) => return self.predict_fused(net, &[(state, actions)]).remove(0),
            Running::Burn { net, device } => (net.lock().expect("net lock"), device),
        };
        let coarse = grid::pool_mean(state, self.pool);
        let (w, h, c) = (coarse.width(), coarse.height(), coarse.cell_cm());
        let state_tensor = height_map_tensor(&coarse, device);
        let refine = |maps: Vec<HeightMap>| -> Vec<HeightMap> {
            if self.pool == 1 {
                return maps;
            }
            maps.iter()
                .map(|m| grid::apply_coarse_change(state, &coarse, m, self.pool))
                .collect()
        };
        let mut out = Vec::with_capacity(actions.len());
        for chunk in actions.chunks(self.chunk.max(1)) {
            let action_maps = action_tensor(chunk, w, h, f64::from(c), device);
            match &*net {
                DynamicsNet::Single(net) => {
                    let next = net.forward(state_tensor.clone(), action_maps);
                    out.extend(refine(height_maps_from(next, c)).into_iter().map(|next| {
                        Prediction {
                            next,
                            after_scoop: None,
                        }
                    }));
                }
                DynamicsNet::ScoopDump(net) => {
                    let o = net.forward(state_tensor.clone(), action_maps);
                    let scoops = refine(height_maps_from(o.after_scoop, c));
                    let nexts = refine(height_maps_from(o.next, c));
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
        let coarse: Vec<HeightMap> = requests
            .iter()
            .map(|(state, _)| grid::pool_mean(state, self.pool))
            .collect();
        let Some(first) = coarse.first() else {
            return Vec::new();
        };
        let (w, h, c) = (first.width(), first.height(), first.cell_cm());
        let samples = tagged(requests);
        let refine = |r: usize, map: HeightMap| -> HeightMap {
            if self.pool == 1 {
                map
            } else {
                grid::apply_coarse_change(requests[r].0, &coarse[r], &map, self.pool)
            }
        };
        let mut out: Vec<Vec<Prediction>> = requests
            .iter()
            .map(|(_, a)| Vec::with_capacity(a.len()))
            .collect();
        for chunk in samples.chunks(self.chunk.max(1)) {
            let states: Vec<f32> = chunk
                .iter()
                .flat_map(|(r, _)| coarse[*r].heights_mm().iter().copied())
                .collect();
            let state_tensor =
                Tensor::from_data(TensorData::new(states, [chunk.len(), 1, h, w]), device);
            let actions: Vec<ScoopDump> = chunk.iter().map(|(_, a)| *a).collect();
            let action_maps = action_tensor(&actions, w, h, f64::from(c), device);
            let (nexts, scoops) = match &*net {
                DynamicsNet::Single(net) => (
                    height_maps_from(net.forward(state_tensor, action_maps), c),
                    None,
                ),
                DynamicsNet::ScoopDump(net) => {
                    let o = net.forward(state_tensor, action_maps);
                    (
                        height_maps_from(o.next, c),
                        Some(height_maps_from(o.after_scoop, c)),
                    )
                }
            };
            let mut scoops = scoops.map(Vec::into_iter);
            for (&(r, _), next) in chunk.iter().zip(nexts) {
                let after_scoop = scoops.as_mut().and_then(|s| s.next()).map(|s| refine(r, s));
                out[r].push(Prediction {
                    next: refine(r, next),
                    after_scoop,
                });
            }
        }
        out
    }
}
