//! Checkpoints: a folder with `config.json` (which net, its size) beside `weights.bpk` (burn's
//! burnpack record), so a checkpoint reloads itself by path.

use std::path::{Path, PathBuf};

use burn::prelude::*;
use serde::{Deserialize, Serialize};

use super::dynamics::{ScoopDumpNet, SingleNet};
use super::layers::NetConfig;
use super::value::{ValueNet, ValueNetConfig};

/// Which net a checkpoint holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NetKind {
    Single,
    ScoopDump,
    Value,
}

/// A checkpoint that cannot be written or used, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("checkpoint {path}: config.json is not a scoopnet net config: {message}")]
    BadConfig { path: PathBuf, message: String },
    #[error("checkpoint {path} holds a {found:?} net, expected {expected:?}")]
    WrongKind {
        path: PathBuf,
        expected: NetKind,
        found: NetKind,
    },
    #[error("checkpoint {path}: the weights do not match its config.json: {message}")]
    Weights { path: PathBuf, message: String },
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CheckpointConfig {
    kind: NetKind,
    net: NetConfig,
    /// Map size (the value-net's fully connected layer depends on it).
    height: usize,
    width: usize,
}

/// A loaded net.
// Built once per checkpoint load: the variants' size difference costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum Checkpoint {
    Single {
        config: NetConfig,
        net: SingleNet,
    },
    ScoopDump {
        config: NetConfig,
        net: ScoopDumpNet,
    },
    Value {
        config: ValueNetConfig,
        net: ValueNet,
    },
}

const CONFIG_FILE: &str = "config.json";
const WEIGHTS_FILE: &str = "weights.bpk";

impl Checkpoint {
    pub fn kind(&self) -> NetKind {
        match self {
            Checkpoint::Single { .. } => NetKind::Single,
            Checkpoint::ScoopDump { .. } => NetKind::ScoopDump,
            Checkpoint::Value { .. } => NetKind::Value,
        }
    }

    /// Writes `dir/config.json` and `dir/weights.bpk` (creating `dir`).
    pub fn save(&self, dir: &Path) -> Result<(), CheckpointError> {
        let io = |source| CheckpointError::Io {
            path: dir.to_owned(),
            source,
        };
        std::fs::create_dir_all(dir).map_err(io)?;
        let (net, height, width) = match self {
            Checkpoint::Single { config, .. } | Checkpoint::ScoopDump { config, .. } => {
                (config.clone(), 48, 64)
            }
            Checkpoint::Value { config, .. } => (config.net.clone(), config.height, config.width),
        };
        let meta = CheckpointConfig {
            kind: self.kind(),
            net,
            height,
            width,
        };
        let json = serde_json::to_string_pretty(&meta).expect("config serialises");
        std::fs::write(dir.join(CONFIG_FILE), json).map_err(io)?;
        let weights = dir.join(WEIGHTS_FILE);
        let record = match self {
            Checkpoint::Single { net, .. } => net.clone().into_record(),
            Checkpoint::ScoopDump { net, .. } => net.clone().into_record(),
            Checkpoint::Value { net, .. } => net.clone().into_record(),
        };
        record.save(&weights).map_err(|e| CheckpointError::Weights {
            path: weights,
            message: e.to_string(),
        })
    }

    /// Copies the checkpoint folder `from` (its config and weights) into `to`, creating it.
    pub fn copy_dir(from: &Path, to: &Path) -> Result<(), CheckpointError> {
        std::fs::create_dir_all(to).map_err(|source| CheckpointError::Io {
            path: to.to_owned(),
            source,
        })?;
        for file in [CONFIG_FILE, WEIGHTS_FILE] {
            std::fs::copy(from.join(file), to.join(file)).map_err(|source| {
                CheckpointError::Io {
                    path: from.join(file),
                    source,
                }
            })?;
        }
        Ok(())
    }

    /// Loads a checkpoint folder onto `device`; with `expected`, refuses another kind of net.
    pub fn load(
        dir: &Path,
        device: &Device,
        expected: Option<NetKind>,
    ) -> Result<Self, CheckpointError> {
        let config_path = dir.join(CONFIG_FILE);
        let text = std::fs::read_to_string(&config_path).map_err(|source| CheckpointError::Io {
            path: config_path.clone(),
            source,
        })?;
        let meta: CheckpointConfig =
            serde_json::from_str(&text).map_err(|e| CheckpointError::BadConfig {
                path: config_path.clone(),
                message: e.to_string(),
            })?;
        if let Some(expected) = expected
            && expected != meta.kind
        {
            return Err(CheckpointError::WrongKind {
                path: dir.to_owned(),
                expected,
                found: meta.kind,
            });
        }
        let weights = dir.join(WEIGHTS_FILE);
        let record =
            burn::store::ModuleRecord::load(&weights).map_err(|e| CheckpointError::Weights {
                path: weights.clone(),
                message: e.to_string(),
            })?;
        let bad = |e: burn::store::RecordError| CheckpointError::Weights {
            path: weights.clone(),
            message: e.to_string(),
        };
        Ok(match meta.kind {
            NetKind::Single => {
                let net = SingleNet::new(&meta.net, device)
                    .try_load_record(record)
                    .map_err(bad)?;
                Checkpoint::Single {
                    config: meta.net,
                    net,
                }
            }
            NetKind::ScoopDump => {
                let net = ScoopDumpNet::new(&meta.net, device)
                    .try_load_record(record)
                    .map_err(bad)?;
                Checkpoint::ScoopDump {
                    config: meta.net,
                    net,
                }
            }
            NetKind::Value => {
                let config = ValueNetConfig::new(meta.net)
                    .with_height(meta.height)
                    .with_width(meta.width);
                let net = config.init(device).try_load_record(record).map_err(bad)?;
                Checkpoint::Value { config, net }
            }
        })
    }
}
