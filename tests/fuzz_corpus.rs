//! Replays the fuzz corpus (`tools/fuzz/corpus/<target>/`) and every saved crash
//! (`tools/fuzz/regressions/<target>/`) through the fuzz targets' bodies, on stable, in
//! the ordinary test run: an input that once panicked must never panic again.

#[path = "../tools/fuzz/src/lib.rs"]
mod targets;

use std::path::Path;

fn replay(target: &str, f: fn(&[u8])) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/fuzz");
    let mut n = 0;
    for dir in ["corpus", "regressions"] {
        let Ok(entries) = std::fs::read_dir(root.join(dir).join(target)) else {
            continue;
        };
        let mut files: Vec<_> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
        files.sort();
        for file in files {
            let data = std::fs::read(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
            eprintln!("{}", file.display());
            f(&data);
            n += 1;
        }
    }
    assert!(n > 0, "no corpus for {target}");
}

#[test]
fn config_corpus() {
    replay("config", targets::config);
}

#[test]
fn pose_files_corpus() {
    replay("pose_files", targets::pose_files);
}

#[test]
fn mcap_resume_corpus() {
    replay("mcap_resume", targets::mcap_resume);
}
