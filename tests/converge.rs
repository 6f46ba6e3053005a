//! Joint training recovers the poses of a generated scene from a random start (issue #5), and
//! does not when the pose gradient is cut.
//!
//! The scene is `sanerf::synth`'s default: 8 views at 96x72 of a textured wall and spheres,
//! whose poses are known exactly. The poses are `pose_net.kind = "per_frame"` (six free
//! parameters per camera, from a seeded random start of +-0.01); a third test runs the paper's
//! CNN pose net, which reaches these errors only with the epipolar polish and a fit of the net
//! to the polished poses. Every other part of the
//! loop is the real one: SIFT triplets, the reference frame, rays, NDC, the hash grid, rendering,
//! `alpha L_pr + beta L_3D`, and Adam.
//!
//! What is asserted, measured in the reference camera's frame (the run's world frame):
//! - the Sim(3) ATE of the camera centres is at most 2 % of the camera path's extent;
//! - the mean rotation error is at most 1 degree. Adam alone does not get there: the cameras
//!   keep a toe-in rotation that stands in for part of their baseline (seed 0 without the
//!   polish: 1.86 %, 1.32 degrees). Every 300 steps the epipolar polish
//!   (`pose_net.epipolar_every`, `sanerf::train::polish`) moves them to the minimum of the
//!   epipolar constraint over all training correspondences, a loss with no depth in it, and the
//!   next 100 steps leave them there while the field's relief catches up;
//! - each trained camera, registered afresh by PnP against the trained field (as test views are
//!   under per-frame poses), lands within 0.5 degrees and 10 % of the path of its trained pose.
//!
//! The run is deterministic (seed 0: ATE 1.18 %, rotation 0.21 degrees, in 1500 steps, with
//! each polish setting the world's scale, `pose_net.rescale_near`, a default since 2026-12-24;
//! 1.34 % and 0.30 before). Seeds 1, 2 and 3 of the same schedule give 1.03 % and 0.18 degrees,
//! 1.10 % and 0.22, 1.01 % and 0.22. The ablation of L_3D (`loss.beta = 0`) fails: 35.4 % and
//! 3.39 degrees (4.0 % and 2.33 without the polish): the polish needs L_3D, which keeps the
//! field's relief honest between polishes.
//!
//! A second test starts the poses at the truth (`pose_net.start = "reference"`) and checks that
//! the same schedule keeps them: what it moves them by is the bias of the model and its loss,
//! which bounds what any start can reach.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

mod common;

use std::path::{Path, PathBuf};

use common::{PoseErrors, pose_errors, run_ok, temp_dir};
use sanerf::geom::affine_f64;
use sanerf::geom::sim3::{path_extent, rotation_angle_deg};
use sanerf::runner::load_run;
use sanerf::synth::{Scene, SceneSpec};
use sanerf::train::register::register_unposed;
use sanerf::train::state::current_poses;

/// The training schedule the assertions hold for.
const PIPELINE: &str = r#"
[run]
seed = 0
steps = 1500

[ingest]
path = "scene"
test_every = 0

[pose_net]
kind = "per_frame"
lr = 3e-3
decay_steps = 1000
epipolar_every = 300
epipolar_hold = 100

[ray_batch]
rays_per_image = 64

[render]
coarse_samples = 24
fine_samples = 24
coarse_to_fine = 0.3

[render.hash]
levels = 8
log2_table = 14
base_resolution = 8
max_resolution = 256

[loss]
decay_steps = 1000

[metrics]
every = 1000
checkpoint_every = 1000
test_views = false
"#;

fn train(dir: &Path, extra: &[&str]) -> PathBuf {
    let scene_dir = dir.join("scene");
    if !scene_dir.exists() {
        Scene::new(SceneSpec::default()).write(&scene_dir).unwrap();
    }
    let pipeline = dir.join("converge.toml");
    std::fs::write(&pipeline, PIPELINE).unwrap();
    let run = dir.join(format!("run{}", extra.len()));
    let mut args = vec![
        pipeline.to_str().unwrap(),
        "--run-dir",
        run.to_str().unwrap(),
    ];
    args.extend(extra);
    run_ok(&args);
    run
}

fn errors(run: &Path) -> PoseErrors {
    pose_errors(run, &Scene::new(SceneSpec::default()).poses)
}

/// For each trained camera but the reference: its pose registered afresh by PnP against the
/// trained field (as test views under per-frame poses are), compared with its trained pose.
/// Returns the largest rotation difference (degrees) and centre distance over the path extent.
fn registration_errors(run: &Path) -> (f64, f64) {
    let loaded = load_run(run).unwrap();
    let setup = &loaded.setup.setup;
    let trained = current_poses(&loaded.state, setup);
    let sampling = loaded
        .pipeline
        .file
        .render
        .sampling(loaded.setup.t_range, false);
    let centres: Vec<_> = trained
        .iter()
        .flatten()
        .map(|p| affine_f64(p).translation)
        .collect();
    let extent = path_extent(&centres);
    let (mut rot, mut pos) = (0.0f64, 0.0f64);
    for k in (0..trained.len()).filter(|k| *k != setup.reference) {
        let mut poses = trained.clone();
        poses[k] = None;
        let out = register_unposed(
            loaded.pipeline.file.render.fields(&loaded.state),
            setup,
            sampling,
            &mut poses,
        );
        let (frame, result) = &out[0];
        let r = result
            .as_ref()
            .unwrap_or_else(|e| panic!("camera {frame}: {e}"));
        let (a, b) = (affine_f64(&r.pose), affine_f64(&trained[k].unwrap()));
        let angle = rotation_angle_deg(&(b.matrix3.transpose() * a.matrix3));
        let d = (a.translation - b.translation).length() / extent;
        eprintln!(
            "camera {k}: registered with {} of {} matches inliers, {angle:.3} deg and {:.2} % of the path from its trained pose",
            r.inliers,
            r.matches,
            100.0 * d
        );
        rot = rot.max(angle);
        pos = pos.max(d);
    }
    (rot, pos)
}

#[test]
fn poses_converge_from_a_random_start_and_not_with_the_pose_gradient_cut() {
    let dir = temp_dir("converge");
    let run = train(&dir, &[]);
    let e = errors(&run);
    assert!(
        e.ate_ratio <= 0.02,
        "ATE is {:.2} % of the camera path (at most 2 %)",
        100.0 * e.ate_ratio
    );
    assert!(
        e.rotation_deg <= 1.0,
        "mean rotation error {:.2} deg (at most 1)",
        e.rotation_deg
    );

    // Registration, which gives test views their poses, agrees with training (seed 0: up to
    // 0.26 deg and 4.6 % of the trained path, from 1214-2294 2D-3D matches of a 96x72 view in
    // every triplet that holds it; 0.37 deg and 5.3 % from one triplet's 15-37).
    let (rot, pos) = registration_errors(&run);
    assert!(
        rot <= 0.5 && pos <= 0.1,
        "registration is up to {rot:.2} deg and {:.2} % of the path from the trained poses",
        100.0 * pos
    );

    // The negative: the same start and schedule with the pose gradient cut (fewer steps: the
    // poses cannot move at all, which the moments' test in tests/train.rs checks).
    let frozen = train(
        &dir,
        &["--set", "loss.freeze_poses=true", "--set", "run.steps=100"],
    );
    let f = errors(&frozen);
    assert!(
        f.ate_ratio > 0.2,
        "with the pose gradient cut the ATE is {:.2} % of the path",
        100.0 * f.ate_ratio
    );
}

/// The true poses are nearly a fixed point of the loss: started at the reference poses, the
/// same schedule (the polishes included) moves them by the model's own bias, which bounds what
/// any start can reach (seed 0: 0.16 degrees mean rotation, ATE 1.1 % of the path; without the
/// polish 0.24 degrees and 2.0 %; with beta = 0 and no polish they drift to 2.45 degrees and 13 %).
#[test]
fn the_reference_poses_stay_close_to_where_they_start() {
    let dir = temp_dir("converge_start");
    let run = train(&dir, &["--set", "pose_net.start=\"reference\""]);
    let e = errors(&run);
    assert!(
        e.ate_ratio <= 0.02 && e.rotation_deg <= 0.3,
        "from the reference poses: ATE {:.2} % of the path (at most 2 %), mean rotation {:.2} deg (at most 0.3)",
        100.0 * e.ate_ratio,
        e.rotation_deg
    );
}

/// The paper's CNN pose net converges too when the epipolar polish moves its poses and the net
/// is then fitted to them (`pose_net.epipolar_fit_passes`, ours). Polished as early as step 300,
/// its poses (ATE 14 % of the path then; per-frame poses are at 8 % by step 200) land in a
/// wrong epipolar minimum (0.257 px against 0.211 px, ATE 36 %), so its polish comes every 500
/// steps (with 30 fitting passes after the first, and 1200 steps, 58 passes, from 5e-5 after the
/// later ones: `epipolar_refit_steps`). Seed 0: 1.37 % and 0.23 degrees, 500 steps after the last
/// polish (1.30 % and 0.20 with 30 passes from 5e-4 after every polish, 2026-12-25; 1.32 % and
/// 0.20 when `rescale_near` became a default; 1.97 % and 0.34 before; 1.90 % and 0.42 with
/// `matrixmultiply` as the GEMM); seeds 1 and 2 (measured before the default, with
/// `matrixmultiply`): 1.55 % and 0.21, 1.44 % and 0.29. Without the polish the same
/// schedule leaves it at 7.9 % and 2.35 degrees.
#[test]
fn the_cnn_pose_net_converges_with_the_epipolar_polish() {
    let dir = temp_dir("converge_cnn");
    let run = train(
        &dir,
        &[
            "--set",
            "pose_net.kind=\"cnn\"",
            "--set",
            "pose_net.lr=5e-4",
            "--set",
            "pose_net.epipolar_every=500",
            "--set",
            "pose_net.epipolar_fit_passes=30",
        ],
    );
    let e = errors(&run);
    assert!(
        e.ate_ratio <= 0.02 && e.rotation_deg <= 1.0,
        "CNN pose net: ATE {:.2} % of the path (at most 2 %), mean rotation {:.2} deg (at most 1)",
        100.0 * e.ate_ratio,
        e.rotation_deg
    );
}
