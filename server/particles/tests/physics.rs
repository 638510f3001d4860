//! The particle world's physics, measured: the angle of repose, mass through a scoop & dump,
//! what a scoop collects, walls and divider, determinism, and perception of a particle bed.

use scoopnet_particles::{ParticleConfig, ParticleSim, pour, repose};
use scoopnet_perception::Perceiver;
use scoopnet_world::{Cell, HeightMap, ScoopDump, SimConfig};

fn scoop(start_x: f64, end_x: f64, dump_x: f64) -> ScoopDump {
    ScoopDump {
        start_x_cm: start_x,
        start_y_cm: 24.0,
        start_angle_deg: 30.0,
        end_x_cm: end_x,
        end_y_cm: 24.0,
        end_angle_deg: 30.0,
        roll_deg: 0.0,
        dump_x_cm: dump_x,
        dump_y_cm: 24.0,
    }
}

#[test]
fn a_poured_heap_stands_at_the_angle_of_repose_of_beans() {
    // 1,500 beans: a heap of 500 is too few grains across for a steady reading.
    let heap = repose::measure(&ParticleConfig::default(), 1500, 1);
    eprintln!("{heap:?}");
    assert!(
        (28.0..=36.0).contains(&heap.angle_deg),
        "repose angle {:.1}°",
        heap.angle_deg
    );
    assert!(heap.heap_height_cm > 2.0, "{heap:?}");
}

#[test]
fn a_spoonful_poured_on_the_bare_floor_lands_within_6_cm_of_the_dump_point() {
    let pour = pour::one_spoonful(&SimConfig::default(), &ParticleConfig::default(), 2);
    eprintln!("{pour:?}");
    assert!(
        pour.volume_cm3 > 20.0,
        "a spoonful poured: {:.1} cm³",
        pour.volume_cm3
    );
    assert!(
        pour.within_6cm >= 0.8,
        "{:.0} % of the spoonful within 6 cm of the dump point (median {:.1} cm, 90 % within \
         {:.1} cm)",
        100.0 * pour.within_6cm,
        pour.median_cm,
        pour.p90_cm
    );
}

#[test]
fn twenty_spoonfuls_poured_at_one_point_make_a_cone_at_the_angle_of_repose() {
    let heap = pour::heap_of_spoonfuls(
        &SimConfig::default(),
        &ParticleConfig::default(),
        4,
        20,
        |_| {},
    );
    eprintln!("{heap:?}");
    assert!(
        heap.poured_cm3 > 20.0 * 20.0,
        "twenty spoonfuls poured {:.0} cm³",
        heap.poured_cm3
    );
    assert!(
        (28.0..=36.0).contains(&heap.cone.angle_deg),
        "the cone's flank stands at {:.1}° ({heap:?})",
        heap.cone.angle_deg
    );
    assert!(heap.cone.height_cm > 3.0, "{heap:?}");
}

#[test]
fn a_scoop_and_dump_moves_grains_keeps_every_one_and_never_through_a_wall() {
    let config = SimConfig::default();
    let tray = config.tray.clone();
    let mut sim = ParticleSim::new(config.clone(), ParticleConfig::default(), 3);
    let (grains, _, _, initial) = sim.grain_balance();
    assert_eq!(grains, initial);
    let before = sim.height_map();
    let right_half_cm3 = |map: &HeightMap| {
        let c = f64::from(map.cell_cm());
        let first_right = ((tray.divider_x_cm + tray.divider_thickness_cm) / c).ceil() as usize;
        let mut v = 0.0;
        for j in 0..map.height() {
            for i in first_right..map.width() {
                v += f64::from(map.get(i, j)) * c * c / 10.0;
            }
        }
        v
    };
    assert!(right_half_cm3(&before) < 1.0);
    // Into the empty half: the first scoop of a full bed. Grains far from the bowl's path and
    // the dump point sleep through it (out of the solver): most end exactly where they were,
    // where with every grain awake none would (a resting bed's grains rock by about 0.02 mm
    // per 0.1 s), and the media the bowl disturbs may wake and move some.
    let far = |p: &rapier3d::prelude::Vector| p.y > 40.0 && p.x < 20.0;
    let far_before: Vec<_> = sim.grains().grain_positions().filter(far).collect();
    let first = sim.step(&scoop(8.0, 24.0, 48.0)).unwrap();
    let after: Vec<_> = sim.grains().grain_positions().collect();
    let unmoved = far_before.iter().filter(|p| after.contains(p)).count();
    eprintln!("{unmoved} of {} grains far away unmoved", far_before.len());
    assert!(
        far_before.len() > 100,
        "{} grains far away",
        far_before.len()
    );
    assert!(
        unmoved * 2 >= far_before.len(),
        "resting grains far from the spoon slept through it: {unmoved} of {} unmoved",
        far_before.len()
    );
    assert_eq!(
        sim.grains().solver_states(),
        (initial, 0, 0),
        "between actions every grain is dynamic again"
    );
    eprintln!(
        "first scoop {:.1} cm³, spilled {:.1}, in the right half {:.1}",
        first.scooped_cm3,
        first.spilled_cm3,
        right_half_cm3(&first.after)
    );
    assert!(
        (20.0..=55.0).contains(&first.scooped_cm3),
        "a scoop of a full bed collects {:.1} cm³",
        first.scooped_cm3
    );
    assert!(
        right_half_cm3(&first.after) > 0.5 * first.dumped_cm3,
        "the dump landed in the empty half: {:.1} cm³ there of {:.1} dumped",
        right_half_cm3(&first.after),
        first.dumped_cm3
    );
    // A sweep into the divider, dumped back into the same half. Grains may go over it (the
    // pile against it rises, and a heaped load sheds as it is lifted next to it) but never
    // through it.
    let right_before = right_half_cm3(&first.after);
    let second = sim.step(&scoop(14.0, 31.5, 10.0)).unwrap();
    eprintln!(
        "into the divider: right half {right_before:.1} → {:.1} cm³, {} grains put back out of \
         walls",
        right_half_cm3(&second.after),
        sim.grains().corrections
    );
    assert_eq!(
        sim.grains().through_divider(),
        0,
        "no grain passed through the divider"
    );
    let (grains, spilled, in_spoon, initial) = sim.grain_balance();
    assert_eq!(
        grains + spilled + in_spoon,
        initial,
        "every grain accounted for"
    );
    // Every grain in the tray is inside its walls.
    let (lx, ly) = (tray.length_x_cm as f32, tray.width_y_cm as f32);
    for p in sim.grains().grain_positions() {
        assert!(
            p.x > -0.1 && p.x < lx + 0.1 && p.y > -0.1 && p.y < ly + 0.1 && p.z > -0.1,
            "a grain at {p:?} is through a wall or the floor"
        );
    }
    // The same seed, the same outcome.
    let mut again = ParticleSim::new(config, ParticleConfig::default(), 3);
    let repeat = again.step(&scoop(8.0, 24.0, 48.0)).unwrap();
    assert_eq!(repeat.after, first.after, "same seed, same outcome");
    assert_eq!(repeat.scooped_cm3, first.scooped_cm3);
}

#[test]
fn perception_reads_a_particle_bed_within_3_mm() {
    let mut sim = ParticleSim::new(SimConfig::default(), ParticleConfig::default(), 5);
    sim.step(&scoop(6.0, 22.0, 46.0)).unwrap();
    let truth = sim.height_map();
    let mut perceiver = Perceiver::new(&sim.calibration(), &sim.tray_config());
    let frames: Vec<_> = (0..4).map(|_| sim.depth_frame().unwrap()).collect();
    let perceived = perceiver.perceive(&frames).unwrap();
    let (mut sum, mut n) = (0.0, 0usize);
    for (k, (a, b)) in perceived
        .height_map
        .heights_mm()
        .iter()
        .zip(truth.heights_mm())
        .enumerate()
    {
        if !perceived.divider[k] {
            sum += f64::from((a - b).abs());
            n += 1;
        }
    }
    let mae = sum / n as f64;
    eprintln!("perception MAE {mae:.2} mm");
    assert!(
        mae <= 3.0,
        "perceived to {mae:.2} mm of the grains' surface"
    );
}
