//! Reading recordings: a streaming scan of an MCAP file's records that works on complete,
//! crashed (unfinished) and damaged files alike, and reports exactly where a file went wrong.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use mcap::records::{self, Record};
use scoopnet_world::CellId;

use crate::RecordingError;
use crate::messages::{CellMessage, Topic};
use crate::writer::METADATA_NAME;

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
const OP_CHUNK: u8 = 0x06;
/// The length the `mcap` writer puts in a chunk's header until the chunk is closed.
const OPEN_CHUNK_LENGTH: u64 = u64::MAX;
/// No single record of ours comes near this; a larger length is corruption.
const MAX_RECORD_BYTES: u64 = 1 << 30;
/// Our recorder closes chunks at 8 MiB; other writers' chunks stay well below this.
const MAX_CHUNK_BYTES: u64 = 256 << 20;

/// A channel as the file declares it.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelInfo {
    pub id: u16,
    pub topic: String,
    pub message_encoding: String,
    pub schema_name: String,
    pub schema_encoding: String,
    pub schema_data: Vec<u8>,
}

/// One message, undecoded.
#[derive(Debug, Clone)]
pub struct RawMessage {
    pub channel: std::sync::Arc<ChannelInfo>,
    pub log_time_ns: u64,
    pub sequence: u32,
    pub data: Vec<u8>,
    /// Byte offset of the record (top-level message or chunk) that held it.
    pub offset: u64,
}

impl RawMessage {
    /// The cell and topic, if this is one of ours.
    pub fn topic(&self) -> Option<(CellId, Topic)> {
        Topic::parse(&self.channel.topic)
    }

    /// Decodes one of our messages; a foreign topic or a malformed payload is an error that
    /// names the file and offset.
    pub fn decode(&self, path: &Path) -> Result<(CellId, CellMessage), RecordingError> {
        let (cell, topic) = self.topic().ok_or_else(|| RecordingError::Corrupt {
            path: path.to_owned(),
            offset: self.offset,
            reason: format!(
                "topic {:?} is not a scoopnet cell topic",
                self.channel.topic
            ),
        })?;
        let message = CellMessage::decode(&topic, &self.data, self.log_time_ns).map_err(|e| {
            RecordingError::Corrupt {
                path: path.to_owned(),
                offset: self.offset,
                reason: format!("{}: {e}", self.channel.topic),
            }
        })?;
        Ok((cell, message))
    }
}

/// How a scan ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Ending {
    /// Footer and closing magic: the recorder finished the file.
    Complete,
    /// No footer: the recorder was killed. The file stops between records or inside the
    /// chunk that was open (lost); everything before `offset` is intact.
    Unfinished { offset: u64 },
}

/// The `scoopnet` metadata record: which cell, and its tray (JSON of `TrayConfig`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RecordingMetadata {
    pub cell: Option<CellId>,
    pub tray_json: Option<String>,
    /// Every key, as written.
    pub raw: std::collections::BTreeMap<String, String>,
}

/// Streams the messages of one MCAP file in file order (which for our recorder is time
/// order). Iteration yields `Err` once, at the first damage, and then stops.
pub struct RecordingReader {
    path: PathBuf,
    file: BufReader<File>,
    len: u64,
    offset: u64,
    schemas: HashMap<u16, (String, String, Vec<u8>)>,
    channels: HashMap<u16, std::sync::Arc<ChannelInfo>>,
    pending: std::collections::VecDeque<RawMessage>,
    metadata: RecordingMetadata,
    ending: Option<Ending>,
    failed: bool,
}

impl RecordingReader {
    /// Opens `path` and checks the MCAP magic.
    pub fn open(path: &Path) -> Result<Self, RecordingError> {
        let io = |e| RecordingError::io(path, e);
        let file = File::open(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        let mut file = BufReader::with_capacity(1 << 20, file);
        let mut magic = [0u8; 8];
        if len < 8 {
            return Err(RecordingError::NotMcap {
                path: path.to_owned(),
                reason: format!("{len} bytes is too short for the MCAP magic"),
            });
        }
        file.read_exact(&mut magic).map_err(io)?;
        if &magic != MAGIC {
            return Err(RecordingError::NotMcap {
                path: path.to_owned(),
                reason: "it does not start with the MCAP magic bytes".to_owned(),
            });
        }
        Ok(Self {
            path: path.to_owned(),
            file,
            len,
            offset: 8,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            pending: Default::default(),
            metadata: RecordingMetadata::default(),
            ending: None,
            failed: false,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The channels seen so far.
    pub fn channels(&self) -> impl Iterator<Item = &ChannelInfo> {
        self.channels.values().map(|c| c.as_ref())
    }

    /// The `scoopnet` metadata (read near the start of the file).
    pub fn metadata(&self) -> &RecordingMetadata {
        &self.metadata
    }

    /// How the file ended, once iteration has finished without an error.
    pub fn ending(&self) -> Option<&Ending> {
        self.ending.as_ref()
    }

    fn corrupt(&self, offset: u64, reason: impl Into<String>) -> RecordingError {
        RecordingError::Corrupt {
            path: self.path.clone(),
            offset,
            reason: reason.into(),
        }
    }

    /// Reads the next top-level record; `Ok(None)` at a clean end.
    fn next_record(&mut self) -> Result<Option<()>, RecordingError> {
        let start = self.offset;
        let remaining = self.len - start;
        if remaining == 0 {
            self.ending = Some(Ending::Unfinished { offset: start });
            return Ok(None);
        }
        if remaining < 9 {
            return Err(self.corrupt(
                start,
                format!("truncated: {remaining} bytes where a record header needs 9"),
            ));
        }
        let mut head = [0u8; 9];
        self.file
            .read_exact(&mut head)
            .map_err(|e| RecordingError::io(&self.path, e))?;
        let opcode = head[0];
        let body_len = u64::from_le_bytes(head[1..9].try_into().expect("8 bytes"));
        if opcode == OP_CHUNK && body_len == OPEN_CHUNK_LENGTH {
            // The chunk a recorder was writing when it died: its length is filled in only
            // when it closes. Everything before it is intact.
            self.ending = Some(Ending::Unfinished { offset: start });
            return Ok(None);
        }
        if body_len > remaining - 9 || body_len > MAX_RECORD_BYTES {
            return Err(self.corrupt(
                start,
                format!(
                    "truncated: record 0x{opcode:02x} claims {body_len} bytes, {} remain",
                    remaining - 9
                ),
            ));
        }
        let mut body = vec![0u8; body_len as usize];
        self.file
            .read_exact(&mut body)
            .map_err(|e| RecordingError::io(&self.path, e))?;
        self.offset = start + 9 + body_len;
        let record = mcap::parse_record(opcode, &body)
            .map_err(|e| self.corrupt(start, format!("record 0x{opcode:02x}: {e}")))?;
        match record {
            Record::Footer(_) => {
                let mut magic = [0u8; 8];
                let tail = self.file.read_exact(&mut magic);
                if tail.is_err() || &magic != MAGIC {
                    return Err(self.corrupt(self.offset, "footer without the closing magic"));
                }
                self.ending = Some(Ending::Complete);
                return Ok(None);
            }
            Record::Chunk { header, data } => {
                // A damaged header can claim any size; the decompressor would allocate it.
                if header.uncompressed_size > MAX_CHUNK_BYTES {
                    return Err(self.corrupt(
                        start,
                        format!(
                            "chunk claims {} uncompressed bytes (more than {MAX_CHUNK_BYTES})",
                            header.uncompressed_size
                        ),
                    ));
                }
                let records = self.decompress(&header, &data, start)?;
                let mut at = 0usize;
                while at < records.len() {
                    let rest = &records[at..];
                    if rest.len() < 9 {
                        return Err(self.corrupt(start, "chunk: a record header is cut off"));
                    }
                    let op = rest[0];
                    let n = u64::from_le_bytes(rest[1..9].try_into().expect("8 bytes"));
                    if n > (rest.len() - 9) as u64 {
                        return Err(self.corrupt(
                            start,
                            format!(
                                "chunk: record 0x{op:02x} claims {n} bytes, {} remain",
                                rest.len() - 9
                            ),
                        ));
                    }
                    let body = &rest[9..9 + n as usize];
                    let inner = mcap::parse_record(op, body).map_err(|e| {
                        self.corrupt(start, format!("chunk: record 0x{op:02x}: {e}"))
                    })?;
                    self.take(inner, start)?;
                    at += 9 + n as usize;
                }
            }
            other => self.take(other, start)?,
        }
        Ok(Some(()))
    }

    /// The chunk's records, decompressed into at most the size its header states and checked
    /// against its CRC.
    fn decompress(
        &self,
        header: &records::ChunkHeader,
        data: &[u8],
        offset: u64,
    ) -> Result<Vec<u8>, RecordingError> {
        let size = header.uncompressed_size as usize;
        let records = match header.compression.as_str() {
            "" => data.to_vec(),
            "zstd" => zstd::bulk::decompress(data, size)
                .map_err(|e| self.corrupt(offset, format!("chunk: zstd: {e}")))?,
            other => {
                return Err(self.corrupt(
                    offset,
                    format!("chunk compression {other:?} is not supported (zstd or none)"),
                ));
            }
        };
        if records.len() != size {
            return Err(self.corrupt(
                offset,
                format!(
                    "chunk holds {} bytes, its header says {size}",
                    records.len()
                ),
            ));
        }
        if header.uncompressed_crc != 0 && crc32fast::hash(&records) != header.uncompressed_crc {
            return Err(self.corrupt(offset, "chunk CRC mismatch"));
        }
        Ok(records)
    }

    fn take(&mut self, record: Record<'_>, offset: u64) -> Result<(), RecordingError> {
        match record {
            Record::Schema { header, data } => {
                self.schemas.insert(
                    header.id,
                    (
                        header.name.clone(),
                        header.encoding.clone(),
                        data.into_owned(),
                    ),
                );
            }
            Record::Channel(records::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
                ..
            }) => {
                let (schema_name, schema_encoding, schema_data) =
                    self.schemas.get(&schema_id).cloned().unwrap_or_default();
                self.channels.insert(
                    id,
                    std::sync::Arc::new(ChannelInfo {
                        id,
                        topic,
                        message_encoding,
                        schema_name,
                        schema_encoding,
                        schema_data,
                    }),
                );
            }
            Record::Message { header, data } => {
                let channel = self
                    .channels
                    .get(&header.channel_id)
                    .cloned()
                    .ok_or_else(|| {
                        self.corrupt(
                            offset,
                            format!("message on undeclared channel {}", header.channel_id),
                        )
                    })?;
                self.pending.push_back(RawMessage {
                    channel,
                    log_time_ns: header.log_time,
                    sequence: header.sequence,
                    data: data.into_owned(),
                    offset,
                });
            }
            Record::Metadata(m) if m.name == METADATA_NAME => {
                self.metadata = RecordingMetadata {
                    cell: m.metadata.get("cell").and_then(|c| c.parse().ok()),
                    tray_json: m.metadata.get("tray").cloned(),
                    raw: m.metadata,
                };
            }
            _ => {}
        }
        Ok(())
    }

    /// Reads on until the metadata record has been seen (it is the first record our recorder
    /// writes), keeping any messages for iteration.
    pub fn read_metadata(&mut self) -> Result<&RecordingMetadata, RecordingError> {
        while self.metadata.tray_json.is_none() && self.ending.is_none() && !self.failed {
            match self.next_record() {
                Ok(Some(())) => {}
                Ok(None) => break,
                Err(e) => {
                    self.failed = true;
                    return Err(e);
                }
            }
        }
        Ok(&self.metadata)
    }

    /// Restarts from the beginning of the file.
    pub fn rewind(&mut self) -> Result<(), RecordingError> {
        self.file
            .seek(SeekFrom::Start(8))
            .map_err(|e| RecordingError::io(&self.path, e))?;
        self.offset = 8;
        self.pending.clear();
        self.ending = None;
        self.failed = false;
        Ok(())
    }
}

impl Iterator for RecordingReader {
    type Item = Result<RawMessage, RecordingError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(m) = self.pending.pop_front() {
                return Some(Ok(m));
            }
            if self.failed || self.ending.is_some() {
                return None;
            }
            match self.next_record() {
                Ok(Some(())) => {}
                Ok(None) => return None,
                Err(e) => {
                    self.failed = true;
                    return Some(Err(e));
                }
            }
        }
    }
}
