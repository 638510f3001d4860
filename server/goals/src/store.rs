//! The saved-goal store: goals by name in one folder (`NAME.json`, a [`GoalGrid`]), each
//! validated against the tray before it is written, each written atomically.

use std::path::{Path, PathBuf};

use scoopnet_world::clock::unix_ms_of;
use scoopnet_world::files::{Access, write_atomic};
use scoopnet_world::{HeightMap, SimConfig};

use crate::shapes::{GoalError, GoalGrid};

/// The longest goal name.
pub const MAX_NAME_CHARS: usize = 64;

/// Why a store request failed.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error(
        "goal name {name:?}: 1 to {MAX_NAME_CHARS} letters, digits, '-', '_' or '.' (not first)"
    )]
    BadName { name: String },
    #[error("no goal {name}")]
    NotFound { name: String },
    #[error(transparent)]
    Invalid(#[from] GoalError),
    #[error("goal {name}: {reason}")]
    Corrupt { name: String, reason: String },
    #[error("saving goal {name}: {source}")]
    Io {
        name: String,
        source: std::io::Error,
    },
}

/// A saved goal's summary.
#[derive(Debug, Clone, PartialEq)]
pub struct SavedGoal {
    pub name: String,
    pub volume_cm3: f64,
    pub max_mm: f32,
    pub modified_unix_ms: u64,
}

/// Goals saved by name in one folder.
#[derive(Debug, Clone)]
pub struct GoalStore {
    dir: PathBuf,
}

impl GoalStore {
    /// The store in `dir` (created on the first save).
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        Self { dir: dir.into() }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// A goal name: 1 to 64 letters, digits, `-`, `_` or `.` (not leading).
    pub fn check_name(name: &str) -> Result<(), StoreError> {
        let ok = (1..=MAX_NAME_CHARS).contains(&name.len())
            && !name.starts_with('.')
            && name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
        if ok {
            Ok(())
        } else {
            Err(StoreError::BadName {
                name: name.to_owned(),
            })
        }
    }

    fn path(&self, name: &str) -> Result<PathBuf, StoreError> {
        Self::check_name(name)?;
        Ok(self.dir.join(format!("{name}.json")))
    }

    /// Every readable saved goal, by name; unreadable files are skipped.
    pub fn list(&self) -> Vec<SavedGoal> {
        let mut out = Vec::new();
        let Ok(entries) = std::fs::read_dir(&self.dir) else {
            return out;
        };
        for path in entries.filter_map(|e| e.ok().map(|e| e.path())) {
            let Some(name) = path
                .file_name()
                .and_then(|n| n.to_str())
                .and_then(|n| n.strip_suffix(".json"))
            else {
                continue;
            };
            if Self::check_name(name).is_err() {
                continue;
            }
            let Ok(grid) = self.load(name) else {
                continue;
            };
            let modified_unix_ms = std::fs::metadata(&path)
                .and_then(|m| m.modified())
                .map_or(0, unix_ms_of);
            out.push(summary(name, &grid, modified_unix_ms));
        }
        out.sort_by(|a, b| a.name.cmp(&b.name));
        out
    }

    /// The saved goal `name`, as stored.
    pub fn load(&self, name: &str) -> Result<GoalGrid, StoreError> {
        let path = self.path(name)?;
        let bytes = std::fs::read(&path).map_err(|_| StoreError::NotFound {
            name: name.to_owned(),
        })?;
        serde_json::from_slice(&bytes).map_err(|e| StoreError::Corrupt {
            name: name.to_owned(),
            reason: e.to_string(),
        })
    }

    /// Saves `grid` under `name` after checking it against the tray; replaces any goal of that
    /// name.
    pub fn save(
        &self,
        name: &str,
        grid: GoalGrid,
        config: &SimConfig,
    ) -> Result<SavedGoal, StoreError> {
        let path = self.path(name)?;
        let region = grid.region.clone();
        let map: HeightMap = grid.into_map(config)?;
        if let Some(region) = &region {
            crate::region::RegionChoice::Cells(region.clone()).resolve(config, &map)?;
        }
        let grid = GoalGrid {
            region,
            ..GoalGrid::from_map(&map)
        };
        let io = |source| StoreError::Io {
            name: name.to_owned(),
            source,
        };
        std::fs::create_dir_all(&self.dir).map_err(io)?;
        let bytes = serde_json::to_vec(&grid).expect("a grid serialises");
        write_atomic(&path, &bytes, Access::Default).map_err(io)?;
        Ok(summary(name, &grid, scoopnet_world::clock::unix_ms()))
    }
}

fn summary(name: &str, grid: &GoalGrid, modified_unix_ms: u64) -> SavedGoal {
    let area_cm2 = f64::from(grid.cell_cm) * f64::from(grid.cell_cm);
    SavedGoal {
        name: name.to_owned(),
        volume_cm3: grid.heights_mm.iter().map(|&h| f64::from(h)).sum::<f64>() * 0.1 * area_cm2,
        max_mm: grid.heights_mm.iter().copied().fold(0.0, f32::max),
        modified_unix_ms,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{PileSpec, pile_goal};

    #[test]
    fn goals_are_saved_listed_and_loaded_and_bad_names_or_grids_are_refused() {
        let dir = std::env::temp_dir().join(format!("scoopnet-goalstore-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let store = GoalStore::new(&dir);
        let config = SimConfig::default();
        assert!(
            store.list().is_empty(),
            "a missing folder is an empty store"
        );
        let pile = pile_goal(&config, &PileSpec::paper_default(&config));
        let saved = store
            .save("pile-1", GoalGrid::from_map(&pile), &config)
            .unwrap();
        assert!((saved.volume_cm3 - pile.volume_cm3()).abs() < 1e-6);
        assert_eq!(store.load("pile-1").unwrap(), GoalGrid::from_map(&pile));
        assert_eq!(store.list().len(), 1);
        assert_eq!(store.list()[0].name, "pile-1");
        for bad in ["", "../x", ".hidden", "a/b", &"x".repeat(65)] {
            assert!(
                matches!(
                    store.save(bad, GoalGrid::from_map(&pile), &config),
                    Err(StoreError::BadName { .. })
                ),
                "{bad:?}"
            );
        }
        let tiny = GoalGrid::from_map(&HeightMap::zeros(3, 3, 1.0));
        let e = store.save("tiny", tiny, &config).unwrap_err();
        assert!(e.to_string().contains("shape"), "{e}");
        assert!(matches!(
            store.load("nope"),
            Err(StoreError::NotFound { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
