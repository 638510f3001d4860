//! How long recordings are kept and how much disk they may use.
//!
//! A server records every cell all the time, so its recordings grow without end unless
//! something removes them. The policy here keeps what matters and drops what does not:
//!
//! - A recording that holds **work** (any action or event: goals set, runs, errors) is kept.
//! - A recording of an **idle** cell (camera frames and state estimates only) is deleted once
//!   it is older than [`RetentionPolicy::idle_keep_hours`], and sooner, oldest first, while the
//!   recordings are over [`RetentionPolicy::budget_gb`].
//! - A recording still being written, or one whose contents cannot be read (a crashed file),
//!   is never deleted.
//! - When the recordings are over budget with nothing idle left to delete, the plan says so
//!   ([`RetentionPlan::full`]): the server stops recording (and acting) rather than delete
//!   work or fill the disk.
//!
//! [`contents`] reads only a finished file's summary section (its channels and message
//! counts), never its chunks, so a scan of many large files is cheap.

use std::collections::{BTreeMap, HashSet};
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use serde::{Deserialize, Serialize};

use crate::RecordingError;
use crate::messages::Topic;

/// The `[recordings]` table of the server's TOML config.
///
/// ```toml
/// [recordings]
/// budget_gb = 100.0       # all recordings together
/// idle_keep_hours = 24.0  # recordings without actions or events, kept this long
/// rotate_minutes = 60.0   # a cell starts a new file this often ...
/// rotate_mb = 1024.0      # ... or when its file reaches this size
/// min_free_mb = 1000.0    # the disk itself keeps this much free
/// ```
///
/// Measured (`scoopnet serve`, 640 × 480 camera, live depth at 0.5 Hz): an idle cell writes
/// 0.17 GB an hour, and each action about 1.0 MB more (its six fused depth frames, state
/// estimates and predictions). So a cell acting around the clock at a real arm's pace of one
/// action every 20 s writes 0.35 GB an hour, 59 GB a week; with a day of six idle cells' live
/// stream (24 GB) that is within the default 100 GB. (A simulated arm acts about 4 times a
/// second, 14 GB an hour: a 1,000-action run is about 1 GB.)
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RetentionPolicy {
    /// The most disk all recordings together may use, in GB (10⁹ bytes).
    pub budget_gb: f64,
    /// Idle recordings (no actions, no events) older than this are deleted.
    pub idle_keep_hours: f64,
    /// A cell closes its recording and starts a new one at least this often, so that old idle
    /// hours can go while the cell keeps running.
    pub rotate_minutes: f64,
    /// ... and when its recording reaches this size, in MB (10⁶ bytes).
    pub rotate_mb: f64,
    /// The file system the recordings are on keeps at least this much free, in MB: below it
    /// the recordings are full whatever their budget says (a disk shared with other data,
    /// or a budget larger than the disk), so that no file is ever cut short by a full disk.
    pub min_free_mb: f64,
}

impl Default for RetentionPolicy {
    fn default() -> Self {
        Self {
            budget_gb: 100.0,
            idle_keep_hours: 24.0,
            rotate_minutes: 60.0,
            rotate_mb: 1024.0,
            min_free_mb: 1000.0,
        }
    }
}

impl RetentionPolicy {
    pub fn budget_bytes(&self) -> u64 {
        (self.budget_gb * 1e9) as u64
    }

    pub fn idle_keep(&self) -> Duration {
        Duration::from_secs_f64(self.idle_keep_hours * 3600.0)
    }

    pub fn rotate_every(&self) -> Duration {
        Duration::from_secs_f64(self.rotate_minutes * 60.0)
    }

    pub fn rotate_bytes(&self) -> u64 {
        (self.rotate_mb * 1e6) as u64
    }

    pub fn min_free_bytes(&self) -> u64 {
        (self.min_free_mb * 1e6) as u64
    }

    /// Checks ranges, naming the field.
    pub fn validate(&self) -> Result<(), String> {
        let check = |name: &str, value: f64, low: f64, high: f64| {
            if value.is_finite() && (low..=high).contains(&value) {
                Ok(())
            } else {
                Err(format!(
                    "recordings.{name}: must be in [{low}, {high}], got {value}"
                ))
            }
        };
        // A budget smaller than one file makes no sense, but tests use small budgets.
        check("budget_gb", self.budget_gb, 1e-6, 1e6)?;
        check("idle_keep_hours", self.idle_keep_hours, 0.0, 24.0 * 365.0)?;
        check("rotate_minutes", self.rotate_minutes, 0.1, 24.0 * 60.0)?;
        check("rotate_mb", self.rotate_mb, 1.0, 1e6)?;
        check("min_free_mb", self.min_free_mb, 0.0, 1e9)
    }
}

/// What a finished recording holds, for retention.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Contents {
    /// Camera frames and state estimates only: an idle cell's stream.
    Idle,
    /// At least one action or event.
    Work,
    /// No summary to read (a crashed or damaged file): kept, to be safe.
    Unknown,
}

/// The most bytes of a summary section [`contents`] reads (a day-long file's is about 1 MB).
const MAX_SUMMARY_BYTES: u64 = 64 << 20;

/// The footer record and the closing magic: opcode, length, summary start, summary offset
/// start, summary CRC, magic.
const FOOTER_BYTES: u64 = 1 + 8 + 8 + 8 + 4 + 8;

/// Whether finished recording `path` holds actions or events, from its summary section alone.
/// A file without a summary (still being written, or crashed) is [`Contents::Unknown`].
pub fn contents(path: &Path) -> Result<Contents, RecordingError> {
    Ok(summary(path)?.map_or(Contents::Unknown, |s| s.contents))
}

/// What a finished recording's summary says: its contents, the span of its messages and its
/// action count.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileSummary {
    pub contents: Contents,
    /// First and last message times, ns since the Unix epoch (the recorder's clock).
    pub start_ns: u64,
    pub end_ns: u64,
    /// Messages on the action topics.
    pub actions: u64,
}

/// [`FileSummary`] of finished recording `path`, from its summary section alone (at most
/// 64 MB of it read); `None` for a file without a readable summary (still being written,
/// crashed or damaged).
pub fn summary(path: &Path) -> Result<Option<FileSummary>, RecordingError> {
    let io = |e| RecordingError::io(path, e);
    let mut file = std::fs::File::open(path).map_err(io)?;
    let length = file.metadata().map_err(io)?.len();
    if length < FOOTER_BYTES + 8 {
        return Ok(None);
    }
    let mut footer = [0u8; FOOTER_BYTES as usize];
    file.seek(SeekFrom::Start(length - FOOTER_BYTES))
        .map_err(io)?;
    file.read_exact(&mut footer).map_err(io)?;
    if footer[0] != mcap::records::op::FOOTER || &footer[FOOTER_BYTES as usize - 8..] != mcap::MAGIC
    {
        return Ok(None);
    }
    let summary_start = u64::from_le_bytes(footer[9..17].try_into().expect("8 bytes"));
    let summary_end = length - FOOTER_BYTES;
    if summary_start == 0
        || summary_start >= summary_end
        || summary_end - summary_start > MAX_SUMMARY_BYTES
    {
        return Ok(None);
    }
    let mut summary = vec![0u8; (summary_end - summary_start) as usize];
    file.seek(SeekFrom::Start(summary_start)).map_err(io)?;
    file.read_exact(&mut summary).map_err(io)?;

    let mut topics: BTreeMap<u16, String> = BTreeMap::new();
    let mut stats: Option<mcap::records::Statistics> = None;
    let mut at = 0usize;
    while at + 9 <= summary.len() {
        let op = summary[at];
        let len = u64::from_le_bytes(summary[at + 1..at + 9].try_into().expect("8 bytes"));
        let body_start = at + 9;
        let Some(body_end) = usize::try_from(len)
            .ok()
            .and_then(|l| body_start.checked_add(l))
            .filter(|&end| end <= summary.len())
        else {
            return Ok(None);
        };
        match mcap::parse_record(op, &summary[body_start..body_end]) {
            Ok(mcap::records::Record::Channel(channel)) => {
                topics.insert(channel.id, channel.topic);
            }
            Ok(mcap::records::Record::Statistics(found)) => {
                stats = Some(found);
            }
            Ok(_) => {}
            Err(_) => return Ok(None),
        }
        at = body_end;
    }
    let Some(stats) = stats else {
        return Ok(None);
    };
    let count = |wanted: &dyn Fn(Topic) -> bool| {
        stats
            .channel_message_counts
            .iter()
            .filter(|(channel, _)| {
                topics
                    .get(channel)
                    .and_then(|topic| Topic::parse(topic))
                    .is_some_and(|(_, topic)| wanted(topic))
            })
            .map(|(_, &n)| n)
            .sum::<u64>()
    };
    let actions = count(&|t| t == Topic::Action);
    let work = actions + count(&|t| t == Topic::Events) > 0;
    Ok(Some(FileSummary {
        contents: if work { Contents::Work } else { Contents::Idle },
        start_ns: stats.message_start_time,
        end_ns: stats.message_end_time,
        actions,
    }))
}

/// One recording file as retention sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingFile {
    pub path: PathBuf,
    pub bytes: u64,
    pub modified: SystemTime,
    pub contents: Contents,
}

/// Why a recording is to be deleted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeleteReason {
    /// Idle and older than the policy keeps idle recordings.
    Expired,
    /// Idle, and the recordings were over budget.
    OverBudget,
}

/// What [`plan`] decided.
#[derive(Debug, Clone, PartialEq)]
pub struct RetentionPlan {
    /// Oldest first.
    pub delete: Vec<(PathBuf, DeleteReason)>,
    /// All recordings' bytes once the deletions are done.
    pub used_bytes: u64,
    /// Over budget with nothing left that may be deleted.
    pub full: bool,
}

/// Decides which recordings go: expired idle ones, then the oldest idle ones while over
/// budget. Recordings in `open` (being written) and those holding work are never deleted.
pub fn plan(
    files: &[RecordingFile],
    open: &HashSet<PathBuf>,
    policy: &RetentionPolicy,
    now: SystemTime,
) -> RetentionPlan {
    let mut used: u64 = files.iter().map(|f| f.bytes).sum();
    let mut idle: Vec<&RecordingFile> = files
        .iter()
        .filter(|f| f.contents == Contents::Idle && !open.contains(&f.path))
        .collect();
    idle.sort_by(|a, b| a.modified.cmp(&b.modified).then(a.path.cmp(&b.path)));
    let budget = policy.budget_bytes();
    let keep = policy.idle_keep();
    let mut delete = Vec::new();
    for file in idle {
        let age = now.duration_since(file.modified).unwrap_or_default();
        let reason = if age > keep {
            DeleteReason::Expired
        } else if used > budget {
            DeleteReason::OverBudget
        } else {
            continue;
        };
        used -= file.bytes;
        delete.push((file.path.clone(), reason));
    }
    RetentionPlan {
        delete,
        used_bytes: used,
        full: used > budget,
    }
}

/// Retention's view of a folder of recordings: every `*.mcap` file with its size, time and
/// contents. `known` caches contents by path, size and time, so a file is read once; files
/// that went away are dropped from it.
pub fn scan(
    dir: &Path,
    known: &mut BTreeMap<PathBuf, (u64, SystemTime, Contents)>,
) -> Result<Vec<RecordingFile>, RecordingError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(RecordingError::io(dir, e)),
    };
    let mut files = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| RecordingError::io(dir, e))?;
        let path = entry.path();
        if path.extension().is_none_or(|e| e != "mcap") {
            continue;
        }
        let Ok(meta) = entry.metadata() else {
            continue; // deleted since the listing
        };
        if !meta.is_file() {
            continue;
        }
        let modified = meta.modified().unwrap_or(SystemTime::UNIX_EPOCH);
        let bytes = meta.len();
        let contents = match known.get(&path) {
            Some(&(b, m, c)) if b == bytes && m == modified => c,
            _ => {
                let c = contents(&path).unwrap_or(Contents::Unknown);
                known.insert(path.clone(), (bytes, modified, c));
                c
            }
        };
        files.push(RecordingFile {
            path,
            bytes,
            modified,
            contents,
        });
    }
    known.retain(|path, _| files.iter().any(|f| &f.path == path));
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(name: &str, bytes: u64, hours_old: u64, contents: Contents) -> RecordingFile {
        RecordingFile {
            path: PathBuf::from(name),
            bytes,
            modified: SystemTime::UNIX_EPOCH + Duration::from_secs(1_000_000 - hours_old * 3600),
            contents,
        }
    }

    fn now() -> SystemTime {
        SystemTime::UNIX_EPOCH + Duration::from_secs(1_000_000)
    }

    fn policy(budget_bytes: u64) -> RetentionPolicy {
        RetentionPolicy {
            budget_gb: budget_bytes as f64 / 1e9,
            ..RetentionPolicy::default()
        }
    }

    #[test]
    fn expired_idle_recordings_go_and_work_stays() {
        let files = [
            file("old-idle", 10, 30, Contents::Idle),
            file("old-work", 10, 30, Contents::Work),
            file("old-unknown", 10, 30, Contents::Unknown),
            file("new-idle", 10, 1, Contents::Idle),
        ];
        let plan = plan(&files, &HashSet::new(), &policy(1_000), now());
        assert_eq!(
            plan.delete,
            vec![(PathBuf::from("old-idle"), DeleteReason::Expired)]
        );
        assert_eq!(plan.used_bytes, 30);
        assert!(!plan.full);
    }

    #[test]
    fn over_budget_deletes_the_oldest_idle_first_and_only_as_many_as_needed() {
        let files = [
            file("work", 50, 5, Contents::Work),
            file("idle-3h", 20, 3, Contents::Idle),
            file("idle-2h", 20, 2, Contents::Idle),
            file("idle-1h", 20, 1, Contents::Idle),
        ];
        // 110 bytes against a budget of 75: two idle files must go, the two oldest.
        let plan = plan(&files, &HashSet::new(), &policy(75), now());
        assert_eq!(
            plan.delete,
            vec![
                (PathBuf::from("idle-3h"), DeleteReason::OverBudget),
                (PathBuf::from("idle-2h"), DeleteReason::OverBudget),
            ]
        );
        assert_eq!(plan.used_bytes, 70);
        assert!(!plan.full);
    }

    #[test]
    fn open_recordings_are_never_deleted_and_work_over_budget_is_full() {
        let files = [
            file("open-idle", 40, 40, Contents::Idle),
            file("work", 100, 1, Contents::Work),
        ];
        let open = HashSet::from([PathBuf::from("open-idle")]);
        let plan = plan(&files, &open, &policy(50), now());
        assert!(plan.delete.is_empty());
        assert_eq!(plan.used_bytes, 140);
        assert!(plan.full, "over budget with only work and open files left");
    }

    #[test]
    fn policy_ranges_name_the_field() {
        let bad = RetentionPolicy {
            rotate_minutes: 0.0,
            ..RetentionPolicy::default()
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .contains("recordings.rotate_minutes")
        );
        assert!(RetentionPolicy::default().validate().is_ok());
    }
}
