//! Server-side rendering of the app shell, through the real router.

use std::sync::OnceLock;

use scoopnet_tests::TestServer;

/// Pages need no cells; one replaying server serves every page test of this module.
async fn get(path: &str) -> (u16, String) {
    let response = get_response(path).await;
    (response.status, response.text())
}

async fn get_response(path: &str) -> scoopnet_tests::HttpResponse {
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
    scoopnet_tests::http(addr, "GET", path, &[], None).await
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

/// The Content-Security-Policy lets the page's own scripts run and nothing else: every inline
/// script carries the nonce the header names, a new one per page.
#[tokio::test]
async fn every_script_of_a_page_carries_the_nonce_its_csp_header_names() {
    let mut nonces = Vec::new();
    for path in ["/cells", "/login", "/no-such-page"] {
        let response = get_response(path).await;
        let policy = response
            .header("content-security-policy")
            .unwrap_or_else(|| panic!("{path}: no CSP"))
            .to_owned();
        for directive in [
            "frame-ancestors 'none'",
            "object-src 'none'",
            "'wasm-unsafe-eval'",
        ] {
            assert!(policy.contains(directive), "{path}: {policy}");
        }
        assert!(!policy.contains("'unsafe-eval'") || policy.contains("'wasm-unsafe-eval'"));
        let nonce = policy
            .split("'nonce-")
            .nth(1)
            .and_then(|rest| rest.split('\'').next())
            .unwrap_or_else(|| panic!("{path}: no nonce in {policy}"))
            .to_owned();
        assert!(nonce.len() >= 22, "{path}: a short nonce {nonce}");
        let html = response.text();
        let scripts: Vec<&str> = html.split("<script").skip(1).collect();
        assert!(!scripts.is_empty(), "{path}: no scripts");
        for script in scripts {
            let tag = script.split('>').next().unwrap();
            assert!(
                tag.contains(&format!("nonce=\"{nonce}\"")),
                "{path}: a script without the page's nonce: <script{tag}>"
            );
        }
        nonces.push(nonce);
    }
    nonces.sort();
    nonces.dedup();
    assert_eq!(nonces.len(), 3, "a new nonce per page");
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
