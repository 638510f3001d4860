//! Quick measurements while tuning: `cargo run --release -p scoopnet-particles --example probe`.
use scoopnet_particles::{ParticleConfig, ParticleSim, repose};
use scoopnet_world::{ScoopDump, SimConfig};

fn main() {
    let mut particles = ParticleConfig::default();
    if let Some(f) = std::env::args().nth(1) {
        particles.friction = f.parse().unwrap();
    }
    let t = std::time::Instant::now();
    let heap = repose::measure(&particles, 500, 1);
    println!("repose {heap:?} in {:.2}s", t.elapsed().as_secs_f64());
    let t = std::time::Instant::now();
    let mut sim = ParticleSim::new(SimConfig::default(), particles, 3);
    let map = sim.height_map();
    println!(
        "fill {:.2}s grains {:?} volume {:.0} cm3 (initial {:.0}), mean depth left {:.1} mm",
        t.elapsed().as_secs_f64(),
        sim.grain_balance(),
        map.volume_cm3(),
        SimConfig::default().media.initial_volume_cm3(),
        map.heights_mm()[..].iter().take(32).sum::<f32>() / 32.0
    );
    let action = ScoopDump {
        start_x_cm: 8.0, start_y_cm: 24.0, start_angle_deg: 30.0,
        end_x_cm: 24.0, end_y_cm: 24.0, end_angle_deg: 30.0,
        roll_deg: 0.0, dump_x_cm: 48.0, dump_y_cm: 24.0,
    };
    for k in 0..3 {
        let t = std::time::Instant::now();
        let out = sim.step(&action).unwrap();
        println!(
            "action {k}: {:.2}s scooped {:.1} dumped {:.1} pushed {:.1} spilled {:.1} balance {:?} volume {:.0}",
            t.elapsed().as_secs_f64(), out.scooped_cm3, out.dumped_cm3, out.pushed_cm3, out.spilled_cm3,
            sim.grain_balance(), out.after.volume_cm3()
        );
    }
}
