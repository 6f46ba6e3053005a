//! `pose_net.start = "sfm"` (ours, not the paper's): per-frame poses start from the SIFT
//! correspondences alone, as incremental SfM starts (an essential matrix for the reference
//! camera and its best partner, then PnP view by view, two rounds of resection, and a bundle
//! adjustment). It is for views too far apart for the random start.
//!
//! The scene is `sanerf::synth`'s, its views spread wider than the convergence test's: 8
//! views at 160x120, the centres 2 units apart along x (5 times the default's), each turned by
//! up to 10 degrees about each axis, the nearest sphere 3.2 in front. From the random start
//! the convergence test's schedule ends 9.2 degrees off in the reference camera's frame (117
//! after the Sim(3) alignment), ATE 37 % of the path (measured 2026-12-23, not asserted here).
//!
//! What is asserted: after one step (the poses held where the start put them), the Sim(3) ATE
//! is at most 0.9 % of the camera path's extent and the mean rotation error in the reference
//! camera's frame at most 0.45 degrees (measured: 0.65 % and 0.25 degrees; without the bundle
//! adjustment 1.0 % and 0.65, which these bounds refuse).
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

mod common;

use common::{pose_errors, run, run_ok, temp_dir};
use sanerf::synth::{Scene, SceneSpec};

const SPEC: SceneSpec = SceneSpec {
    views: 8,
    width: 160,
    height: 120,
    baseline: 1.0,
    max_turn_deg: 10.0,
    sphere_depth: 3.2,
    depth_jitter: 0.0,
    k1: 0.0,
    seed: 1,
};

const PIPELINE: &str = r#"
[run]
seed = 0
steps = 1

[ingest]
path = "scene"
test_every = 0

[pose_net]
kind = "per_frame"
start = "sfm"

[render]
coarse_samples = 8
fine_samples = 8

[render.hash]
levels = 4
log2_table = 12
base_resolution = 8
max_resolution = 64

[metrics]
every = 1000
checkpoint_every = 1000
test_views = false
"#;

#[test]
fn the_sfm_start_poses_views_far_apart() {
    let dir = temp_dir("sfm_start");
    let scene = Scene::new(SPEC);
    scene.write(&dir.join("scene")).unwrap();
    let pipeline = dir.join("sfm.toml");
    std::fs::write(&pipeline, PIPELINE).unwrap();
    let run_dir = dir.join("run");
    run_ok(&[
        pipeline.to_str().unwrap(),
        "--run-dir",
        run_dir.to_str().unwrap(),
    ]);
    let e = pose_errors(&run_dir, &scene.poses);
    assert!(
        e.ate_ratio <= 0.009 && e.rotation_deg <= 0.45,
        "from the sfm start: ATE {:.2} % of the path (at most 0.9 %), mean rotation {:.2} deg \
         (at most 0.45)",
        100.0 * e.ate_ratio,
        e.rotation_deg
    );

    // The paper's CNN has no per-frame poses to start.
    let out = run(&[
        pipeline.to_str().unwrap(),
        "--run-dir",
        dir.join("cnn").to_str().unwrap(),
        "--set",
        "pose_net.kind=\"cnn\"",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("pose_net.start"),
        "{stderr}"
    );
}

/// Through a lens with LLFF's kind of distortion (SIMPLE_RADIAL, here k1 = 0.08: about 4 px at
/// the corners of these 160x120 images, as flower's 0.025 is at 504x378), the start meets the
/// bounds above when it models the lens (`ingest.distortion`, the default), and is worse when
/// it does not, as sanerf was before it.
#[test]
fn the_sfm_start_models_the_lens_distortion() {
    let dir = temp_dir("sfm_start_lens");
    let scene = Scene::new(SceneSpec { k1: 0.08, ..SPEC });
    scene.write(&dir.join("scene")).unwrap();
    let pipeline = dir.join("sfm.toml");
    std::fs::write(&pipeline, PIPELINE).unwrap();
    let errors = |distortion: bool| {
        let run_dir = dir.join(format!("run-{distortion}"));
        let out = run(&[
            pipeline.to_str().unwrap(),
            "--run-dir",
            run_dir.to_str().unwrap(),
            "--set",
            &format!("ingest.distortion={distortion}"),
        ]);
        out.status
            .success()
            .then(|| pose_errors(&run_dir, &scene.poses))
    };
    let modelled = errors(true).expect("the start fails with the lens modelled");
    assert!(
        modelled.ate_ratio <= 0.009 && modelled.rotation_deg <= 0.45,
        "the lens modelled: ATE {:.2} % of the path (at most 0.9 %), rotation {:.2} deg (at most \
         0.45)",
        100.0 * modelled.ate_ratio,
        modelled.rotation_deg
    );
    // Ignored, the first pair's essential matrix kept 27 of its 30 matches within 1 px (2026-12-25),
    // too few to start; where it starts, it must be worse.
    if let Some(ignored) = errors(false) {
        assert!(
            ignored.rotation_deg > 2.0 * modelled.rotation_deg,
            "the lens ignored: rotation {:.2} deg against {:.2} modelled",
            ignored.rotation_deg,
            modelled.rotation_deg
        );
    }
}
