//! sanerf-replay on a real run of the shipped scene: every camera's image and
//! pinhole, the Scalars, a readable .rrd, and a crashed (truncated) stage file.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

use std::path::{Path, PathBuf};
use std::process::Command;

fn tmp(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs the smoke pipeline (preprocessing and 6 training steps) into a fresh run folder with
/// the library.
fn smoke_run(dir: &Path) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let pipeline = sanerf::config::Pipeline::load(&root.join("pipelines/smoke.toml"), &[]).unwrap();
    let run_dir = dir.join("run");
    let opts = sanerf::runner::RunOptions {
        run_dir: Some(run_dir.clone()),
        ..Default::default()
    };
    sanerf::runner::run(&pipeline, &opts).unwrap();
    run_dir
}

#[test]
fn replays_a_run_into_an_rrd() {
    let dir = tmp("replay");
    let run_dir = smoke_run(&dir);
    let rrd = dir.join("run.rrd");
    let rec = rerun::RecordingStreamBuilder::new("sanerf-test")
        .save(&rrd)
        .unwrap();
    let summary = sanerf_replay::replay(&rec, &run_dir, true).unwrap();
    rec.flush_blocking().unwrap();
    drop(rec);
    assert_eq!(
        summary.files, 4,
        "ingest, sift_triplets, reference_frame, the training segment"
    );
    assert_eq!(summary.damaged, 0);
    // The photographs only: training's renders are not camera images.
    assert_eq!(summary.images, 20, "{summary:?}");
    assert_eq!(summary.pinholes, 20, "{summary:?}");
    // Four stage durations; the four loss terms of each of the 6 steps and the nine metrics of
    // each of the 3 evaluations (steps 0, 3, 5: all of them, not only those before the first
    // checkpoint's mark); the hops of the 20 frames.
    assert_eq!(summary.scalars, 4 + 4 * 6 + 9 * 3 + 20, "{summary:?}");
    assert_eq!(summary.keypoint_sets, 20, "{summary:?}");
    assert!(summary.match_sets > 20, "{summary:?}");
    assert!(summary.triplet_sets > 0, "{summary:?}");
    let bytes = std::fs::read(&rrd).unwrap();
    assert!(
        bytes.len() > 20 * 64 * 48 * 3 / 4,
        "the .rrd is too small to hold the images: {} bytes",
        bytes.len()
    );
}

#[test]
fn reads_a_crashed_stage_file_up_to_its_damage() {
    let dir = tmp("replay_crashed");
    let run_dir = smoke_run(&dir);
    let file = run_dir.join("00_ingest.mcap");
    let bytes = std::fs::read(&file).unwrap();
    std::fs::write(&file, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let rec = rerun::RecordingStreamBuilder::new("sanerf-test")
        .buffered()
        .unwrap();
    let summary = sanerf_replay::replay(&rec, &run_dir, false).unwrap();
    assert_eq!(summary.damaged, 1, "{summary:?}");
    assert!(summary.images < 20, "{summary:?}");
}

#[test]
fn cli_writes_an_rrd_and_explains_its_options() {
    let dir = tmp("replay_cli");
    let run_dir = smoke_run(&dir);
    let rrd = dir.join("cli.rrd");
    let exe = env!("CARGO_BIN_EXE_sanerf-replay");
    let out = Command::new(exe)
        .args([run_dir.to_str().unwrap(), "-o", rrd.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(rrd.metadata().unwrap().len() > 0);
    let help = Command::new(exe).arg("--help").output().unwrap();
    let text = String::from_utf8_lossy(&help.stdout);
    for opt in ["--output", "--connect", "--no-native"] {
        assert!(text.contains(opt), "{text}");
    }
    assert_eq!(Command::new(exe).output().unwrap().status.code(), Some(2));
}
