//! Test helpers: synthetic scenes with exactly known poses, written in every
//! supported format, and helpers to run the `sanerf-run` binary.
#![allow(dead_code, reason = "each test binary uses a different part")]
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use glam::{DAffine3, DMat3, DQuat, DVec3};
use sanerf::formats::npy::{Array2, encode_npy_2d};
use sanerf::geom::sim3::{path_extent, rotation_angle_deg, trajectory_error};
use sanerf::geom::{Pinhole, affine_f64, rows_from_affine};
use sanerf::runner::load_run;
use sanerf::train::state::current_poses;

/// A synthetic scene: images plus the truth.
pub struct Synthetic {
    pub width: u32,
    pub height: u32,
    pub camera: Pinhole,
    pub poses: Vec<DAffine3>,
}

impl Synthetic {
    /// `n` forward-facing cameras on a small arc, looking along +z (OpenCV axes).
    pub fn new(n: usize, width: u32, height: u32) -> Self {
        let camera = Pinhole {
            fx: 0.9 * f64::from(width),
            fy: 0.9 * f64::from(width),
            cx: f64::from(width) / 2.0 - 0.3,
            cy: f64::from(height) / 2.0 + 0.2,
            width,
            height,
            distortion: Vec::new(),
        };
        let poses = (0..n)
            .map(|i| {
                let t = i as f64 / n.max(1) as f64 - 0.5;
                let rot = DQuat::from_euler(glam::EulerRot::YXZ, 0.2 * t, 0.05 * t, 0.02 * t);
                DAffine3::from_rotation_translation(rot, DVec3::new(t, 0.1 * t * t, 0.05 * t))
            })
            .collect();
        Self {
            width,
            height,
            camera,
            poses,
        }
    }

    /// The procedural image of view `i` (a texture that shifts with the view).
    pub fn image(&self, i: usize) -> image::RgbImage {
        let shift = i as f64 * 3.0;
        image::RgbImage::from_fn(self.width, self.height, |x, y| {
            let (x, y) = (f64::from(x) + shift, f64::from(y));
            let r = ((x * 0.21).sin() * (y * 0.17).cos() * 120.0 + 128.0) as u8;
            let g = (((x + y) * 0.09).sin() * 100.0 + 128.0) as u8;
            let b = ((((x * x + y * y).sqrt()) * 0.15).cos() * 90.0 + 128.0) as u8;
            image::Rgb([r, g, b])
        })
    }

    /// Writes `images/NNN.png` under `root` and returns the file names.
    pub fn write_images(&self, root: &Path) -> Vec<String> {
        let dir = root.join("images");
        std::fs::create_dir_all(&dir).unwrap();
        (0..self.poses.len())
            .map(|i| {
                let name = format!("{i:03}.png");
                self.image(i).save(dir.join(&name)).unwrap();
                name
            })
            .collect()
    }

    /// `poses.json` (OpenCV c2w, OpenCV pixel centres).
    pub fn write_poses_json(&self, root: &Path) {
        let names = self.write_images(root);
        let c = &self.camera;
        let frames: Vec<serde_json::Value> = names
            .iter()
            .zip(&self.poses)
            .map(|(name, pose)| {
                let r = rows_from_affine(pose);
                serde_json::json!({
                    "file": format!("images/{name}"),
                    "c2w": [&r[0..4], &r[4..8], &r[8..12]],
                    "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
                    "width": c.width, "height": c.height,
                    "distortion": {"model": "none"},
                })
            })
            .collect();
        std::fs::write(
            root.join("poses.json"),
            serde_json::json!({ "frames": frames }).to_string(),
        )
        .unwrap();
    }

    /// `transforms.json` (OpenGL c2w, +0.5 pixel centres).
    pub fn write_transforms(&self, root: &Path) {
        let names = self.write_images(root);
        let c = &self.camera;
        let frames: Vec<serde_json::Value> = names
            .iter()
            .zip(&self.poses)
            .map(|(name, pose)| {
                let m = pose.matrix3;
                let gl = DAffine3 {
                    matrix3: DMat3::from_cols(m.x_axis, -m.y_axis, -m.z_axis),
                    translation: pose.translation,
                };
                let r = rows_from_affine(&gl);
                serde_json::json!({
                    "file_path": format!("images/{}", name.trim_end_matches(".png")),
                    "transform_matrix": [&r[0..4], &r[4..8], &r[8..12], [0.0, 0.0, 0.0, 1.0]],
                })
            })
            .collect();
        let json = serde_json::json!({
            "fl_x": c.fx, "fl_y": c.fy, "cx": c.cx + 0.5, "cy": c.cy + 0.5, "w": c.width, "h": c.height,
            "frames": frames,
        });
        std::fs::write(root.join("transforms.json"), json.to_string()).unwrap();
    }

    /// LLFF `poses_bounds.npy` (columns [down, right, back], centred principal point),
    /// with hwf at twice the image size to exercise the focal rescaling.
    pub fn write_llff(&self, root: &Path) {
        self.write_images(root);
        let mut data = Vec::new();
        for pose in &self.poses {
            let m = pose.matrix3;
            let cols = [m.y_axis, m.x_axis, -m.z_axis, pose.translation];
            let hwf = [
                f64::from(self.height) * 2.0,
                f64::from(self.width) * 2.0,
                self.camera.fx * 2.0,
            ];
            for r in 0..3 {
                for c in cols {
                    data.push(c[r]);
                }
                data.push(hwf[r]);
            }
            data.extend([1.0, 10.0]);
        }
        let a = Array2 {
            rows: self.poses.len(),
            cols: 17,
            data,
        };
        std::fs::write(root.join("poses_bounds.npy"), encode_npy_2d(&a)).unwrap();
    }

    /// A COLMAP text model in `sparse/0`.
    pub fn write_colmap_txt(&self, root: &Path) {
        let names = self.write_images(root);
        let dir = root.join("sparse/0");
        std::fs::create_dir_all(&dir).unwrap();
        let c = &self.camera;
        let cameras = format!(
            "# Camera list\n1 PINHOLE {} {} {} {} {} {}\n",
            c.width,
            c.height,
            c.fx,
            c.fy,
            c.cx + 0.5,
            c.cy + 0.5
        );
        std::fs::write(dir.join("cameras.txt"), cameras).unwrap();
        let mut images = String::from("# Image list\n");
        for (i, (name, pose)) in names.iter().zip(&self.poses).enumerate() {
            let (q, t) = colmap_qt(pose);
            images.push_str(&format!(
                "{} {} {} {} {} {} {} {} 1 {name}\n\n",
                i + 1,
                q[0],
                q[1],
                q[2],
                q[3],
                t[0],
                t[1],
                t[2]
            ));
        }
        std::fs::write(dir.join("images.txt"), images).unwrap();
    }

    /// A COLMAP binary model in `sparse/0`.
    pub fn write_colmap_bin(&self, root: &Path) {
        let names = self.write_images(root);
        let dir = root.join("sparse/0");
        std::fs::create_dir_all(&dir).unwrap();
        let c = &self.camera;
        let mut cams = Vec::new();
        cams.extend(1u64.to_le_bytes());
        cams.extend(1u32.to_le_bytes());
        cams.extend(1i32.to_le_bytes()); // PINHOLE
        cams.extend(u64::from(c.width).to_le_bytes());
        cams.extend(u64::from(c.height).to_le_bytes());
        for p in [c.fx, c.fy, c.cx + 0.5, c.cy + 0.5] {
            cams.extend(p.to_le_bytes());
        }
        std::fs::write(dir.join("cameras.bin"), cams).unwrap();
        let mut imgs = Vec::new();
        imgs.extend((names.len() as u64).to_le_bytes());
        for (i, (name, pose)) in names.iter().zip(&self.poses).enumerate() {
            let (q, t) = colmap_qt(pose);
            imgs.extend((i as u32 + 1).to_le_bytes());
            for v in q.iter().chain(&t) {
                imgs.extend(v.to_le_bytes());
            }
            imgs.extend(1u32.to_le_bytes());
            imgs.extend(name.as_bytes());
            imgs.push(0);
            imgs.extend(1u64.to_le_bytes());
            imgs.extend(1.5f64.to_le_bytes());
            imgs.extend(2.5f64.to_le_bytes());
            imgs.extend((-1i64).to_le_bytes());
        }
        std::fs::write(dir.join("images.bin"), imgs).unwrap();
    }
}

/// COLMAP's camera_from_world quaternion (w, x, y, z) and translation of a pose.
fn colmap_qt(world_from_camera: &DAffine3) -> ([f64; 4], [f64; 3]) {
    let cfw = world_from_camera.inverse();
    let q = DQuat::from_mat3(&cfw.matrix3);
    ([q.w, q.x, q.y, q.z], cfw.translation.to_array())
}

/// A fresh temporary folder under the target dir (kept for inspection on failure).
pub fn temp_dir(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The `sanerf-run` binary.
pub fn sanerf_run() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_sanerf-run"));
    c.env("RUST_LOG", "warn");
    c
}

/// Runs `sanerf-run` with `args`.
pub fn run(args: &[&str]) -> Output {
    sanerf_run().args(args).output().unwrap()
}

/// Runs `sanerf-run` with `args` and fails the test, with its stderr, unless it succeeds.
pub fn run_ok(args: &[&str]) -> Output {
    let out = run(args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Runs the tool `sanerf-NAME` (`eval`, `export` or `render`) with `args` and fails the test, with its
/// stderr, unless it succeeds.
pub fn tool(name: &str, args: &[&str]) -> Output {
    let exe = match name {
        "eval" => env!("CARGO_BIN_EXE_sanerf-eval"),
        "export" => env!("CARGO_BIN_EXE_sanerf-export"),
        "render" => env!("CARGO_BIN_EXE_sanerf-render"),
        _ => panic!("no tool sanerf-{name}"),
    };
    let out = Command::new(exe).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "sanerf-{name}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// `sanerf-eval ARGS --json`, parsed.
pub fn eval_report(args: &[&str]) -> serde_json::Value {
    let mut a = args.to_vec();
    a.push("--json");
    serde_json::from_slice(&tool("eval", &a).stdout).unwrap()
}

/// Writes a pipeline file for `scene` into `dir` and returns its path.
pub fn pipeline(dir: &Path, scene: &Path, extra: &str) -> PathBuf {
    let path = dir.join("pipeline.toml");
    let text = format!(
        "[run]\nuntil = \"ingest\"\n\n[ingest]\npath = {:?}\n{extra}\n",
        scene.display().to_string()
    );
    std::fs::write(&path, text).unwrap();
    path
}

/// `sanerf-run` on the smoke pipeline into `run_dir` with `extra` arguments; fails the
/// test, with its stderr, unless the run succeeds.
pub fn smoke(run_dir: &Path, extra: &[&str]) {
    let out = sanerf_run()
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/smoke.toml"))
        .arg("--run-dir")
        .arg(run_dir)
        .args(extra)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Every file under `dir` with its bytes, sorted by path.
pub fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.is_dir() {
            out.extend(snapshot(&p));
        } else {
            out.push((p.clone(), std::fs::read(&p).unwrap()));
        }
    }
    out.sort();
    out
}

/// Pose errors of a run against the scene's truth.
#[derive(Debug)]
pub struct PoseErrors {
    /// Sim(3) ATE over the camera path's extent.
    pub ate_ratio: f64,
    /// Mean angle between each camera's rotation and the truth, both relative to the reference
    /// camera (no alignment: the run's world frame is the reference camera's).
    pub rotation_deg: f64,
}

/// The pose errors of the run in `run` (its latest checkpoint) against `truth`
/// (world_from_camera per frame), printed with each camera's angle.
pub fn pose_errors(run: &Path, truth: &[DAffine3]) -> PoseErrors {
    let loaded = load_run(run).unwrap();
    let setup = &loaded.setup.setup;
    let poses = current_poses(&loaded.state, setup);
    let r0 = truth[setup.reference];
    let (mut reference, mut estimate, mut angles) = (Vec::new(), Vec::new(), Vec::new());
    for (k, pose) in poses.iter().enumerate() {
        let p = pose.unwrap();
        let e = affine_f64(&p);
        let r = r0.inverse() * truth[k];
        angles.push(rotation_angle_deg(&(r.matrix3.transpose() * e.matrix3)));
        reference.push(r);
        estimate.push(e);
    }
    let centres: Vec<_> = reference.iter().map(|p| p.translation).collect();
    let extent = path_extent(&centres);
    let te = trajectory_error(&reference, &estimate).unwrap();
    let e = PoseErrors {
        ate_ratio: te.ate_rmse / extent,
        rotation_deg: angles.iter().sum::<f64>() / angles.len() as f64,
    };
    eprintln!("{}: {e:?}, per camera {angles:.2?} deg", run.display());
    e
}
