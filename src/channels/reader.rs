//! Reading stage files back, for resume: whole stages or nothing.
//!
//! A stage file is scanned front to back (no end magic needed, chunk CRCs checked),
//! stopping at the first damaged record (DESIGN.md §2). Records come from mcap's sans-io
//! reader with a length limit, and the few record kinds read here are parsed with every
//! length checked ([`Fields`]): mcap 0.26's `MessageStream` and `parse_record` allocate
//! whatever a corrupt length asks (two fuzz finds, in `tools/fuzz/regressions`). The stage is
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

/// Every record of an MCAP file, chunks unpacked, as `f(opcode, body)` until `f` says stop;
/// then the first error, if any. Records are read by mcap's sans-io reader with chunk CRCs
/// checked and [`record_limit`]; with `strict_end` a missing footer or end magic is an
/// error too. Only the caller parses the bodies (see [`Fields`]), so that a corrupt length
/// inside a record is a bounds error, not an allocation.
pub(super) fn for_each_record(
    bytes: &[u8],
    strict_end: bool,
    mut f: impl FnMut(u8, &[u8]) -> Result<bool, String>,
) -> Option<String> {
    use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_end_magic(!strict_end)
            .with_validate_chunk_crcs(true)
            .with_record_length_limit(record_limit(bytes.len())),
    );
    let mut rest = bytes;
    while let Some(event) = reader.next_event() {
        match event {
            Ok(LinearReadEvent::ReadRequest(need)) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
            }
            Ok(LinearReadEvent::Record { data, opcode }) => match f(opcode, data) {
                Ok(true) => {}
                Ok(false) => return None,
                Err(e) => return Some(e),
            },
            Err(e) => return Some(e.to_string()),
        }
    }
    None
}

/// MCAP record opcodes this crate reads.
pub(super) mod op {
    /// Schema.
    pub const SCHEMA: u8 = 0x03;
    /// Channel.
    pub const CHANNEL: u8 = 0x04;
    /// Message.
    pub const MESSAGE: u8 = 0x05;
    /// Attachment.
    pub const ATTACHMENT: u8 = 0x09;
}

/// The fields of one record body, read front to back with every length checked against
/// what is left (MCAP's little-endian integers and u32-prefixed strings and byte arrays).
pub(super) struct Fields<'a>(pub &'a [u8]);

impl<'a> Fields<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        if n > self.0.len() {
            return Err(format!("a record field of {n} bytes runs past its record"));
        }
        let (head, tail) = self.0.split_at(n);
        self.0 = tail;
        Ok(head)
    }

    /// A little-endian integer of `N` bytes.
    pub fn int<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let b = self.take(N)?;
        let mut out = [0u8; N];
        out.copy_from_slice(b);
        Ok(out)
    }

    /// Bytes prefixed by their u32 length.
    pub fn bytes32(&mut self) -> Result<&'a [u8], String> {
        let n = u32::from_le_bytes(self.int()?) as usize;
        self.take(n)
    }

    /// Bytes prefixed by their u64 length.
    pub fn bytes64(&mut self) -> Result<&'a [u8], String> {
        let n = usize::try_from(u64::from_le_bytes(self.int()?)).unwrap_or(usize::MAX);
        self.take(n)
    }

    /// A UTF-8 string prefixed by its u32 length.
    pub fn string(&mut self) -> Result<&'a str, String> {
        std::str::from_utf8(self.bytes32()?).map_err(|e| format!("a record string: {e}"))
    }

    /// What is left.
    pub fn rest(&self) -> &'a [u8] {
        self.0
    }

    /// How many bytes were read of `body` so far.
    pub fn offset(&self, body: &[u8]) -> usize {
        body.len() - self.0.len()
    }
}

/// The messages of an MCAP file in file order, until `f` says stop, then the first error,
/// if any. Messages are resolved against the channels and schemas read before them.
fn messages(bytes: &[u8], mut f: impl FnMut(OwnedMessage) -> bool) -> Option<String> {
    use std::collections::HashMap;
    let mut schemas: HashMap<u16, String> = HashMap::new();
    let mut channels: HashMap<u16, (String, String)> = HashMap::new();
    for_each_record(bytes, false, |opcode, body| {
        let mut r = Fields(body);
        match opcode {
            op::SCHEMA => {
                let id = u16::from_le_bytes(r.int()?);
                schemas.insert(id, r.string()?.to_owned());
            }
            op::CHANNEL => {
                let id = u16::from_le_bytes(r.int()?);
                let schema_id = u16::from_le_bytes(r.int()?);
                let topic = r.string()?.to_owned();
                let schema = schemas.get(&schema_id).cloned().unwrap_or_default();
                channels.insert(id, (topic, schema));
            }
            op::MESSAGE => {
                let channel = u16::from_le_bytes(r.int()?);
                let _sequence: [u8; 4] = r.int()?;
                let _log_time: [u8; 8] = r.int()?;
                let _publish_time: [u8; 8] = r.int()?;
                let Some((topic, schema)) = channels.get(&channel) else {
                    return Err(format!("a message on unknown channel {channel}"));
                };
                let msg = OwnedMessage {
                    topic: topic.clone(),
                    schema: schema.clone(),
                    data: r.rest().to_vec(),
                };
                return Ok(f(msg));
            }
            _ => {}
        }
        Ok(true)
    })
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
