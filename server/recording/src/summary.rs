//! `scoopnet record inspect`: what a recording holds.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use scoopnet_world::CellId;
use serde::Serialize;

use crate::RecordingError;
use crate::messages::{CellMessage, EventKind, Topic};
use crate::reader::{Ending, RecordingReader};

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TopicSummary {
    pub topic: String,
    pub schema_name: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    pub messages: u64,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct EpisodeSummary {
    pub cell: CellId,
    pub episode: u32,
    pub actions: u32,
    pub start_ns: u64,
    pub end_ns: u64,
    /// Whether an `episode_end` event closed it.
    pub ended: bool,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct RecordingSummary {
    pub path: PathBuf,
    /// Whether the recorder finished the file (false after a crash: see `record recover`).
    pub complete: bool,
    pub messages: u64,
    pub topics: Vec<TopicSummary>,
    pub start_ns: Option<u64>,
    pub end_ns: Option<u64>,
    pub duration_s: f64,
    pub episodes: Vec<EpisodeSummary>,
}

/// Reads all of `path`; any damage is an error naming the offset.
pub fn inspect(path: &Path) -> Result<RecordingSummary, RecordingError> {
    let mut reader = RecordingReader::open(path)?;
    let mut topics: BTreeMap<String, TopicSummary> = BTreeMap::new();
    let mut episodes: BTreeMap<(CellId, u32), EpisodeSummary> = BTreeMap::new();
    let (mut start, mut end, mut messages) = (None::<u64>, None::<u64>, 0u64);
    for message in &mut reader {
        let message = message?;
        messages += 1;
        let t = message.log_time_ns;
        start = Some(start.map_or(t, |s| s.min(t)));
        end = Some(end.map_or(t, |e| e.max(t)));
        let c = &message.channel;
        topics
            .entry(c.topic.clone())
            .or_insert_with(|| TopicSummary {
                topic: c.topic.clone(),
                schema_name: c.schema_name.clone(),
                schema_encoding: c.schema_encoding.clone(),
                message_encoding: c.message_encoding.clone(),
                messages: 0,
            })
            .messages += 1;
        let Some((cell, topic @ (Topic::Action | Topic::Events))) = message.topic() else {
            continue;
        };
        let (episode, is_action, ends) = match CellMessage::decode(&topic, &message.data, t) {
            Ok(CellMessage::Action(a)) => (a.episode, true, false),
            Ok(CellMessage::Event(e)) => (e.episode, false, e.kind == EventKind::EpisodeEnd),
            Ok(_) => continue,
            Err(e) => {
                return Err(RecordingError::Corrupt {
                    path: path.to_owned(),
                    offset: message.offset,
                    reason: format!("{}: {e}", c.topic),
                });
            }
        };
        let summary = episodes
            .entry((cell, episode))
            .or_insert_with(|| EpisodeSummary {
                cell,
                episode,
                actions: 0,
                start_ns: t,
                end_ns: t,
                ended: false,
            });
        summary.end_ns = summary.end_ns.max(t);
        summary.actions += u32::from(is_action);
        summary.ended |= ends;
    }
    Ok(RecordingSummary {
        path: path.to_owned(),
        complete: reader.ending() == Some(&Ending::Complete),
        messages,
        topics: topics.into_values().collect(),
        start_ns: start,
        end_ns: end,
        duration_s: match (start, end) {
            (Some(s), Some(e)) => (e - s) as f64 / 1e9,
            _ => 0.0,
        },
        episodes: episodes.into_values().collect(),
    })
}
