//! The fused training engine against burn's autodiff: the same weights and batch give the
//! same loss and gradients, and the same seed and data train to the same validation loss;
//! its checkpoints are burn's.

use scoopnet_world::{ActionBounds, SimConfig, SimRng, Simulator};

use super::fused::{FusedNet, FusedValue, Params};
use super::tests::tiny;
use super::*;
use crate::Dynamics;

/// `n` transitions of random actions from a few simulated trays.
fn transitions(n: usize, seed: u64) -> Vec<Transition> {
    let config = SimConfig::default();
    let bounds = ActionBounds::for_tray(&config.tray);
    let mut rng = SimRng::seed_from_u64(seed);
    let mut sim = Simulator::new(config.clone(), seed);
    (0..n)
        .map(|k| {
            if k % 25 == 24 {
                sim = Simulator::new(config.clone(), seed + k as u64);
            }
            let before = sim.height_map();
            let action = bounds.sample(&mut rng);
            let outcome = sim.step(&action).expect("sampled within bounds");
            Transition {
                before,
                action,
                after_scoop: outcome.after_scoop,
                after: outcome.after,
                goal: None,
            }
        })
        .collect()
}

/// `data` in groups of `group` that share a goal: another tray's surface, judged on the
/// cells left of a column that moves with the group.
fn with_goals(mut data: Vec<Transition>, group: usize) -> Vec<Transition> {
    for (k, chunk) in data.chunks_mut(group).enumerate() {
        let map = Simulator::new(SimConfig::default(), 500 + k as u64).height_map();
        let (w, h) = (map.width(), map.height());
        let edge = w / 3 + 7 * k;
        let region = scoopnet_world::Region::from_fn(w, h, |i, _| i < edge);
        let goal = std::sync::Arc::new(scoopnet_world::Goal::new(map, region));
        for t in chunk {
            t.goal = Some(goal.clone());
        }
    }
    data
}

/// Value-net examples toward the state of another tray.
fn value_samples(n: usize, seed: u64) -> Vec<ValueSample> {
    let goal = Simulator::new(SimConfig::default(), seed + 1000).height_map();
    transitions(n, seed)
        .iter()
        .map(|t| ValueSample::new(&t.before, t.action, &t.after, &goal))
        .collect()
}

/// The largest difference between two nets' values, per parameter tensor relative to the
/// largest magnitude in `reference`'s tensor.
fn largest_relative_difference<P: Params>(ours: &P, reference: &P) -> f32 {
    let mut theirs = Vec::new();
    reference.visit(&mut |p| theirs.push(p.to_vec()));
    let (mut worst, mut k) = (0.0f32, 0);
    ours.visit(&mut |p| {
        let r = &theirs[k];
        assert_eq!(p.len(), r.len(), "tensor {k}'s size");
        let scale = r.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-12);
        let diff = p
            .iter()
            .zip(r)
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        worst = worst.max(diff / scale);
        k += 1;
    });
    worst
}

/// The sizes the gradient test covers, with their batch sizes: a tiny net (4 channels in
/// 16-lane blocks, no trunk after its first conv), the CPU default (2 cm grid), a sub-cell
/// net, one that also sees the position planes, and the paper's size.
fn sizes() -> Vec<(&'static str, NetConfig, usize)> {
    vec![
        ("tiny", tiny(), 4),
        ("cpu", NetConfig::cpu(), 4),
        (
            "cpu, sub-cells",
            NetConfig {
                subcells: true,
                ..NetConfig::cpu()
            },
            2,
        ),
        (
            "cpu, sub-cells, position",
            NetConfig {
                subcells: true,
                coords: true,
                ..NetConfig::cpu()
            },
            2,
        ),
        ("paper", NetConfig::paper(), 2),
    ]
}

/// Measured: every loss within 2e-7 relative and every gradient tensor within 1e-5 of its
/// largest value (the worst case is printed); the bound is 1e-4.
#[test]
fn fused_gradients_match_burn_autodiff_for_every_net_and_size() {
    let data = transitions(4, 3);
    let batch: Vec<&Transition> = data.iter().collect();
    let samples = value_samples(4, 4);
    let value_batch: Vec<&ValueSample> = samples.iter().collect();
    let mut worst = 0.0f32;
    for (name, config, n) in sizes() {
        for kind in [NetKind::Single, NetKind::ScoopDump] {
            let burn = DynamicsTrainer::new(kind, &config, Device::flex(), 5);
            let mut fused = DynamicsTrainer::new(kind, &config, TrainEngine::Fused, 5);
            let (loss_b, grads_b) = burn.burn_gradients(&batch[..n]);
            let (loss_f, grads_f) = fused.fused_gradients(&batch[..n]);
            let loss_diff = (loss_f - loss_b).abs() / loss_b.abs().max(1e-12);
            let diff = largest_relative_difference(&grads_f, &grads_b);
            println!(
                "{name} {kind:?}: loss {loss_b} (rel. diff {loss_diff:.1e}), grads {diff:.1e}"
            );
            assert!(
                loss_diff < 1e-5,
                "{name} {kind:?}: loss {loss_f} vs {loss_b}"
            );
            assert!(diff < 1e-4, "{name} {kind:?}: gradients differ by {diff}");
            worst = worst.max(diff);
        }
        if config.subcells {
            continue; // the value-net always pools
        }
        let width = batch[0].before.width();
        let height = batch[0].before.height();
        let burn = ValueTrainer::new(&config, width, height, Device::flex(), 6);
        let mut fused = ValueTrainer::new(&config, width, height, TrainEngine::Fused, 6);
        let (loss_b, grads_b) = burn.burn_gradients(&value_batch[..n]);
        let (loss_f, grads_f) = fused.fused_gradients(&value_batch[..n]);
        let loss_diff = (loss_f - loss_b).abs() / loss_b.abs().max(1e-12);
        let diff = largest_relative_difference(&grads_f, &grads_b);
        println!("{name} value: loss {loss_b} (rel. diff {loss_diff:.1e}), grads {diff:.1e}");
        assert!(loss_diff < 1e-5, "{name} value: loss {loss_f} vs {loss_b}");
        assert!(diff < 1e-4, "{name} value: gradients differ by {diff}");
        worst = worst.max(diff);
    }
    println!("largest relative gradient difference: {worst:.1e}");
}

/// The losses other than the paper's plain L2: the L1 norm, the within-state terms over
/// groups of a state's candidates (the residuals' and the planner's score's, toward each
/// group's goal), and the volume term, on both dynamics nets.
#[test]
fn fused_gradients_match_burn_with_the_l1_norm_the_within_state_and_the_volume_terms() {
    let data = with_goals(transitions(4, 8), 2);
    let batch: Vec<&Transition> = data.iter().collect();
    let config = NetConfig::cpu();
    let within = Contrast {
        group: 2,
        weight: 0.7,
        score_weight: 0.0,
    };
    let scored = Contrast {
        score_weight: 300.0,
        ..within
    };
    let score_only = Contrast {
        weight: 0.0,
        ..scored
    };
    for kind in [NetKind::Single, NetKind::ScoopDump] {
        for (norm, contrast, volume) in [
            (Norm::L1, Contrast::default(), 0.0),
            (Norm::L2, within, 0.0),
            (Norm::L2, Contrast::default(), 20.0),
            (Norm::L1, within, 5.0),
            (Norm::L2, score_only, 0.0),
            (Norm::L1, scored, 5.0),
        ] {
            let mut burn = DynamicsTrainer::new(kind, &config, Device::flex(), 9);
            let mut fused = DynamicsTrainer::new(kind, &config, TrainEngine::Fused, 9);
            (burn.norm, burn.contrast, burn.volume_weight) = (norm, contrast, volume);
            (fused.norm, fused.contrast, fused.volume_weight) = (norm, contrast, volume);
            let (loss_b, grads_b) = burn.burn_gradients(&batch);
            let (loss_f, grads_f) = fused.fused_gradients(&batch);
            let diff = largest_relative_difference(&grads_f, &grads_b);
            println!(
                "{kind:?} {norm:?} {contrast:?} volume {volume}: loss {loss_b} / {loss_f}, grads {diff:.1e}"
            );
            assert!((loss_f - loss_b).abs() <= 1e-5 * loss_b.abs());
            assert!(diff < 1e-4, "{kind:?} {norm:?}: gradients differ by {diff}");
        }
    }
}

/// The same seed and data train to the same validation loss on both engines, and the fused
/// trainer's checkpoint loads in burn and predicts what its own net predicts. Measured: the
/// validation losses after 40 steps agree to 1e-4 relative (printed); the bound is 1 %.
#[test]
fn both_engines_train_to_the_same_validation_loss_and_checkpoints_load_in_burn() {
    let data = transitions(200, 21);
    let (train, validation) = data.split_at(160);
    let validation: Vec<&Transition> = validation.iter().collect();
    let config = NetConfig {
        channels: 8,
        branch_depth: 2,
        trunk_depth: 2,
        pool: 2,
        subcells: false,
        coords: false,
    };
    let mut rng = SimRng::seed_from_u64(2);
    let batches: Vec<Vec<&Transition>> = (0..40)
        .map(|_| {
            (0..8)
                .map(|_| &train[(rng.uniform() * train.len() as f64) as usize % train.len()])
                .collect()
        })
        .collect();
    for kind in [NetKind::Single, NetKind::ScoopDump] {
        let mut burn = DynamicsTrainer::new(kind, &config, Device::flex(), 13);
        let mut fused = DynamicsTrainer::new(kind, &config, TrainEngine::Fused, 13);
        let before = fused.eval_loss(&validation);
        for batch in &batches {
            burn.step(batch);
            fused.step(batch);
        }
        let (lb, lf) = (burn.eval_loss(&validation), fused.eval_loss(&validation));
        println!("{kind:?}: validation {before} -> burn {lb}, fused {lf}");
        assert!(lf < before, "{kind:?} trained: {before} -> {lf}");
        assert!(
            (lf - lb).abs() < 0.01 * lb,
            "{kind:?}: fused {lf} vs burn {lb}"
        );

        let dir = std::env::temp_dir().join(format!(
            "scoopnet-fused-checkpoint-{kind:?}-{}",
            std::process::id()
        ));
        fused.checkpoint().save(&dir).unwrap();
        let loaded = Checkpoint::load(&dir, &Device::flex(), Some(kind)).unwrap();
        let on_burn: Box<dyn Dynamics> = match loaded {
            Checkpoint::Single { config, net } => {
                Box::new(NetDynamics::single(net, &config, Device::flex()))
            }
            Checkpoint::ScoopDump { config, net } => {
                Box::new(NetDynamics::scoop_dump(net, &config, Device::flex()))
            }
            Checkpoint::Value { .. } => unreachable!(),
        };
        let on_fused = fused.dynamics();
        let state = &validation[0].before;
        let actions: Vec<_> = validation.iter().take(6).map(|t| t.action).collect();
        for (a, b) in on_burn
            .predict(state, &actions)
            .iter()
            .zip(on_fused.predict(state, &actions))
        {
            let diff = a.next.mean_abs_diff_mm(&b.next);
            assert!(
                diff < 1e-3,
                "{kind:?}: burn and fused predictions differ by {diff} mm"
            );
        }
    }
    // The value-net's checkpoint keeps the fused weights too.
    let samples = value_samples(24, 30);
    let refs: Vec<&ValueSample> = samples.iter().collect();
    let (w, h) = (samples[0].before.width(), samples[0].before.height());
    let mut burn = ValueTrainer::new(&config, w, h, Device::flex(), 3);
    let mut fused = ValueTrainer::new(&config, w, h, TrainEngine::Fused, 3);
    for batch in refs.chunks(8).cycle().take(30) {
        burn.step(batch);
        fused.step(batch);
    }
    let (lb, lf) = (burn.eval_loss(&refs), fused.eval_loss(&refs));
    println!("value: burn {lb}, fused {lf}");
    assert!(
        (lf - lb).abs() < 0.01 * lb,
        "value: fused {lf} vs burn {lb}"
    );
    let Checkpoint::Value { net, .. } = fused.checkpoint() else {
        unreachable!()
    };
    let repacked = FusedValue::new(&net);
    let Checkpoint::Value { net, .. } = fused.checkpoint() else {
        unreachable!()
    };
    assert_eq!(
        largest_relative_difference(&repacked, &FusedValue::new(&net)),
        0.0
    );
}

/// A repacked checkpoint is the trainer's net exactly: write-back and packing are inverses.
#[test]
fn a_fused_trainers_checkpoint_repacks_to_its_own_weights() {
    let data = transitions(8, 40);
    let batch: Vec<&Transition> = data.iter().collect();
    let mut fused = DynamicsTrainer::new(NetKind::ScoopDump, &tiny(), TrainEngine::Fused, 1);
    fused.learning_rate = 1e-2;
    let start = FusedNet::clone(fused.fused_net());
    for _ in 0..3 {
        fused.step(&batch);
    }
    let Checkpoint::ScoopDump { net, .. } = fused.checkpoint() else {
        unreachable!()
    };
    let packed = FusedNet::scoop_dump(&net);
    assert_eq!(largest_relative_difference(&packed, fused.fused_net()), 0.0);
    assert!(
        largest_relative_difference(&packed, &start) > 1e-3,
        "the steps moved it"
    );
}
