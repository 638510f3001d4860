//! Server-side rendering of the app shell, through the real router.

use axum::body::Body;
use axum::http::{Request, StatusCode};
use http_body_util::BodyExt;
use scoopnet::config::ServeConfig;
use scoopnet::web::{WebState, router};
use tower::ServiceExt;

async fn get(path: &str) -> (StatusCode, String) {
    let app = router(WebState::new(&ServeConfig::default()));
    let response = app
        .oneshot(Request::get(path).body(Body::empty()).unwrap())
        .await
        .unwrap();
    let status = response.status();
    let body = response.into_body().collect().await.unwrap().to_bytes();
    (status, String::from_utf8(body.to_vec()).unwrap())
}

#[tokio::test]
async fn every_page_renders_the_shell_and_its_heading_server_side() {
    for (path, heading) in [
        ("/", "Cells"),
        ("/cells", "Cells"),
        ("/goals", "Goals"),
        ("/runs", "Runs"),
        ("/recordings", "Recordings"),
    ] {
        let (status, html) = get(path).await;
        assert_eq!(status, StatusCode::OK, "{path}");
        assert!(
            html.contains("<header class=\"app-header\""),
            "{path}: no header in {html}"
        );
        for nav in ["/cells", "/goals", "/runs", "/recordings"] {
            assert!(
                html.contains(&format!("href=\"{nav}\"")),
                "{path}: no link to {nav}"
            );
        }
        assert!(
            html.contains(&format!(">{heading}</h1>")),
            "{path}: heading {heading} missing"
        );
        // Before any script runs the indicator says "connecting".
        assert!(html.contains("data-state=\"connecting\""), "{path}");
        // The hydration script points at the bundle the Makefile builds.
        assert!(html.contains("/pkg/scoopnet.js"), "{path}");
        assert!(html.contains("scoopnet_bg.wasm"), "{path}");
    }
}

#[tokio::test]
async fn unknown_path_is_a_404_page_inside_the_shell() {
    let (status, html) = get("/no-such-page").await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert!(html.contains(">Not found</h1>"), "{html}");
}

#[tokio::test]
async fn health_check_answers() {
    let (status, body) = get("/healthz").await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(body, "ok");
}
