//! The recordings' disk, with one owner: [`RecordingsDisk`] knows which files the cells are
//! writing, sweeps the folder by the [`RetentionPolicy`] (expired and over-budget idle
//! recordings go, work never does) and says when the recordings are full, at which point the
//! cells stop recording and acting until space is back.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, SystemTime};

use scoopnet_recording::retention::{self, Contents, DeleteReason, RetentionPolicy};
use serde::Serialize;

/// Once full, recording resumes only when usage is back under this share of the budget (so
/// that cells do not flap between recording and not at the edge).
const RESUME_SHARE: f64 = 0.9;

/// Whether `name` is a plain recording file name: `*.mcap`, only ASCII letters, digits, `-`,
/// `_` and `.`, not starting with `.` (so never a path, `..` or a hidden file).
pub fn is_recording_name(name: &str) -> bool {
    name.ends_with(".mcap")
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

/// What the recordings use, as of the last sweep.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DiskUsage {
    pub budget_bytes: u64,
    pub used_bytes: u64,
    pub files: usize,
    /// Recordings holding actions or events (never deleted by retention).
    pub work_files: usize,
    /// Deleted by retention since the server started.
    pub deleted_files: u64,
    pub deleted_bytes: u64,
    /// Over budget with nothing left that retention may delete, or the disk itself under
    /// `recordings.min_free_mb`: the cells do not record.
    pub full: bool,
    /// What the file system the recordings are on has free for them (`None` where it cannot
    /// be read), as of the last sweep.
    pub free_bytes: Option<u64>,
    /// Why the last sweep failed, if it did.
    pub error: Option<String>,
    pub swept_unix_ms: u64,
}

/// The recordings folder and its budget. Shared by every cell (see [`crate::Shared`]).
pub struct RecordingsDisk {
    dir: PathBuf,
    policy: RetentionPolicy,
    full: AtomicBool,
    open: Mutex<HashSet<PathBuf>>,
    state: Mutex<SweepState>,
    /// Dropping the disk stops its janitor thread.
    _janitor: Option<Sender<()>>,
}

#[derive(Default)]
struct SweepState {
    known: BTreeMap<PathBuf, (u64, SystemTime, Contents)>,
    usage: DiskUsage,
}

impl std::fmt::Debug for RecordingsDisk {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordingsDisk")
            .field("dir", &self.dir)
            .field("policy", &self.policy)
            .field("full", &self.is_full())
            .finish()
    }
}

impl RecordingsDisk {
    /// A disk that is swept only when [`RecordingsDisk::sweep`] is called (tests, tools).
    pub fn new(dir: PathBuf, policy: RetentionPolicy) -> Arc<Self> {
        Arc::new(Self::unswept(dir, policy, None))
    }

    fn unswept(dir: PathBuf, policy: RetentionPolicy, janitor: Option<Sender<()>>) -> Self {
        let usage = DiskUsage {
            budget_bytes: policy.budget_bytes(),
            ..DiskUsage::default()
        };
        Self {
            dir,
            policy,
            full: AtomicBool::new(false),
            open: Mutex::default(),
            state: Mutex::new(SweepState {
                usage,
                ..SweepState::default()
            }),
            _janitor: janitor,
        }
    }

    /// A disk with a janitor thread that sweeps now and then every `every`, until the disk is
    /// dropped.
    pub fn with_janitor(dir: PathBuf, policy: RetentionPolicy, every: Duration) -> Arc<Self> {
        let (stop, stopped) = mpsc::channel::<()>();
        let disk = Arc::new(Self::unswept(dir, policy, Some(stop)));
        let weak: Weak<Self> = Arc::downgrade(&disk);
        let spawned = std::thread::Builder::new()
            .name("recordings-janitor".into())
            .spawn(move || {
                loop {
                    match weak.upgrade() {
                        Some(disk) => {
                            disk.sweep(SystemTime::now());
                        }
                        None => return,
                    }
                    match stopped.recv_timeout(every) {
                        Err(RecvTimeoutError::Timeout) => {}
                        _ => return,
                    }
                }
            });
        if let Err(e) = spawned {
            tracing::error!("starting the recordings janitor: {e} (recordings are not swept)");
        }
        disk
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The file of recording `name` in this folder, if `name` is a plain `*.mcap` file name
    /// (no separators, no `..`, not hidden). Whether the file exists is not checked.
    pub fn file_of(&self, name: &str) -> Option<PathBuf> {
        is_recording_name(name).then(|| self.dir.join(name))
    }

    pub fn policy(&self) -> &RetentionPolicy {
        &self.policy
    }

    /// Whether the cells must stop recording (and acting) for want of space.
    pub fn is_full(&self) -> bool {
        self.full.load(Ordering::Relaxed)
    }

    /// Why the cells do not record, when the disk is full.
    pub fn full_reason(&self) -> String {
        let usage = self.usage();
        if let Some(free) = usage.free_bytes
            && free < self.low_space_bytes(true)
        {
            return format!(
                "the disk the recordings are on has {:.2} GB free, under recordings.min_free_mb \
                 ({:.2} GB): recording and acting are stopped until space is freed",
                free as f64 / 1e9,
                self.policy.min_free_bytes() as f64 / 1e9
            );
        }
        format!(
            "recordings use {:.2} GB of their {:.2} GB budget and every file left holds \
             actions or events: recording and acting are stopped until space is freed \
             (delete recordings, or raise recordings.budget_gb)",
            usage.used_bytes as f64 / 1e9,
            usage.budget_bytes as f64 / 1e9
        )
    }

    /// What the file system the recordings are on has free for an unprivileged writer, now;
    /// `None` where it cannot be read (the folder is missing, or the platform says nothing).
    pub fn free_bytes(&self) -> Option<u64> {
        #[cfg(unix)]
        {
            use std::os::unix::ffi::OsStrExt as _;
            let stat = rustix::fs::statvfs(self.dir.as_os_str().as_bytes()).ok()?;
            stat.f_bavail.checked_mul(stat.f_frsize)
        }
        #[cfg(not(unix))]
        {
            None
        }
    }

    /// Below this much free space the recordings are full (`was_full`: the level at which
    /// they resume, a tenth higher, so that cells do not flap at the edge).
    fn low_space_bytes(&self, was_full: bool) -> u64 {
        let floor = self.policy.min_free_bytes();
        if was_full {
            floor.saturating_add(floor / 10)
        } else {
            floor
        }
    }

    /// A cell opened `path`: it is not deleted while open.
    pub fn opened(&self, path: &Path) {
        self.open.lock().expect("open set").insert(path.to_owned());
    }

    /// Whether a cell is writing the recording named like `path` (its file name).
    pub fn is_open(&self, path: &Path) -> bool {
        let name = path.file_name();
        self.open
            .lock()
            .expect("open set")
            .iter()
            .any(|open| open.file_name() == name)
    }

    /// A cell finished (or gave up on) `path`.
    pub fn closed(&self, path: &Path) {
        self.open.lock().expect("open set").remove(path);
    }

    pub fn usage(&self) -> DiskUsage {
        self.state.lock().expect("sweep state").usage.clone()
    }

    /// Scans the folder, deletes what the policy lets go, and updates the usage and the full
    /// flag. Each deletion is logged (target `audit`).
    pub fn sweep(&self, now: SystemTime) -> DiskUsage {
        let mut state = self.state.lock().expect("sweep state");
        let SweepState { known, usage } = &mut *state;
        usage.swept_unix_ms = scoopnet_world::clock::unix_ms_of(now);
        let files = match retention::scan(&self.dir, known) {
            Ok(files) => files,
            Err(e) => {
                tracing::error!("sweeping recordings: {e}");
                usage.error = Some(e.to_string());
                return usage.clone();
            }
        };
        let open = self.open.lock().expect("open set").clone();
        let plan = retention::plan(&files, &open, &self.policy, now);
        let mut error = None;
        let mut used = files.iter().map(|f| f.bytes).sum::<u64>();
        for (path, reason) in &plan.delete {
            let bytes = files
                .iter()
                .find(|f| &f.path == path)
                .map_or(0, |f| f.bytes);
            let why = match reason {
                DeleteReason::Expired => "idle and older than recordings.idle_keep_hours",
                DeleteReason::OverBudget => "idle, and the recordings were over budget",
            };
            match std::fs::remove_file(path) {
                Ok(()) => {
                    used -= bytes;
                    usage.deleted_files += 1;
                    usage.deleted_bytes += bytes;
                    known.remove(path);
                    tracing::info!(target: "audit", recording = %path.display(), bytes, "recording deleted: {why}");
                }
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                    used -= bytes;
                    known.remove(path);
                }
                Err(e) => {
                    tracing::error!(recording = %path.display(), "deleting a recording: {e}");
                    error = Some(format!("deleting {}: {e}", path.display()));
                }
            }
        }
        let budget = self.policy.budget_bytes();
        let was_full = self.is_full();
        let over_budget = if was_full {
            used as f64 > budget as f64 * RESUME_SHARE
        } else {
            used > budget
        };
        let free = self.free_bytes();
        let low_space = free.is_some_and(|free| free < self.low_space_bytes(was_full));
        let full = over_budget || low_space;
        if full != was_full {
            if full {
                tracing::error!(
                    used_bytes = used,
                    budget_bytes = budget,
                    free_bytes = free,
                    "recordings full: cells stop recording and acting"
                );
            } else {
                tracing::info!(
                    used_bytes = used,
                    budget_bytes = budget,
                    "recordings back under budget: cells record again"
                );
            }
        }
        self.full.store(full, Ordering::Relaxed);
        let deleted: HashSet<&PathBuf> = plan.delete.iter().map(|(p, _)| p).collect();
        let kept = files.iter().filter(|f| !deleted.contains(&f.path));
        usage.budget_bytes = budget;
        usage.used_bytes = used;
        usage.files = kept.clone().count();
        usage.work_files = kept.filter(|f| f.contents == Contents::Work).count();
        usage.full = full;
        usage.free_bytes = free;
        usage.error = error;
        usage.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use scoopnet_recording::{CellEvent, EventKind, Recorder, RecorderOptions};
    use scoopnet_world::{CellId, TrayConfig};

    fn recording(dir: &Path, name: &str, event: bool, hours_old: u64) -> PathBuf {
        let path = dir.join(name);
        let tray = TrayConfig::default();
        let mut recorder =
            Recorder::create_new(&path, CellId(1), &tray, RecorderOptions::default()).unwrap();
        if event {
            let event = CellEvent {
                kind: EventKind::GoalSet,
                episode: 0,
                by: Some("ada".into()),
                message: "goal set".into(),
            };
            recorder.event(&event, 1_000).unwrap();
        }
        recorder.finish().unwrap();
        let modified = SystemTime::now() - Duration::from_secs(hours_old * 3600);
        std::fs::File::options()
            .write(true)
            .open(&path)
            .unwrap()
            .set_modified(modified)
            .unwrap();
        path
    }

    fn temp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("scoopnet-disk-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn a_sweep_deletes_expired_idle_files_and_keeps_work_and_open_files() {
        let dir = temp_dir("sweep");
        let old_idle = recording(&dir, "cell1-1-0.mcap", false, 30);
        let old_work = recording(&dir, "cell1-2-0.mcap", true, 30);
        let open_idle = recording(&dir, "cell1-3-0.mcap", false, 30);
        let disk = RecordingsDisk::new(dir.clone(), RetentionPolicy::default());
        disk.opened(&open_idle);
        let usage = disk.sweep(SystemTime::now());
        assert!(!old_idle.exists(), "an idle file past a day is deleted");
        assert!(old_work.exists() && open_idle.exists());
        assert_eq!(
            (usage.files, usage.work_files, usage.deleted_files),
            (2, 1, 1)
        );
        assert!(!usage.full && !disk.is_full());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_disk_with_less_free_space_than_the_policy_keeps_is_full_whatever_the_budget() {
        let dir = temp_dir("low-space");
        let policy = RetentionPolicy {
            min_free_mb: 1e9, // a petabyte: more than any disk here has
            ..RetentionPolicy::default()
        };
        let disk = RecordingsDisk::new(dir.clone(), policy);
        let usage = disk.sweep(SystemTime::now());
        assert!(usage.free_bytes.is_some_and(|free| free > 0), "{usage:?}");
        assert!(usage.full && disk.is_full());
        let reason = disk.full_reason();
        assert!(
            reason.contains("min_free_mb") && reason.contains("GB free"),
            "{reason}"
        );
        let roomy = RecordingsDisk::new(
            dir.clone(),
            RetentionPolicy {
                min_free_mb: 0.0,
                ..RetentionPolicy::default()
            },
        );
        assert!(!roomy.sweep(SystemTime::now()).full);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn work_over_budget_is_full_until_usage_is_back_under_ninety_percent() {
        let dir = temp_dir("full");
        let work = recording(&dir, "cell1-1-0.mcap", true, 1);
        let bytes = std::fs::metadata(&work).unwrap().len();
        let policy = RetentionPolicy {
            budget_gb: (bytes - 1) as f64 / 1e9,
            ..RetentionPolicy::default()
        };
        let disk = RecordingsDisk::new(dir.clone(), policy);
        assert!(disk.sweep(SystemTime::now()).full);
        assert!(work.exists(), "work is never deleted");
        assert!(
            disk.full_reason().contains("budget"),
            "{}",
            disk.full_reason()
        );
        std::fs::remove_file(&work).unwrap();
        let usage = disk.sweep(SystemTime::now());
        assert!(!usage.full && !disk.is_full());
        assert_eq!(usage.used_bytes, 0);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
