//! Helpers for scoopnet's headless cross-crate tests: start the real server on a free port
//! (cells from replayed fixture recordings, or small simulated trays), log in, and talk to it
//! over real TCP with [`scoopnet_web::client`].

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use scoopnet_planner::ModelRegistry;
pub use scoopnet_web::client::{HttpResponse, Socket};
use scoopnet_web::config::ServeConfig;
use scoopnet_web::users::{Role, Users};
use scoopnet_web::{self as web, WebState};
use scoopnet_world::SimConfig;

/// The operator account every test server has.
pub const OPERATOR: (&str, &str) = ("ada", "analytical engine");
/// The viewer account every test server has.
pub const VIEWER: (&str, &str) = ("vic", "only looking, thanks");

/// The checked-in recording of one simulated cell (320 × 240 camera).
pub fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/cell1-sim-seed7.mcap")
}

/// The fixture's simulator settings: a 320 × 240 camera, so simulated test cells are cheap.
pub fn small_sim() -> SimConfig {
    SimConfig::from_toml_file(
        &PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/half-res-camera.toml"),
    )
    .expect("fixture sim config")
}

/// The volume of a JSON grid (`heights_mm` in mm over 1 cm cells), cm³.
pub fn grid_volume_cm3(grid: &serde_json::Value) -> f64 {
    grid["heights_mm"]
        .as_array()
        .expect("a grid")
        .iter()
        .map(|h| h.as_f64().expect("a height"))
        .sum::<f64>()
        / 10.0
}

/// A fresh, empty folder under the system temp dir.
pub fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("scoopnet-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

/// A users file with [`OPERATOR`] and [`VIEWER`].
pub fn write_users(path: &Path) {
    let mut users = Users::default();
    users
        .add(OPERATOR.0, Role::Operator, OPERATOR.1, false)
        .unwrap();
    users.add(VIEWER.0, Role::Viewer, VIEWER.1, false).unwrap();
    users.save(path).unwrap();
}

/// The heuristic, the oracle and the random policy: the models a server has without weights.
pub fn basic_models(sim: &SimConfig) -> ModelRegistry {
    ModelRegistry::without_nets(sim, 7)
}

/// A server running on `127.0.0.1:0` inside the test's runtime. Dropping it stops serving
/// (call [`TestServer::stop`] to also stop the cells and finish their recordings).
pub struct TestServer {
    pub addr: SocketAddr,
    pub state: WebState,
    pub dir: PathBuf,
    task: tokio::task::JoinHandle<()>,
}

impl TestServer {
    /// Cells replaying the fixture, `cells` of them.
    pub async fn replaying(name: &str, cells: usize) -> Self {
        Self::start(name, |config| config.replay = vec![fixture(); cells]).await
    }

    /// Small simulated cells (320 × 240 camera).
    pub async fn simulated(name: &str, cells: u8) -> Self {
        Self::start(name, |config| config.cells = cells).await
    }

    /// A server with its own data dir and users file, the heuristic and the oracle; `adjust`
    /// changes the config first.
    pub async fn start(name: &str, adjust: impl FnOnce(&mut ServeConfig)) -> Self {
        Self::with_models(name, adjust, basic_models).await
    }

    /// As [`TestServer::start`], with the models `models` builds.
    pub async fn with_models(
        name: &str,
        adjust: impl FnOnce(&mut ServeConfig),
        models: impl FnOnce(&SimConfig) -> ModelRegistry,
    ) -> Self {
        let dir = temp_dir(name);
        let users_file = dir.join("users.toml");
        write_users(&users_file);
        let mut config = ServeConfig {
            addr: SocketAddr::from(([127, 0, 0, 1], 0)),
            users: Some(users_file),
            data_dir: dir.join("data"),
            fps: 30.0,
            ..ServeConfig::default()
        };
        adjust(&mut config);
        let sim = small_sim();
        let models = models(&sim);
        let state = web::start(&config, sim.clone(), models).expect("server starts");
        let listener = tokio::net::TcpListener::bind(config.addr)
            .await
            .expect("bind port 0");
        let addr = listener.local_addr().expect("local addr");
        let serving = state.clone();
        let tls = config
            .tls_cert
            .as_ref()
            .zip(config.tls_key.as_ref())
            .map(|(cert, key)| {
                web::tls::server_config(cert, key).expect("the test's certificate loads")
            });
        let task = tokio::spawn(async move {
            match tls {
                Some(tls) => {
                    let listener = web::tls::TlsListener::new(listener, tls).expect("TLS listener");
                    web::serve(listener, serving, std::future::pending()).await
                }
                None => web::serve(listener, serving, std::future::pending()).await,
            }
            .expect("server runs");
        });
        Self {
            addr,
            state,
            dir,
            task,
        }
    }

    pub fn ws_url(&self) -> String {
        format!("ws://{}{}", self.addr, app::wire::WS_PATH)
    }

    pub fn origin(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Logs in and returns the session cookie (`name=value`).
    pub async fn login(&self, (user, password): (&str, &str)) -> String {
        scoopnet_web::client::login(self.addr, user, password)
            .await
            .expect("login")
    }

    /// One HTTP request over a fresh connection, with this server's own Origin on requests
    /// that carry a body.
    pub async fn request(
        &self,
        method: &str,
        path: &str,
        cookie: Option<&str>,
        body: Option<&str>,
    ) -> HttpResponse {
        let origin = self.origin();
        let mut headers: Vec<(&str, &str)> = Vec::new();
        if let Some(cookie) = cookie {
            headers.push(("cookie", cookie));
        }
        if method != "GET" {
            headers.push(("origin", &origin));
        }
        http(self.addr, method, path, &headers, body.map(str::as_bytes)).await
    }

    /// Opens `/ws` with an optional session cookie and Origin header.
    pub async fn ws(
        &self,
        cookie: Option<&str>,
        origin: Option<&str>,
    ) -> Result<Socket, tokio_tungstenite::tungstenite::Error> {
        scoopnet_web::client::websocket(self.addr, cookie, origin).await
    }

    /// GET with a session.
    pub async fn get(&self, path: &str, cookie: &str) -> HttpResponse {
        self.request("GET", path, Some(cookie), None).await
    }

    /// POST (or PUT) JSON with a session.
    pub async fn send(
        &self,
        method: &str,
        path: &str,
        cookie: &str,
        body: &serde_json::Value,
    ) -> HttpResponse {
        self.request(method, path, Some(cookie), Some(&body.to_string()))
            .await
    }

    /// Sets cell `cell`'s goal (a `GoalRequest` as JSON); panics unless the server takes it.
    pub async fn set_goal(&self, cell: u8, cookie: &str, goal: &serde_json::Value) {
        let path = format!("/api/cells/{cell}/goal");
        let answer = self.send("PUT", &path, cookie, goal).await;
        assert_eq!(answer.status, 200, "setting a goal: {}", answer.text());
    }

    /// Stops the cells (runs aborted, recordings finished) and the server.
    pub async fn stop(self) {
        self.state.begin_shutdown();
        let fleet = self.state.fleet.clone();
        tokio::task::spawn_blocking(move || fleet.shutdown())
            .await
            .unwrap();
        self.task.abort();
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// One HTTP request (panics if the server does not answer).
pub async fn http(
    addr: SocketAddr,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: Option<&[u8]>,
) -> HttpResponse {
    scoopnet_web::client::http(addr, method, path, headers, body)
        .await
        .expect("an HTTP answer")
}
