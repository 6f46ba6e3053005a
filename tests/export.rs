//! Export, then import with sanerf's own readers: the same poses within 1e-6 (issue #6).
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

mod common;

use common::{Synthetic, temp_dir};
use sanerf::formats::export::{
    View, colmap_text, llff_poses_bounds, parse_tum, transforms_json, tum,
};
use sanerf::formats::{SceneFormat, read_scene};

fn views(truth: &Synthetic) -> Vec<View> {
    (0..truth.poses.len())
        .map(|i| View {
            index: i,
            name: format!("{i:03}.png"),
            camera: truth.camera.clone(),
            world_from_camera: truth.poses[i],
        })
        .collect()
}

#[test]
fn every_export_reads_back_the_same_poses() {
    let truth = Synthetic::new(7, 32, 24);
    let views = views(&truth);
    for format in [
        SceneFormat::Colmap,
        SceneFormat::Llff,
        SceneFormat::Transforms,
    ] {
        let dir = temp_dir(&format!("export_{}", format.name()));
        truth.write_images(&dir);
        match format {
            SceneFormat::Colmap => {
                let model = colmap_text(&views);
                std::fs::create_dir_all(dir.join("sparse/0")).unwrap();
                std::fs::write(dir.join("sparse/0/cameras.txt"), model.cameras).unwrap();
                std::fs::write(dir.join("sparse/0/images.txt"), model.images).unwrap();
                std::fs::write(dir.join("sparse/0/points3D.txt"), model.points3d).unwrap();
                // What `tools/check_colmap_export.py` (pycolmap, in CI) must read back.
                let expected: Vec<serde_json::Value> = views
                    .iter()
                    .map(|v| {
                        let r = sanerf::geom::rows_from_affine(&v.world_from_camera);
                        let c = &v.camera;
                        serde_json::json!({"name": v.name, "c2w": [&r[0..4], &r[4..8], &r[8..12]], "params": [c.fx, c.fy, c.cx + 0.5, c.cy + 0.5]})
                    })
                    .collect();
                std::fs::write(
                    dir.join("expected.json"),
                    serde_json::json!({ "images": expected }).to_string(),
                )
                .unwrap();
            }
            SceneFormat::Llff => std::fs::write(
                dir.join("poses_bounds.npy"),
                llff_poses_bounds(&views, 0.5, 20.0),
            )
            .unwrap(),
            _ => std::fs::write(
                dir.join("transforms.json"),
                transforms_json(&views, "images").to_string(),
            )
            .unwrap(),
        }
        let scene =
            read_scene(&dir, format, None).unwrap_or_else(|e| panic!("{}: {e}", format.name()));
        assert_eq!(scene.frames.len(), 7);
        for (i, f) in scene.frames.iter().enumerate() {
            let pose = f.world_from_camera.unwrap();
            assert!(
                pose.abs_diff_eq(truth.poses[i], 1e-6),
                "{}: cam {i}: {pose:?} != {:?}",
                format.name(),
                truth.poses[i]
            );
            let k = f.intrinsics.as_ref().unwrap();
            assert!(
                (k.fx - truth.camera.fx).abs() < 1e-6,
                "{}: fx {}",
                format.name(),
                k.fx
            );
            if format != SceneFormat::Llff {
                assert!(
                    (k.cx - truth.camera.cx).abs() < 1e-6 && (k.cy - truth.camera.cy).abs() < 1e-6,
                    "{}: {k:?}",
                    format.name()
                );
            }
        }
    }
    let back = parse_tum(&tum(&views)).unwrap();
    for (i, p) in back.iter().enumerate() {
        assert_eq!((p.line, p.time), (i + 1, i as f64));
        assert!(p.pose.abs_diff_eq(truth.poses[i], 1e-6), "tum: cam {i}");
    }
    // A view left out shifts no other's timestamp.
    let some: Vec<View> = views.iter().filter(|v| v.index != 2).cloned().collect();
    let back = parse_tum(&tum(&some)).unwrap();
    let times: Vec<f64> = back.iter().map(|p| p.time).collect();
    assert_eq!(times, [0.0, 1.0, 3.0, 4.0, 5.0, 6.0]);
    assert!(back[2].pose.abs_diff_eq(truth.poses[3], 1e-6));
    assert!(parse_tum("0 1 2 3\n").is_err());
}
