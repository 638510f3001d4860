//! Perceiving rendered depth frames recovers the true height-map.

use scoopnet_perception::{Perceiver, PerceptionError};
use scoopnet_world::{ActionBounds, Cell, DepthFrame, SimConfig, SimRng, Simulator};

fn shuffled_tray(seed: u64, actions: usize) -> Simulator {
    let config = SimConfig::default();
    let bounds = ActionBounds::for_config(&config);
    let mut sim = Simulator::new(config, seed);
    let mut rng = SimRng::seed_from_u64(seed + 100);
    for _ in 0..actions {
        sim.step(&bounds.sample(&mut rng)).unwrap();
    }
    sim
}

#[test]
fn clean_frames_round_trip_within_1_5_mm() {
    for seed in [1, 2, 3] {
        let mut sim = shuffled_tray(seed, 20);
        let mut perceiver = Perceiver::new(&sim.calibration(), &sim.tray_config());
        let perceived = perceiver.perceive(&[sim.render_clean()]).unwrap();
        let mae = perceived.mean_abs_error_mm(&sim.height_map());
        assert!(mae <= 1.5, "seed {seed}: {mae} mm");
        assert!(
            (0.8..0.98).contains(&perceived.observed_fraction()),
            "{}",
            perceived.observed_fraction()
        );
    }
}

#[test]
fn noisy_frames_fused_round_trip_within_3_mm_and_fusion_helps() {
    let mut sim = shuffled_tray(4, 20);
    let truth = sim.height_map();
    let mut perceiver = Perceiver::new(&sim.calibration(), &sim.tray_config());
    let frames: Vec<DepthFrame> = (0..4).map(|_| sim.render()).collect();
    let one = perceiver
        .perceive(&frames[..1])
        .unwrap()
        .mean_abs_error_mm(&truth);
    let fused = perceiver
        .perceive(&frames)
        .unwrap()
        .mean_abs_error_mm(&truth);
    assert!(fused <= 3.0, "{fused} mm");
    assert!(
        fused < one,
        "fusing 4 frames ({fused} mm) should beat one ({one} mm)"
    );
}

#[test]
fn occluded_cells_are_filled_and_the_divider_is_masked() {
    let mut sim = shuffled_tray(5, 0);
    let mut perceiver = Perceiver::new(&sim.calibration(), &sim.tray_config());
    let perceived = perceiver.perceive(&[sim.render_clean()]).unwrap();
    let map = &perceived.height_map;
    let truth = sim.height_map();
    let nx = map.width();
    let mut filled_error = 0.0;
    let mut filled = 0;
    for (k, (&observed, &divider)) in perceived
        .observed
        .iter()
        .zip(&perceived.divider)
        .enumerate()
    {
        if divider {
            assert_eq!(map.heights_mm()[k], 0.0);
            assert_eq!(k % nx, 32);
        } else if !observed {
            filled += 1;
            filled_error += f64::from((map.heights_mm()[k] - truth.heights_mm()[k]).abs());
        }
    }
    assert!(filled > 0, "the default camera should have occluded cells");
    // On the levelled start the filled cells inherit their neighbours' (equal) heights.
    assert!(
        filled_error / f64::from(filled) < 3.0,
        "{}",
        filled_error / f64::from(filled)
    );
}

#[test]
fn a_frame_of_the_wrong_shape_is_an_error_naming_both_shapes() {
    let sim = shuffled_tray(6, 0);
    let mut perceiver = Perceiver::new(&sim.calibration(), &sim.tray_config());
    let frame = DepthFrame {
        timestamp_ns: 0,
        width_px: 320,
        height_px: 240,
        depth_mm: vec![0; 320 * 240],
    };
    let error = perceiver.perceive(&[frame]).unwrap_err();
    assert!(matches!(error, PerceptionError::ShapeMismatch { .. }));
    assert!(
        error.to_string().contains("(320, 240)") && error.to_string().contains("(640, 480)"),
        "{error}"
    );
    let truncated = DepthFrame {
        timestamp_ns: 0,
        width_px: 640,
        height_px: 480,
        depth_mm: vec![0; 100],
    };
    assert!(matches!(
        perceiver.perceive(&[truncated]),
        Err(PerceptionError::BadLength { .. })
    ));
    assert_eq!(perceiver.perceive(&[]), Err(PerceptionError::NoFrames));
}
