//! The pose net's pose parameterisation and its composition onto an anchor (DESIGN.md §5):
//! `anchor_from_camera = [R(rx, ry, rz) | t]` with `R = Rx Ry Rz`, and
//! `world_from_camera = world_from_anchor ∘ anchor_from_camera` with the anchor's gradient cut
//! (the anchor is a constant here). [`rays_backward`] carries ray gradients back to the six
//! parameters.

use glam::{Affine3A, Mat3, Vec3};

use super::euler::{euler_xyz_backward, rotation_from_euler_xyz};

/// A relative pose `(tx, ty, tz, rx, ry, rz)`, as the pose net orders its outputs.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Pose6 {
    /// Translation.
    pub t: Vec3,
    /// Euler angles in radians.
    pub euler: Vec3,
}

impl Pose6 {
    /// From six values `(tx, ty, tz, rx, ry, rz)`.
    pub fn from_slice(v: &[f32]) -> Self {
        Self {
            t: Vec3::new(v[0], v[1], v[2]),
            euler: Vec3::new(v[3], v[4], v[5]),
        }
    }

    /// The parameters of `anchor_from_camera` (the inverse of [`Pose6::affine`]; the Euler
    /// angles within `(-pi, pi]`, the middle one within `[-pi/2, pi/2]`).
    pub fn from_affine(anchor_from_camera: &Affine3A) -> Self {
        let (x, y, z) =
            glam::Quat::from_mat3a(&anchor_from_camera.matrix3).to_euler(glam::EulerRot::XYZ);
        Self {
            t: anchor_from_camera.translation.into(),
            euler: Vec3::new(x, y, z),
        }
    }

    /// The six values.
    pub fn to_array(self) -> [f32; 6] {
        [
            self.t.x,
            self.t.y,
            self.t.z,
            self.euler.x,
            self.euler.y,
            self.euler.z,
        ]
    }

    /// `anchor_from_camera`.
    pub fn affine(self) -> Affine3A {
        Affine3A::from_mat3_translation(rotation_from_euler_xyz(self.euler), self.t)
    }
}

/// The mean of rigid poses: the mean translation, and the normalised sum of the rotations'
/// quaternions, each signed to agree with the first (the chordal L2 mean, for rotations that lie
/// close together). `None` for no poses.
pub fn mean_pose(poses: &[Affine3A]) -> Option<Affine3A> {
    let first = glam::Quat::from_mat3a(&poses.first()?.matrix3);
    let (mut q, mut t) = (glam::Vec4::ZERO, Vec3::ZERO);
    for p in poses {
        let r = glam::Quat::from_mat3a(&p.matrix3);
        let r = if r.dot(first) < 0.0 { -r } else { r };
        q += glam::Vec4::from(r);
        t += Vec3::from(p.translation);
    }
    let q = glam::Quat::from_vec4(q).normalize();
    Some(Affine3A::from_rotation_translation(
        q,
        t / poses.len() as f32,
    ))
}

/// `world_from_anchor ∘ anchor_from_camera(rel)`; the anchor is a constant (gradient cut).
pub fn compose(world_from_anchor: &Affine3A, rel: Pose6) -> Affine3A {
    *world_from_anchor * rel.affine()
}

/// The gradient with respect to `rel` of a loss whose gradients with respect to world-frame
/// ray origins and directions are `d_origin[k]`, `d_direction[k]`, for rays whose camera-frame
/// directions are `d_cam[k]` (origins are the camera centre), cast from
/// `compose(world_from_anchor, rel)`.
pub fn rays_backward(
    world_from_anchor: &Affine3A,
    rel: Pose6,
    d_cam: &[Vec3],
    d_origin: &[Vec3],
    d_direction: &[Vec3],
) -> Pose6 {
    // origin = A.R t + A.t, direction = A.R R(e) d_cam.
    let a_rt = Mat3::from(world_from_anchor.matrix3).transpose();
    let mut g_t = Vec3::ZERO;
    let mut g_r = Mat3::ZERO; // dL/dR = sum (A.R^T g_d) d_cam^T
    for ((dc, go), gd) in d_cam.iter().zip(d_origin).zip(d_direction) {
        g_t += a_rt * *go;
        let g = a_rt * *gd;
        g_r += Mat3::from_cols(g * dc.x, g * dc.y, g * dc.z);
    }
    Pose6 {
        t: g_t,
        euler: euler_xyz_backward(rel.euler, g_r),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rotations symmetric about one, a quaternion's sign flipped among them: the mean is that
    /// rotation and the centroid of the translations.
    #[test]
    fn the_mean_pose_of_a_symmetric_spread_is_its_centre() {
        let centre = glam::Quat::from_euler(glam::EulerRot::XYZ, 0.3, -0.2, 0.1);
        let poses: Vec<Affine3A> = [(0.05, Vec3::X), (-0.05, Vec3::Y), (0.04, Vec3::Z)]
            .into_iter()
            .flat_map(|(angle, axis)| {
                let spin = glam::Quat::from_axis_angle(axis, angle);
                [spin, spin.inverse()].map(|s| centre * s)
            })
            .enumerate()
            .map(|(i, r)| {
                let r = if i == 2 { -r } else { r };
                Affine3A::from_rotation_translation(r, Vec3::new(i as f32, 1.0, -2.0 * i as f32))
            })
            .collect();
        let mean = mean_pose(&poses).unwrap();
        let angle = glam::Quat::from_mat3a(&mean.matrix3).angle_between(centre);
        assert!(angle < 1e-3, "{angle} rad from the centre");
        let t = Vec3::from(mean.translation);
        assert!((t - Vec3::new(2.5, 1.0, -5.0)).length() < 1e-5, "{t}");
        assert!(mean_pose(&[]).is_none());
    }

    /// `from_affine` inverts `affine` (the Euler convention `R = Rx Ry Rz` is glam's XYZ).
    #[test]
    fn from_affine_inverts_affine() {
        let p = Pose6 {
            t: Vec3::new(0.3, -0.2, 1.5),
            euler: Vec3::new(0.4, -0.7, 1.2),
        };
        let q = Pose6::from_affine(&p.affine());
        assert!(
            (q.t - p.t).abs().max_element() < 1e-6
                && (q.euler - p.euler).abs().max_element() < 1e-5,
            "{p:?} -> {q:?}"
        );
    }

    #[test]
    fn rays_backward_matches_finite_differences() {
        let anchor = Affine3A::from_rotation_translation(
            glam::Quat::from_euler(glam::EulerRot::XYZ, 0.2, -0.1, 0.3),
            Vec3::new(0.5, -0.2, 0.1),
        );
        let rel = Pose6 {
            t: Vec3::new(0.1, 0.2, -0.3),
            euler: Vec3::new(0.05, -0.2, 0.4),
        };
        let d_cam = [Vec3::new(0.1, -0.2, 1.0), Vec3::new(-0.3, 0.25, 1.0)];
        let w_o = [Vec3::new(0.3, -0.7, 0.2), Vec3::new(-0.1, 0.4, 0.9)];
        let w_d = [Vec3::new(-0.5, 0.2, 0.6), Vec3::new(0.8, -0.3, 0.1)];
        // L = sum w_o . origin + w_d . direction, so dL/d origin = w_o.
        let loss = |p: Pose6| {
            let pose = compose(&anchor, p);
            d_cam
                .iter()
                .enumerate()
                .map(|(k, dc)| {
                    let o: Vec3 = pose.translation.into();
                    w_o[k].dot(o) + w_d[k].dot(pose.transform_vector3(*dc))
                })
                .sum::<f32>()
        };
        let g = rays_backward(&anchor, rel, &d_cam, &w_o, &w_d).to_array();
        let base = rel.to_array();
        for k in 0..6 {
            let h = 1e-3;
            let (mut plus, mut minus) = (base, base);
            plus[k] += h;
            minus[k] -= h;
            let fd = (loss(Pose6::from_slice(&plus)) - loss(Pose6::from_slice(&minus))) / (2.0 * h);
            assert!(
                (fd - g[k]).abs() < 2e-3,
                "parameter {k}: analytic {} vs finite difference {fd}",
                g[k]
            );
        }
    }
}
