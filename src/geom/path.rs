//! Camera paths for novel-view videos, built from a run's predicted poses (OpenCV axes,
//! `world_from_camera`): [`interpolate`] runs through the poses in order, [`spiral`]
//! circles the mean camera while looking at a focus point in front of it (as LLFF's
//! `render_path_spiral`).

use glam::{Affine3A, Mat3, Quat, Vec3};

/// `frames` poses along the polyline through `keys` (centres interpolated linearly,
/// rotations by slerp), with `keys[0]` first and the last key last.
pub fn interpolate(keys: &[Affine3A], frames: usize) -> Vec<Affine3A> {
    if keys.len() < 2 || frames < 2 {
        return keys.iter().take(frames).copied().collect();
    }
    let segments = (keys.len() - 1) as f32;
    (0..frames)
        .map(|f| {
            let s = f as f32 / (frames - 1) as f32 * segments;
            let i = (s.floor() as usize).min(keys.len() - 2);
            let u = s - i as f32;
            let (a, b) = (&keys[i], &keys[i + 1]);
            let qa = Quat::from_mat3a(&a.matrix3);
            let mut qb = Quat::from_mat3a(&b.matrix3);
            if qa.dot(qb) < 0.0 {
                qb = -qb;
            }
            let c = Vec3::from(a.translation).lerp(Vec3::from(b.translation), u);
            Affine3A::from_rotation_translation(qa.slerp(qb, u).normalize(), c)
        })
        .collect()
}

/// The mean pose of `poses`: the mean centre and the mean rotation (the mean of the
/// quaternions, on one hemisphere, normalised).
pub fn mean_pose(poses: &[Affine3A]) -> Affine3A {
    let n = poses.len().max(1) as f32;
    let c = poses
        .iter()
        .map(|p| Vec3::from(p.translation))
        .sum::<Vec3>()
        / n;
    let q0 = poses
        .first()
        .map_or(Quat::IDENTITY, |p| Quat::from_mat3a(&p.matrix3));
    let q = poses
        .iter()
        .map(|p| {
            let q = Quat::from_mat3a(&p.matrix3);
            if q.dot(q0) < 0.0 { -q } else { q }
        })
        .fold(Quat::from_xyzw(0.0, 0.0, 0.0, 0.0), |a, b| a + b);
    let q = if q.length() > 0.0 {
        q.normalize()
    } else {
        Quat::IDENTITY
    };
    Affine3A::from_rotation_translation(q, c)
}

/// A pose at `centre` whose +z axis looks at `target` and whose +y axis is as close as
/// possible to `down` (OpenCV axes).
pub fn look_at(centre: Vec3, target: Vec3, down: Vec3) -> Affine3A {
    let z = (target - centre).normalize_or(Vec3::Z);
    let x = down.cross(z).normalize_or(Vec3::X);
    let y = z.cross(x);
    Affine3A::from_mat3_translation(Mat3::from_cols(x, y, z), centre)
}

/// `frames` poses on an ellipse around the mean camera of `poses`, in its image plane,
/// with radii the 90th percentile of the cameras' offsets along its x and y axes (a small
/// forward bob of a fifth of the mean radius), each looking at the point `focus` in front
/// of the mean camera, along its viewing axis.
pub fn spiral(poses: &[Affine3A], focus: f32, frames: usize) -> Vec<Affine3A> {
    let mean = mean_pose(poses);
    let r = Mat3::from(mean.matrix3);
    let c = Vec3::from(mean.translation);
    let local: Vec<Vec3> = poses
        .iter()
        .map(|p| r.transpose() * (Vec3::from(p.translation) - c))
        .collect();
    let pct = |axis: usize| {
        let mut v: Vec<f32> = local.iter().map(|p| p[axis].abs()).collect();
        v.sort_by(f32::total_cmp);
        v.get(((v.len() as f32 - 1.0) * 0.9).round() as usize)
            .copied()
            .unwrap_or(0.0)
    };
    let (rx, ry) = (pct(0), pct(1));
    let rz = 0.2 * 0.5 * (rx + ry);
    let target = c + r * Vec3::new(0.0, 0.0, focus);
    (0..frames)
        .map(|f| {
            let a = std::f32::consts::TAU * f as f32 / frames.max(1) as f32;
            let offset = Vec3::new(rx * a.cos(), ry * a.sin(), rz * (0.5 * a).sin());
            look_at(c + r * offset, target, r.y_axis)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(i: usize) -> Affine3A {
        let t = i as f32;
        Affine3A::from_rotation_translation(
            Quat::from_euler(glam::EulerRot::XYZ, 0.05 * t, -0.1 * t, 0.02 * t),
            Vec3::new(0.3 * t, -0.1 * t, 0.05 * t * t),
        )
    }

    #[test]
    fn interpolation_runs_through_the_keys() {
        let keys: Vec<Affine3A> = (0..4).map(key).collect();
        let path = interpolate(&keys, 7);
        assert_eq!(path.len(), 7);
        // Frames 0, 2, 4, 6 fall on keys 0..3.
        for (f, k) in [(0, 0), (2, 1), (4, 2), (6, 3)] {
            assert!(
                path[f].abs_diff_eq(keys[k], 1e-5),
                "frame {f}: {:?} vs key {k}: {:?}",
                path[f],
                keys[k]
            );
        }
        // A frame between keys: its centre is the midpoint.
        let mid = (Vec3::from(keys[0].translation) + Vec3::from(keys[1].translation)) / 2.0;
        assert!(Vec3::from(path[1].translation).abs_diff_eq(mid, 1e-5));
    }

    #[test]
    fn spiral_poses_look_at_the_focus_and_are_rotations() {
        let keys: Vec<Affine3A> = (0..5).map(key).collect();
        let mean = mean_pose(&keys);
        let focus = 4.0;
        let target = Vec3::from(mean.translation) + Vec3::from(mean.matrix3.z_axis) * focus;
        for p in spiral(&keys, focus, 12) {
            let m = Mat3::from(p.matrix3);
            assert!((m.transpose() * m).abs_diff_eq(Mat3::IDENTITY, 1e-5));
            assert!((m.determinant() - 1.0).abs() < 1e-5);
            let to_target = (target - Vec3::from(p.translation)).normalize_or_zero();
            assert!(m.z_axis.dot(to_target) > 0.9999, "{:?}", m.z_axis);
            // The camera's down axis stays near the mean camera's.
            assert!(m.y_axis.dot(Vec3::from(mean.matrix3.y_axis)) > 0.9);
        }
    }
}
