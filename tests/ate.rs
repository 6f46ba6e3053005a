//! Sim(3) ATE against evo. `tests/fixtures/ate/est.json` is the shipped fern_small trajectory
//! under a known Sim(3) plus seeded noise (`tests/fixtures/ate/make_est.py`), and `ate.json` is
//! what `shared/baselines/ate.py` printed for it: our numpy Umeyama, evo's API and `evo_ape tum
//! -as` (evo 1.x in a venv). Tolerance: 1e-6 (issue #6).
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

use std::path::Path;

use glam::{DAffine3, DMat3, DVec3};
use sanerf::geom::sim3::trajectory_error;

fn poses(path: &Path) -> Vec<(String, DAffine3)> {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let num = |v: &serde_json::Value| v.as_f64().unwrap();
    let mut out: Vec<(String, DAffine3)> = json["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            let name = Path::new(f["file"].as_str().unwrap())
                .file_name()
                .unwrap()
                .to_string_lossy()
                .into_owned();
            let (r, c): (Vec<Vec<f64>>, Vec<f64>) = if f.get("c2w").is_some() {
                let m: Vec<Vec<f64>> = f["c2w"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|row| row.as_array().unwrap().iter().map(num).collect())
                    .collect();
                (
                    m.iter().map(|row| row[..3].to_vec()).collect(),
                    m.iter().map(|row| row[3]).collect(),
                )
            } else {
                let r = f["R_c2w"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|row| row.as_array().unwrap().iter().map(num).collect())
                    .collect();
                (r, f["C"].as_array().unwrap().iter().map(num).collect())
            };
            let m = DMat3::from_cols(
                DVec3::new(r[0][0], r[1][0], r[2][0]),
                DVec3::new(r[0][1], r[1][1], r[2][1]),
                DVec3::new(r[0][2], r[1][2], r[2][2]),
            );
            (
                name,
                DAffine3 {
                    matrix3: m,
                    translation: DVec3::new(c[0], c[1], c[2]),
                },
            )
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

#[test]
fn ate_matches_evo() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let reference = poses(&root.join("scenes/fern_small/poses.json"));
    let estimate = poses(&root.join("tests/fixtures/ate/est.json"));
    let want: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root.join("tests/fixtures/ate/ate.json")).unwrap(),
    )
    .unwrap();
    let r: Vec<DAffine3> = reference.iter().map(|p| p.1).collect();
    let e: Vec<DAffine3> = estimate.iter().map(|p| p.1).collect();
    let got = trajectory_error(&r, &e).unwrap();
    let evo = want["ate_evo_api"].as_f64().unwrap();
    let scale = want["sim3_scale_est_to_ref"].as_f64().unwrap();
    assert!(
        (got.ate_rmse - evo).abs() < 1e-6,
        "ATE {} vs evo {evo}",
        got.ate_rmse
    );
    assert!(
        (got.alignment.scale - scale).abs() < 1e-6,
        "scale {} vs {scale}",
        got.alignment.scale
    );
    // The rotations were moved by the same rotation as the centres; only the noise on the
    // centres (2 % of the scale) tilts the fitted alignment, here by about 0.13 degrees.
    assert!(
        got.rotation_error_deg.iter().all(|d| *d < 0.5),
        "{:?}",
        got.rotation_error_deg
    );
    eprintln!(
        "ATE {:.12} (evo {evo:.12}), scale {:.12}",
        got.ate_rmse, got.alignment.scale
    );
}
