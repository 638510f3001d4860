//! `scoopnet sim` end to end: the calibration against the particle world writes a config
//! every command accepts, scores it on held-out episodes, and resumes its collection.

use std::path::{Path, PathBuf};
use std::process::Command;

fn scoopnet(args: &[&str], out: &Path) -> String {
    let output = Command::new(env!("CARGO_BIN_EXE_scoopnet"))
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "scoopnet {args:?}: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8(output.stdout).unwrap()
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("scoopnet-sim-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn calibrating_against_the_particle_world_scores_held_out_episodes_and_resumes() {
    let out = temp("calibrate");
    let args = [
        "sim",
        "calibrate",
        "--episodes",
        "2",
        "--actions",
        "2",
        "--hold-out-every",
        "2",
        "--iterations",
        "2",
        "--population",
        "6",
        "--seed",
        "3",
    ];
    let printed = scoopnet(&args, &out);
    assert!(
        printed.contains("1-step L1 between the worlds"),
        "{printed}"
    );
    let config = scoopnet_world::SimConfig::from_toml_file(&out.join("calibrated.toml")).unwrap();
    config.validate().unwrap();
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("calibration.json")).unwrap()).unwrap();
    let held = &report["held_out"];
    assert_eq!(held["transitions"], 2, "episode 1 is held out: {held}");
    for key in ["no_change_mm", "default_mm", "calibrated_mm"] {
        let mm = held[key].as_f64().unwrap();
        assert!(mm.is_finite() && mm > 0.0, "{key} = {mm}");
    }
    assert!(report["grains"].as_u64().unwrap() > 2_000);
    assert!(out.join("example-0.png").exists());

    // A rerun reads the episodes back instead of running them again.
    let episode = out.join("transitions/episode-0000.json");
    let written = std::fs::metadata(&episode).unwrap().modified().unwrap();
    scoopnet(&args, &out);
    assert_eq!(
        std::fs::metadata(&episode).unwrap().modified().unwrap(),
        written
    );
    let again: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("calibration.json")).unwrap()).unwrap();
    assert_eq!(
        again["parameters"], report["parameters"],
        "same seed, same fit"
    );
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn data_collection_runs_on_the_particle_world_and_its_recordings_train() {
    let out = temp("collect");
    let printed = scoopnet(
        &[
            "collect",
            "--world",
            "particles",
            "--cells",
            "1",
            "--groups",
            "1",
            "--actions-per-episode",
            "2",
            "--candidates",
            "16",
            "--live-frames",
            "2",
            "--json",
        ],
        &out,
    );
    let report: serde_json::Value = serde_json::from_str(&printed).unwrap();
    assert_eq!(report["actions"], 4, "{report}");
    let files: Vec<PathBuf> = (0..2)
        .map(|e| out.join(format!("cell1/episode-{e:04}.mcap")))
        .collect();
    let dataset = scoopnet_recording::Dataset::load(&files).unwrap();
    assert_eq!(dataset.episodes.len(), 2);
    for episode in &dataset.episodes {
        assert_eq!(episode.transitions.len(), 2);
        let media = scoopnet_world::SimConfig::default()
            .media
            .initial_volume_cm3();
        for t in &episode.transitions {
            // The recorded states are the grains' bed, perceived: the tray's media, kept.
            for state in [&t.before, &t.after] {
                let ratio = state.volume_cm3() / media;
                assert!((0.9..1.05).contains(&ratio), "volume ratio {ratio}");
            }
        }
    }
    let _ = std::fs::remove_dir_all(&out);
}
