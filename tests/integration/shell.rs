//! Server-side rendering of the app shell, through the real router.

use std::sync::OnceLock;

use scoopnet_tests::TestServer;

/// Pages need no cells; one replaying server serves every page test of this module.
async fn get(path: &str) -> (u16, String) {
    static SERVER: OnceLock<std::net::SocketAddr> = OnceLock::new();
    // Its own runtime on its own thread, so it outlives each test's runtime; the first
    // caller starts it and the others wait.
    let addr = *SERVER.get_or_init(|| {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let runtime = tokio::runtime::Runtime::new().unwrap();
            runtime.block_on(async move {
                let server = TestServer::replaying("shell", 1).await;
                tx.send(server.addr).unwrap();
                std::future::pending::<()>().await;
            });
        });
        rx.recv().unwrap()
    });
    let response = scoopnet_tests::http(addr, "GET", path, &[], None).await;
    (response.status, response.text())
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
        assert_eq!(status, 200, "{path}");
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
async fn the_runs_chart_says_there_are_no_runs_instead_of_drawing_empty_axes() {
    let (_, html) = get("/runs").await;
    assert!(html.contains("No finished runs yet"), "{html}");
    assert!(!html.contains("<figure class=\"chart\""), "{html}");
}

#[tokio::test]
async fn unknown_path_is_a_404_page_inside_the_shell() {
    let (status, html) = get("/no-such-page").await;
    assert_eq!(status, 404);
    assert!(html.contains(">Not found</h1>"), "{html}");
}

#[tokio::test]
async fn health_check_answers() {
    let (status, body) = get("/healthz").await;
    assert_eq!(status, 200);
    assert_eq!(body, "ok");
}
