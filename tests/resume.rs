//! Crash safety: `kill -9` at seeded moments and resume; truncation at seeded
//! offsets. A finished stage is reused byte for byte; an unfinished one is
//! recomputed; the end state equals an uninterrupted run.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::{Synthetic, pipeline, run, run_ok, sanerf_run, temp_dir};
use sanerf::channels::run_log::LOG_TOPIC;
use sanerf::channels::{OwnedMessage, STAGE_SECS_TOPIC, read_stage, read_stage_file, scan};
use sanerf::stages::Stage;

/// A tiny deterministic PRNG (SplitMix64), so the kill moments are seeded.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
}

/// The stage files that a run to `reference_frame` writes.
const PREPROCESS: [Stage; 3] = [Stage::Ingest, Stage::SiftTriplets, Stage::ReferenceFrame];

/// Every stage's payloads, without the wall-clock durations.
fn stage_payloads(run_dir: &Path, stage: Stage) -> Vec<OwnedMessage> {
    let record = read_stage_file(&run_dir.join(stage.file_name()), stage, None)
        .unwrap_or_else(|e| panic!("{e}"));
    record
        .messages
        .into_iter()
        .filter(|m| m.topic != STAGE_SECS_TOPIC && m.topic != LOG_TOPIC)
        .collect()
}

#[test]
fn kill_9_at_seeded_moments_then_resume() {
    let dir = temp_dir("kill9");
    // Ten real photographs of the shipped scene, as a plain image folder.
    let scene = dir.join("scene");
    std::fs::create_dir_all(&scene).unwrap();
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/fern_small/images");
    for i in 0..10 {
        let name = format!("image{i:03}.jpg");
        std::fs::copy(shipped.join(&name), scene.join(&name)).unwrap();
    }
    let pipe = dir.join("pipeline.toml");
    std::fs::write(
        &pipe,
        format!(
            "[run]\nuntil = \"reference_frame\"\n\n[ingest]\npath = {:?}\nfx = 204.0\n",
            scene.display().to_string()
        ),
    )
    .unwrap();
    let pipe = pipe.to_str().unwrap();

    // The uninterrupted reference, timed.
    let reference_dir = dir.join("reference");
    let t0 = Instant::now();
    let out = run(&[pipe, "--run-dir", reference_dir.to_str().unwrap()]);
    let full = t0.elapsed();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let reference: Vec<_> = PREPROCESS
        .iter()
        .map(|&s| stage_payloads(&reference_dir, s))
        .collect();

    let mut rng = Rng(20_261_214);
    // Per stage: kills before its file existed, while it was written, after its StageEnd.
    let mut seen = [[0u32; 3]; 3];
    for trial in 0..30 {
        let run_dir = dir.join(format!("trial{trial:02}"));
        // A third of the kills early, where ingest runs; the rest anywhere.
        let span = if trial % 3 == 0 {
            full / 8
        } else {
            full * 6 / 5
        };
        let delay = Duration::from_micros(rng.below(span.as_micros() as u64));
        let mut child = sanerf_run()
            .args([pipe, "--run-dir", run_dir.to_str().unwrap()])
            .spawn()
            .unwrap();
        std::thread::sleep(delay);
        let _ = child.kill(); // SIGKILL
        let _ = child.wait();

        let mut finished = Vec::new();
        for (k, &stage) in PREPROCESS.iter().enumerate() {
            let file = run_dir.join(stage.file_name());
            let bytes = std::fs::read(&file).ok();
            let complete = read_stage_file(&file, stage, None).is_ok();
            seen[k][match (&bytes, complete) {
                (None, _) => 0,
                (Some(_), false) => 1,
                (Some(_), true) => 2,
            }] += 1;
            if complete {
                finished.push((file, bytes));
            }
        }
        let args = [pipe, "--run-dir", run_dir.to_str().unwrap(), "--resume"];
        let out = if run_dir.exists() {
            run(&args)
        } else {
            run(&args[..3])
        };
        assert!(
            out.status.success(),
            "trial {trial}: resume failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        for (file, before) in finished {
            assert_eq!(
                std::fs::read(&file).ok(),
                before,
                "trial {trial}: finished {} was rewritten",
                file.display()
            );
        }
        for (k, &stage) in PREPROCESS.iter().enumerate() {
            assert_eq!(
                stage_payloads(&run_dir, stage),
                reference[k],
                "trial {trial}: {stage} differs from the uninterrupted run"
            );
        }
    }
    for (k, stage) in PREPROCESS.iter().enumerate() {
        let [none, partial, done] = seen[k];
        eprintln!(
            "kill -9 ({full:?} run): {stage}: {none} before its file, {partial} while writing it, {done} after its StageEnd"
        );
    }
    // Some kill must have interrupted a stage, and some must have found a finished one to reuse.
    assert!(
        seen.iter().any(|s| s[0] + s[1] > 0) && seen[0][2] > 0,
        "the kills did not spread over the stages: {seen:?}"
    );
}

#[test]
fn truncation_returns_the_whole_stage_or_none() {
    let dir = temp_dir("truncate");
    let scene = dir.join("scene");
    Synthetic::new(12, 64, 48).write_poses_json(&scene);
    let pipe = pipeline(&dir, &scene, "");
    let run_dir = dir.join("run");
    run_ok(&[
        pipe.to_str().unwrap(),
        "--run-dir",
        run_dir.to_str().unwrap(),
    ]);
    let bytes = std::fs::read(run_dir.join("00_ingest.mcap")).unwrap();
    let whole = read_stage(&bytes, Path::new("whole"), Stage::Ingest, None).unwrap();

    let mut rng = Rng(7);
    let (mut whole_count, mut none_count) = (0, 0);
    for _ in 0..240 {
        let cut = rng.below(bytes.len() as u64) as usize;
        match read_stage(&bytes[..cut], Path::new("cut"), Stage::Ingest, None) {
            Ok(record) => {
                assert_eq!(
                    record,
                    whole,
                    "cut at {cut} of {}: a partial stage",
                    bytes.len()
                );
                whole_count += 1;
            }
            Err(_) => {
                // What is readable is a prefix of the stage, never more.
                let s = scan(&bytes[..cut]);
                assert!(s.messages.len() <= whole.messages.len());
                assert_eq!(
                    s.messages[..],
                    whole.messages[..s.messages.len()],
                    "cut at {cut}: garbage read"
                );
                none_count += 1;
            }
        }
    }
    // Zeros over part of the data section: damage, not a stage.
    let mut zeroed = bytes.clone();
    let n = zeroed.len();
    zeroed[n / 8..n / 4].fill(0);
    assert!(read_stage(&zeroed, Path::new("zero"), Stage::Ingest, None).is_err());
    eprintln!("truncation: {whole_count} cuts kept the whole stage, {none_count} gave none");
    assert!(none_count > 0);
}

#[test]
fn changed_config_recomputes_the_stage() {
    let dir = temp_dir("config_change");
    let scene = dir.join("scene");
    Synthetic::new(4, 32, 24).write_poses_json(&scene);
    let pipe = pipeline(&dir, &scene, "");
    let run_dir = dir.join("run");
    let rd = run_dir.to_str().unwrap();
    assert!(
        run(&[pipe.to_str().unwrap(), "--run-dir", rd])
            .status
            .success()
    );
    run_ok(&[
        pipe.to_str().unwrap(),
        "--run-dir",
        rd,
        "--resume",
        "--set",
        "ingest.width=16",
    ]);
    let record = read_stage_file(&run_dir.join("00_ingest.mcap"), Stage::Ingest, None).unwrap();
    let raw = record.on("/ingest/cam00/image").next().unwrap();
    let img: foxglove::messages::RawImage = prost::Message::decode(raw.data.as_slice()).unwrap();
    assert_eq!(
        img.width, 16,
        "the stage was not recomputed with the new config"
    );
}

#[test]
fn only_and_from_reuse_earlier_stages() {
    let dir = temp_dir("only_from");
    let scene = dir.join("scene");
    Synthetic::new(4, 32, 24).write_poses_json(&scene);
    let pipe = pipeline(&dir, &scene, "");
    let run_dir = dir.join("run");
    let rd = run_dir.to_str().unwrap();
    let file = run_dir.join("00_ingest.mcap");
    // --only before any run: nothing to reuse, and ingest has no earlier stage, so it runs.
    assert!(
        run(&[pipe.to_str().unwrap(), "--run-dir", rd])
            .status
            .success()
    );
    let first = stage_payloads(&run_dir, Stage::Ingest);
    // --only ingest recomputes ingest, with the same payloads.
    run_ok(&[pipe.to_str().unwrap(), "--run-dir", rd, "--only", "ingest"]);
    assert_eq!(stage_payloads(&run_dir, Stage::Ingest), first);
    // --from sift_triplets restores ingest untouched and computes sift_triplets.
    let before = std::fs::read(&file).unwrap();
    let out = run(&[
        pipe.to_str().unwrap(),
        "--run-dir",
        rd,
        "--from",
        "sift_triplets",
        "--until",
        "sift_triplets",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    assert!(run_dir.join(Stage::SiftTriplets.file_name()).exists());
    assert_eq!(
        std::fs::read(&file).unwrap(),
        before,
        "a restored stage file was rewritten"
    );
    // --from a stage whose predecessors are missing is a clear error.
    let empty = dir.join("empty_run");
    std::fs::create_dir_all(&empty).unwrap();
    let out = run(&[
        pipe.to_str().unwrap(),
        "--run-dir",
        empty.to_str().unwrap(),
        "--from",
        "sift_triplets",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("cannot restore stage `ingest`"), "{stderr}");
}
