//! Tests of the nets on the flex CPU backend: shapes, the stop-gradient, checkpoints,
//! and a short overfit.

use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use scoopnet_world::{ActionBounds, ScoopDump, SimConfig, SimRng, Simulator};

use super::*;
use crate::Dynamics;

pub(super) fn tiny() -> NetConfig {
    NetConfig {
        channels: 4,
        branch_depth: 1,
        trunk_depth: 1,
        pool: 1,
        subcells: false,
        coords: false,
    }
}

/// The test backend: flex, the CPU backend the binaries use (burn-ndarray, the design's
/// original test backend, is behind the `ndarray` feature; see
/// `every_net_predicts_the_same_on_flex_as_on_ndarray`).
fn device() -> Device {
    Device::flex()
}

fn random(shape: [usize; 4], seed: u64, scale: f32, device: &Device) -> Tensor<4> {
    let mut rng = SimRng::seed_from_u64(seed);
    let n = shape.iter().product();
    let values: Vec<f32> = (0..n).map(|_| rng.uniform() as f32 * scale).collect();
    Tensor::from_data(TensorData::new(values, shape), device)
}

fn scalar(t: Tensor<1>) -> f32 {
    t.into_data().try_to_vec::<f32>().unwrap()[0]
}

/// Without the position planes a net is the same everywhere: a pattern of beans and an
/// action shifted across the tray give the same change, shifted (away from the edges, which
/// the zero padding marks). With them the same shift changes the prediction, which is what
/// lets a net learn where the divider and the walls are.
#[test]
fn only_a_net_with_position_planes_tells_where_it_is() {
    let d = device();
    let [h, w] = [12, 24];
    // A mound and a stroke in the left part, and the same 8 cells to the right.
    let scene = |dx: usize| {
        let mut state = vec![0.0f32; h * w];
        let mut action = vec![0.0f32; 6 * h * w];
        for j in 4..8 {
            for i in 4..8 {
                state[j * w + i + dx] = 20.0 + (i + j) as f32;
                action[j * w + i + dx] = 1.0; // the red channel: a stroke
            }
        }
        (
            Tensor::<4>::from_data(TensorData::new(state, [1, 1, h, w]), &d),
            Tensor::<4>::from_data(TensorData::new(action, [1, 6, h, w]), &d),
        )
    };
    let change = |net: &SingleNet, dx: usize| -> Vec<f32> {
        let (state, action) = scene(dx);
        let next = net.forward(state.clone(), action) - state;
        let all = next.into_data().try_to_vec::<f32>().unwrap();
        // The rows and columns around the pattern, wherever it is.
        (2..10)
            .flat_map(|j| (2..10).map(move |i| (j, i)))
            .map(|(j, i)| all[j * w + i + dx])
            .collect()
    };
    let largest_gap = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    };
    for coords in [false, true] {
        let config = NetConfig { coords, ..tiny() };
        let net = SingleNet::new(&config, &d);
        let (here, there) = (change(&net, 0), change(&net, 8));
        assert!(
            here.iter().any(|v| v.abs() > 1e-3),
            "the net changes the state"
        );
        let gap = largest_gap(&here, &there);
        if coords {
            assert!(
                gap > 1e-3,
                "with position planes a shift changes the prediction ({gap})"
            );
        } else {
            assert!(gap < 1e-4, "without them a shift only shifts it ({gap})");
        }
    }
    // The planes themselves: x then y, from −1 to +1 through the cells' centres.
    let planes = coord_planes(2, 4);
    assert_eq!(planes[..4], [-0.75, -0.25, 0.25, 0.75]);
    assert_eq!(planes[8..], [-0.5, -0.5, -0.5, -0.5, 0.5, 0.5, 0.5, 0.5]);
}

#[test]
fn every_net_has_the_documented_shapes() {
    let d = device();
    for config in [tiny(), NetConfig::cpu()] {
        let state = random([1, 1, 48, 64], 1, 30.0, &d);
        let actions = random([3, 6, 48, 64], 2, 1.0, &d);
        let single = SingleNet::new(&config, &d);
        assert_eq!(
            single.forward(state.clone(), actions.clone()).dims(),
            [3, 1, 48, 64]
        );
        let sd = ScoopDumpNet::new(&config, &d).forward(state.clone(), actions.clone());
        assert_eq!(sd.after_scoop.dims(), [3, 1, 48, 64]);
        assert_eq!(sd.next.dims(), [3, 1, 48, 64]);
        let value = ValueNetConfig::new(config.clone()).init(&d);
        assert_eq!(
            value
                .forward(state.clone(), state.clone(), actions.clone())
                .dims(),
            [3, 1]
        );
    }
    // Per-sample states work as well as one shared state.
    let config = tiny();
    let single = SingleNet::new(&config, &d);
    let states = random([2, 1, 16, 16], 3, 30.0, &d);
    assert_eq!(
        single
            .forward(states, random([2, 6, 16, 16], 4, 1.0, &d))
            .dims(),
        [2, 1, 16, 16]
    );
}

#[test]
fn the_scoop_half_learns_only_from_the_scoop_loss() {
    let d = device().autodiff();
    let net = ScoopDumpNet::new(&tiny(), &d);
    let state = random([2, 1, 8, 8], 1, 30.0, &d);
    let actions = random([2, 6, 8, 8], 2, 1.0, &d);
    let target = random([2, 1, 8, 8], 3, 30.0, &d);

    let out = net.forward(state.clone(), actions.clone());
    let next_loss = ((out.next - target.clone()) / HEIGHT_SCALE_MM)
        .powi_scalar(2)
        .mean();
    let mut grads = next_loss.backward();
    let scoop_grads = GradientsParams::from_module(&mut grads, &net.scoop);
    let dump_grads = GradientsParams::from_module(&mut grads, &net.dump);
    assert_eq!(
        scoop_grads.len(),
        0,
        "the next-state loss reached the scoop half"
    );
    assert!(!dump_grads.is_empty());

    let out = net.forward(state, actions);
    let scoop_loss = ((out.after_scoop - target) / HEIGHT_SCALE_MM)
        .powi_scalar(2)
        .mean();
    let mut grads = scoop_loss.backward();
    let scoop_grads = GradientsParams::from_module(&mut grads, &net.scoop);
    let dump_grads = GradientsParams::from_module(&mut grads, &net.dump);
    assert!(!scoop_grads.is_empty());
    assert_eq!(dump_grads.len(), 0, "the scoop loss reached the dump half");
}

fn temp_dir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("scoopnet-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn a_saved_checkpoint_loads_and_predicts_identically() {
    let d = device();
    let config = SimConfig::default();
    let state = Simulator::new(config.clone(), 1).height_map();
    let bounds = ActionBounds::for_config(&config);
    let mut rng = SimRng::seed_from_u64(5);
    let actions: Vec<ScoopDump> = (0..5).map(|_| bounds.sample(&mut rng)).collect();

    let net = ScoopDumpNet::new(&tiny(), &d);
    let dir = temp_dir("sd");
    Checkpoint::ScoopDump {
        config: tiny(),
        net: net.clone(),
    }
    .save(&dir)
    .unwrap();
    let Checkpoint::ScoopDump {
        net: loaded,
        config: loaded_config,
    } = Checkpoint::load(&dir, &d, Some(NetKind::ScoopDump)).unwrap()
    else {
        panic!("wrong kind")
    };
    assert_eq!(loaded_config, tiny());
    let before = NetDynamics::scoop_dump(net, &tiny(), d.clone()).predict(&state, &actions);
    let after = NetDynamics::scoop_dump(loaded, &tiny(), d.clone()).predict(&state, &actions);
    assert_eq!(before, after);

    let value_dir = temp_dir("value");
    let value_config = ValueNetConfig::new(tiny());
    Checkpoint::Value {
        net: value_config.init(&d),
        config: value_config,
    }
    .save(&value_dir)
    .unwrap();
    assert_eq!(
        Checkpoint::load(&value_dir, &d, None).unwrap().kind(),
        NetKind::Value
    );
    let _ = std::fs::remove_dir_all(&value_dir);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_mismatched_checkpoint_fails_with_a_clear_error() {
    let d = device();
    let dir = temp_dir("mismatch");
    Checkpoint::Single {
        config: tiny(),
        net: SingleNet::new(&tiny(), &d),
    }
    .save(&dir)
    .unwrap();

    let error = Checkpoint::load(&dir, &d, Some(NetKind::ScoopDump)).unwrap_err();
    assert!(
        matches!(error, CheckpointError::WrongKind { .. }),
        "{error}"
    );

    // Claim a wider net than the weights hold.
    let config_path = dir.join("config.json");
    let text = std::fs::read_to_string(&config_path)
        .unwrap()
        .replace("\"channels\": 4", "\"channels\": 8");
    std::fs::write(&config_path, text).unwrap();
    let error = Checkpoint::load(&dir, &d, None).unwrap_err();
    assert!(matches!(error, CheckpointError::Weights { .. }), "{error}");
    assert!(error.to_string().contains("weights.bpk"), "{error}");

    std::fs::write(&config_path, "{\"kind\": \"single\"}").unwrap();
    let error = Checkpoint::load(&dir, &d, None).unwrap_err();
    assert!(
        matches!(error, CheckpointError::BadConfig { .. }),
        "{error}"
    );
    assert!(
        Checkpoint::load(&dir.join("missing"), &d, None)
            .unwrap_err()
            .to_string()
            .contains("missing")
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The regression behind a flaky CI run: tests (and trainers) build nets on several threads at
/// once, the backend's generator is shared, and burn draws weights lazily at their first use:
/// a net used on another thread took draws from a seeded net's stream. Every constructor now
/// draws its weights at once, one net at a time.
#[test]
fn a_seeded_net_is_the_same_while_other_threads_build_nets() {
    use std::sync::atomic::{AtomicBool, Ordering};
    let d = device();
    let state = random([1, 1, 8, 8], 1, 40.0, &d);
    let actions = random([2, 6, 8, 8], 2, 1.0, &d);
    let outcome = |net: &SingleNet| {
        net.forward(state.clone(), actions.clone())
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()
    };
    let alone = outcome(&seeded(&d, 11, || SingleNet::new(&tiny(), &d)));
    let stop = AtomicBool::new(false);
    // Built beside the other threads' nets; compared after they stop, so a failure cannot
    // leave them running.
    let beside: Vec<Vec<f32>> = std::thread::scope(|scope| {
        for _ in 0..2 {
            scope.spawn(|| {
                // Build and use nets, as the other tests and trainers do.
                while !stop.load(Ordering::Relaxed) {
                    let _ = ScoopDumpNet::new(&tiny(), &d).forward(state.clone(), actions.clone());
                }
            });
        }
        let beside = (0..40)
            .map(|_| outcome(&seeded(&d, 11, || SingleNet::new(&tiny(), &d))))
            .collect();
        stop.store(true, Ordering::Relaxed);
        beside
    });
    for (round, outcome) in beside.iter().enumerate() {
        assert_eq!(outcome, &alone, "round {round}: the seeded net changed");
    }
}

#[test]
fn a_net_overfits_a_tiny_fixed_dataset() {
    let d = Device::flex().autodiff();
    // Regression: unseeded initialisation made this test flaky (once 1.1 % of the initial loss),
    // and so did seeding without `seeded` while another test drew from the same generator
    // (once 3.2 %).
    let mut net = seeded(&d, 7, || SingleNet::new(&tiny(), &d));
    let state = random([4, 1, 8, 8], 1, 40.0, &d);
    let actions = random([4, 6, 8, 8], 2, 1.0, &d);
    // A target the net can represent: the state raised along the drawn line, lowered at the dump.
    let line = actions.clone().slice(s![.., 0..2, .., ..]).sum_dim(1);
    let dump = actions.clone().slice(s![.., 2..3, .., ..]);
    let target = state.clone() + line * 8.0 - dump * 5.0;
    let mut optim = AdamConfig::new().init();
    let first = scalar(single_loss(
        &net,
        state.clone(),
        actions.clone(),
        target.clone(),
    ));
    let mut last = first;
    for _ in 0..800 {
        let loss = single_loss(&net, state.clone(), actions.clone(), target.clone());
        last = scalar(loss.clone());
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(1e-2, net, grads);
    }
    assert!(last < 0.01 * first, "loss {first} -> {last}");
}

#[test]
fn a_pooled_net_predicts_at_the_state_resolution_in_blocks() {
    let d = device();
    let config = NetConfig { pool: 2, ..tiny() };
    let net = seeded(&d, 3, || ScoopDumpNet::new(&config, &d));
    let sim = Simulator::new(SimConfig::default(), 5);
    let state = sim.height_map();
    let bounds = ActionBounds::for_tray(&SimConfig::default().tray);
    let mut rng = SimRng::seed_from_u64(9);
    let actions: Vec<ScoopDump> = (0..3).map(|_| bounds.sample(&mut rng)).collect();
    let model = NetDynamics::scoop_dump(net, &config, d.clone());
    for p in model.predict(&state, &actions) {
        let next = p.next;
        assert_eq!(
            (next.width(), next.height()),
            (state.width(), state.height())
        );
        assert_eq!(next.cell_cm(), state.cell_cm());
        // One coarse change per 2 × 2 block, wherever it did not clamp at zero.
        for j in (0..state.height()).step_by(2) {
            for i in (0..state.width()).step_by(2) {
                let changes: Vec<f32> = [(0, 0), (1, 0), (0, 1), (1, 1)]
                    .iter()
                    .filter(|&&(di, dj)| next.get(i + di, j + dj) > 0.0)
                    .map(|&(di, dj)| next.get(i + di, j + dj) - state.get(i + di, j + dj))
                    .collect();
                for c in &changes {
                    assert!(
                        (c - changes[0]).abs() < 1e-3,
                        "block ({i}, {j}): {changes:?}"
                    );
                }
            }
        }
    }
}

/// Checkpoints and training configs saved before `subcells` existed load as pooled nets.
#[test]
fn a_net_config_without_subcells_is_a_pooled_net() {
    let old = r#"{"channels": 16, "branch_depth": 3, "trunk_depth": 6, "pool": 2}"#;
    let config: NetConfig = serde_json::from_str(old).unwrap();
    assert_eq!(config, NetConfig::cpu());
    assert!(!config.grid().subcells);
}

/// With sub-cells the same 2 cm convolutions predict a change for every 1 cm cell: the fine
/// cells of a block change by different amounts, and a saved checkpoint keeps the setting.
#[test]
fn a_sub_cell_net_predicts_each_fine_cell_and_its_checkpoint_keeps_the_grid() {
    let d = device();
    let config = NetConfig {
        pool: 2,
        subcells: true,
        ..tiny()
    };
    let net = seeded(&d, 8, || SingleNet::new(&config, &d));
    assert_eq!(
        net.half.head.weight.dims()[0],
        4,
        "one change per fine cell of a block"
    );
    let state = Simulator::new(SimConfig::default(), 5).height_map();
    let bounds = ActionBounds::for_tray(&SimConfig::default().tray);
    let mut rng = SimRng::seed_from_u64(9);
    let actions: Vec<ScoopDump> = (0..3).map(|_| bounds.sample(&mut rng)).collect();
    let dir = temp_dir("sub-cells");
    Checkpoint::Single {
        config: config.clone(),
        net: net.clone(),
    }
    .save(&dir)
    .unwrap();
    let Checkpoint::Single {
        config: loaded_config,
        net: loaded,
    } = Checkpoint::load(&dir, &d, Some(NetKind::Single)).unwrap()
    else {
        panic!("a single-net checkpoint");
    };
    assert_eq!(loaded_config, config);
    let fused = NetDynamics::single(net, &config, Engine::Fused).predict(&state, &actions);
    let burn = NetDynamics::single(loaded, &loaded_config, d.clone()).predict(&state, &actions);
    for (f, b) in fused.iter().zip(&burn) {
        assert_eq!((f.next.width(), f.next.height()), (64, 48));
        let gap = f
            .next
            .heights_mm()
            .iter()
            .zip(b.next.heights_mm())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(gap < 0.01, "fused and burn differ by {gap} mm");
        let uneven = (0..24)
            .flat_map(|y| (0..32).map(move |x| (2 * x, 2 * y)))
            .filter(|&(i, j)| {
                let c =
                    |di: usize, dj: usize| f.next.get(i + di, j + dj) - state.get(i + di, j + dj);
                (c(0, 0) - c(1, 1)).abs() > 1e-3
            })
            .count();
        assert!(uneven > 100, "{uneven} of 768 blocks change unevenly");
    }
}

#[test]
fn requests_of_different_states_batched_together_match_one_at_a_time() {
    let d = device();
    let config = NetConfig { pool: 2, ..tiny() };
    let (single, scoop_dump) = seeded(&d, 4, || {
        (SingleNet::new(&config, &d), ScoopDumpNet::new(&config, &d))
    });
    let bounds = ActionBounds::for_tray(&SimConfig::default().tray);
    let mut rng = SimRng::seed_from_u64(10);
    let states: Vec<_> = (0..3)
        .map(|s| Simulator::new(SimConfig::default(), 20 + s).height_map())
        .collect();
    let actions: Vec<Vec<ScoopDump>> = [2, 5, 1]
        .iter()
        .map(|&n| (0..n).map(|_| bounds.sample(&mut rng)).collect())
        .collect();
    for model in [
        NetDynamics::single(single, &config, d.clone()),
        NetDynamics::scoop_dump(scoop_dump, &config, d.clone()),
    ] {
        let mut model = model;
        model.chunk = 3; // chunks that straddle requests
        let requests: Vec<_> = states
            .iter()
            .zip(&actions)
            .map(|(s, a)| (s, a.as_slice()))
            .collect();
        let batched = model.predict_many(&requests);
        assert_eq!(batched.len(), 3);
        for ((state, acts), got) in requests.iter().zip(&batched) {
            let alone = model.predict(state, acts);
            assert_eq!(got.len(), alone.len());
            for (g, a) in got.iter().zip(&alone) {
                let diff = g.next.mean_abs_diff_mm(&a.next);
                assert!(diff < 1e-3, "{} differs by {diff} mm", model.name());
                assert_eq!(g.after_scoop.is_some(), a.after_scoop.is_some());
            }
        }
    }
}

/// The CPU backends agree: the same weights on ndarray and on flex predict the same heights.
/// Measured: the largest difference over every output cell is printed (a few µm at most;
/// float sums in another order), and must stay under 0.01 mm.
#[test]
#[cfg(feature = "ndarray")]
#[allow(deprecated)]
fn every_net_predicts_the_same_on_flex_as_on_ndarray() {
    let reference = Device::ndarray();
    let flex = Device::flex();
    let config = NetConfig::cpu();
    let [h, w] = [24, 32];
    let state = |d: &Device| random([1, 1, h, w], 1, 40.0, d);
    let goal = |d: &Device| random([1, 1, h, w], 2, 40.0, d);
    let actions = |d: &Device| random([8, 6, h, w], 3, 1.0, d);
    let values = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap();
    let largest = |a: Vec<f32>, b: Vec<f32>| {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    };
    let single = seeded(&reference, 5, || SingleNet::new(&config, &reference));
    let single_gap = largest(
        values(single.forward(state(&reference), actions(&reference))),
        values(
            single
                .to_device(&flex)
                .forward(state(&flex), actions(&flex)),
        ),
    );
    let sd = seeded(&reference, 6, || ScoopDumpNet::new(&config, &reference));
    let (ours, theirs) = (
        sd.forward(state(&reference), actions(&reference)),
        sd.to_device(&flex).forward(state(&flex), actions(&flex)),
    );
    let sd_gap = largest(values(ours.next), values(theirs.next)).max(largest(
        values(ours.after_scoop),
        values(theirs.after_scoop),
    ));
    let value_config = ValueNetConfig::new(config.clone())
        .with_height(h)
        .with_width(w);
    let value = seeded(&reference, 7, || value_config.init(&reference));
    let as_4d = |t: Tensor<2>| t.unsqueeze::<4>();
    let value_gap = largest(
        values(as_4d(value.forward(
            state(&reference),
            goal(&reference),
            actions(&reference),
        ))),
        values(as_4d(value.to_device(&flex).forward(
            state(&flex),
            goal(&flex),
            actions(&flex),
        ))),
    );
    println!(
        "largest |flex - ndarray|: single {single_gap:.2e} mm, scoop & dump {sd_gap:.2e} mm, \
         value {value_gap:.2e} mm"
    );
    for (net, gap) in [
        ("single", single_gap),
        ("scoop & dump", sd_gap),
        ("value", value_gap),
    ] {
        assert!(gap < 0.01, "{net}: flex and ndarray differ by {gap} mm");
    }
}

/// The fused CPU engine that planning runs on computes what burn computes. Three sizes (the
/// CPU default; 32 channels, two register blocks; a 4-channel net with one-conv branches
/// and trunk, whose channels are padded to a block), a sub-cell net with and without the
/// position planes, on a grid whose width is no multiple
/// of the kernel's 8-pixel tile. Measured: the largest difference over every output cell is
/// printed and must stay under 0.01 mm.
#[test]
fn fused_inference_predicts_what_burn_predicts() {
    let d = device();
    let [h, w] = [7, 21];
    let values = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap();
    let largest = |a: &[f32], b: &[f32]| {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    };
    let wide = NetConfig {
        channels: 32,
        branch_depth: 2,
        trunk_depth: 3,
        pool: 1,
        subcells: false,
        coords: false,
    };
    // Sub-cells: four planes in, four changes out.
    let subcells = NetConfig {
        subcells: true,
        ..NetConfig::cpu()
    };
    // The same, with the position planes beside the state.
    let position = NetConfig {
        coords: true,
        ..subcells.clone()
    };
    let mut gaps = Vec::new();
    for (k, config) in [NetConfig::cpu(), wide, tiny(), subcells, position]
        .iter()
        .enumerate()
    {
        let planes = config.grid().planes();
        let state = random([1, planes, h, w], 10 + k as u64, 40.0, &d);
        let actions = random([5, 6, h, w], 20 + k as u64, 1.0, &d);
        let state_values = values(state.clone());
        let maps = values(actions.clone());

        let single = seeded(&d, 30 + k as u64, || SingleNet::new(config, &d));
        let fused = fused::FusedNet::single(&single).predict_maps(&state_values, h, w, &maps);
        let burn = values(single.forward(state.clone(), actions.clone()));
        let ours: Vec<f32> = fused.iter().flat_map(|p| p.next.clone()).collect();
        assert!(fused.iter().all(|p| p.after_scoop.is_none()));
        let single_gap = largest(&ours, &burn);

        let sd = seeded(&d, 40 + k as u64, || ScoopDumpNet::new(config, &d));
        let fused = fused::FusedNet::scoop_dump(&sd).predict_maps(&state_values, h, w, &maps);
        let burn = sd.forward(state, actions);
        let next: Vec<f32> = fused.iter().flat_map(|p| p.next.clone()).collect();
        let scoop: Vec<f32> = fused
            .iter()
            .flat_map(|p| p.after_scoop.clone().expect("a scoop & dump prediction"))
            .collect();
        let sd_gap =
            largest(&next, &values(burn.next)).max(largest(&scoop, &values(burn.after_scoop)));
        // The nets do change the state (so the comparison is not of zeros).
        assert!(largest(&next, &state_values.repeat(5)) > 0.1);
        println!(
            "channels {}: largest |fused - burn|: single {single_gap:.2e} mm, scoop & dump {sd_gap:.2e} mm",
            config.channels
        );
        gaps.push((config.channels, single_gap, sd_gap));
    }
    for (channels, single, sd) in gaps {
        assert!(
            single < 0.01,
            "{channels} channels: single differs by {single} mm"
        );
        assert!(
            sd < 0.01,
            "{channels} channels: scoop & dump differs by {sd} mm"
        );
    }
}

/// Behind `Dynamics`, the fused engine returns what the burn engine returns: the same
/// candidates from several states, on the CPU preset's 2 cm planning grid, refined back to
/// the 1 cm state grid.
#[test]
fn fused_and_burn_engines_agree_behind_dynamics() {
    let d = device();
    let sim = SimConfig::default();
    let bounds = ActionBounds::for_tray(&sim.tray);
    let mut rng = SimRng::seed_from_u64(3);
    let states: Vec<_> = (0..3)
        .map(|k| Simulator::new(sim.clone(), k).height_map())
        .collect();
    let actions: Vec<ScoopDump> = (0..6).map(|_| bounds.sample(&mut rng)).collect();
    let requests: Vec<_> = states.iter().map(|s| (s, &actions[..])).collect();
    let config = NetConfig::cpu();
    let net = seeded(&d, 9, || ScoopDumpNet::new(&config, &d));
    let fused = NetDynamics::scoop_dump(net.clone(), &config, Engine::Fused);
    let burn = NetDynamics::scoop_dump(net, &config, d.clone());
    let (ours, theirs) = (fused.predict_many(&requests), burn.predict_many(&requests));
    assert_eq!(ours.len(), 3);
    let max_diff = |a: &scoopnet_world::HeightMap, b: &scoopnet_world::HeightMap| {
        a.heights_mm()
            .iter()
            .zip(b.heights_mm())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    };
    let mut gap = 0.0f32;
    for (a, b) in ours.iter().flatten().zip(theirs.iter().flatten()) {
        gap = gap.max(max_diff(&a.next, &b.next));
        let (sa, sb) = (
            a.after_scoop.as_ref().unwrap(),
            b.after_scoop.as_ref().unwrap(),
        );
        gap = gap.max(max_diff(sa, sb));
    }
    assert_eq!(ours.iter().flatten().count(), 18);
    assert!(gap < 0.01, "the engines differ by {gap} mm");
    // One state through `predict` is the same as through `predict_many`.
    let one = fused.predict(&states[1], &actions);
    assert_eq!(one[2].next, ours[1][2].next);
}

/// The fused value-net scores what burn's scores, on a grid whose sides are no multiple of
/// the pools' 16 (the remainders are dropped the same way), at two widths.
#[test]
fn fused_value_net_scores_what_burn_scores() {
    let d = device();
    let [h, w] = [26, 37];
    let values = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap();
    for (k, channels) in [16, 32].into_iter().enumerate() {
        let config = ValueNetConfig::new(NetConfig {
            channels,
            ..NetConfig::cpu()
        })
        .with_height(h)
        .with_width(w);
        let net = seeded(&d, 50 + k as u64, || config.init(&d));
        let state = random([1, 1, h, w], 60 + k as u64, 40.0, &d);
        let goal = random([1, 1, h, w], 70 + k as u64, 40.0, &d);
        // Candidate j's map scaled by (j + 1)²: an untrained value-net's outputs hardly vary
        // with maps of one scale.
        let per = 6 * h * w;
        let maps: Vec<f32> = values(random([6, 6, h, w], 80 + k as u64, 1.0, &d))
            .iter()
            .enumerate()
            .map(|(i, v)| v * ((i / per + 1) * (i / per + 1)) as f32)
            .collect();
        let actions = Tensor::from_data(TensorData::new(maps.clone(), [6, 6, h, w]), &d);
        let ours = fused::FusedValue::new(&net).score(
            &values(state.clone()),
            &values(goal.clone()),
            h,
            w,
            6,
            &|k, planar: &mut [f32]| planar.copy_from_slice(&maps[k * per..(k + 1) * per]),
        );
        let theirs = net
            .forward(state, goal, actions)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let gap = ours
            .iter()
            .zip(&theirs)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        println!("channels {channels}: largest |fused - burn| value {gap:.2e} mm ({theirs:?})");
        assert_eq!(ours.len(), 6);
        assert!(
            gap < 1e-3,
            "{channels} channels: the value-nets differ by {gap} mm"
        );
        // The scores differ between candidates well beyond the gap (a constant output would
        // pass trivially).
        let spread = theirs
            .iter()
            .fold(0.0f32, |m, v| m.max((v - theirs[0]).abs()));
        assert!(
            spread > 1e-6 && spread > 100.0 * gap,
            "spread {spread}, gap {gap}"
        );
    }
}

/// `training_device` hands out a device that works, whatever this build and machine have
/// (a GPU build on a machine without one falls back to the CPU instead of panicking).
#[test]
fn the_training_device_works_on_whatever_this_machine_has() {
    let (device, name) = training_device();
    assert!(
        ["cpu (flex)", "cuda:0", "vulkan (wgpu)"].contains(&name),
        "{name}"
    );
    let x: Tensor<1> = Tensor::from_data(TensorData::new(vec![1.0f32, 2.0, 3.0], [3]), &device);
    assert_eq!((x * 2.0).sum().into_scalar::<f32>(), 12.0);
    println!("training device: {name}");
}

/// The volume term sees a map's total and nothing else: a uniform offset costs its square,
/// a change that moves media without losing any costs nothing.
#[test]
fn the_volume_loss_is_the_square_of_each_map_s_mean_error() {
    let d = Device::flex();
    let target = random([2, 1, 6, 5], 21, 40.0, &d);
    // Sample 0 off by +5 mm everywhere, sample 1 by −10 mm: ((5/50)² + (10/50)²) / 2.
    let offset = Tensor::<4>::from_data(
        TensorData::new(
            [vec![5.0f32; 30], vec![-10.0f32; 30]].concat(),
            [2, 1, 6, 5],
        ),
        &d,
    );
    let offset_loss = scalar(volume_loss(target.clone() + offset, target.clone()));
    let expected = (0.1f32.powi(2) + 0.2f32.powi(2)) / 2.0;
    assert!(
        (offset_loss - expected).abs() < 1e-6,
        "{offset_loss} vs {expected}"
    );
    // Media moved from one cell to another: the total is kept.
    let mut moved = vec![0.0f32; 60];
    moved[3] = -12.0;
    moved[17] = 12.0;
    moved[40] = 7.0;
    moved[59] = -7.0;
    let moved = Tensor::<4>::from_data(TensorData::new(moved, [2, 1, 6, 5]), &d);
    let kept = scalar(volume_loss(target.clone() + moved.clone(), target.clone()));
    assert!(kept.abs() < 1e-9, "{kept}");
    assert!(scalar(Norm::L2.error(target.clone() + moved, target)) > 1e-3);
}

#[test]
fn the_contrast_loss_ignores_an_error_shared_by_a_states_candidates() {
    let d = device();
    let target = random([4, 1, 6, 5], 11, 30.0, &d);
    // Two states, two candidates each; every candidate of a state is off by the same map.
    let offset = random([2, 1, 6, 5], 12, 10.0, &d);
    let shared = offset
        .clone()
        .reshape([2, 1, 1, 6, 5])
        .repeat_dim(1, 2)
        .reshape([4, 1, 6, 5]);
    let common = scalar(contrast_loss(
        target.clone() + shared.clone(),
        target.clone(),
        2,
    ));
    assert!(common < 1e-9, "a common offset costs {common}");
    // The same error varying with the candidate is what it measures.
    let varying = random([4, 1, 6, 5], 13, 10.0, &d);
    let per_candidate = scalar(contrast_loss(
        target.clone() + varying.clone(),
        target.clone(),
        2,
    ));
    assert!(per_candidate > 1e-3, "{per_candidate}");
    // Groups of one, or groups that do not divide the batch, contribute nothing.
    for group in [1, 3] {
        let none = scalar(contrast_loss(
            target.clone() + varying.clone(),
            target.clone(),
            group,
        ));
        assert_eq!(none, 0.0, "group {group}");
    }
    // With the contrast on, the loss is the plain L2 plus weight × the within-state part.
    let net = SingleNet::new(&tiny(), &d);
    let state = random([4, 1, 6, 5], 14, 30.0, &d);
    let actions = random([4, 6, 6, 5], 15, 1.0, &d);
    let plain = scalar(single_loss(
        &net,
        state.clone(),
        actions.clone(),
        target.clone(),
    ));
    let contrast = Contrast {
        group: 2,
        weight: 3.0,
        score_weight: 0.0,
    };
    let with = scalar(single_loss_with(
        &net,
        state.clone(),
        actions.clone(),
        target.clone(),
        contrast,
        Norm::L2,
        0.0,
        None,
    ));
    let within = scalar(contrast_loss(net.forward(state, actions), target, 2));
    assert!(
        (with - (plain + 3.0 * within)).abs() < 1e-4 * with.max(1.0),
        "{with} vs {plain} + 3 × {within}"
    );
    assert!(within > 0.0);
}

/// The score term measures what a planner's ranking of a state's candidates sees: an error
/// outside the goal's region that keeps the volume costs nothing, an error every candidate
/// shares costs nothing, and a candidate predicted to spill (or to score worse inside the
/// region) costs the square of its score's error less its group's mean, in net units.
#[test]
fn the_score_term_counts_only_errors_that_change_a_state_s_ranking() {
    let d = Device::flex();
    let cells = 6 * 5;
    // Two groups of two candidates from one state each; the region is the top three rows.
    // The state before holds more than any outcome, so each true outcome already spills.
    let before = random([4, 1, 6, 5], 31, 30.0, &d) + 30.0;
    let truth = random([4, 1, 6, 5], 32, 30.0, &d);
    let goal = random([4, 1, 6, 5], 33, 30.0, &d);
    let inside: Vec<f32> = (0..4 * cells)
        .map(|i| if i % cells < 15 { 1.0 } else { 0.0 })
        .collect();
    let maps = ScoreMaps {
        goal,
        region: Tensor::from_data(TensorData::new(inside, [4, 1, 6, 5]), &d),
    };
    let at = |candidate: usize, cell: usize, mm: f32| {
        let mut v = vec![0.0f32; 4 * cells];
        v[candidate * cells + cell] = mm;
        Tensor::<4>::from_data(TensorData::new(v, [4, 1, 6, 5]), &d)
    };
    let score = |prediction: Tensor<4>, group| {
        scalar(score_loss(
            prediction,
            truth.clone(),
            before.clone(),
            &maps,
            group,
        ))
    };
    assert!(score(truth.clone(), 2) < 1e-12, "the truth costs nothing");
    // Beans moved from one cell to another outside the region: the same score.
    let moved = truth.clone() + at(0, 20, 5.0) - at(0, 21, 5.0);
    assert!(
        score(moved, 2) < 1e-12,
        "a move outside the region costs nothing"
    );
    // The same error in both candidates of each group (a spill in one, a gain in the
    // other): the same ranking.
    let shared =
        truth.clone() - at(0, 25, 50.0) - at(1, 26, 50.0) + at(2, 20, 5.0) + at(3, 21, 5.0);
    assert!(
        score(shared, 2) < 1e-9,
        "an error a group shares costs nothing"
    );
    // Candidate 0 predicted to lose 50 mm of one cell outside the region (spilled, in the
    // planner's eyes): its score error is 1 net unit over 15 region cells; its group's mean
    // takes half, so each of the two costs (1/30)², a mean over four samples.
    let spilled = truth.clone() - at(0, 25, 50.0);
    let expected = 2.0 * (1.0f32 / 30.0).powi(2) / 4.0;
    let got = score(spilled.clone(), 2);
    assert!(
        (got - expected).abs() < 1e-3 * expected,
        "{got} vs {expected}"
    );
    // Groups of one, or groups that do not divide the batch, contribute nothing.
    assert_eq!(score(spilled.clone(), 1), 0.0);
    assert_eq!(score(spilled, 3), 0.0);
}

/// The two norms a dynamics net can be fitted with weigh a residual as they say: on a
/// prediction off by +c mm in one cell and −c in another, L2 is the mean square and L1 the
/// mean absolute value (in units of the height scale), and an outlier weighs less in L1.
#[test]
fn the_l1_norm_is_the_mean_absolute_residual() {
    let d = device();
    let target = random([1, 1, 2, 2], 21, 30.0, &d);
    let c = 2.0 * super::HEIGHT_SCALE_MM;
    let offset: Tensor<4> =
        Tensor::from_data(TensorData::new(vec![c, -c, 0.0, 0.0], [1, 1, 2, 2]), &d);
    let prediction = target.clone() + offset;
    let l2 = scalar(Norm::L2.error(prediction.clone(), target.clone()));
    let l1 = scalar(Norm::L1.error(prediction, target));
    assert!((l2 - 2.0).abs() < 1e-4, "L2 {l2}: (4 + 4 + 0 + 0) / 4");
    assert!((l1 - 1.0).abs() < 1e-4, "L1 {l1}: (2 + 2 + 0 + 0) / 4");
}

/// What each norm fits when one state and action are followed by different outcomes (three
/// times no change, once 40 mm more everywhere): L2 the mean (+10 mm), L1 the median (none).
/// This is why L1 keeps a net from predicting a diffuse change where it cannot tell whether
/// any will happen.
#[test]
fn an_l1_fitted_net_predicts_the_median_outcome_and_an_l2_fitted_one_the_mean() {
    let fit = |norm: Norm| {
        let d = Device::flex().autodiff();
        let mut net = seeded(&d, 7, || SingleNet::new(&tiny(), &d));
        let one_state = random([1, 1, 8, 8], 1, 40.0, &d);
        let one_action = random([1, 6, 8, 8], 2, 1.0, &d);
        let state = one_state.clone().repeat_dim(0, 4);
        let actions = one_action.clone().repeat_dim(0, 4);
        let raised: Tensor<4> = Tensor::from_data(
            TensorData::new(
                [[0.0f32; 64], [0.0; 64], [0.0; 64], [40.0; 64]].concat(),
                [4, 1, 8, 8],
            ),
            &d,
        );
        let target = state.clone() + raised;
        let mut optim = AdamConfig::new().init();
        for _ in 0..600 {
            let loss = single_loss_with(
                &net,
                state.clone(),
                actions.clone(),
                target.clone(),
                Contrast::default(),
                norm,
                0.0,
                None,
            );
            let grads = GradientsParams::from_grads(loss.backward(), &net);
            net = optim.step(5e-3, net, grads);
        }
        let change = net.forward(one_state.clone(), one_action) - one_state;
        scalar(change.mean())
    };
    let l2 = fit(Norm::L2);
    let l1 = fit(Norm::L1);
    assert!(
        (l2 - 10.0).abs() < 2.0,
        "L2 fits the mean change, 10 mm: {l2}"
    );
    assert!(l1.abs() < 2.0, "L1 fits the median change, 0 mm: {l1}");
}
