//! The `/ws` endpoint over a real TCP socket: greeting, heartbeats, shutdown.

use std::time::Duration;

use app::wire::{Role, ServerMessage, WIRE_VERSION};
use futures_util::StreamExt;
use scoopnet_tests::{TestServer, VIEWER};
use tokio_tungstenite::tungstenite::Message;

#[tokio::test]
async fn hello_then_heartbeats_every_second_with_increasing_seq() {
    let server = TestServer::replaying("ws-heartbeat", 1).await;
    let cookie = server.login(VIEWER).await;
    let mut socket = server.ws(Some(&cookie), None).await.unwrap();
    let mut beats = Vec::new();
    let mut hello = None;
    while beats.len() < 2 {
        let message = tokio::time::timeout(Duration::from_secs(3), socket.next())
            .await
            .expect("a message within 3 s")
            .expect("socket open")
            .expect("valid frame");
        if let Message::Text(text) = message {
            match ServerMessage::from_json(&text).unwrap() {
                ServerMessage::Heartbeat(beat) => beats.push(beat),
                ServerMessage::Hello(h) => {
                    assert!(beats.is_empty(), "hello comes first");
                    hello = Some(h);
                }
                _ => {}
            }
        }
    }
    let hello = hello.expect("a hello");
    assert_eq!((hello.user.as_str(), hello.role), (VIEWER.0, Role::Viewer));
    assert_eq!(hello.cells, vec![1]);
    assert_eq!(beats[0].seq, 0);
    assert_eq!(beats[1].seq, 1);
    assert_eq!(beats[0].wire_version, WIRE_VERSION);
    assert_eq!(beats[0].boot_id, server.state.boot_id());
    let gap_s = beats[1].uptime_s - beats[0].uptime_s;
    assert!((0.8..1.5).contains(&gap_s), "heartbeats {gap_s} s apart");
    server.stop().await;
}

#[tokio::test]
async fn shutdown_closes_open_sockets_with_going_away() {
    let server = TestServer::replaying("ws-shutdown", 1).await;
    let cookie = server.login(VIEWER).await;
    let mut socket = server.ws(Some(&cookie), None).await.unwrap();
    let _first = socket.next().await;
    server.state.begin_shutdown();
    let close = tokio::time::timeout(Duration::from_secs(3), async {
        while let Some(Ok(message)) = socket.next().await {
            if let Message::Close(frame) = message {
                return frame;
            }
        }
        None
    })
    .await
    .expect("closed within 3 s")
    .expect("a close frame");
    assert_eq!(u16::from(close.code), 1001);
    server.stop().await;
}
