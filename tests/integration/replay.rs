//! The checked-in recording (`tests/fixtures/cell1-sim-seed7.mcap`) replayed through the
//! engine: its depth frames through perception, its transitions as a dataset.

use std::path::PathBuf;

use scoopnet_perception::Perceiver;
use scoopnet_recording::{
    CellMessage, Dataset, Pacing, RecordingReader, ReplayCell, Topic, inspect,
};
use scoopnet_world::{Cell, CellError, CellId, DepthFrame};

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/cell1-sim-seed7.mcap")
}

#[test]
fn the_fixture_is_complete_and_has_every_topic() {
    let summary = inspect(&fixture()).unwrap();
    assert!(summary.complete);
    let topics: Vec<&str> = summary.topics.iter().map(|t| t.topic.as_str()).collect();
    for topic in [
        "/cell1/depth",
        "/cell1/camera_info",
        "/cell1/tf",
        "/cell1/heightmap",
        "/cell1/heightmap/after_scoop",
        "/cell1/goal",
        "/cell1/prediction/heuristic",
        "/cell1/action",
        "/cell1/events",
    ] {
        assert!(topics.contains(&topic), "{topic} missing from {topics:?}");
    }
    assert_eq!(summary.episodes.len(), 2);
    assert!(summary.episodes.iter().all(|e| e.ended && e.actions == 2));
}

/// Replaying the recorded depth frames through perception reproduces every recorded state
/// estimate exactly: the replay feeds perception what the camera fed it.
#[test]
fn replayed_depth_frames_reproduce_the_recorded_state_estimates() {
    let path = fixture();
    let mut replay = ReplayCell::open(&path, None, Pacing::AsFastAsPossible).unwrap();
    let mut perceiver = Perceiver::new(&replay.calibration(), &replay.tray_config());

    // The recorded estimates, and how many depth frames preceded each.
    let mut recorded = Vec::new();
    let mut frames_before = 0usize;
    for raw in RecordingReader::open(&path).unwrap() {
        let raw = raw.unwrap();
        match raw.topic() {
            Some((CellId(1), Topic::Depth)) => frames_before += 1,
            Some((CellId(1), Topic::HeightMap)) => match raw.decode(&path).unwrap().1 {
                CellMessage::HeightMap(map) => recorded.push((frames_before, map)),
                _ => unreachable!(),
            },
            _ => {}
        }
    }
    assert_eq!(recorded.len(), 6);

    let mut frames: Vec<DepthFrame> = Vec::new();
    for (count, map) in &recorded {
        while frames.len() < *count {
            frames.push(replay.depth_frame().unwrap());
        }
        // Each estimate fuses the 3 frames recorded just before it.
        let fused = perceiver.perceive(&frames[count - 3..*count]).unwrap();
        assert_eq!(&fused.height_map, map);
    }
    assert_eq!(replay.frames_served() as usize, recorded.last().unwrap().0);
}

#[test]
fn a_replay_serves_the_recorded_actions_then_runs_out() {
    let mut replay = ReplayCell::open(&fixture(), None, Pacing::AsFastAsPossible).unwrap();
    let dataset = Dataset::load(&[fixture()]).unwrap();
    let recorded: Vec<_> = dataset.transitions().map(|t| t.action).collect();
    for action in &recorded {
        let executed = replay.execute(action).unwrap();
        assert_eq!(&executed.action, action);
        assert!(executed.truth.is_none());
    }
    assert!(matches!(
        replay.execute(&recorded[0]),
        Err(CellError::Exhausted)
    ));
}

#[test]
fn the_dataset_reader_yields_whole_transitions_by_episode() {
    let dataset = Dataset::load(&[fixture()]).unwrap();
    assert_eq!(dataset.episodes.len(), 2);
    assert_eq!(dataset.len(), 4);
    for episode in &dataset.episodes {
        assert!(episode.initial.is_some());
        for (k, t) in episode.transitions.iter().enumerate() {
            assert_eq!(t.index as usize, k);
            assert!(t.after_scoop.is_some() && t.goal.is_some());
            // The action moved media: the state after it differs from the state before.
            assert!(t.before.mean_abs_diff_mm(&t.after) > 0.0);
        }
    }
    // Consecutive transitions chain: one's next state is the next one's start.
    let e = &dataset.episodes[0];
    assert_eq!(e.transitions[0].after, e.transitions[1].before);
    let split = dataset.split(0.5, 0.5, 1);
    assert_eq!(
        split.test.len() + split.validation.len() + split.train.len(),
        2
    );
    assert_eq!(split, dataset.split(0.5, 0.5, 1));
}

#[test]
fn real_time_replay_keeps_the_recorded_pace() {
    let mut replay = ReplayCell::open(&fixture(), None, Pacing::RealTime).unwrap();
    let first = replay.depth_frame().unwrap();
    let started = std::time::Instant::now();
    let mut last = first.clone();
    for _ in 0..5 {
        last = replay.depth_frame().unwrap();
    }
    let recorded_s = (last.timestamp_ns - first.timestamp_ns) as f64 / 1e9;
    let waited_s = started.elapsed().as_secs_f64();
    assert!(recorded_s > 0.05, "frames {recorded_s} s apart");
    assert!(
        waited_s >= recorded_s * 0.95,
        "waited {waited_s} s for {recorded_s} s of frames"
    );
}
