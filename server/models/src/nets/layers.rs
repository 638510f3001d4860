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
    /// The dynamics nets' state branches also see where each cell is: [`COORD_PLANES`]
    /// planes of position ([`coord_planes`]). A convolution alone is the same everywhere,
    /// but a tray is not: the divider stops the spoon and the walls stop the beans. A cell
    /// by the divider is 32 cm from either side wall, beyond what the CPU preset's nine
    /// 3 × 3 convolutions on 2 cm cells see (18 cm either way), and the divider itself is a
    /// strip of zero height, as an empty floor is. `false` (the default, and every
    /// checkpoint saved before it existed): no position. The value-net ignores it.
    pub coords: bool,
}

impl Default for NetConfig {
    fn default() -> Self {
        Self {
            channels: 16,
            branch_depth: 3,
            trunk_depth: 6,
            pool: 1,
            subcells: false,
            coords: false,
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
            coords: false,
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
            coords: false,
        }
    }

    /// How the dynamics nets' state enters and leaves their planning grid.
    pub fn grid(&self) -> crate::grid::PlanningGrid {
        crate::grid::PlanningGrid::new(self.pool, self.subcells)
    }
}

/// Planes of position a state branch sees with [`NetConfig::coords`].
pub const COORD_PLANES: usize = 2;

/// The position planes of an `h × w` grid, `[2, h, w]` planar: x, then y, each running from
/// −1 at one edge to +1 at the other through the cells' centres.
pub fn coord_planes(h: usize, w: usize) -> Vec<f32> {
    let at = |k: usize, n: usize| (2 * k + 1) as f32 / n as f32 - 1.0;
    let x = (0..h).flat_map(|_| (0..w).map(move |i| at(i, w)));
    let y = (0..h).flat_map(|j| (0..w).map(move |_| at(j, h)));
    x.chain(y).collect()
}

/// `state` with the [`coord_planes`] of its grid appended as its last channels.
///
/// # Shapes
/// `[batch, c, H, W]` → `[batch, c + 2, H, W]`.
fn with_coords(state: Tensor<4>) -> Tensor<4> {
    let [batch, _, h, w] = state.dims();
    let coords = Tensor::<4>::from_data(
        TensorData::new(coord_planes(h, w), [1, COORD_PLANES, h, w]),
        &state.device(),
    )
    .expand([batch, COORD_PLANES, h, w]);
    Tensor::cat(vec![state, coords], 1)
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
    /// The state branch also sees [`coord_planes`] ([`NetConfig::coords`]): a setting of the
    /// config, not a weight (saved with the config, not the record).
    pub(crate) coords: bool,
}

impl DynamicsHalf {
    /// `state_channels` are the state's own (the position planes come on top).
    pub fn new(config: &NetConfig, state_channels: usize, device: &Device) -> Self {
        let c = config.channels;
        let position = if config.coords { COORD_PLANES } else { 0 };
        Self {
            state_branch: ConvStack::new(state_channels + position, c, config.branch_depth, device),
            action_branch: ConvStack::new(crate::ACTION_CHANNELS, c, config.branch_depth, device),
            trunk: ConvStack::new(2 * c, c, config.trunk_depth, device),
            head: Conv2dConfig::new([c, config.grid().planes()], [1, 1]).init(device),
            coords: config.coords,
        }
    }

    /// The state branch alone, so a planner can run it once per state.
    ///
    /// # Shapes
    /// `[batch, state_channels, H, W]` → `[batch, channels, H, W]`.
    pub fn state_features(&self, state: Tensor<4>) -> Tensor<4> {
        if self.coords {
            return self.state_branch.forward(with_coords(state));
        }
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
