//! Writers for the pose formats that [`super::read_scene`] imports (issue #6's exports):
//! COLMAP text, LLFF `poses_bounds.npy`, nerfstudio `transforms.json`, and a TUM trajectory.
//! Each takes poses in sanerf's conventions (OpenCV axes, `world_from_camera`, OpenCV pixel
//! centres) and converts them to the format's own. Numbers are written with Rust's shortest
//! round-trip formatting, so an export read back gives the same `f64`s.

use glam::{DAffine3, DQuat};

use super::npy::{Array2, encode_npy_2d};
use crate::geom::{Pinhole, rows_from_affine};

/// One exported view: its image file name (relative to the image folder), intrinsics and pose.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    /// The camera's index in the run (a TUM trajectory's timestamp).
    pub index: usize,
    /// Image file name.
    pub name: String,
    /// Intrinsics, pixels of that image.
    pub camera: Pinhole,
    /// `world_from_camera`, OpenCV axes.
    pub world_from_camera: DAffine3,
}

/// A COLMAP text model.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ColmapText {
    /// `cameras.txt`.
    pub cameras: String,
    /// `images.txt`.
    pub images: String,
    /// `points3D.txt` (empty: poses only; COLMAP's readers need the file).
    pub points3d: String,
}

/// A COLMAP text model: one PINHOLE (or OPENCV, with distortion) camera per view.
pub fn colmap_text(views: &[View]) -> ColmapText {
    let mut cameras = String::from(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n",
    );
    let mut images = String::from(
        "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
    );
    for (i, v) in views.iter().enumerate() {
        let id = i + 1;
        let c = &v.camera;
        let (cx, cy) = (c.cx + 0.5, c.cy + 0.5);
        if c.distortion.is_empty() {
            cameras.push_str(&format!(
                "{id} PINHOLE {} {} {} {} {cx} {cy}\n",
                c.width, c.height, c.fx, c.fy
            ));
        } else {
            let d = |k: usize| c.distortion.get(k).copied().unwrap_or(0.0);
            cameras.push_str(&format!(
                "{id} OPENCV {} {} {} {} {cx} {cy} {} {} {} {}\n",
                c.width,
                c.height,
                c.fx,
                c.fy,
                d(0),
                d(1),
                d(2),
                d(3)
            ));
        }
        let camera_from_world = v.world_from_camera.inverse();
        let q = DQuat::from_mat3(&camera_from_world.matrix3).normalize();
        let t = camera_from_world.translation;
        images.push_str(&format!(
            "{id} {} {} {} {} {} {} {} {id} {}\n\n",
            q.w, q.x, q.y, q.z, t.x, t.y, t.z, v.name
        ));
    }
    let points3d = "# 3D point list: none, sanerf exports poses only\n".to_owned();
    ColmapText {
        cameras,
        images,
        points3d,
    }
}

/// LLFF `poses_bounds.npy`: per view `[down, right, back, C | (H, W, f)]` and `(near, far)`.
/// LLFF keeps one focal length (`fx`) and no principal point.
pub fn llff_poses_bounds(views: &[View], near: f64, far: f64) -> Vec<u8> {
    let mut data = Vec::with_capacity(views.len() * 17);
    for v in views {
        let m = v.world_from_camera.matrix3;
        let cols = [
            m.y_axis,
            m.x_axis,
            -m.z_axis,
            v.world_from_camera.translation,
        ];
        let hwf = [
            f64::from(v.camera.height),
            f64::from(v.camera.width),
            v.camera.fx,
        ];
        for r in 0..3 {
            for c in cols {
                data.push(c[r]);
            }
            data.push(hwf[r]);
        }
        data.extend([near, far]);
    }
    encode_npy_2d(&Array2 {
        rows: views.len(),
        cols: 17,
        data,
    })
}

/// nerfstudio `transforms.json` with per-frame intrinsics and OpenGL-axes `transform_matrix`.
/// `image_dir` prefixes each `file_path`.
pub fn transforms_json(views: &[View], image_dir: &str) -> serde_json::Value {
    let frames: Vec<serde_json::Value> = views
        .iter()
        .map(|v| {
            let m = v.world_from_camera.matrix3;
            let gl = DAffine3 { matrix3: glam::DMat3::from_cols(m.x_axis, -m.y_axis, -m.z_axis), translation: v.world_from_camera.translation };
            let r = rows_from_affine(&gl);
            let c = &v.camera;
            let mut frame = serde_json::json!({
                "file_path": format!("{image_dir}/{}", v.name),
                "transform_matrix": [&r[0..4], &r[4..8], &r[8..12], [0.0, 0.0, 0.0, 1.0]],
                "fl_x": c.fx, "fl_y": c.fy, "cx": c.cx + 0.5, "cy": c.cy + 0.5, "w": c.width, "h": c.height,
            });
            // nerfstudio's OPENCV keys, in OpenCV's order `k1 k2 p1 p2 k3`.
            for (key, v) in ["k1", "k2", "p1", "p2", "k3"].into_iter().zip(&c.distortion) {
                frame[key] = serde_json::json!(v);
            }
            frame
        })
        .collect();
    serde_json::json!({ "camera_model": "OPENCV", "frames": frames })
}

/// A TUM trajectory: `timestamp tx ty tz qx qy qz qw` per view (camera centre and
/// `world_from_camera` rotation), with the camera's index ([`View::index`]) as the timestamp,
/// so that a view left out (a camera with no pose) shifts no other.
pub fn tum(views: &[View]) -> String {
    views
        .iter()
        .map(|v| {
            let t = v.world_from_camera.translation;
            let q = DQuat::from_mat3(&v.world_from_camera.matrix3).normalize();
            format!(
                "{} {} {} {} {} {} {} {}\n",
                v.index, t.x, t.y, t.z, q.x, q.y, q.z, q.w
            )
        })
        .collect()
}

/// One pose of a TUM trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TumPose {
    /// Its line in the file, from 1.
    pub line: usize,
    /// Its timestamp (`sanerf-export` writes the camera's index).
    pub time: f64,
    /// Its world_from_camera.
    pub pose: DAffine3,
}

/// Reads a TUM trajectory back, a pose a line, in file order.
///
/// # Errors
/// `(line, problem)` for the first malformed line.
pub fn parse_tum(text: &str) -> Result<Vec<TumPose>, (usize, String)> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.starts_with('#'))
        .map(|(n, line)| {
            let v: Vec<f64> = line
                .split_whitespace()
                .map(str::parse)
                .collect::<Result<_, _>>()
                .map_err(|e| (n + 1, format!("{e}")))?;
            let [time, tx, ty, tz, qx, qy, qz, qw] = v[..] else {
                return Err((n + 1, format!("expected 8 numbers, found {}", v.len())));
            };
            let q = DQuat::from_xyzw(qx, qy, qz, qw);
            if q.length().is_nan() || q.length() <= 0.5 {
                return Err((n + 1, "the quaternion is not a rotation".into()));
            }
            Ok(TumPose {
                line: n + 1,
                time,
                pose: DAffine3::from_rotation_translation(
                    q.normalize(),
                    glam::DVec3::new(tx, ty, tz),
                ),
            })
        })
        .collect()
}
