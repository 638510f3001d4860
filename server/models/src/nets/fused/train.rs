//! Training on the fused engine: the forward pass with every activation kept, the backward
//! pass of each layer the three nets use, the paper's losses and Adam (burn's, step for
//! step), over the channels-last maps and the kernels that inference runs on.
//!
//! The backward pass of a 3 × 3 "same" conv `y = relu(conv(x) + b)`, with `g` the gradient
//! of `y` masked where `y` was 0:
//! - **input gradient**: a forward conv of `g` with the weights transposed (input ↔ output
//!   channels) and the taps flipped, on the same register-blocked kernel as inference
//!   ([`Conv3::transpose_into`]); the transposed weights are refreshed after every Adam step;
//! - **weight gradient**: `dW[tap][ci][co] = Σ_pixels x(pixel + tap)[ci] · g(pixel)[co]`, a
//!   kernel of its own ([`weight_grad`]) that keeps a block of input channels × 16 output
//!   channels of accumulators in registers and streams the pixels through them; its output
//!   is already in the packed layout the forward kernel and Adam use;
//! - **bias**: `Σ_pixels g`.
//!
//! A batch is split into units (one sample, or one group of samples from one state when the
//! within-state term applies); units run in parallel, each into its own gradient buffers,
//! which are then summed in unit order: the same seed and data give the same weights whatever
//! the thread count. Activations live in per-thread scratch made once, so a step allocates
//! nothing once the first step has sized it.

use std::sync::Mutex;

use rayon::prelude::*;

use super::{Conv3, HEIGHT_SCALE_MM};
use super::{FusedNet, FusedValue, Half, Head, LANES, Map};
use crate::ACTION_CHANNELS;
use crate::nets::dynamics::Norm;

/// Every trainable vector of a net, in one fixed order (gradients and Adam's moments are
/// laid out in it).
pub(crate) trait Params {
    fn visit(&self, f: &mut dyn FnMut(&[f32]));
    fn visit_mut(&mut self, f: &mut dyn FnMut(&mut [f32]));

    /// Number of values (padding lanes included: they stay 0).
    fn len(&self) -> usize {
        let mut n = 0;
        self.visit(&mut |p| n += p.len());
        n
    }

    fn zero(&mut self) {
        self.visit_mut(&mut |p| p.fill(0.0));
    }

    /// Adds every value, in order, to `out`.
    fn add_to(&self, out: &mut [f32]) {
        let mut at = 0;
        self.visit(&mut |p| {
            for (o, v) in out[at..at + p.len()].iter_mut().zip(p) {
                *o += v;
            }
            at += p.len();
        });
    }
}

impl Params for Conv3 {
    fn visit(&self, f: &mut dyn FnMut(&[f32])) {
        f(&self.weights);
        f(&self.bias);
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&mut [f32])) {
        f(&mut self.weights);
        f(&mut self.bias);
    }
}

impl Params for Head {
    fn visit(&self, f: &mut dyn FnMut(&[f32])) {
        f(&self.weights);
        f(&self.bias);
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&mut [f32])) {
        f(&mut self.weights);
        f(&mut self.bias);
    }
}

impl Params for Half {
    fn visit(&self, f: &mut dyn FnMut(&[f32])) {
        let convs = self.state_branch.iter().chain(&self.action_branch);
        for conv in convs
            .chain([&self.join_state, &self.join_action])
            .chain(&self.trunk)
        {
            conv.visit(f);
        }
        self.head.visit(f);
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&mut [f32])) {
        let convs = self.state_branch.iter_mut().chain(&mut self.action_branch);
        let joins = [&mut self.join_state, &mut self.join_action];
        for conv in convs.chain(joins).chain(&mut self.trunk) {
            conv.visit_mut(f);
        }
        self.head.visit_mut(f);
    }
}

impl Params for FusedNet {
    fn visit(&self, f: &mut dyn FnMut(&[f32])) {
        match self {
            Self::Single(half) => half.visit(f),
            Self::ScoopDump { scoop, dump } => {
                scoop.visit(f);
                dump.visit(f);
            }
        }
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&mut [f32])) {
        match self {
            Self::Single(half) => half.visit_mut(f),
            Self::ScoopDump { scoop, dump } => {
                scoop.visit_mut(f);
                dump.visit_mut(f);
            }
        }
    }
}

impl Params for FusedValue {
    fn visit(&self, f: &mut dyn FnMut(&[f32])) {
        let branches = self.state_branch.iter().chain(&self.goal_branch);
        let joins = [&self.join_state, &self.join_goal, &self.join_action];
        let convs = branches.chain(&self.action_branch).chain(joins);
        for conv in convs.chain(&self.trunk).chain([&self.conv_a, &self.conv_b]) {
            conv.visit(f);
        }
        f(&self.fc);
        f(std::slice::from_ref(&self.fc_bias));
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&mut [f32])) {
        let branches = self.state_branch.iter_mut().chain(&mut self.goal_branch);
        let joins = [
            &mut self.join_state,
            &mut self.join_goal,
            &mut self.join_action,
        ];
        let convs = branches.chain(&mut self.action_branch).chain(joins);
        let tail = [&mut self.conv_a, &mut self.conv_b];
        for conv in convs.chain(&mut self.trunk).chain(tail) {
            conv.visit_mut(f);
        }
        f(&mut self.fc);
        f(std::slice::from_mut(&mut self.fc_bias));
    }
}

/// A zeroed copy of `net`: the shape of its gradients.
fn zeroed<N: Params + Clone>(net: &N) -> N {
    let mut z = net.clone();
    z.zero();
    z
}

/// `flat` (laid out as [`Params`] visits `net`) shaped as `net`: the gradients as a net.
#[cfg(test)]
fn shaped_like<N: Params + Clone>(net: &N, flat: &[f32]) -> N {
    let mut out = net.clone();
    let mut at = 0;
    out.visit_mut(&mut |p| {
        p.copy_from_slice(&flat[at..at + p.len()]);
        at += p.len();
    });
    out
}

/// Adam as burn's `AdamConfig::new()` runs it (β₁ 0.9, β₂ 0.999, ε 1e-5, no weight decay):
/// the same update, in the same order of operations.
#[derive(Debug, Clone)]
pub(crate) struct Adam {
    moment_1: Vec<f32>,
    moment_2: Vec<f32>,
    time: i32,
}

impl Adam {
    const BETA_1: f32 = 0.9;
    const BETA_2: f32 = 0.999;
    const EPSILON: f32 = 1e-5;

    fn new(len: usize) -> Self {
        Self {
            moment_1: vec![0.0; len],
            moment_2: vec![0.0; len],
            time: 0,
        }
    }

    /// `params -= lr · m̂ / (√v̂ + ε)` for gradients `grads` (laid out as [`Params`] visits).
    fn step(&mut self, params: &mut dyn Params, grads: &[f32], lr: f32) {
        self.time += 1;
        let (b1, b2) = (Self::BETA_1, Self::BETA_2);
        let correction_2 = (1.0 - b2.powi(self.time)).sqrt();
        let factor = correction_2 / (1.0 - b1.powi(self.time));
        let epsilon = Self::EPSILON * correction_2;
        let mut at = 0;
        let (m, v) = (&mut self.moment_1, &mut self.moment_2);
        params.visit_mut(&mut |p| {
            let range = at..at + p.len();
            let it = p.iter_mut().zip(&grads[range.clone()]);
            for ((p, g), (m, v)) in it.zip(m[range.clone()].iter_mut().zip(&mut v[range])) {
                *m = *m * b1 + g * (1.0 - b1);
                *v = *v * b2 + g * g * (1.0 - b2);
                *p -= (*m * factor) / (v.sqrt() + epsilon) * lr;
            }
            at += p.len();
        });
    }
}

// ---------------------------------------------------------------------------------------
// Kernels.

impl Conv3 {
    /// The conv that maps an output gradient to the input gradient: input and output channels
    /// swapped, taps flipped, no bias. Writes into `out` (made by [`Conv3::transposed`]).
    fn transpose_into(&self, out: &mut Conv3) {
        let cin_t = self.stride_out;
        assert_eq!(
            (out.cin, out.stride_out),
            (cin_t, self.cin.div_ceil(LANES) * LANES)
        );
        out.weights.fill(0.0);
        for co in 0..self.stride_out {
            let (block, lane) = (co / LANES, co % LANES);
            for tap in 0..9 {
                for ci in 0..self.cin {
                    let w = self.weights[((block * 9 + tap) * self.cin + ci) * LANES + lane];
                    let (tb, tl) = (ci / LANES, ci % LANES);
                    out.weights[((tb * 9 + (8 - tap)) * cin_t + co) * LANES + tl] = w;
                }
            }
        }
    }

    fn transposed(&self) -> Conv3 {
        let stride_out = self.cin.div_ceil(LANES) * LANES;
        let mut out = Conv3 {
            cin: self.stride_out,
            stride_out,
            weights: vec![0.0; stride_out * 9 * self.stride_out],
            bias: vec![0.0; stride_out],
        };
        self.transpose_into(&mut out);
        out
    }
}

/// Input channels per register block of the weight-gradient kernel: with AVX-512, 8 × one
/// zmm accumulator; with AVX2, 4 × two ymm ones (8 + 2 for the gradient + 1 broadcast).
const WGRAD_CI_AVX512: usize = 8;
const WGRAD_CI_AVX2: usize = 4;

/// `grad.weights[block][tap][ci][lane] += Σ_(y,x) input(y + ky − 1, x + kx − 1)[ci] ·
/// dpre(y, x)[block · 16 + lane]` for `conv`'s input channels, and `grad.bias += Σ dpre`
/// when `with_bias`. `dpre` is the gradient of the conv's output before its ReLU.
fn weight_grad(conv: &Conv3, input: &Map, dpre: &Map, grad: &mut Conv3, with_bias: bool) {
    assert!(input.stride >= conv.cin, "input has the conv's channels");
    assert_eq!((dpre.h, dpre.w), (input.h, input.w));
    assert_eq!(dpre.stride, conv.stride_out);
    assert_eq!(grad.weights.len(), conv.weights.len());
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has the features `weight_grad_avx512` is compiled for.
            unsafe { weight_grad_avx512(conv.cin, input, dpre, &mut grad.weights) };
        } else if std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: as above.
            unsafe { weight_grad_avx2(conv.cin, input, dpre, &mut grad.weights) };
        } else {
            weight_grad_with::<WGRAD_CI_AVX2, false>(conv.cin, input, dpre, &mut grad.weights);
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    weight_grad_with::<WGRAD_CI_AVX2, true>(conv.cin, input, dpre, &mut grad.weights);
    if with_bias {
        bias_grad(dpre, &mut grad.bias);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
fn weight_grad_avx512(cin: usize, input: &Map, dpre: &Map, grad: &mut [f32]) {
    weight_grad_with::<WGRAD_CI_AVX512, true>(cin, input, dpre, grad)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn weight_grad_avx2(cin: usize, input: &Map, dpre: &Map, grad: &mut [f32]) {
    weight_grad_with::<WGRAD_CI_AVX2, true>(cin, input, dpre, grad)
}

/// Pixels per band of the weight-gradient kernel: every tile of a band runs before the next
/// band, so the band's input rows and output gradients stay in the core's L2 cache (at the
/// paper's size a whole map of either is 420 kB; streaming them from L3 once per tile made a
/// paper-size training step 1.4× slower).
const WGRAD_BAND_PIXELS: usize = 512;

#[inline(always)]
fn weight_grad_with<const CI: usize, const FMA: bool>(
    cin: usize,
    input: &Map,
    dpre: &Map,
    grad: &mut [f32],
) {
    let blocks = dpre.stride / LANES;
    let band = (WGRAD_BAND_PIXELS / dpre.w.max(1)).max(1);
    let mut y0 = 0;
    while y0 < dpre.h {
        let rows = y0..(y0 + band).min(dpre.h);
        for block in 0..blocks {
            for tap in 0..9 {
                let (ky, kx) = (tap / 3, tap % 3);
                let mut ci = 0;
                while ci < cin {
                    let n = if cin - ci >= CI { CI } else { 1 };
                    let at = ((block * 9 + tap) * cin + ci) * LANES;
                    let tile = Tile {
                        rows: rows.clone(),
                        ky,
                        kx,
                        ci,
                        block,
                    };
                    if n == CI {
                        wgrad_tile::<CI, FMA>(input, dpre, &tile, &mut grad[at..]);
                    } else {
                        wgrad_tile::<1, FMA>(input, dpre, &tile, &mut grad[at..]);
                    }
                    ci += n;
                }
            }
        }
        y0 = rows.end;
    }
}

/// What one call of [`wgrad_tile`] sums: output rows `rows`, tap `(ky, kx)`, input channels
/// from `ci`, output channels of block `block`.
struct Tile {
    rows: std::ops::Range<usize>,
    ky: usize,
    kx: usize,
    ci: usize,
    block: usize,
}

/// `C` input channels × 16 output channels, one tap, summed over the pixels of `tile.rows`
/// into `grad[c * LANES + lane]`.
#[inline(always)]
fn wgrad_tile<const C: usize, const FMA: bool>(
    input: &Map,
    dpre: &Map,
    tile: &Tile,
    grad: &mut [f32],
) {
    let (w, s) = (dpre.w, input.stride);
    let row = (w + 2) * s;
    let first = tile.ky * row + tile.kx * s + tile.ci;
    let last_y = tile.rows.end - 1;
    // The last pixel reads padded cell (last_y + ky, w − 1 + kx): inside the map.
    assert!(tile.rows.end <= dpre.h && w > 0);
    assert!(first + last_y * row + (w - 1) * s + C <= input.data.len());
    assert!(dpre.at(last_y, w - 1) + (tile.block + 1) * LANES <= dpre.data.len());
    assert!(grad.len() >= C * LANES);
    let mut acc = [[0.0f32; LANES]; C];
    for (c, a) in acc.iter_mut().enumerate() {
        a.copy_from_slice(&grad[c * LANES..(c + 1) * LANES]);
    }
    let (ip, dp) = (input.data.as_ptr(), dpre.data.as_ptr());
    for y in tile.rows.clone() {
        let in_row = first + y * row;
        let d_row = dpre.at(y, 0) + tile.block * LANES;
        for x in 0..w {
            // SAFETY: `d_row + x * stride + LANES` and `in_row + x * s + C` are within the
            // bounds asserted above.
            let dv: [f32; LANES] = unsafe { *dp.add(d_row + x * dpre.stride).cast() };
            for (c, a) in acc.iter_mut().enumerate() {
                let v = unsafe { *ip.add(in_row + x * s + c) };
                for (a, d) in a.iter_mut().zip(dv) {
                    *a = if FMA { v.mul_add(d, *a) } else { v * d + *a };
                }
            }
        }
    }
    for (c, a) in acc.iter().enumerate() {
        grad[c * LANES..(c + 1) * LANES].copy_from_slice(a);
    }
}

/// `bias[c] += Σ_pixels dpre[c]`.
fn bias_grad(dpre: &Map, bias: &mut [f32]) {
    for y in 0..dpre.h {
        for x in 0..dpre.w {
            let at = dpre.at(y, x);
            for (b, d) in bias.iter_mut().zip(&dpre.data[at..at + dpre.stride]) {
                *b += d;
            }
        }
    }
}

/// `grad = 0` where `act` (the ReLU's output) is 0: the gradient before the ReLU.
fn relu_mask(grad: &mut Map, act: &Map) {
    assert_eq!(grad.data.len(), act.data.len());
    for (g, a) in grad.data.iter_mut().zip(&act.data) {
        if *a <= 0.0 {
            *g = 0.0;
        }
    }
}

impl Head {
    /// The 1 × 1 head's backward pass: `dout` is `[planes, h, w]`; adds its weight and bias
    /// gradients to `grad` and writes the input's gradient to `dinput`.
    fn backward(&self, input: &Map, dout: &[f32], grad: &mut Head, dinput: &mut Map) {
        let planes = self.planes();
        let cin = self.weights.len() / planes;
        let plane = input.h * input.w;
        assert_eq!(dout.len(), planes * plane);
        assert_eq!(dinput.stride, input.stride);
        for y in 0..input.h {
            for x in 0..input.w {
                let at = input.at(y, x);
                let cell = &input.data[at..at + cin];
                let d_cell = &mut dinput.data[at..at + input.stride];
                d_cell.fill(0.0);
                for p in 0..planes {
                    let d = dout[p * plane + y * input.w + x];
                    grad.bias[p] += d;
                    let (w, gw) = (
                        &self.weights[p * cin..(p + 1) * cin],
                        &mut grad.weights[p * cin..(p + 1) * cin],
                    );
                    for ((g, v), (dc, wv)) in gw.iter_mut().zip(cell).zip(d_cell.iter_mut().zip(w))
                    {
                        *g += d * v;
                        *dc += d * wv;
                    }
                }
            }
        }
    }
}

/// The gradient of [`super::avg_pool4`]: each pooled cell's gradient spread as 1/16 over its
/// 4 × 4 block; cells the pooling dropped get 0.
fn avg_pool4_backward(dpooled: &Map, dinput: &mut Map) {
    assert_eq!(dpooled.stride, dinput.stride);
    dinput.data.fill(0.0);
    for y in 0..dpooled.h {
        for x in 0..dpooled.w {
            let from = dpooled.at(y, x);
            for dy in 0..4 {
                for dx in 0..4 {
                    let at = dinput.at(4 * y + dy, 4 * x + dx);
                    for c in 0..dinput.stride {
                        dinput.data[at + c] = dpooled.data[from + c] / 16.0;
                    }
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------
// Forward with activations, backward, for a chain of convs and a dynamics half.

/// Runs `convs` (each with ReLU) from `input`, keeping every output in `acts`.
fn chain_keep(convs: &[Conv3], input: &Map, acts: &mut [Map]) {
    for (k, conv) in convs.iter().enumerate() {
        let (done, rest) = acts.split_at_mut(k);
        let src = if k == 0 { input } else { &done[k - 1] };
        conv.forward(src, None, true, &mut rest[0]);
    }
}

/// The output of a chain kept by [`chain_keep`]: its last map, or its input when empty.
fn last<'a>(acts: &'a [Map], input: &'a Map) -> &'a Map {
    acts.last().unwrap_or(input)
}

/// Backward through a chain of ReLU convs from the gradient of its output (in `d`), adding
/// the weight gradients to `grads`. With `input_grad`, `d` ends holding the gradient of
/// the chain's input; else the first conv's input gradient is not computed (data has none).
/// `other` is the second map of the ping-pong.
#[allow(clippy::too_many_arguments)]
fn chain_backward(
    convs: &[Conv3],
    transposed: &[Conv3],
    input: &Map,
    acts: &[Map],
    grads: &mut [Conv3],
    d: &mut Map,
    other: &mut Map,
    input_grad: bool,
) {
    for k in (0..convs.len()).rev() {
        relu_mask(d, &acts[k]);
        let src = if k == 0 { input } else { &acts[k - 1] };
        weight_grad(&convs[k], src, d, &mut grads[k], true);
        if k > 0 || input_grad {
            transposed[k].forward(d, None, false, other);
            std::mem::swap(d, other);
        }
    }
}

/// One half's activations for one sample.
#[derive(Debug, Clone)]
struct HalfActs {
    state_acts: Vec<Map>,
    action_acts: Vec<Map>,
    /// The trunk's first conv on the state features (bias included, no ReLU).
    partial: Map,
    joined: Map,
    trunk_acts: Vec<Map>,
    /// `[planes, h, w]`, net units.
    change: Vec<f32>,
}

impl HalfActs {
    fn new(half: &Half, h: usize, w: usize) -> Self {
        let maps = |convs: &[Conv3]| -> Vec<Map> {
            convs.iter().map(|c| Map::new(h, w, c.stride_out)).collect()
        };
        Self {
            state_acts: maps(&half.state_branch),
            action_acts: maps(&half.action_branch),
            partial: Map::new(h, w, half.hidden()),
            joined: Map::new(h, w, half.hidden()),
            trunk_acts: maps(&half.trunk),
            change: vec![0.0; half.planes() * h * w],
        }
    }
}

impl Half {
    fn forward_keep(&self, state: &Map, action: &Map, a: &mut HalfActs) {
        chain_keep(&self.state_branch, state, &mut a.state_acts);
        chain_keep(&self.action_branch, action, &mut a.action_acts);
        let sf = last(&a.state_acts, state);
        let af = last(&a.action_acts, action);
        self.join_state.forward(sf, None, false, &mut a.partial);
        self.join_action
            .forward(af, Some(&a.partial), true, &mut a.joined);
        chain_keep(&self.trunk, &a.joined, &mut a.trunk_acts);
        self.head
            .forward(last(&a.trunk_acts, &a.joined), &mut a.change);
    }

    /// Backward from `dchange` (`[planes, h, w]`), adding every gradient to `grads`. The
    /// half's inputs (the state and the action map) get none: they are data, or (the dump
    /// half's state) detached.
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        transposed: &Half,
        state: &Map,
        action: &Map,
        a: &HalfActs,
        dchange: &[f32],
        grads: &mut Half,
        g: &mut [Map; 3],
    ) {
        let [d, other, branch] = g;
        let feat = last(&a.trunk_acts, &a.joined);
        self.head.backward(feat, dchange, &mut grads.head, d);
        chain_backward(
            &self.trunk,
            &transposed.trunk,
            &a.joined,
            &a.trunk_acts,
            &mut grads.trunk,
            d,
            other,
            true,
        );
        // `d` holds the gradient of the joined map; before its ReLU:
        relu_mask(d, &a.joined);
        let sf = last(&a.state_acts, state);
        let af = last(&a.action_acts, action);
        weight_grad(&self.join_state, sf, d, &mut grads.join_state, true);
        weight_grad(&self.join_action, af, d, &mut grads.join_action, false);
        for (branch_convs, t_join, t_branch, input, acts, grads) in [
            (
                &self.action_branch,
                &transposed.join_action,
                &transposed.action_branch,
                action,
                &a.action_acts,
                &mut grads.action_branch,
            ),
            (
                &self.state_branch,
                &transposed.join_state,
                &transposed.state_branch,
                state,
                &a.state_acts,
                &mut grads.state_branch,
            ),
        ] {
            if branch_convs.is_empty() {
                continue;
            }
            t_join.forward(d, None, false, branch);
            chain_backward(
                branch_convs,
                t_branch,
                input,
                acts,
                grads,
                branch,
                other,
                false,
            );
        }
    }

    /// The transposed convs this half's backward pass runs (the head's slot unused).
    fn transposed(&self) -> Half {
        let t = |convs: &[Conv3]| convs.iter().map(Conv3::transposed).collect();
        Half {
            state_branch: t(&self.state_branch),
            action_branch: t(&self.action_branch),
            join_state: self.join_state.transposed(),
            join_action: self.join_action.transposed(),
            trunk: t(&self.trunk),
            head: self.head.clone(),
            coords: self.coords,
        }
    }

    fn transpose_into(&self, out: &mut Half) {
        let pairs = self
            .state_branch
            .iter()
            .zip(&mut out.state_branch)
            .chain(self.action_branch.iter().zip(&mut out.action_branch))
            .chain(self.trunk.iter().zip(&mut out.trunk));
        for (conv, t) in pairs {
            conv.transpose_into(t);
        }
        self.join_state.transpose_into(&mut out.join_state);
        self.join_action.transpose_into(&mut out.join_action);
    }
}

// ---------------------------------------------------------------------------------------
// Losses.

/// How a dynamics batch is scored: the per-cell norm, the within-state terms over groups of
/// `group` consecutive samples (the residuals', [`crate::nets::contrast_loss`], and the
/// planner's score's, [`crate::nets::score_loss`], where the batch has goals), and the error
/// in each map's total ([`crate::nets::volume_loss`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct DynamicsLoss {
    pub norm: Norm,
    pub group: usize,
    pub contrast_weight: f32,
    pub score_weight: f32,
    pub volume_weight: f32,
}

impl DynamicsLoss {
    /// The group a batch of `batch` is split into: 1 unless a within-state term applies.
    fn unit(&self, batch: usize) -> usize {
        let within = self.contrast_weight > 0.0 || self.score_weight > 0.0;
        if within && self.group > 1 && batch.is_multiple_of(self.group) {
            self.group
        } else {
            1
        }
    }
}

/// For one output of one unit (`residuals[s]` the residual map of sample `s`, net units):
/// writes `d[s] = ∂loss/∂residual` (for a loss that is a mean over `n` values) and returns
/// the unit's share of the loss times `n`.
fn residual_grads(
    residuals: &[&[f32]],
    d: &mut [&mut [f32]],
    loss: DynamicsLoss,
    contrast: bool,
    mean: &mut [f32],
    n: f32,
) -> f64 {
    let mut sum = 0.0f64;
    for (r, d) in residuals.iter().zip(d.iter_mut()) {
        for (d, &r) in d.iter_mut().zip(r.iter()) {
            match loss.norm {
                Norm::L2 => {
                    sum += f64::from(r * r);
                    *d = 2.0 * r / n;
                }
                Norm::L1 => {
                    sum += f64::from(r.abs());
                    *d = if r > 0.0 {
                        1.0 / n
                    } else if r < 0.0 {
                        -1.0 / n
                    } else {
                        0.0
                    };
                }
            }
        }
    }
    if loss.volume_weight > 0.0 {
        // Per sample: w × (its mean residual)², a mean over samples (`n / cells` of them).
        let w = loss.volume_weight;
        for (r, d) in residuals.iter().zip(d.iter_mut()) {
            let cells = r.len() as f32;
            let m = r.iter().map(|&r| f64::from(r)).sum::<f64>() as f32 / cells;
            sum += f64::from(w * cells * m * m);
            let dm = 2.0 * w * m / n;
            for d in d.iter_mut() {
                *d += dm;
            }
        }
    }
    if contrast && loss.contrast_weight > 0.0 {
        let g = residuals.len() as f32;
        mean.fill(0.0);
        for r in residuals {
            for (m, r) in mean.iter_mut().zip(r.iter()) {
                *m += r;
            }
        }
        for m in mean.iter_mut() {
            *m /= g;
        }
        let w = loss.contrast_weight;
        let mut within = 0.0f64;
        for (r, d) in residuals.iter().zip(d.iter_mut()) {
            for ((d, r), m) in d.iter_mut().zip(r.iter()).zip(mean.iter()) {
                let c = r - m;
                within += f64::from(c * c);
                *d += w * 2.0 * c / n;
            }
        }
        sum += f64::from(w) * within;
    }
    sum
}

/// The score term ([`crate::nets::score_loss`]) for the next-state output of the unit of
/// samples from `from` (`residuals[k]` sample `from + k`'s residual, net units): adds its
/// gradient to `d` (for a loss that is a mean over `n` values) and returns the unit's share
/// of the loss times `n`.
fn score_grads(
    batch: &DynamicsBatch,
    from: usize,
    residuals: &[&[f32]],
    d: &mut [&mut [f32]],
    weight: f32,
    n: f32,
) -> f64 {
    let per = batch.per();
    let samples = residuals.len();
    // Each sample's score error (predicted less true), its region's area, and whether its
    // predicted map spills (loses volume against the state before).
    let mut error = vec![0.0f32; samples];
    let mut area = vec![0.0f32; samples];
    let mut spills = vec![false; samples];
    for (k, r) in residuals.iter().enumerate() {
        let s = from + k;
        let range = s * per..(s + 1) * per;
        let (state, after) = (&batch.state[range.clone()], &batch.after[range.clone()]);
        let (goal, region) = (&batch.goal[range.clone()], &batch.region[range]);
        let (mut predicted, mut truth, mut drop, mut shift, mut cells) =
            (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for i in 0..per {
            let offset = (after[i] - goal[i]) / HEIGHT_SCALE_MM;
            let m = f64::from(region[i]);
            predicted += m * f64::from((r[i] + offset).abs());
            truth += m * f64::from(offset.abs());
            drop += f64::from((state[i] - after[i]) / HEIGHT_SCALE_MM);
            shift += f64::from(r[i]);
            cells += m;
        }
        let cells = cells.max(1e-6);
        let spill_predicted = (drop - shift).max(0.0);
        let spill_true = drop.max(0.0);
        error[k] = ((predicted + spill_predicted - truth - spill_true) / cells) as f32;
        area[k] = cells as f32;
        spills[k] = drop - shift > 0.0;
    }
    let mean = error.iter().sum::<f32>() / samples as f32;
    let mut sum = 0.0f64;
    for (k, (r, d)) in residuals.iter().zip(d.iter_mut()).enumerate() {
        let s = from + k;
        let range = s * per..(s + 1) * per;
        let (after, goal, region) = (
            &batch.after[range.clone()],
            &batch.goal[range.clone()],
            &batch.region[range],
        );
        let c = error[k] - mean;
        sum += f64::from(weight * per as f32 * c * c);
        // ∂(w · per · Σ c²) / n ∂r_i = w · per · 2c / n · ∂error / ∂r_i.
        let scale = weight * per as f32 * 2.0 * c / n / area[k];
        let spill = if spills[k] { 1.0 } else { 0.0 };
        for i in 0..per {
            let at = r[i] + (after[i] - goal[i]) / HEIGHT_SCALE_MM;
            let sign = if at > 0.0 {
                1.0
            } else if at < 0.0 {
                -1.0
            } else {
                0.0
            };
            d[i] += scale * (region[i] * sign - spill);
        }
    }
    sum
}

// ---------------------------------------------------------------------------------------
// The dynamics trainer.

/// A batch of transitions on a net's planning grid, planar: `state`, `after_scoop` and
/// `after` are `[n, planes, h, w]` in mm, `actions` `[n, 6, h, w]`; `goal` (mm) and `region`
/// (1 inside, 0 outside) the goal of each sample, `[n, planes, h, w]`, or empty when the
/// batch has none.
#[derive(Debug, Clone, Default)]
pub(crate) struct DynamicsBatch {
    pub n: usize,
    pub h: usize,
    pub w: usize,
    pub planes: usize,
    pub state: Vec<f32>,
    pub actions: Vec<f32>,
    pub after_scoop: Vec<f32>,
    pub after: Vec<f32>,
    pub goal: Vec<f32>,
    pub region: Vec<f32>,
}

impl DynamicsBatch {
    fn per(&self) -> usize {
        self.planes * self.h * self.w
    }
}

/// One sample's maps and activations.
#[derive(Debug, Clone)]
struct DynSample {
    state: Map,
    action: Map,
    first: HalfActs,
    /// The dump half's input (after-scoop state and the scoop's mean change) and activations.
    dump_state: Map,
    second: Option<HalfActs>,
    /// The residual of each output (`[after_scoop, next]` for the scoop & dump-net,
    /// `[next]` for the single-net), and its gradient.
    residual: [Vec<f32>; 2],
    dresidual: [Vec<f32>; 2],
}

/// A thread's maps: a unit's samples and the backward pass's three gradient maps.
struct DynScratch {
    key: (usize, usize, usize),
    samples: Vec<DynSample>,
    g: [Map; 3],
    mean: Vec<f32>,
}

impl DynScratch {
    fn new(net: &FusedNet, h: usize, w: usize, unit: usize) -> Self {
        let first = net.first();
        let planes = first.planes();
        let per = planes * h * w;
        let sample = DynSample {
            state: net.state_input(h, w),
            action: Map::new(h, w, ACTION_CHANNELS),
            first: HalfActs::new(first, h, w),
            dump_state: net.dump_input(h, w),
            second: match net {
                FusedNet::Single(_) => None,
                FusedNet::ScoopDump { dump, .. } => Some(HalfActs::new(dump, h, w)),
            },
            residual: [vec![0.0; per], vec![0.0; per]],
            dresidual: [vec![0.0; per], vec![0.0; per]],
        };
        let hidden = first.hidden();
        Self {
            key: (h, w, unit),
            samples: vec![sample; unit],
            g: [
                Map::new(h, w, hidden),
                Map::new(h, w, hidden),
                Map::new(h, w, hidden),
            ],
            mean: vec![0.0; per],
        }
    }
}

/// Per-thread scratch, made on a thread's first unit and kept.
struct ThreadScratch<S>(Vec<Mutex<Option<S>>>);

impl<S> ThreadScratch<S> {
    fn new() -> Self {
        Self(
            (0..rayon::current_num_threads().max(1))
                .map(|_| Mutex::new(None))
                .collect(),
        )
    }

    /// Runs `f` on this thread's scratch, made (or remade) by `make` unless `fits`.
    fn with<T>(
        &self,
        fits: impl Fn(&S) -> bool,
        make: impl FnOnce() -> S,
        f: impl FnOnce(&mut S) -> T,
    ) -> T {
        let k = rayon::current_thread_index().unwrap_or(0) % self.0.len();
        let mut slot = self.0[k].lock().unwrap_or_else(|e| e.into_inner());
        if !slot.as_ref().is_some_and(&fits) {
            *slot = Some(make());
        }
        f(slot.as_mut().expect("made above"))
    }
}

impl FusedNet {
    /// Forward for sample `s` of `batch` into `x`, residuals included.
    fn forward_sample(&self, batch: &DynamicsBatch, s: usize, x: &mut DynSample) {
        let per = batch.per();
        let plane = batch.h * batch.w;
        let state_mm = &batch.state[s * per..(s + 1) * per];
        let scaled = |v: &f32| v / HEIGHT_SCALE_MM;
        for y in 0..batch.h {
            for xx in 0..batch.w {
                let at = x.state.at(y, xx);
                for p in 0..batch.planes {
                    x.state.data[at + p] = scaled(&state_mm[p * plane + y * batch.w + xx]);
                }
            }
        }
        let action = &batch.actions[s * ACTION_CHANNELS * plane..][..ACTION_CHANNELS * plane];
        x.action.fill_planar(action, ACTION_CHANNELS);
        let first = self.first();
        first.forward_keep(&x.state, &x.action, &mut x.first);
        let after = &batch.after[s * per..(s + 1) * per];
        match self {
            Self::Single(_) => {
                for (((r, s), c), t) in x.residual[0]
                    .iter_mut()
                    .zip(state_mm)
                    .zip(&x.first.change)
                    .zip(after)
                {
                    *r = (s + c * HEIGHT_SCALE_MM - t) / HEIGHT_SCALE_MM;
                }
            }
            Self::ScoopDump { dump, .. } => {
                let sc = &x.first.change;
                let after_scoop = &batch.after_scoop[s * per..(s + 1) * per];
                let mass = sc.iter().sum::<f32>() / sc.len() as f32;
                for y in 0..batch.h {
                    for xx in 0..batch.w {
                        let at = x.dump_state.at(y, xx);
                        for p in 0..batch.planes {
                            let i = p * plane + y * batch.w + xx;
                            x.dump_state.data[at + p] = scaled(&state_mm[i]) + sc[i];
                        }
                        x.dump_state.data[at + batch.planes] = mass;
                    }
                }
                let second = x.second.as_mut().expect("a dump half's activations");
                dump.forward_keep(&x.dump_state, &x.action, second);
                let [r_scoop, r_next] = &mut x.residual;
                for i in 0..per {
                    let state = scaled(&state_mm[i]);
                    let scooped = (state + sc[i]) * HEIGHT_SCALE_MM;
                    r_scoop[i] = (scooped - after_scoop[i]) / HEIGHT_SCALE_MM;
                    let next = (state + sc[i] + second.change[i]) * HEIGHT_SCALE_MM;
                    r_next[i] = (next - after[i]) / HEIGHT_SCALE_MM;
                }
            }
        }
    }

    fn outputs(&self) -> usize {
        match self {
            Self::Single(_) => 1,
            Self::ScoopDump { .. } => 2,
        }
    }
}

/// A dynamics net (single or scoop & dump) training on the fused engine.
pub(crate) struct FusedDynamicsTrainer {
    net: FusedNet,
    transposed: FusedNet,
    adam: Adam,
    /// One gradient buffer per unit of the last batch, and their sum.
    unit_grads: Vec<FusedNet>,
    grads: Vec<f32>,
    scratch: ThreadScratch<DynScratch>,
}

impl FusedDynamicsTrainer {
    pub fn new(net: FusedNet) -> Self {
        let transposed = match &net {
            FusedNet::Single(half) => FusedNet::Single(half.transposed()),
            FusedNet::ScoopDump { scoop, dump } => FusedNet::ScoopDump {
                scoop: scoop.transposed(),
                dump: dump.transposed(),
            },
        };
        let len = net.len();
        Self {
            net,
            transposed,
            adam: Adam::new(len),
            unit_grads: Vec::new(),
            grads: vec![0.0; len],
            scratch: ThreadScratch::new(),
        }
    }

    pub fn net(&self) -> &FusedNet {
        &self.net
    }

    /// The loss of `batch` and its gradient (in [`Params`] order, in `self.grads`).
    fn loss_and_grads(&mut self, batch: &DynamicsBatch, loss: DynamicsLoss) -> f32 {
        let unit = loss.unit(batch.n);
        let units = batch.n / unit;
        while self.unit_grads.len() < units {
            self.unit_grads.push(zeroed(&self.net));
        }
        let n = (batch.n * batch.per()) as f32;
        let (net, transposed, scratch) = (&self.net, &self.transposed, &self.scratch);
        let key = (batch.h, batch.w, unit);
        let sums: Vec<f64> = self.unit_grads[..units]
            .par_iter_mut()
            .enumerate()
            .map(|(u, grads)| {
                grads.zero();
                scratch.with(
                    |s| s.key == key,
                    || DynScratch::new(net, batch.h, batch.w, unit),
                    |s| net.unit_step(transposed, batch, u * unit, loss, n, s, Some(grads)),
                )
            })
            .collect();
        self.grads.fill(0.0);
        for grads in &self.unit_grads[..units] {
            grads.add_to(&mut self.grads);
        }
        (sums.iter().sum::<f64>() / f64::from(n)) as f32
    }

    /// One Adam step on `batch`; returns the loss before it.
    pub fn step(&mut self, batch: &DynamicsBatch, loss: DynamicsLoss, lr: f32) -> f32 {
        let value = self.loss_and_grads(batch, loss);
        self.adam.step(&mut self.net, &self.grads, lr);
        match (&self.net, &mut self.transposed) {
            (FusedNet::Single(half), FusedNet::Single(t)) => half.transpose_into(t),
            (
                FusedNet::ScoopDump { scoop, dump },
                FusedNet::ScoopDump {
                    scoop: ts,
                    dump: td,
                },
            ) => {
                scoop.transpose_into(ts);
                dump.transpose_into(td);
            }
            _ => unreachable!("the transposed net mirrors the net"),
        }
        value
    }

    /// The loss and the gradient of every parameter (shaped as the net), without a step.
    #[cfg(test)]
    pub fn gradients(&mut self, batch: &DynamicsBatch, loss: DynamicsLoss) -> (f32, FusedNet) {
        let value = self.loss_and_grads(batch, loss);
        (value, shaped_like(&self.net, &self.grads))
    }

    /// The loss of `batch` without gradients.
    pub fn loss(&self, batch: &DynamicsBatch, loss: DynamicsLoss) -> f32 {
        let unit = loss.unit(batch.n);
        let n = (batch.n * batch.per()) as f32;
        let key = (batch.h, batch.w, unit);
        let sums: Vec<f64> = (0..batch.n / unit)
            .into_par_iter()
            .map(|u| {
                self.scratch.with(
                    |s| s.key == key,
                    || DynScratch::new(&self.net, batch.h, batch.w, unit),
                    |s| {
                        self.net
                            .unit_step(&self.transposed, batch, u * unit, loss, n, s, None)
                    },
                )
            })
            .collect();
        (sums.iter().sum::<f64>() / f64::from(n)) as f32
    }
}

impl FusedNet {
    /// Forward (and, with `grads`, backward) for the unit of samples from `from`; returns
    /// the unit's loss × `n`.
    #[allow(clippy::too_many_arguments)]
    fn unit_step(
        &self,
        transposed: &FusedNet,
        batch: &DynamicsBatch,
        from: usize,
        loss: DynamicsLoss,
        n: f32,
        s: &mut DynScratch,
        grads: Option<&mut FusedNet>,
    ) -> f64 {
        let DynScratch {
            samples, g, mean, ..
        } = s;
        for (k, x) in samples.iter_mut().enumerate() {
            self.forward_sample(batch, from + k, x);
        }
        let contrast = samples.len() > 1;
        let mut sum = 0.0;
        for o in 0..self.outputs() {
            // Each sample's residual (read) and its gradient (written): two fields apart.
            let (rs, mut ds): (Vec<&[f32]>, Vec<&mut [f32]>) = samples
                .iter_mut()
                .map(|x| (&x.residual[o][..], &mut x.dresidual[o][..]))
                .unzip();
            sum += residual_grads(&rs, &mut ds, loss, contrast, mean, n);
            let next = o + 1 == self.outputs();
            if next && contrast && loss.score_weight > 0.0 && !batch.goal.is_empty() {
                sum += score_grads(batch, from, &rs, &mut ds, loss.score_weight, n);
            }
        }
        let Some(grads) = grads else {
            return sum;
        };
        for x in samples.iter() {
            match (self, transposed, &mut *grads) {
                (FusedNet::Single(half), FusedNet::Single(t), FusedNet::Single(gr)) => {
                    half.backward(t, &x.state, &x.action, &x.first, &x.dresidual[0], gr, g);
                }
                (
                    FusedNet::ScoopDump { scoop, dump },
                    FusedNet::ScoopDump {
                        scoop: ts,
                        dump: td,
                    },
                    FusedNet::ScoopDump {
                        scoop: gs,
                        dump: gd,
                    },
                ) => {
                    // The after-scoop loss trains the scoop half; the next-state loss reaches
                    // only the dump half (its input is detached).
                    scoop.backward(ts, &x.state, &x.action, &x.first, &x.dresidual[0], gs, g);
                    let second = x.second.as_ref().expect("a dump half's activations");
                    dump.backward(td, &x.dump_state, &x.action, second, &x.dresidual[1], gd, g);
                }
                _ => unreachable!("the gradients mirror the net"),
            }
        }
        sum
    }
}

// ---------------------------------------------------------------------------------------
// The value-net trainer.

/// A batch of value-net examples on its (pooled) grid: `state` and `goal` `[n, h, w]` mm,
/// `actions` `[n, 6, h, w]`, `change` `[n]` (the change in mean absolute error, mm).
#[derive(Debug, Clone, Default)]
pub(crate) struct ValueBatch {
    pub n: usize,
    pub h: usize,
    pub w: usize,
    pub state: Vec<f32>,
    pub goal: Vec<f32>,
    pub actions: Vec<f32>,
    pub change: Vec<f32>,
}

/// One value-net sample's maps and activations, and the backward pass's maps.
#[derive(Debug, Clone)]
struct ValueScratch {
    key: (usize, usize),
    state: Map,
    goal: Map,
    action: Map,
    state_acts: Vec<Map>,
    goal_acts: Vec<Map>,
    action_acts: Vec<Map>,
    partial_s: Map,
    partial_sg: Map,
    joined: Map,
    trunk_acts: Vec<Map>,
    a: Map,
    pooled_a: Map,
    b: Map,
    pooled_b: Map,
    g: [Map; 3],
    d_a: Map,
    d_pooled_a: Map,
    d_b: Map,
    d_pooled_b: Map,
}

impl ValueScratch {
    fn new(net: &FusedValue, h: usize, w: usize) -> Self {
        let maps = |convs: &[Conv3]| -> Vec<Map> {
            convs.iter().map(|c| Map::new(h, w, c.stride_out)).collect()
        };
        let hidden = net.join_state.stride_out;
        let (sa, sb) = (net.conv_a.stride_out, net.conv_b.stride_out);
        Self {
            key: (h, w),
            state: Map::new(h, w, 1),
            goal: Map::new(h, w, 1),
            action: Map::new(h, w, ACTION_CHANNELS),
            state_acts: maps(&net.state_branch),
            goal_acts: maps(&net.goal_branch),
            action_acts: maps(&net.action_branch),
            partial_s: Map::new(h, w, hidden),
            partial_sg: Map::new(h, w, hidden),
            joined: Map::new(h, w, hidden),
            trunk_acts: maps(&net.trunk),
            a: Map::new(h, w, sa),
            pooled_a: Map::new(h / 4, w / 4, sa),
            b: Map::new(h / 4, w / 4, sb),
            pooled_b: Map::new(h / 16, w / 16, sb),
            g: [
                Map::new(h, w, hidden),
                Map::new(h, w, hidden),
                Map::new(h, w, hidden),
            ],
            d_a: Map::new(h, w, sa),
            d_pooled_a: Map::new(h / 4, w / 4, sa),
            d_b: Map::new(h / 4, w / 4, sb),
            d_pooled_b: Map::new(h / 16, w / 16, sb),
        }
    }
}

impl FusedValue {
    /// Forward for sample `k` of `batch`, keeping every activation; returns the score.
    fn forward_keep(&self, batch: &ValueBatch, k: usize, x: &mut ValueScratch) -> f32 {
        let plane = batch.h * batch.w;
        let scaled: fn(&f32) -> f32 = |v| v / HEIGHT_SCALE_MM;
        for (map, from) in [(&mut x.state, &batch.state), (&mut x.goal, &batch.goal)] {
            let heights = &from[k * plane..(k + 1) * plane];
            for y in 0..batch.h {
                for xx in 0..batch.w {
                    let at = map.at(y, xx);
                    map.data[at] = scaled(&heights[y * batch.w + xx]);
                }
            }
        }
        let action = &batch.actions[k * ACTION_CHANNELS * plane..][..ACTION_CHANNELS * plane];
        x.action.fill_planar(action, ACTION_CHANNELS);
        chain_keep(&self.state_branch, &x.state, &mut x.state_acts);
        chain_keep(&self.goal_branch, &x.goal, &mut x.goal_acts);
        chain_keep(&self.action_branch, &x.action, &mut x.action_acts);
        let sf = last(&x.state_acts, &x.state);
        let gf = last(&x.goal_acts, &x.goal);
        let af = last(&x.action_acts, &x.action);
        self.join_state.forward(sf, None, false, &mut x.partial_s);
        self.join_goal
            .forward(gf, Some(&x.partial_s), false, &mut x.partial_sg);
        self.join_action
            .forward(af, Some(&x.partial_sg), true, &mut x.joined);
        chain_keep(&self.trunk, &x.joined, &mut x.trunk_acts);
        let feat = last(&x.trunk_acts, &x.joined);
        self.conv_a.forward(feat, None, true, &mut x.a);
        super::avg_pool4(&x.a, &mut x.pooled_a);
        self.conv_b.forward(&x.pooled_a, None, true, &mut x.b);
        super::avg_pool4(&x.b, &mut x.pooled_b);
        let pb = &x.pooled_b;
        let mut sum = self.fc_bias;
        for c in 0..pb.stride {
            for y in 0..pb.h {
                for xx in 0..pb.w {
                    sum += self.fc[(c * pb.h + y) * pb.w + xx] * pb.data[pb.at(y, xx) + c];
                }
            }
        }
        sum
    }

    /// Backward from `dout` (∂loss/∂score) through the activations of [`Self::forward_keep`].
    fn backward(&self, transposed: &FusedValue, x: &mut ValueScratch, dout: f32, grads: &mut Self) {
        let pb = &x.pooled_b;
        grads.fc_bias += dout;
        for c in 0..pb.stride {
            for y in 0..pb.h {
                for xx in 0..pb.w {
                    let k = (c * pb.h + y) * pb.w + xx;
                    grads.fc[k] += dout * pb.data[pb.at(y, xx) + c];
                    let at = x.d_pooled_b.at(y, xx) + c;
                    x.d_pooled_b.data[at] = dout * self.fc[k];
                }
            }
        }
        avg_pool4_backward(&x.d_pooled_b, &mut x.d_b);
        relu_mask(&mut x.d_b, &x.b);
        weight_grad(&self.conv_b, &x.pooled_a, &x.d_b, &mut grads.conv_b, true);
        transposed
            .conv_b
            .forward(&x.d_b, None, false, &mut x.d_pooled_a);
        avg_pool4_backward(&x.d_pooled_a, &mut x.d_a);
        relu_mask(&mut x.d_a, &x.a);
        let feat = last(&x.trunk_acts, &x.joined);
        weight_grad(&self.conv_a, feat, &x.d_a, &mut grads.conv_a, true);
        let [d, other, branch] = &mut x.g;
        transposed.conv_a.forward(&x.d_a, None, false, d);
        chain_backward(
            &self.trunk,
            &transposed.trunk,
            &x.joined,
            &x.trunk_acts,
            &mut grads.trunk,
            d,
            other,
            true,
        );
        relu_mask(d, &x.joined);
        let sf = last(&x.state_acts, &x.state);
        let gf = last(&x.goal_acts, &x.goal);
        let af = last(&x.action_acts, &x.action);
        weight_grad(&self.join_state, sf, d, &mut grads.join_state, true);
        weight_grad(&self.join_goal, gf, d, &mut grads.join_goal, false);
        weight_grad(&self.join_action, af, d, &mut grads.join_action, false);
        for (convs, t_join, t_branch, input, acts, grads) in [
            (
                &self.action_branch,
                &transposed.join_action,
                &transposed.action_branch,
                &x.action,
                &x.action_acts,
                &mut grads.action_branch,
            ),
            (
                &self.state_branch,
                &transposed.join_state,
                &transposed.state_branch,
                &x.state,
                &x.state_acts,
                &mut grads.state_branch,
            ),
            (
                &self.goal_branch,
                &transposed.join_goal,
                &transposed.goal_branch,
                &x.goal,
                &x.goal_acts,
                &mut grads.goal_branch,
            ),
        ] {
            if convs.is_empty() {
                continue;
            }
            t_join.forward(d, None, false, branch);
            chain_backward(convs, t_branch, input, acts, grads, branch, other, false);
        }
    }

    fn transposed(&self) -> Self {
        let t = |convs: &[Conv3]| convs.iter().map(Conv3::transposed).collect();
        Self {
            state_branch: t(&self.state_branch),
            goal_branch: t(&self.goal_branch),
            action_branch: t(&self.action_branch),
            join_state: self.join_state.transposed(),
            join_goal: self.join_goal.transposed(),
            join_action: self.join_action.transposed(),
            trunk: t(&self.trunk),
            conv_a: self.conv_a.transposed(),
            conv_b: self.conv_b.transposed(),
            fc: Vec::new(),
            fc_bias: 0.0,
        }
    }

    fn transpose_into(&self, out: &mut Self) {
        let pairs = self
            .state_branch
            .iter()
            .zip(&mut out.state_branch)
            .chain(self.goal_branch.iter().zip(&mut out.goal_branch))
            .chain(self.action_branch.iter().zip(&mut out.action_branch))
            .chain(self.trunk.iter().zip(&mut out.trunk));
        for (conv, t) in pairs {
            conv.transpose_into(t);
        }
        self.join_state.transpose_into(&mut out.join_state);
        self.join_goal.transpose_into(&mut out.join_goal);
        self.join_action.transpose_into(&mut out.join_action);
        self.conv_a.transpose_into(&mut out.conv_a);
        self.conv_b.transpose_into(&mut out.conv_b);
    }
}

/// The value-net training on the fused engine (L2 on the change in error, paper §5.2).
pub(crate) struct FusedValueTrainer {
    net: FusedValue,
    transposed: FusedValue,
    adam: Adam,
    unit_grads: Vec<FusedValue>,
    grads: Vec<f32>,
    scratch: ThreadScratch<ValueScratch>,
}

impl FusedValueTrainer {
    pub fn new(net: FusedValue) -> Self {
        let len = net.len();
        Self {
            transposed: net.transposed(),
            net,
            adam: Adam::new(len),
            unit_grads: Vec::new(),
            grads: vec![0.0; len],
            scratch: ThreadScratch::new(),
        }
    }

    pub fn net(&self) -> &FusedValue {
        &self.net
    }

    fn loss_and_grads(&mut self, batch: &ValueBatch) -> f32 {
        while self.unit_grads.len() < batch.n {
            self.unit_grads.push(zeroed(&self.net));
        }
        let n = batch.n as f32;
        let (net, transposed, scratch) = (&self.net, &self.transposed, &self.scratch);
        let key = (batch.h, batch.w);
        let sums: Vec<f64> = self.unit_grads[..batch.n]
            .par_iter_mut()
            .enumerate()
            .map(|(k, grads)| {
                grads.zero();
                scratch.with(
                    |s| s.key == key,
                    || ValueScratch::new(net, batch.h, batch.w),
                    |s| {
                        let r = net.forward_keep(batch, k, s) - batch.change[k];
                        net.backward(transposed, s, 2.0 * r / n, grads);
                        f64::from(r * r)
                    },
                )
            })
            .collect();
        self.grads.fill(0.0);
        for grads in &self.unit_grads[..batch.n] {
            grads.add_to(&mut self.grads);
        }
        (sums.iter().sum::<f64>() / f64::from(n)) as f32
    }

    /// One Adam step on `batch`; returns the loss before it.
    pub fn step(&mut self, batch: &ValueBatch, lr: f32) -> f32 {
        let value = self.loss_and_grads(batch);
        self.adam.step(&mut self.net, &self.grads, lr);
        self.net.transpose_into(&mut self.transposed);
        value
    }

    /// The loss and every parameter's gradient, without a step.
    #[cfg(test)]
    pub fn gradients(&mut self, batch: &ValueBatch) -> (f32, FusedValue) {
        let value = self.loss_and_grads(batch);
        (value, shaped_like(&self.net, &self.grads))
    }

    /// The loss of `batch` without gradients.
    pub fn loss(&self, batch: &ValueBatch) -> f32 {
        let key = (batch.h, batch.w);
        let sums: Vec<f64> = (0..batch.n)
            .into_par_iter()
            .map(|k| {
                self.scratch.with(
                    |s| s.key == key,
                    || ValueScratch::new(&self.net, batch.h, batch.w),
                    |s| {
                        let r = self.net.forward_keep(batch, k, s) - batch.change[k];
                        f64::from(r * r)
                    },
                )
            })
            .collect();
        (sums.iter().sum::<f64>() / batch.n as f64) as f32
    }
}

#[cfg(test)]
mod tests {
    use burn::prelude::Device;
    use scoopnet_world::SimRng;

    use super::*;
    use crate::nets::{NetConfig, ScoopDumpNet, SingleNet, ValueNetConfig};

    fn tiny() -> NetConfig {
        NetConfig {
            channels: 3,
            branch_depth: 1,
            trunk_depth: 2,
            pool: 1,
            subcells: false,
            coords: false,
        }
    }

    fn uniform(n: usize, rng: &mut SimRng, scale: f32) -> Vec<f32> {
        (0..n).map(|_| rng.uniform() as f32 * scale).collect()
    }

    /// The value at `index` (in [`Params`] order) of `net`, moved by `delta`.
    fn nudge(net: &mut impl Params, index: usize, delta: f32) {
        let mut at = 0;
        net.visit_mut(&mut |p| {
            if (at..at + p.len()).contains(&index) {
                p[index - at] += delta;
            }
            at += p.len();
        });
    }

    fn flat(net: &impl Params) -> Vec<f32> {
        let mut out = Vec::new();
        net.visit(&mut |p| out.extend_from_slice(p));
        out
    }

    /// Central differences of the loss against the analytic gradient, on the 24 parameters
    /// from `from` with the largest gradients of a tiny net (f32, step 2e-4): within 2 %
    /// (+ 3e-4 for the float noise of the difference) each.
    fn check(grads: &[f32], from: usize, mut loss_at: impl FnMut(usize, f32) -> f32, what: &str) {
        let mut order: Vec<usize> = (from..grads.len()).collect();
        order.sort_by(|&a, &b| grads[b].abs().total_cmp(&grads[a].abs()));
        let eps = 2e-4;
        for &i in order.iter().take(24) {
            let numeric = (loss_at(i, eps) - loss_at(i, -eps)) / (2.0 * eps);
            let g = grads[i];
            assert!(
                (numeric - g).abs() <= 0.02 * g.abs() + 3e-4,
                "{what}: parameter {i}: analytic {g}, finite difference {numeric}"
            );
        }
    }

    #[test]
    fn dynamics_gradients_match_finite_differences() {
        let device = Device::flex();
        let (h, w) = (7, 9);
        let mut rng = SimRng::seed_from_u64(3);
        let (single, scoop_dump) = crate::nets::seeded(&device, 3, || {
            (
                SingleNet::new(&tiny(), &device),
                ScoopDumpNet::new(&tiny(), &device),
            )
        });
        let batch = DynamicsBatch {
            n: 3,
            h,
            w,
            planes: 1,
            state: uniform(3 * h * w, &mut rng, 40.0),
            actions: uniform(3 * 6 * h * w, &mut rng, 1.0),
            after_scoop: uniform(3 * h * w, &mut rng, 40.0),
            after: uniform(3 * h * w, &mut rng, 40.0),
            goal: uniform(3 * h * w, &mut rng, 40.0),
            region: (0..3 * h * w)
                .map(|_| if rng.uniform() < 0.6 { 1.0 } else { 0.0 })
                .collect(),
        };
        for (net, norm) in [
            (FusedNet::single(&single), Norm::L2),
            (FusedNet::scoop_dump(&scoop_dump), Norm::L2),
            (FusedNet::single(&single), Norm::L1),
        ] {
            let loss = DynamicsLoss {
                norm,
                group: 3,
                contrast_weight: 0.5,
                score_weight: 2.0,
                volume_weight: 0.7,
            };
            let mut trainer = FusedDynamicsTrainer::new(net.clone());
            let (_, grads) = trainer.gradients(&batch, loss);
            let grads = flat(&grads);
            // The scoop half's parameters also move the dump half's input, which its
            // gradient ignores by design (the stop-gradient): the loss is no check on them
            // (the burn comparison is). The dump half's and the single-net's are.
            let from = match &net {
                FusedNet::Single(_) => 0,
                FusedNet::ScoopDump { scoop, .. } => scoop.len(),
            };
            check(
                &grads,
                from,
                |i, delta| {
                    let mut moved = net.clone();
                    nudge(&mut moved, i, delta);
                    FusedDynamicsTrainer::new(moved).loss(&batch, loss)
                },
                &format!("{norm:?}"),
            );
        }
    }

    #[test]
    fn value_gradients_match_finite_differences() {
        let device = Device::flex();
        let (h, w) = (16, 20);
        let mut rng = SimRng::seed_from_u64(5);
        let config = ValueNetConfig::new(tiny()).with_height(h).with_width(w);
        let net = FusedValue::new(&crate::nets::seeded(&device, 5, || config.init(&device)));
        let batch = ValueBatch {
            n: 3,
            h,
            w,
            state: uniform(3 * h * w, &mut rng, 40.0),
            goal: uniform(3 * h * w, &mut rng, 40.0),
            actions: uniform(3 * 6 * h * w, &mut rng, 1.0),
            change: uniform(3, &mut rng, 2.0),
        };
        let mut trainer = FusedValueTrainer::new(net.clone());
        let (_, grads) = trainer.gradients(&batch);
        check(
            &flat(&grads),
            0,
            |i, delta| {
                let mut moved = net.clone();
                nudge(&mut moved, i, delta);
                FusedValueTrainer::new(moved).loss(&batch)
            },
            "value",
        );
    }

    /// Every instantiation of the kernels that some instruction set runs (AVX-512: 8 pixels,
    /// 8 input channels per weight-gradient block; AVX2: 4, 6 or 8 pixels, 4 channels; plain
    /// loops without FMA) computes the same thing, whatever this machine's own path is.
    #[test]
    fn every_kernel_instantiation_computes_the_same() {
        let mut rng = SimRng::seed_from_u64(8);
        let (h, w, cin, cout) = (5, 13, 19, 20);
        let mut input = Map::new(h, w, 32);
        let mut dpre = Map::new(h, w, 32);
        for y in 0..h {
            for x in 0..w {
                let (a, b) = (input.at(y, x), dpre.at(y, x));
                for c in 0..cin {
                    input.data[a + c] = rng.uniform() as f32 - 0.5;
                }
                for c in 0..cout {
                    dpre.data[b + c] = rng.uniform() as f32 - 0.5;
                }
            }
        }
        let conv = Conv3 {
            cin,
            stride_out: 32,
            weights: uniform(32 * 9 * cin, &mut rng, 1.0),
            bias: uniform(32, &mut rng, 1.0),
        };
        let close = |a: &[f32], b: &[f32], what: &str| {
            let worst = a
                .iter()
                .zip(b)
                .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(worst < 1e-4, "{what}: differs by {worst}");
        };
        let mut reference = vec![0.0; conv.weights.len()];
        weight_grad_with::<4, false>(cin, &input, &dpre, &mut reference);
        for (name, run) in [
            (
                "CI 8, FMA",
                weight_grad_with::<8, true> as fn(usize, &Map, &Map, &mut [f32]),
            ),
            ("CI 4, FMA", weight_grad_with::<4, true>),
            ("CI 1", weight_grad_with::<1, false>),
        ] {
            let mut grad = vec![0.0; conv.weights.len()];
            run(cin, &input, &dpre, &mut grad);
            close(&grad, &reference, name);
        }
        let mut reference = Map::new(h, w, 32);
        conv.forward_with::<8, false>(&input, None, true, &mut reference);
        for (p, fma) in [(8, true), (6, true), (4, true), (1, false)] {
            let mut out = Map::new(h, w, 32);
            match (p, fma) {
                (8, _) => conv.forward_with::<8, true>(&input, None, true, &mut out),
                (6, _) => conv.forward_with::<6, true>(&input, None, true, &mut out),
                (4, _) => conv.forward_with::<4, true>(&input, None, true, &mut out),
                _ => conv.forward_with::<1, false>(&input, None, true, &mut out),
            }
            close(&out.data, &reference.data, &format!("forward, {p} pixels"));
        }
    }

    /// Adam as burn runs it: one step from zero moments moves every parameter with a
    /// gradient by the learning rate against the gradient's sign (ε aside).
    #[test]
    fn the_first_adam_step_moves_each_parameter_by_the_learning_rate() {
        let mut conv = Conv3 {
            cin: 1,
            stride_out: LANES,
            weights: vec![0.5; 9 * LANES],
            bias: vec![0.0; LANES],
        };
        let mut grads = vec![0.0; conv.len()];
        grads[0] = 3.0;
        grads[1] = -0.25;
        let mut adam = Adam::new(conv.len());
        adam.step(&mut conv, &grads, 0.01);
        assert!((conv.weights[0] - 0.49).abs() < 1e-6, "{}", conv.weights[0]);
        assert!((conv.weights[1] - 0.51).abs() < 1e-6, "{}", conv.weights[1]);
        assert_eq!(conv.weights[2], 0.5, "no gradient, no move");
    }
}
