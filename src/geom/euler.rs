//! The pose net's rotation parameterisation (DESIGN.md §3, the paper's code):
//! `R = Rx(rx) · Ry(ry) · Rz(rz)`, angles in radians, with its analytic Jacobian.

use glam::{Mat3, Vec3};

fn rx(a: f32) -> Mat3 {
    let (s, c) = a.sin_cos();
    Mat3::from_cols(Vec3::X, Vec3::new(0.0, c, s), Vec3::new(0.0, -s, c))
}
fn ry(a: f32) -> Mat3 {
    let (s, c) = a.sin_cos();
    Mat3::from_cols(Vec3::new(c, 0.0, -s), Vec3::Y, Vec3::new(s, 0.0, c))
}
fn rz(a: f32) -> Mat3 {
    let (s, c) = a.sin_cos();
    Mat3::from_cols(Vec3::new(c, s, 0.0), Vec3::new(-s, c, 0.0), Vec3::Z)
}
fn drx(a: f32) -> Mat3 {
    let (s, c) = a.sin_cos();
    Mat3::from_cols(Vec3::ZERO, Vec3::new(0.0, -s, c), Vec3::new(0.0, -c, -s))
}
fn dry(a: f32) -> Mat3 {
    let (s, c) = a.sin_cos();
    Mat3::from_cols(Vec3::new(-s, 0.0, -c), Vec3::ZERO, Vec3::new(c, 0.0, -s))
}
fn drz(a: f32) -> Mat3 {
    let (s, c) = a.sin_cos();
    Mat3::from_cols(Vec3::new(-s, c, 0.0), Vec3::new(-c, -s, 0.0), Vec3::ZERO)
}

/// `Rx(angles.x) · Ry(angles.y) · Rz(angles.z)`.
pub fn rotation_from_euler_xyz(angles_rad: Vec3) -> Mat3 {
    rx(angles_rad.x) * ry(angles_rad.y) * rz(angles_rad.z)
}

/// `[dR/drx, dR/dry, dR/drz]` of [`rotation_from_euler_xyz`].
pub fn rotation_from_euler_xyz_jacobian(angles_rad: Vec3) -> [Mat3; 3] {
    let (x, y, z) = (angles_rad.x, angles_rad.y, angles_rad.z);
    [
        drx(x) * ry(y) * rz(z),
        rx(x) * dry(y) * rz(z),
        rx(x) * ry(y) * drz(z),
    ]
}

/// The gradient with respect to the angles of a loss whose gradient with respect to `R`
/// is `d_rotation`: `sum_ij d_rotation_ij * dR_ij/d(angle)`.
pub fn euler_xyz_backward(angles_rad: Vec3, d_rotation: Mat3) -> Vec3 {
    let j = rotation_from_euler_xyz_jacobian(angles_rad);
    let dot = |m: Mat3| {
        m.x_axis.dot(d_rotation.x_axis)
            + m.y_axis.dot(d_rotation.y_axis)
            + m.z_axis.dot(d_rotation.z_axis)
    };
    Vec3::new(dot(j[0]), dot(j[1]), dot(j[2]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_product_of_axis_rotations() {
        let a = Vec3::new(0.3, -0.7, 1.1);
        let r = rotation_from_euler_xyz(a);
        let want =
            Mat3::from_rotation_x(a.x) * Mat3::from_rotation_y(a.y) * Mat3::from_rotation_z(a.z);
        assert!(r.abs_diff_eq(want, 1e-6), "{r:?} != {want:?}");
        assert!((r.determinant() - 1.0).abs() < 1e-5);
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let a = Vec3::new(0.3, -0.7, 1.1);
        let j = rotation_from_euler_xyz_jacobian(a);
        // Central differences, eps 1e-3: truncation ~1e-7, f32 rounding ~1e-4; tolerance 1e-3.
        let eps = 1e-3;
        for (k, axis) in [Vec3::X, Vec3::Y, Vec3::Z].into_iter().enumerate() {
            let fd = (rotation_from_euler_xyz(a + eps * axis)
                - rotation_from_euler_xyz(a - eps * axis))
                * (0.5 / eps);
            assert!(
                fd.abs_diff_eq(j[k], 1e-3),
                "axis {k}: finite difference {fd:?} vs analytic {:?}",
                j[k]
            );
        }
        let d = Mat3::from_cols(
            Vec3::new(0.2, -1.0, 0.5),
            Vec3::new(0.1, 0.3, -0.4),
            Vec3::new(-0.6, 0.9, 0.7),
        );
        let loss = |a: Vec3| {
            let r = rotation_from_euler_xyz(a);
            r.x_axis.dot(d.x_axis) + r.y_axis.dot(d.y_axis) + r.z_axis.dot(d.z_axis)
        };
        let g = euler_xyz_backward(a, d);
        for (k, axis) in [Vec3::X, Vec3::Y, Vec3::Z].into_iter().enumerate() {
            let fd = (loss(a + eps * axis) - loss(a - eps * axis)) / (2.0 * eps);
            assert!(
                (fd - g[k]).abs() < 2e-3,
                "angle {k}: finite difference {fd} vs analytic {}",
                g[k]
            );
        }
    }
}
