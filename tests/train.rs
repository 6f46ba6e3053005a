//! Joint training end to end (issue #5): the smoke pipeline trains and logs every training
//! channel; a run resumed mid-training ends bit-identical to an uninterrupted one; the
//! result does not depend on the thread count; a divergence stops cleanly and keeps the last
//! good checkpoint; cutting the pose gradient freezes the pose net.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

mod common;

use std::path::{Path, PathBuf};
use std::process::Output;

use common::{sanerf_run, temp_dir, tool};
use sanerf::channels::messages::read_point_cloud;
use sanerf::channels::{checkpoint_files, checkpoint_step, read_stage_file};
use sanerf::stages::Stage;
use sanerf::stages::metrics::load_checkpoint;
use sanerf::train::state::TrainState;

fn smoke() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/smoke.toml")
}

/// `sanerf-run` on the smoke pipeline into `run_dir`, with `threads` rayon threads.
fn smoke_command(threads: usize, run_dir: &Path, extra: &[&str]) -> std::process::Command {
    let mut c = sanerf_run();
    c.env("RAYON_NUM_THREADS", threads.to_string())
        .arg(smoke())
        .arg("--run-dir")
        .arg(run_dir)
        .args(extra);
    c
}

fn run_threads(threads: usize, run_dir: &Path, extra: &[&str]) -> Output {
    smoke_command(threads, run_dir, extra).output().unwrap()
}

fn ok(out: Output) -> Output {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn state(run_dir: &Path, step: u64) -> TrainState {
    let path = run_dir.join(format!("ckpt/step_{step:06}.mcap"));
    load_checkpoint(&path).unwrap().0
}

#[test]
fn smoke_training_logs_every_training_channel_and_checkpoints() {
    let dir = temp_dir("train_smoke");
    let rd = dir.join("run");
    ok(run_threads(2, &rd, &[]));
    let seg = rd.join("03_train.seg000.mcap");
    let record = read_stage_file(&seg, Stage::Loss, None).unwrap();
    let count = |topic: &str| record.on(topic).count();
    for topic in ["/loss/total", "/loss/pr", "/loss/l3d", "/loss/lr"] {
        assert_eq!(count(topic), 6, "{topic}");
    }
    assert_eq!(count("/loss/distortion"), 0, "logged with no weight");
    // Evaluations at steps 0, 3 and the last (5).
    for topic in [
        "/metrics/poses",
        "/metrics/train_psnr",
        "/metrics/test_psnr",
        "/metrics/ate",
        "/metrics/aligned_tf",
    ] {
        assert_eq!(count(topic), 3, "{topic}");
    }
    assert_eq!(count("/pose_net/tf"), 1);
    assert_eq!(count("/ray_batch/stats"), 1);
    let trajectory = foxglove::messages::PosesInFrame::decode(
        record
            .on("/pose_net/trajectory")
            .next()
            .unwrap()
            .data
            .as_slice(),
    )
    .unwrap();
    assert_eq!(trajectory.poses.len(), 20, "every camera, in camera order");
    // The step's keypoint rays' expected points (8 correspondences, 3 rays each).
    let clouds: Vec<_> = record.on("/render/keypoints3d").collect();
    assert_eq!(clouds.len(), 1);
    let cloud = foxglove::messages::PointCloud::decode(clouds[0].data.as_slice()).unwrap();
    let points = read_point_cloud(&cloud);
    assert!(!points.is_empty() && points.len() <= 24, "{}", points.len());
    assert!(
        points.iter().all(|(p, _)| p.is_finite() && p.z > 0.0),
        "world points in front of the reference camera: {points:?}"
    );
    // The step's three views rendered at steps 0 and 5 (64x48: narrower than image_width).
    let renders: Vec<_> = record
        .messages
        .iter()
        .filter(|m| m.topic.starts_with("/render/cam") && m.topic.ends_with("/rgb"))
        .collect();
    assert_eq!(renders.len(), 6);
    for m in renders {
        let img = foxglove::messages::RawImage::decode(m.data.as_slice()).unwrap();
        assert_eq!(
            (img.width, img.height, img.data.len()),
            (64, 48, 64 * 48 * 3)
        );
    }
    let poses = foxglove::messages::PosesInFrame::decode(
        record.on("/metrics/poses").last().unwrap().data.as_slice(),
    )
    .unwrap();
    assert_eq!(
        poses.poses.len(),
        20,
        "one pose per camera, in camera order"
    );
    // The run's log lines are kept with it: the evaluation lines that the progress bar shows.
    let lines: Vec<String> = record
        .on("/pipeline/log")
        .map(|m| {
            foxglove::messages::Log::decode(m.data.as_slice())
                .unwrap()
                .message
        })
        .collect();
    for step in [0, 3, 5] {
        let head = format!("step {step}: loss ");
        assert!(
            lines
                .iter()
                .any(|l| l.starts_with(&head) && l.contains(" dB test")),
            "no `{head}` line in /pipeline/log: {lines:?}"
        );
    }
    let s = state(&rd, 6);
    assert_eq!(s.step, 6);
    assert!(rd.join("ckpt/step_000003.mcap").exists());
}

use prost::Message as _;

/// With `loss.distortion` weighted, every step logs a positive distortion loss, and the total
/// counts it: the same step's total is larger than with no weight.
#[test]
fn a_weighted_distortion_loss_is_logged_and_counted() {
    let dir = temp_dir("train_distortion");
    let values = |rd: &Path, topic: &str| -> Vec<f64> {
        let seg = rd.join("03_train.seg000.mcap");
        read_stage_file(&seg, Stage::Loss, None)
            .unwrap()
            .on(topic)
            .map(|m| {
                sanerf::channels::proto::Scalar::decode(m.data.as_slice())
                    .unwrap()
                    .value
            })
            .collect()
    };
    let (with, without) = (dir.join("with"), dir.join("without"));
    let steps = ["--set", "run.steps=3"];
    ok(run_threads(
        1,
        &with,
        &[&steps[..], &["--set", "loss.distortion=0.5"]].concat(),
    ));
    ok(run_threads(1, &without, &steps));
    let d = values(&with, "/loss/distortion");
    assert!(d.len() == 3 && d.iter().all(|v| *v > 0.0), "{d:?}");
    let (a, b) = (
        values(&with, "/loss/total"),
        values(&without, "/loss/total"),
    );
    // Step 0's batch and field are the same in both runs; its total differs by the term.
    assert!(
        (a[0] - b[0] - 0.5 * d[0]).abs() < 1e-5 * a[0].abs(),
        "total {} against {} + 0.5 * {}",
        a[0],
        b[0],
        d[0]
    );
}

#[test]
fn resumed_training_equals_an_uninterrupted_run_and_threads_do_not_matter() {
    resume_equal("train_resume", &[]);
}

/// The same with a proposal field (`render.proposal`): the checkpoint holds it beside the
/// field, with its Adam state, and it moves.
#[test]
fn with_a_proposal_field_resumed_training_equals_an_uninterrupted_run() {
    let on = ["--set", "render.proposal=true"];
    let whole = resume_equal("train_resume_proposal", &on);
    let (start, end) = (state(&whole, 3), state(&whole, 6));
    let proposal = start.coarse.grid.as_ref().map(|g| g.config.levels);
    assert_eq!(proposal, Some(5), "the proposal field's encoding");
    assert!(end.fine.is_some(), "the field beside the proposal field");
    assert!(
        start.coarse != end.coarse,
        "the proposal field did not move"
    );
}

/// The same with the pose net's gradients averaged over blocks of two steps
/// (`pose_net.accumulate`): the split at step 3 falls inside the block of steps 2 and 3, so
/// its checkpoint keeps step 2's gradients for the resumed run to add step 3's to.
#[test]
fn with_accumulated_pose_gradients_resumed_training_equals_an_uninterrupted_run() {
    let whole = resume_equal(
        "train_resume_accumulate",
        &["--set", "pose_net.accumulate=2"],
    );
    assert_eq!(
        state(&whole, 3).pose_grad_sum.1,
        1,
        "step 2's gradients, kept"
    );
    assert_eq!(
        state(&whole, 6).pose_grad_sum.1,
        0,
        "steps 4 and 5 closed their block"
    );
    let each = temp_dir("train_accumulate_each");
    ok(run_threads(1, &each, &[]));
    assert!(
        state(&each, 6).pose_net != state(&whole, 6).pose_net,
        "averaging over blocks of two left the pose net as one step a step leaves it"
    );
}

/// Runs the smoke pipeline whole, split at step 3 and resumed, and on two threads, with
/// `extra` arguments; the three end equal. The whole run's folder.
fn resume_equal(name: &str, extra: &[&str]) -> PathBuf {
    let dir = temp_dir(name);
    let with = |more: &[&'static str]| -> Vec<&str> {
        extra.iter().copied().chain(more.iter().copied()).collect()
    };
    let whole = dir.join("whole");
    ok(run_threads(1, &whole, extra));
    let split = dir.join("split");
    ok(run_threads(1, &split, &with(&["--set", "run.steps=3"])));
    assert_eq!(state(&split, 3).step, 3);
    ok(run_threads(1, &split, &with(&["--resume"])));
    assert!(
        split.join("03_train.seg001.mcap").exists(),
        "the resume writes a new segment"
    );
    assert!(
        state(&whole, 6) == state(&split, 6),
        "a resumed run differs from an uninterrupted one"
    );
    let two = dir.join("two_threads");
    ok(run_threads(2, &two, extra));
    assert!(
        state(&whole, 6) == state(&two, 6),
        "1 and 2 threads give different parameters"
    );
    whole
}

/// The same with an epipolar polish at step 3, the step the split run resumes at, for
/// per-frame poses and for the pose net (which the polish then fits to its poses): the polish
/// runs once, in either run, and its hold counts on across the resume.
#[test]
fn a_resume_at_an_epipolar_polish_equals_an_uninterrupted_run() {
    for kind in ["per_frame", "cnn"] {
        resume_at_polish(kind);
    }
}

fn resume_at_polish(kind: &str) {
    let dir = temp_dir(&format!("train_resume_polish_{kind}"));
    let kind = format!("pose_net.kind=\"{kind}\"");
    let polish = [
        "--set",
        &kind,
        "--set",
        "pose_net.epipolar_every=3",
        "--set",
        "pose_net.epipolar_hold=2",
        "--set",
        "pose_net.epipolar_fit_passes=2",
    ];
    let whole = dir.join("whole");
    // The polish reports itself at the info level.
    let run = |rd: &Path, extra: &[&str]| {
        ok(smoke_command(1, rd, extra)
            .env("RUST_LOG", "info")
            .output()
            .unwrap())
    };
    let out = run(&whole, &polish);
    let log = String::from_utf8_lossy(&out.stderr);
    assert_eq!(log.matches("epipolar polish of").count(), 1, "{log}");
    let split = dir.join("split");
    let mut first = polish.to_vec();
    first.extend(["--set", "run.steps=3"]);
    run(&split, &first);
    let mut resume = polish.to_vec();
    resume.push("--resume");
    let out = run(&split, &resume);
    let log = String::from_utf8_lossy(&out.stderr);
    assert_eq!(log.matches("epipolar polish of").count(), 1, "{log}");
    let (a, b) = (state(&whole, 6), state(&split, 6));
    assert!(
        a == b,
        "{kind}: a run resumed at the polish differs from an uninterrupted one"
    );
    let before = state(&whole, 3);
    assert!(
        before.frame_poses != a.frame_poses || before.pose_net != a.pose_net,
        "{kind}: the polish and the steps after its hold left the poses where they were"
    );
}

#[test]
fn a_divergence_stops_cleanly_and_a_lower_rate_resumes() {
    let dir = temp_dir("train_nan");
    let rd = dir.join("run");
    ok(run_threads(2, &rd, &["--set", "run.steps=3"]));
    let good = std::fs::read(rd.join("ckpt/step_000003.mcap")).unwrap();
    // An absurd field learning rate makes the parameters overflow at once.
    let out = run_threads(2, &rd, &["--resume", "--set", "loss.lr=1e30"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("not resumed"),
        "a changed learning rate must not block the resume: {stderr}"
    );
    assert!(
        stderr.contains("training diverged at step 3")
            || stderr.contains("training diverged at step 4"),
        "it diverges right after the resumed step 3: {stderr}"
    );
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("training diverged at step") && stderr.contains("not finite"),
        "{stderr}"
    );
    assert!(
        stderr.contains("--resume --set loss.lr="),
        "the message says how to go on: {stderr}"
    );
    assert_eq!(
        std::fs::read(rd.join("ckpt/step_000003.mcap")).unwrap(),
        good,
        "the last good checkpoint changed"
    );
    assert!(!rd.join("ckpt/step_000006.mcap").exists());
    let s = state(&rd, 3);
    assert!(
        s.coarse
            .layers
            .iter()
            .all(|l| l.weight.iter().all(|v| v.is_finite()))
    );
    // A lower rate goes on from the good checkpoint.
    let out = ok(run_threads(2, &rd, &["--resume", "--set", "loss.lr=1e-3"]));
    assert!(!String::from_utf8_lossy(&out.stderr).contains("not resumed"));
    let resumed = state(&rd, 6);
    assert_eq!(resumed.step, 6);
    assert!(
        (resumed.coarse_adam[0].config.lr - 1e-3).abs() < 1e-9,
        "the new rate is in force"
    );
}

/// A NaN injected into step 4's field gradient (`SANERF_INJECT_NAN_AT_STEP`) stops the run
/// with a clear error before any parameter moves; the step-3 checkpoint is kept as it
/// was, and the resumed run ends exactly where an uninterrupted one does (1 thread).
#[test]
fn an_injected_nan_stops_the_step_and_the_run_resumes_equal() {
    let dir = temp_dir("train_inject_nan");
    let whole = dir.join("whole");
    ok(run_threads(1, &whole, &[]));
    let rd = dir.join("run");
    let out = smoke_command(1, &rd, &[])
        .env(sanerf::stages::loss::INJECT_NAN_AT_STEP, "4")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(
        stderr.contains("training diverged at step 4") && stderr.contains("field gradient"),
        "{stderr}"
    );
    let kept = rd.join("ckpt/step_000003.mcap");
    let bytes = std::fs::read(&kept).unwrap();
    assert!(
        state(&rd, 3) == state(&whole, 3),
        "the last good checkpoint differs"
    );
    assert!(
        !rd.join("ckpt/step_000006.mcap").exists(),
        "a checkpoint was written after the NaN"
    );
    ok(run_threads(1, &rd, &["--resume"]));
    assert_eq!(
        std::fs::read(&kept).unwrap(),
        bytes,
        "the resume rewrote the kept checkpoint"
    );
    assert!(
        state(&rd, 6) == state(&whole, 6),
        "the resumed run ends elsewhere"
    );
}

#[test]
fn cutting_the_pose_gradient_freezes_the_pose_net() {
    let dir = temp_dir("train_frozen");
    let rd = dir.join("run");
    ok(run_threads(
        2,
        &rd,
        &["--set", "run.steps=3", "--set", "loss.freeze_poses=true"],
    ));
    let frozen = state(&rd, 3);
    let moving = dir.join("moving");
    ok(run_threads(2, &moving, &["--set", "run.steps=3"]));
    let moved = state(&moving, 3);
    // Same start (same seed); only the run without the cut moves the pose net.
    assert!(frozen.pose_net != moved.pose_net);
    assert_eq!(
        frozen.pose_adam[0].m.iter().filter(|v| **v != 0.0).count(),
        0,
        "the cut pose net received gradient"
    );
    assert!(
        frozen.coarse != moved.coarse || frozen.coarse.layers.len() == moved.coarse.layers.len()
    );
}

/// Every finished file of a run folder with its bytes: the complete preprocess stage
/// files and the checkpoints.
fn finished_files(rd: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    for stage in [Stage::Ingest, Stage::SiftTriplets, Stage::ReferenceFrame] {
        let p = rd.join(stage.file_name());
        if read_stage_file(&p, stage, None).is_ok() {
            out.push((p.clone(), std::fs::read(&p).unwrap()));
        }
    }
    for p in checkpoint_paths(rd) {
        // A running run may remove an older checkpoint meanwhile.
        let Ok(bytes) = std::fs::read(&p) else {
            continue;
        };
        assert!(
            load_checkpoint(&p).is_ok() || !p.exists(),
            "{} is under its final name but does not load",
            p.display()
        );
        out.push((p, bytes));
    }
    out.sort();
    out
}

/// The checkpoints of `rd` under their final names (`ckpt/step_N.mcap`).
fn checkpoint_paths(rd: &Path) -> Vec<PathBuf> {
    checkpoint_files(&rd.join("ckpt"))
        .into_iter()
        .map(|(_, p)| p)
        .collect()
}

/// The steps of `rd`'s finished checkpoints, oldest first.
fn checkpoint_steps(rd: &Path) -> Vec<u64> {
    checkpoint_files(&rd.join("ckpt"))
        .into_iter()
        .map(|(s, _)| s)
        .collect()
}

/// The newest finished checkpoint's step (0 without one).
fn newest_checkpoint(rd: &Path) -> u64 {
    checkpoint_steps(rd).last().copied().unwrap_or(0)
}

/// Whether every file of `before` is still there byte for byte, or is a checkpoint that the
/// run may have removed: older than the newest `keep` of `rd`.
fn kept_or_pruned(before: &[(PathBuf, Vec<u8>)], rd: &Path, keep: usize) -> Result<(), String> {
    let steps = checkpoint_steps(rd);
    let oldest_kept = steps.len().checked_sub(keep).map_or(0, |i| steps[i]);
    for (p, bytes) in before {
        match std::fs::read(p) {
            Ok(b) if &b == bytes => {}
            Err(_) if checkpoint_step(p).is_some_and(|s| s < oldest_kept) => {}
            _ => return Err(format!("{} was lost or rewritten", p.display())),
        }
    }
    Ok(())
}

/// The kill soak: `kill -9` at seeded moments across every stage, training included (every
/// third kill right after the run's next checkpoint), and again during the resumes (one to
/// three kills per run), then a last resume. The runs keep their newest two checkpoints
/// (`metrics.keep_checkpoints`). After every kill, each file that had been finished before
/// it is still there, byte for byte, unless it is a checkpoint older than the newest two;
/// every run ends with exactly the parameters of an uninterrupted one (1 thread), and with
/// only its two newest checkpoints. CI makes 15 kills; `SANERF_SOAK_KILLS=100`
/// (tools/kill_soak.sh) makes the long soak.
#[test]
fn kill_9_during_training_then_resume_ends_equal() {
    let kills: usize = std::env::var("SANERF_SOAK_KILLS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(15);
    let dir = temp_dir("train_kill9");
    let extra = [
        "--set",
        "run.steps=10",
        "--set",
        "metrics.checkpoint_every=2",
        "--set",
        "metrics.keep_checkpoints=2",
    ];
    let keep = 2;
    let reference = dir.join("reference");
    let t0 = std::time::Instant::now();
    ok(run_threads(1, &reference, &extra));
    let full = t0.elapsed();
    let want = state(&reference, 10);
    // The smoke arguments, with --resume once the run folder exists.
    let args_for = |rd: &Path| -> Vec<&str> {
        let mut args: Vec<&str> = extra.to_vec();
        if rd.join("run.lock").exists() {
            args.push("--resume");
        }
        args
    };
    let mut seed = 0x5eed_u64;
    let mut next = || {
        seed = seed
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (seed >> 33) as f64 / (1u64 << 31) as f64
    };
    // Kills that found: no checkpoint yet, some checkpoints, every checkpoint.
    let (mut before_training, mut in_training, mut after) = (0, 0, 0);
    let mut done = 0;
    let mut trial = 0;
    while done < kills {
        let rd = dir.join(format!("trial{trial:03}"));
        let rounds = 1 + (next() * 3.0) as usize;
        for _ in 0..rounds.min(kills - done) {
            let mut child = smoke_command(1, &rd, &args_for(&rd)).spawn().unwrap();
            let u = next();
            let have = newest_checkpoint(&rd);
            if done % 3 == 1 && have < 10 {
                // Every third kill waits for the next checkpoint rather than a moment: moments
                // drawn from the reference run's time miss training when the load changes.
                let t = std::time::Instant::now();
                while newest_checkpoint(&rd) <= have
                    && child.try_wait().unwrap().is_none()
                    && t.elapsed() < full * 10
                {
                    std::thread::sleep(std::time::Duration::from_millis(1));
                }
            } else {
                std::thread::sleep(full.mul_f64(u * 1.1));
            }
            let before = finished_files(&rd);
            let _ = child.kill();
            let _ = child.wait();
            done += 1;
            // Every file under its final name is complete.
            finished_files(&rd);
            if let Err(e) = kept_or_pruned(&before, &rd, keep) {
                panic!("trial {trial}: the kill: {e}");
            }
            match newest_checkpoint(&rd) {
                0 => before_training += 1,
                10 => after += 1,
                _ => in_training += 1,
            }
        }
        let before = finished_files(&rd);
        ok(run_threads(1, &rd, &args_for(&rd)));
        if let Err(e) = kept_or_pruned(&before, &rd, keep) {
            panic!("trial {trial}: the resume: {e}");
        }
        assert!(
            state(&rd, 10) == want,
            "trial {trial}: the resumed run ends differently"
        );
        assert_eq!(checkpoint_steps(&rd), [8, 10], "trial {trial}");
        trial += 1;
    }
    eprintln!(
        "kill soak: {done} kills in {trial} runs survived: {before_training} before any checkpoint, \
         {in_training} between checkpoints, {after} after the last"
    );
    assert!(
        in_training >= 3,
        "only {in_training} kills fell in training"
    );
}

/// `sanerf-export` writes the run's current poses (the pose net's, from the newest
/// checkpoint): its TUM output reads back equal to the poses `load_run` computes, and
/// `--aligned` records the Sim(3) beside the COLMAP model.
#[test]
fn export_writes_the_runs_current_poses() {
    let dir = temp_dir("train_export");
    let rd = dir.join("run");
    ok(run_threads(2, &rd, &["--set", "run.steps=3"]));
    let tum_path = dir.join("traj.tum");
    tool(
        "export",
        &[
            rd.to_str().unwrap(),
            "--format",
            "tum",
            "-o",
            tum_path.to_str().unwrap(),
        ],
    );
    let got =
        sanerf::formats::export::parse_tum(&std::fs::read_to_string(&tum_path).unwrap()).unwrap();
    let run = sanerf::runner::load_run(&rd).unwrap();
    let want: Vec<_> = sanerf::train::state::current_poses(&run.state, &run.setup.setup)
        .into_iter()
        .flatten()
        .collect();
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().map(|p| p.pose).zip(&want) {
        let w = glam::DAffine3::from_cols_array(&w.to_cols_array().map(f64::from));
        assert!(
            g.translation.abs_diff_eq(w.translation, 1e-6),
            "{g:?} vs {w:?}"
        );
        assert!(g.matrix3.abs_diff_eq(w.matrix3, 1e-6));
    }
    let colmap = dir.join("colmap");
    tool(
        "export",
        &[
            rd.to_str().unwrap(),
            "--format",
            "colmap",
            "--aligned",
            "-o",
            colmap.to_str().unwrap(),
        ],
    );
    let align: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(colmap.join("alignment.json")).unwrap())
            .unwrap();
    assert!(align["sim3"]["scale"].as_f64().unwrap() > 0.0);
    assert!(colmap.join("images.txt").exists() && colmap.join("cameras.txt").exists());
}

/// A damaged newest checkpoint is skipped with a warning naming it; the resume goes on from
/// the older one and still ends equal to an uninterrupted run.
#[test]
fn a_damaged_checkpoint_falls_back_to_the_previous_one() {
    let dir = temp_dir("train_bad_ckpt");
    let whole = dir.join("whole");
    ok(run_threads(1, &whole, &["--set", "run.steps=6"]));
    let rd = dir.join("run");
    ok(run_threads(
        1,
        &rd,
        &[
            "--set",
            "run.steps=4",
            "--set",
            "metrics.checkpoint_every=2",
        ],
    ));
    let newest = rd.join("ckpt/step_000004.mcap");
    let bytes = std::fs::read(&newest).unwrap();
    std::fs::write(&newest, &bytes[..bytes.len() / 2]).unwrap();
    let out = ok(run_threads(
        1,
        &rd,
        &[
            "--resume",
            "--set",
            "run.steps=6",
            "--set",
            "metrics.checkpoint_every=2",
        ],
    ));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("step_000004.mcap"),
        "the damaged checkpoint is named: {stderr}"
    );
    assert!(
        state(&rd, 6) == state(&whole, 6),
        "the fallback resume ends differently"
    );
}
