//! Messages exchanged between the browser and the server.
//!
//! This module compiles for both wasm32 and the host and depends on nothing but serde, so the
//! browser and the server agree on every field by construction. Control and status messages are
//! JSON text frames; bulk grids (height-maps, depth previews) will travel as binary frames whose
//! layout is documented in `ARCHITECTURE.md`.

use serde::{Deserialize, Serialize};

/// Version of the websocket protocol. Bumped on any incompatible change to these types.
pub const WIRE_VERSION: u16 = 1;

/// The websocket endpoint's path on the server.
pub const WS_PATH: &str = "/ws";

/// A message the server pushes to a browser over `/ws`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage {
    /// Sent once per second on every socket, so the browser can tell that the link is alive.
    Heartbeat(Heartbeat),
}

/// The server's liveness report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Heartbeat {
    /// Protocol version the server speaks ([`WIRE_VERSION`]).
    pub wire_version: u16,
    /// Wall-clock time on the server, milliseconds since the Unix epoch.
    pub server_time_ms: u64,
    /// Seconds since this server process started.
    pub uptime_s: f64,
    /// Random per-process identifier: it changes when the server restarts.
    pub boot_id: u64,
    /// Heartbeats sent on this socket so far, starting at 0.
    pub seq: u64,
}

impl ServerMessage {
    /// Serialises to the JSON text that goes in one websocket text frame.
    pub fn to_json(&self) -> String {
        // Serialising these plain structs cannot fail.
        serde_json::to_string(self).expect("ServerMessage serialises")
    }

    /// Parses one websocket text frame.
    pub fn from_json(text: &str) -> Result<Self, serde_json::Error> {
        serde_json::from_str(text)
    }
}

/// The state of the browser's link to the server, as the shell's indicator shows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConnectionState {
    /// The first connection attempt has not completed yet.
    Connecting,
    /// The socket is open and heartbeats arrive.
    Connected,
    /// The socket closed; the browser retries with exponential backoff.
    Reconnecting,
}

impl ConnectionState {
    /// The label shown in the shell and matched by the end-to-end tests.
    pub fn label(self) -> &'static str {
        match self {
            ConnectionState::Connecting => "connecting",
            ConnectionState::Connected => "connected",
            ConnectionState::Reconnecting => "reconnecting",
        }
    }
}

/// Delay before reconnect attempt `attempt` (0-based): 250 ms doubling up to 5 s.
pub fn reconnect_backoff_ms(attempt: u32) -> u32 {
    const FIRST_MS: u32 = 250;
    const MAX_MS: u32 = 5_000;
    FIRST_MS.saturating_mul(1u32 << attempt.min(16)).min(MAX_MS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heartbeat_round_trips_through_json() {
        let message = ServerMessage::Heartbeat(Heartbeat {
            wire_version: WIRE_VERSION,
            server_time_ms: 1_765_000_000_000,
            uptime_s: 12.5,
            boot_id: 42,
            seq: 7,
        });
        let text = message.to_json();
        assert!(text.contains(r#""type":"heartbeat""#), "{text}");
        assert_eq!(ServerMessage::from_json(&text).unwrap(), message);
    }

    #[test]
    fn unknown_message_type_is_an_error() {
        assert!(ServerMessage::from_json(r#"{"type":"nope"}"#).is_err());
    }

    #[test]
    fn backoff_doubles_then_caps() {
        assert_eq!(reconnect_backoff_ms(0), 250);
        assert_eq!(reconnect_backoff_ms(1), 500);
        assert_eq!(reconnect_backoff_ms(4), 4_000);
        assert_eq!(reconnect_backoff_ms(5), 5_000);
        assert_eq!(reconnect_backoff_ms(100), 5_000);
    }
}
