//! [`McapLog`]: one MCAP file per stage, written with the StageEnd protocol.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Cursor, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use bevy_ecs::resource::Resource;

use super::proto::{Scalar, StageEnd};
use super::{Message, STAGE_END_TOPIC, STAGE_SECS_TOPIC};
use crate::stages::Stage;

/// Chunk size of the stage files: within DESIGN.md's 1-4 MiB.
const CHUNK_BYTES: u64 = 2 * 1024 * 1024;
/// MCAP header profile of every file we write.
pub const PROFILE: &str = "sanerf";

/// Errors of the MCAP writer.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    /// The MCAP library refused a record.
    #[error("writing {path}: {source}")]
    Mcap {
        /// The file being written.
        path: PathBuf,
        /// What mcap said.
        source: mcap::McapError,
    },
    /// The file system refused.
    #[error("writing {path}: {source}")]
    Io {
        /// The file being written.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// A message would not encode.
    #[error("encoding a {schema} message for {topic}: {source}")]
    Encode {
        /// Topic of the message.
        topic: String,
        /// Its schema.
        schema: &'static str,
        /// What prost said.
        source: prost::EncodeError,
    },
}

/// Where stage files go: a run folder, or memory (for tests).
#[derive(Debug, Clone)]
pub enum LogTarget {
    /// `runs/<run-id>/NN_<stage>.mcap`.
    Dir(PathBuf),
    /// Finished files are kept in [`McapLog::memory_file`].
    Memory,
}

/// What every stage file records about the run, in its `sanerf.config` metadata.
#[derive(Debug, Clone, Default)]
pub struct RunMetadata {
    /// The resolved pipeline, as TOML.
    pub config_toml: String,
    /// Hash of the whole resolved pipeline.
    pub config_hash: String,
    /// Hash of each stage's config and of every stage before it.
    pub stage_hashes: BTreeMap<Stage, String>,
}

/// The MCAP log of a run: opens one [`StageWriter`] per stage.
#[derive(Resource, Debug)]
pub struct McapLog {
    target: LogTarget,
    meta: RunMetadata,
    memory: BTreeMap<Stage, Vec<u8>>,
}

impl McapLog {
    /// A log writing into `target`.
    pub fn new(target: LogTarget, meta: RunMetadata) -> Self {
        Self {
            target,
            meta,
            memory: BTreeMap::new(),
        }
    }

    /// The config hash recorded for `stage`.
    pub fn stage_hash(&self, stage: Stage) -> &str {
        self.meta
            .stage_hashes
            .get(&stage)
            .map_or("", String::as_str)
    }

    /// The path of `stage`'s file, when writing to a folder.
    pub fn stage_path(&self, stage: Stage) -> Option<PathBuf> {
        match &self.target {
            LogTarget::Dir(dir) => Some(dir.join(stage.file_name())),
            LogTarget::Memory => None,
        }
    }

    /// A finished in-memory stage file.
    pub fn memory_file(&self, stage: Stage) -> Option<&[u8]> {
        self.memory.get(&stage).map(Vec::as_slice)
    }

    /// Opens `stage`'s file (replacing an unfinished one) and writes its header and config metadata.
    ///
    /// # Errors
    /// When the file cannot be created or the header not written.
    pub fn begin(&self, stage: Stage) -> Result<StageWriter, LogError> {
        self.begin_file(stage, &stage.file_name())
    }

    /// As [`McapLog::begin`], into the file `name` of the run folder (training segments).
    ///
    /// # Errors
    /// When the file cannot be created or the header written.
    pub fn begin_file(&self, stage: Stage, name: &str) -> Result<StageWriter, LogError> {
        let (path, sink, sync) = match &self.target {
            LogTarget::Dir(dir) => {
                let path = dir.join(name);
                let io = |source| LogError::Io {
                    path: path.clone(),
                    source,
                };
                let file = super::disk::create(&path).map_err(io)?;
                let sync = file.file().try_clone().map_err(io)?;
                (path, Sink::File(BufWriter::new(file)), Some(sync))
            }
            LogTarget::Memory => (
                PathBuf::from(name),
                Sink::Memory(Cursor::new(Vec::new())),
                None,
            ),
        };
        let options = mcap::WriteOptions::new()
            .profile(PROFILE)
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(CHUNK_BYTES));
        let writer = options.create(sink).map_err(|source| LogError::Mcap {
            path: path.clone(),
            source,
        })?;
        let mut w = StageWriter {
            writer,
            path,
            sync,
            stage,
            config_hash: self.stage_hash(stage).to_owned(),
            schemas: BTreeMap::new(),
            channels: BTreeMap::new(),
            count: 0,
            started: Instant::now(),
        };
        let meta = BTreeMap::from([
            ("stage".to_owned(), stage.name().to_owned()),
            ("config".to_owned(), self.meta.config_toml.clone()),
            ("config_hash".to_owned(), self.meta.config_hash.clone()),
            ("stage_config_hash".to_owned(), w.config_hash.clone()),
            ("version".to_owned(), env!("CARGO_PKG_VERSION").to_owned()),
        ]);
        w.metadata("sanerf.config", meta)?;
        Ok(w)
    }

    /// Ends a stage: StageEnd message, `sanerf.stage_end.<stage>` metadata, flush, fsync, footer.
    ///
    /// # Errors
    /// When any of those writes fails; the stage is then not complete.
    pub fn end(&mut self, mut w: StageWriter, checkpoint: &str, step: u64) -> Result<(), LogError> {
        let secs = w.started.elapsed().as_secs_f64();
        log::info!(
            "stage `{}` wrote {} messages in {secs:.3} s",
            w.stage,
            w.count
        );
        w.write(STAGE_SECS_TOPIC, &Scalar { step, value: secs })?;
        w.mark(checkpoint, step)?;
        let path = w.path.clone();
        let mcap_err = |source| LogError::Mcap {
            path: path.clone(),
            source,
        };
        w.writer.finish().map_err(mcap_err)?;
        let stage = w.stage;
        match w.writer.into_inner() {
            Sink::File(mut f) => {
                f.flush().map_err(|source| LogError::Io {
                    path: path.clone(),
                    source,
                })?;
                if let Some(file) = &w.sync {
                    file.sync_data().map_err(|source| LogError::Io {
                        path: path.clone(),
                        source,
                    })?;
                }
            }
            Sink::Memory(c) => {
                self.memory.insert(stage, c.into_inner());
            }
        }
        Ok(())
    }
}

/// An open stage file.
pub struct StageWriter {
    writer: mcap::Writer<Sink>,
    path: PathBuf,
    sync: Option<File>,
    stage: Stage,
    config_hash: String,
    schemas: BTreeMap<&'static str, u16>,
    channels: BTreeMap<String, u16>,
    count: u64,
    started: Instant,
}

impl std::fmt::Debug for StageWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StageWriter")
            .field("path", &self.path)
            .field("count", &self.count)
            .finish_non_exhaustive()
    }
}

impl StageWriter {
    /// Marks everything written so far as complete without closing the file: the queued log
    /// lines (`/pipeline/log`, when `sanerf-run` queues them: [`super::run_log`]), a StageEnd
    /// naming `checkpoint` at `step`, its metadata record, then flush and `sync_data`.
    /// Training marks its segment at every checkpoint.
    ///
    /// # Errors
    /// When a write fails.
    pub fn mark(&mut self, checkpoint: &str, step: u64) -> Result<(), LogError> {
        for line in super::run_log::take_for_file() {
            self.write(super::run_log::LOG_TOPIC, &line)?;
        }
        let end = StageEnd {
            stage: self.stage.name().to_owned(),
            message_count: self.count,
            checkpoint: checkpoint.to_owned(),
            config_hash: self.config_hash.clone(),
            step,
        };
        self.write(STAGE_END_TOPIC, &end)?;
        let meta = BTreeMap::from([
            ("message_count".to_owned(), end.message_count.to_string()),
            ("config_hash".to_owned(), end.config_hash.clone()),
            ("checkpoint".to_owned(), end.checkpoint.clone()),
        ]);
        // Step 0 (a Preprocess stage) is named without a step.
        let name = if step == 0 {
            format!("sanerf.stage_end.{}", self.stage.name())
        } else {
            format!("sanerf.stage_end.{}@{step}", self.stage.name())
        };
        self.metadata(&name, meta)?;
        let path = self.path.clone();
        self.writer.flush().map_err(|source| LogError::Mcap {
            path: path.clone(),
            source,
        })?;
        if let Some(file) = &self.sync {
            file.sync_data()
                .map_err(|source| LogError::Io { path, source })?;
        }
        Ok(())
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes one message on `topic`, registering its schema and channel on first use.
    ///
    /// # Errors
    /// When the message does not encode or the write fails.
    pub fn write<M: Message>(&mut self, topic: &str, msg: &M) -> Result<(), LogError> {
        let path = self.path.clone();
        let mcap_err = |source| LogError::Mcap {
            path: path.clone(),
            source,
        };
        let schema_id = match self.schemas.get(M::SCHEMA_NAME) {
            Some(&id) => id,
            None => {
                let id = self
                    .writer
                    .add_schema(M::SCHEMA_NAME, "protobuf", &M::schema_data())
                    .map_err(mcap_err)?;
                self.schemas.insert(M::SCHEMA_NAME, id);
                id
            }
        };
        let channel_id = match self.channels.get(topic) {
            Some(&id) => id,
            None => {
                let id = self
                    .writer
                    .add_channel(schema_id, topic, "protobuf", &BTreeMap::new())
                    .map_err(mcap_err)?;
                self.channels.insert(topic.to_owned(), id);
                id
            }
        };
        let mut data = Vec::with_capacity(msg.encoded_len());
        msg.encode(&mut data).map_err(|source| LogError::Encode {
            topic: topic.to_owned(),
            schema: M::SCHEMA_NAME,
            source,
        })?;
        let now = wall_clock_ns();
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: u32::try_from(self.count).unwrap_or(u32::MAX),
            log_time: now,
            publish_time: now,
        };
        self.writer
            .write_to_known_channel(&header, &data)
            .map_err(mcap_err)?;
        self.count += 1;
        Ok(())
    }

    fn metadata(&mut self, name: &str, metadata: BTreeMap<String, String>) -> Result<(), LogError> {
        let record = mcap::records::Metadata {
            name: name.to_owned(),
            metadata,
        };
        self.writer
            .write_metadata(&record)
            .map_err(|source| LogError::Mcap {
                path: self.path.clone(),
                source,
            })
    }
}

/// Wall-clock time in nanoseconds since the Unix epoch (the MCAP `log_time`).
pub fn wall_clock_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

enum Sink {
    File(BufWriter<super::disk::DiskFile>),
    Memory(Cursor<Vec<u8>>),
}

impl Write for Sink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match self {
            Self::File(f) => f.write(buf),
            Self::Memory(c) => c.write(buf),
        }
    }
    fn flush(&mut self) -> std::io::Result<()> {
        match self {
            Self::File(f) => f.flush(),
            Self::Memory(c) => c.flush(),
        }
    }
}

impl Seek for Sink {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        match self {
            Self::File(f) => f.seek(pos),
            Self::Memory(c) => c.seek(pos),
        }
    }
}
