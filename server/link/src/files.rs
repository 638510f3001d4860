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
use zenoh::query::{ConsolidationMode, Query, QueryTarget};

use crate::LinkError;
use crate::protocol::{
    AgentFile, AgentFiles, FileRequest, Keys, MAX_FILE_CHUNK, MAX_LISTED_FILES, Reply, Request,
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
    let answered = match request.and_then(|request| serve(disk, request)) {
        Ok(bytes) => query.reply(query.key_expr().clone(), bytes).wait(),
        Err(message) => query.reply_err(message).wait(),
    };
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
        cells: Vec<CellId>,
        disk: &Arc<RecordingsDisk>,
        every: Duration,
    ) -> Self {
        let (stop, stopped) = std::sync::mpsc::channel::<()>();
        let disk = Arc::downgrade(disk);
        let spawned = std::thread::Builder::new()
            .name("agent-recordings".into())
            .spawn(move || {
                let mut copier = Copier::new(session, credentials, disk);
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
    disk: Weak<RecordingsDisk>,
    /// Name → bytes of each file copied, while its agent still lists it.
    copied: BTreeMap<String, u64>,
    /// The last reason a cell's file was not copied, so that it is logged once.
    held_back: BTreeMap<CellId, String>,
}

impl Copier {
    fn new(
        session: zenoh::Session,
        credentials: Arc<Credentials>,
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
            disk,
            copied,
            held_back: BTreeMap::new(),
        }
    }

    /// Copies what cell `cell`'s agent has and this server lacks. `None` once the disk is
    /// gone (the server is stopping).
    fn copy_from(&mut self, cell: CellId) -> Option<()> {
        let disk = self.disk.upgrade()?;
        let keys = Keys::new(cell);
        // An agent that is not there is asked again next round.
        let Ok(mut signer) = self.signer(&keys) else {
            return Some(());
        };
        let listed = match self
            .ask(&keys, &mut signer, &FileRequest::List)
            .and_then(|bytes| {
                serde_json::from_slice::<AgentFiles>(&bytes).map_err(|e| e.to_string())
            }) {
            Ok(listed) => listed,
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
        for file in listed.files.iter().filter(|f| !f.active) {
            let Some(target) = disk.file_of(&file.name) else {
                continue;
            };
            if self.copied.contains_key(&file.name) || target.exists() {
                continue;
            }
            let usage = disk.usage();
            let room = (usage.budget_bytes as f64 * COPY_SHARE) as u64;
            if usage.used_bytes + file.bytes > room {
                self.hold_back(
                    cell,
                    format!(
                        "the server's recordings would pass {:.0} % of their budget; {} stays on \
                         the agent only",
                        COPY_SHARE * 100.0,
                        file.name
                    ),
                );
                break;
            }
            match self.copy(&keys, &mut signer, file, &target) {
                Ok(()) => {
                    tracing::info!(%cell, recording = file.name, bytes = file.bytes, "recording copied from the cell's agent");
                    self.copied.insert(file.name.clone(), file.bytes);
                    self.held_back.remove(&cell);
                    changed = true;
                }
                Err(e) => {
                    self.hold_back(cell, format!("copying {}: {e}", file.name));
                    break;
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

    /// Copies `file` into `target` through `target.part`.
    fn copy(
        &self,
        keys: &Keys,
        signer: &mut Signer,
        file: &AgentFile,
        target: &Path,
    ) -> Result<(), String> {
        let part = PathBuf::from(format!("{}.part", target.display()));
        let result = (|| {
            if let Some(dir) = target.parent() {
                std::fs::create_dir_all(dir)
                    .map_err(|e| format!("creating {}: {e}", dir.display()))?;
            }
            let mut out = std::fs::File::create(&part).map_err(|e| e.to_string())?;
            let mut offset = 0;
            while offset < file.bytes {
                let len = (file.bytes - offset).min(MAX_FILE_CHUNK);
                let request = FileRequest::Read {
                    name: file.name.clone(),
                    offset,
                    len,
                };
                let chunk = self.ask(keys, signer, &request)?;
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
            std::fs::rename(&part, target).map_err(|e| e.to_string())
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&part);
        }
        result
    }

    fn save(&self, dir: &Path) {
        let path = dir.join(LEDGER);
        let temp = dir.join(format!("{LEDGER}.tmp"));
        let bytes = serde_json::to_vec_pretty(&self.copied).expect("the ledger serialises");
        if let Err(e) = std::fs::write(&temp, bytes).and_then(|()| std::fs::rename(&temp, &path)) {
            tracing::warn!("writing {}: {e}", path.display());
        }
    }

    /// One answer from cell `keys`'s `files` queryable.
    fn ask(
        &self,
        keys: &Keys,
        signer: &mut Signer,
        request: &FileRequest,
    ) -> Result<Vec<u8>, String> {
        let payload = serde_json::to_vec(request).expect("requests serialise");
        let key_expr = keys.files();
        let attachment = signer.sign(&key_expr, &payload);
        self.get(&key_expr, payload, Some(attachment))
    }

    /// What to sign this round's requests to cell `keys` with: the agent's `info` says its user,
    /// nonce and last accepted counter.
    fn signer(&self, keys: &Keys) -> Result<Signer, String> {
        let payload = serde_json::to_vec(&Request::Info).expect("requests serialise");
        let bytes = self.get(&keys.rpc(), payload, None)?;
        let info = match serde_json::from_slice::<Reply>(&bytes).map_err(|e| e.to_string())? {
            Reply::Info(info) => info,
            other => return Err(format!("unexpected answer {other:?}")),
        };
        let password = self.credentials.get(&info.user).ok_or_else(|| {
            format!(
                "the agent's user {:?} is not in the server's dictionary",
                info.user
            )
        })?;
        Ok(Signer::new(
            &info.user,
            password,
            info.nonce,
            info.last_files,
        ))
    }

    /// One answer to `payload` (signed with `attachment`) on `key_expr`.
    fn get(
        &self,
        key_expr: &str,
        payload: Vec<u8>,
        attachment: Option<Vec<u8>>,
    ) -> Result<Vec<u8>, String> {
        let mut get = self
            .session
            .get(key_expr)
            .payload(payload)
            .target(QueryTarget::BestMatching)
            .consolidation(ConsolidationMode::None)
            .timeout(FILE_TIMEOUT);
        if let Some(attachment) = attachment {
            get = get.attachment(attachment);
        }
        let replies = get.wait().map_err(|e| e.to_string())?;
        match replies.recv() {
            Ok(reply) => match reply.result() {
                Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
                Err(e) => Err(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned()),
            },
            Err(_) => Err("no answer: the agent is not there".into()),
        }
    }
}

#[cfg(test)]
mod tests {
    use scoopnet_recording::retention::RetentionPolicy;

    use super::*;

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
