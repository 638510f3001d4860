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
        scoopnet_tests::grid_volume_cm3(&answer.json())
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
