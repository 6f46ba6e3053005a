//! Synthetic scenes whose answer is known exactly (issue #5): procedurally textured geometry
//! (a back wall and spheres) ray-traced from forward-facing cameras with known poses and
//! intrinsics, written in the `poses.json` layout of `../shared/data` (OpenCV camera axes,
//! camera-to-world). They feed the exact-answer tests.

use std::path::Path;

use glam::{DAffine3, DMat3, DVec3};

use crate::rng::SplitMix64;

/// What to generate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneSpec {
    /// Number of views.
    pub views: usize,
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Half the camera path's extent along x (world units).
    pub baseline: f64,
    /// The largest camera rotation about each axis, degrees.
    pub max_turn_deg: f64,
    /// Depth of the nearest sphere's centre (the others follow 0.4 apart; the wall is at 6).
    pub sphere_depth: f64,
    /// Camera offsets along the viewing axis, uniform in +-this (world units; 0: all cameras on
    /// the z = 0 plane).
    pub depth_jitter: f64,
    /// The lens's radial distortion, COLMAP's SIMPLE_RADIAL `k1` (0: a pinhole): the images
    /// are traced through it and `poses.json` gives it, as LLFF's scenes do.
    pub k1: f64,
    /// The seed of the textures and the layout.
    pub seed: u64,
}

impl Default for SceneSpec {
    fn default() -> Self {
        Self {
            views: 8,
            width: 96,
            height: 72,
            baseline: 0.4,
            max_turn_deg: 2.0,
            sphere_depth: 3.2,
            depth_jitter: 0.0,
            k1: 0.0,
            seed: 1,
        }
    }
}

struct Disc {
    u: f64,
    v: f64,
    r: f64,
    rgb: DVec3,
}

/// A texture: coloured discs over a smooth gradient; high contrast, so SIFT finds keypoints.
struct Texture {
    discs: Vec<Disc>,
    base: [DVec3; 2],
}

impl Texture {
    fn new(rng: &mut SplitMix64, n: usize, scale: f64) -> Self {
        let mut colour = || {
            DVec3::new(
                f64::from(rng.unit()),
                f64::from(rng.unit()),
                f64::from(rng.unit()),
            )
        };
        let base = [colour() * 0.5, colour() * 0.5 + 0.25];
        let discs = (0..n)
            .map(|_| Disc {
                u: f64::from(rng.unit()) * scale,
                v: f64::from(rng.unit()) * scale,
                r: (0.02 + 0.06 * f64::from(rng.unit())) * scale,
                rgb: DVec3::new(
                    f64::from(rng.unit()),
                    f64::from(rng.unit()),
                    f64::from(rng.unit()),
                ),
            })
            .collect();
        Self { discs, base }
    }

    fn at(&self, u: f64, v: f64) -> DVec3 {
        let t = (0.5 + 0.5 * (u * 0.7).sin() * (v * 0.9).cos()).clamp(0.0, 1.0);
        let mut c = self.base[0].lerp(self.base[1], t);
        for d in &self.discs {
            let dist = ((u - d.u).powi(2) + (v - d.v).powi(2)).sqrt();
            if dist < d.r {
                c = d.rgb;
            }
        }
        c
    }
}

struct Sphere {
    centre: DVec3,
    radius: f64,
    texture: Texture,
}

/// A generated scene: cameras, poses and a ray tracer.
pub struct Scene {
    /// The spec.
    pub spec: SceneSpec,
    /// Focal length in pixels (square pixels; principal point at the centre).
    pub focal: f64,
    /// world_from_camera of each view (OpenCV axes).
    pub poses: Vec<DAffine3>,
    wall_z: f64,
    wall: Texture,
    spheres: Vec<Sphere>,
}

impl Scene {
    /// Builds the scene of `spec`.
    pub fn new(spec: SceneSpec) -> Self {
        let mut rng = SplitMix64::new(spec.seed);
        let wall = Texture::new(&mut rng, 260, 8.0);
        let spheres = (0..4)
            .map(|k| {
                let a = k as f64 / 4.0 * std::f64::consts::TAU + 0.3;
                Sphere {
                    centre: DVec3::new(
                        1.1 * a.cos(),
                        0.7 * a.sin(),
                        spec.sphere_depth + 0.4 * k as f64,
                    ),
                    radius: 0.45 + 0.1 * f64::from(rng.unit()),
                    texture: Texture::new(&mut rng, 40, 6.3),
                }
            })
            .collect();
        let n = spec.views.max(1);
        let mut poses: Vec<DAffine3> = (0..n)
            .map(|i| {
                // Two rows of cameras on the z = 0 plane, each turned slightly towards the centre.
                let cols = n.div_ceil(2);
                let (row, col) = (i / cols, i % cols);
                let x = if cols > 1 {
                    (col as f64 / (cols - 1) as f64 - 0.5) * 2.0 * spec.baseline
                } else {
                    0.0
                };
                let y = (row as f64 - 0.5) * 0.5 * spec.baseline;
                let centre = DVec3::new(x, y, 0.0);
                // Forward-facing, each turned by a small seeded rotation (at most `max_turn_deg`).
                let mut turn =
                    || (f64::from(rng.unit()) * 2.0 - 1.0) * spec.max_turn_deg.to_radians();
                let rot = DMat3::from_euler(glam::EulerRot::XYZ, turn(), turn(), turn());
                DAffine3::from_mat3_translation(rot, centre)
            })
            .collect();
        // Drawn after every other value, so that the rest of the scene does not change with it.
        if spec.depth_jitter > 0.0 {
            for p in &mut poses {
                p.translation.z = (f64::from(rng.unit()) * 2.0 - 1.0) * spec.depth_jitter;
            }
        }
        Self {
            spec,
            focal: 0.9 * f64::from(spec.width),
            poses,
            wall_z: 6.0,
            wall,
            spheres,
        }
    }

    fn trace(&self, o: DVec3, d: DVec3) -> DVec3 {
        let mut best = (f64::INFINITY, DVec3::splat(0.5));
        for s in &self.spheres {
            let oc = o - s.centre;
            let b = oc.dot(d);
            let c = oc.length_squared() - s.radius * s.radius;
            let disc = b * b - d.length_squared() * c;
            if disc > 0.0 {
                let t = (-b - disc.sqrt()) / d.length_squared();
                if t > 0.0 && t < best.0 {
                    let n = (o + t * d - s.centre) / s.radius;
                    let (u, v) = (n.z.atan2(n.x) + std::f64::consts::PI, n.y.acos() * 2.0);
                    let shade = 0.6 + 0.4 * (-n.z).max(0.0);
                    best = (t, s.texture.at(u, v) * shade);
                }
            }
        }
        if d.z > 0.0 {
            let t = (self.wall_z - o.z) / d.z;
            if t < best.0 {
                let p = o + t * d;
                best = (t, self.wall.at(p.x + 4.0, p.y + 4.0));
            }
        }
        best.1
    }

    /// The image of view `i`, 3x3 supersampled, 8-bit RGB.
    pub fn image(&self, i: usize) -> Vec<u8> {
        let (w, h) = (self.spec.width, self.spec.height);
        let (cx, cy) = (f64::from(w) / 2.0 - 0.5, f64::from(h) / 2.0 - 0.5);
        let pose = &self.poses[i];
        let mut out = Vec::with_capacity((w * h * 3) as usize);
        for y in 0..h {
            for x in 0..w {
                let mut c = DVec3::ZERO;
                for s in 0..9 {
                    let (sx, sy) = (
                        f64::from(s % 3) / 3.0 - 1.0 / 3.0,
                        f64::from(s / 3) / 3.0 - 1.0 / 3.0,
                    );
                    let q = glam::DVec2::new(
                        (f64::from(x) + sx - cx) / self.focal,
                        (f64::from(y) + sy - cy) / self.focal,
                    );
                    let p = crate::geom::lens::undistort(&[self.spec.k1], q).unwrap_or(q);
                    let d_cam = p.extend(1.0);
                    c += self.trace(pose.translation, pose.matrix3 * d_cam);
                }
                let c = (c / 9.0).clamp(DVec3::ZERO, DVec3::ONE) * 255.0;
                out.extend([c.x.round() as u8, c.y.round() as u8, c.z.round() as u8]);
            }
        }
        out
    }

    /// Writes `images/NNN.png` and `poses.json` under `dir`.
    ///
    /// # Errors
    /// When a file cannot be written.
    pub fn write(&self, dir: &Path) -> std::io::Result<()> {
        let images = dir.join("images");
        std::fs::create_dir_all(&images)?;
        let (w, h) = (self.spec.width, self.spec.height);
        let mut frames = Vec::new();
        for (i, pose) in self.poses.iter().enumerate() {
            let name = format!("{i:03}.png");
            image::RgbImage::from_raw(w, h, self.image(i))
                .ok_or_else(|| std::io::Error::other("image size"))?
                .save(images.join(&name))
                .map_err(std::io::Error::other)?;
            let m = pose.matrix3;
            let t = pose.translation;
            let rows: Vec<Vec<f64>> = (0..3)
                .map(|r| vec![m.x_axis[r], m.y_axis[r], m.z_axis[r], t[r]])
                .collect();
            let mut frame = serde_json::json!({
                "file": format!("images/{name}"),
                "c2w": rows,
                "fx": self.focal,
                "fy": self.focal,
                "cx": f64::from(w) / 2.0 - 0.5,
                "cy": f64::from(h) / 2.0 - 0.5,
                "width": w,
                "height": h,
            });
            if self.spec.k1 != 0.0 {
                frame["distortion"] =
                    serde_json::json!({ "model": "SIMPLE_RADIAL", "k1": self.spec.k1 });
            }
            frames.push(frame);
        }
        let json = serde_json::json!({
            "scene": format!("sanerf synthetic (seed {})", self.spec.seed),
            "convention": { "c2w": "3x4 camera-to-world, OpenCV camera axes", "pixel": "OpenCV pixel centres" },
            "frames": frames,
        });
        std::fs::write(
            dir.join("poses.json"),
            serde_json::to_string_pretty(&json).unwrap_or_default(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Depth jitter moves the cameras along z within its bound and changes nothing else.
    #[test]
    fn depth_jitter_moves_only_the_camera_depths() {
        let flat = Scene::new(SceneSpec::default());
        let jittered = Scene::new(SceneSpec {
            depth_jitter: 0.1,
            ..SceneSpec::default()
        });
        assert!(flat.poses.iter().all(|p| p.translation.z == 0.0));
        let z: Vec<f64> = jittered.poses.iter().map(|p| p.translation.z).collect();
        assert!(z.iter().all(|z| z.abs() <= 0.1), "{z:?}");
        assert!(z.iter().any(|z| z.abs() > 0.01), "{z:?}");
        for (a, b) in flat.poses.iter().zip(&jittered.poses) {
            assert_eq!(a.matrix3, b.matrix3);
            assert_eq!(a.translation.truncate(), b.translation.truncate());
        }
    }
}
