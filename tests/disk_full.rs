//! A disk that fills up mid-run: every write past a byte budget fails with ENOSPC
//! (`SANERF_FAIL_AFTER_BYTES`). The run must stop with an error that names the file,
//! every stage finished before the failure must stay readable and unchanged, no partial
//! checkpoint may appear under a final name, and `--resume` on a freed disk must end
//! where an uninterrupted run ends.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

mod common;

use std::path::{Path, PathBuf};

use common::{sanerf_run, temp_dir};
use sanerf::channels::disk::FAIL_AFTER_BYTES;
use sanerf::channels::run_log::LOG_TOPIC;
use sanerf::channels::{OwnedMessage, STAGE_SECS_TOPIC, read_stage_file};
use sanerf::stages::Stage;
use sanerf::stages::metrics::load_checkpoint;

const PREPROCESS: [Stage; 3] = [Stage::Ingest, Stage::SiftTriplets, Stage::ReferenceFrame];

fn smoke(run_dir: &Path, budget: Option<u64>, extra: &[&str]) -> std::process::Output {
    let mut c = sanerf_run();
    c.env("RAYON_NUM_THREADS", "1")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/smoke.toml"))
        .arg("--run-dir")
        .arg(run_dir)
        .args(extra);
    if let Some(b) = budget {
        c.env(FAIL_AFTER_BYTES, b.to_string());
    }
    c.output().unwrap()
}

/// A stage's messages without its timing, or None when the file is not complete.
fn payloads(run_dir: &Path, stage: Stage) -> Option<Vec<OwnedMessage>> {
    let record = read_stage_file(&run_dir.join(stage.file_name()), stage, None).ok()?;
    Some(
        record
            .messages
            .into_iter()
            .filter(|m| m.topic != STAGE_SECS_TOPIC && m.topic != LOG_TOPIC)
            .collect(),
    )
}

fn checkpoints(run_dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(run_dir.join("ckpt")) else {
        return Vec::new();
    };
    let mut v: Vec<PathBuf> = entries.map(|e| e.unwrap().path()).collect();
    v.sort();
    v
}

#[test]
fn a_full_disk_loses_no_finished_stage() {
    let dir = temp_dir("disk_full");
    let whole = dir.join("whole");
    let out = smoke(&whole, None, &[]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Where each preprocess stage's file ends in the run's stream of writes.
    let mut ends = Vec::new();
    let mut at = 0;
    for stage in PREPROCESS {
        at += std::fs::metadata(whole.join(stage.file_name()))
            .unwrap()
            .len();
        ends.push(at);
    }
    let ckpt = std::fs::metadata(whole.join("ckpt/step_000003.mcap"))
        .unwrap()
        .len();
    let budgets = [
        ends[0] / 3,
        (ends[0] + ends[1]) / 2,
        ends[1] + 2_000,
        ends[2] + ckpt / 2,
        ends[2] + ckpt + ckpt / 2,
    ];
    let last = load_checkpoint(&whole.join("ckpt/step_000006.mcap"))
        .unwrap()
        .0;
    for (i, budget) in budgets.into_iter().enumerate() {
        let run = dir.join(format!("full{i}"));
        let out = smoke(&run, Some(budget), &[]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "budget {budget}: {stderr}");
        assert!(!stderr.contains("panicked"), "budget {budget}: {stderr}");
        assert!(
            stderr.contains("No space left on device")
                && stderr.contains(&run.display().to_string()),
            "budget {budget}: the error does not say the disk is full and where: {stderr}"
        );
        for (stage, end) in PREPROCESS.into_iter().zip(&ends) {
            let got = payloads(&run, stage);
            if end + 1_000 < budget {
                assert!(
                    got.is_some(),
                    "budget {budget}: finished stage `{stage}` is not readable"
                );
            }
            if let Some(got) = got {
                assert_eq!(
                    Some(got),
                    payloads(&whole, stage),
                    "budget {budget}: stage `{stage}` differs from the uninterrupted run's"
                );
            }
        }
        for c in checkpoints(&run) {
            let name = c.file_name().unwrap().to_string_lossy().into_owned();
            assert!(
                !name.ends_with(".tmp"),
                "budget {budget}: {name} was left behind"
            );
            assert!(
                load_checkpoint(&c).is_ok(),
                "budget {budget}: {name} is under its final name but does not load"
            );
        }
        // The disk is freed: the run resumes and ends where the uninterrupted one did.
        let out = smoke(&run, None, &["--resume"]);
        assert!(
            out.status.success(),
            "budget {budget}: resume: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let end = load_checkpoint(&run.join("ckpt/step_000006.mcap"))
            .unwrap()
            .0;
        assert!(
            end == last,
            "budget {budget}: the resumed run ends elsewhere"
        );
        eprintln!("budget {budget}: {}", stderr.lines().last().unwrap_or(""));
    }
}
