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

/// Regression: a recording of a cell that never acted or previewed holds no state estimates,
/// and the replay scrubber said "loading" for ever. The server perceives its depth frames.
#[tokio::test]
async fn a_recording_without_state_estimates_replays_its_depth_frames_perceived() {
    use app::wire::{GRID_HEADER_BYTES, GridFrame, GridKind};
    use scoopnet_recording::{Recorder, RecorderOptions};
    use scoopnet_tests::{TestServer, VIEWER};
    use scoopnet_world::{SimConfig, Simulator};

    let config = SimConfig::default();
    let mut seeded = None;
    let server = TestServer::start("idle-replay", |serve| {
        serve.cells = 1;
        let dir = serve.data_dir.join("recordings");
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("cell1-1000-0.mcap");
        let mut sim = Simulator::new(config.clone(), 3);
        let options = RecorderOptions::default();
        let mut recorder = Recorder::create_new(&path, CellId(1), &config.tray, options).unwrap();
        recorder.calibration(&sim.calibration(), 0).unwrap();
        for k in 0..3u64 {
            let frame = sim.depth_frame().unwrap();
            recorder.depth(&frame, k * 500_000_000).unwrap();
        }
        recorder.finish().unwrap();
        seeded = Some(sim.height_map());
    })
    .await;
    let truth = seeded.unwrap();
    let viewer = server.login(VIEWER).await;
    let name = "cell1-1000-0.mcap";
    let estimates = server
        .get(&format!("/api/recordings/{name}/heightmaps"), &viewer)
        .await;
    assert_eq!(estimates.status, 200);
    assert!(estimates.body.is_empty(), "no state estimates in it");

    let perceived = server
        .get(&format!("/api/recordings/{name}/perceived"), &viewer)
        .await;
    assert_eq!(perceived.status, 200);
    let size = GRID_HEADER_BYTES + truth.width() * truth.height() * 4;
    assert_eq!(
        perceived.body.len(),
        3 * size,
        "one height-map per depth frame"
    );
    for (k, chunk) in perceived.body.chunks(size).enumerate() {
        let frame = GridFrame::decode(chunk).unwrap();
        assert_eq!((frame.kind, frame.seq), (GridKind::HeightMap, k as u64));
        let app::wire::GridValues::F32(values) = frame.values else {
            panic!("heights are f32")
        };
        let mae = values
            .iter()
            .zip(truth.heights_mm())
            .map(|(a, b)| f64::from((a - b).abs()))
            .sum::<f64>()
            / values.len() as f64;
        assert!(mae < 1.0, "frame {k}: perceived to {mae:.2} mm of the bed");
    }
    // A file that is no recording is refused by name.
    let bogus = server
        .get("/api/recordings/nothing-here.mcap/perceived", &viewer)
        .await;
    assert_eq!(bogus.status, 404, "{}", bogus.text());
    server.stop().await;
}
