//! Shared building blocks: a stack of 3×3 conv + ReLU, and one dynamics "half" (two input
//! branches, a trunk, a 1×1 head).

use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

/// Width and depth of a net. Two presets: [`NetConfig::paper`] and [`NetConfig::cpu`]. A field
/// missing from a saved config (JSON or TOML) takes its default: so checkpoints saved before
/// `subcells` existed load as pooled nets.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct NetConfig {
    /// Channels of every hidden conv. Default 16; paper: 32.
    pub channels: usize,
    /// 3×3 convs in each input branch. Default and paper: 3.
    pub branch_depth: usize,
    /// 3×3 convs in the trunk after the branches are concatenated. Default 6; paper: 10.
    pub trunk_depth: usize,
    /// The planning grid: state cells pooled per side into one net cell (1 = the 1 cm state
    /// grid, 2 = a 2 cm grid with a quarter of the convolution work). Default and paper: 1.
    pub pool: usize,
    /// With `pool > 1`, the dynamics nets see and predict every fine cell: each coarse cell's
    /// `pool²` fine heights enter as planes and its `pool²` changes come out
    /// ([`PlanningGrid`](crate::grid::PlanningGrid)); the convolutions still run on the coarse
    /// grid. `false` (the default, and every checkpoint saved before it existed): the block's
    /// mean in, one change per block out. The value-net always pools.
    pub subcells: bool,
}

impl Default for NetConfig {
    fn default() -> Self {
        Self {
            channels: 16,
            branch_depth: 3,
            trunk_depth: 6,
            pool: 1,
            subcells: false,
        }
    }
}

impl NetConfig {
    /// The paper's size: 32 channels, 3-conv branches, a 10-conv trunk.
    pub fn paper() -> Self {
        Self {
            channels: 32,
            branch_depth: 3,
            trunk_depth: 10,
            pool: 1,
            subcells: false,
        }
    }

    /// The CPU default: narrower and shallower, chosen by benchmark (see the crate README).
    pub fn cpu() -> Self {
        Self {
            channels: 16,
            branch_depth: 3,
            trunk_depth: 6,
            pool: 2,
            subcells: false,
        }
    }

    /// How the dynamics nets' state enters and leaves their planning grid.
    pub fn grid(&self) -> crate::grid::PlanningGrid {
        crate::grid::PlanningGrid::new(self.pool, self.subcells)
    }
}

/// `depth` convs 3×3 ("same" padding), each followed by ReLU.
#[derive(Module, Debug)]
pub struct ConvStack {
    pub(crate) convs: Vec<Conv2d>,
}

impl ConvStack {
    pub fn new(in_channels: usize, channels: usize, depth: usize, device: &Device) -> Self {
        let convs = (0..depth)
            .map(|k| {
                let input = if k == 0 { in_channels } else { channels };
                Conv2dConfig::new([input, channels], [3, 3])
                    .with_padding(PaddingConfig2d::Same)
                    .init(device)
            })
            .collect();
        Self { convs }
    }

    /// # Shapes
    /// `[batch, in, H, W]` → `[batch, channels, H, W]`.
    pub fn forward(&self, mut x: Tensor<4>) -> Tensor<4> {
        for conv in &self.convs {
            x = relu(conv.forward(x));
        }
        x
    }
}

/// One dynamics network (the paper's single-net, and each half of the scoop & dump-net): a
/// state branch and an action-map branch, concatenated, a trunk, and a 1×1 conv to the
/// per-cell height change (one per plane of [`NetConfig::grid`]).
#[derive(Module, Debug)]
pub struct DynamicsHalf {
    pub(crate) state_branch: ConvStack,
    pub(crate) action_branch: ConvStack,
    pub(crate) trunk: ConvStack,
    pub(crate) head: Conv2d,
}

impl DynamicsHalf {
    pub fn new(config: &NetConfig, state_channels: usize, device: &Device) -> Self {
        let c = config.channels;
        Self {
            state_branch: ConvStack::new(state_channels, c, config.branch_depth, device),
            action_branch: ConvStack::new(crate::ACTION_CHANNELS, c, config.branch_depth, device),
            trunk: ConvStack::new(2 * c, c, config.trunk_depth, device),
            head: Conv2dConfig::new([c, config.grid().planes()], [1, 1]).init(device),
        }
    }

    /// The state branch alone, so a planner can run it once per state.
    ///
    /// # Shapes
    /// `[batch, state_channels, H, W]` → `[batch, channels, H, W]`.
    pub fn state_features(&self, state: Tensor<4>) -> Tensor<4> {
        self.state_branch.forward(state)
    }

    /// The rest of the half, from precomputed state features.
    ///
    /// # Shapes
    /// features `[batch or 1, channels, H, W]` (a batch of 1 is broadcast), actions
    /// `[batch, 6, H, W]` → change `[batch, planes, H, W]` (scaled units).
    pub fn forward_with_features(&self, features: Tensor<4>, actions: Tensor<4>) -> Tensor<4> {
        let [batch, _, h, w] = actions.dims();
        let [fb, c, _, _] = features.dims();
        let features = if fb == batch {
            features
        } else {
            features.expand([batch, c, h, w])
        };
        let action_features = self.action_branch.forward(actions); // [batch, c, H, W]
        let x = Tensor::cat(vec![features, action_features], 1); // [batch, 2c, H, W]
        self.head.forward(self.trunk.forward(x)) // [batch, planes, H, W]
    }

    /// # Shapes
    /// state `[batch, state_channels, H, W]`, actions `[batch, 6, H, W]` →
    /// `[batch, planes, H, W]`.
    pub fn forward(&self, state: Tensor<4>, actions: Tensor<4>) -> Tensor<4> {
        self.forward_with_features(self.state_features(state), actions)
    }
}
