//! `scoopnet serve` settings, loadable from TOML.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use scoopnet_recording::retention::RetentionPolicy;
use serde::{Deserialize, Serialize};

/// How to build the binary with everything (what an error about a left-out feature says).
pub const FULL_BUILD: &str =
    "build everything with `cargo build --release -p scoopnet` (target/release/scoopnet)";

/// Errors from loading a configuration file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("reading config file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("parsing config file {path}: {source}")]
    Parse {
        path: PathBuf,
        source: toml::de::Error,
    },
}

/// Settings of the web server. Every field has a default; a TOML file may set any subset.
///
/// ```toml
/// [server]
/// addr = "127.0.0.1:3000"
/// site_root = "target/site"
/// data_dir = "data"          # users.toml, sessions.json, recordings/, runs/, goals/
/// users_file = "data/users.toml"   # default: users.toml in data_dir
/// cells = 7
/// fps = 30.0
/// seed = 1
/// record_live_depth_hz = 0.5
/// allowed_origins = []       # beside the server's own
/// session_hours = 12
/// operator_cem_evaluations = 65536   # candidates × iterations per search
/// fault_injection = false
/// tls_cert = "cert.pem"      # HTTPS with this certificate chain (PEM) ...
/// tls_key = "key.pem"        # ... and its key; without them, plain HTTP
///
/// [server.recordings]        # retention: see scoopnet_recording::retention
/// budget_gb = 100.0
/// idle_keep_hours = 24.0
/// rotate_minutes = 60.0
/// rotate_mb = 1024.0
///
/// [server.foxglove]          # live cells for Foxglove at /foxglove: see scoopnet_web::foxglove
/// enabled = false
/// max_clients = 8
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServeConfig {
    /// Address the HTTP and websocket server listens on.
    pub addr: SocketAddr,
    /// Folder holding the built browser bundle: `pkg/scoopnet.js`, `pkg/scoopnet_bg.wasm`
    /// and `pkg/scoopnet.css` (written by `make site`).
    pub site_root: PathBuf,
    /// Operator accounts (created with one random-password operator on a first start);
    /// default `data_dir/users.toml`. See [`ServeConfig::users_file`].
    #[serde(rename = "users_file")]
    pub users: Option<PathBuf>,
    /// The server's state: accounts (`users.toml`), sessions, recordings (`recordings/`), run
    /// history (`runs/`) and saved goals (`goals/`).
    pub data_dir: PathBuf,
    /// Simulated cells (ignored when `--replay` gives recordings instead).
    pub cells: u8,
    /// Camera frames per second per cell.
    pub fps: f64,
    /// Seeds the simulated trays (cell n gets seed + n).
    pub seed: u64,
    /// Simulator settings (TOML, as `scoopnet sim config` prints); default: the built-in.
    pub sim_config: Option<PathBuf>,
    /// Live depth frames recorded per second per cell, beside every frame of a state estimate
    /// (a 640 × 480 frame is about 0.3 MB compressed).
    pub record_live_depth_hz: f64,
    /// Origins, beside the server's own, allowed to make mutating requests and open `/ws`.
    pub allowed_origins: Vec<String>,
    /// Login sessions last this long.
    pub session_hours: u64,
    /// Lets operators make a cell panic (`POST /api/cells/N/fault`): for tests of the
    /// supervisor only.
    pub fault_injection: bool,
    /// Recordings to run as cells instead of simulators (`--replay`).
    pub replay: Vec<PathBuf>,
    /// The largest CEM search (candidates × iterations) an operator's preview, or one action
    /// of a run, may ask for. 65,536 is about three minutes of the scoop & dump-net on two
    /// cores; viewers are held to 1,024 × 5.
    pub operator_cem_evaluations: usize,
    /// How long recordings are kept and how much disk they may use.
    pub recordings: RetentionPolicy,
    /// The live cells for Foxglove at `/foxglove` (off by default; see [`crate::foxglove`]).
    pub foxglove: crate::foxglove::FoxgloveConfig,
    /// Cell numbers served by cell agents on their own machines (`scoopnet cell`) instead of
    /// simulators in this process; `--remote-cells 1,2`. Each must be in `1..=cells`.
    pub remote_cells: Vec<u8>,
    /// How the agents reach this server (`[server.link]`): where it listens, the dictionary of
    /// agents' user names and passwords, the lease. Used only with `remote_cells`.
    pub link: scoopnet_link::ZenohOptions,
    /// Cell numbers that run the particle world (beans as rigid grains in rapier) instead of
    /// the height-field simulator; `--particle-cells 3`, or `--world particles` for all. An
    /// action there takes about 2 s of one core.
    pub particle_cells: Vec<u8>,
    /// The particle world's grains and time step (`[server.particles]`).
    pub particles: scoopnet_particles::ParticleConfig,
    /// HTTPS: the server's certificate chain (PEM, leaf first) and its private key (PEM). With
    /// them the session cookie is `Secure` and answers carry HSTS; without, plain HTTP (for
    /// loopback, or behind a TLS proxy).
    pub tls_cert: Option<PathBuf>,
    pub tls_key: Option<PathBuf>,
}

impl ServeConfig {
    /// The accounts file: `users_file` if set, else `users.toml` in the data dir (so that two
    /// servers on two data dirs never share accounts by accident).
    pub fn users_file(&self) -> PathBuf {
        self.users
            .clone()
            .unwrap_or_else(|| self.data_dir.join("users.toml"))
    }

    /// Checks ranges and what this build can run, naming the field.
    pub fn validate(&self) -> Result<(), String> {
        if self.replay.is_empty() && !(1..=16).contains(&self.cells) {
            return Err(format!(
                "server.cells: must be in [1, 16], got {}",
                self.cells
            ));
        }
        for &cell in &self.remote_cells {
            if !(1..=self.cells).contains(&cell) {
                return Err(format!(
                    "server.remote_cells: cell {cell} is not one of this server's cells 1..={}",
                    self.cells
                ));
            }
        }
        for &cell in &self.particle_cells {
            if !(1..=self.cells).contains(&cell) {
                return Err(format!(
                    "server.particle_cells: cell {cell} is not one of this server's cells 1..={}",
                    self.cells
                ));
            }
            if self.remote_cells.contains(&cell) {
                return Err(format!(
                    "server.particle_cells: cell {cell} is also a remote cell (its agent decides \
                     what it runs)"
                ));
            }
        }
        if !self.particle_cells.is_empty() && !self.replay.is_empty() {
            return Err("server.particle_cells: not with --replay".into());
        }
        if !self.particle_cells.is_empty() && !cfg!(feature = "particles") {
            return Err(format!(
                "server.particle_cells: this scoopnet was built without the particle world \
                 (`make run` leaves it out); {FULL_BUILD}"
            ));
        }
        if !self.remote_cells.is_empty() && !cfg!(feature = "remote") {
            return Err(format!(
                "server.remote_cells: this scoopnet was built without the link to cell agents \
                 (`make run` leaves it out; `make run-remote` has it); {FULL_BUILD}"
            ));
        }
        self.particles
            .validate()
            .map_err(|e| format!("server.{e}"))?;
        if !self.remote_cells.is_empty() && !self.replay.is_empty() {
            return Err("server.remote_cells: not with --replay".into());
        }
        if !self.remote_cells.is_empty() && self.link.listen.is_empty() {
            return Err("server.link.listen: the agents need an endpoint to connect to".into());
        }
        if !self.remote_cells.is_empty() && self.link.dictionary_file.is_none() {
            return Err(
                "server.link.dictionary_file: remote cells need one (`user:password` lines), \
                 so that no unauthenticated peer can publish as a cell or send actions"
                    .into(),
            );
        }
        if self.tls_cert.is_some() != self.tls_key.is_some() {
            return Err(
                "server.tls_cert and server.tls_key: HTTPS needs both the certificate and its key"
                    .into(),
            );
        }
        if self.replay.len() > 16 {
            return Err(format!(
                "--replay: at most 16 files, got {}",
                self.replay.len()
            ));
        }
        if !(self.fps.is_finite() && (0.5..=120.0).contains(&self.fps)) {
            return Err(format!(
                "server.fps: must be in [0.5, 120], got {}",
                self.fps
            ));
        }
        if !(self.record_live_depth_hz.is_finite()
            && (0.0..=30.0).contains(&self.record_live_depth_hz))
        {
            return Err(format!(
                "server.record_live_depth_hz: must be in [0, 30], got {}",
                self.record_live_depth_hz
            ));
        }
        if !(1..=65_536 * 100).contains(&self.operator_cem_evaluations) {
            return Err(format!(
                "server.operator_cem_evaluations: must be in [1, 6553600], got {}",
                self.operator_cem_evaluations
            ));
        }
        self.recordings
            .validate()
            .map_err(|e| format!("server.{e}"))?;
        if !(1..=24 * 30).contains(&self.session_hours) {
            return Err(format!(
                "server.session_hours: must be in [1, 720], got {}",
                self.session_hours
            ));
        }
        Ok(())
    }
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            addr: SocketAddr::from(([127, 0, 0, 1], 3000)),
            site_root: PathBuf::from("target/site"),
            users: None,
            data_dir: PathBuf::from("data"),
            cells: 7,
            fps: 30.0,
            seed: 1,
            sim_config: None,
            record_live_depth_hz: 0.5,
            allowed_origins: Vec::new(),
            session_hours: 12,
            fault_injection: false,
            replay: Vec::new(),
            operator_cem_evaluations: 65_536,
            recordings: RetentionPolicy::default(),
            foxglove: crate::foxglove::FoxgloveConfig::default(),
            remote_cells: Vec::new(),
            link: scoopnet_link::ZenohOptions {
                listen: vec!["tcp/127.0.0.1:7447".into()],
                ..Default::default()
            },
            particle_cells: Vec::new(),
            particles: scoopnet_particles::ParticleConfig::default(),
            tls_cert: None,
            tls_key: None,
        }
    }
}

/// The whole configuration file; each subsystem owns one table.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ConfigFile {
    pub server: ServeConfig,
}

impl ConfigFile {
    /// Reads a TOML file; missing tables and fields take their defaults.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::from_toml(&text).map_err(|source| ConfigError::Parse {
            path: path.to_owned(),
            source,
        })
    }

    /// Parses TOML text.
    pub fn from_toml(text: &str) -> Result<Self, toml::de::Error> {
        toml::from_str(text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_file_gives_defaults() {
        assert_eq!(ConfigFile::from_toml("").unwrap(), ConfigFile::default());
    }

    #[test]
    fn partial_server_table_keeps_other_defaults() {
        let config = ConfigFile::from_toml("[server]\naddr = \"127.0.0.1:8080\"\n").unwrap();
        assert_eq!(config.server.addr.port(), 8080);
        assert_eq!(config.server.site_root, PathBuf::from("target/site"));
    }

    #[test]
    fn unknown_field_is_rejected_by_name() {
        let error = ConfigFile::from_toml("[server]\nadress = \"x\"\n").unwrap_err();
        assert!(error.to_string().contains("adress"), "{error}");
    }

    #[test]
    fn retention_table_parses_and_is_checked_by_name() {
        let config = ConfigFile::from_toml("[server.recordings]\nbudget_gb = 5.0\n").unwrap();
        assert_eq!(config.server.recordings.budget_bytes(), 5_000_000_000);
        assert_eq!(config.server.recordings.idle_keep_hours, 24.0);
        let mut bad = config.server.clone();
        bad.recordings.idle_keep_hours = -1.0;
        let error = bad.validate().unwrap_err();
        assert!(
            error.contains("server.recordings.idle_keep_hours"),
            "{error}"
        );
    }

    #[test]
    fn bad_address_names_the_field() {
        let error = ConfigFile::from_toml("[server]\naddr = \"nowhere\"\n").unwrap_err();
        assert!(error.to_string().contains("addr"), "{error}");
    }
}
