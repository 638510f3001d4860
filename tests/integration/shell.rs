//! Server-side rendering of the app shell, through the real router.

use std::sync::OnceLock;

use scoopnet_tests::{TestServer, VIEWER};

/// Pages need no cells; one replaying server serves every page test of this module.
async fn get(path: &str) -> (u16, String) {
    let response = get_response(path).await;
    (response.status, response.text())
}

/// A page as a logged-in viewer gets it.
async fn get_response(path: &str) -> scoopnet_tests::HttpResponse {
    let (addr, cookie) = shared_server().await;
    scoopnet_tests::http(addr, "GET", path, &[("cookie", &cookie)], None).await
}

/// The module's server, and a viewer's session cookie on it.
async fn shared_server() -> (std::net::SocketAddr, String) {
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
    let cookie = scoopnet_web::client::login(addr, VIEWER.0, VIEWER.1)
        .await
        .expect("login");
    (addr, cookie)
}

/// Regression: a page opened without a session rendered, hydrated and only then went to the
/// login page. The server now redirects at once; the login page, the bundle and the API's own
/// 401 need no redirect.
#[tokio::test]
async fn pages_without_a_session_are_redirected_to_the_login_page_by_the_server() {
    let (addr, _) = shared_server().await;
    for path in [
        "/",
        "/cells",
        "/cells/1",
        "/goals",
        "/runs",
        "/recordings",
        "/no-such-page",
    ] {
        let response = scoopnet_tests::http(addr, "GET", path, &[], None).await;
        assert_eq!(response.status, 303, "{path}");
        assert_eq!(response.header("location"), Some("/login"), "{path}");
        assert!(
            !response.text().contains("<script"),
            "{path}: no page before the login"
        );
    }
    let stale = [("cookie", "scoopnet_session=not-a-session")];
    let response = scoopnet_tests::http(addr, "GET", "/runs", &stale, None).await;
    assert_eq!(response.status, 303, "an unknown session is no session");
    let login = scoopnet_tests::http(addr, "GET", "/login", &[], None).await;
    assert_eq!(login.status, 200);
    assert!(login.text().contains("<form"), "the login page renders");
    let api = scoopnet_tests::http(addr, "GET", "/api/cells", &[], None).await;
    assert_eq!(api.status, 401, "the API says why itself");
    let health = scoopnet_tests::http(addr, "GET", "/healthz", &[], None).await;
    assert_eq!(health.status, 200);
}

/// The theme an operator chose is a cookie the server renders with, so a dark page never
/// flashes light before the script runs.
#[tokio::test]
async fn the_chosen_theme_is_rendered_by_the_server() {
    let (addr, cookie) = shared_server().await;
    let dark = format!("{cookie}; scoopnet_theme=dark");
    let page = scoopnet_tests::http(addr, "GET", "/cells", &[("cookie", &dark)], None).await;
    assert!(
        page.text().contains("data-theme=\"dark\""),
        "{}",
        page.text()
    );
    let page = scoopnet_tests::http(addr, "GET", "/cells", &[("cookie", &cookie)], None).await;
    assert!(page.text().contains("data-theme=\"light\""));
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
