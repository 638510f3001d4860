//! Write → read round trips, crash safety, recovery and damaged input.

use std::path::{Path, PathBuf};

use proptest::prelude::*;
use scoopnet_recording::{
    ActionRecord, CellEvent, CellMessage, Ending, EventKind, Recorder, RecorderOptions,
    RecordingError, RecordingReader, Topic, inspect, recover,
};
use scoopnet_world::{
    ActionBounds, Cell, CellId, Goal, Half, HeightMap, Region, SimConfig, SimRng, Simulator,
    TrayGrid,
};

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("scoopnet-recording-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

struct Written {
    messages: Vec<(u64, CellMessage)>,
}

/// Writes one of every message kind for cell 2, in time order.
fn write_sample(path: &Path, actions: usize) -> Written {
    let config = SimConfig::default();
    let mut sim = Simulator::new(config.clone(), 7);
    let bounds = ActionBounds::for_config(&config);
    let mut rng = SimRng::seed_from_u64(3);
    let mut recorder =
        Recorder::create(path, CellId(2), &config.tray, RecorderOptions::default()).unwrap();
    let mut messages = Vec::new();
    let calibration = sim.calibration();
    recorder.calibration(&calibration, 1_000).unwrap();
    messages.push((
        1_000,
        CellMessage::CameraInfo(scoopnet_recording::messages::CameraInfo::of(&calibration)),
    ));
    messages.push((1_000, CellMessage::Tf(calibration.tray_from_camera)));
    let event = CellEvent {
        kind: EventKind::EpisodeStart,
        episode: 0,
        by: None,
        message: "start".into(),
    };
    recorder.event(&event, 1_500).unwrap();
    messages.push((1_500, CellMessage::Event(event)));
    let mut goal = HeightMap::zeros(64, 48, 1.0);
    goal.set(40, 20, 12.5);
    let region = Region::half(&TrayGrid::new(&config.tray), Half::Right);
    recorder
        .goal(&Goal::new(goal.clone(), region.clone()), 1_600)
        .unwrap();
    messages.push((1_600, CellMessage::Goal(goal)));
    messages.push((1_600, CellMessage::GoalRegion(region)));
    let mut t = 2_000;
    for index in 0..actions {
        let frame = sim.render();
        recorder.depth(&frame, t).unwrap();
        let mut frame = frame;
        frame.timestamp_ns = t;
        messages.push((t, CellMessage::Depth(frame)));
        let map = sim.height_map();
        recorder.height_map(&map, t).unwrap();
        messages.push((t, CellMessage::HeightMap(map.clone())));
        recorder.prediction("heuristic", &map, t).unwrap();
        messages.push((
            t,
            CellMessage::Prediction {
                model: "heuristic".into(),
                map,
            },
        ));
        let action = ActionRecord {
            episode: 0,
            index: index as u32,
            action: bounds.sample(&mut rng),
            model: "heuristic".into(),
            error_before_mm: Some(3.25),
            predicted_error_mm: None,
            proposer: (index % 2 == 0).then(|| "guided".into()),
        };
        recorder.action(&action, t).unwrap();
        messages.push((t, CellMessage::Action(action.clone())));
        let outcome = sim.step(&action.action).unwrap();
        recorder.after_scoop(&outcome.after_scoop, t + 10).unwrap();
        messages.push((t + 10, CellMessage::AfterScoop(outcome.after_scoop)));
        recorder.close_chunk().unwrap();
        t += 1_000_000;
    }
    recorder.finish().unwrap();
    Written { messages }
}

fn read_all(path: &Path) -> (Vec<(u64, CellMessage)>, Option<Ending>) {
    let mut reader = RecordingReader::open(path).unwrap();
    let mut out = Vec::new();
    for raw in &mut reader {
        let raw = raw.unwrap();
        let (cell, message) = raw.decode(path).unwrap();
        assert_eq!(cell, CellId(2));
        out.push((raw.log_time_ns, message));
    }
    (out, reader.ending().cloned())
}

#[test]
fn every_message_reads_back_equal_field_by_field() {
    let path = temp("roundtrip.mcap");
    let written = write_sample(&path, 3);
    let (read, ending) = read_all(&path);
    assert_eq!(ending, Some(Ending::Complete));
    assert_eq!(read.len(), written.messages.len());
    for ((tw, w), (tr, r)) in written.messages.iter().zip(&read) {
        assert_eq!(tw, tr);
        match (w, r) {
            // The pose goes through a quaternion: equal to rounding.
            (CellMessage::Tf(a), CellMessage::Tf(b)) => {
                for i in 0..3 {
                    for j in 0..3 {
                        assert!((a.rotation[i][j] - b.rotation[i][j]).abs() < 1e-9);
                    }
                }
                assert!((a.translation_cm.x - b.translation_cm.x).abs() < 1e-9);
            }
            (a, b) => assert_eq!(a, b),
        }
    }
    let summary = inspect(&path).unwrap();
    assert!(summary.complete);
    let depth = summary
        .topics
        .iter()
        .find(|t| t.topic == "/cell2/depth")
        .unwrap();
    assert_eq!(
        (depth.schema_name.as_str(), depth.messages),
        ("foxglove.RawImage", 3)
    );
    assert_eq!(summary.episodes.len(), 1);
    assert_eq!(summary.episodes[0].actions, 3);
}

#[test]
fn the_same_input_writes_the_same_bytes() {
    let (a, b) = (temp("same-a.mcap"), temp("same-b.mcap"));
    write_sample(&a, 2);
    write_sample(&b, 2);
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
}

#[test]
fn an_unfinished_file_is_readable_up_to_its_last_closed_chunk_and_recovers() {
    let config = SimConfig::default();
    let path = temp("unfinished.mcap");
    let snapshot = temp("unfinished-snapshot.mcap");
    let mut recorder =
        Recorder::create(&path, CellId(1), &config.tray, RecorderOptions::default()).unwrap();
    let map = HeightMap::zeros(64, 48, 1.0);
    for k in 0..5 {
        recorder.height_map(&map, k * 100).unwrap();
    }
    recorder.close_chunk().unwrap();
    recorder.height_map(&map, 999).unwrap(); // in the open chunk: lost in a crash
    // What a kill -9 leaves: the file as it is on disk now.
    std::fs::copy(&path, &snapshot).unwrap();
    drop(recorder);

    let mut reader = RecordingReader::open(&snapshot).unwrap();
    let count = (&mut reader).inspect(|m| assert!(m.is_ok())).count();
    assert_eq!(count, 5);
    assert!(matches!(reader.ending(), Some(Ending::Unfinished { .. })));
    assert!(!inspect(&snapshot).unwrap().complete);

    let recovered = temp("recovered.mcap");
    let report = recover(&snapshot, &recovered).unwrap();
    assert_eq!((report.messages, report.input.as_str()), (5, "unfinished"));
    let summary = inspect(&recovered).unwrap();
    assert!(summary.complete);
    assert_eq!(summary.messages, 5);
    // The recovered file keeps the tray metadata, so it can still be replayed.
    let mut reader = RecordingReader::open(&recovered).unwrap();
    assert!(reader.read_metadata().unwrap().tray_json.is_some());
}

#[test]
fn a_foreign_file_is_refused_by_name() {
    let path = temp("foreign.mcap");
    std::fs::write(&path, b"\x89PNG\r\n\x1a\n not an mcap file at all").unwrap();
    let err = RecordingReader::open(&path).err().unwrap();
    assert!(matches!(err, RecordingError::NotMcap { .. }));
    assert!(err.to_string().contains("foreign.mcap"), "{err}");
}

#[test]
fn a_truncated_file_names_the_offset() {
    let path = temp("truncate-src.mcap");
    write_sample(&path, 2);
    let bytes = std::fs::read(&path).unwrap();
    let cut = temp("truncated.mcap");
    // Cut inside the last chunk: an error at that chunk's offset, after its predecessors.
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let mut reader = RecordingReader::open(&cut).unwrap();
    let mut good = 0;
    let mut error = None;
    for m in &mut reader {
        match m {
            Ok(_) => good += 1,
            Err(e) => error = Some(e),
        }
    }
    let error = error.expect("damage is reported");
    let text = error.to_string();
    assert!(
        text.contains("truncated.mcap") && text.contains("offset"),
        "{text}"
    );
    assert!(good > 0);
    let report = recover(&cut, &temp("truncated-recovered.mcap")).unwrap();
    assert_eq!(report.input, "damaged");
    assert_eq!(report.messages, good);
}

#[test]
fn topics_carry_foxglove_schema_names() {
    let path = temp("schemas.mcap");
    write_sample(&path, 1);
    let summary = inspect(&path).unwrap();
    for t in &summary.topics {
        let (_, topic) = Topic::parse(&t.topic).unwrap();
        let expected = topic.schema();
        assert_eq!(t.schema_name, expected.name, "{}", t.topic);
        assert_eq!(t.message_encoding, expected.message_encoding, "{}", t.topic);
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 64,
        rng_seed: proptest::test_runner::RngSeed::Fixed(2024),
        ..ProptestConfig::default()
    })]

    /// Random damage to a real recording: every reader entry point returns (an error or a
    /// result), never panics, and errors name the file.
    #[test]
    fn damaged_recordings_never_panic(
        cut in 0.0f64..1.0,
        flips in prop::collection::vec((0.0f64..1.0, any::<u8>()), 0..6),
        truncate in any::<bool>(),
    ) {
        let source = temp("fuzz-src.mcap");
        if !source.exists() {
            write_sample(&source, 2);
        }
        let mut bytes = std::fs::read(&source).unwrap();
        for (at, value) in flips {
            let i = ((bytes.len() - 1) as f64 * at) as usize;
            bytes[i] ^= value | 1;
        }
        if truncate {
            bytes.truncate((bytes.len() as f64 * cut) as usize);
        }
        let path = temp(&format!("fuzz-{}.mcap", std::thread::current().name().unwrap_or("t").replace("::", "-")));
        std::fs::write(&path, &bytes).unwrap();
        match RecordingReader::open(&path) {
            Err(e) => prop_assert!(e.to_string().contains("fuzz-")),
            Ok(reader) => {
                for m in reader {
                    match m {
                        Ok(raw) => { let _ = raw.decode(&path); }
                        Err(e) => prop_assert!(e.to_string().contains("fuzz-")),
                    }
                }
            }
        }
        if let Err(e) = inspect(&path) {
            prop_assert!(e.to_string().contains("fuzz-"));
        }
        let _ = recover(&path, &temp("fuzz-out.mcap"));
    }
}
