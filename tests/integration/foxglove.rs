//! Foxglove live: a headless client speaking the Foxglove SDK's WebSocket protocol subscribes
//! to a cell's height-map through `/foxglove` and receives frames; the login is checked.

use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use scoopnet_tests::{OPERATOR, TestServer, VIEWER};
use tokio_tungstenite::tungstenite::{self, Message, client::IntoClientRequest};

/// Opens `/foxglove` with `query`, offering the SDK's subprotocol, from the Foxglove app's
/// origin.
async fn connect(
    server: &TestServer,
    query: &str,
) -> Result<
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>,
    tungstenite::Error,
> {
    let mut request = format!("ws://{}/foxglove{query}", server.addr)
        .into_client_request()
        .unwrap();
    let headers = request.headers_mut();
    headers.insert("sec-websocket-protocol", "foxglove.sdk.v1".parse().unwrap());
    headers.insert("origin", "https://app.foxglove.dev".parse().unwrap());
    tokio_tungstenite::connect_async(request)
        .await
        .map(|(socket, _)| socket)
}

/// `POST /api/foxglove/token` with a session.
async fn ask_for_token(server: &TestServer, cookie: &str) -> scoopnet_tests::HttpResponse {
    server
        .send(
            "POST",
            "/api/foxglove/token",
            cookie,
            &serde_json::json!({}),
        )
        .await
}

fn refused_with(result: Result<impl Sized, tungstenite::Error>) -> u16 {
    match result {
        Err(tungstenite::Error::Http(response)) => response.status().as_u16(),
        Err(other) => panic!("refused, but not over HTTP: {other}"),
        Ok(_) => panic!("connected without a login"),
    }
}

#[tokio::test]
async fn a_foxglove_client_subscribes_to_a_cells_height_map_and_receives_frames() {
    let server = TestServer::start("foxglove", |config| {
        config.cells = 2;
        config.foxglove.enabled = true;
    })
    .await;
    // From the Foxglove app's origin without a token: a foreign origin, refused; a made-up
    // token: no session. Both before any frame.
    assert_eq!(refused_with(connect(&server, "").await), 403);
    assert_eq!(refused_with(connect(&server, "?token=0123abcd").await), 401);

    let viewer = server.login(VIEWER).await;
    let link = ask_for_token(&server, &viewer).await;
    assert_eq!(link.status, 200, "{}", link.text());
    let link = link.json();
    let token = link["token"].as_str().unwrap().to_owned();
    assert!(
        link["url"]
            .as_str()
            .unwrap()
            .ends_with(&format!("/foxglove?token={token}")),
        "{link}"
    );

    // The SDK server starts a moment after the cells.
    let mut socket = None;
    for _ in 0..50 {
        match connect(&server, &format!("?token={token}")).await {
            Ok(s) => {
                socket = Some(s);
                break;
            }
            Err(tungstenite::Error::Http(r)) if r.status() == 503 => {
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            Err(e) => panic!("{e}"),
        }
    }
    let mut socket = socket.expect("the SDK server started");
    // serverInfo, then the advertised channels: the recordings' topics and schemas.
    let mut channel = None;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    while channel.is_none() {
        let message = tokio::time::timeout_at(deadline, socket.next())
            .await
            .expect("an advertisement within 10 s")
            .unwrap()
            .unwrap();
        let Message::Text(text) = message else {
            continue;
        };
        let json: serde_json::Value = serde_json::from_str(text.as_str()).unwrap();
        if json["op"] == "advertise" {
            let channels = json["channels"].as_array().unwrap();
            let topics: Vec<&str> = channels
                .iter()
                .filter_map(|c| c["topic"].as_str())
                .collect();
            for topic in ["/cell1/heightmap", "/cell2/heightmap", "/cell1/goal"] {
                assert!(topics.contains(&topic), "{topic} not in {topics:?}");
            }
            let height_map = channels
                .iter()
                .find(|c| c["topic"] == "/cell1/heightmap")
                .unwrap();
            assert_eq!(height_map["schemaName"], "foxglove.Grid");
            assert_eq!(height_map["encoding"], "protobuf");
            channel = height_map["id"].as_u64();
        }
    }
    let subscribe = serde_json::json!({
        "op": "subscribe",
        "subscriptions": [{"id": 7, "channelId": channel.unwrap()}],
    });
    socket
        .send(Message::Text(subscribe.to_string().into()))
        .await
        .unwrap();

    // messageData: opcode 1, subscription id, log time, then a foxglove.Grid.
    let mut frames = 0;
    let mut log_times = Vec::new();
    while frames < 10 {
        let message = tokio::time::timeout_at(deadline, socket.next())
            .await
            .expect("10 frames within 10 s")
            .unwrap()
            .unwrap();
        let Message::Binary(bytes) = message else {
            continue;
        };
        assert_eq!(bytes[0], 1, "messageData");
        assert_eq!(u32::from_le_bytes(bytes[1..5].try_into().unwrap()), 7);
        log_times.push(u64::from_le_bytes(bytes[5..13].try_into().unwrap()));
        let map = scoopnet_recording::messages::decode_grid(&bytes[13..]).unwrap();
        let tray = server.state.sim_config.tray.clone();
        assert_eq!(map.width(), scoopnet_world::TrayGrid::new(&tray).nx);
        assert!(map.heights_mm().iter().any(|&h| h > 10.0), "a bed of beans");
        frames += 1;
    }
    assert!(log_times.windows(2).all(|w| w[1] > w[0]), "{log_times:?}");

    // An operator's token works as well.
    let op = server.login(OPERATOR).await;
    assert_eq!(ask_for_token(&server, &op).await.status, 200);

    // The viewer's account is removed: the relay closes within seconds, as /ws does.
    use scoopnet_web::users::Users;
    let users_file = server.dir.join("users.toml");
    let mut users = Users::load(&users_file).unwrap().unwrap();
    users.users.retain(|u| u.name != VIEWER.0);
    users.save(&users_file).unwrap();
    let closed = tokio::time::timeout(Duration::from_secs(5), async {
        while let Some(Ok(message)) = socket.next().await {
            if matches!(message, Message::Close(_)) {
                return true;
            }
        }
        true
    })
    .await;
    assert_eq!(closed, Ok(true), "the relay outlived the account");
    server.stop().await;
}

#[tokio::test]
async fn foxglove_live_is_off_unless_configured() {
    let server = TestServer::start("foxglove-off", |config| config.cells = 1).await;
    let viewer = server.login(VIEWER).await;
    let link = ask_for_token(&server, &viewer).await;
    assert_eq!(link.status, 404);
    assert!(link.text().contains("server.foxglove"), "{}", link.text());
    server.stop().await;
}

#[tokio::test]
async fn a_foxglove_link_is_no_session_cookie_and_ends_with_its_login() {
    let server = TestServer::start("foxglove-link", |config| {
        config.cells = 1;
        config.foxglove.enabled = true;
    })
    .await;
    let operator = server.login(OPERATOR).await;
    let link = ask_for_token(&server, &operator).await;
    assert_eq!(link.status, 200, "{}", link.text());
    let link = link.json();
    let token = link["token"].as_str().unwrap().to_owned();
    let expires = link["expires_unix_s"].as_u64().unwrap();
    let now = scoopnet_world::clock::unix_us() / 1_000_000;
    assert!(expires <= now + 12 * 3600 + 5, "{link}");
    // As the session cookie it opens nothing: not the API, not a write, not another link.
    let as_cookie = format!("scoopnet_session={token}");
    assert_eq!(server.get("/api/me", &as_cookie).await.status, 401);
    let write = server
        .send(
            "POST",
            "/api/cells/1/restart",
            &as_cookie,
            &serde_json::json!({}),
        )
        .await;
    assert_eq!(write.status, 401, "{}", write.text());
    assert_eq!(ask_for_token(&server, &as_cookie).await.status, 401);
    // It opens /foxglove (503 while the SDK server is still starting, never 401).
    let status = match connect(&server, &format!("?token={token}")).await {
        Ok(_) => 101,
        Err(e) => refused_with(Err::<(), _>(e)),
    };
    assert!(matches!(status, 101 | 503), "{status}");
    // Logging out of the browser ends the link.
    let out = server
        .send("POST", "/api/logout", &operator, &serde_json::json!({}))
        .await;
    assert_eq!(out.status, 204);
    assert_eq!(
        refused_with(connect(&server, &format!("?token={token}")).await),
        401
    );
    // Minting is rate-limited per account.
    let fresh = server.login(OPERATOR).await;
    let statuses: Vec<u16> = {
        let mut s = Vec::new();
        for _ in 0..12 {
            s.push(ask_for_token(&server, &fresh).await.status);
        }
        s
    };
    assert!(statuses.contains(&429), "{statuses:?}");
    assert_eq!(
        statuses.iter().filter(|&&s| s == 200).count(),
        9,
        "{statuses:?}"
    );
    server.stop().await;
}
