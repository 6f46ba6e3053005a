//! `sanerf-eval` (issue #6): it reads a run and a reference in any supported format, its
//! pose errors are those of the run's own exports (zero against itself), and test-time
//! refinement leaves the run folder, the field included, untouched; `--register` and
//! `--mean-triplets` move no training pose.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

mod common;

use std::path::Path;
use std::process::Command;

use common::{eval_report, smoke, snapshot, temp_dir, tool};
use sanerf::runner::load_run;

#[test]
fn eval_against_exports_and_refinement_leave_the_run_untouched() {
    let dir = temp_dir("eval");
    let rd = dir.join("run");
    smoke(&rd, &[]);
    let r = rd.to_str().unwrap();
    // Against the scene's own reference poses: the same figures as the pose errors
    // computed from the run's poses here.
    let own = eval_report(&[r, "--no-render"]);
    let row = &own["rows"][0];
    assert_eq!(own["matched"], 20);
    assert!(row["ate_rmse"].as_f64().unwrap() > 0.0);

    // Against its own exports: zero error, up to f32 rounding (an angle from the acos of
    // a trace near 3 reads about 0.003 degrees).
    let tum = dir.join("poses.tum");
    tool(
        "export",
        &[r, "--format", "tum", "-o", tum.to_str().unwrap()],
    );
    let colmap = dir.join("colmap");
    tool(
        "export",
        &[r, "--format", "colmap", "-o", colmap.to_str().unwrap()],
    );
    let colmap_scene = dir.join("colmap_scene");
    std::fs::create_dir_all(colmap_scene.join("sparse")).unwrap();
    std::fs::rename(&colmap, colmap_scene.join("sparse/0")).unwrap();
    std::os::unix::fs::symlink(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/fern_small/images"),
        colmap_scene.join("images"),
    )
    .unwrap();
    for reference in [tum.clone(), colmap_scene.clone()] {
        let rep = eval_report(&[r, "--no-render", "--reference", reference.to_str().unwrap()]);
        let row = &rep["rows"][0];
        for (key, tol) in [
            ("ate_rmse", 1e-4),
            ("rot_err_mean_deg", 0.02),
            ("rpe_t_rmse", 1e-4),
        ] {
            let v = row[key].as_f64().unwrap();
            assert!(
                v < tol,
                "{}: {key} = {v} against the run's own export",
                reference.display()
            );
        }
    }

    // Refinement: two rows, and the run folder (checkpoints, field) is unchanged.
    let before = snapshot(&rd);
    let field_before = load_run(&rd).unwrap().state.coarse;
    let rep = eval_report(&[r, "--refine", "5", "--refine-rays", "64"]);
    assert_eq!(rep["rows"].as_array().unwrap().len(), 2);
    assert!(rep["rows"][1]["test_psnr"].as_f64().unwrap().is_finite());
    assert!(
        snapshot(&rd) == before,
        "sanerf-eval --refine changed the run folder"
    );
    assert!(load_run(&rd).unwrap().state.coarse == field_before);

    // Test views by PnP, and by the mean over their triplets: a row each, the training
    // cameras' errors those of the first row (neither moves a training pose).
    let rep = eval_report(&[r, "--register", "--mean-triplets", "--no-render"]);
    let rows = rep["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 3);
    assert_eq!(rows[1]["poses"], "pose net (test views by PnP)");
    assert_eq!(rows[2]["poses"], "pose net (test views, mean)");
    for key in ["ate_rmse", "rot_err_mean_deg", "rpe_t_rmse"] {
        assert_eq!(rows[0][key], rows[1][key], "{key}");
        assert_eq!(rows[0][key], rows[2][key], "{key}");
    }

    // A table by default; a bad reference is one clear error.
    let table = String::from_utf8(tool("eval", &[r, "--no-render"]).stdout).unwrap();
    assert!(
        table.contains("ATE rmse") && table.contains("pose net"),
        "{table}"
    );
    let bad = dir.join("bad.tum");
    let refused = |text: &str| {
        std::fs::write(&bad, text).unwrap();
        let out = Command::new(env!("CARGO_BIN_EXE_sanerf-eval"))
            .args([r, "--reference", bad.to_str().unwrap()])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert_eq!(out.status.code(), Some(1), "{err}");
        err
    };
    let err = refused("0 1 2 3\n");
    assert!(err.contains("bad.tum") && err.contains("line 1"), "{err}");
    // A timestamp that is no camera index is refused, not matched by file order.
    // Each names its file line, counting the comment.
    let err = refused("# t x y z qx qy qz qw\n0.5 0 0 0 0 0 0 1\n");
    assert!(
        err.contains("line 2: timestamp 0.5 is not a camera index"),
        "{err}"
    );
    let err = refused("1 0 0 0 0 0 0 1\n\n1 0 0 0 0 0 0 1\n");
    assert!(
        err.contains("line 3: camera 1 has a pose already, on line 1"),
        "{err}"
    );
}

/// `sanerf-render` writes the test views and the camera path as PNG files and logs them to
/// `render.mcap`; the interpolated path starts at camera 0's predicted pose, so its first
/// frame is camera 0's render, pixel for pixel.
#[test]
fn render_writes_views_and_a_path_from_the_predicted_poses() {
    let dir = temp_dir("render");
    let rd = dir.join("run");
    smoke(&rd, &[]);
    let out = dir.join("out");
    tool(
        "render",
        &[
            rd.to_str().unwrap(),
            "--views",
            "test",
            "--path",
            "interpolate",
            "--frames",
            "3",
            "-o",
            out.to_str().unwrap(),
        ],
    );
    let count = |d: &str| std::fs::read_dir(out.join(d)).unwrap().count();
    // 20 images, every 8th a test view: 0, 8, 16.
    assert_eq!(count("views"), 3);
    assert_eq!(count("path"), 3);
    let first = image::open(out.join("path/frame_0000.png")).unwrap();
    let cam0 = image::open(out.join("views/000_image000.png")).unwrap();
    assert!(
        first == cam0,
        "the path's first frame is not camera 0's view"
    );
    let bytes = std::fs::read(out.join("render.mcap")).unwrap();
    let scan = sanerf::channels::scan(&bytes);
    assert!(
        scan.end.is_some(),
        "render.mcap is not complete: {:?}",
        scan.damage
    );
    let on = |t: &str| scan.messages.iter().filter(|m| m.topic == t).count();
    assert_eq!(on("/render/path/image"), 3);
    assert_eq!(on("/render/path/poses"), 1);
    assert_eq!(on("/render/cam08/image"), 1);
}
