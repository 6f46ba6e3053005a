//! The README's first command on real photographs: `pipelines/quickstart.toml` on the shipped
//! fern_small scene (20 LLFF photographs at 252x189), evaluated by `sanerf-eval` against the
//! scene's COLMAP poses, which the run never reads.
//!
//! Measured on 2026-12-25 (release build, the lens distortion modelled): ATE 0.36 % of the
//! camera path, rotation 0.13 degrees in the reference camera's frame, test PSNR 24.78 dB over
//! the 3 test views (without the lens, 2026-12-24: 0.34 %, 0.18 and 25.16). The poses' start
//! alone (the same run with `loss.freeze_poses = true`) is 0.68 % and 0.20 degrees, which the
//! ATE bound refuses: the test fails if joint training stops moving the
//! poses towards COLMAP's. The preset before this one (the CNN from a random start at
//! 126x94) ended at 30 % and 17.69 dB, which every bound refuses.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

mod common;

use std::path::Path;

use common::{eval_report, run_ok, temp_dir};

#[test]
fn the_quickstart_recovers_the_poses_and_renders_the_test_views() {
    let dir = temp_dir("quickstart");
    let run_dir = dir.join("run");
    let preset = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/quickstart.toml");
    // The test views are scored once, by sanerf-eval, not at every metrics step as well.
    run_ok(&[
        preset.to_str().unwrap(),
        "--run-dir",
        run_dir.to_str().unwrap(),
        "--set",
        "metrics.test_views=false",
    ]);
    let report = eval_report(&[run_dir.to_str().unwrap()]);
    let row = &report["rows"][0];
    let get = |key: &str| row[key].as_f64().unwrap();
    let ate = get("ate_rmse") / report["path_extent"].as_f64().unwrap();
    let (rotation, psnr) = (get("rot_err_anchored_deg"), get("test_psnr"));
    eprintln!("{report:#}");
    assert_eq!(report["matched"], 20);
    assert!(
        ate <= 0.005 && rotation <= 0.3 && psnr >= 24.5,
        "ATE {:.2} % of the path (at most 0.5 %), rotation {rotation:.2} degrees in the \
         reference camera's frame (at most 0.3), test PSNR {psnr:.2} dB (at least 24.5)",
        100.0 * ate
    );
}
