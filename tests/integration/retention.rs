//! Recordings under a disk budget, over real TCP: retention deletes old idle recordings and
//! keeps work, `/api/recordings` shows the budget, and a full budget stops recording and
//! acting (a clear 503) while the cells keep streaming.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

use app::wire::{GridFrame, GridKind};

use scoopnet_recording::{CellEvent, EventKind, Recorder, RecorderOptions};
use scoopnet_tests::{OPERATOR, TestServer, VIEWER};
use scoopnet_world::{CellId, TrayConfig};
use serde_json::json;

use tokio_tungstenite::tungstenite::Message;

use crate::server::{next, subscribe, wait_for};

/// A finished recording in `dir`, `hours_old` old, holding an event when `work`.
fn seed(dir: &Path, name: &str, work: bool, hours_old: u64) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let path = dir.join(name);
    let mut recorder = Recorder::create_new(
        &path,
        CellId(1),
        &TrayConfig::default(),
        RecorderOptions::default(),
    )
    .unwrap();
    if work {
        let event = CellEvent {
            kind: EventKind::GoalSet,
            episode: 0,
            by: Some("ada".into()),
            message: "goal set".into(),
        };
        recorder.event(&event, 1).unwrap();
    }
    recorder.finish().unwrap();
    let modified = SystemTime::now() - Duration::from_secs(hours_old * 3600);
    std::fs::File::options()
        .write(true)
        .open(&path)
        .unwrap()
        .set_modified(modified)
        .unwrap();
    path
}

#[tokio::test]
async fn old_idle_recordings_are_deleted_work_is_kept_and_the_budget_is_listed() {
    let mut seeded = Vec::new();
    let server = TestServer::start("retention", |config| {
        config.replay = vec![scoopnet_tests::fixture()];
        let dir = config.data_dir.join("recordings");
        seeded.push(seed(&dir, "cell1-1000-0.mcap", false, 30));
        seeded.push(seed(&dir, "cell1-2000-0.mcap", true, 30));
        seeded.push(seed(&dir, "cell1-3000-0.mcap", false, 2));
    })
    .await;
    let [old_idle, old_work, young_idle] = [&seeded[0], &seeded[1], &seeded[2]];
    let viewer = server.login(VIEWER).await;
    let listed = wait_for(&server, &viewer, "/api/recordings", "a sweep", |r| {
        r["usage"]["deleted_files"] == 1
    })
    .await;
    assert!(
        !old_idle.exists(),
        "an idle recording past a day is deleted"
    );
    assert!(old_work.exists(), "a recording with events is kept");
    assert!(young_idle.exists(), "an idle recording under a day is kept");
    let usage = &listed["usage"];
    assert_eq!(usage["budget_bytes"], 100_000_000_000u64);
    assert_eq!(usage["idle_keep_hours"], 24.0);
    assert_eq!(usage["full"], false);
    assert!(usage["work_files"].as_u64().unwrap() >= 1);
    let names: Vec<&str> = listed["files"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["name"].as_str().unwrap())
        .collect();
    assert!(!names.contains(&"cell1-1000-0.mcap"), "{names:?}");
    assert!(names.contains(&"cell1-2000-0.mcap"), "{names:?}");
    server.stop().await;
}

#[tokio::test]
async fn a_full_budget_stops_recording_and_acting_with_a_clear_error_and_the_cell_streams() {
    // A 200 kB budget, and 300 kB that retention may not delete: a recording with work, and a
    // file it cannot read (kept, to be safe: it may be a crashed recording).
    let server = TestServer::start("budget-full", |config| {
        config.cells = 1;
        config.recordings.budget_gb = 200e3 / 1e9;
        let dir = config.data_dir.join("recordings");
        seed(&dir, "cell1-2000-0.mcap", true, 1);
        std::fs::write(dir.join("cell1-2001-0.mcap"), vec![0u8; 300_000]).unwrap();
    })
    .await;
    let op = server.login(OPERATOR).await;
    let cell = wait_for(&server, &op, "/api/cells/1", "recording stopped", |c| {
        c["recording_stopped"].is_string()
    })
    .await;
    let reason = cell["recording_stopped"].as_str().unwrap();
    assert!(reason.contains("budget"), "{reason}");
    assert_eq!(cell["recording"], serde_json::Value::Null);

    let listed = server.get("/api/recordings", &op).await.json();
    assert_eq!(listed["usage"]["full"], true, "{listed}");

    let pile = json!({"kind": "pile", "x_cm": 12, "y_cm": 20, "sigma_cm": 4, "volume_cm3": 400});
    server.set_goal(1, &op, &pile).await;
    let action = json!({
        "start_x_cm": 40.0, "start_y_cm": 20.0, "start_angle_deg": 10.0,
        "end_x_cm": 50.0, "end_y_cm": 20.0, "end_angle_deg": 10.0,
        "roll_deg": 0.0, "dump_x_cm": 10.0, "dump_y_cm": 20.0
    });
    let refused = server
        .send(
            "POST",
            "/api/cells/1/execute",
            &op,
            &json!({"action": action}),
        )
        .await;
    assert_eq!(refused.status, 503, "{}", refused.text());
    let body = refused.json();
    assert_eq!(body["field"], "recording", "{body}");
    assert!(body["error"].as_str().unwrap().contains("not recording"));

    // The cell still streams: its live frames keep coming over the socket.
    let mut socket = server.ws(Some(&op), Some(&server.origin())).await.unwrap();
    subscribe(&mut socket, &[1], &[]).await;
    let deadline = Instant::now() + Duration::from_secs(1);
    let mut frames = 0;
    while Instant::now() < deadline {
        if let Message::Binary(bytes) = next(&mut socket).await {
            frames += usize::from(GridFrame::decode(&bytes).unwrap().kind == GridKind::HeightMap);
        }
    }
    assert!(
        frames >= 15,
        "{frames} live frames in 1 s while not recording"
    );
    server.stop().await;
}
