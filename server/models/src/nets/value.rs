//! The value-net (paper §4.2): predicts the change in mean absolute error to the goal.

use std::sync::Mutex;

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{AvgPool2d, AvgPool2dConfig};
use burn::nn::{Linear, LinearConfig, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::activation::relu;
use scoopnet_world::{HeightMap, ScoopDump};

use super::HEIGHT_SCALE_MM;
use super::dynamics::{Engine, action_tensor, height_map_tensor};
use super::fused::FusedValue;
use super::layers::{ConvStack, NetConfig};
use crate::{Value, grid};

/// The value-net's size; the fully connected layer depends on the map size.
#[derive(Config, Debug, PartialEq)]
pub struct ValueNetConfig {
    pub net: NetConfig,
    /// Rows (y) of the net's grid: the state's rows pooled by `net.pool`. Default 48.
    #[config(default = 48)]
    pub height: usize,
    /// Columns (x) of the net's grid. Default 64.
    #[config(default = 64)]
    pub width: usize,
}

/// Three branches (state, goal, action map), a trunk, then conv 16 3×3, avgpool 4×4,
/// conv 16 3×3, avgpool 4×4, and a fully connected layer to one scalar.
#[derive(Module, Debug)]
pub struct ValueNet {
    pub(crate) state_branch: ConvStack,
    pub(crate) goal_branch: ConvStack,
    pub(crate) action_branch: ConvStack,
    pub(crate) trunk: ConvStack,
    pub(crate) conv_a: Conv2d,
    pub(crate) pool_a: AvgPool2d,
    pub(crate) conv_b: Conv2d,
    pub(crate) pool_b: AvgPool2d,
    pub(crate) fc: Linear,
}

impl ValueNetConfig {
    /// The value-net for `net` on a state grid of `width × height` cells (pooled here).
    pub fn for_state_grid(net: NetConfig, width: usize, height: usize) -> Self {
        let pool = net.pool.max(1);
        Self::new(net)
            .with_height(height.div_ceil(pool))
            .with_width(width.div_ceil(pool))
    }

    pub fn init(&self, device: &Device) -> ValueNet {
        let c = self.net.channels;
        let depth = self.net.branch_depth;
        let conv16 = |input| {
            Conv2dConfig::new([input, 16], [3, 3])
                .with_padding(PaddingConfig2d::Same)
                .init(device)
        };
        let pooled = (self.height / 16) * (self.width / 16);
        super::initialised(|| ValueNet {
            state_branch: ConvStack::new(1, c, depth, device),
            goal_branch: ConvStack::new(1, c, depth, device),
            action_branch: ConvStack::new(crate::ACTION_CHANNELS, c, depth, device),
            trunk: ConvStack::new(3 * c, c, self.net.trunk_depth, device),
            conv_a: conv16(c),
            pool_a: AvgPool2dConfig::new([4, 4]).init(),
            conv_b: conv16(16),
            pool_b: AvgPool2dConfig::new([4, 4]).init(),
            fc: LinearConfig::new(16 * pooled, 1).init(device),
        })
    }
}

impl ValueNet {
    /// # Shapes
    /// state and goal `[batch or 1, 1, H, W]` mm (a batch of 1 is shared), actions
    /// `[batch, 6, H, W]` → `[batch, 1]`, the predicted change in L1 error (mm).
    pub fn forward(
        &self,
        state_mm: Tensor<4>,
        goal_mm: Tensor<4>,
        actions: Tensor<4>,
    ) -> Tensor<2> {
        let [batch, _, h, w] = actions.dims();
        let expand = |t: Tensor<4>| {
            let [b, c, _, _] = t.dims();
            if b == batch {
                t
            } else {
                t.expand([batch, c, h, w])
            }
        };
        let s = expand(self.state_branch.forward(state_mm / HEIGHT_SCALE_MM)); // [batch, c, H, W]
        let g = expand(self.goal_branch.forward(goal_mm / HEIGHT_SCALE_MM)); // [batch, c, H, W]
        let a = self.action_branch.forward(actions); // [batch, c, H, W]
        let x = self.trunk.forward(Tensor::cat(vec![s, g, a], 1)); // [batch, c, H, W]
        let x = self.pool_a.forward(relu(self.conv_a.forward(x))); // [batch, 16, H/4, W/4]
        let x = self.pool_b.forward(relu(self.conv_b.forward(x))); // [batch, 16, H/16, W/16]
        self.fc.forward(x.flatten::<2>(1, 3)) // [batch, 1]
    }
}

/// L2 on the change in mean absolute error to the goal (mm).
pub fn value_loss(
    net: &ValueNet,
    state_mm: Tensor<4>,
    goal_mm: Tensor<4>,
    actions: Tensor<4>,
    change_mm: Tensor<2>,
) -> Tensor<1> {
    (net.forward(state_mm, goal_mm, actions) - change_mm)
        .powi_scalar(2)
        .mean()
}

/// A trained value-net behind [`Value`].
pub struct NetValue {
    engine: Running,
    pool: usize,
    /// Candidates per forward pass on a burn backend.
    pub chunk: usize,
}

// Built once per model load: the variants' size difference costs nothing.
#[allow(clippy::large_enum_variant)]
enum Running {
    Fused(FusedValue),
    Burn {
        net: Mutex<ValueNet>,
        device: Device,
    },
}

impl NetValue {
    /// `config` is the one `net` was built with: its map size is that of the planning grid.
    pub fn new(net: ValueNet, config: &ValueNetConfig, engine: impl Into<Engine>) -> Self {
        let net = net.valid();
        let engine = match engine.into() {
            Engine::Fused => Running::Fused(FusedValue::new(&net)),
            Engine::Burn(device) => Running::Burn {
                net: Mutex::new(net.to_device(&device)),
                device,
            },
        };
        Self {
            engine,
            pool: config.net.pool.max(1),
            chunk: 64,
        }
    }
}

impl Value for NetValue {
    fn name(&self) -> &str {
        "value"
    }

    fn score(&self, state: &HeightMap, goal: &HeightMap, actions: &[ScoopDump]) -> Vec<f32> {
        let state = grid::pool_mean(state, self.pool);
        let goal = grid::pool_mean(goal, self.pool);
        let (w, h, c) = (state.width(), state.height(), f64::from(state.cell_cm()));
        let (net, device) = match &self.engine {
            Running::Fused(net) => {
                let per = crate::ACTION_CHANNELS * w * h;
                return net.score(
                    state.heights_mm(),
                    goal.heights_mm(),
                    h,
                    w,
                    actions.len(),
                    &|k, planar: &mut [f32]| {
                        crate::ActionMap::write(&actions[k], w, h, c, &mut planar[..per]);
                    },
                );
            }
            Running::Burn { net, device } => (net.lock().expect("net lock"), device),
        };
        let s = height_map_tensor(&state, device);
        let g = height_map_tensor(&goal, device);
        let mut out = Vec::with_capacity(actions.len());
        for chunk in actions.chunks(self.chunk.max(1)) {
            let scores = net.forward(s.clone(), g.clone(), action_tensor(chunk, w, h, c, device));
            out.extend(scores.into_data().try_to_vec::<f32>().expect("f32 tensor"));
        }
        out
    }
}
