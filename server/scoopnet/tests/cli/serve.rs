//! `scoopnet serve` as a process: a first start creates the operator account, `--replay`
//! serves recordings, and SIGTERM stops it cleanly, within 5 s even while the scoop &
//! dump-net is in the middle of a long preview, with every recording finished.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/cell1-sim-seed7.mcap")
}

#[test]
fn sigterm_stops_the_server_cleanly_and_finishes_every_recording() {
    let dir = std::env::temp_dir().join(format!("scoopnet-serve-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let fixture = fixture();
    let mut child = Command::new(env!("CARGO_BIN_EXE_scoopnet"))
        .current_dir(&dir)
        .args([
            "serve",
            "--addr",
            "127.0.0.1:0",
            "--data-dir",
            "data",
            "--weights",
        ])
        .arg(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../assets/models"))
        .arg("--replay")
        .arg(&fixture)
        .arg(&fixture)
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stderr(Stdio::piped())
        .spawn()
        .expect("starts scoopnet serve");
    let mut log = BufReader::new(child.stderr.take().unwrap()).lines();
    let mut seen = Vec::new();
    let addr: SocketAddr = loop {
        let line = log
            .next()
            .expect("the server logs until it listens")
            .unwrap();
        seen.push(line.clone());
        if let Some(rest) = line.split("listening on http://").nth(1) {
            let addr: String = rest
                .chars()
                .take_while(|c| c.is_ascii_digit() || *c == '.' || *c == ':')
                .collect();
            break addr.parse().unwrap();
        }
    };
    let first_start = seen
        .iter()
        .find(|l| l.contains("created account `operator`"));
    assert!(first_start.is_some(), "no first-start account in {seen:#?}");
    assert!(
        dir.join("data/users.toml").exists(),
        "accounts live in the data dir"
    );

    // It serves: the health check answers over TCP.
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let health = runtime
        .block_on(scoopnet_web::client::http(
            addr,
            "GET",
            "/healthz",
            &[],
            None,
        ))
        .unwrap();
    assert_eq!((health.status, health.text().as_str()), (200, "ok"));
    // Wait until both cells have streamed a frame (and so recorded their first depth frame),
    // as the operator the first start created sees them.
    let password = first_start
        .unwrap()
        .split("with password ")
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .expect("the first password in the log")
        .to_owned();
    runtime.block_on(async {
        use futures_util::{SinkExt, StreamExt};
        let cookie = scoopnet_web::client::login(addr, "operator", &password)
            .await
            .unwrap();
        let origin = format!("http://{addr}");
        let mut socket = scoopnet_web::client::websocket(addr, Some(&cookie), Some(&origin))
            .await
            .unwrap();
        let subscribe = app::wire::ClientMessage::Subscribe {
            cells: vec![1, 2],
            depth: Vec::new(),
        };
        socket
            .send(tokio_tungstenite::tungstenite::Message::Text(
                subscribe.to_json().into(),
            ))
            .await
            .unwrap();
        let mut streamed = [false; 2];
        let frames = async {
            while streamed != [true; 2] {
                let message = socket.next().await.expect("socket open").unwrap();
                if let tokio_tungstenite::tungstenite::Message::Binary(bytes) = message
                    && let Ok(frame) = app::wire::GridFrame::decode(&bytes)
                    && frame.kind == app::wire::GridKind::HeightMap
                {
                    streamed[usize::from(frame.cell) - 1] = true;
                }
            }
        };
        tokio::time::timeout(Duration::from_secs(30), frames)
            .await
            .expect("both cells stream within 30 s");
    });

    // A preview as long as an operator may ask for (minutes of the scoop & dump-net), sent
    // from a thread of its own; the server is stopped while it plans.
    let cookie = runtime.block_on(cookie_and_goal(addr, &password));
    let preview = {
        let cookie = cookie.clone();
        std::thread::spawn(move || {
            let body = serde_json::json!({
                "model": "scoop-dump",
                "cem": {"candidates": 4096, "elites": 64, "iterations": 16}
            })
            .to_string();
            let origin = format!("http://{addr}");
            tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap()
                .block_on(scoopnet_web::client::http(
                    addr,
                    "POST",
                    "/api/cells/1/preview",
                    &[("cookie", &cookie), ("origin", &origin)],
                    Some(body.as_bytes()),
                ))
        })
    };
    runtime.block_on(async {
        let deadline = std::time::Instant::now() + Duration::from_secs(30);
        loop {
            let cell = scoopnet_web::client::http(
                addr,
                "GET",
                "/api/cells/1",
                &[("cookie", &cookie)],
                None,
            )
            .await
            .unwrap();
            let cell: serde_json::Value = serde_json::from_slice(&cell.body).unwrap();
            if cell["status"]["state"] == "previewing" {
                break;
            }
            assert!(
                std::time::Instant::now() < deadline,
                "never previewing: {cell}"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        // Well into the search.
        tokio::time::sleep(Duration::from_millis(500)).await;
    });

    let pid = child.id().to_string();
    let terminated = std::time::Instant::now();
    assert!(
        Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success()
    );
    let rest: Vec<String> = log.map_while(Result::ok).collect();
    let status = child.wait().unwrap();
    let took = terminated.elapsed();
    eprintln!("SIGTERM to exit, during a scoop & dump-net preview: {took:?}");
    assert!(status.success(), "exit {status:?}; log: {rest:#?}");
    assert!(
        took < Duration::from_secs(5),
        "SIGTERM during a preview took {took:?} to exit; log: {rest:#?}"
    );
    // The preview's asker got an answer or a closed connection, not a hang.
    let _ = preview.join().expect("the preview thread ends");
    assert!(rest.iter().any(|l| l.contains("stopped")), "{rest:#?}");

    // Both cells' recordings are finished (summary and indexes written).
    let recordings: Vec<PathBuf> = std::fs::read_dir(dir.join("data/recordings"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(recordings.len(), 2, "{recordings:?}");
    for path in &recordings {
        let summary = scoopnet_recording::inspect(path).unwrap();
        assert!(summary.complete, "{} is not finished", path.display());
        assert!(
            summary
                .topics
                .iter()
                .any(|t| t.topic.ends_with("/depth") && t.messages > 0),
            "{} recorded no depth",
            path.display()
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Logs in as the first-start operator and gives replayed cell 1 a pile to plan toward.
async fn cookie_and_goal(addr: SocketAddr, password: &str) -> String {
    let cookie = scoopnet_web::client::login(addr, "operator", password)
        .await
        .unwrap();
    let origin = format!("http://{addr}");
    let pile = r#"{"kind": "pile", "x_cm": 12, "y_cm": 20, "sigma_cm": 4, "volume_cm3": 400}"#;
    let set = scoopnet_web::client::http(
        addr,
        "PUT",
        "/api/cells/1/goal",
        &[("cookie", &cookie), ("origin", &origin)],
        Some(pile.as_bytes()),
    )
    .await
    .unwrap();
    assert_eq!(set.status, 200, "{}", set.text());
    cookie
}
