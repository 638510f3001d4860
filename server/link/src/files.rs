//! Recordings from agents, on the server: each agent serves its finished recordings on its
//! `files` queryable ([`FileServer`]), and the server copies every one it does not have into
//! its own recordings folder ([`RecordingsCopier`]), where the recordings API lists, downloads
//! and replays them as it does its own cells' files.
//!
//! The agent's file stays where it was born (its own retention policy decides when it goes);
//! the copy is a second home. A copy is written to `NAME.part` and renamed once all its bytes
//! are there, so a copy cut short is never listed. The copier remembers what it copied
//! (`.from-agents.json` in the folder), so that a copy the server's retention has deleted is not
//! copied again; it forgets a name once the agent no longer lists it.

use std::collections::BTreeMap;
use std::io::{Read as _, Seek as _, SeekFrom, Write as _};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, Weak};
use std::time::Duration;

use scoopnet_cells::RecordingsDisk;
use scoopnet_cells::runtime::recordings_in;
use scoopnet_world::CellId;
use zenoh::Wait as _;
use zenoh::handlers::FifoChannel;
use zenoh::query::Query;

use crate::LinkError;
use crate::ask::{self, Next};
use crate::protocol::{
    AgentFile, AgentFiles, FILE_ERR, FILE_OK, FileRequest, Keys, MAX_FILE_CHUNK, MAX_LISTED_FILES,
    Request, tag,
};
use crate::sign::Credentials;
use crate::sign::{Signer, Verifier};

/// Requests waiting on an agent's `files` queryable beyond this many are refused.
const FILE_REQUEST_QUEUE: usize = 4;

/// How long the copier waits for one answer.
const FILE_TIMEOUT: Duration = Duration::from_secs(10);

/// The copier's memory of what it copied, in the recordings folder.
const LEDGER: &str = ".from-agents.json";

/// Copies are made only while the server's recordings would stay under this share of their
/// budget, so that copies never fill the disk the server's own cells record on.
const COPY_SHARE: f64 = 0.8;

/// The largest file copied, as a multiple of the server's own rotation size (an agent's file
/// overshoots its rotation size by at most a few frames; a listing of more is not believed).
const MAX_COPY_ROTATIONS: u64 = 4;

/// A copy slower than this on average is abandoned (and its partial file deleted): a stalled
/// agent never holds the copier.
const MIN_COPY_BYTES_PER_S: u64 = 256 * 1024;

/// ... after this much time, whatever the size.
const MIN_COPY_TIME: Duration = Duration::from_secs(30);

/// An agent's `files` queryable, answered on a thread of its own until dropped.
pub struct FileServer {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl FileServer {
    /// Serves the finished recordings of `disk` as cell `keys`'s `files`, to requests that
    /// `verifier` accepts.
    pub fn start(
        session: &zenoh::Session,
        keys: &Keys,
        disk: Arc<RecordingsDisk>,
        verifier: Arc<Mutex<Verifier>>,
    ) -> Result<Self, LinkError> {
        let key_expr = keys.files();
        let queryable = session
            .declare_queryable(keys.files())
            .with(FifoChannel::new(FILE_REQUEST_QUEUE))
            .wait()?;
        let stop = Arc::new(AtomicBool::new(false));
        let stopping = stop.clone();
        let thread = std::thread::Builder::new()
            .name("agent-files".into())
            .spawn(move || {
                while !stopping.load(Ordering::Relaxed) {
                    match queryable.recv_timeout(Duration::from_millis(200)) {
                        Ok(Some(query)) => answer(&query, &disk, &key_expr, &verifier),
                        Ok(None) => {}
                        Err(_) => return,
                    }
                }
            })
            .map_err(|e| LinkError::Config(format!("starting the files thread: {e}")))?;
        Ok(Self {
            stop,
            thread: Some(thread),
        })
    }
}

impl Drop for FileServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

fn answer(query: &Query, disk: &RecordingsDisk, key_expr: &str, verifier: &Mutex<Verifier>) {
    let attachment = query.attachment().map(|a| a.to_bytes());
    let request = query
        .payload()
        .map(|p| p.to_bytes())
        .ok_or_else(|| "a request without a payload".to_owned())
        .and_then(|bytes| {
            verifier
                .lock()
                .expect("verifier")
                .verify(key_expr, &bytes, attachment.as_deref())?;
            serde_json::from_slice::<FileRequest>(&bytes)
                .map_err(|e| format!("a malformed request: {e}"))
        });
    let nonce = verifier.lock().expect("verifier").nonce();
    // Errors too are tagged replies (a Zenoh error reply carries no attachment), so that the
    // server knows which agent answered.
    let (status, bytes) = match request.and_then(|request| serve(disk, request)) {
        Ok(bytes) => (FILE_OK, bytes),
        Err(message) => (FILE_ERR, message.into_bytes()),
    };
    let answered = query
        .reply(query.key_expr().clone(), bytes)
        .attachment(tag(nonce, &[status]))
        .wait();
    if let Err(e) = answered {
        tracing::warn!("answering a file request: {e}");
    }
}

/// The answer to `request`: the list as JSON, or a chunk of a file.
fn serve(disk: &RecordingsDisk, request: FileRequest) -> Result<Vec<u8>, String> {
    match request {
        FileRequest::List => {
            let files = recordings_in(disk.dir())
                .map_err(|e| format!("listing {}: {e}", disk.dir().display()))?
                .into_iter()
                .take(MAX_LISTED_FILES)
                .filter_map(|path| {
                    let bytes = std::fs::metadata(&path).ok()?.len();
                    Some(AgentFile {
                        name: path.file_name()?.to_string_lossy().into_owned(),
                        bytes,
                        active: disk.is_open(&path),
                    })
                })
                .collect();
            Ok(serde_json::to_vec(&AgentFiles { files }).expect("lists serialise"))
        }
        FileRequest::Read { name, offset, len } => {
            let path = disk
                .file_of(&name)
                .ok_or_else(|| format!("{name:?} is not a recording name"))?;
            if disk.is_open(&path) {
                return Err(format!(
                    "{name} is being written; it can be read once finished"
                ));
            }
            if len > MAX_FILE_CHUNK {
                return Err(format!(
                    "{len} bytes asked for; at most {MAX_FILE_CHUNK} at once"
                ));
            }
            let mut file =
                std::fs::File::open(&path).map_err(|e| format!("opening {name}: {e}"))?;
            let size = file.metadata().map_err(|e| e.to_string())?.len();
            if offset > size {
                return Err(format!("{name} has {size} bytes, not {offset}"));
            }
            file.seek(SeekFrom::Start(offset))
                .map_err(|e| format!("reading {name}: {e}"))?;
            let mut bytes = Vec::with_capacity(len.min(size - offset) as usize);
            file.take(len)
                .read_to_end(&mut bytes)
                .map_err(|e| format!("reading {name}: {e}"))?;
            Ok(bytes)
        }
    }
}

/// The server's side: copies the agents' finished recordings into its recordings folder,
/// one file at a time, every `every`, until the [`RecordingsCopier`] is dropped.
pub struct RecordingsCopier {
    stop: std::sync::mpsc::Sender<()>,
}

impl RecordingsCopier {
    /// `credentials`: the server's dictionary, by user (each agent's password signs the
    /// requests to it).
    pub fn start(
        session: zenoh::Session,
        credentials: Arc<Credentials>,
        agent_cells: Arc<BTreeMap<String, Vec<u8>>>,
        cells: Vec<CellId>,
        disk: &Arc<RecordingsDisk>,
        every: Duration,
    ) -> Self {
        let (stop, stopped) = std::sync::mpsc::channel::<()>();
        let disk = Arc::downgrade(disk);
        let spawned = std::thread::Builder::new()
            .name("agent-recordings".into())
            .spawn(move || {
                let mut copier = Copier::new(session, credentials, agent_cells, disk);
                loop {
                    for &cell in &cells {
                        if copier.copy_from(cell).is_none() {
                            return;
                        }
                    }
                    match stopped.recv_timeout(every) {
                        Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                        _ => return,
                    }
                }
            });
        if let Err(e) = spawned {
            tracing::error!("starting the agents' recordings copier: {e} (nothing is copied)");
        }
        Self { stop }
    }
}

impl Drop for RecordingsCopier {
    fn drop(&mut self) {
        let _ = self.stop.send(());
    }
}

struct Copier {
    session: zenoh::Session,
    credentials: Arc<Credentials>,
    /// Which cells each agent user may serve ([`crate::may_serve`]).
    agent_cells: Arc<BTreeMap<String, Vec<u8>>>,
    disk: Weak<RecordingsDisk>,
    /// Name → bytes of each file copied (or found unreadable), while its agent still lists it.
    copied: BTreeMap<String, u64>,
    /// The last reason a cell's file was not copied, so that it is logged once.
    held_back: BTreeMap<CellId, String>,
    /// Bytes copied since the sweep that `used_as_of` names (the disk's usage is as of its last
    /// sweep, every 10 s; copies made since count against the budget too, across all cells).
    added: u64,
    used_as_of: u64,
    /// Failed copies by file name; a file that failed [`MAX_COPY_FAILURES`] times is given up
    /// (it stays on the agent) so that it does not hold the cell's later files.
    failures: BTreeMap<String, u32>,
}

/// Copies of one file that may fail before it is given up.
const MAX_COPY_FAILURES: u32 = 3;

/// Who to copy from this round: the agent's signer and its nonce.
struct Source {
    signer: Signer,
    nonce: u64,
}

impl Copier {
    fn new(
        session: zenoh::Session,
        credentials: Arc<Credentials>,
        agent_cells: Arc<BTreeMap<String, Vec<u8>>>,
        disk: Weak<RecordingsDisk>,
    ) -> Self {
        let copied = disk
            .upgrade()
            .and_then(|disk| std::fs::read(disk.dir().join(LEDGER)).ok())
            .and_then(|bytes| serde_json::from_slice(&bytes).ok())
            .unwrap_or_default();
        Self {
            session,
            credentials,
            agent_cells,
            disk,
            copied,
            held_back: BTreeMap::new(),
            added: 0,
            used_as_of: 0,
            failures: BTreeMap::new(),
        }
    }

    /// Copies what cell `cell`'s agent has and this server lacks. `None` once the disk is
    /// gone (the server is stopping).
    fn copy_from(&mut self, cell: CellId) -> Option<()> {
        let disk = self.disk.upgrade()?;
        let keys = Keys::new(cell);
        let mut source = match self.source(cell, &keys) {
            Ok(source) => source,
            // An agent that is not there is asked again next round.
            Err(None) => return Some(()),
            Err(Some(reason)) => {
                self.hold_back(cell, reason);
                return Some(());
            }
        };
        let listed = match self
            .ask(&keys, &mut source, &FileRequest::List)
            .and_then(|bytes| {
                serde_json::from_slice::<AgentFiles>(&bytes).map_err(|e| e.to_string())
            }) {
            Ok(listed) if listed.files.len() <= MAX_LISTED_FILES => listed,
            Ok(listed) => {
                self.hold_back(
                    cell,
                    format!(
                        "the agent listed {} recordings, more than the {MAX_LISTED_FILES} an \
                         agent lists: nothing copied",
                        listed.files.len()
                    ),
                );
                return Some(());
            }
            Err(e) => {
                self.hold_back(cell, format!("listing the agent's recordings: {e}"));
                return Some(());
            }
        };
        // Forget what the agent no longer has (its retention deleted it): the memory stays
        // as small as the agent's folder.
        let prefix = format!("cell{}-", cell.0);
        let before = self.copied.len();
        self.copied.retain(|name, _| {
            !name.starts_with(&prefix) || listed.files.iter().any(|f| &f.name == name)
        });
        let mut changed = self.copied.len() != before;
        self.failures
            .retain(|name, _| listed.files.iter().any(|f| &f.name == name));
        // What was copied since the last sweep counted the folder.
        let swept = disk.usage().swept_unix_ms;
        if swept != self.used_as_of {
            self.used_as_of = swept;
            self.added = 0;
        }
        for file in listed.files.iter().filter(|f| !f.active) {
            // Only this cell's recordings, under plain names: an agent cannot place a file
            // under another cell's name (or any other name) in the server's folder.
            let target = match disk.file_of(&file.name) {
                Some(target) if file.name.starts_with(&prefix) => target,
                _ => {
                    self.hold_back(
                        cell,
                        format!(
                            "the agent listed {:?}, which is not a recording name of cell {}: \
                             not copied",
                            file.name.chars().take(80).collect::<String>(),
                            cell.0
                        ),
                    );
                    continue;
                }
            };
            if self.copied.contains_key(&file.name) || target.exists() {
                continue;
            }
            let limit = disk
                .policy()
                .rotate_bytes()
                .saturating_mul(MAX_COPY_ROTATIONS);
            if file.bytes > limit {
                self.hold_back(
                    cell,
                    format!(
                        "{} is listed at {} bytes, more than {MAX_COPY_ROTATIONS} × the \
                         rotation size ({limit} bytes): not copied",
                        file.name, file.bytes
                    ),
                );
                continue;
            }
            if let Err(reason) = room_for(&disk, self.added, file) {
                self.hold_back(
                    cell,
                    format!("{reason}; {} stays on the agent only", file.name),
                );
                break;
            }
            match self.copy(&keys, &mut source, file, &target) {
                Ok(kept) => {
                    match &kept {
                        Kept::Whole => {
                            tracing::info!(%cell, recording = file.name, bytes = file.bytes, "recording copied from the cell's agent");
                        }
                        Kept::Recovered(report) => {
                            tracing::warn!(%cell, recording = file.name, messages = report.messages, input = report.input, "the agent's recording had no summary: its readable messages were recovered into the copy");
                        }
                        Kept::Nothing(reason) => {
                            tracing::warn!(%cell, recording = file.name, "the agent's recording could not be read ({reason}): no copy kept, and it is not copied again");
                        }
                    }
                    self.copied.insert(file.name.clone(), file.bytes);
                    self.failures.remove(&file.name);
                    self.added = self.added.saturating_add(file.bytes);
                    self.held_back.remove(&cell);
                    changed = true;
                }
                Err(e) => {
                    // This file's trouble (it changed, it stalled): the next ones go on, and
                    // after a few tries it is given up and stays on the agent.
                    let failures = self.failures.entry(file.name.clone()).or_default();
                    *failures += 1;
                    if *failures >= MAX_COPY_FAILURES {
                        tracing::warn!(%cell, recording = file.name, "copying failed {MAX_COPY_FAILURES} times ({e}): given up, it stays on the agent");
                        self.failures.remove(&file.name);
                        self.copied.insert(file.name.clone(), 0);
                        changed = true;
                    } else {
                        self.hold_back(cell, format!("copying {}: {e}", file.name));
                    }
                    // The agent gone: nothing more from it this round.
                    if e.starts_with("no answer") {
                        break;
                    }
                }
            }
        }
        if changed {
            self.save(disk.dir());
        }
        Some(())
    }

    fn hold_back(&mut self, cell: CellId, reason: String) {
        if self.held_back.get(&cell) != Some(&reason) {
            tracing::warn!(%cell, "{reason}");
            self.held_back.insert(cell, reason);
        }
    }

    /// Copies `file` into `target` through `target.part`, within a time its size allows;
    /// a copy cut short, stalled or longer than listed is deleted. A copy without a summary
    /// (the agent's file was cut short there) is recovered, or dropped when nothing in it
    /// reads.
    fn copy(
        &self,
        keys: &Keys,
        source: &mut Source,
        file: &AgentFile,
        target: &Path,
    ) -> Result<Kept, String> {
        let part = part_of(target);
        let started = std::time::Instant::now();
        let allowed = MIN_COPY_TIME + Duration::from_secs(file.bytes / MIN_COPY_BYTES_PER_S);
        let result = (|| {
            if let Some(dir) = target.parent() {
                std::fs::create_dir_all(dir)
                    .map_err(|e| format!("creating {}: {e}", dir.display()))?;
            }
            let mut out = std::fs::File::create(&part).map_err(|e| e.to_string())?;
            let mut offset = 0;
            while offset < file.bytes {
                if started.elapsed() > allowed {
                    return Err(format!(
                        "stalled: {offset} of {} bytes in {:.0} s",
                        file.bytes,
                        started.elapsed().as_secs_f64()
                    ));
                }
                let len = (file.bytes - offset).min(MAX_FILE_CHUNK);
                let request = FileRequest::Read {
                    name: file.name.clone(),
                    offset,
                    len,
                };
                let chunk = self.ask(keys, source, &request)?;
                if chunk.len() as u64 != len {
                    return Err(format!(
                        "{} bytes at {offset} where {len} were asked for (the file changed?)",
                        chunk.len()
                    ));
                }
                out.write_all(&chunk).map_err(|e| e.to_string())?;
                offset += len;
            }
            out.sync_all().map_err(|e| e.to_string())?;
            drop(out);
            keep(&part, target)
        })();
        let _ = std::fs::remove_file(&part);
        result
    }

    fn save(&self, dir: &Path) {
        let path = dir.join(LEDGER);
        let temp = dir.join(format!("{LEDGER}.tmp"));
        let bytes = serde_json::to_vec_pretty(&self.copied).expect("the ledger serialises");
        if let Err(e) = std::fs::write(&temp, bytes).and_then(|()| std::fs::rename(&temp, &path)) {
            let _ = std::fs::remove_file(&temp);
            tracing::warn!("writing {}: {e}", path.display());
        }
    }

    /// One answer from cell `keys`'s `files` queryable, from the agent `source` names.
    fn ask(
        &self,
        keys: &Keys,
        source: &mut Source,
        request: &FileRequest,
    ) -> Result<Vec<u8>, String> {
        let payload = serde_json::to_vec(request).expect("requests serialise");
        let key_expr = keys.files();
        let attachment = source.signer.sign(&key_expr, &payload);
        let asked = ask::ask(
            &self.session,
            &key_expr,
            payload,
            Some(attachment),
            FILE_TIMEOUT,
        )?;
        loop {
            match asked.next(Duration::from_millis(100)) {
                Next::Answer(answer) if answer.nonce == Some(source.nonce) => {
                    let bytes = answer
                        .payload
                        .map_err(|e| String::from_utf8_lossy(&e).into_owned())?;
                    return match answer.rest.as_slice() {
                        [FILE_OK] => Ok(bytes),
                        [FILE_ERR] => Err(String::from_utf8_lossy(&bytes).into_owned()),
                        _ => Err("a file answer without its status".into()),
                    };
                }
                Next::Answer(_) | Next::Waiting => {}
                Next::Ended => return Err("no answer: the agent is not there".into()),
            }
        }
    }

    /// Who to copy from this round: the one agent answering `info` for `cell`, if its user
    /// may serve the cell. `Err(None)`: no agent there.
    fn source(&self, cell: CellId, keys: &Keys) -> Result<Source, Option<String>> {
        let payload = serde_json::to_vec(&Request::Info).expect("requests serialise");
        let asked =
            ask::ask(&self.session, &keys.rpc(), payload, None, FILE_TIMEOUT).map_err(|_| None)?;
        let infos = ask::infos(asked.all()).map_err(|_| None)?;
        let [(nonce, info)] = infos.as_slice() else {
            return Err(Some(format!(
                "{} agents answer for cell {}: nothing is copied until all but one stop",
                infos.len(),
                cell.0
            )));
        };
        let user = info.user.chars().take(64).collect::<String>();
        if info.cell != cell || !crate::may_serve(&info.user, cell, &self.agent_cells) {
            return Err(Some(format!(
                "the agent answering for cell {} (user {user:?}, cell {}) may not serve it: \
                 nothing is copied from it",
                cell.0, info.cell
            )));
        }
        let password = self.credentials.get(&info.user).ok_or_else(|| {
            Some(format!(
                "the agent's user {user:?} is not in the server's dictionary"
            ))
        })?;
        Ok(Source {
            signer: Signer::new(&info.user, password, *nonce, info.last_files),
            nonce: *nonce,
        })
    }
}

/// What a finished copy kept.
#[derive(Debug)]
enum Kept {
    /// The agent's file as it is.
    Whole,
    /// The agent's file had no summary: what it holds, rewritten with one.
    Recovered(scoopnet_recording::RecoveryReport),
    /// Nothing readable: no copy.
    Nothing(String),
}

/// `target.part`, where a copy is written.
fn part_of(target: &Path) -> PathBuf {
    PathBuf::from(format!("{}.part", target.display()))
}

/// Puts the whole copy `part` in place as `target`: as it is when it has a summary (so that
/// retention can read what it holds), else recovered into a file with one, else not at all.
fn keep(part: &Path, target: &Path) -> Result<Kept, String> {
    if matches!(scoopnet_recording::retention::summary(part), Ok(Some(_))) {
        std::fs::rename(part, target).map_err(|e| e.to_string())?;
        return Ok(Kept::Whole);
    }
    let recovered = PathBuf::from(format!("{}.recovered.part", target.display()));
    let result = match scoopnet_recording::recover(part, &recovered) {
        Ok(report) if report.messages > 0 => std::fs::rename(&recovered, target)
            .map(|()| Kept::Recovered(report))
            .map_err(|e| e.to_string()),
        Ok(_) => Ok(Kept::Nothing("no message in it".into())),
        Err(e) => Ok(Kept::Nothing(e.to_string())),
    };
    let _ = std::fs::remove_file(&recovered);
    result
}

/// Whether `file` may be copied now: the server's recordings (as last swept, plus `added`
/// since, plus every partial copy in the folder) stay under [`COPY_SHARE`] of their budget,
/// and the disk keeps `recordings.min_free_mb` free after it. Overflow counts as no room.
fn room_for(disk: &RecordingsDisk, added: u64, file: &AgentFile) -> Result<(), String> {
    let usage = disk.usage();
    let parts = part_bytes(disk.dir());
    let room = (usage.budget_bytes as f64 * COPY_SHARE) as u64;
    let after = usage
        .used_bytes
        .checked_add(added)
        .and_then(|u| u.checked_add(parts))
        .and_then(|u| u.checked_add(file.bytes));
    if after.is_none_or(|after| after > room) {
        return Err(format!(
            "the server's recordings would pass {:.0} % of their budget",
            COPY_SHARE * 100.0
        ));
    }
    if let Some(free) = disk.free_bytes() {
        let needed = file.bytes.checked_add(disk.policy().min_free_bytes());
        if needed.is_none_or(|needed| free < needed) {
            return Err(format!(
                "the disk has {:.2} GB free, and the copy would leave less than \
                 recordings.min_free_mb",
                free as f64 / 1e9
            ));
        }
    }
    Ok(())
}

/// The bytes of the partial copies (`*.part`) in `dir`.
fn part_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|entries| {
            entries
                .filter_map(Result::ok)
                .filter(|e| e.file_name().to_string_lossy().ends_with(".part"))
                .filter_map(|e| e.metadata().ok())
                .fold(0u64, |sum, m| sum.saturating_add(m.len()))
        })
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use scoopnet_recording::retention::RetentionPolicy;

    use super::*;

    /// A finished recording of a simulated cell with one action, in `dir`.
    fn finished_recording(dir: &Path) -> PathBuf {
        use scoopnet_cells::CellLink;
        use scoopnet_world::{ActionBounds, SimConfig, SimRng};
        let config = SimConfig::default();
        let mut link = crate::loopback::simulated_link(dir, 1);
        let path = link.maintain_recording(None).file.unwrap();
        let action = ActionBounds::for_config(&config).sample(&mut SimRng::seed_from_u64(2));
        link.act(&action, "heuristic", None, None, &[]).unwrap();
        link.finish(None);
        path
    }

    #[test]
    fn a_copy_without_a_summary_is_recovered_and_one_with_nothing_readable_is_not_kept() {
        let dir = std::env::temp_dir().join(format!("scoopnet-keep-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let source = finished_recording(&dir.join("agent"));
        let bytes = std::fs::read(&source).unwrap();
        let target = dir.join("cell1-1-0.mcap");
        let part = part_of(&target);

        std::fs::write(&part, &bytes).unwrap();
        assert!(matches!(keep(&part, &target), Ok(Kept::Whole)));
        assert_eq!(std::fs::read(&target).unwrap(), bytes, "kept as it is");

        // Cut short before its summary (an agent that crashed): recovered, with a summary.
        let cut = dir.join("cell1-2-0.mcap");
        std::fs::write(part_of(&cut), &bytes[..bytes.len() * 3 / 4]).unwrap();
        match keep(&part_of(&cut), &cut) {
            Ok(Kept::Recovered(report)) => assert!(report.messages > 0, "{report:?}"),
            other => panic!("expected a recovery, got {other:?}"),
        }
        let summary = scoopnet_recording::retention::summary(&cut).unwrap();
        assert!(
            summary.is_some(),
            "the recovered copy has a summary retention can read"
        );

        // Nothing readable: no copy at all.
        let junk = dir.join("cell1-3-0.mcap");
        std::fs::write(part_of(&junk), b"not an mcap file at all").unwrap();
        assert!(matches!(keep(&part_of(&junk), &junk), Ok(Kept::Nothing(_))));
        assert!(!junk.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_copy_needs_room_in_the_budget_counting_partial_copies_and_on_the_disk() {
        let dir = std::env::temp_dir().join(format!("scoopnet-room-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let file = |bytes| AgentFile {
            name: "cell1-1-0.mcap".into(),
            bytes,
            active: false,
        };
        let policy = RetentionPolicy {
            budget_gb: 1e-3, // 1 MB: copies up to 800 kB.
            min_free_mb: 0.0,
            ..RetentionPolicy::default()
        };
        let disk = RecordingsDisk::new(dir.clone(), policy);
        disk.sweep(std::time::SystemTime::now());
        assert!(room_for(&disk, 0, &file(700_000)).is_ok());
        assert!(
            room_for(&disk, 200_000, &file(700_000)).is_err(),
            "what this round copied"
        );
        // A partial copy left in the folder counts.
        std::fs::write(dir.join("cell1-9-0.mcap.part"), vec![0u8; 200_000]).unwrap();
        let over = room_for(&disk, 0, &file(700_000)).unwrap_err();
        assert!(over.contains("budget"), "{over}");
        // A listed size that would overflow is no room, not a wrap-around.
        assert!(room_for(&disk, u64::MAX - 10, &file(100)).is_err());
        assert!(room_for(&disk, 0, &file(u64::MAX)).is_err());
        // The disk's own free space, whatever the budget.
        let generous = RetentionPolicy {
            budget_gb: 1e6,
            min_free_mb: 1e9,
            ..RetentionPolicy::default()
        };
        let disk = RecordingsDisk::new(dir.clone(), generous);
        disk.sweep(std::time::SystemTime::now());
        let full = room_for(&disk, 0, &file(1_000)).unwrap_err();
        assert!(full.contains("free"), "{full}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn an_agent_serves_finished_recordings_only_and_in_bounded_chunks() {
        let dir = std::env::temp_dir().join(format!("scoopnet-files-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let disk = RecordingsDisk::new(dir.clone(), RetentionPolicy::default());
        let data: Vec<u8> = (0..3000u32).map(|i| (i % 251) as u8).collect();
        std::fs::write(dir.join("cell1-1-0.mcap"), &data).unwrap();
        std::fs::write(dir.join("cell1-2-0.mcap"), b"open").unwrap();
        std::fs::write(dir.join("notes.txt"), b"not a recording").unwrap();
        disk.opened(&dir.join("cell1-2-0.mcap"));

        let list: AgentFiles =
            serde_json::from_slice(&serve(&disk, FileRequest::List).unwrap()).unwrap();
        let names: Vec<(&str, u64, bool)> = list
            .files
            .iter()
            .map(|f| (f.name.as_str(), f.bytes, f.active))
            .collect();
        assert_eq!(
            names,
            [("cell1-1-0.mcap", 3000, false), ("cell1-2-0.mcap", 4, true)]
        );
        let read = |name: &str, offset, len| {
            serve(
                &disk,
                FileRequest::Read {
                    name: name.into(),
                    offset,
                    len,
                },
            )
        };
        assert_eq!(read("cell1-1-0.mcap", 1000, 500).unwrap(), data[1000..1500]);
        // The end of the file: what is there.
        assert_eq!(read("cell1-1-0.mcap", 2900, 500).unwrap(), data[2900..]);
        let refusals = [
            (read("cell1-2-0.mcap", 0, 4), "being written"),
            (read("../cell1-1-0.mcap", 0, 4), "not a recording name"),
            (read("notes.txt", 0, 4), "not a recording name"),
            (read("cell1-1-0.mcap", 0, MAX_FILE_CHUNK + 1), "at most"),
            (read("cell1-1-0.mcap", 3001, 1), "has 3000 bytes"),
            (read("cell1-9-0.mcap", 0, 1), "opening"),
        ];
        for (result, expected) in refusals {
            let message = result.unwrap_err();
            assert!(message.contains(expected), "{message}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
