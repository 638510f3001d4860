//! The goal designer's API: the tray, rendering, saving and loading goals, replay frames, the
//! font.

use app::wire::{GridFrame, GridKind};
use scoopnet_tests::{OPERATOR, TestServer, VIEWER};
use serde_json::json;

#[tokio::test]
async fn the_designer_api_saves_renders_and_replays() {
    let server = TestServer::start("designer", |config| {
        config.cells = 1;
    })
    .await;
    let op = server.login(OPERATOR).await;
    let viewer = server.login(VIEWER).await;
    let tray = server.get("/api/tray", &viewer).await.json();
    let (width, height) = (
        tray["width"].as_u64().unwrap() as usize,
        tray["height"].as_u64().unwrap() as usize,
    );
    assert!(
        tray["media_volume_cm3"].as_f64().unwrap() > 1000.0,
        "{tray}"
    );
    assert_eq!(tray["wall_mm"], 100.0);

    // A glyph rendered for the designer: the volume asked for, nothing set on any cell.
    let glyph = json!({"kind": "glyph", "text": "S", "x_cm": 48, "y_cm": 24, "size_cm": 20, "volume_cm3": 600});
    let rendered = server
        .send("POST", "/api/goals/render", &viewer, &glyph)
        .await;
    assert_eq!(rendered.status, 200, "{}", rendered.text());
    let grid = rendered.json();
    let volume = scoopnet_tests::grid_volume_cm3(&grid);
    assert!((volume - 600.0).abs() < 1.0, "{volume}");
    assert_eq!(server.get("/api/cells/1", &op).await.json()["goal_seq"], 0);

    // Saving needs an operator and a valid grid and name; then it lists and loads back.
    assert_eq!(
        server
            .send("PUT", "/api/goals/s-goal", &viewer, &grid)
            .await
            .status,
        403
    );
    let bad_name = server
        .send("PUT", "/api/goals/..%2Fescape", &op, &grid)
        .await;
    assert!(matches!(bad_name.status, 404 | 422), "{}", bad_name.status);
    let mut tall = grid.clone();
    tall["heights_mm"][0] = json!(500.0);
    let refused = server.send("PUT", "/api/goals/tall", &op, &tall).await;
    assert_eq!(refused.status, 422, "{}", refused.text());
    assert!(
        refused.json()["field"]
            .as_str()
            .unwrap()
            .starts_with("goal.")
    );
    let saved = server.send("PUT", "/api/goals/s-goal", &op, &grid).await;
    assert_eq!(saved.status, 200, "{}", saved.text());
    let list = server.get("/api/goals", &viewer).await.json();
    assert_eq!(list.as_array().unwrap().len(), 1, "{list}");
    assert_eq!(list[0]["name"], "s-goal");
    assert!((list[0]["volume_cm3"].as_f64().unwrap() - 600.0).abs() < 1.0);
    let loaded = server.get("/api/goals/s-goal", &viewer).await.json();
    assert_eq!(
        loaded["heights_mm"].as_array().unwrap().len(),
        width * height
    );
    assert_eq!(
        server.get("/api/goals/nothing-here", &viewer).await.status,
        404
    );

    // A cell's goal holds the tray's media: the pile's 400 cm³, the rest levelled over the
    // source half unless the request says otherwise; a rule that does not exist is refused.
    let media = tray["media_volume_cm3"].as_f64().unwrap();
    let pile = json!({"kind": "pile", "x_cm": 48, "y_cm": 20, "sigma_cm": 4, "volume_cm3": 400});
    server.set_goal(1, &op, &pile).await;
    let goal_volume = |answer: scoopnet_tests::HttpResponse| {
        assert_eq!(answer.status, 200, "{}", answer.text());
        scoopnet_tests::grid_volume_cm3(&answer.json()["goal"])
    };
    let completed = goal_volume(server.get("/api/cells/1/goal", &viewer).await);
    assert!(
        (completed - media).abs() < 2.0,
        "{completed} of {media} cm³"
    );
    let mut alone = pile.clone();
    alone["remainder"] = json!("none");
    server.set_goal(1, &op, &alone).await;
    let shape = goal_volume(server.get("/api/cells/1/goal", &viewer).await);
    assert!((shape - 400.0).abs() < 1.0, "{shape}");
    let mut bad = pile.clone();
    bad["remainder"] = json!("levelled");
    let refused = server.send("PUT", "/api/cells/1/goal", &op, &bad).await;
    assert_eq!(refused.status, 422);
    assert_eq!(refused.json()["field"], "remainder", "{}", refused.text());

    // The replay endpoint gives the recording's state estimates as height-map frames.
    let pile = json!({"kind": "pile", "x_cm": 12, "y_cm": 20, "sigma_cm": 4, "volume_cm3": 400});
    server.set_goal(1, &op, &pile).await;
    let preview = json!({"model": "heuristic", "cem": {"candidates": 8, "elites": 2, "iterations": 1}, "top": 1});
    assert_eq!(
        server
            .send("POST", "/api/cells/1/preview", &op, &preview)
            .await
            .status,
        200
    );
    let name = server.get("/api/cells/1", &op).await.json()["recording"]
        .as_str()
        .unwrap()
        .to_owned();
    server.state.fleet.cells[0].handle.shutdown();
    let frames = server
        .get(&format!("/api/recordings/{name}/heightmaps"), &viewer)
        .await;
    assert_eq!(frames.status, 200);
    // Every frame is a full grid: the state estimates, and the goals set during the
    // recording (for the scrubber's contours), each in log order.
    let size = app::wire::GRID_HEADER_BYTES + width * height * 4;
    assert_eq!(frames.body.len() % size, 0);
    let decoded: Vec<GridFrame> = frames
        .body
        .chunks(size)
        .map(|chunk| GridFrame::decode(chunk).unwrap())
        .collect();
    assert!(
        decoded
            .iter()
            .all(|f| (usize::from(f.width), usize::from(f.height)) == (width, height))
    );
    let estimates = decoded
        .iter()
        .filter(|f| f.kind == GridKind::HeightMap)
        .count();
    let goals: Vec<&GridFrame> = decoded
        .iter()
        .filter(|f| f.kind == GridKind::Goal)
        .collect();
    assert!(estimates >= 1, "a state estimate for the preview");
    assert!(!goals.is_empty(), "the goal set before it");
    // Each goal's region follows it, with its sequence number.
    let regions: Vec<&GridFrame> = decoded
        .iter()
        .filter(|f| f.kind == GridKind::Region)
        .collect();
    assert_eq!(regions.len(), goals.len());
    assert!(goals.iter().zip(&regions).all(|(g, r)| g.seq == r.seq));
    let first_estimate = decoded
        .iter()
        .find(|f| f.kind == GridKind::HeightMap)
        .unwrap();
    assert!(
        goals
            .iter()
            .any(|g| g.captured_us <= first_estimate.captured_us),
        "the goal was set before the preview's state estimate"
    );
    // The font glyphs are set in is served.
    let font = scoopnet_tests::http(
        server.addr,
        "GET",
        "/assets/fonts/LibreBaskerville-Bold.ttf",
        &[],
        None,
    )
    .await;
    assert_eq!(font.status, 200);
    assert_eq!(&font.body[..4], &[0, 1, 0, 0], "a TrueType file");
    server.stop().await;
}

/// A cell's goal carries the region it is judged on and how it stands against the beans'
/// angle of repose; the designer can ask for the same of a drawing; the cell can be given the
/// holdable shape; the live error is the region's.
#[tokio::test]
async fn goals_are_judged_on_their_region_and_measured_against_the_angle_of_repose() {
    let server = TestServer::start("regions", |config| {
        config.cells = 1;
    })
    .await;
    let op = server.login(OPERATOR).await;
    let viewer = server.login(VIEWER).await;
    // A pile on the empty half is judged there, and beans can hold it.
    let pile = json!({"kind": "pile", "x_cm": 48, "y_cm": 24, "sigma_cm": 6, "volume_cm3": 1000});
    server.set_goal(1, &op, &pile).await;
    let goal = server.get("/api/cells/1/goal", &viewer).await.json();
    assert_eq!(
        goal["region_description"], "the right half",
        "{}",
        goal["region"]
    );
    assert_eq!(goal["holdable"]["too_steep"]["runs"], json!([]));
    assert!(
        goal["holdable"]["holdable"].is_null(),
        "its own holdable shape"
    );
    assert!(goal["holdable"]["steepest_deg"].as_f64().unwrap() < 30.0);
    // The live error is the region's: the empty half is 1,000 cm³ short over its 1,488 cells
    // (6.7 mm), and the supply half's full bed is not counted.
    let mut error = None;
    for _ in 0..100 {
        error = server.get("/api/cells/1", &viewer).await.json()["error_mm"].as_f64();
        if error.is_some() {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    let error = error.expect("the cell reports its error within 10 s");
    assert!((5.5..8.0).contains(&error), "{error} mm");

    // The drawn G stands far steeper than beans can: the designer's check says where, and
    // offers the holdable shape at the same volume.
    let g = json!({"kind": "glyph", "text": "G", "x_cm": 48, "y_cm": 24, "size_cm": 24, "volume_cm3": 1000});
    let checked = server
        .send("POST", "/api/goals/holdable", &viewer, &g)
        .await;
    assert_eq!(checked.status, 200, "{}", checked.text());
    let checked = checked.json();
    let held = &checked["holdable"];
    assert!(held["steepest_deg"].as_f64().unwrap() > 45.0, "{held}");
    assert!(!held["too_steep"]["runs"].as_array().unwrap().is_empty());
    assert!(held["distance_mm"].as_f64().unwrap() > 1.0, "{held}");
    let holdable = &held["holdable"];
    let shape = scoopnet_tests::grid_volume_cm3(&checked["shape"]);
    let holdable_volume = scoopnet_tests::grid_volume_cm3(holdable);
    assert!((shape - 1000.0).abs() < 2.0, "{shape}");
    // The holdable shape holds the completed goal (the rest levelled on the source half).
    let media = server.get("/api/tray", &viewer).await.json()["media_volume_cm3"]
        .as_f64()
        .unwrap();
    assert!(
        (holdable_volume - media).abs() < 0.01 * media,
        "{holdable_volume}"
    );
    // Set as the cell's target, it is what the cell is given: within the angle.
    let mut target = g.clone();
    target["target"] = json!("holdable");
    server.set_goal(1, &op, &target).await;
    let goal = server.get("/api/cells/1/goal", &viewer).await.json();
    assert!(
        goal["holdable"]["steepest_deg"].as_f64().unwrap() < 33.0,
        "{goal}"
    );
    assert!(goal["holdable"]["holdable"].is_null());

    // A region asked for by name or drawn as cells; a bad one is refused by name.
    let mut whole = pile.clone();
    whole["region"] = json!("whole_tray");
    server.set_goal(1, &op, &whole).await;
    let goal = server.get("/api/cells/1/goal", &viewer).await.json();
    assert_eq!(goal["region_description"], "the whole tray");
    let mut drawn = pile.clone();
    drawn["region"] = json!({"cells": {"width": 64, "height": 48, "runs": [[40, 10], [104, 10]]}});
    server.set_goal(1, &op, &drawn).await;
    let goal = server.get("/api/cells/1/goal", &viewer).await.json();
    assert_eq!(goal["region_description"], "20 cells");
    for (region, field) in [
        (json!("corner"), "region"),
        (
            json!({"cells": {"width": 64, "height": 48, "runs": [[3070, 9]]}}),
            "goal.region",
        ),
        (
            json!({"cells": {"width": 3, "height": 3, "runs": [[0, 1]]}}),
            "goal.region",
        ),
    ] {
        let mut bad = pile.clone();
        bad["region"] = region.clone();
        let refused = server.send("PUT", "/api/cells/1/goal", &op, &bad).await;
        assert_eq!(refused.status, 422, "{region}: {}", refused.text());
        assert_eq!(
            refused.json()["field"],
            field,
            "{region}: {}",
            refused.text()
        );
    }
    server.stop().await;
}
