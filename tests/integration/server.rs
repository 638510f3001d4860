//! The server end to end over TCP: replayed cells streaming what perception makes of the
//! recording, logins and roles, bad input, previews and runs, and a cell that panics.

use std::time::{Duration, Instant};

use app::wire::{ClientMessage, GridFrame, GridKind, GridValues, ServerMessage};
use futures_util::{SinkExt, StreamExt};
use scoopnet_perception::Perceiver;
use scoopnet_recording::{Pacing, ReplayCell, inspect};
use scoopnet_tests::{OPERATOR, Socket, TestServer, VIEWER, fixture};
use scoopnet_world::{Cell, CellError};
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;

/// Every single-frame height-map perception makes of the fixture's depth frames, in order.
pub(crate) fn perceived_fixture() -> Vec<Vec<f32>> {
    let mut replay = ReplayCell::open(&fixture(), None, Pacing::AsFastAsPossible).unwrap();
    let mut perceiver = Perceiver::new(&replay.calibration(), &replay.tray_config());
    let mut maps = Vec::new();
    loop {
        match replay.depth_frame() {
            Ok(frame) => maps.push(perceiver.perceive(&[frame]).unwrap().height_map.into_vec()),
            Err(CellError::Exhausted) => return maps,
            Err(e) => panic!("{e}"),
        }
    }
}

pub(crate) async fn subscribe(socket: &mut Socket, cells: &[u8], depth: &[u8]) {
    let message = ClientMessage::Subscribe {
        cells: cells.to_vec(),
        depth: depth.to_vec(),
    };
    socket
        .send(Message::Text(message.to_json().into()))
        .await
        .unwrap();
}

/// The next message within 5 s.
pub(crate) async fn next(socket: &mut Socket) -> Message {
    tokio::time::timeout(Duration::from_secs(5), socket.next())
        .await
        .expect("a message within 5 s")
        .expect("socket open")
        .expect("a valid frame")
}

#[tokio::test]
async fn replayed_height_maps_reach_the_socket_exactly_as_perception_makes_them() {
    let expected = perceived_fixture();
    let server = TestServer::replaying("ws-frames", 2).await;
    let cookie = server.login(VIEWER).await;
    let mut socket = server.ws(Some(&cookie), None).await.unwrap();
    subscribe(&mut socket, &[1, 2], &[1]).await;

    let (mut maps, mut depth, mut infos) = (Vec::new(), 0, [0; 2]);
    let mut cell2_frames = 0;
    while maps.len() < 40 || depth < 5 || cell2_frames < 5 || infos.contains(&0) {
        match next(&mut socket).await {
            Message::Binary(bytes) => {
                let frame = GridFrame::decode(&bytes).unwrap();
                match (frame.kind, frame.cell) {
                    (GridKind::HeightMap, 1) => maps.push(frame),
                    (GridKind::HeightMap, 2) => cell2_frames += 1,
                    (GridKind::Depth, 1) => {
                        assert_eq!((frame.width, frame.height), (160, 120));
                        depth += 1;
                    }
                    (kind, cell) => panic!("unexpected {kind:?} frame for cell {cell}"),
                }
            }
            Message::Text(text) => {
                if let ServerMessage::Cell(info) = ServerMessage::from_json(&text).unwrap() {
                    infos[usize::from(info.cell) - 1] += 1;
                    assert!(info.source.starts_with("replay of"), "{}", info.source);
                    assert!(!info.can_act);
                }
            }
            _ => {}
        }
    }
    // Each map is one of perception's, in the recording's order (the replay loops).
    let mut at = 0;
    let mut matched = 0;
    for frame in &maps {
        let GridValues::F32(values) = &frame.values else {
            panic!("height-maps are f32")
        };
        assert_eq!(frame.cell_cm, 1.0);
        assert!(
            frame.captured_us > 1_700_000_000_000_000,
            "a wall-clock capture time"
        );
        let found = (at..expected.len())
            .chain(0..at)
            .find(|&k| expected[k] == *values)
            .unwrap_or_else(|| panic!("frame {} matches no perceived map", frame.seq));
        at = found;
        matched += 1;
    }
    assert_eq!(matched, maps.len());
    // Sequence numbers only grow (a viewer that keeps up may still skip some).
    assert!(maps.windows(2).all(|w| w[1].seq > w[0].seq));
    server.stop().await;
}

#[tokio::test]
async fn logins_roles_and_origins_are_enforced() {
    let server = TestServer::simulated("auth", 1).await;

    // Without a session: 401 for the API and for the socket.
    let response = server.request("GET", "/api/cells", None, None).await;
    assert_eq!(response.status, 401);
    assert_eq!(response.json()["field"], "session");
    assert!(
        server.ws(None, None).await.is_err(),
        "no socket without a login"
    );

    // A wrong password is refused, naming the password.
    let wrong = json!({"username": OPERATOR.0, "password": "not the password"}).to_string();
    let response = server
        .request("POST", "/api/login", None, Some(&wrong))
        .await;
    assert_eq!(response.status, 401);
    assert_eq!(response.json()["field"], "password");

    // The session cookie is HttpOnly and SameSite=Strict.
    let login = json!({"username": OPERATOR.0, "password": OPERATOR.1}).to_string();
    let response = server
        .request("POST", "/api/login", None, Some(&login))
        .await;
    let cookie = response.header("set-cookie").unwrap();
    assert!(
        cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"),
        "{cookie}"
    );
    let operator = cookie.split(';').next().unwrap().to_owned();
    let viewer = server.login(VIEWER).await;
    assert_eq!(
        server.get("/api/me", &viewer).await.json()["role"],
        "viewer"
    );

    // A viewer sees the cells but cannot approve (or propose) a run.
    assert_eq!(server.get("/api/cells", &viewer).await.status, 200);
    let proposal = json!({"cell": 1, "model": "heuristic", "actions": 3});
    let response = server.send("POST", "/api/runs", &viewer, &proposal).await;
    assert_eq!(response.status, 403);
    assert_eq!(response.json()["field"], "role");
    // A run for a cell without a goal is refused at once, with the reason.
    let response = server.send("POST", "/api/runs", &operator, &proposal).await;
    assert_eq!(response.status, 409, "{}", response.text());
    assert_eq!(response.json()["field"], "goal");
    assert!(
        response.text().contains("cell 1 has no goal"),
        "{}",
        response.text()
    );
    let pile = json!({"kind": "pile", "x_cm": 48, "y_cm": 20, "sigma_cm": 4, "volume_cm3": 400});
    let proposal =
        json!({"cell": 1, "model": "heuristic", "actions": 3, "goal": pile, "goal_name": "a pile"});
    let run = server.send("POST", "/api/runs", &operator, &proposal).await;
    assert_eq!(run.status, 200, "{}", run.text());
    let id = run.json()["id"].as_u64().unwrap();
    let goal = run.json()["goal"].as_str().unwrap().to_owned();
    assert!(
        goal.starts_with("saved goal \u{201c}a pile\u{201d} (pile at (48, 20) cm"),
        "{goal}"
    );
    let response = server
        .send(
            "POST",
            &format!("/api/runs/{id}/approve"),
            &viewer,
            &json!({}),
        )
        .await;
    assert_eq!(response.status, 403);
    assert_eq!(
        server.get(&format!("/api/runs/{id}"), &viewer).await.json()["state"],
        "proposed"
    );

    // A cross-origin POST is refused even with an operator's cookie; so is a socket.
    let evil = [
        ("cookie", operator.as_str()),
        ("origin", "http://evil.example"),
    ];
    let response = scoopnet_tests::http(
        server.addr,
        "POST",
        &format!("/api/runs/{id}/approve"),
        &evil,
        Some(b"{}"),
    )
    .await;
    assert_eq!(response.status, 403);
    assert_eq!(response.json()["field"], "origin");
    assert!(
        server
            .ws(Some(&operator), Some("http://evil.example"))
            .await
            .is_err()
    );
    assert!(
        server
            .ws(Some(&operator), Some(&server.origin()))
            .await
            .is_ok()
    );

    // Logging out ends the session.
    let response = server
        .request("POST", "/api/logout", Some(&viewer), Some("{}"))
        .await;
    assert_eq!(response.status, 204);
    assert_eq!(server.get("/api/cells", &viewer).await.status, 401);

    // Logins are rate-limited per account name after 5 failures.
    let wrong = json!({"username": VIEWER.0, "password": "guess guess guess"}).to_string();
    for _ in 0..5 {
        let response = server
            .request("POST", "/api/login", None, Some(&wrong))
            .await;
        assert_eq!(response.status, 401);
    }
    let right = json!({"username": VIEWER.0, "password": VIEWER.1}).to_string();
    let response = server
        .request("POST", "/api/login", None, Some(&right))
        .await;
    assert_eq!(response.status, 429, "even the right password waits");
    assert!(response.header("retry-after").is_some());
    server.stop().await;
}

#[tokio::test]
async fn bad_input_is_refused_naming_the_field_and_changes_nothing() {
    let server = TestServer::simulated("bad-input", 1).await;
    let op = server.login(OPERATOR).await;
    let refused = |response: scoopnet_tests::HttpResponse, status: u16, field: &str| {
        assert_eq!(response.status, status, "{}", response.text());
        let body = response.json();
        assert_eq!(body["field"], field, "{body}");
        assert!(body["error"].as_str().is_some_and(|e| !e.is_empty()));
    };
    let goal_path = "/api/cells/1/goal";

    let malformed = server
        .request(
            "PUT",
            goal_path,
            Some(&op),
            Some("{\"kind\": \"pile\", \"x_cm\": "),
        )
        .await;
    assert_eq!(malformed.status, 400);
    let bad_type =
        json!({"kind": "pile", "x_cm": "left", "y_cm": 1, "sigma_cm": 1, "volume_cm3": 1});
    refused(
        server.send("PUT", goal_path, &op, &bad_type).await,
        400,
        "x_cm",
    );
    let wrong_shape = json!({"kind": "grid", "width": 3, "height": 2, "cell_cm": 1.0, "heights_mm": [0, 0, 0, 0, 0, 0]});
    let response = server.send("PUT", goal_path, &op, &wrong_shape).await;
    assert_eq!(response.status, 422);
    assert!(
        response.json()["field"]
            .as_str()
            .unwrap()
            .starts_with("goal."),
        "{}",
        response.text()
    );
    // A valid goal gives the grid's shape; a negative height in it is refused.
    let pile = json!({"kind": "pile", "x_cm": 12, "y_cm": 20, "sigma_cm": 4, "volume_cm3": 400});
    assert_eq!(server.send("PUT", goal_path, &op, &pile).await.status, 200);
    let goal = server.get(goal_path, &op).await.json()["goal"].clone();
    let (width, height) = (
        goal["width"].as_u64().unwrap() as usize,
        goal["height"].as_u64().unwrap() as usize,
    );
    let mut heights = vec![json!(0.0); width * height];
    heights[5] = json!(-3.0);
    let negative = json!({"kind": "grid", "width": width, "height": height, "cell_cm": 1.0, "heights_mm": heights});
    let response = server.send("PUT", goal_path, &op, &negative).await;
    assert_eq!(response.status, 422, "{}", response.text());
    assert!(
        response.json()["field"]
            .as_str()
            .unwrap()
            .starts_with("goal.")
    );
    let flat_pile =
        json!({"kind": "pile", "x_cm": 10, "y_cm": 10, "sigma_cm": 0, "volume_cm3": 100});
    let response = server.send("PUT", goal_path, &op, &flat_pile).await;
    assert_eq!(response.status, 422, "{}", response.text());
    let huge = format!(
        "{{\"kind\": \"glyph\", \"text\": \"{}\"}}",
        "G".repeat(2 << 20)
    );
    refused(
        server
            .request("PUT", goal_path, Some(&op), Some(&huge))
            .await,
        413,
        "body",
    );
    refused(
        server
            .send("PUT", "/api/cells/9/goal", &op, &flat_pile)
            .await,
        404,
        "cell",
    );

    // Bad actions and CEM settings.
    let mut action = json!({
        "start_x_cm": 40.0, "start_y_cm": 20.0, "start_angle_deg": 10.0,
        "end_x_cm": 50.0, "end_y_cm": 20.0, "end_angle_deg": 10.0,
        "roll_deg": 0.0, "dump_x_cm": 10.0, "dump_y_cm": 20.0
    });
    action["start_x_cm"] = json!(999.0);
    refused(
        server
            .send(
                "POST",
                "/api/cells/1/execute",
                &op,
                &json!({"action": action}),
            )
            .await,
        422,
        "action.start_x_cm",
    );
    refused(
        server
            .send(
                "POST",
                "/api/cells/1/execute",
                &op,
                &json!({"action": {"start_x_cm": 1.0}}),
            )
            .await,
        400,
        "action",
    );
    let zero = json!({"model": "heuristic", "cem": {"candidates": 0}});
    refused(
        server
            .send("POST", "/api/cells/1/preview", &op, &zero)
            .await,
        422,
        "cem.candidates",
    );
    let unknown = json!({"model": "crystal-ball"});
    refused(
        server
            .send("POST", "/api/cells/1/preview", &op, &unknown)
            .await,
        422,
        "model",
    );
    let long_run = json!({"cell": 1, "model": "heuristic", "actions": 0});
    refused(
        server.send("POST", "/api/runs", &op, &long_run).await,
        422,
        "actions",
    );

    // Nothing was half-applied: one goal set (the valid one), no action, no run.
    let after = server.get("/api/cells/1", &op).await.json();
    assert_eq!(after["goal_seq"], 1);
    assert_eq!(server.get(goal_path, &op).await.json()["goal"], goal);
    assert_eq!(after["actions"], 0);
    assert_eq!(after["status"]["state"], "idle");
    assert_eq!(
        server
            .get("/api/runs", &op)
            .await
            .json()
            .as_array()
            .unwrap()
            .len(),
        0
    );

    // A websocket message over the limit closes that socket with 1009; a bad one does not.
    let mut socket = server.ws(Some(&op), None).await.unwrap();
    socket
        .send(Message::Text(
            "{\"type\": \"subscribe\", \"cells\": [1], \"depth\": [2]}".into(),
        ))
        .await
        .unwrap();
    let error = loop {
        if let Message::Text(text) = next(&mut socket).await
            && let ServerMessage::Error { message } = ServerMessage::from_json(&text).unwrap()
        {
            break message;
        }
    };
    assert!(error.contains("subscribe.depth"), "{error}");
    socket
        .send(Message::Text("x".repeat(100_000).into()))
        .await
        .unwrap();
    let close = loop {
        match socket.next().await {
            Some(Ok(Message::Close(frame))) => break frame,
            Some(Ok(_)) => continue,
            other => panic!("expected a close frame, got {other:?}"),
        }
    };
    assert_eq!(u16::from(close.expect("a close frame").code), 1009);
    server.stop().await;
}

pub(crate) async fn wait_for(
    server: &TestServer,
    cookie: &str,
    path: &str,
    what: &str,
    ok: impl Fn(&Value) -> bool,
) -> Value {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let value = server.get(path, cookie).await.json();
        if ok(&value) {
            return value;
        }
        assert!(
            Instant::now() < deadline,
            "timed out waiting for {what}: {value}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test]
async fn a_panicking_cell_is_contained_keeps_its_recording_and_restarts() {
    let server = TestServer::start("panic", |config| {
        config.replay = vec![fixture(); 2];
        config.fault_injection = true;
    })
    .await;
    let op = server.login(OPERATOR).await;
    let mut socket = server.ws(Some(&op), None).await.unwrap();
    subscribe(&mut socket, &[1], &[]).await;
    let started = wait_for(&server, &op, "/api/cells/2", "cell 2 recording", |c| {
        c["recording"].is_string()
    })
    .await;
    let first_recording = started["recording"].as_str().unwrap().to_owned();

    assert_eq!(
        server
            .send("POST", "/api/cells/2/fault", &op, &json!({}))
            .await
            .status,
        202
    );
    let failed = wait_for(&server, &op, "/api/cells/2", "cell 2 in error", |c| {
        c["status"]["state"] == "error"
    })
    .await;
    assert!(
        failed["status"]["message"]
            .as_str()
            .unwrap()
            .contains("fault injection"),
        "{failed}"
    );

    // Cell 1 keeps streaming: fresh frames for a second after the failure.
    let deadline = Instant::now() + Duration::from_secs(1);
    let mut seqs = Vec::new();
    while Instant::now() < deadline {
        if let Message::Binary(bytes) = next(&mut socket).await {
            seqs.push(GridFrame::decode(&bytes).unwrap().seq);
        }
    }
    assert!(
        seqs.len() >= 15,
        "cell 1 sent {} frames in the second after cell 2 failed",
        seqs.len()
    );
    assert_eq!(
        server.get("/api/cells/1", &op).await.json()["status"]["state"],
        "idle"
    );

    // Cell 2's recording was finished with the error in it.
    let path = server.dir.join("data/recordings").join(&first_recording);
    let summary = inspect(&path).unwrap();
    assert!(summary.complete, "the failed cell's recording is finished");

    // An error state refuses work until a restart, which starts a new recording.
    let pile = json!({"kind": "pile", "x_cm": 12, "y_cm": 20, "sigma_cm": 4, "volume_cm3": 400});
    assert_eq!(
        server
            .send("PUT", "/api/cells/2/goal", &op, &pile)
            .await
            .status,
        409
    );
    let restarted = server
        .send("POST", "/api/cells/2/restart", &op, &json!({}))
        .await;
    assert_eq!(restarted.status, 200, "{}", restarted.text());
    let back = wait_for(&server, &op, "/api/cells/2", "cell 2 back", |c| {
        c["status"]["state"] == "idle"
            && c["recording"]
                .as_str()
                .is_some_and(|r| r != first_recording)
    })
    .await;
    assert_eq!(back["restarts"], 1);
    server.stop().await;
}

#[tokio::test]
async fn recordings_are_listed_and_downloaded_byte_for_byte() {
    let server = TestServer::replaying("recordings", 1).await;
    let viewer = server.login(VIEWER).await;
    let listed = wait_for(&server, &viewer, "/api/recordings", "a recording", |r| {
        r["files"].as_array().is_some_and(|files| !files.is_empty())
    })
    .await;
    let file = &listed["files"][0];
    assert_eq!(file["cell"], 1);
    assert_eq!(file["active"], true, "the cell is still recording it");
    let name = file["name"].as_str().unwrap().to_owned();

    // Once the cell has stopped, the download is the finished file, byte for byte.
    let (addr, dir) = (server.addr, server.dir.clone());
    let on_disk_path = dir.join("data/recordings").join(&name);
    server.state.fleet.cells[0].handle.shutdown();
    let on_disk = std::fs::read(&on_disk_path).unwrap();
    let download = scoopnet_tests::http(
        addr,
        "GET",
        &format!("/api/recordings/{name}"),
        &[("cookie", &viewer)],
        None,
    )
    .await;
    assert_eq!(download.status, 200);
    assert!(
        download
            .header("content-disposition")
            .unwrap()
            .contains(&name)
    );
    assert_eq!(download.body.len(), on_disk.len());
    assert!(
        download.body == on_disk,
        "the download differs from the file"
    );
    assert!(inspect(&on_disk_path).unwrap().complete);
    // A finished file is listed with what its summary says: when it started, for how long,
    // and that a replayed cell made no actions.
    let finished = |r: &serde_json::Value| {
        r["files"].as_array().and_then(|files| {
            files
                .iter()
                .find(|f| f["name"] == name.as_str() && f["active"] == false)
                .cloned()
        })
    };
    let listed = wait_for(
        &server,
        &viewer,
        "/api/recordings",
        "the finished file",
        |r| finished(r).is_some(),
    )
    .await;
    let file = finished(&listed).unwrap();
    assert_eq!(file["actions"], 0, "{file}");
    assert!(
        file["start_unix_ms"].as_u64().unwrap() > 1_700_000_000_000,
        "{file}"
    );
    assert!(file["duration_s"].as_f64().unwrap() >= 0.0, "{file}");

    for bad in ["..%2Fusers.toml", "users.toml", "nope.mcap"] {
        let response = server.get(&format!("/api/recordings/{bad}"), &viewer).await;
        assert!(
            matches!(response.status, 404 | 422),
            "{bad}: {}",
            response.status
        );
        assert_eq!(response.json()["field"], "name");
    }
    let anonymous =
        scoopnet_tests::http(addr, "GET", &format!("/api/recordings/{name}"), &[], None).await;
    assert_eq!(anonymous.status, 401);
    server.stop().await;
}

#[tokio::test]
async fn with_the_shipped_nets_a_preview_shows_every_model_side_by_side() {
    let weights = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../assets/models");
    let server = TestServer::with_models(
        "nets",
        |config| config.cells = 1,
        |sim| scoopnet_planner::ModelRegistry::load(sim, Some(&weights), 1).batched(1),
    )
    .await;
    let op = server.login(OPERATOR).await;
    let models = server.get("/api/models", &op).await.json();
    assert_eq!(models["missing"].as_array().unwrap().len(), 0, "{models}");
    let pile = json!({"kind": "pile", "x_cm": 12, "y_cm": 20, "sigma_cm": 4, "volume_cm3": 400});
    server.set_goal(1, &op, &pile).await;
    let request = json!({"model": "scoop-dump", "cem": {"candidates": 16, "elites": 4, "iterations": 2}, "top": 2});
    let preview = server
        .send("POST", "/api/cells/1/preview", &op, &request)
        .await;
    assert_eq!(preview.status, 200, "{}", preview.text());
    let preview = preview.json();
    for candidate in preview["candidates"].as_array().unwrap() {
        let mut models: Vec<&str> = candidate["predictions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p["model"].as_str().unwrap())
            .collect();
        models.sort_unstable();
        assert_eq!(models, ["heuristic", "oracle", "scoop-dump", "single"]);
        assert!(
            candidate["value_score"]
                .as_f64()
                .is_some_and(f64::is_finite),
            "{candidate}"
        );
        // The planning model's score is its own prediction's error.
        let own = candidate["predictions"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["model"] == "scoop-dump")
            .unwrap();
        assert!(
            (own["error_mm"].as_f64().unwrap() - candidate["score"].as_f64().unwrap()).abs() < 1e-3
        );
    }
    assert!(preview["missing_models"].as_array().unwrap().is_empty());
    server.stop().await;
}
