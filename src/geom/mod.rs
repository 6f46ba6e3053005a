//! Pure camera geometry: no ECS, no IO.
//!
//! # Conventions (stated once, here)
//! - Camera axes are **OpenCV**: +x right, +y down, +z forward (the viewing direction).
//! - Poses are `world_from_camera` (camera-to-world): `p_world = world_from_camera * p_camera`.
//!   The reference frame's pose is the identity (DESIGN.md §1).
//! - Pixel coordinates: (0, 0) is the centre of the top-left pixel, x right, y down.
//!   COLMAP and nerfstudio put that centre at (0.5, 0.5); their importers subtract 0.5.
//! - Other axis conventions are converted on import: OpenGL/Blender/NeRF
//!   (+x right, +y up, +z back) by [`opencv_from_opengl`], LLFF
//!   (`[down, right, back]`) by [`opencv_from_llff`].

pub mod bundle;
pub mod code_ate;
pub mod coplanarity;
pub mod epipolar_solve;
pub mod euler;
pub mod lens;
pub mod path;
pub mod pose;
pub mod rays;
pub mod sim3;
pub mod triangulate;

use glam::{DAffine3, DMat3, DVec3};
use serde::{Deserialize, Serialize};

/// Pinhole intrinsics in pixels of one image, OpenCV pixel convention.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Pinhole {
    /// Focal lengths, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// OpenCV "plumb_bob" coefficients `k1 k2 p1 p2 k3`, zero-padded; empty when none.
    pub distortion: Vec<f64>,
}

impl Pinhole {
    /// A camera with principal point at the image centre and no distortion.
    pub fn centred(focal_px: f64, width: u32, height: u32) -> Self {
        Self {
            fx: focal_px,
            fy: focal_px,
            cx: (f64::from(width) - 1.0) / 2.0,
            cy: (f64::from(height) - 1.0) / 2.0,
            width,
            height,
            distortion: Vec::new(),
        }
    }

    /// The same camera for the image resized to `width` x `height`.
    ///
    /// Pixel centres map as `x' = (x + 0.5) * s - 0.5`.
    pub fn resized(&self, width: u32, height: u32) -> Self {
        let sx = f64::from(width) / f64::from(self.width);
        let sy = f64::from(height) / f64::from(self.height);
        Self {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
            width,
            height,
            distortion: self.distortion.clone(),
        }
    }

    /// Whether the lens model bends rays (a nonzero distortion coefficient).
    pub fn is_distorted(&self) -> bool {
        self.distortion.iter().any(|v| *v != 0.0)
    }

    /// The undistorted normalised image coordinates (`z = 1`) of pixel `(x, y)`. Where the
    /// inverse of the lens model does not converge (see [`Self::distortion_inverts`]) the pixel's
    /// distorted coordinates.
    pub fn normalised(&self, x: f64, y: f64) -> glam::DVec2 {
        let q = self.distorted_normalised(x, y);
        if self.is_distorted() {
            lens::undistort(&self.distortion, q).unwrap_or(q)
        } else {
            q
        }
    }

    /// Pixel `(x, y)` through `K^-1` alone, the lens distortion kept.
    fn distorted_normalised(&self, x: f64, y: f64) -> glam::DVec2 {
        glam::DVec2::new((x - self.cx) / self.fx, (y - self.cy) / self.fy)
    }

    /// Normalised image coordinates `q` through `K` alone.
    fn k_pixel(&self, q: glam::DVec2) -> glam::DVec2 {
        glam::DVec2::new(q.x * self.fx + self.cx, q.y * self.fy + self.cy)
    }

    /// Where pixel `(x, y)` would lie without the lens distortion (the same `K`).
    pub fn undistorted_pixel(&self, x: f64, y: f64) -> glam::DVec2 {
        self.k_pixel(self.normalised(x, y))
    }

    /// The pixel of the undistorted normalised image coordinates `p`.
    pub fn pixel(&self, p: glam::DVec2) -> glam::DVec2 {
        self.k_pixel(lens::distort(&self.distortion, p))
    }

    /// Whether the lens model inverts over the whole image: at its corners and the midpoints of
    /// its top and left edges [`Self::normalised`] converges and maps back to the pixel within
    /// 1e-6 px.
    pub fn distortion_inverts(&self) -> bool {
        if !self.is_distorted() {
            return true;
        }
        let (w, h) = (f64::from(self.width) - 0.5, f64::from(self.height) - 0.5);
        [
            (-0.5, -0.5),
            (w, -0.5),
            (-0.5, h),
            (w, h),
            (w / 2.0, -0.5),
            (-0.5, h / 2.0),
        ]
        .into_iter()
        .all(|(x, y)| {
            lens::undistort(&self.distortion, self.distorted_normalised(x, y))
                .is_some_and(|p| (self.pixel(p) - glam::DVec2::new(x, y)).length() < 1e-6)
        })
    }

    /// The row-major 3x3 camera matrix K.
    pub fn k_row_major(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }
}

/// The rotation by the rotation vector `w` (axis `w / |w|`, angle `|w|` radians).
pub fn rotation_from_vector(w: glam::DVec3) -> glam::DMat3 {
    match w.try_normalize() {
        Some(axis) => glam::DMat3::from_axis_angle(axis, w.length()),
        None => glam::DMat3::IDENTITY,
    }
}

/// An f32 pose (training's) in f64 (evaluation's).
pub fn affine_f64(a: &glam::Affine3A) -> DAffine3 {
    DAffine3::from_cols_array(&a.to_cols_array().map(f64::from))
}

/// `world_from_camera` from a row-major 3x4 `[R | t]`.
pub fn affine_from_rows(rows: &[[f64; 4]; 3]) -> DAffine3 {
    let [r0, r1, r2] = rows;
    DAffine3 {
        matrix3: DMat3::from_cols(
            DVec3::new(r0[0], r1[0], r2[0]),
            DVec3::new(r0[1], r1[1], r2[1]),
            DVec3::new(r0[2], r1[2], r2[2]),
        ),
        translation: DVec3::new(r0[3], r1[3], r2[3]),
    }
}

/// The row-major 3x4 `[R | t]` of a pose, flattened to 12 numbers.
pub fn rows_from_affine(pose: &DAffine3) -> [f64; 12] {
    let m = pose.matrix3;
    let t = pose.translation;
    [
        m.x_axis.x, m.y_axis.x, m.z_axis.x, t.x, //
        m.x_axis.y, m.y_axis.y, m.z_axis.y, t.y, //
        m.x_axis.z, m.y_axis.z, m.z_axis.z, t.z,
    ]
}

/// Converts an OpenGL-axes camera pose (+y up, +z back) to OpenCV axes: `c2w @ diag(1,-1,-1)`.
pub fn opencv_from_opengl(world_from_camera_gl: &DAffine3) -> DAffine3 {
    let m = world_from_camera_gl.matrix3;
    DAffine3 {
        matrix3: DMat3::from_cols(m.x_axis, -m.y_axis, -m.z_axis),
        translation: world_from_camera_gl.translation,
    }
}

/// Converts an LLFF pose (columns `[down, right, back]`) to OpenCV axes `[right, down, forward]`.
pub fn opencv_from_llff(world_from_camera_llff: &DAffine3) -> DAffine3 {
    let m = world_from_camera_llff.matrix3;
    DAffine3 {
        matrix3: DMat3::from_cols(m.y_axis, m.x_axis, -m.z_axis),
        translation: world_from_camera_llff.translation,
    }
}

/// `world_from_camera` from a COLMAP `camera_from_world` quaternion (w, x, y, z) and translation.
pub fn world_from_colmap(qvec_wxyz: [f64; 4], tvec: [f64; 3]) -> DAffine3 {
    let [w, x, y, z] = qvec_wxyz;
    let q = glam::DQuat::from_xyzw(x, y, z, w).normalize();
    let camera_from_world = DAffine3::from_rotation_translation(q, DVec3::from_array(tvec));
    camera_from_world.inverse()
}

/// The fundamental matrix `F` with `x_b^T F x_a = 0` for pixels `x_a` of camera `a` and
/// `x_b` of camera `b`, from their intrinsics and `world_from_camera` poses.
pub fn fundamental_from_poses(
    k_a: &Pinhole,
    world_from_a: &DAffine3,
    k_b: &Pinhole,
    world_from_b: &DAffine3,
) -> DMat3 {
    // b_from_a = b_from_world * world_from_a; x_b = R x_a + t.
    let b_from_a = world_from_b.inverse() * *world_from_a;
    let (r, t) = (b_from_a.matrix3, b_from_a.translation);
    let t_cross = DMat3::from_cols(
        DVec3::new(0.0, t.z, -t.y),
        DVec3::new(-t.z, 0.0, t.x),
        DVec3::new(t.y, -t.x, 0.0),
    );
    let essential = t_cross * r;
    let k = |c: &Pinhole| {
        DMat3::from_cols(
            DVec3::new(c.fx, 0.0, 0.0),
            DVec3::new(0.0, c.fy, 0.0),
            DVec3::new(c.cx, c.cy, 1.0),
        )
    };
    k(k_b).inverse().transpose() * essential * k(k_a).inverse()
}

/// The symmetric epipolar distance of a match, pixels: the mean of the distances of
/// `x_b` to the epipolar line `F x_a` and of `x_a` to `F^T x_b`.
pub fn symmetric_epipolar_distance(f: &DMat3, x_a: [f64; 2], x_b: [f64; 2]) -> f64 {
    let a = DVec3::new(x_a[0], x_a[1], 1.0);
    let b = DVec3::new(x_b[0], x_b[1], 1.0);
    let line_b = *f * a;
    let line_a = f.transpose() * b;
    let err = b.dot(line_b).abs();
    let d_b = err / line_b.truncate().length().max(f64::MIN_POSITIVE);
    let d_a = err / line_a.truncate().length().max(f64::MIN_POSITIVE);
    0.5 * (d_a + d_b)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// LLFF's lens inverts over its image; a barrel strong enough to fold over inside the
    /// image does not, and neither would any of its rays be right.
    #[test]
    fn distortion_inverts_over_the_image_or_is_refused() {
        let mut cam = Pinhole::centred(447.0, 504, 378);
        assert!(cam.distortion_inverts());
        cam.distortion = vec![0.025];
        assert!(cam.distortion_inverts());
        let p = cam.undistorted_pixel(0.0, 0.0);
        let back = cam.pixel(cam.normalised(0.0, 0.0));
        // k1 > 0 images the corner about 3 px further out than a pinhole would.
        assert!(p.x > 2.5 && p.y > 2.0, "{p}");
        assert!(back.length() < 1e-9, "{back}");
        // x (1 - 1.5 r^2) turns back at r^2 = 0.22, inside the corners' 0.5.
        cam.distortion = vec![-1.5];
        assert!(!cam.distortion_inverts());
    }

    #[test]
    fn rows_round_trip() {
        let rows = [
            [0.0, -1.0, 0.0, 1.5],
            [1.0, 0.0, 0.0, -2.0],
            [0.0, 0.0, 1.0, 3.25],
        ];
        let flat = rows_from_affine(&affine_from_rows(&rows));
        let expected: Vec<f64> = rows.iter().flatten().copied().collect();
        assert_eq!(flat.to_vec(), expected);
    }

    #[test]
    fn llff_and_opengl_agree_on_the_same_camera() {
        // A camera looking down world -z with OpenGL axes is the identity in OpenGL;
        // in LLFF columns it is [down, right, back] = [-y, x, z].
        let gl = DAffine3::IDENTITY;
        let llff = DAffine3 {
            matrix3: DMat3::from_cols(-DVec3::Y, DVec3::X, DVec3::Z),
            translation: DVec3::ZERO,
        };
        let a = opencv_from_opengl(&gl);
        let b = opencv_from_llff(&llff);
        assert!(a.abs_diff_eq(b, 1e-12), "{a:?} != {b:?}");
        // The OpenCV forward axis (+z camera) points along world -z.
        assert!(a.transform_vector3(DVec3::Z).abs_diff_eq(-DVec3::Z, 1e-12));
    }

    #[test]
    fn colmap_pose_inverts() {
        let pose = world_from_colmap([1.0, 0.0, 0.0, 0.0], [1.0, 2.0, 3.0]);
        // camera_from_world translation t means the centre is -R^T t.
        assert!(
            pose.translation
                .abs_diff_eq(DVec3::new(-1.0, -2.0, -3.0), 1e-12)
        );
    }

    #[test]
    fn projected_points_lie_on_their_epipolar_lines() {
        let k = Pinhole::centred(300.0, 320, 240);
        let a = DAffine3::IDENTITY;
        let b = DAffine3::from_rotation_translation(
            glam::DQuat::from_rotation_y(0.1),
            DVec3::new(0.5, 0.05, 0.1),
        );
        let f = fundamental_from_poses(&k, &a, &k, &b);
        let project = |cam: &DAffine3, p: DVec3| {
            let q = cam.inverse().transform_point3(p);
            [k.fx * q.x / q.z + k.cx, k.fy * q.y / q.z + k.cy]
        };
        for p in [
            DVec3::new(0.3, -0.2, 4.0),
            DVec3::new(-1.0, 0.5, 6.0),
            DVec3::new(0.0, 0.0, 3.0),
        ] {
            let d = symmetric_epipolar_distance(&f, project(&a, p), project(&b, p));
            assert!(d < 1e-9, "a true match is {d} px off its epipolar line");
        }
        // A point moved 2 px across the epipolar line measures about 2 px in image b.
        let p = DVec3::new(0.3, -0.2, 4.0);
        let (xa, mut xb) = (project(&a, p), project(&b, p));
        xb[1] += 2.0;
        let d = symmetric_epipolar_distance(&f, xa, xb);
        assert!(d > 0.5 && d < 3.0, "{d}");
    }

    #[test]
    fn resize_keeps_the_centre() {
        let cam = Pinhole::centred(400.0, 504, 378);
        let half = cam.resized(252, 189);
        assert!((half.cx - (252.0 - 1.0) / 2.0).abs() < 1e-12);
        assert!((half.cy - (189.0 - 1.0) / 2.0).abs() < 1e-12);
        assert!((half.fx - 200.0).abs() < 1e-12);
    }
}
