//! Crash safety: `kill -9` at seeded moments and resume; truncation at seeded
//! offsets. A finished stage is reused byte for byte; an unfinished one is
//! recomputed; the end state equals an uninterrupted run.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::{Synthetic, pipeline, run, sanerf_run, temp_dir};
use sanerf::channels::{OwnedMessage, STAGE_SECS_TOPIC, read_stage, read_stage_file, scan};
use sanerf::stages::Stage;

/// The stage's payloads, without the one that holds a wall-clock duration.
fn payloads(path: &Path) -> Vec<OwnedMessage> {
    let record = read_stage_file(path, Stage::Ingest, None).unwrap_or_else(|e| panic!("{e}"));
    record
        .messages
        .into_iter()
        .filter(|m| m.topic != STAGE_SECS_TOPIC)
        .collect()
}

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

#[test]
fn kill_9_at_seeded_moments_then_resume() {
    let dir = temp_dir("kill9");
    let scene = dir.join("scene");
    Synthetic::new(24, 400, 300).write_poses_json(&scene);
    let pipe = pipeline(&dir, &scene, "");

    // The uninterrupted reference.
    let reference_dir = dir.join("reference");
    let out = run(&[
        pipe.to_str().unwrap(),
        "--run-dir",
        reference_dir.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let reference = payloads(&reference_dir.join("00_ingest.mcap"));

    // Calibration: when the stage file appears and when the run ends.
    let calib = dir.join("calibration");
    let t0 = Instant::now();
    let mut child = sanerf_run()
        .args([pipe.to_str().unwrap(), "--run-dir", calib.to_str().unwrap()])
        .spawn()
        .unwrap();
    let mut file_at = None;
    while child.try_wait().unwrap().is_none() {
        if file_at.is_none() && calib.join("00_ingest.mcap").exists() {
            file_at = Some(t0.elapsed());
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    let full = t0.elapsed();
    let file_at = file_at.unwrap_or(full * 4 / 5);

    let mut rng = Rng(20_261_214);
    // Kills before the stage file exists, while it is written, and after its StageEnd.
    let (mut no_file, mut partial, mut complete) = (0, 0, 0);
    for trial in 0..30 {
        let run_dir = dir.join(format!("trial{trial:02}"));
        let file = run_dir.join("00_ingest.mcap");
        // A third of the kills anywhere; the rest while the file is being written.
        let (us, file_us) = (full.as_micros() as u64, file_at.as_micros() as u64);
        let delay = if trial % 3 == 0 {
            rng.below(us * 3 / 2 + 1_000)
        } else {
            file_us.saturating_sub(2_000) + rng.below(us.saturating_sub(file_us) + 3_000)
        };
        let delay = Duration::from_micros(delay);
        let mut child = sanerf_run()
            .args([
                pipe.to_str().unwrap(),
                "--run-dir",
                run_dir.to_str().unwrap(),
            ])
            .spawn()
            .unwrap();
        std::thread::sleep(delay);
        let _ = child.kill(); // SIGKILL
        let _ = child.wait();

        let before = std::fs::read(&file).ok();
        let was_complete = read_stage_file(&file, Stage::Ingest, None).is_ok();
        match (&before, was_complete) {
            (None, _) => no_file += 1,
            (Some(_), false) => partial += 1,
            (Some(_), true) => complete += 1,
        }
        let args = [
            pipe.to_str().unwrap(),
            "--run-dir",
            run_dir.to_str().unwrap(),
            "--resume",
        ];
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
        if was_complete {
            assert_eq!(
                std::fs::read(&file).ok(),
                before,
                "trial {trial}: a finished stage file was rewritten"
            );
        }
        assert_eq!(
            payloads(&file),
            reference,
            "trial {trial}: resumed run differs from the uninterrupted one"
        );
    }
    eprintln!(
        "kill -9 (run {full:?}, file from {file_at:?}): {no_file} before the stage file, {partial} while writing it, {complete} after its StageEnd; all resumed"
    );
    assert!(
        no_file + partial > 0 && complete > 0,
        "the kills did not spread over the stage; the test proves little"
    );
}

#[test]
fn truncation_returns_the_whole_stage_or_none() {
    let dir = temp_dir("truncate");
    let scene = dir.join("scene");
    Synthetic::new(12, 64, 48).write_poses_json(&scene);
    let pipe = pipeline(&dir, &scene, "");
    let run_dir = dir.join("run");
    let out = run(&[
        pipe.to_str().unwrap(),
        "--run-dir",
        run_dir.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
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
    // Zero-filled tail: damage, not a stage.
    let mut zeroed = bytes.clone();
    let n = zeroed.len();
    zeroed[n / 2..].fill(0);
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
    let out = run(&[
        pipe.to_str().unwrap(),
        "--run-dir",
        rd,
        "--resume",
        "--set",
        "ingest.width=16",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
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
    let first = payloads(&file);
    // --only ingest recomputes ingest, with the same payloads.
    let out = run(&[pipe.to_str().unwrap(), "--run-dir", rd, "--only", "ingest"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(payloads(&file), first);
    // --from sift_triplets restores ingest untouched, then stops at the unimplemented stage.
    let before = std::fs::read(&file).unwrap();
    let out = run(&[
        pipe.to_str().unwrap(),
        "--run-dir",
        rd,
        "--from",
        "sift_triplets",
        "--until",
        "metrics",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("not implemented"), "{stderr}");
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
