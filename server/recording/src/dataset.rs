//! Training data from recordings: transitions (h_t, θ_t, h_scoop, h_t+1, goal), grouped by
//! episode so that train, validation and test sets never share an episode.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use scoopnet_world::{CellId, HeightMap, ScoopDump};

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

impl Episode {
    /// What identifies an episode across datasets: its recording's file name and folder
    /// name (collection writes `phase1/cellN-...mcap`), its cell and its episode number.
    pub fn key(&self) -> String {
        let name = |p: Option<&std::ffi::OsStr>| {
            p.map_or(String::new(), |s| s.to_string_lossy().into_owned())
        };
        format!(
            "{}/{}#{}.{}",
            name(self.source.parent().and_then(Path::file_name)),
            name(self.source.file_name()),
            self.cell.0,
            self.episode
        )
    }

    /// A uniform draw in [0, 1) from `seed` and [`Episode::key`] (FNV-1a, then SplitMix64).
    fn draw(&self, seed: u64) -> f64 {
        let mut h = 0xcbf2_9ce4_8422_2325u64 ^ seed;
        for byte in self.key().bytes() {
            h = (h ^ u64::from(byte)).wrapping_mul(0x0100_0000_01b3);
        }
        let mut z = h.wrapping_add(0x9e37_79b9_7f4a_7c15);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }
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

    /// Cuts the episodes into test, validation and train sets, each episode by itself: a hash
    /// of `seed` and the episode's identity ([`Episode::key`]) places it, so an episode lands
    /// in the same set whatever other episodes are in the dataset. That makes one split
    /// shared by every phase: the test episodes of the final nets (trained on phases 1 and 2)
    /// are test episodes of the phase-1 net too, never its training data.
    ///
    /// At least one episode goes to test when there are two or more, and one to validation
    /// when there are three or more (the lowest draws). That agrees between a dataset of two
    /// or more episodes and any superset: when the superset needs the test fallback, so does
    /// the subset, and the lowest draw of the superset, if it is in the subset, is the
    /// subset's lowest too.
    pub fn split(&self, validation_fraction: f64, test_fraction: f64, seed: u64) -> Split {
        let n = self.episodes.len();
        let draws: Vec<f64> = self.episodes.iter().map(|e| e.draw(seed)).collect();
        let (test_fraction, validation_fraction) = (
            test_fraction.clamp(0.0, 1.0),
            validation_fraction.clamp(0.0, 1.0),
        );
        let mut split = Split {
            train: Vec::new(),
            validation: Vec::new(),
            test: Vec::new(),
        };
        for (k, &u) in draws.iter().enumerate() {
            if u < test_fraction {
                split.test.push(k);
            } else if u < test_fraction + validation_fraction {
                split.validation.push(k);
            } else {
                split.train.push(k);
            }
        }
        let lowest = |from: &[usize]| {
            from.iter()
                .copied()
                .min_by(|&a, &b| draws[a].total_cmp(&draws[b]))
        };
        if n >= 2 && test_fraction > 0.0 && split.test.is_empty() {
            // The lowest draw of all is in validation or train.
            let k = lowest(&(0..n).collect::<Vec<_>>()).expect("n >= 2");
            split.validation.retain(|&e| e != k);
            split.train.retain(|&e| e != k);
            split.test.push(k);
        }
        if n >= 3
            && validation_fraction > 0.0
            && split.validation.is_empty()
            && split.train.len() >= 2
            && let Some(k) = lowest(&split.train)
        {
            split.train.retain(|&e| e != k);
            split.validation.push(k);
        }
        split
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episodes(folder: &str, cells: u8, per_cell: u32) -> Vec<Episode> {
        (1..=cells)
            .flat_map(|cell| {
                (0..per_cell).map(move |episode| Episode {
                    source: PathBuf::from(format!(
                        "/data/{folder}/cell{cell}-group{}.mcap",
                        episode / 2
                    )),
                    cell: CellId(cell),
                    episode,
                    initial: None,
                    transitions: Vec::new(),
                })
            })
            .collect()
    }

    #[test]
    fn no_final_test_episode_is_ever_trained_on_by_the_phase_1_net() {
        for seed in 0..40 {
            for (cells, phase1_per_cell, phase2_per_cell) in
                [(7, 2, 2), (7, 10, 2), (1, 2, 3), (7, 20, 10)]
            {
                let phase1 = Dataset {
                    episodes: episodes("phase1", cells, phase1_per_cell),
                };
                let mut all = phase1.clone();
                all.episodes
                    .extend(episodes("phase2", cells, phase2_per_cell));
                let (first, last) = (phase1.split(0.1, 0.1, seed), all.split(0.1, 0.1, seed));
                let phase1_trained: Vec<String> = first
                    .train
                    .iter()
                    .chain(&first.validation)
                    .map(|&k| phase1.episodes[k].key())
                    .collect();
                for &k in &last.test {
                    let key = all.episodes[k].key();
                    assert!(
                        !phase1_trained.contains(&key),
                        "seed {seed}: {key} is a phase-1 training episode"
                    );
                }
                assert!(!last.test.is_empty() && !last.validation.is_empty());
                let mut every: Vec<usize> = last
                    .train
                    .iter()
                    .chain(&last.validation)
                    .chain(&last.test)
                    .copied()
                    .collect();
                every.sort_unstable();
                assert_eq!(
                    every,
                    (0..all.episodes.len()).collect::<Vec<_>>(),
                    "each episode once"
                );
                assert_eq!(
                    all.split(0.1, 0.1, seed),
                    last,
                    "the same seed, the same split"
                );
            }
        }
        // The fractions hold on a large set.
        let big = Dataset {
            episodes: episodes("phase1", 7, 200),
        };
        let split = big.split(0.1, 0.2, 3);
        let share = |v: &[usize]| v.len() as f64 / big.episodes.len() as f64;
        assert!(
            (share(&split.test) - 0.2).abs() < 0.03
                && (share(&split.validation) - 0.1).abs() < 0.03
        );
    }
}
