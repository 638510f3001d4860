//! `scoopnet serve` settings, loadable from TOML.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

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
/// users_file = "users.toml"
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServeConfig {
    /// Address the HTTP and websocket server listens on.
    pub addr: SocketAddr,
    /// Folder holding the built browser bundle: `pkg/scoopnet.js`, `pkg/scoopnet_bg.wasm`
    /// and `pkg/scoopnet.css` (written by `make site`).
    pub site_root: PathBuf,
    /// Operator accounts (created with one random-password operator on a first start).
    pub users_file: PathBuf,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            addr: SocketAddr::from(([127, 0, 0, 1], 3000)),
            site_root: PathBuf::from("target/site"),
            users_file: PathBuf::from("users.toml"),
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
    fn bad_address_names_the_field() {
        let error = ConfigFile::from_toml("[server]\naddr = \"nowhere\"\n").unwrap_err();
        assert!(error.to_string().contains("addr"), "{error}");
    }
}
