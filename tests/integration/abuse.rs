//! The server against an attacker or a careless client, over real TCP on loopback: login
//! bursts, huge inputs, bad path values, expensive previews from viewers. Every loop here is
//! bounded and ends by itself.

use scoopnet_tests::{OPERATOR, TestServer, VIEWER};
use serde_json::json;

/// This process's resident memory, MB.
fn rss_mb() -> f64 {
    let statm = std::fs::read_to_string("/proc/self/statm").unwrap();
    let pages: f64 = statm.split_whitespace().nth(1).unwrap().parse().unwrap();
    pages * 4096.0 / 1e6
}

/// Regression: the limit was checked before and counted after the (slow) password check, so
/// 24 simultaneous guesses at one account were all checked, and the right one got in.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_burst_of_simultaneous_guesses_gets_no_more_checks_than_the_limit() {
    let server = TestServer::replaying("login-burst", 1).await;
    let guesses: Vec<String> = (0..24)
        .map(|k| {
            let password = if k == 17 {
                OPERATOR.1.to_owned()
            } else {
                format!("guess {k}")
            };
            json!({"username": OPERATOR.0, "password": password}).to_string()
        })
        .collect();
    let answers = futures_util::future::join_all(
        guesses
            .iter()
            .map(|body| server.request("POST", "/api/login", None, Some(body))),
    )
    .await;
    let checked = answers
        .iter()
        .filter(|a| a.status == 200 || a.status == 401)
        .count();
    let refused = answers
        .iter()
        .filter(|a| a.status == 429 || a.status == 503)
        .count();
    assert!(
        checked <= scoopnet_web::auth::LOGIN_FAILURES_PER_ACCOUNT,
        "{checked} of 24 simultaneous guesses were checked"
    );
    assert_eq!(checked + refused, 24);
    for refusal in answers.iter().filter(|a| a.status == 429) {
        assert!(refusal.json()["field"] == "username", "{}", refusal.text());
    }
    server.stop().await;
}

/// Regression: 64 simultaneous wrong logins grew the server by 1.2 GB that stayed: every
/// check ran at once on the blocking pool (~19 MiB each).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn memory_stays_flat_under_a_hundred_simultaneous_wrong_logins() {
    let server = TestServer::replaying("login-memory", 1).await;
    let before = rss_mb();
    let bodies: Vec<String> = (0..100)
        .map(|k| {
            json!({"username": format!("nobody{k}"), "password": "wrong password"}).to_string()
        })
        .collect();
    let answers = futures_util::future::join_all(
        bodies
            .iter()
            .map(|body| server.request("POST", "/api/login", None, Some(body))),
    )
    .await;
    let grown = rss_mb() - before;
    assert!(answers.iter().all(|a| [401, 429, 503].contains(&a.status)));
    assert!(
        grown < 300.0,
        "100 simultaneous logins grew the process by {grown:.0} MB"
    );
    server.stop().await;
}

#[tokio::test]
async fn bad_path_values_are_json_refusals_naming_the_path() {
    let server = TestServer::replaying("paths", 1).await;
    let viewer = server.login(VIEWER).await;
    for path in ["/api/cells/300", "/api/cells/x/goal", "/api/runs/-1"] {
        let answer = server.get(path, &viewer).await;
        assert_eq!(answer.status, 400, "{path}: {}", answer.text());
        let body = answer.json();
        assert_eq!(body["field"], "path", "{path}: {body}");
        assert!(body["error"].as_str().unwrap().len() < 200, "{body}");
    }
    server.stop().await;
}

/// A viewer's preview is capped: one viewer's request used to hold the shared net for hours.
#[tokio::test]
async fn a_viewers_preview_is_capped_and_an_operators_by_the_configured_budget() {
    let server = TestServer::start("preview-cap", |config| {
        config.cells = 1;
        config.operator_cem_evaluations = 4096;
    })
    .await;
    let op = server.login(OPERATOR).await;
    let viewer = server.login(VIEWER).await;
    let pile = json!({"kind": "pile", "x_cm": 12, "y_cm": 20, "sigma_cm": 4, "volume_cm3": 400});
    server.set_goal(1, &op, &pile).await;
    let huge = json!({"model": "heuristic", "cem": {"candidates": 65536, "elites": 16, "iterations": 100}});
    let refused = server
        .send("POST", "/api/cells/1/preview", &viewer, &huge)
        .await;
    assert_eq!(refused.status, 422, "{}", refused.text());
    assert_eq!(refused.json()["field"], "cem.candidates");
    let long =
        json!({"model": "heuristic", "cem": {"candidates": 16, "elites": 4, "iterations": 50}});
    let refused = server
        .send("POST", "/api/cells/1/preview", &viewer, &long)
        .await;
    assert_eq!(refused.status, 422, "{}", refused.text());
    assert_eq!(refused.json()["field"], "cem.iterations");
    // Within the cap, a viewer previews; an operator may ask for more.
    let small =
        json!({"model": "heuristic", "cem": {"candidates": 16, "elites": 4, "iterations": 1}});
    let answer = server
        .send("POST", "/api/cells/1/preview", &viewer, &small)
        .await;
    assert_eq!(answer.status, 200, "{}", answer.text());
    let more =
        json!({"model": "heuristic", "cem": {"candidates": 2048, "elites": 16, "iterations": 1}});
    let answer = server
        .send("POST", "/api/cells/1/preview", &op, &more)
        .await;
    assert_eq!(answer.status, 200, "{}", answer.text());
    // ... but not past the server's budget, in a preview or in a run's searches.
    let refused = server
        .send("POST", "/api/cells/1/preview", &op, &huge)
        .await;
    assert_eq!(refused.status, 422, "{}", refused.text());
    assert_eq!(refused.json()["field"], "cem");
    assert!(
        refused.json()["error"]
            .as_str()
            .unwrap()
            .contains("operator_cem_evaluations")
    );
    let run = json!({"cell": 1, "model": "heuristic", "actions": 3,
        "cem": {"candidates": 4096, "elites": 16, "iterations": 2}});
    let refused = server.send("POST", "/api/runs", &op, &run).await;
    assert_eq!(refused.status, 422, "{}", refused.text());
    assert_eq!(refused.json()["field"], "cem");
    server.stop().await;
}

#[tokio::test]
async fn every_answer_forbids_framing_and_sniffing() {
    let server = TestServer::replaying("headers", 1).await;
    for path in ["/login", "/api/me", "/healthz", "/api/nope"] {
        let answer = server.request("GET", path, None, None).await;
        assert_eq!(answer.header("x-frame-options"), Some("DENY"), "{path}");
        assert_eq!(
            answer.header("x-content-type-options"),
            Some("nosniff"),
            "{path}"
        );
    }
    server.stop().await;
}

/// Regression: one message subscribing to cell 1 twenty thousand times spawned twenty
/// thousand forwarders, and `/healthz` took 5.6 s.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cell_named_many_times_in_a_subscription_is_one_subscription() {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    let server = TestServer::replaying("dup-subscribe", 1).await;
    let viewer = server.login(VIEWER).await;
    let mut socket = server
        .ws(Some(&viewer), Some(&server.origin()))
        .await
        .unwrap();
    let subscribe = app::wire::ClientMessage::Subscribe {
        cells: vec![1; 20_000],
        depth: Vec::new(),
    };
    socket
        .send(Message::Text(subscribe.to_json().into()))
        .await
        .unwrap();
    // The cell's frames arrive once each: sequence numbers never repeat.
    let mut seqs = Vec::new();
    while seqs.len() < 10 {
        let message = tokio::time::timeout(std::time::Duration::from_secs(5), socket.next())
            .await
            .expect("frames within 5 s")
            .unwrap()
            .unwrap();
        if let Message::Binary(bytes) = message
            && let Ok(frame) = app::wire::GridFrame::decode(&bytes)
            && frame.kind == app::wire::GridKind::HeightMap
        {
            seqs.push(frame.seq);
        }
    }
    let mut unique = seqs.clone();
    unique.dedup();
    assert_eq!(unique, seqs, "each frame once: {seqs:?}");
    let started = std::time::Instant::now();
    let health = server.request("GET", "/healthz", None, None).await;
    assert_eq!(health.status, 200);
    assert!(started.elapsed() < std::time::Duration::from_secs(1));
    server.stop().await;
}

/// Regression: a demoted or removed user kept operator rights through an existing session,
/// and a socket opened before logout kept streaming.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn demotion_removal_and_logout_take_effect_at_once_sockets_included() {
    use futures_util::StreamExt;
    use scoopnet_web::users::{Role, Users};
    use tokio_tungstenite::tungstenite::Message;
    let server = TestServer::simulated("revoke", 1).await;
    let op = server.login(OPERATOR).await;
    let pile = json!({"kind": "pile", "x_cm": 12, "y_cm": 20, "sigma_cm": 4, "volume_cm3": 400});
    server.set_goal(1, &op, &pile).await;
    let mut socket = server.ws(Some(&op), Some(&server.origin())).await.unwrap();
    // Demote ada in users.toml: her next change is refused, her socket closes.
    let users_file = server.dir.join("users.toml");
    // (The role alone: a new password would end the session outright, tested in auth.)
    let mut users = Users::load(&users_file).unwrap().unwrap();
    let ada = users
        .users
        .iter_mut()
        .find(|u| u.name == OPERATOR.0)
        .unwrap();
    ada.role = Role::Viewer;
    users.save(&users_file).unwrap();
    let refused = server.send("PUT", "/api/cells/1/goal", &op, &pile).await;
    assert_eq!(refused.status, 403, "{}", refused.text());
    let closed = tokio::time::timeout(std::time::Duration::from_secs(5), async {
        loop {
            match socket.next().await {
                Some(Ok(Message::Close(frame))) => break frame.map(|f| u16::from(f.code)),
                Some(Ok(_)) => continue,
                _ => break None,
            }
        }
    })
    .await
    .expect("the socket closes within 5 s");
    assert_eq!(closed, Some(1008));
    // Removed: the session logs in nobody.
    users.users.retain(|u| u.name != OPERATOR.0);
    users.save(&users_file).unwrap();
    assert_eq!(server.get("/api/me", &op).await.status, 401);
    // Logout closes a viewer's socket too.
    let viewer = server.login(VIEWER).await;
    let mut socket = server
        .ws(Some(&viewer), Some(&server.origin()))
        .await
        .unwrap();
    let logout = server
        .request("POST", "/api/logout", Some(&viewer), Some("{}"))
        .await;
    assert_eq!(logout.status, 204);
    let ended = tokio::time::timeout(std::time::Duration::from_secs(5), async {
        while let Some(Ok(message)) = socket.next().await {
            if matches!(message, Message::Close(_)) {
                return true;
            }
        }
        true
    })
    .await;
    assert!(ended.is_ok(), "the socket outlived the logout");
    server.stop().await;
}

/// A new password (`scoopnet users add NAME --replace`) ends every session of the account,
/// its sockets included; the new password logs in.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_changed_password_ends_the_account_s_sessions() {
    use futures_util::StreamExt;
    use scoopnet_web::users::{Role, Users};
    let server = TestServer::simulated("password", 1).await;
    let viewer = server.login(VIEWER).await;
    let mut socket = server
        .ws(Some(&viewer), Some(&server.origin()))
        .await
        .unwrap();
    assert_eq!(server.get("/api/me", &viewer).await.status, 200);
    let users_file = server.dir.join("users.toml");
    let mut users = Users::load(&users_file).unwrap().unwrap();
    users
        .add(VIEWER.0, Role::Viewer, "a brand new password", true)
        .unwrap();
    users.save(&users_file).unwrap();
    let me = server.get("/api/me", &viewer).await;
    assert_eq!(me.status, 401, "{}", me.text());
    let ended = tokio::time::timeout(std::time::Duration::from_secs(5), async {
        while let Some(Ok(message)) = socket.next().await {
            if matches!(message, tokio_tungstenite::tungstenite::Message::Close(_)) {
                return true;
            }
        }
        true
    })
    .await;
    assert!(ended.is_ok(), "the socket outlived the password");
    let again = server.login((VIEWER.0, "a brand new password")).await;
    assert_eq!(server.get("/api/me", &again).await.status, 200);
    server.stop().await;
}

/// DNS rebinding: a hostile page whose name resolves to this server sends its own name as
/// Host and Origin; mutating requests under a foreign Host are refused.
#[tokio::test]
async fn a_mutating_request_under_a_foreign_host_is_refused() {
    let server = TestServer::replaying("host", 1).await;
    let body = json!({"username": OPERATOR.0, "password": OPERATOR.1}).to_string();
    let evil = "rebound.example.com:3000";
    let origin = format!("http://{evil}");
    let answer = scoopnet_tests::http(
        server.addr,
        "POST",
        "/api/login",
        &[("host", evil), ("origin", &origin)],
        Some(body.as_bytes()),
    )
    .await;
    assert_eq!(answer.status, 403, "{}", answer.text());
    assert_eq!(answer.json()["field"], "host");
    server.stop().await;
}

/// The login form posts itself before the app's script runs: the password goes in the body of
/// a POST, never into a URL, and the answer is a redirect.
#[tokio::test]
async fn the_login_form_works_as_a_plain_post() {
    let server = TestServer::replaying("form-login", 1).await;
    let page = server.request("GET", "/login", None, None).await;
    let html = page.text();
    assert!(
        html.contains(r#"method="post""#) && html.contains(r#"action="/api/login/form""#),
        "{html}"
    );
    let origin = server.origin();
    let form = |password: &str| {
        format!(
            "username={}&password={}",
            OPERATOR.0,
            password.replace(' ', "+")
        )
    };
    let post = |body: String| {
        let origin = origin.clone();
        async move {
            scoopnet_tests::http(
                server.addr,
                "POST",
                "/api/login/form",
                &[
                    ("origin", &origin),
                    ("content-type", "application/x-www-form-urlencoded"),
                ],
                Some(body.as_bytes()),
            )
            .await
        }
    };
    let good = post(form(OPERATOR.1)).await;
    assert_eq!(good.status, 303, "{}", good.text());
    assert_eq!(good.header("location"), Some("/cells"));
    let cookie = good
        .header("set-cookie")
        .expect("a session cookie")
        .to_owned();
    let me = server
        .get("/api/me", cookie.split(';').next().unwrap())
        .await;
    assert_eq!(me.json()["user"], OPERATOR.0);
    let bad = post(form("wrong password")).await;
    assert_eq!(bad.status, 303);
    assert_eq!(bad.header("location"), Some("/login?failed=credentials"));
    assert!(bad.header("set-cookie").is_none());
    // The page it goes back to says why, as rendered by the server (no script needed).
    let again = server
        .request("GET", "/login?failed=credentials", None, None)
        .await;
    assert!(
        again.text().contains("Wrong username or password."),
        "{}",
        again.text()
    );
    let incomplete = post("username=ada".to_owned()).await;
    assert_eq!(incomplete.header("location"), Some("/login?failed=form"));
    server.stop().await;
}
