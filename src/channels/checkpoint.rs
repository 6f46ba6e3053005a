//! Checkpoint files: a small MCAP file of attachments (raw little-endian f32 or
//! bincode payloads, with media type and shapes in metadata), written under a
//! temporary name, fsynced, then renamed, so that a crash never leaves a partial
//! checkpoint under its final name (DESIGN.md §2).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use super::reader::{Fields, for_each_record, op};
use super::writer::{PROFILE, wall_clock_ns};
use super::{LogError, ReadError};

/// One named payload of a checkpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    /// Name, e.g. `field/layer0/weight`.
    pub name: String,
    /// Media type, e.g. `application/x-f32le` or `application/x-bincode`.
    pub media_type: String,
    /// Shape, outermost first; empty for opaque payloads.
    pub shape: Vec<u64>,
    /// The bytes.
    pub data: Vec<u8>,
}

/// `ckpt/step_NNNNNN.mcap` relative to the run folder.
pub fn checkpoint_name(step: u64) -> String {
    format!("ckpt/step_{step:06}.mcap")
}

/// The step in a checkpoint's file name (`step_N.mcap`, as [`checkpoint_name`] writes it);
/// `None` for any other file.
pub fn checkpoint_step(path: &Path) -> Option<u64> {
    path.file_name()?
        .to_str()?
        .strip_prefix("step_")?
        .strip_suffix(".mcap")?
        .parse()
        .ok()
}

/// The checkpoints in the folder `ckpt_dir` (`step_N.mcap`, under their final names), oldest
/// step first; empty when the folder is missing. Sorted by the step's number, not its name,
/// so step 1000000 comes after step 999999.
pub fn checkpoint_files(ckpt_dir: &Path) -> Vec<(u64, PathBuf)> {
    let Ok(entries) = std::fs::read_dir(ckpt_dir) else {
        return Vec::new();
    };
    let mut files: Vec<(u64, PathBuf)> = entries
        .filter_map(|e| {
            let path = e.ok()?.path();
            Some((checkpoint_step(&path)?, path))
        })
        .collect();
    files.sort();
    files
}

/// Removes the checkpoints of `ckpt_dir` older than step `step` beyond the newest `keep`
/// at or below it (`keep` 0 keeps every one); returns the removed files. Checkpoints above
/// `step` (an earlier training's in the same folder) are left alone.
///
/// # Errors
/// When a removal fails; the files before it are removed.
pub fn prune_checkpoints(
    ckpt_dir: &Path,
    step: u64,
    keep: usize,
) -> Result<Vec<PathBuf>, LogError> {
    if keep == 0 {
        return Ok(Vec::new());
    }
    let mut older: Vec<PathBuf> = checkpoint_files(ckpt_dir)
        .into_iter()
        .filter(|(s, _)| *s <= step)
        .map(|(_, p)| p)
        .collect();
    older.truncate(older.len().saturating_sub(keep));
    for p in &older {
        std::fs::remove_file(p).map_err(|source| LogError::Io {
            path: p.clone(),
            source,
        })?;
    }
    Ok(older)
}

/// Writes `tensors` to `path` atomically: `<path>.tmp`, fsync, rename, fsync of the folder.
///
/// # Errors
/// When any write fails; `path` is then untouched.
pub fn write_checkpoint(
    path: &Path,
    tensors: &[Tensor],
    metadata: BTreeMap<String, String>,
) -> Result<(), LogError> {
    let tmp = PathBuf::from(format!("{}.tmp", path.display()));
    let written = write_then_rename(path, &tmp, tensors, metadata);
    if written.is_err() {
        // A full disk gets its space back, and no partial file is left behind.
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

fn write_then_rename(
    path: &Path,
    tmp: &Path,
    tensors: &[Tensor],
    metadata: BTreeMap<String, String>,
) -> Result<(), LogError> {
    let io = |p: &Path| {
        let p = p.to_owned();
        move |source| LogError::Io { path: p, source }
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
    }
    let file = super::disk::create(tmp).map_err(io(tmp))?;
    let sync = file.file().try_clone().map_err(io(tmp))?;
    let mcap_err = |source| LogError::Mcap {
        path: tmp.to_owned(),
        source,
    };
    let mut w = mcap::WriteOptions::new()
        .profile(PROFILE)
        .create(BufWriter::new(file))
        .map_err(mcap_err)?;
    w.write_metadata(&mcap::records::Metadata {
        name: "sanerf.checkpoint".into(),
        metadata,
    })
    .map_err(mcap_err)?;
    let now = wall_clock_ns();
    for t in tensors {
        let shape: Vec<String> = t.shape.iter().map(u64::to_string).collect();
        let attachment = mcap::Attachment {
            log_time: now,
            create_time: now,
            name: t.name.clone(),
            media_type: format!("{}; shape={}", t.media_type, shape.join("x")),
            data: std::borrow::Cow::Borrowed(&t.data),
        };
        w.attach(&attachment).map_err(mcap_err)?;
    }
    w.finish().map_err(mcap_err)?;
    drop(w);
    sync.sync_all().map_err(io(tmp))?;
    std::fs::rename(tmp, path).map_err(io(path))?;
    if let Some(dir) = path.parent()
        && let Ok(d) = File::open(dir)
    {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Reads a checkpoint written by [`write_checkpoint`].
///
/// # Errors
/// When the file is missing or not a complete checkpoint.
pub fn read_checkpoint(path: &Path) -> Result<Vec<Tensor>, ReadError> {
    let bytes = std::fs::read(path).map_err(|source| ReadError::Io {
        path: path.to_owned(),
        source,
    })?;
    let bad = |why: String| ReadError::Incomplete {
        path: path.to_owned(),
        stage: "checkpoint",
        why,
    };
    let mut tensors = Vec::new();
    let damage = for_each_record(&bytes, true, |opcode, body| {
        if opcode != op::ATTACHMENT {
            return Ok(true);
        }
        // log_time, create_time, name, media_type, data (u64 length), crc of the rest.
        let mut r = Fields(body);
        let _times: [u8; 16] = r.int()?;
        let name = r.string()?.to_owned();
        let typed = r.string()?.to_owned();
        let data = r.bytes64()?.to_vec();
        let covered = r.offset(body);
        let crc = u32::from_le_bytes(r.int()?);
        if crc != 0 && crc != crc32fast::hash(&body[..covered]) {
            return Err(format!("attachment {name}: bad CRC"));
        }
        let (media_type, shape) = typed.split_once("; shape=").unwrap_or((&typed, ""));
        let shape = shape
            .split('x')
            .filter(|s| !s.is_empty())
            .map(str::parse)
            .collect::<Result<_, _>>()
            .map_err(|_| format!("bad shape in {typed}"))?;
        tensors.push(Tensor {
            name,
            media_type: media_type.to_owned(),
            shape,
            data,
        });
        Ok(true)
    });
    match damage {
        Some(why) => Err(bad(why)),
        None => Ok(tensors),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_no_partial_file() -> Result<(), Box<dyn std::error::Error>> {
        let dir = std::env::temp_dir().join(format!("sanerf-ckpt-{}", std::process::id()));
        let path = dir.join(checkpoint_name(12));
        let weights: Vec<u8> = [1.0f32, -2.0, 3.5]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let tensors = vec![
            Tensor {
                name: "w".into(),
                media_type: "application/x-f32le".into(),
                shape: vec![3],
                data: weights,
            },
            Tensor {
                name: "rng".into(),
                media_type: "application/x-bincode".into(),
                shape: vec![],
                data: vec![7; 9],
            },
        ];
        write_checkpoint(
            &path,
            &tensors,
            BTreeMap::from([("step".into(), "12".into())]),
        )?;
        assert_eq!(read_checkpoint(&path)?, tensors);
        assert!(!PathBuf::from(format!("{}.tmp", path.display())).exists());
        // A truncated checkpoint is refused, not half-read.
        let bytes = std::fs::read(&path)?;
        std::fs::write(&path, &bytes[..bytes.len() / 2])?;
        assert!(read_checkpoint(&path).is_err());
        std::fs::remove_dir_all(&dir)?;
        Ok(())
    }

    #[test]
    fn pruning_keeps_the_newest_by_step_number() -> Result<(), Box<dyn std::error::Error>> {
        let dir = std::env::temp_dir().join(format!("sanerf-prune-{}", std::process::id()));
        let ckpt = dir.join("ckpt");
        std::fs::create_dir_all(&ckpt)?;
        for step in [3, 999_999, 1_000_000, 6, 9, 12] {
            std::fs::write(dir.join(checkpoint_name(step)), b"x")?;
        }
        // Neither a file being written nor another file is a checkpoint.
        std::fs::write(ckpt.join("step_000015.mcap.tmp"), b"x")?;
        std::fs::write(ckpt.join("notes.mcap"), b"x")?;
        let steps = |d: &Path| -> Vec<u64> { checkpoint_files(d).iter().map(|c| c.0).collect() };
        assert_eq!(steps(&ckpt), [3, 6, 9, 12, 999_999, 1_000_000]);
        assert!(prune_checkpoints(&ckpt, 12, 0)?.is_empty());
        // The newest two at or below step 12 stay, and so do the later ones.
        let removed = prune_checkpoints(&ckpt, 12, 2)?;
        assert_eq!(removed.len(), 2, "{removed:?}");
        assert_eq!(steps(&ckpt), [9, 12, 999_999, 1_000_000]);
        assert!(ckpt.join("step_000015.mcap.tmp").exists() && ckpt.join("notes.mcap").exists());
        prune_checkpoints(&ckpt, 1_000_000, 1)?;
        assert_eq!(steps(&ckpt), [1_000_000]);
        assert!(checkpoint_files(&dir.join("missing")).is_empty());
        std::fs::remove_dir_all(&dir)?;
        Ok(())
    }
}
