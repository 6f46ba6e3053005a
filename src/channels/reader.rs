//! Reading stage files back, for resume: whole stages or nothing.
//!
//! A stage file is scanned front to back with `IgnoreEndMagic` and chunk CRCs
//! checked, stopping at the first damaged record (DESIGN.md §2). The stage is
//! complete only if a `StageEnd` for it was read, its count matches the messages
//! before it, and its config hash is the one expected.

use std::path::{Path, PathBuf};

use prost::Message as _;

use super::STAGE_END_TOPIC;
use super::proto::StageEnd;
use crate::stages::Stage;

/// Why a stage file gives no complete stage.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The file is absent.
    #[error("{path}: no such stage file")]
    Missing {
        /// The file looked for.
        path: PathBuf,
    },
    /// The file could not be read.
    #[error("reading {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// No readable StageEnd: the stage was interrupted (or the file damaged) before it finished.
    #[error("{path}: stage `{stage}` is incomplete ({why})")]
    Incomplete {
        /// The file.
        path: PathBuf,
        /// The stage.
        stage: &'static str,
        /// What was found instead.
        why: String,
    },
    /// The stage finished, but with another config.
    #[error(
        "{path}: stage `{stage}` was made with config {found}, the pipeline now hashes to {expected}"
    )]
    ConfigChanged {
        /// The file.
        path: PathBuf,
        /// The stage.
        stage: &'static str,
        /// Hash stored in the file.
        found: String,
        /// Hash of the current config.
        expected: String,
    },
}

/// One message read back from a stage file.
#[derive(Debug, Clone, PartialEq)]
pub struct OwnedMessage {
    /// Its topic.
    pub topic: String,
    /// Its schema name, e.g. `foxglove.RawImage`.
    pub schema: String,
    /// The encoded protobuf payload, byte for byte as written.
    pub data: Vec<u8>,
}

/// A complete stage: every message before its StageEnd, and the StageEnd.
#[derive(Debug, Clone, PartialEq)]
pub struct StageRecord {
    /// Messages in file order.
    pub messages: Vec<OwnedMessage>,
    /// The marker.
    pub end: StageEnd,
}

impl StageRecord {
    /// The messages on `topic`.
    pub fn on(&self, topic: &str) -> impl Iterator<Item = &OwnedMessage> + use<'_> {
        let topic = topic.to_owned();
        self.messages.iter().filter(move |m| m.topic == topic)
    }
}

/// Reads `stage` from the file at `path`; see [`read_stage`].
///
/// # Errors
/// See [`ReadError`].
pub fn read_stage_file(
    path: &Path,
    stage: Stage,
    expected_hash: Option<&str>,
) -> Result<StageRecord, ReadError> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(ReadError::Missing {
                path: path.to_owned(),
            });
        }
        Err(source) => {
            return Err(ReadError::Io {
                path: path.to_owned(),
                source,
            });
        }
    };
    read_stage(&bytes, path, stage, expected_hash)
}

/// Everything readable in a stage file, complete or not (for replay of crashed runs).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Scan {
    /// Messages before the first StageEnd (or before the damage), in file order.
    pub messages: Vec<OwnedMessage>,
    /// The first StageEnd, if one was readable.
    pub end: Option<StageEnd>,
    /// Why the scan stopped early, if it did.
    pub damage: Option<String>,
}

/// The largest record the reader accepts: 64 times the file, between 64 MiB and 4 GiB. A
/// record inside a compressed chunk may be larger than the file, but a corrupt length must
/// not make the reader allocate without bound (mcap 0.26's `MessageStream` sets no limit
/// there; `tools/fuzz` found a file that made it ask for 2^58 bytes).
fn record_limit(file_len: usize) -> usize {
    file_len.saturating_mul(64).clamp(64 << 20, 4 << 30)
}

/// The messages of an MCAP file in file order, then the first error, if any: records are
/// read by mcap's sans-io reader with chunk CRCs checked and [`record_limit`], and
/// messages are resolved against the channels and schemas read before them.
fn messages(bytes: &[u8], mut f: impl FnMut(OwnedMessage) -> bool) -> Option<String> {
    use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
    use std::collections::HashMap;
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_end_magic(true)
            .with_validate_chunk_crcs(true)
            .with_record_length_limit(record_limit(bytes.len())),
    );
    let mut rest = bytes;
    let mut schemas: HashMap<u16, String> = HashMap::new();
    let mut channels: HashMap<u16, (String, String)> = HashMap::new();
    while let Some(event) = reader.next_event() {
        match event {
            Ok(LinearReadEvent::ReadRequest(need)) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
            }
            Ok(LinearReadEvent::Record { data, opcode }) => {
                match mcap::parse_record(opcode, data) {
                    Ok(mcap::records::Record::Schema { header, .. }) => {
                        schemas.insert(header.id, header.name);
                    }
                    Ok(mcap::records::Record::Channel(c)) => {
                        let schema = schemas.get(&c.schema_id).cloned().unwrap_or_default();
                        channels.insert(c.id, (c.topic, schema));
                    }
                    Ok(mcap::records::Record::Message { header, data }) => {
                        let Some((topic, schema)) = channels.get(&header.channel_id) else {
                            return Some(format!(
                                "a message on unknown channel {}",
                                header.channel_id
                            ));
                        };
                        let msg = OwnedMessage {
                            topic: topic.clone(),
                            schema: schema.clone(),
                            data: data.into_owned(),
                        };
                        if !f(msg) {
                            return None;
                        }
                    }
                    Ok(_) => {}
                    Err(e) => return Some(e.to_string()),
                }
            }
            Err(e) => return Some(e.to_string()),
        }
    }
    None
}

/// Scans the bytes of a stage file front to back, stopping at the first StageEnd or damaged record.
pub fn scan(bytes: &[u8]) -> Scan {
    scan_until(bytes, true)
}

/// Scans a training segment, which carries a StageEnd mark at every checkpoint: the messages
/// up to the last mark whose count matches, with that mark (`end` is `None` without one).
pub fn scan_marks(bytes: &[u8]) -> Scan {
    scan_until(bytes, false)
}

/// The scan of [`scan`] (`first`: stop at the first StageEnd, and without one keep every
/// message read) and of [`scan_marks`] (keep the messages up to the last StageEnd whose count
/// matches the messages before it).
fn scan_until(bytes: &[u8], first: bool) -> Scan {
    let mut out = Scan::default();
    let (mut seen, mut kept) = (0u64, Vec::new());
    let mut bad_end = None;
    let damage = messages(bytes, |msg| {
        seen += 1;
        if msg.topic != STAGE_END_TOPIC {
            kept.push(msg);
            return true;
        }
        match StageEnd::decode(msg.data.as_slice()) {
            Ok(end) if first || end.message_count == seen - 1 => {
                out.messages.append(&mut kept);
                out.end = Some(end);
                !first
            }
            Ok(_) => true,
            Err(e) => {
                bad_end = Some(format!("bad StageEnd: {e}"));
                false
            }
        }
    });
    out.damage = bad_end.or(damage);
    if first && out.end.is_none() {
        out.messages.append(&mut kept);
    }
    out
}

/// Reads `stage` from the bytes of a stage file, which may be truncated or damaged.
///
/// Returns the whole stage or an error, never part of a stage. `path` only labels errors.
///
/// # Errors
/// [`ReadError::Incomplete`] when no valid StageEnd is found; [`ReadError::ConfigChanged`]
/// when `expected_hash` is given and differs from the stored one.
pub fn read_stage(
    bytes: &[u8],
    path: &Path,
    stage: Stage,
    expected_hash: Option<&str>,
) -> Result<StageRecord, ReadError> {
    let incomplete = |why: String| ReadError::Incomplete {
        path: path.to_owned(),
        stage: stage.name(),
        why,
    };
    let marked = !stage.is_preprocess();
    let Scan {
        messages,
        end,
        damage,
    } = if marked {
        scan_marks(bytes)
    } else {
        scan(bytes)
    };
    let Some(end) = end else {
        return Err(incomplete(damage.map_or_else(
            || "no StageEnd".to_owned(),
            |d| format!("no StageEnd before damage: {d}"),
        )));
    };
    if end.stage != stage.name() {
        return Err(incomplete(format!("it holds stage `{}`", end.stage)));
    }
    if !marked && usize::try_from(end.message_count).ok() != Some(messages.len()) {
        return Err(incomplete(format!(
            "StageEnd counts {} messages, the file has {}",
            end.message_count,
            messages.len()
        )));
    }
    if let Some(expected) = expected_hash
        && expected != end.config_hash
    {
        return Err(ReadError::ConfigChanged {
            path: path.to_owned(),
            stage: stage.name(),
            found: end.config_hash,
            expected: expected.to_owned(),
        });
    }
    Ok(StageRecord { messages, end })
}
