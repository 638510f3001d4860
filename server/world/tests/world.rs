//! Integration tests of the simulated cell: invariants, behaviours and a pinned rollout.

use proptest::prelude::*;
use scoopnet_world::{ActionBounds, Cell, Half, ScoopDump, SimConfig, SimRng, Simulator};

fn action(params: [f64; 9]) -> ScoopDump {
    ScoopDump::from_array(params)
}

fn bounds() -> ActionBounds {
    ActionBounds::for_tray(&SimConfig::default().tray)
}

prop_compose! {
    fn any_action()(unit in prop::array::uniform9(0.0f64..=1.0)) -> ScoopDump {
        let b = bounds();
        let mut v = [0.0; 9];
        for k in 0..9 {
            v[k] = b.lo[k] + (b.hi[k] - b.lo[k]) * unit[k];
        }
        action(v)
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, .. ProptestConfig::default() })]

    /// Tray + spoon + spilled stays equal to the initial volume, and every height stays
    /// finite, non-negative and inside the tray.
    #[test]
    fn volume_is_conserved_and_heights_stay_in_the_tray(
        seed in any::<u64>(),
        actions in prop::collection::vec(any_action(), 1..25),
    ) {
        let config = SimConfig::default();
        let wall_mm = (config.tray.wall_height_cm * 10.0) as f32;
        let mut sim = Simulator::new(config, seed);
        for a in &actions {
            let outcome = sim.step(a).unwrap();
            prop_assert!(sim.tray().conservation_error_rel() < 1e-9);
            for map in [&outcome.after_scoop, &outcome.after] {
                for &h in map.heights_mm() {
                    prop_assert!(h.is_finite() && (0.0..=wall_mm).contains(&h), "height {}", h);
                }
            }
            prop_assert!(outcome.scooped_cm3 >= 0.0 && outcome.pushed_cm3 >= -1e-9 && outcome.spilled_cm3 >= -1e-12);
        }
    }
}

#[test]
fn same_seed_same_result_other_seed_other_result() {
    let mut rng = SimRng::seed_from_u64(11);
    let actions: Vec<_> = (0..10).map(|_| bounds().sample(&mut rng)).collect();
    let run = |seed| {
        let mut sim = Simulator::new(SimConfig::default(), seed);
        for a in &actions {
            sim.step(a).unwrap();
        }
        (sim.height_map(), sim.render())
    };
    assert_eq!(run(5), run(5));
    assert_ne!(run(5).0, run(6).0);
}

fn scoop(start_angle: f64, end_angle: f64, roll: f64) -> ScoopDump {
    ScoopDump {
        start_x_cm: 4.0,
        start_y_cm: 24.0,
        start_angle_deg: start_angle,
        end_x_cm: 26.0,
        end_y_cm: 24.0,
        end_angle_deg: end_angle,
        roll_deg: roll,
        dump_x_cm: 48.0,
        dump_y_cm: 24.0,
    }
}

#[test]
fn an_open_face_scoop_carries_most_of_a_bowl_to_the_dump() {
    let capacity = SimConfig::default().spoon.capacity_cm3;
    for seed in 0..10 {
        let mut sim = Simulator::new(SimConfig::default(), seed);
        let outcome = sim.step(&scoop(30.0, 30.0, 0.0)).unwrap();
        assert!(
            (0.4 * capacity..=1.2 * capacity).contains(&outcome.scooped_cm3),
            "{}",
            outcome.scooped_cm3
        );
        // It arrives on the empty half.
        let on_right = sim.tray().half_volume_cm3(Half::Right);
        assert!(
            on_right > 0.8 * outcome.scooped_cm3,
            "{on_right} of {}",
            outcome.scooped_cm3
        );
        // And the intermediate state holds none of it yet.
        let scoop_state_right: f32 = (33..64)
            .flat_map(|i| (0..48).map(move |j| (i, j)))
            .map(|(i, j)| outcome.after_scoop.get(i, j))
            .sum();
        assert_eq!(scoop_state_right, 0.0);
    }
}

#[test]
fn an_underside_sweep_collects_nothing_and_leaves_a_pile_at_the_end() {
    let mut sim = Simulator::new(SimConfig::default(), 3);
    let before = sim.height_map();
    let outcome = sim.step(&scoop(-30.0, -30.0, 0.0)).unwrap();
    assert_eq!(outcome.scooped_cm3, 0.0);
    assert_eq!(outcome.dumped_cm3, 0.0);
    assert!(outcome.pushed_cm3 > 100.0, "{}", outcome.pushed_cm3);
    // The channel is cleared down to about the residual layer...
    // (the walls of the cut slump back in part of the way).
    assert!(outcome.after.get(15, 24) < 0.6 * before.get(15, 24));
    // ...and the pile stands just beyond the end of the sweep, above the levelled bed.
    let ahead = (26..31)
        .map(|i| outcome.after.get(i, 24))
        .fold(0.0, f32::max);
    assert!(ahead > before.get(28, 24) + 5.0, "{ahead}");
    // Berms rise beside the channel.
    let berm = (10..20)
        .flat_map(|i| [18, 19, 20, 28, 29, 30].map(|j| outcome.after.get(i, j)))
        .fold(0.0, f32::max);
    assert!(berm > before.get(15, 28) + 5.0, "{berm}");
}

#[test]
fn the_divider_stops_a_sweep_towards_the_other_half() {
    let mut sim = Simulator::new(SimConfig::default(), 4);
    let mut a = scoop(20.0, 20.0, 0.0);
    a.end_x_cm = 60.0;
    let outcome = sim.step(&a).unwrap();
    assert!(
        outcome.swept_length_cm < 32.0 - 4.0,
        "{}",
        outcome.swept_length_cm
    );
    assert!(outcome.swept_length_cm > 20.0);
}

#[test]
fn a_dump_over_the_wall_spills_into_the_catch_tray() {
    let mut sim = Simulator::new(SimConfig::default(), 5);
    let mut a = scoop(30.0, 30.0, 0.0);
    (a.dump_x_cm, a.dump_y_cm) = (64.0, 48.0);
    let outcome = sim.step(&a).unwrap();
    assert!(
        outcome.spilled_cm3 > 0.3 * outcome.dumped_cm3,
        "{} of {}",
        outcome.spilled_cm3,
        outcome.dumped_cm3
    );
    assert!((sim.tray().spilled_cm3 - outcome.spilled_cm3).abs() < 1e-9);
    assert!(sim.tray().conservation_error_rel() < 1e-12);
}

#[test]
fn out_of_range_actions_are_rejected_without_touching_the_tray() {
    let mut sim = Simulator::new(SimConfig::default(), 6);
    let before = sim.tray().clone();
    let mut a = scoop(30.0, 30.0, 0.0);
    a.start_angle_deg = 60.0;
    let error = sim.step(&a).unwrap_err();
    assert_eq!(error.field, "start_angle_deg");
    assert_eq!(sim.tray(), &before);
    a.start_angle_deg = 30.0;
    a.dump_x_cm = -1.0;
    assert!(
        sim.execute(&a)
            .unwrap_err()
            .to_string()
            .contains("dump_x_cm")
    );
}

#[test]
fn depth_pixels_are_exact_ray_hits_and_the_walls_occlude_cells() {
    let mut sim = Simulator::new(SimConfig::default(), 7);
    let calibration = sim.calibration();
    let frame = sim.render_clean();
    let camera_from_tray = calibration.tray_from_camera.inverse();
    // A floor point on the empty half: its pixel's ray hits the floor at the depth we compute.
    for (x, y) in [(48.0, 24.0), (40.0, 30.0), (56.0, 20.0)] {
        let p = camera_from_tray.transform(scoopnet_world::Vec3::new(x, y, 0.0));
        let (u, v) = calibration.project(p);
        let (u, v) = (u.round() as u32, v.round() as u32);
        let ray = scoopnet_world::Vec3::new(calibration.ray_x(u), calibration.ray_y(v), 1.0);
        let dir = calibration.tray_from_camera.rotate(ray);
        let origin = calibration.tray_from_camera.translation_cm;
        let z_cm = -origin.z / dir.z; // the floor plane z = 0
        let expected_mm = (z_cm * 10.0).round() as u16;
        assert_eq!(frame.get(u, v), expected_mm, "pixel ({u}, {v})");
    }
    // The catch tray is black: the image corners see no return.
    assert_eq!(frame.get(0, 0), 0);
    assert_eq!(frame.get(639, 0), 0);
    // Noise changes values but keeps them near the clean ones.
    let noisy = sim.render();
    let (mut diffs, mut n) = (0.0, 0);
    for (a, b) in frame.depth_mm.iter().zip(&noisy.depth_mm) {
        if *a > 0 && *b > 0 {
            diffs += f64::from((i32::from(*a) - i32::from(*b)).abs());
            n += 1;
        }
    }
    let mean = diffs / f64::from(n);
    assert!(mean > 0.3 && mean < 4.0, "mean noise {mean} mm");
}

/// A short seeded rollout, pinned. Regenerate with `UPDATE_SNAPSHOTS=1 cargo test -p
/// scoopnet-world --test world` after an intended change to the physics.
#[test]
fn seeded_rollout_snapshot() {
    let mut sim = Simulator::new(SimConfig::default(), 2024);
    let mut rng = SimRng::seed_from_u64(99);
    let mut lines = Vec::new();
    for step in 0..5 {
        let outcome = sim.step(&bounds().sample(&mut rng)).unwrap();
        let checksum: f64 = outcome
            .after
            .heights_mm()
            .iter()
            .enumerate()
            .map(|(k, &h)| f64::from(h) * ((k % 97) as f64 + 1.0))
            .sum();
        lines.push(format!(
            "step {step}: scooped {:.3} pushed {:.3} dumped {:.3} lift_spill {:.3} spilled {:.3} swept {:.3} max {:.3} checksum {:.1}",
            outcome.scooped_cm3, outcome.pushed_cm3, outcome.dumped_cm3, outcome.lift_spill_cm3,
            outcome.spilled_cm3, outcome.swept_length_cm, outcome.after.max_mm(), checksum
        ));
    }
    let got = lines.join("\n") + "\n";
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/snapshots/rollout_seed2024.txt");
    if std::env::var_os("UPDATE_SNAPSHOTS").is_some() {
        std::fs::write(&path, &got).unwrap();
    }
    let expected = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "the pinned rollout {} is missing ({e}): a missing snapshot is a failure, not a \
             new baseline; regenerate it deliberately with UPDATE_SNAPSHOTS=1",
            path.display()
        )
    });
    assert_eq!(
        got, expected,
        "the seeded rollout changed; see the test's doc comment"
    );
}

/// The policy's bounds keep a dump's pour cone inside the rim: a dump by the wall is refused
/// by name, the configuration can allow it, and random actions within the policy's bounds
/// spill far less than random actions over the whole tray (same seeds). What still spills
/// under the policy's bounds is media a scoop pushes into a wall until it heaps over it
/// (measured: 60.7 against 195.9 cm³ over 150 actions).
#[test]
fn the_policy_bounds_keep_dumps_inside_the_rim_unless_the_config_allows_it() {
    let config = SimConfig::default();
    let margin = ActionBounds::dump_margin_cm(&config);
    assert!((5.5..7.0).contains(&margin), "{margin} cm");
    let policy = ActionBounds::for_config(&config);
    let whole = bounds();
    assert_eq!(
        policy.lo[..7],
        whole.lo[..7],
        "the scoop keeps the whole tray"
    );
    assert_eq!([policy.lo[7], policy.hi[8]], [margin, 48.0 - margin]);
    let mut by_the_wall = action([10.0, 10.0, 0.0, 20.0, 10.0, 0.0, 0.0, 1.0, 24.0]);
    let err = by_the_wall.validate(&policy).unwrap_err();
    assert_eq!(err.field, "dump_x_cm");
    assert!(err.to_string().contains("dump_x_cm = 1"), "{err}");
    let allowed = SimConfig {
        tray: scoopnet_world::TrayConfig {
            allow_rim_dumps: true,
            ..config.tray.clone()
        },
        ..config.clone()
    };
    assert!(
        by_the_wall
            .validate(&ActionBounds::for_config(&allowed))
            .is_ok()
    );
    by_the_wall.dump_x_cm = margin;
    assert!(by_the_wall.validate(&policy).is_ok());

    let spill = |b: &ActionBounds| {
        let mut rng = SimRng::seed_from_u64(4);
        let mut sim = Simulator::new(config.clone(), 4);
        for _ in 0..150 {
            sim.step(&b.sample(&mut rng)).unwrap();
        }
        sim.tray().spilled_cm3
    };
    let (inside, anywhere) = (spill(&policy), spill(&whole));
    println!(
        "spilled over 150 random actions: policy bounds {inside:.1} cm³, whole tray {anywhere:.1} cm³"
    );
    assert!(inside < 0.5 * anywhere, "{inside} against {anywhere} cm³");
}
