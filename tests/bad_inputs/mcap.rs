//! Damaged run folders read by `sanerf-export` (through `load_run`): truncated,
//! zero-filled and swapped stage files, a stage file of another config, no checkpoint,
//! a damaged resolved config. Each error names the file.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

use std::path::{Path, PathBuf};

use super::common::smoke;
use super::{Case, Fixture};

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let p = entry.unwrap().path();
        let dest = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_dir(&p, &dest);
        } else if p.file_name().is_some_and(|n| n != "run.lock") {
            std::fs::copy(&p, &dest).unwrap();
        }
    }
}

#[test]
fn damaged_run_folders_fail_cleanly() {
    let fx = Fixture::new("bad_mcap");
    let good = fx.dir.join("good_run");
    smoke(&good, &["--set", "run.steps=3"]);
    // The same scene at another resolution: every stage file has another hash.
    let other = fx.dir.join("other_run");
    smoke(
        &other,
        &["--set", "ingest.width=60", "--set", "ingest.height=45"],
    );
    // The good run exports (so each failure below is the damage's).
    let ok_out = fx.dir.join("ok.tum");
    let export = |run: &Path, out: &Path| -> Vec<String> {
        vec![
            run.display().to_string(),
            "--format".into(),
            "tum".into(),
            "-o".into(),
            out.display().to_string(),
        ]
    };
    let e = export(&good, &ok_out);
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_sanerf-export"))
        .args(&e)
        .status()
        .unwrap();
    assert!(status.success() && ok_out.exists());

    let n = std::cell::Cell::new(0);
    // A copy of the good run inside the snapshot, damaged by `f`.
    let damaged = |f: &dyn Fn(&Path)| -> PathBuf {
        n.set(n.get() + 1);
        let d = fx.runs.join(format!("damaged{}", n.get()));
        copy_dir(&good, &d);
        f(&d);
        d
    };
    let ingest = "00_ingest.mcap";
    let sift = "01_sift_triplets.mcap";
    let reference = "02_reference_frame.mcap";
    let runs: Vec<(&'static str, &str, PathBuf)> = vec![
        (
            "truncated stage file",
            ingest,
            damaged(&|d| {
                let b = std::fs::read(d.join(ingest)).unwrap();
                std::fs::write(d.join(ingest), &b[..b.len() / 2]).unwrap();
            }),
        ),
        (
            "zero-filled stage file",
            sift,
            damaged(&|d| {
                let len = std::fs::metadata(d.join(sift)).unwrap().len() as usize;
                std::fs::write(d.join(sift), vec![0u8; len]).unwrap();
            }),
        ),
        (
            "another stage's file in its place",
            reference,
            damaged(&|d| {
                std::fs::copy(d.join(sift), d.join(reference)).unwrap();
            }),
        ),
        (
            "a text file in its place",
            reference,
            damaged(&|d| std::fs::write(d.join(reference), b"hello\n").unwrap()),
        ),
        (
            "a stage file of another config",
            ingest,
            damaged(&|d| {
                std::fs::copy(other.join(ingest), d.join(ingest)).unwrap();
            }),
        ),
        (
            "a missing stage file",
            sift,
            damaged(&|d| std::fs::remove_file(d.join(sift)).unwrap()),
        ),
        (
            "no checkpoint",
            "ckpt",
            damaged(&|d| std::fs::remove_dir_all(d.join("ckpt")).unwrap()),
        ),
        (
            "only checkpoints of another config",
            "ckpt",
            damaged(&|d| {
                std::fs::remove_dir_all(d.join("ckpt")).unwrap();
                copy_dir(&other.join("ckpt"), &d.join("ckpt"));
            }),
        ),
        (
            "a damaged resolved config",
            "pipeline.resolved.toml",
            damaged(&|d| {
                std::fs::write(d.join("pipeline.resolved.toml"), b"[run\nsteps = ").unwrap();
            }),
        ),
        (
            "not a run folder",
            "is not a run folder",
            damaged(&|d| std::fs::remove_file(d.join("pipeline.resolved.toml")).unwrap()),
        ),
    ];
    let out = fx.new_run().join("poses.tum");
    let mut cases = Vec::new();
    for (name, names, run) in runs {
        let a = export(&run, &out);
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        cases.push(Case::export(name, names, &a));
    }
    fx.check(cases);
}
