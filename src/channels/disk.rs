//! Every file a run writes is created by [`create`], which can be told to behave like a
//! disk that fills up: with `SANERF_FAIL_AFTER_BYTES=N` in the environment, the run's
//! writes past N bytes in all fail with ENOSPC, as a full disk's do. `tests/disk_full.rs`
//! uses it to show that a failed write loses no finished stage.

use std::fs::File;
use std::io::{Seek, SeekFrom, Write};
use std::path::Path;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicU64, Ordering};

/// The environment variable that sets the byte budget (for fault-injection tests).
pub const FAIL_AFTER_BYTES: &str = "SANERF_FAIL_AFTER_BYTES";

/// ENOSPC on Linux: "No space left on device".
const ENOSPC: i32 = 28;

/// Bytes the run may still write, when a budget is set.
fn budget() -> Option<&'static AtomicU64> {
    static BUDGET: OnceLock<Option<AtomicU64>> = OnceLock::new();
    BUDGET
        .get_or_init(|| {
            std::env::var(FAIL_AFTER_BYTES)
                .ok()
                .and_then(|v| v.parse().ok())
                .map(AtomicU64::new)
        })
        .as_ref()
}

/// A file whose writes draw on the byte budget.
#[derive(Debug)]
pub struct DiskFile(File);

impl DiskFile {
    /// The underlying file (for `sync_data`).
    pub fn file(&self) -> &File {
        &self.0
    }
}

/// Creates (or truncates) `path` for writing.
///
/// # Errors
/// As [`File::create`].
pub fn create(path: &Path) -> std::io::Result<DiskFile> {
    File::create(path).map(DiskFile)
}

impl Write for DiskFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let Some(left) = budget() else {
            return self.0.write(buf);
        };
        let n = left
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |l| {
                Some(l.saturating_sub(buf.len() as u64))
            })
            .unwrap_or(0);
        if n == 0 && !buf.is_empty() {
            return Err(std::io::Error::from_raw_os_error(ENOSPC));
        }
        let take = buf.len().min(usize::try_from(n).unwrap_or(usize::MAX));
        self.0.write_all(&buf[..take])?;
        Ok(take)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.0.flush()
    }
}

impl Seek for DiskFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.0.seek(pos)
    }
}
