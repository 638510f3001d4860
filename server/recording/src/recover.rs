//! `scoopnet record recover IN OUT`: a complete, indexed copy of whatever a damaged or
//! unfinished recording still holds.

use std::collections::HashMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use mcap::records::{MessageHeader, Metadata};
use mcap::{WriteOptions, Writer};
use serde::Serialize;

use crate::RecordingError;
use crate::reader::{Ending, RecordingReader};
use crate::writer::METADATA_NAME;

/// What recovery kept and where the input stopped being readable.
#[derive(Debug, Clone, Serialize)]
pub struct RecoveryReport {
    pub messages: u64,
    pub channels: usize,
    /// `complete`, `unfinished` (the recorder stopped between records: nothing lost beyond
    /// the last closed chunk) or `damaged`.
    pub input: String,
    /// The error that ended the scan of a damaged input.
    pub damage: Option<String>,
}

/// Copies every readable message of `input` into a new, finished MCAP file at `output`.
pub fn recover(input: &Path, output: &Path) -> Result<RecoveryReport, RecordingError> {
    if input == output {
        return Err(RecordingError::Unusable {
            path: output.to_owned(),
            reason: "recover writes a new file: give an output path other than the input"
                .to_owned(),
        });
    }
    let mut reader = RecordingReader::open(input)?;
    let metadata = reader.read_metadata().ok().map(|m| m.raw.clone());
    let file = File::create(output).map_err(|e| RecordingError::io(output, e))?;
    let wrap = |e| RecordingError::write(output, e);
    let mut writer: Writer<BufWriter<File>> = WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .profile("")
        .library(format!(
            "scoopnet {} (recovered)",
            env!("CARGO_PKG_VERSION")
        ))
        .create(BufWriter::new(file))
        .map_err(wrap)?;
    if let Some(metadata) = metadata.filter(|m| !m.is_empty()) {
        writer
            .write_metadata(&Metadata {
                name: METADATA_NAME.to_owned(),
                metadata,
            })
            .map_err(wrap)?;
    }
    let mut channels: HashMap<u16, u16> = HashMap::new();
    let mut messages = 0u64;
    let mut damage = None;
    for message in &mut reader {
        let message = match message {
            Ok(m) => m,
            Err(e) => {
                damage = Some(e.to_string());
                break;
            }
        };
        let c = &message.channel;
        let channel_id = match channels.get(&c.id) {
            Some(&id) => id,
            None => {
                let schema_id = if c.schema_name.is_empty() {
                    0
                } else {
                    writer
                        .add_schema(&c.schema_name, &c.schema_encoding, &c.schema_data)
                        .map_err(wrap)?
                };
                let id = writer
                    .add_channel(
                        schema_id,
                        &c.topic,
                        &c.message_encoding,
                        &Default::default(),
                    )
                    .map_err(wrap)?;
                channels.insert(c.id, id);
                id
            }
        };
        writer
            .write_to_known_channel(
                &MessageHeader {
                    channel_id,
                    sequence: message.sequence,
                    log_time: message.log_time_ns,
                    publish_time: message.log_time_ns,
                },
                &message.data,
            )
            .map_err(wrap)?;
        messages += 1;
    }
    writer.finish().map_err(wrap)?;
    let input_state = match (&damage, reader.ending()) {
        (Some(_), _) => "damaged",
        (None, Some(Ending::Complete)) => "complete",
        (None, _) => "unfinished",
    };
    Ok(RecoveryReport {
        messages,
        channels: channels.len(),
        input: input_state.to_owned(),
        damage,
    })
}
