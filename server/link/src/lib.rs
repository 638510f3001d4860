//! `scoopnet-link`: cells on their own machines, over [Zenoh](https://zenoh.io).
//!
//! A cell agent ([`agent::run`], `scoopnet cell`) runs one cell where its camera is: the cell
//! (a simulator today, a driver later), perception, and the recordings on its own disk, so a
//! network outage loses nothing. It publishes live height-maps and depth previews, state
//! estimates, events and its status, and answers the server's requests on a queryable. The
//! server drives it through [`remote::RemoteLink`], a [`scoopnet_cells::CellLink`] like a cell
//! in its own process, so the cell runtime, planner, runs and UI do not change.
//!
//! ```text
//!   scoopnet cell (agent)                          scoopnet serve
//!   Cell ─► LocalLink (perception, MCAP) ──zenoh──► RemoteLink ─► cell runtime ─► web
//!            ▲   publishes live/ state/ status/ events/, token alive
//!            └── answers rpc (observe, act, goal, event, reset, stop recording)
//! ```
//!
//! Recordings are written on the agent's disk, and the server copies each finished one into
//! its own recordings folder ([`files`]), where they are listed, downloaded and replayed like
//! its own cells' recordings.
//!
//! The server listens; agents connect and authenticate with a user name and password checked
//! against the server's dictionary file (Zenoh's `usrpwd`), so a peer without credentials
//! cannot publish as a cell; and every request the server sends is signed with the agent's
//! password ([`sign`]), so a peer posing as the server cannot make a cell act. The key expressions and payloads are in
//! [`protocol`] and ARCHITECTURE.md.

//!
//! Without the `zenoh` feature (on by default) the crate is only what a server needs to read
//! and check its `[link]` settings and the protocol's types: no transport, no agent.

#[cfg(feature = "zenoh")]
pub mod agent;
#[cfg(feature = "zenoh")]
mod ask;
#[cfg(feature = "zenoh")]
pub mod files;
#[cfg(all(test, feature = "zenoh"))]
mod loopback;
pub mod protocol;
#[cfg(feature = "zenoh")]
pub mod remote;
pub mod sign;

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// Why a link could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("{0}")]
    Config(String),
}

#[cfg(feature = "zenoh")]
impl From<zenoh::Error> for LinkError {
    fn from(e: zenoh::Error) -> Self {
        LinkError::Zenoh(e.to_string())
    }
}

/// How a process joins the cells' Zenoh network (the `[link]` table of a config file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohOptions {
    /// Endpoints to listen on (the server: `tcp/0.0.0.0:7447`); none for an agent.
    pub listen: Vec<String>,
    /// Endpoints to connect to (an agent: the server's); retried until they answer.
    pub connect: Vec<String>,
    /// This process's user name and password (an agent's, checked by the server).
    pub user: Option<String>,
    pub password: Option<String>,
    /// `user:password` lines of the peers allowed to connect (the server's). With it, a peer
    /// without matching credentials is refused.
    pub dictionary_file: Option<PathBuf>,
    /// A link that stays silent this long is dropped (ms): a cable pulled or a host gone is
    /// seen within it; a killed process at once (its socket closes).
    pub lease_ms: u64,
    /// The server's: which cells each agent user may serve, beyond the default (user
    /// `cellN` serves cell N and nothing else). An agent answering for a cell its user may not
    /// serve is refused, and so is everything it sends.
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub agent_cells: std::collections::BTreeMap<String, Vec<u8>>,
    /// An agent's, for `tls/` endpoints: the CA certificate (PEM) the server's link
    /// certificate is checked against (its host name or IP address must be in it).
    pub tls_ca: Option<PathBuf>,
    /// The server's, for `tls/` endpoints it listens on: its certificate chain and key (PEM).
    pub tls_cert: Option<PathBuf>,
    pub tls_key: Option<PathBuf>,
}

/// Whether agent user `user` may serve `cell`: listed for it in `agent_cells`, or (when the
/// user is not listed) named `cellN` for that cell.
pub fn may_serve(
    user: &str,
    cell: scoopnet_world::CellId,
    agent_cells: &std::collections::BTreeMap<String, Vec<u8>>,
) -> bool {
    cells_of(user, agent_cells).contains(&cell.0)
}

/// The cells agent user `user` may serve (see [`may_serve`]).
pub fn cells_of(user: &str, agent_cells: &std::collections::BTreeMap<String, Vec<u8>>) -> Vec<u8> {
    match agent_cells.get(user) {
        Some(cells) => cells.clone(),
        None => user
            .strip_prefix("cell")
            .and_then(|n| n.parse::<u8>().ok())
            .filter(|n| user == format!("cell{n}"))
            .into_iter()
            .collect(),
    }
}

/// The server's Zenoh access control (its `access_control` setting): the transport's own
/// enforcement of [`may_serve`]. Zenoh names each connected peer by the user it authenticated
/// as (`usrpwd`), so each agent user may, on the server's session, publish, declare a
/// queryable or a liveliness token and answer queries only under `scoopnet/cell/N/**` for its
/// own cells N, and watch the server's token; the server sends it queries and subscriptions
/// for those keys only. Anything else is denied (`default_permission: deny`): a peer whose user
/// serves cell 2 cannot even declare cell 1's queryable, so it is never asked, and its
/// messages under cell 1's keys are dropped before any subscriber sees them.
pub fn access_control(
    users: &[String],
    agent_cells: &std::collections::BTreeMap<String, Vec<u8>>,
) -> serde_json::Value {
    use serde_json::json;
    let mut users = users.to_vec();
    users.sort();
    let mut cells: Vec<u8> = users
        .iter()
        .flat_map(|user| cells_of(user, agent_cells))
        .collect();
    cells.sort_unstable();
    cells.dedup();
    let mut rules = vec![json!({
        "id": "server-alive",
        "permission": "allow",
        "flows": ["ingress", "egress"],
        "messages": ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
        "key_exprs": [protocol::SERVER_ALIVE],
    })];
    for cell in &cells {
        let keys = format!("scoopnet/cell/{cell}/**");
        rules.push(json!({
            "id": format!("cell{cell}-from-agent"),
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["put", "delete", "declare_queryable", "reply", "liveliness_token"],
            "key_exprs": [keys],
        }));
        rules.push(json!({
            "id": format!("cell{cell}-to-agent"),
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["query", "declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            "key_exprs": [keys],
        }));
    }
    let subjects: Vec<_> = users
        .iter()
        .enumerate()
        .map(|(k, user)| json!({ "id": format!("agent-{k}"), "usernames": [user] }))
        .collect();
    let policies: Vec<_> = users
        .iter()
        .enumerate()
        .map(|(k, user)| {
            let mut rules = vec!["server-alive".to_owned()];
            for cell in cells_of(user, agent_cells) {
                rules.push(format!("cell{cell}-from-agent"));
                rules.push(format!("cell{cell}-to-agent"));
            }
            json!({ "id": format!("agent-{k}"), "rules": rules, "subjects": [format!("agent-{k}")] })
        })
        .collect();
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

impl Default for ZenohOptions {
    fn default() -> Self {
        Self {
            listen: Vec::new(),
            connect: Vec::new(),
            user: None,
            password: None,
            dictionary_file: None,
            lease_ms: 1000,
            agent_cells: Default::default(),
            tls_ca: None,
            tls_cert: None,
            tls_key: None,
        }
    }
}

impl ZenohOptions {
    #[cfg(feature = "zenoh")]
    /// The Zenoh configuration: a peer on exactly these endpoints, no multicast or gossip
    /// scouting (cells are found by their endpoints, not by broadcast), a short lease.
    pub fn config(&self) -> Result<zenoh::Config, LinkError> {
        fn json<T: Serialize + ?Sized>(value: &T) -> String {
            serde_json::to_string(value).expect("plain values serialise")
        }
        let mut config = zenoh::Config::default();
        let mut set = |key: &str, value: String| {
            config
                .insert_json5(key, &value)
                .map_err(|e| LinkError::Config(format!("zenoh setting {key} = {value}: {e}")))
        };
        set("mode", json(&"peer"))?;
        set("listen/endpoints", json(&self.listen))?;
        set("connect/endpoints", json(&self.connect))?;
        set("scouting/multicast/enabled", "false".into())?;
        set("scouting/gossip/enabled", "false".into())?;
        if self.lease_ms < 100 {
            return Err(LinkError::Config(format!(
                "lease_ms = {}: at least 100 ms",
                self.lease_ms
            )));
        }
        set("transport/link/tx/lease", self.lease_ms.to_string())?;
        self.tls(&mut set)?;
        match (&self.user, &self.password) {
            (Some(user), Some(password)) => {
                set("transport/auth/usrpwd/user", json(user))?;
                set("transport/auth/usrpwd/password", json(password))?;
            }
            (None, None) => {}
            _ => {
                return Err(LinkError::Config(
                    "a user needs a password and a password a user".into(),
                ));
            }
        }
        if let Some(file) = &self.dictionary_file {
            let text = std::fs::read_to_string(file).map_err(|e| {
                LinkError::Config(format!("reading the dictionary {}: {e}", file.display()))
            })?;
            if !text.lines().any(|l| l.contains(':')) {
                return Err(LinkError::Config(format!(
                    "the dictionary {} has no `user:password` line",
                    file.display()
                )));
            }
            set(
                "transport/auth/usrpwd/dictionary_file",
                json(&file.display().to_string()),
            )?;
            let users: Vec<String> = sign::read_dictionary(file)?.into_keys().collect();
            set(
                "access_control",
                access_control(&users, &self.agent_cells).to_string(),
            )?;
        }
        Ok(config)
    }

    /// The TLS link's files: each must be readable, and a `tls/` endpoint needs its side's.
    #[cfg(feature = "zenoh")]
    fn tls(
        &self,
        set: &mut impl FnMut(&str, String) -> Result<(), LinkError>,
    ) -> Result<(), LinkError> {
        let tls = |endpoints: &[String]| endpoints.iter().any(|e| e.starts_with("tls/"));
        let file = |setting: &str, path: &PathBuf| {
            std::fs::metadata(path).map_err(|e| {
                LinkError::Config(format!("link.{setting} {}: {e}", path.display()))
            })?;
            Ok::<_, LinkError>(
                serde_json::to_string(&path.display().to_string()).expect("a string"),
            )
        };
        if tls(&self.listen) && (self.tls_cert.is_none() || self.tls_key.is_none()) {
            return Err(LinkError::Config(
                "a tls/ endpoint to listen on needs link.tls_cert and link.tls_key".into(),
            ));
        }
        if tls(&self.connect) && self.tls_ca.is_none() {
            return Err(LinkError::Config(
                "a tls/ endpoint to connect to needs link.tls_ca (the CA that signed the \
                 server's link certificate)"
                    .into(),
            ));
        }
        if let Some(ca) = &self.tls_ca {
            set(
                "transport/link/tls/root_ca_certificate",
                file("tls_ca", ca)?,
            )?;
        }
        if let (Some(cert), Some(key)) = (&self.tls_cert, &self.tls_key) {
            set(
                "transport/link/tls/listen_certificate",
                file("tls_cert", cert)?,
            )?;
            set(
                "transport/link/tls/listen_private_key",
                file("tls_key", key)?,
            )?;
        }
        Ok(())
    }

    /// Opens a Zenoh session with [`ZenohOptions::config`].
    #[cfg(feature = "zenoh")]
    pub fn open(&self) -> Result<zenoh::Session, LinkError> {
        use zenoh::Wait as _;
        Ok(zenoh::open(self.config()?).wait()?)
    }
}

#[cfg(all(test, feature = "zenoh"))]
mod tests {
    use super::*;

    #[test]
    fn bad_link_settings_are_refused_naming_the_problem() {
        let short = ZenohOptions {
            lease_ms: 10,
            ..Default::default()
        };
        assert!(short.config().unwrap_err().to_string().contains("lease_ms"));
        let half = ZenohOptions {
            user: Some("cell1".into()),
            ..Default::default()
        };
        assert!(half.config().unwrap_err().to_string().contains("password"));
        let dir = std::env::temp_dir().join(format!("scoopnet-link-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let empty = dir.join("empty.txt");
        std::fs::write(&empty, "\n").unwrap();
        let no_lines = ZenohOptions {
            dictionary_file: Some(empty),
            ..Default::default()
        };
        assert!(
            no_lines
                .config()
                .unwrap_err()
                .to_string()
                .contains("no `user:password` line")
        );
        let missing = ZenohOptions {
            dictionary_file: Some(dir.join("absent.txt")),
            ..Default::default()
        };
        assert!(
            missing
                .config()
                .unwrap_err()
                .to_string()
                .contains("absent.txt")
        );
        let good = dir.join("agents.txt");
        std::fs::write(&good, "cell1:secret\n").unwrap();
        let server = ZenohOptions {
            listen: vec!["tcp/127.0.0.1:0".into()],
            dictionary_file: Some(good),
            ..Default::default()
        };
        assert!(server.config().is_ok());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
