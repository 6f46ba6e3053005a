//! Sim(3) alignment (Umeyama 1991) and the trajectory errors of the evaluation
//! protocol (DESIGN.md §4): ATE as the RMSE (and mean) of camera centres after
//! alignment, as evo's `evo_ape -as`, and rotation errors after alignment.

use glam::{DAffine3, DMat3, DVec3};

/// `p -> scale * rotation * p + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sim3 {
    /// Scale.
    pub scale: f64,
    /// Rotation (proper: det = +1).
    pub rotation: DMat3,
    /// Translation.
    pub translation: DVec3,
}

impl Sim3 {
    /// Applies the transform to a point.
    pub fn transform_point(&self, p: DVec3) -> DVec3 {
        self.scale * (self.rotation * p) + self.translation
    }
}

/// The Sim(3) minimising `sum |dst_i - (s R src_i + t)|^2`; `None` with fewer than 3 points
/// or when `src` has no spread.
pub fn umeyama(src: &[DVec3], dst: &[DVec3]) -> Option<Sim3> {
    let n = src.len();
    if n < 3 || dst.len() != n {
        return None;
    }
    let mean = |v: &[DVec3]| v.iter().copied().sum::<DVec3>() / n as f64;
    let (mu_s, mu_d) = (mean(src), mean(dst));
    let mut cov = nalgebra::Matrix3::<f64>::zeros();
    let mut var_s = 0.0;
    for (s, d) in src.iter().zip(dst) {
        let (xs, xd) = (*s - mu_s, *d - mu_d);
        cov += nalgebra::Vector3::new(xd.x, xd.y, xd.z)
            * nalgebra::Vector3::new(xs.x, xs.y, xs.z).transpose();
        var_s += xs.length_squared();
    }
    cov /= n as f64;
    var_s /= n as f64;
    if var_s <= f64::EPSILON {
        return None;
    }
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut s = nalgebra::Matrix3::<f64>::identity();
    if u.determinant() * v_t.determinant() < 0.0 {
        s[(2, 2)] = -1.0;
    }
    let r = u * s * v_t;
    let scale = (nalgebra::Matrix3::from_diagonal(&svd.singular_values) * s).trace() / var_s;
    let rotation = DMat3::from_cols(
        DVec3::new(r[(0, 0)], r[(1, 0)], r[(2, 0)]),
        DVec3::new(r[(0, 1)], r[(1, 1)], r[(2, 1)]),
        DVec3::new(r[(0, 2)], r[(1, 2)], r[(2, 2)]),
    );
    let translation = mu_d - scale * (rotation * mu_s);
    Some(Sim3 {
        scale,
        rotation,
        translation,
    })
}

/// Trajectory errors of estimated poses against reference poses, paired by index.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryError {
    /// The Sim(3) taking estimated centres onto the reference.
    pub alignment: Sim3,
    /// RMSE of the aligned camera centres (evo's APE translation RMSE with `-as`).
    pub ate_rmse: f64,
    /// Mean of the aligned centre errors.
    pub ate_mean: f64,
    /// Per camera, the angle in degrees between the reference rotation and the aligned estimate.
    pub rotation_error_deg: Vec<f64>,
}

/// Aligns the estimated camera centres to the reference ones with [`umeyama`] and measures
/// the errors; `None` when fewer than 3 poses or the estimated centres have no spread.
pub fn trajectory_error(reference: &[DAffine3], estimate: &[DAffine3]) -> Option<TrajectoryError> {
    let centres =
        |poses: &[DAffine3]| -> Vec<DVec3> { poses.iter().map(|p| p.translation).collect() };
    let (r, e) = (centres(reference), centres(estimate));
    let alignment = umeyama(&e, &r)?;
    let errors: Vec<f64> = e
        .iter()
        .zip(&r)
        .map(|(e, r)| (alignment.transform_point(*e) - *r).length())
        .collect();
    let n = errors.len() as f64;
    let ate_rmse = (errors.iter().map(|d| d * d).sum::<f64>() / n).sqrt();
    let ate_mean = errors.iter().sum::<f64>() / n;
    let rotation_error_deg = reference
        .iter()
        .zip(estimate)
        .map(|(r, e)| rotation_angle_deg(&(r.matrix3.transpose() * alignment.rotation * e.matrix3)))
        .collect();
    Some(TrajectoryError {
        alignment,
        ate_rmse,
        ate_mean,
        rotation_error_deg,
    })
}

/// Relative pose error between consecutive cameras (index order), after the scale of
/// [`trajectory_error`]'s alignment: for each pair `(i, i + 1)`, the error of the estimated
/// relative motion against the reference's, `RPE_t = |dt_ref - s dt_est|` (in the reference's
/// frame of camera `i`) and `RPE_R = angle(dR_ref^T dR_est)` in degrees.
#[derive(Debug, Clone, PartialEq)]
pub struct RelativeError {
    /// RMSE of the translation errors.
    pub translation_rmse: f64,
    /// Mean rotation error, degrees.
    pub rotation_mean_deg: f64,
}

/// The angle of rotation `m`, degrees.
pub fn rotation_angle_deg(m: &DMat3) -> f64 {
    ((m.x_axis.x + m.y_axis.y + m.z_axis.z - 1.0) / 2.0)
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

/// The [`RelativeError`] of `estimate` against `reference`; `None` when they cannot be
/// aligned or have fewer than two poses.
pub fn relative_pose_error(reference: &[DAffine3], estimate: &[DAffine3]) -> Option<RelativeError> {
    let te = trajectory_error(reference, estimate)?;
    let s = te.alignment.scale;
    let n = reference.len().min(estimate.len());
    if n < 2 {
        return None;
    }
    let (mut t2, mut r) = (0.0, 0.0);
    for i in 0..n - 1 {
        let rel = |p: &[DAffine3]| p[i].inverse() * p[i + 1];
        let (a, b) = (rel(reference), rel(estimate));
        t2 += (a.translation - s * b.translation).length_squared();
        r += rotation_angle_deg(&(a.matrix3.transpose() * b.matrix3));
    }
    let m = (n - 1) as f64;
    Some(RelativeError {
        translation_rmse: (t2 / m).sqrt(),
        rotation_mean_deg: r / m,
    })
}

/// The camera path's extent: the largest distance between two of `centres`.
pub fn path_extent(centres: &[DVec3]) -> f64 {
    centres
        .iter()
        .flat_map(|a| centres.iter().map(move |b| a.distance(*b)))
        .fold(0.0, f64::max)
}

/// Whether camera `k` is a training camera: not marked in `is_test` (missing entries count as
/// training cameras).
fn is_training(is_test: &[bool], k: usize) -> bool {
    !is_test.get(k).copied().unwrap_or(false)
}

/// Every pose error of a set of cameras against reference poses (the evaluation protocol's
/// table, DESIGN.md §4). The Sim(3) is fitted to the training cameras that have both poses,
/// and the trajectory figures (ATE, rotation, RPE) are theirs, as BARF's protocol and evo's
/// ATE of the optimised trajectory: the held-out views' poses come from another procedure
/// (a pose-net forward pass, or a registration against the field), which must not move the
/// alignment of the others. Every matched camera, test views included, is then measured
/// under that alignment.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseErrors {
    /// The cameras that have both poses, in index order.
    pub cameras: Vec<usize>,
    /// ATE, alignment and rotation errors over the training cameras of [`Self::cameras`].
    pub trajectory: TrajectoryError,
    /// Per camera of [`Self::cameras`], the aligned centre's distance to the reference's.
    pub position_error: Vec<f64>,
    /// Per camera of [`Self::cameras`], the rotation error after the alignment, degrees.
    pub rotation_error_deg: Vec<f64>,
    /// Per camera of [`Self::cameras`], the aligned estimate.
    pub aligned: Vec<DAffine3>,
    /// RPE over consecutive training cameras of [`Self::cameras`].
    pub relative: Option<RelativeError>,
}

/// The [`PoseErrors`] of `estimate` against `reference` (camera by camera; `None` where a
/// camera has no pose), with `is_test[k]` for the held-out views (missing entries: training
/// cameras); `None` when the training cameras cannot be aligned (fewer than 3).
pub fn pose_errors(
    reference: &[Option<DAffine3>],
    estimate: &[Option<DAffine3>],
    is_test: &[bool],
) -> Option<PoseErrors> {
    let (mut cameras, mut r, mut e) = (Vec::new(), Vec::new(), Vec::new());
    for (k, (rp, ep)) in reference.iter().zip(estimate).enumerate() {
        if let (Some(rp), Some(ep)) = (rp, ep) {
            cameras.push(k);
            r.push(*rp);
            e.push(*ep);
        }
    }
    let pick = |poses: &[DAffine3]| -> Vec<DAffine3> {
        cameras
            .iter()
            .zip(poses)
            .filter(|(k, _)| is_training(is_test, **k))
            .map(|(_, p)| *p)
            .collect()
    };
    let (r_train, e_train) = (pick(&r), pick(&e));
    let trajectory = trajectory_error(&r_train, &e_train)?;
    let a = &trajectory.alignment;
    let aligned: Vec<DAffine3> = e
        .iter()
        .map(|p| {
            DAffine3::from_mat3_translation(
                a.rotation * p.matrix3,
                a.transform_point(p.translation),
            )
        })
        .collect();
    let position_error = aligned
        .iter()
        .zip(&r)
        .map(|(p, rp)| p.translation.distance(rp.translation))
        .collect();
    let rotation_error_deg = aligned
        .iter()
        .zip(&r)
        .map(|(p, rp)| rotation_angle_deg(&(rp.matrix3.transpose() * p.matrix3)))
        .collect();
    Some(PoseErrors {
        cameras,
        relative: relative_pose_error(&r_train, &e_train),
        trajectory,
        position_error,
        rotation_error_deg,
        aligned,
    })
}

/// The mean rotation error of the training cameras other than `anchor`, with no alignment:
/// the reference poses are re-expressed in `anchor`'s camera frame, which is the estimate's
/// world frame (the method's reference camera). Where the camera path is near-planar, the
/// rotation of [`pose_errors`]' alignment, fitted to the centres alone, is poorly determined
/// and tilts every aligned camera by the same angle; this measure has no such term. `None`
/// without the anchor's reference pose or another training camera.
pub fn anchored_rotation_error(
    reference: &[Option<DAffine3>],
    estimate: &[Option<DAffine3>],
    anchor: usize,
    is_test: &[bool],
) -> Option<f64> {
    let r0 = (*reference.get(anchor)?)?;
    let errors: Vec<f64> = reference
        .iter()
        .zip(estimate)
        .enumerate()
        .filter(|(k, _)| *k != anchor && is_training(is_test, *k))
        .filter_map(|(_, (r, e))| {
            let (r, e) = ((*r)?, (*e)?);
            let rel = r0.matrix3.transpose() * r.matrix3;
            Some(rotation_angle_deg(&(rel.transpose() * e.matrix3)))
        })
        .collect();
    (!errors.is_empty()).then(|| errors.iter().sum::<f64>() / errors.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DQuat;

    /// A similar copy of the reference, with a camera missing on each side: only the cameras
    /// with both poses count, and every training camera's error is zero.
    #[test]
    fn pose_errors_match_cameras_and_vanish_for_a_similar_copy() {
        let sim = Sim3 {
            scale: 0.3,
            rotation: DMat3::from_quat(DQuat::from_euler(glam::EulerRot::XYZ, 0.2, -0.4, 1.0)),
            translation: DVec3::new(1.0, -2.0, 0.5),
        };
        let reference: Vec<Option<DAffine3>> = (0..6)
            .map(|i| {
                let t = f64::from(i);
                let rot = DQuat::from_euler(glam::EulerRot::YXZ, 0.1 * t, 0.05 * t, 0.0);
                Some(DAffine3::from_rotation_translation(
                    rot,
                    DVec3::new(t, 0.3 * t * t, 0.1 * t),
                ))
            })
            .collect();
        // estimate = sim^-1 applied to the reference.
        let inv_rot = sim.rotation.transpose();
        let mut estimate: Vec<Option<DAffine3>> = reference
            .iter()
            .map(|p| {
                p.map(|p| {
                    DAffine3::from_mat3_translation(
                        inv_rot * p.matrix3,
                        inv_rot * (p.translation - sim.translation) / sim.scale,
                    )
                })
            })
            .collect();
        let mut reference = reference;
        reference[1] = None;
        estimate[4] = None;
        // Camera 3 is a test view, badly placed: the alignment of the others ignores it, and
        // it is measured under theirs (5 units in the estimate's frame, 1.5 in the reference's).
        let off = estimate[3].unwrap_or_else(|| panic!("posed"));
        estimate[3] = Some(DAffine3::from_mat3_translation(
            off.matrix3,
            off.translation + DVec3::new(5.0, 0.0, 0.0),
        ));
        let is_test = [false, false, false, true];
        let pe =
            pose_errors(&reference, &estimate, &is_test).unwrap_or_else(|| panic!("no alignment"));
        assert_eq!(pe.cameras, vec![0, 2, 3, 5]);
        assert!(pe.trajectory.ate_rmse < 1e-9, "{pe:?}");
        assert_eq!(pe.trajectory.rotation_error_deg.len(), 3);
        let pos = &pe.position_error;
        assert!((pos[2] - 1.5).abs() < 1e-9, "{pe:?}");
        assert!([pos[0], pos[1], pos[3]].iter().all(|e| *e < 1e-9), "{pe:?}");
        assert!(pe.rotation_error_deg.iter().all(|e| *e < 1e-5), "{pe:?}");
        let rpe = pe.relative.unwrap_or_else(|| panic!("no RPE"));
        assert!(
            rpe.translation_rmse < 1e-9 && rpe.rotation_mean_deg < 1e-5,
            "{rpe:?}"
        );
        for (a, k) in pe.aligned.iter().zip(&pe.cameras).filter(|(_, k)| **k != 3) {
            let r = reference[*k].unwrap_or_else(|| panic!("matched"));
            assert!((a.translation - r.translation).length() < 1e-9);
        }
    }

    /// Estimates that equal the reference re-expressed in camera 1's frame, except camera 2
    /// turned by 2 degrees and test view 3 by 30: the mean over cameras 0 and 2 is 1 degree.
    #[test]
    fn anchored_rotation_error_needs_no_alignment_and_skips_test_views() {
        let pose = |yaw: f64, x: f64| {
            Some(DAffine3::from_rotation_translation(
                DQuat::from_rotation_y(yaw.to_radians()),
                DVec3::new(x, 0.5, 0.0),
            ))
        };
        let reference = [
            pose(10.0, 0.0),
            pose(20.0, 1.0),
            pose(30.0, 2.0),
            pose(40.0, 3.0),
        ];
        let r1 = reference[1].unwrap_or_else(|| panic!("posed"));
        let mut estimate: Vec<Option<DAffine3>> = reference
            .iter()
            .map(|r| r.map(|r| r1.inverse() * r))
            .collect();
        let turn = |p: Option<DAffine3>, deg: f64| {
            p.map(|p| DAffine3::from_quat(DQuat::from_rotation_x(deg.to_radians())) * p)
        };
        estimate[2] = turn(estimate[2], 2.0);
        estimate[3] = turn(estimate[3], 30.0);
        let is_test = [false, false, false, true];
        let e = anchored_rotation_error(&reference, &estimate, 1, &is_test);
        assert!(e.is_some_and(|e| (e - 1.0).abs() < 1e-9), "{e:?}");
    }

    #[test]
    fn recovers_a_known_similarity_exactly() {
        let src: Vec<DVec3> = (0..8)
            .map(|i| {
                DVec3::new(
                    f64::from(i).sin() * 3.0,
                    f64::from(i) * 0.7,
                    f64::from(i * i) * 0.1,
                )
            })
            .collect();
        let rot = DQuat::from_euler(glam::EulerRot::XYZ, 0.4, -1.1, 2.0);
        let truth = Sim3 {
            scale: 3.5,
            rotation: DMat3::from_quat(rot),
            translation: DVec3::new(-1.0, 4.0, 0.5),
        };
        let dst: Vec<DVec3> = src.iter().map(|p| truth.transform_point(*p)).collect();
        let got = umeyama(&src, &dst).unwrap_or_else(|| panic!("no alignment"));
        assert!((got.scale - 3.5).abs() < 1e-10, "{got:?}");
        assert!(got.rotation.abs_diff_eq(truth.rotation, 1e-10), "{got:?}");
        assert!(
            got.translation.abs_diff_eq(truth.translation, 1e-9),
            "{got:?}"
        );
    }

    #[test]
    fn degenerate_input_gives_none() {
        let p = vec![DVec3::ONE; 4];
        assert!(umeyama(&p, &p).is_none());
        assert!(umeyama(&p[..2], &p[..2]).is_none());
    }

    #[test]
    fn relative_error_is_zero_under_a_similarity_and_sees_a_bad_step() {
        let poses: Vec<DAffine3> = (0..6)
            .map(|i| {
                let a = f64::from(i) * 0.1;
                DAffine3::from_rotation_translation(
                    DQuat::from_euler(glam::EulerRot::XYZ, a, -0.5 * a, 0.2),
                    DVec3::new(a.sin() * 2.0, a, 0.3 * a * a),
                )
            })
            .collect();
        let g = DAffine3::from_rotation_translation(
            DQuat::from_euler(glam::EulerRot::XYZ, 0.3, 1.0, -0.4),
            DVec3::new(1.0, 2.0, 3.0),
        );
        let s = 0.5;
        // A similarity of the world: x' = s R x + t, camera rotations R' = R R_i.
        let moved: Vec<DAffine3> = poses
            .iter()
            .map(|p| {
                DAffine3::from_mat3_translation(
                    g.matrix3 * p.matrix3,
                    s * (g.matrix3 * p.translation) + g.translation,
                )
            })
            .collect();
        let e = relative_pose_error(&poses, &moved).unwrap_or_else(|| panic!("no error"));
        assert!(
            e.translation_rmse < 1e-9 && e.rotation_mean_deg < 1e-5,
            "{e:?}"
        );
        let mut bad = moved.clone();
        bad[3].matrix3 *= DMat3::from_rotation_z(0.1);
        let e = relative_pose_error(&poses, &bad).unwrap_or_else(|| panic!("no error"));
        // Two relative motions touch camera 3, each off by 0.1 rad.
        assert!(
            (e.rotation_mean_deg - 2.0 * 0.1f64.to_degrees() / 5.0).abs() < 1e-6,
            "{e:?}"
        );
    }
}
