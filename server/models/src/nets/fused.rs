//! Fused CPU inference for the dynamics nets: what planning runs on (see the crate README's
//! backend table; it is ~3× burn's CPU backends and ahead of PyTorch here).
//!
//! The weights are copied out of a trained burn module once; a forward pass is then plain
//! Rust over channels-last feature maps with a one-cell zero border (so a 3×3 "same" conv
//! needs no edge cases). Three things make it fast:
//! - **A register-blocked direct convolution.** Each call computes 8 output pixels × 16
//!   output channels in registers: for every tap and input channel it loads one 16-wide
//!   weight vector and does 8 broadcast FMAs (AVX-512 here, AVX2 or plain loops elsewhere,
//!   picked at run time). ReLU and the bias are fused into the write-back.
//! - **The state's work is done once per state.** The state branch and the state's half of
//!   the trunk's first conv (the trunk's input is `cat(state features, action features)`, and
//!   a conv is linear in its input channels) are computed once per state and become the
//!   initial accumulators of every candidate's first trunk conv.
//! - **Candidates run in parallel** (rayon), each end to end in its own scratch maps, so
//!   nothing is shared between threads but the weights.
//!
//! Predictions agree with burn's to float rounding (test
//! `fused_inference_predicts_what_burn_predicts`).
//!
//! The crate denies `unsafe`; this module allows it for two things only, each with its
//! SAFETY note: calling the kernel compiled for the CPU's instruction set once detected, and
//! the kernel's unchecked loads inside bounds it asserts up front (bounds checks in the inner
//! loop cost 2.7× here).
#![allow(unsafe_code)]

use burn::nn::conv::Conv2d;
use burn::prelude::*;
use rayon::prelude::*;
use scoopnet_world::ScoopDump;

use super::HEIGHT_SCALE_MM;
use super::dynamics::{ScoopDumpNet, SingleNet};

mod train;
use super::layers::{COORD_PLANES, ConvStack, DynamicsHalf, coord_planes};
use crate::{ACTION_CHANNELS, ActionMap};
#[cfg(test)]
pub(crate) use train::Params;
pub(crate) use train::{
    DynamicsBatch, DynamicsLoss, FusedDynamicsTrainer, FusedValueTrainer, ValueBatch,
};

/// Output channels per register block (one AVX-512 vector of f32, two AVX2 ones).
const LANES: usize = 16;
/// Output pixels per register block with AVX-512 (and plain loops): 8 accumulators of one
/// zmm register each, of 32.
const PIXELS: usize = 8;
/// Output pixels per register block with AVX2: 6 × 2 ymm accumulators, 2 for the weights and
/// 1 for the broadcast input fill 15 of its 16 registers (8 pixels would spill every
/// accumulator to the stack on each tap; measured in the crate README).
const AVX2_PIXELS: usize = 6;

/// The AVX2 kernel's pixels per register block: [`AVX2_PIXELS`], or 4 or 8 when the
/// environment sets `SCOOPNET_FUSED_AVX2_PIXELS` (how the choice was measured: `scoopnet
/// bench --compare-torch` under each).
#[cfg(target_arch = "x86_64")]
fn avx2_pixels() -> usize {
    static PIXELS_AVX2: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *PIXELS_AVX2.get_or_init(|| {
        std::env::var("SCOOPNET_FUSED_AVX2_PIXELS")
            .ok()
            .and_then(|v| v.parse().ok())
            .filter(|p| [4, 6, 8].contains(p))
            .unwrap_or(AVX2_PIXELS)
    })
}

/// A feature map, channels last, with a one-cell zero border:
/// `data[((y + 1) * (w + 2) + x + 1) * stride + c]` is channel `c` of cell `(y, x)`.
/// Only the interior is ever written, so the border stays zero.
#[derive(Debug, Clone)]
struct Map {
    h: usize,
    w: usize,
    stride: usize,
    data: Vec<f32>,
}

impl Map {
    fn new(h: usize, w: usize, stride: usize) -> Self {
        Self {
            h,
            w,
            stride,
            data: vec![0.0; (h + 2) * (w + 2) * stride],
        }
    }

    /// Index of channel 0 of interior cell `(y, x)`.
    fn at(&self, y: usize, x: usize) -> usize {
        ((y + 1) * (self.w + 2) + x + 1) * self.stride
    }

    /// A half's state input: `channels` of the state's own, then the position planes when
    /// `coords` ([`coord_planes`]), written here once (fills write only the first
    /// `channels`, so they stay).
    fn state_input(h: usize, w: usize, channels: usize, coords: bool) -> Self {
        if !coords {
            return Self::new(h, w, channels);
        }
        let mut map = Self::new(h, w, channels + COORD_PLANES);
        map.fill_planar_from(&coord_planes(h, w), channels, COORD_PLANES);
        map
    }

    /// Fills channels `0..channels` from a planar `[channels, h, w]` slice.
    fn fill_planar(&mut self, planar: &[f32], channels: usize) {
        self.fill_planar_from(planar, 0, channels);
    }

    /// Fills channels `from..from + channels` from a planar `[channels, h, w]` slice.
    fn fill_planar_from(&mut self, planar: &[f32], from: usize, channels: usize) {
        let plane = self.h * self.w;
        for y in 0..self.h {
            for x in 0..self.w {
                let at = self.at(y, x) + from;
                for c in 0..channels {
                    self.data[at + c] = planar[c * plane + y * self.w + x];
                }
            }
        }
    }
}

/// One 3×3 "same" conv (or 1×1, see [`Head`]), its weights packed for the kernel.
#[derive(Debug, Clone)]
struct Conv3 {
    cin: usize,
    /// Output channels rounded up to [`LANES`]: the channel stride of its output maps (the
    /// extra channels have zero weights and bias, so they stay 0 through ReLU).
    stride_out: usize,
    /// `[block][tap = ky * 3 + kx][ci][LANES]`.
    weights: Vec<f32>,
    /// `[stride_out]`.
    bias: Vec<f32>,
}

impl Conv3 {
    /// Input channels `from..from + cin` of a burn conv with weights `[cout, cin_all, 3, 3]`;
    /// its bias only when `with_bias`.
    fn from_burn(conv: &Conv2d, from: usize, cin: usize, with_bias: bool) -> Self {
        let [cout, cin_all, kh, kw] = conv.weight.dims();
        assert_eq!([kh, kw], [3, 3], "a 3×3 conv");
        assert!(from + cin <= cin_all, "input channels in range");
        let weight = floats(conv.weight.val());
        let stride_out = cout.div_ceil(LANES) * LANES;
        let mut weights = vec![0.0; stride_out * 9 * cin];
        for co in 0..cout {
            for ci in 0..cin {
                for tap in 0..9 {
                    let (block, lane) = (co / LANES, co % LANES);
                    weights[((block * 9 + tap) * cin + ci) * LANES + lane] =
                        weight[(co * cin_all + from + ci) * 9 + tap];
                }
            }
        }
        let mut bias = vec![0.0; stride_out];
        if with_bias && let Some(b) = &conv.bias {
            bias[..cout].copy_from_slice(&floats(b.val()));
        }
        Self {
            cin,
            stride_out,
            weights,
            bias,
        }
    }

    /// Writes these weights back into input channels `from..from + cin` of `conv` (and its
    /// bias when `with_bias`): the inverse of [`Conv3::from_burn`].
    fn write_burn(&self, conv: &mut Conv2d, from: usize, with_bias: bool) {
        let [cout, cin_all, _, _] = conv.weight.dims();
        let mut weight = floats(conv.weight.val());
        for co in 0..cout {
            for ci in 0..self.cin {
                for tap in 0..9 {
                    let (block, lane) = (co / LANES, co % LANES);
                    weight[(co * cin_all + from + ci) * 9 + tap] =
                        self.weights[((block * 9 + tap) * self.cin + ci) * LANES + lane];
                }
            }
        }
        set_param(&mut conv.weight, weight);
        if with_bias && let Some(bias) = &mut conv.bias {
            set_param(bias, self.bias[..cout].to_vec());
        }
    }

    /// `out = act(conv(input) + init)`, where `init` is a map of initial accumulators
    /// (already holding a bias) or, when `None`, this conv's bias.
    fn forward(&self, input: &Map, init: Option<&Map>, relu: bool, out: &mut Map) {
        assert!(input.stride >= self.cin, "input has the conv's channels");
        assert_eq!(
            (out.h, out.w, out.stride),
            (input.h, input.w, self.stride_out)
        );
        if let Some(init) = init {
            assert_eq!((init.h, init.w, init.stride), (out.h, out.w, out.stride));
        }
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has the features `forward_avx512` is compiled for.
                return unsafe { self.forward_avx512(input, init, relu, out) };
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: as above.
                return unsafe {
                    match avx2_pixels() {
                        4 => self.forward_avx2::<4>(input, init, relu, out),
                        8 => self.forward_avx2::<8>(input, init, relu, out),
                        _ => self.forward_avx2::<AVX2_PIXELS>(input, init, relu, out),
                    }
                };
            }
            self.forward_with::<PIXELS, false>(input, init, relu, out)
        }
        #[cfg(not(target_arch = "x86_64"))]
        self.forward_with::<PIXELS, true>(input, init, relu, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,fma")]
    fn forward_avx512(&self, input: &Map, init: Option<&Map>, relu: bool, out: &mut Map) {
        self.forward_with::<PIXELS, true>(input, init, relu, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn forward_avx2<const P: usize>(
        &self,
        input: &Map,
        init: Option<&Map>,
        relu: bool,
        out: &mut Map,
    ) {
        self.forward_with::<P, true>(input, init, relu, out)
    }

    /// The convolution, inlined into each target-feature wrapper above so that the compiler
    /// vectorises it for that instruction set. `P`: output pixels per register block. `FMA`:
    /// use fused multiply-adds (only where the hardware has them: without, `mul_add` is a
    /// slow library call).
    #[inline(always)]
    fn forward_with<const P: usize, const FMA: bool>(
        &self,
        input: &Map,
        init: Option<&Map>,
        relu: bool,
        out: &mut Map,
    ) {
        let (h, w) = (input.h, input.w);
        let row = (w + 2) * input.stride;
        let per_block = 9 * self.cin * LANES;
        for block in 0..self.stride_out / LANES {
            let weights = &self.weights[block * per_block..(block + 1) * per_block];
            let lane0 = block * LANES;
            for y in 0..h {
                let mut x = 0;
                while x < w {
                    let n = (w - x).min(P);
                    let mut acc = [[0.0f32; LANES]; P];
                    for (q, a) in acc.iter_mut().enumerate().take(n) {
                        let from = match init {
                            Some(init) => &init.data[init.at(y, x + q) + lane0..][..LANES],
                            None => &self.bias[lane0..lane0 + LANES],
                        };
                        a.copy_from_slice(from);
                    }
                    // The window of output (y, x) starts at padded cell (y, x).
                    let start = y * row + x * input.stride;
                    if n == P {
                        tile::<P, FMA>(input, start, row, self.cin, weights, &mut acc);
                    } else {
                        for (q, a) in acc.iter_mut().enumerate().take(n) {
                            let mut one = [*a];
                            let at = start + q * input.stride;
                            tile::<1, FMA>(input, at, row, self.cin, weights, &mut one);
                            *a = one[0];
                        }
                    }
                    for (q, a) in acc.iter().enumerate().take(n) {
                        let at = out.at(y, x + q) + lane0;
                        let dst = &mut out.data[at..at + LANES];
                        for (d, v) in dst.iter_mut().zip(a) {
                            *d = if relu { v.max(0.0) } else { *v };
                        }
                    }
                    x += n;
                }
            }
        }
    }
}

/// `P` output pixels × [`LANES`] channels: `acc[p] += Σ_tap Σ_ci input[p's tap, ci] ·
/// weights[tap, ci]`. `start` indexes the top-left cell of pixel 0's window in `input`.
#[inline(always)]
fn tile<const P: usize, const FMA: bool>(
    input: &Map,
    start: usize,
    row: usize,
    cin: usize,
    weights: &[f32],
    acc_out: &mut [[f32; LANES]; P],
) {
    let stride = input.stride;
    // Every read below is inside these bounds (the last pixel's bottom-right tap).
    assert!(start + 2 * row + (P + 1) * stride + cin <= input.data.len());
    assert!(cin <= stride && weights.len() >= 9 * cin * LANES);
    let (ip, wp) = (input.data.as_ptr(), weights.as_ptr());
    let mut acc = *acc_out;
    for ky in 0..3 {
        for kx in 0..3 {
            let base = start + ky * row + kx * stride;
            let taps = (ky * 3 + kx) * cin * LANES;
            for ci in 0..cin {
                // SAFETY: `taps + ci * LANES + LANES <= 9 * cin * LANES <= weights.len()`,
                // and `base + p * stride + ci` is below the bound asserted above.
                let wv: [f32; LANES] = unsafe { *wp.add(taps + ci * LANES).cast() };
                for (p, a) in acc.iter_mut().enumerate() {
                    let v = unsafe { *ip.add(base + p * stride + ci) };
                    for (a, wv) in a.iter_mut().zip(wv) {
                        *a = if FMA { v.mul_add(wv, *a) } else { v * wv + *a };
                    }
                }
            }
        }
    }
    *acc_out = acc;
}

/// The 1×1 conv at the end of a half: one output per plane of the planning grid.
#[derive(Debug, Clone)]
struct Head {
    /// `[plane][input channel]`.
    weights: Vec<f32>,
    /// `[plane]`.
    bias: Vec<f32>,
}

impl Head {
    fn from_burn(conv: &Conv2d) -> Self {
        let [cout, _, kh, kw] = conv.weight.dims();
        assert_eq!([kh, kw], [1, 1], "a 1×1 conv");
        Self {
            weights: floats(conv.weight.val()),
            bias: conv
                .bias
                .as_ref()
                .map_or(vec![0.0; cout], |b| floats(b.val())),
        }
    }

    fn planes(&self) -> usize {
        self.bias.len()
    }

    fn write_burn(&self, conv: &mut Conv2d) {
        set_param(&mut conv.weight, self.weights.clone());
        if let Some(bias) = &mut conv.bias {
            set_param(bias, self.bias.clone());
        }
    }

    /// `out[(p * h + y) * w + x] = bias[p] + weights[p] · input(y, x)`.
    fn forward(&self, input: &Map, out: &mut [f32]) {
        let cin = self.weights.len() / self.planes();
        let plane = input.h * input.w;
        for y in 0..input.h {
            for x in 0..input.w {
                let cell = &input.data[input.at(y, x)..][..cin];
                for (p, (weights, bias)) in
                    self.weights.chunks_exact(cin).zip(&self.bias).enumerate()
                {
                    let dot: f32 = cell.iter().zip(weights).map(|(a, b)| a * b).sum();
                    out[p * plane + y * input.w + x] = bias + dot;
                }
            }
        }
    }
}

/// Replaces a parameter's values, keeping its id, shape and device.
fn set_param<const D: usize>(param: &mut burn::module::Param<Tensor<D>>, values: Vec<f32>) {
    *param = param.clone().map(|t| {
        let device = t.device();
        Tensor::from_data(TensorData::new(values, t.dims()), &device)
    });
}

fn write_stack(convs: &[Conv3], stack: &mut ConvStack) {
    for (conv, burn) in convs.iter().zip(&mut stack.convs) {
        conv.write_burn(burn, 0, true);
    }
}

fn floats<const D: usize>(tensor: Tensor<D>) -> Vec<f32> {
    tensor.into_data().try_to_vec::<f32>().expect("f32 weights")
}

fn stack(stack: &ConvStack) -> Vec<Conv3> {
    stack
        .convs
        .iter()
        .map(|c| Conv3::from_burn(c, 0, c.weight.dims()[1], true))
        .collect()
}

/// Per-thread maps, reused across the candidates a thread runs.
struct Scratch {
    /// The candidate's action map, 6 channels.
    action: Map,
    /// The dump half's state input: after-scoop state (one channel per plane) and the
    /// scoop's mean change.
    dump_state: Map,
    /// The dump half's state partial (see [`Half::state_partial`]).
    dump_partial: Map,
    /// Ping-pong maps for conv chains, and the trunk's input.
    ping: [Map; 2],
    joined: Map,
    /// `[planes, h, w]` each.
    scoop_change: Vec<f32>,
    dump_change: Vec<f32>,
    planar: Vec<f32>,
}

impl Scratch {
    /// A dynamics net's scratch.
    fn for_net(net: &FusedNet, h: usize, w: usize) -> Self {
        let first = net.first();
        Self {
            dump_state: net.dump_input(h, w),
            ..Self::new(h, w, first.hidden(), first.planes())
        }
    }

    fn new(h: usize, w: usize, hidden: usize, planes: usize) -> Self {
        Self {
            action: Map::new(h, w, ACTION_CHANNELS),
            dump_state: Map::new(h, w, planes + 1),
            dump_partial: Map::new(h, w, hidden),
            ping: [Map::new(h, w, hidden), Map::new(h, w, hidden)],
            joined: Map::new(h, w, hidden),
            scoop_change: vec![0.0; planes * h * w],
            dump_change: vec![0.0; planes * h * w],
            planar: vec![0.0; ACTION_CHANNELS * h * w],
        }
    }
}

/// Runs `convs` (each with ReLU) from `input`, alternating between `ping`'s two maps.
/// Returns the map holding the result: `None` when `convs` is empty (the input itself).
fn chain(convs: &[Conv3], input: &Map, ping: &mut [Map; 2]) -> Option<usize> {
    let mut last = None;
    for (k, conv) in convs.iter().enumerate() {
        let (a, b) = ping.split_at_mut(1);
        let (src, dst) = match (last, k % 2) {
            (None, _) => (input, &mut a[0]),
            (Some(_), 1) => (&a[0], &mut b[0]),
            (Some(_), _) => (&b[0], &mut a[0]),
        };
        conv.forward(src, None, true, dst);
        last = Some(k % 2);
    }
    last
}

/// One dynamics half ([`DynamicsHalf`]): the trunk's first conv split by input.
#[derive(Debug, Clone)]
pub(crate) struct Half {
    state_branch: Vec<Conv3>,
    action_branch: Vec<Conv3>,
    /// The trunk's first conv on the state features, with the bias, no ReLU.
    join_state: Conv3,
    /// The trunk's first conv on the action features, no bias.
    join_action: Conv3,
    /// The rest of the trunk.
    trunk: Vec<Conv3>,
    head: Head,
    /// The state input carries the position planes ([`DynamicsHalf`]'s `coords`).
    coords: bool,
}

impl Half {
    fn from_burn(half: &DynamicsHalf) -> Self {
        let first = half
            .trunk
            .convs
            .first()
            .expect("a trunk of at least one conv");
        let state_channels = branch_out(&half.state_branch, first, 0);
        let action_channels = branch_out(&half.action_branch, first, 1);
        let trunk = stack(&half.trunk);
        Self {
            state_branch: stack(&half.state_branch),
            action_branch: stack(&half.action_branch),
            join_state: Conv3::from_burn(first, 0, state_channels, true),
            join_action: Conv3::from_burn(first, state_channels, action_channels, false),
            trunk: trunk[1..].to_vec(),
            head: Head::from_burn(&half.head),
            coords: half.coords,
        }
    }

    fn hidden(&self) -> usize {
        self.join_state.stride_out
    }

    /// Writes these weights back into `half`: the inverse of [`Half::from_burn`].
    fn write_burn(&self, half: &mut DynamicsHalf) {
        write_stack(&self.state_branch, &mut half.state_branch);
        write_stack(&self.action_branch, &mut half.action_branch);
        let (first, rest) = half.trunk.convs.split_first_mut().expect("a trunk");
        self.join_state.write_burn(first, 0, true);
        self.join_action
            .write_burn(first, self.join_state.cin, false);
        for (conv, burn) in self.trunk.iter().zip(rest) {
            conv.write_burn(burn, 0, true);
        }
        self.head.write_burn(&mut half.head);
    }

    /// Planes of the planning grid ([`crate::grid::PlanningGrid::planes`]).
    fn planes(&self) -> usize {
        self.head.planes()
    }

    /// The state branch and the state's share of the trunk's first conv (bias included): the
    /// initial accumulators of every candidate's first trunk conv from this state.
    fn state_partial(&self, state: &Map, ping: &mut [Map; 2], out: &mut Map) {
        match chain(&self.state_branch, state, ping) {
            Some(k) => self.join_state.forward(&ping[k], None, false, out),
            None => self.join_state.forward(state, None, false, out),
        }
    }

    /// The predicted change (net units, `[planes, h, w]`) for `action` from a state's partial.
    fn change(
        &self,
        partial: &Map,
        action: &Map,
        ping: &mut [Map; 2],
        joined: &mut Map,
        out: &mut [f32],
    ) {
        match chain(&self.action_branch, action, ping) {
            Some(k) => self
                .join_action
                .forward(&ping[k], Some(partial), true, joined),
            None => self
                .join_action
                .forward(action, Some(partial), true, joined),
        }
        match chain(&self.trunk, joined, ping) {
            Some(k) => self.head.forward(&ping[k], out),
            None => self.head.forward(joined, out),
        }
    }
}

/// Input channels of the trunk's first conv that come from `branch` (part 0: the state's,
/// part 1: the action's).
fn branch_out(branch: &ConvStack, first_trunk: &Conv2d, part: usize) -> usize {
    match branch.convs.last() {
        Some(conv) => conv.weight.dims()[0],
        // An empty branch passes its input through: the trunk's input width tells the split.
        None if part == 1 => ACTION_CHANNELS,
        None => first_trunk.weight.dims()[1] - ACTION_CHANNELS,
    }
}

/// A dynamics net, fused for CPU inference.
#[allow(clippy::large_enum_variant)] // built once per model load
#[derive(Debug, Clone)]
pub(crate) enum FusedNet {
    Single(Half),
    ScoopDump { scoop: Half, dump: Half },
}

/// The prediction for one candidate, in mm on the net's grid, `[planes, h, w]` (negative
/// heights kept; the caller clamps).
pub(crate) struct FusedPrediction {
    pub next: Vec<f32>,
    pub after_scoop: Option<Vec<f32>>,
}

/// What a state contributes to every candidate from it.
struct StateContext {
    /// The state in mm, `[planes, h, w]`.
    mm: Vec<f32>,
    /// The state in net units (÷ [`HEIGHT_SCALE_MM`]).
    scaled: Vec<f32>,
    /// The first half's state partial.
    partial: Map,
}

impl FusedNet {
    pub fn single(net: &SingleNet) -> Self {
        Self::Single(Half::from_burn(&net.half))
    }

    pub fn scoop_dump(net: &ScoopDumpNet) -> Self {
        Self::ScoopDump {
            scoop: Half::from_burn(&net.scoop),
            dump: Half::from_burn(&net.dump),
        }
    }

    /// Writes these weights back into `net` (a single-net for [`FusedNet::Single`], a
    /// scoop & dump-net otherwise).
    pub fn write_single(&self, net: &mut SingleNet) {
        let Self::Single(half) = self else {
            panic!("a single-net's weights")
        };
        half.write_burn(&mut net.half);
    }

    pub fn write_scoop_dump(&self, net: &mut ScoopDumpNet) {
        let Self::ScoopDump { scoop, dump } = self else {
            panic!("a scoop & dump-net's weights")
        };
        scoop.write_burn(&mut net.scoop);
        dump.write_burn(&mut net.dump);
    }

    fn first(&self) -> &Half {
        match self {
            Self::Single(half) | Self::ScoopDump { scoop: half, .. } => half,
        }
    }

    /// The first half's state input map: one channel per plane, and the position planes.
    fn state_input(&self, h: usize, w: usize) -> Map {
        let first = self.first();
        Map::state_input(h, w, first.planes(), first.coords)
    }

    /// The dump half's state input map: the after-scoop state (one channel per plane), the
    /// scoop's mean change, and the position planes (a single-net's is never read).
    fn dump_input(&self, h: usize, w: usize) -> Map {
        let channels = self.first().planes() + 1;
        match self {
            Self::ScoopDump { dump, .. } => Map::state_input(h, w, channels, dump.coords),
            Self::Single(_) => Map::new(h, w, channels),
        }
    }

    fn context(&self, state_mm: &[f32], h: usize, w: usize) -> StateContext {
        let scaled: Vec<f32> = state_mm.iter().map(|v| v / HEIGHT_SCALE_MM).collect();
        let first = self.first();
        let planes = first.planes();
        assert_eq!(state_mm.len(), planes * h * w, "a state of {planes} planes");
        let mut input = self.state_input(h, w);
        input.fill_planar(&scaled, planes);
        let mut ping = [
            Map::new(h, w, first.hidden()),
            Map::new(h, w, first.hidden()),
        ];
        let mut partial = Map::new(h, w, first.hidden());
        first.state_partial(&input, &mut ping, &mut partial);
        StateContext {
            mm: state_mm.to_vec(),
            scaled,
            partial,
        }
    }

    /// One candidate: `planar_action` is its `[6, h, w]` action map.
    fn run(&self, ctx: &StateContext, planar_action: &[f32], s: &mut Scratch) -> FusedPrediction {
        s.action.fill_planar(planar_action, ACTION_CHANNELS);
        let first = self.first();
        let Scratch {
            action,
            dump_state,
            dump_partial,
            ping,
            joined,
            scoop_change,
            dump_change,
            ..
        } = s;
        first.change(&ctx.partial, action, ping, joined, scoop_change);
        let state = &ctx.scaled;
        match self {
            Self::Single(_) => FusedPrediction {
                next: ctx
                    .mm
                    .iter()
                    .zip(scoop_change.iter())
                    .map(|(s, c)| s + c * HEIGHT_SCALE_MM)
                    .collect(),
                after_scoop: None,
            },
            Self::ScoopDump { dump, .. } => {
                let after_scoop = state
                    .iter()
                    .zip(scoop_change.iter())
                    .map(|(s, c)| (s + c) * HEIGHT_SCALE_MM)
                    .collect();
                let mass = scoop_change.iter().sum::<f32>() / scoop_change.len() as f32;
                let (h, w) = (dump_state.h, dump_state.w);
                let planes = scoop_change.len() / (h * w);
                for y in 0..h {
                    for x in 0..w {
                        let at = dump_state.at(y, x);
                        for p in 0..planes {
                            let i = (p * h + y) * w + x;
                            dump_state.data[at + p] = state[i] + scoop_change[i];
                        }
                        dump_state.data[at + planes] = mass;
                    }
                }
                dump.state_partial(dump_state, ping, dump_partial);
                dump.change(dump_partial, action, ping, joined, dump_change);
                let next = (0..planes * h * w)
                    .map(|i| (state[i] + scoop_change[i] + dump_change[i]) * HEIGHT_SCALE_MM)
                    .collect();
                FusedPrediction {
                    next,
                    after_scoop: Some(after_scoop),
                }
            }
        }
    }

    /// Predictions for every `(state, action)` of `samples`, where `states` are `[planes, h,
    /// w]` planar height-maps in mm ([`crate::grid::PlanningGrid::encode`]) and each sample
    /// names its state by index. Action maps are
    /// drawn at `cell_cm`. Candidates run in parallel; the result is in `samples`' order.
    pub fn predict(
        &self,
        states: &[&[f32]],
        h: usize,
        w: usize,
        cell_cm: f64,
        samples: &[(usize, ScoopDump)],
    ) -> Vec<FusedPrediction> {
        let per = ACTION_CHANNELS * h * w;
        self.predict_with(states, h, w, samples.len(), &|k, planar: &mut [f32]| {
            let (state, action) = samples[k];
            ActionMap::write(&action, w, h, cell_cm, &mut planar[..per]);
            state
        })
    }

    /// As [`FusedNet::predict`], from action maps already drawn (`[n, 6, h, w]`), all from
    /// `state`: what the backend comparison times.
    pub fn predict_maps(
        &self,
        state: &[f32],
        h: usize,
        w: usize,
        maps: &[f32],
    ) -> Vec<FusedPrediction> {
        let per = ACTION_CHANNELS * h * w;
        self.predict_with(
            &[state],
            h,
            w,
            maps.len() / per,
            &|k, planar: &mut [f32]| {
                planar.copy_from_slice(&maps[k * per..(k + 1) * per]);
                0
            },
        )
    }

    /// `n` candidates; `draw(k, planar)` writes candidate `k`'s action map and returns its
    /// state's index.
    fn predict_with(
        &self,
        states: &[&[f32]],
        h: usize,
        w: usize,
        n: usize,
        draw: &(dyn Fn(usize, &mut [f32]) -> usize + Sync),
    ) -> Vec<FusedPrediction> {
        let contexts: Vec<StateContext> = states
            .par_iter()
            .map(|state| self.context(state, h, w))
            .collect();
        in_parallel(
            n,
            || Scratch::for_net(self, h, w),
            |k, scratch| {
                let state = draw(k, &mut scratch.planar);
                let planar = std::mem::take(&mut scratch.planar);
                let out = self.run(&contexts[state], &planar, scratch);
                scratch.planar = planar;
                out
            },
        )
    }
}

/// `run(k, scratch)` for every candidate `k` in `0..n`, on rayon, in order. A few candidates
/// per task: enough to spread over the threads, few enough that a task's scratch (made by
/// `scratch`) is reused.
fn in_parallel<S, T: Send>(
    n: usize,
    scratch: impl Fn() -> S + Sync,
    run: impl Fn(usize, &mut S) -> T + Sync,
) -> Vec<T> {
    let per_task = n.div_ceil(4 * rayon::current_num_threads()).clamp(1, 16);
    let tasks: Vec<usize> = (0..n).step_by(per_task).collect();
    tasks
        .par_iter()
        .flat_map_iter(|&from| {
            let mut s = scratch();
            (from..(from + per_task).min(n))
                .map(|k| run(k, &mut s))
                .collect::<Vec<_>>()
        })
        .collect()
}

/// `out(y, x) = mean of input's 4 × 4 block (y, x)` (stride 4, the remainder dropped: burn's
/// `AvgPool2d` with kernel 4, "valid" padding).
fn avg_pool4(input: &Map, out: &mut Map) {
    assert_eq!(
        (out.h, out.w, out.stride),
        (input.h / 4, input.w / 4, input.stride)
    );
    for y in 0..out.h {
        for x in 0..out.w {
            let at = out.at(y, x);
            out.data[at..at + out.stride].fill(0.0);
            for dy in 0..4 {
                for dx in 0..4 {
                    let from = input.at(4 * y + dy, 4 * x + dx);
                    for c in 0..out.stride {
                        out.data[at + c] += input.data[from + c];
                    }
                }
            }
            for v in &mut out.data[at..at + out.stride] {
                *v /= 16.0;
            }
        }
    }
}

/// The value-net, fused for CPU inference: the state and goal branches and their share of
/// the trunk's first conv run once per (state, goal).
#[derive(Debug, Clone)]
pub(crate) struct FusedValue {
    state_branch: Vec<Conv3>,
    goal_branch: Vec<Conv3>,
    action_branch: Vec<Conv3>,
    join_state: Conv3,
    join_goal: Conv3,
    join_action: Conv3,
    trunk: Vec<Conv3>,
    conv_a: Conv3,
    conv_b: Conv3,
    /// The fully connected layer's weights over the flattened `[16, H/16, W/16]` map.
    fc: Vec<f32>,
    fc_bias: f32,
}

impl FusedValue {
    pub fn new(net: &super::value::ValueNet) -> Self {
        let first = net
            .trunk
            .convs
            .first()
            .expect("a trunk of at least one conv");
        let c = |stack: &ConvStack| stack.convs.last().expect("a branch").weight.dims()[0];
        let (cs, cg, ca) = (
            c(&net.state_branch),
            c(&net.goal_branch),
            c(&net.action_branch),
        );
        let trunk = stack(&net.trunk);
        let conv = |conv: &Conv2d| Conv3::from_burn(conv, 0, conv.weight.dims()[1], true);
        Self {
            state_branch: stack(&net.state_branch),
            goal_branch: stack(&net.goal_branch),
            action_branch: stack(&net.action_branch),
            join_state: Conv3::from_burn(first, 0, cs, true),
            join_goal: Conv3::from_burn(first, cs, cg, false),
            join_action: Conv3::from_burn(first, cs + cg, ca, false),
            trunk: trunk[1..].to_vec(),
            conv_a: conv(&net.conv_a),
            conv_b: conv(&net.conv_b),
            fc: floats(net.fc.weight.val()),
            fc_bias: net.fc.bias.as_ref().map_or(0.0, |b| floats(b.val())[0]),
        }
    }

    /// Writes these weights back into `net`: the inverse of [`FusedValue::new`].
    pub fn write_burn(&self, net: &mut super::value::ValueNet) {
        write_stack(&self.state_branch, &mut net.state_branch);
        write_stack(&self.goal_branch, &mut net.goal_branch);
        write_stack(&self.action_branch, &mut net.action_branch);
        let (first, rest) = net.trunk.convs.split_first_mut().expect("a trunk");
        self.join_state.write_burn(first, 0, true);
        self.join_goal.write_burn(first, self.join_state.cin, false);
        self.join_action
            .write_burn(first, self.join_state.cin + self.join_goal.cin, false);
        for (conv, burn) in self.trunk.iter().zip(rest) {
            conv.write_burn(burn, 0, true);
        }
        self.conv_a.write_burn(&mut net.conv_a, 0, true);
        self.conv_b.write_burn(&mut net.conv_b, 0, true);
        set_param(&mut net.fc.weight, self.fc.clone());
        if let Some(bias) = &mut net.fc.bias {
            set_param(bias, vec![self.fc_bias]);
        }
    }

    /// Scores of each `[6, h, w]` action map (drawn by `draw(k, planar)`, `n` of them)
    /// from `state` towards `goal` (`h × w` row-major, mm): the predicted change in L1 error.
    pub fn score(
        &self,
        state_mm: &[f32],
        goal_mm: &[f32],
        h: usize,
        w: usize,
        n: usize,
        draw: &(dyn Fn(usize, &mut [f32]) + Sync),
    ) -> Vec<f32> {
        let hidden = self.join_state.stride_out;
        let branch = |convs: &[Conv3], mm: &[f32]| -> Map {
            let scaled: Vec<f32> = mm.iter().map(|v| v / HEIGHT_SCALE_MM).collect();
            let mut input = Map::new(h, w, 1);
            input.fill_planar(&scaled, 1);
            let mut ping = [Map::new(h, w, hidden), Map::new(h, w, hidden)];
            match chain(convs, &input, &mut ping) {
                Some(k) => ping[k].clone(),
                None => input,
            }
        };
        let (s, g) = (
            branch(&self.state_branch, state_mm),
            branch(&self.goal_branch, goal_mm),
        );
        let mut partial_s = Map::new(h, w, hidden);
        self.join_state.forward(&s, None, false, &mut partial_s);
        let mut partial = Map::new(h, w, hidden);
        self.join_goal
            .forward(&g, Some(&partial_s), false, &mut partial);

        let scratch = || {
            (
                Scratch::new(h, w, hidden, 1),
                Map::new(h, w, self.conv_a.stride_out),
                Map::new(h / 4, w / 4, self.conv_a.stride_out),
                Map::new(h / 4, w / 4, self.conv_b.stride_out),
                Map::new(h / 16, w / 16, self.conv_b.stride_out),
            )
        };
        in_parallel(n, scratch, |k, (s, a, pooled_a, b, pooled_b)| {
            draw(k, &mut s.planar);
            s.action.fill_planar(&s.planar, ACTION_CHANNELS);
            let Scratch {
                action,
                ping,
                joined,
                ..
            } = s;
            match chain(&self.action_branch, action, ping) {
                Some(k) => self
                    .join_action
                    .forward(&ping[k], Some(&partial), true, joined),
                None => self
                    .join_action
                    .forward(action, Some(&partial), true, joined),
            }
            let features = match chain(&self.trunk, joined, ping) {
                Some(k) => &ping[k],
                None => &*joined,
            };
            self.conv_a.forward(features, None, true, a);
            avg_pool4(a, pooled_a);
            self.conv_b.forward(pooled_a, None, true, b);
            avg_pool4(b, pooled_b);
            // Flattened as burn flattens `[16, H/16, W/16]`: channel-major.
            let (ph, pw) = (pooled_b.h, pooled_b.w);
            let mut sum = self.fc_bias;
            for c in 0..16 {
                for y in 0..ph {
                    for x in 0..pw {
                        sum +=
                            self.fc[(c * ph + y) * pw + x] * pooled_b.data[pooled_b.at(y, x) + c];
                    }
                }
            }
            sum
        })
    }
}
