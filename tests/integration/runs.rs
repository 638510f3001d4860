//! Runs over HTTP: preview and execute, a run through approval, pause and abort, a run with
//! its own goal, and approvals racing withdrawals.

use app::wire::{GridFrame, GridKind};
use scoopnet_recording::{CellMessage, EventKind, RecordingReader, Topic, inspect};
use scoopnet_tests::{OPERATOR, TestServer};
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;

use crate::server::{next, subscribe, wait_for};

#[tokio::test]
async fn preview_execute_and_a_run_through_approval_pause_and_abort() {
    let server = TestServer::simulated("runs", 1).await;
    let op = server.login(OPERATOR).await;
    let pile = json!({"kind": "pile", "x_cm": 12, "y_cm": 20, "sigma_cm": 4, "volume_cm3": 400});
    server.set_goal(1, &op, &pile).await;
    let goal = server.get("/api/cells/1/goal", &op).await.json()["goal"].clone();
    assert_eq!(
        goal["width"].as_u64().unwrap() * goal["height"].as_u64().unwrap(),
        goal["heights_mm"].as_array().unwrap().len() as u64
    );

    // Preview: the top candidates, each with every hosted dynamics model's prediction.
    let small_cem = json!({"candidates": 32, "elites": 4, "iterations": 2});
    let preview = server
        .send(
            "POST",
            "/api/cells/1/preview",
            &op,
            &json!({"model": "heuristic", "cem": small_cem, "top": 2}),
        )
        .await;
    assert_eq!(preview.status, 200, "{}", preview.text());
    let preview = preview.json();
    let candidates = preview["candidates"].as_array().unwrap();
    assert_eq!(candidates.len(), 2);
    for candidate in candidates {
        let models: Vec<&str> = candidate["predictions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p["model"].as_str().unwrap())
            .collect();
        assert_eq!(models, ["heuristic", "oracle"]);
        for prediction in candidate["predictions"].as_array().unwrap() {
            assert!(prediction["error_mm"].as_f64().unwrap() > 0.0);
            assert_eq!(
                prediction["grid"]["heights_mm"].as_array().unwrap().len(),
                goal["heights_mm"].as_array().unwrap().len()
            );
        }
    }
    let best = candidates[0]["score"].as_f64().unwrap();
    assert!(
        best <= candidates[1]["score"].as_f64().unwrap(),
        "best first"
    );

    // Execute the best candidate: the answer has the errors before and after.
    let executed = server
        .send(
            "POST",
            "/api/cells/1/execute",
            &op,
            &json!({"action": candidates[0]["action"], "planned_for": preview["state_version"]}),
        )
        .await;
    assert_eq!(executed.status, 200, "{}", executed.text());
    let executed = executed.json();
    assert_eq!(executed["by"], OPERATOR.0);
    // The preview's prediction came with it.
    assert_eq!(
        executed["predicted_error_mm"].as_f64(),
        candidates[0]["predictions"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["model"] == "heuristic")
            .and_then(|p| p["error_mm"].as_f64()),
        "{executed}"
    );
    // The same plan again: stale, refused, nothing moves.
    let again = server
        .send(
            "POST",
            "/api/cells/1/execute",
            &op,
            &json!({"action": candidates[1]["action"], "planned_for": preview["state_version"]}),
        )
        .await;
    assert_eq!(again.status, 409, "{}", again.text());
    assert_eq!(again.json()["field"], "planned_for");
    // The errors are of the state the preview planned from and of the one the action left.
    // (Whether the heuristic's pick lowers the error is not the API's promise: with 32
    // candidates it sometimes does not, and the live cell's perceived state, hence the pick,
    // depends on when the preview ran.)
    let (before, after) = (
        executed["error_before_mm"].as_f64().unwrap(),
        executed["error_after_mm"].as_f64().unwrap(),
    );
    let planned_from = preview["error_mm"].as_f64().unwrap();
    assert!(
        (before - planned_from).abs() < 0.5,
        "error before {before:.3} mm, the preview planned from {planned_from:.3} mm"
    );
    assert!(
        after > 0.0 && (after - before).abs() > 1e-3,
        "{before} → {after}"
    );

    // A run: proposed, approved, running with live errors, paused, resumed, aborted.
    let proposal =
        json!({"cell": 1, "model": "heuristic", "actions": 1000, "cem": small_cem, "seed": 5});
    let run = server
        .send("POST", "/api/runs", &op, &proposal)
        .await
        .json();
    let id = run["id"].as_u64().unwrap();
    assert_eq!(run["state"], "proposed");
    let approved = server
        .send("POST", &format!("/api/runs/{id}/approve"), &op, &json!({}))
        .await;
    assert_eq!(approved.status, 200, "{}", approved.text());
    assert_eq!(approved.json()["approved_by"], OPERATOR.0);
    let path = format!("/api/runs/{id}");
    wait_for(&server, &op, &path, "two actions", |r| {
        r["errors_mm"].as_array().is_some_and(|e| e.len() >= 2)
    })
    .await;
    // A goal cannot change under a running run.
    assert_eq!(
        server
            .send("PUT", "/api/cells/1/goal", &op, &pile)
            .await
            .status,
        409
    );
    assert_eq!(
        server
            .send("POST", &format!("/api/runs/{id}/pause"), &op, &json!({}))
            .await
            .status,
        200
    );
    let paused = wait_for(&server, &op, &path, "paused", |r| r["state"] == "paused").await;
    // Half a second of the cell's own frames: each frame is a chance for a run to act.
    let mut socket = server.ws(Some(&op), Some(&server.origin())).await.unwrap();
    subscribe(&mut socket, &[1], &[]).await;
    let mut frames = 0;
    while frames < 15 {
        if let Message::Binary(bytes) = next(&mut socket).await
            && GridFrame::decode(&bytes).is_ok_and(|f| f.kind == GridKind::HeightMap)
        {
            frames += 1;
        }
    }
    let still = server.get(&path, &op).await.json();
    assert_eq!(
        still["done"], paused["done"],
        "a paused run takes no more actions"
    );
    assert_eq!(
        server
            .send("POST", &format!("/api/runs/{id}/resume"), &op, &json!({}))
            .await
            .status,
        200
    );
    let done_before = still["done"].as_u64().unwrap();
    wait_for(&server, &op, &path, "progress after resuming", |r| {
        r["done"].as_u64().unwrap() > done_before
    })
    .await;
    let aborted = server
        .send("POST", &format!("/api/runs/{id}/abort"), &op, &json!({}))
        .await;
    assert_eq!(aborted.status, 200, "{}", aborted.text());
    let aborted = wait_for(&server, &op, &path, "aborted", |r| {
        r["state"] == "aborted" && r["final_metrics"].is_object()
    })
    .await;
    assert!(aborted["message"].as_str().unwrap().contains(OPERATOR.0));
    let errors = aborted["errors_mm"].as_array().unwrap();
    assert!(errors.len() >= 3 && errors.len() < 1000);
    // The final metrics describe the tray as the run left it: media moved, and a region
    // error within perception noise of the last action's (the whole tray's beside it).
    let metrics = &aborted["final_metrics"];
    let last = errors.last().unwrap().as_f64().unwrap();
    assert!(
        (metrics["error_mm"].as_f64().unwrap() - last).abs() < 0.5,
        "{aborted}"
    );
    assert!(metrics["tray_error_mm"].as_f64().is_some(), "{aborted}");
    assert!(
        metrics["volume_moved_cm3"].as_f64().unwrap() > 1.0,
        "{aborted}"
    );
    let cell = server.get("/api/cells/1", &op).await.json();
    assert_eq!(cell["status"]["state"], "idle");
    let history = server.get("/api/runs", &op).await.json();
    assert_eq!(history[0]["id"].as_u64(), Some(id));

    // The approval and the abort are in the cell's recording, with who did them.
    let recording = server
        .dir
        .join("data/recordings")
        .join(cell["recording"].as_str().unwrap());
    let dir = server.dir.clone();
    server.stop().await;
    assert!(inspect(&recording).unwrap().complete);
    let mut reader = RecordingReader::open(&recording).unwrap();
    let mut events = Vec::new();
    while let Some(raw) = reader.next().transpose().unwrap() {
        if raw.topic().is_some_and(|(_, t)| t == Topic::Events)
            && let (_, CellMessage::Event(event)) = raw.decode(reader.path()).unwrap()
        {
            events.push(event);
        }
    }
    let approval = events
        .iter()
        .find(|e| e.kind == EventKind::RunApproved)
        .expect("approval recorded");
    assert_eq!(approval.by.as_deref(), Some(OPERATOR.0));
    let abort = events
        .iter()
        .find(|e| e.kind == EventKind::RunAborted)
        .expect("abort recorded");
    assert_eq!(abort.by.as_deref(), Some(OPERATOR.0));
    // The run history is on disk.
    assert!(dir.join(format!("data/runs/{id}.json")).exists());
}

#[tokio::test]
async fn a_run_proposed_with_a_goal_sets_that_goal_when_approved() {
    let server = TestServer::simulated("run-goal", 1).await;
    let op = server.login(OPERATOR).await;
    let cem = json!({"candidates": 8, "elites": 2, "iterations": 1});
    // A bad goal is refused at the proposal, naming it.
    let flat = json!({"kind": "pile", "x_cm": 12, "y_cm": 20, "sigma_cm": 0, "volume_cm3": 400});
    let bad = json!({"cell": 1, "model": "heuristic", "actions": 3, "cem": cem, "goal": flat});
    let refused = server.send("POST", "/api/runs", &op, &bad).await;
    assert_eq!(refused.status, 422, "{}", refused.text());
    assert!(
        refused.json()["field"]
            .as_str()
            .unwrap()
            .starts_with("goal.")
    );

    let pile = json!({"kind": "pile", "x_cm": 12, "y_cm": 20, "sigma_cm": 4, "volume_cm3": 400});
    let proposal = json!({"cell": 1, "model": "heuristic", "actions": 3, "cem": cem, "goal": pile});
    let run = server
        .send("POST", "/api/runs", &op, &proposal)
        .await
        .json();
    assert!(
        run["goal"]
            .as_str()
            .unwrap()
            .starts_with("pile at (12, 20) cm"),
        "{run}"
    );
    // Nothing happens to the cell until the approval.
    assert_eq!(server.get("/api/cells/1", &op).await.json()["goal_seq"], 0);
    let id = run["id"].as_u64().unwrap();
    let approved = server
        .send("POST", &format!("/api/runs/{id}/approve"), &op, &json!({}))
        .await;
    assert_eq!(approved.status, 200, "{}", approved.text());
    let done = wait_for(
        &server,
        &op,
        &format!("/api/runs/{id}"),
        "the run to finish",
        |r| r["state"] == "finished",
    )
    .await;
    assert_eq!(done["errors_mm"].as_array().unwrap().len(), 3);
    assert_eq!(server.get("/api/cells/1", &op).await.json()["goal_seq"], 1);
    // The pile's 400 cm³ and the rest of the tray's media levelled over the source half.
    let goal = server.get("/api/cells/1/goal", &op).await.json();
    let volume = scoopnet_tests::grid_volume_cm3(&goal["goal"]);
    // Judged where the pile is drawn (x 12 cm: the source half).
    assert_eq!(goal["region_description"], "the left half");
    let media = server.get("/api/tray", &op).await.json()["media_volume_cm3"]
        .as_f64()
        .unwrap();
    assert!((volume - media).abs() < 2.0, "{volume} of {media} cm³");
    server.stop().await;
}

/// Regression: an approval and a withdrawal of one proposed run used to both succeed, and the
/// "withdrawn" run then moved the arm. Now exactly one wins, and a confirmed withdrawal
/// never leads to an action.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn racing_approve_and_withdraw_have_one_winner_and_a_withdrawn_run_never_acts() {
    let server = TestServer::simulated("race", 1).await;
    let op = server.login(OPERATOR).await;
    let pile = json!({"kind": "pile", "x_cm": 12, "y_cm": 20, "sigma_cm": 4, "volume_cm3": 400});
    server.set_goal(1, &op, &pile).await;
    let cem = json!({"candidates": 8, "elites": 2, "iterations": 1});
    let proposal = json!({"cell": 1, "model": "heuristic", "actions": 1, "cem": cem, "seed": 2});
    let actions = |cell: &Value| cell["actions"].as_u64().unwrap();
    let (mut approvals, mut withdrawals) = (0, 0);
    for round in 0..16 {
        let before = actions(&server.get("/api/cells/1", &op).await.json());
        let proposed = server.send("POST", "/api/runs", &op, &proposal).await;
        let id = proposed.json()["id"]
            .as_u64()
            .unwrap_or_else(|| panic!("round {round}: {}", proposed.text()));
        let approve_path = format!("/api/runs/{id}/approve");
        let withdraw_path = format!("/api/runs/{id}/withdraw");
        // Both requests in flight at once; which goes first varies by round.
        let empty = json!({});
        let approve = server.send("POST", &approve_path, &op, &empty);
        let withdraw = server.send("POST", &withdraw_path, &op, &empty);
        let (approved, withdrawn) = if round % 2 == 0 {
            tokio::join!(approve, withdraw)
        } else {
            let (w, a) = tokio::join!(withdraw, approve);
            (a, w)
        };
        let (approved, withdrawn) = (approved.status == 200, withdrawn.status == 200);
        assert!(
            approved != withdrawn,
            "round {round}: approve {approved}, withdraw {withdrawn}"
        );
        let run_path = format!("/api/runs/{id}");
        if withdrawn {
            withdrawals += 1;
            let run = server.get(&run_path, &op).await.json();
            assert_eq!(run["state"], "withdrawn", "{run}");
            assert_eq!(run["done"], 0);
            let cell = server.get("/api/cells/1", &op).await.json();
            assert_eq!(
                actions(&cell),
                before,
                "a withdrawn run moved the arm: {cell}"
            );
            assert!(cell["status"]["state"] == "idle", "{cell}");
        } else {
            approvals += 1;
            wait_for(&server, &op, &run_path, "the approved run to finish", |r| {
                r["state"] == "finished"
            })
            .await;
            let cell = server.get("/api/cells/1", &op).await.json();
            assert_eq!(actions(&cell), before + 1);
        }
    }
    assert_eq!(approvals + withdrawals, 16);
    // The book on disk agrees with every answer.
    let runs = server.get("/api/runs", &op).await.json();
    let withdrawn_on_record = runs
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["state"] == "withdrawn")
        .count();
    assert_eq!(withdrawn_on_record, withdrawals);
    server.stop().await;
}

/// A cell on the particle world (beans as rigid grains) runs under the same runtime, planner
/// and API as a simulated one: a run's actions are carried out by the grains and recorded.
#[tokio::test]
async fn a_particle_world_cell_carries_out_a_run_like_any_other() {
    let server = TestServer::start("run-particles", |config| {
        config.cells = 2;
        config.particle_cells = vec![2];
    })
    .await;
    let op = server.login(OPERATOR).await;
    let cell = server.get("/api/cells/2", &op).await.json();
    assert!(
        cell["source"].as_str().unwrap().contains("particle world"),
        "{cell}"
    );
    assert!(
        server.get("/api/cells/1", &op).await.json()["source"]
            .as_str()
            .unwrap()
            .contains("simulator")
    );
    let cem = json!({"candidates": 8, "elites": 2, "iterations": 1});
    let pile = json!({"kind": "pile", "x_cm": 48, "y_cm": 24, "sigma_cm": 5, "volume_cm3": 400});
    let proposal = json!({"cell": 2, "model": "heuristic", "actions": 2, "cem": cem, "goal": pile});
    let run = server
        .send("POST", "/api/runs", &op, &proposal)
        .await
        .json();
    let id = run["id"].as_u64().unwrap();
    let approved = server
        .send("POST", &format!("/api/runs/{id}/approve"), &op, &json!({}))
        .await;
    assert_eq!(approved.status, 200, "{}", approved.text());
    let done = wait_for(
        &server,
        &op,
        &format!("/api/runs/{id}"),
        "the particle run to finish",
        |r| r["state"] == "finished",
    )
    .await;
    let errors = done["errors_mm"].as_array().unwrap();
    assert_eq!(errors.len(), 2, "{done}");
    assert!(errors.iter().all(|e| e.as_f64().unwrap() > 0.0), "{done}");
    let cell = server.get("/api/cells/2", &op).await.json();
    assert_eq!(cell["actions"], 2, "{cell}");
    server.stop().await;
}

#[tokio::test]
async fn a_comparison_runs_one_goal_on_three_cells_approved_in_one_step() {
    let server = TestServer::simulated("comparison", 3).await;
    let op = server.login(OPERATOR).await;
    let viewer = server.login(scoopnet_tests::VIEWER).await;
    let cem = json!({"candidates": 8, "elites": 2, "iterations": 1});
    let pile = json!({"kind": "pile", "x_cm": 48, "y_cm": 24, "sigma_cm": 5, "volume_cm3": 500});
    let arm = |cell: u8, model: &str| json!({"cell": cell, "model": model, "cem": cem});
    let proposal =
        |arms: Value| json!({"arms": arms, "actions": 2, "goal": pile, "goal_name": "pile"});

    // Refused whole, naming the field: one cell, a cell twice, an unknown model on the second
    // arm, a cell the server does not run; and a viewer may not propose.
    for (arms, field) in [
        (json!([arm(1, "heuristic")]), "arms"),
        (json!([arm(1, "heuristic"), arm(1, "oracle")]), "arms"),
        (
            json!([arm(1, "heuristic"), arm(2, "no-such-model")]),
            "arms[1].model",
        ),
        (
            json!([arm(1, "heuristic"), arm(9, "oracle")]),
            "arms[1].cell",
        ),
    ] {
        let refused = server
            .send("POST", "/api/comparisons", &op, &proposal(arms))
            .await;
        assert!(refused.status >= 400, "{}", refused.text());
        assert_eq!(refused.json()["field"], field, "{}", refused.text());
    }
    let arms = json!([arm(1, "heuristic"), arm(2, "oracle"), arm(3, "heuristic")]);
    let by_viewer = server
        .send("POST", "/api/comparisons", &viewer, &proposal(arms.clone()))
        .await;
    assert_eq!(by_viewer.status, 403, "{}", by_viewer.text());
    assert_eq!(server.get("/api/runs", &op).await.json(), json!([]));

    let made = server
        .send("POST", "/api/comparisons", &op, &proposal(arms))
        .await;
    assert_eq!(made.status, 200, "{}", made.text());
    let made = made.json();
    let id = made["id"].as_u64().unwrap();
    assert_eq!(made["name"], "pile: heuristic vs oracle vs heuristic");
    let runs = made["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 3);
    for (run, (cell, model)) in runs
        .iter()
        .zip([(1, "heuristic"), (2, "oracle"), (3, "heuristic")])
    {
        assert_eq!(run["cell"], cell);
        assert_eq!(run["model"], model);
        assert_eq!(run["state"], "proposed");
        assert_eq!(run["comparison"], id);
    }
    // Nothing moves before the approval; a viewer may not approve.
    for cell in 1..=3 {
        assert_eq!(
            server.get(&format!("/api/cells/{cell}"), &op).await.json()["goal_seq"],
            0
        );
    }
    let path = format!("/api/comparisons/{id}");
    let first_run = runs[0]["id"].as_u64().unwrap();
    let tray = server
        .get(&format!("/api/runs/{first_run}/tray"), &op)
        .await;
    assert_eq!(tray.status, 404, "no final tray before the run ends");
    let refused = server
        .send("POST", &format!("{path}/approve"), &viewer, &json!({}))
        .await;
    assert_eq!(refused.status, 403);

    // One approval starts all three, each on its cell with the comparison's goal.
    let approved = server
        .send("POST", &format!("{path}/approve"), &op, &json!({}))
        .await;
    assert_eq!(approved.status, 200, "{}", approved.text());
    assert_eq!(approved.json()["approved_by"], OPERATOR.0);
    let done = wait_for(
        &server,
        &op,
        &path,
        "the comparison's runs to finish",
        |c| {
            c["runs"]
                .as_array()
                .is_some_and(|r| r.iter().all(|r| r["state"] == "finished"))
        },
    )
    .await;
    for run in done["runs"].as_array().unwrap() {
        assert_eq!(run["errors_mm"].as_array().unwrap().len(), 2, "{run}");
        assert!(run["start_error_mm"].as_f64().unwrap() > 0.0);
        // The tray it left and its goal are kept with it.
        let kept = server
            .get(&format!("/api/runs/{}/tray", run["id"]), &viewer)
            .await;
        assert_eq!(kept.status, 200, "{}", kept.text());
        let kept = kept.json();
        let cells = |g: &Value| g["heights_mm"].as_array().unwrap().len();
        assert_eq!(cells(&kept["tray"]), cells(&kept["goal"]));
        assert!(scoopnet_tests::grid_volume_cm3(&kept["tray"]) > 100.0);
    }
    for cell in 1..=3 {
        let goal = server
            .get(&format!("/api/cells/{cell}/goal"), &op)
            .await
            .json();
        assert_eq!(goal["region_description"], "the right half", "cell {cell}");
    }
    // Approving again finds nothing to approve.
    let again = server
        .send("POST", &format!("{path}/approve"), &op, &json!({}))
        .await;
    assert_eq!(again.status, 409, "{}", again.text());

    // The CSV: the error before the first action and after each, one column per run.
    let csv = server.get(&format!("{path}/errors.csv"), &viewer).await;
    assert_eq!(csv.status, 200);
    assert!(csv.header("content-type").unwrap().starts_with("text/csv"));
    let text = csv.text();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 4, "{text}");
    assert!(
        lines[0].starts_with("action,cell 1 heuristic (run "),
        "{text}"
    );
    let first = &done["runs"][0];
    let last = first["errors_mm"][1].as_f64().unwrap();
    assert_eq!(
        lines[3].split(',').nth(1).unwrap(),
        format!("{last:.3}"),
        "the second action's error of the first run"
    );
    // Listed, newest first; unknown ones are 404.
    let all = server.get("/api/comparisons", &viewer).await.json();
    assert_eq!(all.as_array().unwrap().len(), 1);
    assert_eq!(server.get("/api/comparisons/99", &op).await.status, 404);
    server.stop().await;
}
