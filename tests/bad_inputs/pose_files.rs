//! Pose files: corrupt `poses_bounds.npy`, COLMAP text and binary models,
//! `transforms.json` and `poses.json`. Each error names the file.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

use std::path::{Path, PathBuf};

use super::Fixture;
use super::common::Synthetic;

/// Replaces the first `from` in `path` by `to` (the test fails if there is none).
fn edit(path: &Path, from: &str, to: &str) {
    let text = std::fs::read_to_string(path).unwrap();
    assert!(text.contains(from), "{}: no `{from}`", path.display());
    std::fs::write(path, text.replacen(from, to, 1)).unwrap();
}

/// Changes `path` with `f` on its bytes.
fn bytes(path: &Path, f: impl FnOnce(&mut Vec<u8>)) {
    let mut b = std::fs::read(path).unwrap();
    f(&mut b);
    std::fs::write(path, b).unwrap();
}

#[test]
fn bad_pose_files_fail_cleanly() {
    let fx = Fixture::new("bad_pose_files");
    let syn = Synthetic::new(3, 16, 12);
    let scene = |name: &str, write: fn(&Synthetic, &Path), damage: &dyn Fn(&Path)| -> PathBuf {
        let root = fx.dir.join(name);
        write(&syn, &root);
        damage(&root);
        root
    };
    let npy = "poses_bounds.npy";
    let json = |root: &Path, name: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(root.join(name)).unwrap()).unwrap()
    };
    let put = |root: &Path, name: &str, v: &serde_json::Value| {
        std::fs::write(root.join(name), v.to_string()).unwrap();
    };
    let scenes: Vec<(&str, &str, PathBuf)> = vec![
        (
            "npy: truncated data",
            npy,
            scene("n0", Synthetic::write_llff, &|r| {
                bytes(&r.join(npy), |b| b.truncate(b.len() - 40));
            }),
        ),
        (
            "npy: not an npy file",
            npy,
            scene("n1", Synthetic::write_llff, &|r| {
                std::fs::write(r.join(npy), b"PK\x03\x04 a zip file").unwrap();
            }),
        ),
        (
            "npy: 15 columns",
            npy,
            scene("n2", Synthetic::write_llff, &|r| {
                bytes(&r.join(npy), |b| {
                    let at = b.windows(7).position(|w| w == b"(3, 17)").unwrap();
                    b[at..at + 7].copy_from_slice(b"(3, 15)");
                });
            }),
        ),
        (
            "npy: fewer rows than images",
            npy,
            scene("n3", Synthetic::write_llff, &|r| {
                std::fs::write(
                    r.join("images/003.png"),
                    std::fs::read(r.join("images/000.png")).unwrap(),
                )
                .unwrap();
            }),
        ),
        (
            "npy: NaN in a pose",
            npy,
            scene("n4", Synthetic::write_llff, &|r| {
                bytes(&r.join(npy), |b| {
                    let n = b.len();
                    b[n - 17 * 8..n - 16 * 8].copy_from_slice(&f64::NAN.to_le_bytes());
                });
            }),
        ),
        (
            "colmap: a quaternion that is not a number",
            "images.txt",
            scene("c0", Synthetic::write_colmap_txt, &|r| {
                let p = r.join("sparse/0/images.txt");
                let text = std::fs::read_to_string(&p).unwrap();
                let line = text.lines().nth(1).unwrap().to_owned();
                let mut f: Vec<&str> = line.split(' ').collect();
                f[1] = "one";
                edit(&p, &line, &f.join(" "));
            }),
        ),
        (
            "colmap: an image of a missing camera",
            "images.txt",
            scene("c1", Synthetic::write_colmap_txt, &|r| {
                edit(&r.join("sparse/0/images.txt"), " 1 000.png", " 7 000.png");
            }),
        ),
        (
            "colmap: an unknown camera model",
            "cameras.txt",
            scene("c2", Synthetic::write_colmap_txt, &|r| {
                edit(&r.join("sparse/0/cameras.txt"), "PINHOLE", "FOVEATED");
            }),
        ),
        (
            "colmap: an image file that does not exist",
            "001.png",
            scene("c3", Synthetic::write_colmap_txt, &|r| {
                std::fs::remove_file(r.join("images/001.png")).unwrap();
            }),
        ),
        (
            "colmap: truncated images.bin",
            "images.bin",
            scene("c4", Synthetic::write_colmap_bin, &|r| {
                bytes(&r.join("sparse/0/images.bin"), |b| b.truncate(b.len() - 30));
            }),
        ),
        (
            "colmap: images.bin claims a billion images",
            "images.bin",
            scene("c5", Synthetic::write_colmap_bin, &|r| {
                bytes(&r.join("sparse/0/images.bin"), |b| {
                    b[..8].copy_from_slice(&1_000_000_000u64.to_le_bytes());
                });
            }),
        ),
        (
            "transforms: not JSON",
            "transforms.json",
            scene("t0", Synthetic::write_transforms, &|r| {
                bytes(&r.join("transforms.json"), |b| b.truncate(b.len() / 2));
            }),
        ),
        (
            "transforms: a 3-number matrix row",
            "transform_matrix",
            scene("t1", Synthetic::write_transforms, &|r| {
                let mut v = json(r, "transforms.json");
                v["frames"][1]["transform_matrix"][0] = serde_json::json!([1.0, 0.0, 0.0]);
                put(r, "transforms.json", &v);
            }),
        ),
        (
            "transforms: no focal length",
            "fl_x",
            scene("t2", Synthetic::write_transforms, &|r| {
                let mut v = json(r, "transforms.json");
                v.as_object_mut().unwrap().remove("fl_x");
                v.as_object_mut().unwrap().remove("camera_angle_x");
                put(r, "transforms.json", &v);
            }),
        ),
        (
            "transforms: a frame whose image is missing",
            "missing",
            scene("t3", Synthetic::write_transforms, &|r| {
                let mut v = json(r, "transforms.json");
                v["frames"][2]["file_path"] = serde_json::json!("images/missing");
                put(r, "transforms.json", &v);
            }),
        ),
        (
            "poses.json: no c2w",
            "c2w",
            scene("p0", Synthetic::write_poses_json, &|r| {
                let mut v = json(r, "poses.json");
                v["frames"][0].as_object_mut().unwrap().remove("c2w");
                put(r, "poses.json", &v);
            }),
        ),
        (
            "poses.json: a rotation scaled by 2",
            "not orthonormal",
            scene("p1", Synthetic::write_poses_json, &|r| {
                let mut v = json(r, "poses.json");
                for row in 0..3 {
                    for col in 0..3 {
                        let x = v["frames"][1]["c2w"][row][col].as_f64().unwrap();
                        v["frames"][1]["c2w"][row][col] = serde_json::json!(2.0 * x);
                    }
                }
                put(r, "poses.json", &v);
            }),
        ),
        (
            "poses.json: a negative focal length",
            "fx",
            scene("p2", Synthetic::write_poses_json, &|r| {
                let mut v = json(r, "poses.json");
                v["frames"][0]["fx"] = serde_json::json!(-5.0);
                put(r, "poses.json", &v);
            }),
        ),
        (
            "poses.json: frames is not an array",
            "frames",
            scene("p3", Synthetic::write_poses_json, &|r| {
                put(r, "poses.json", &serde_json::json!({"frames": {"a": 1}}));
            }),
        ),
    ];
    let mut cases = Vec::new();
    for (i, (name, names, scene)) in scenes.into_iter().enumerate() {
        let pipe = fx.pipeline(&format!("p{i}"), &scene, "");
        cases.push(fx.case(name, names, &pipe));
    }
    fx.check(cases);
}
