//! Helpers for scoopnet's headless cross-crate tests: start the real server on a free port.

use std::net::SocketAddr;

use scoopnet::config::ServeConfig;
use scoopnet::web::{self, WebState};

/// A server running on `127.0.0.1:0` inside the test's runtime. Dropping it stops the server.
pub struct TestServer {
    pub addr: SocketAddr,
    pub state: WebState,
    task: tokio::task::JoinHandle<()>,
}

impl TestServer {
    /// Binds a free loopback port and serves the full router on it.
    pub async fn start() -> Self {
        let config = ServeConfig {
            addr: SocketAddr::from(([127, 0, 0, 1], 0)),
            ..ServeConfig::default()
        };
        let listener = tokio::net::TcpListener::bind(config.addr)
            .await
            .expect("bind port 0");
        let addr = listener.local_addr().expect("local addr");
        let state = WebState::new(&config);
        let router = web::router(state.clone());
        let task = tokio::spawn(async move {
            axum::serve(listener, router).await.expect("server runs");
        });
        Self { addr, state, task }
    }

    pub fn ws_url(&self) -> String {
        format!("ws://{}{}", self.addr, app::wire::WS_PATH)
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        self.task.abort();
    }
}
