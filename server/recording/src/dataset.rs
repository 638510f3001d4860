//! Training data from recordings: transitions (h_t, θ_t, h_scoop, h_t+1, goal), grouped by
//! episode so that train, validation and test sets never share an episode.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use scoopnet_world::{CellId, HeightMap, ScoopDump, SimRng};

use crate::RecordingError;
use crate::messages::{CellMessage, Topic};
use crate::reader::RecordingReader;

/// One recorded scoop & dump.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetTransition {
    /// h_t: the state estimate the action was chosen from.
    pub before: HeightMap,
    /// θ_t.
    pub action: ScoopDump,
    /// h_scoop: the state estimated between the scoop and the dump, where recorded.
    pub after_scoop: Option<HeightMap>,
    /// h_t+1.
    pub after: HeightMap,
    /// The goal the cell was working towards, if one was set.
    pub goal: Option<HeightMap>,
    /// Position in its episode, from 0.
    pub index: u32,
}

/// One episode of one cell in one file.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub source: PathBuf,
    pub cell: CellId,
    pub episode: u32,
    /// The first state estimate of the episode (for pre-training on the heuristic).
    pub initial: Option<HeightMap>,
    pub transitions: Vec<DatasetTransition>,
}

/// Every episode of a set of recordings, in file order.
#[derive(Debug, Clone, Default)]
pub struct Dataset {
    pub episodes: Vec<Episode>,
}

/// Episode indices into a [`Dataset`], by set.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Split {
    pub train: Vec<usize>,
    pub validation: Vec<usize>,
    pub test: Vec<usize>,
}

#[derive(Default)]
struct CellState {
    last: Option<HeightMap>,
    goal: Option<HeightMap>,
    pending: Option<(u32, u32, ScoopDump, HeightMap, Option<HeightMap>)>,
}

impl Dataset {
    /// Reads every file in full; a damaged file is an error naming it (recover it first).
    pub fn load(paths: &[PathBuf]) -> Result<Self, RecordingError> {
        let mut dataset = Dataset::default();
        for path in paths {
            dataset.add_file(path)?;
        }
        Ok(dataset)
    }

    fn add_file(&mut self, path: &Path) -> Result<(), RecordingError> {
        let mut reader = RecordingReader::open(path)?;
        let mut cells: BTreeMap<CellId, CellState> = BTreeMap::new();
        let mut episodes: BTreeMap<(CellId, u32), Episode> = BTreeMap::new();
        let mut order = Vec::new();
        for raw in &mut reader {
            let raw = raw?;
            let Some((_, topic)) = raw.topic() else {
                continue;
            };
            if !matches!(
                topic,
                Topic::HeightMap | Topic::AfterScoop | Topic::Goal | Topic::Action
            ) {
                continue;
            }
            let (cell, message) = raw.decode(path)?;
            let state = cells.entry(cell).or_default();
            match message {
                CellMessage::Goal(goal) => state.goal = Some(goal),
                CellMessage::Action(record) => {
                    let key = (cell, record.episode);
                    let episode = episodes.entry(key).or_insert_with(|| {
                        order.push(key);
                        Episode {
                            source: path.to_owned(),
                            cell,
                            episode: record.episode,
                            initial: state.last.clone(),
                            transitions: Vec::new(),
                        }
                    });
                    if episode.initial.is_none() {
                        episode.initial = state.last.clone();
                    }
                    // An action without a state before it (the recording began mid-action)
                    // cannot be learned from.
                    state.pending = state
                        .last
                        .clone()
                        .map(|before| (record.episode, record.index, record.action, before, None));
                }
                CellMessage::AfterScoop(map) => {
                    if let Some(p) = &mut state.pending {
                        p.4 = Some(map);
                    }
                }
                CellMessage::HeightMap(map) => {
                    if let Some((episode, index, action, before, after_scoop)) =
                        state.pending.take()
                    {
                        let transition = DatasetTransition {
                            before,
                            action,
                            after_scoop,
                            after: map.clone(),
                            goal: state.goal.clone(),
                            index,
                        };
                        episodes
                            .get_mut(&(cell, episode))
                            .expect("created with the action")
                            .transitions
                            .push(transition);
                    }
                    state.last = Some(map);
                }
                _ => {}
            }
        }
        self.episodes
            .extend(order.into_iter().filter_map(|k| episodes.remove(&k)));
        Ok(())
    }

    pub fn transitions(&self) -> impl Iterator<Item = &DatasetTransition> {
        self.episodes.iter().flat_map(|e| e.transitions.iter())
    }

    pub fn len(&self) -> usize {
        self.episodes.iter().map(|e| e.transitions.len()).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Shuffles the episodes with `seed` and cuts them into test, validation and train sets
    /// (at least one episode in each of test and validation when there are three or more).
    pub fn split(&self, validation_fraction: f64, test_fraction: f64, seed: u64) -> Split {
        let n = self.episodes.len();
        let mut order: Vec<usize> = (0..n).collect();
        let mut rng = SimRng::seed_from_u64(seed);
        for i in (1..n).rev() {
            order.swap(i, rng.below(i + 1));
        }
        let at_least = |fraction: f64| {
            let k = (fraction * n as f64).round() as usize;
            if n >= 3 && fraction > 0.0 {
                k.max(1)
            } else {
                k
            }
        };
        let test = at_least(test_fraction).min(n);
        let validation = at_least(validation_fraction).min(n - test);
        Split {
            test: order[..test].to_vec(),
            validation: order[test..test + validation].to_vec(),
            train: order[test + validation..].to_vec(),
        }
    }
}
