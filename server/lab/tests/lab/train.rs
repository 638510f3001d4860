//! `scoopnet train` on the checked-in recording: it learns, checkpoints, and resumes.

use std::path::PathBuf;

use scoopnet_lab::train::{TrainConfig, train};
use scoopnet_models::nets::{Checkpoint, NetConfig, NetKind, cpu_device};
use scoopnet_world::SimConfig;

#[test]
fn training_writes_losses_and_checkpoints_and_resumes_where_it_stopped() {
    let fixture =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/cell1-sim-seed7.mcap");
    let out = std::env::temp_dir().join(format!("scoopnet-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let mut config = TrainConfig {
        net: NetConfig {
            channels: 4,
            branch_depth: 1,
            trunk_depth: 1,
            pool: 2,
            subcells: false,
            coords: false,
        },
        pretrain_steps: 10,
        train_steps: 20,
        batch: 4,
        validation_fraction: 0.0,
        test_fraction: 0.0,
        pretrain_actions_per_state: 2,
        checkpoint_every: 10,
        // A tiny net on 4 transitions: at the paper's 5e-4 twenty steps hardly move it.
        learning_rate: 5e-3,
        ..TrainConfig::default()
    };
    let sim = SimConfig::default();
    let recordings = [fixture];
    let report = train(
        &sim,
        NetKind::ScoopDump,
        &config,
        &recordings,
        &out,
        |_, _, _| {},
    )
    .unwrap();
    assert_eq!(
        (report.steps, report.resumed_from, report.transitions),
        (30, 0, 4)
    );
    let csv = std::fs::read_to_string(out.join("losses.csv")).unwrap();
    let losses: Vec<f32> = csv
        .lines()
        .skip(1)
        .filter(|l| l.starts_with("train,"))
        .map(|l| l.split(',').nth(2).unwrap().parse().unwrap())
        .collect();
    assert_eq!(losses.len(), 20);
    assert!(
        losses[losses.len() - 1] < losses[0],
        "the loss fell on 4 transitions: {losses:?}"
    );
    assert!(Checkpoint::load(&out.join("final"), &cpu_device(), Some(NetKind::ScoopDump)).is_ok());

    // Asked for more steps, the same command continues from step 30.
    config.train_steps = 30;
    let resumed = train(
        &sim,
        NetKind::ScoopDump,
        &config,
        &recordings,
        &out,
        |_, _, _| {},
    )
    .unwrap();
    assert_eq!((resumed.resumed_from, resumed.steps), (30, 40));
    let rows = std::fs::read_to_string(out.join("losses.csv"))
        .unwrap()
        .lines()
        .count();
    assert_eq!(rows, 1 + 40);
}

#[test]
fn the_value_net_trains_on_the_change_in_error_to_each_goal() {
    let fixture =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/cell1-sim-seed7.mcap");
    let out = std::env::temp_dir().join(format!("scoopnet-train-value-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let config = TrainConfig {
        net: NetConfig {
            channels: 4,
            branch_depth: 1,
            trunk_depth: 1,
            pool: 2,
            subcells: false,
            coords: false,
        },
        pretrain_steps: 5,
        train_steps: 30,
        batch: 4,
        learning_rate: 2e-3,
        validation_fraction: 0.0,
        test_fraction: 0.0,
        pretrain_actions_per_state: 2,
        checkpoint_every: 10,
        ..TrainConfig::default()
    };
    let report = train(
        &SimConfig::default(),
        NetKind::Value,
        &config,
        &[fixture],
        &out,
        |_, _, _| {},
    )
    .unwrap();
    assert_eq!((report.steps, report.transitions), (35, 4));
    let csv = std::fs::read_to_string(out.join("losses.csv")).unwrap();
    let losses: Vec<f32> = csv
        .lines()
        .filter(|l| l.starts_with("train,"))
        .map(|l| l.split(',').nth(2).unwrap().parse().unwrap())
        .collect();
    let (first, last) = (
        losses[..5].iter().sum::<f32>(),
        losses[losses.len() - 5..].iter().sum::<f32>(),
    );
    assert!(last < first, "the value loss fell: {losses:?}");
    let loaded = Checkpoint::load(&out.join("final"), &cpu_device(), Some(NetKind::Value)).unwrap();
    assert_eq!(loaded.kind(), NetKind::Value);
}
