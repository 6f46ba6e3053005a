//! Registration of a view that training gave no pose (a test view under per-frame poses), as
//! SfM registers a new image: the 3D points of its SIFT correspondences, in every triplet that
//! holds it, are read off the field along the rays of the triplet's posed training views (the
//! expected point of each ray), and the view's world_from_camera is solved from those 2D-3D
//! matches by PnP inside RANSAC (OpenCV's `solvePnPRansac`), then polished by the epipolar
//! constraint of those correspondences with the posed views ([`polish_view`]). Nothing here
//! trains: the field and the other poses are only read.

use std::collections::BTreeMap;

use glam::{Affine3A, DMat3, DVec3, Vec3};
use opencv::core::{Mat, Point2f, Point3f, Vector};
use opencv::prelude::*;

use super::eval::render_pixels;
use super::polish::{ViewMatch, polish_view, view_matches};
use super::rays::Space;
use super::state::{Setup, TrainState, TripletView, current_poses};
use crate::geom::Pinhole;
use crate::render::batch::{Fields, Sampling};

/// The fewest 2D-3D matches a pose is solved from.
pub const MIN_MATCHES: usize = 6;

/// RANSAC's inlier threshold, pixels.
pub const REPROJECTION_PX: f32 = 2.0;

/// A solved pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Registration {
    /// world_from_camera.
    pub pose: Affine3A,
    /// 2D-3D matches offered to PnP.
    pub matches: usize,
    /// RANSAC's inliers among them.
    pub inliers: usize,
}

/// Why a view was not registered.
#[derive(Debug, thiserror::Error)]
pub enum RegisterError {
    /// Too few correspondences had a 3D point.
    #[error("{found} 2D-3D matches, fewer than the {MIN_MATCHES} PnP needs")]
    TooFewMatches {
        /// Matches with a 3D point.
        found: usize,
    },
    /// No view with a pose shares correspondences with it.
    #[error("no posed view shares a triplet with it")]
    NoPosedAnchor,
    /// OpenCV failed or RANSAC found no consensus.
    #[error("PnP found no pose: {0}")]
    Solver(String),
}

/// world_from_camera of `camera` from world points and their pixels (OpenCV pixel centres),
/// by PnP (EPnP start, then iterative refinement on the inliers) inside RANSAC.
///
/// # Errors
/// With fewer than [`MIN_MATCHES`] pairs, or when RANSAC finds no pose.
pub fn solve_pnp(
    points: &[Vec3],
    pixels: &[[f32; 2]],
    camera: &Pinhole,
) -> Result<Registration, RegisterError> {
    let n = points.len().min(pixels.len());
    if n < MIN_MATCHES {
        return Err(RegisterError::TooFewMatches { found: n });
    }
    let cv = |e: opencv::Error| RegisterError::Solver(e.message);
    let object: Vector<Point3f> = points[..n]
        .iter()
        .map(|p| Point3f::new(p.x, p.y, p.z))
        .collect();
    let image: Vector<Point2f> = pixels[..n]
        .iter()
        .map(|p| Point2f::new(p[0], p[1]))
        .collect();
    let k = [
        [camera.fx, 0.0, camera.cx],
        [0.0, camera.fy, camera.cy],
        [0.0, 0.0, 1.0],
    ];
    let k = Mat::from_slice_2d(&k).map_err(cv)?;
    // The lens distortion, `k1 k2 p1 p2 k3` as OpenCV orders them; none when empty.
    let dist = if camera.is_distorted() {
        Mat::from_slice(&camera.distortion)
            .map_err(cv)?
            .try_clone()
            .map_err(cv)?
    } else {
        Mat::default()
    };
    let (mut rvec, mut tvec, mut inliers) = (Mat::default(), Mat::default(), Mat::default());
    let found = opencv::calib3d::solve_pnp_ransac(
        &object,
        &image,
        &k,
        &dist,
        &mut rvec,
        &mut tvec,
        false,
        1000,
        REPROJECTION_PX,
        0.999,
        &mut inliers,
        opencv::calib3d::SOLVEPNP_EPNP,
    )
    .map_err(cv)?;
    let inliers_n = inliers.rows().max(0) as usize;
    if !found || inliers_n < MIN_MATCHES {
        return Err(RegisterError::Solver(format!(
            "RANSAC kept {inliers_n} of {n} matches"
        )));
    }
    // Refine on the inliers alone (Levenberg-Marquardt on the reprojection error).
    let keep: Vec<usize> = (0..inliers_n)
        .filter_map(|r| inliers.at_2d::<i32>(r as i32, 0).ok())
        .filter_map(|&i| usize::try_from(i).ok())
        .collect();
    let object_in: Vector<Point3f> = keep
        .iter()
        .map(|&i| object.get(i))
        .collect::<Result<_, _>>()
        .map_err(cv)?;
    let image_in: Vector<Point2f> = keep
        .iter()
        .map(|&i| image.get(i))
        .collect::<Result<_, _>>()
        .map_err(cv)?;
    opencv::calib3d::solve_pnp_refine_lm(
        &object_in,
        &image_in,
        &k,
        &dist,
        &mut rvec,
        &mut tvec,
        opencv::core::TermCriteria::new(
            opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
            20,
            f64::from(f32::EPSILON),
        )
        .map_err(cv)?,
    )
    .map_err(cv)?;
    let mut rmat = Mat::default();
    opencv::calib3d::rodrigues(&rvec, &mut rmat, &mut opencv::core::no_array()).map_err(cv)?;
    let (r, t) = rotation_translation(&rmat, &tvec).map_err(cv)?;
    let (r, t) = (r.as_mat3(), t.as_vec3());
    // PnP gives camera_from_world = [R | t].
    let world_from_camera = Affine3A::from_mat3_translation(r.transpose(), -(r.transpose() * t));
    Ok(Registration {
        pose: world_from_camera,
        matches: n,
        inliers: keep.len(),
    })
}

/// OpenCV's 3x3 rotation and 3x1 translation (`f64` matrices, as `solvePnP` after `Rodrigues`
/// and `recoverPose` give them).
///
/// # Errors
/// Where a matrix is smaller or not `f64`.
pub fn rotation_translation(r: &Mat, t: &Mat) -> opencv::Result<(DMat3, DVec3)> {
    let at = |m: &Mat, row: usize, col: usize| m.at_2d::<f64>(row as i32, col as i32).copied();
    let mut cols = [[0.0f64; 3]; 3];
    for (c, col) in cols.iter_mut().enumerate() {
        for (row, v) in col.iter_mut().enumerate() {
            *v = at(r, row, c)?;
        }
    }
    let t = DVec3::new(at(t, 0, 0)?, at(t, 1, 0)?, at(t, 2, 0)?);
    Ok((DMat3::from_cols_array_2d(&cols), t))
}

/// The field's expected world point along the ray of each pixel of `camera` at `pose`:
/// `None` where the ray is transparent or its point lies at infinity.
pub fn field_points(
    fields: Fields<'_>,
    camera: &Pinhole,
    pose: &Affine3A,
    pixels: &[[f32; 2]],
    space: &Space,
    sampling: Sampling,
) -> Vec<Option<Vec3>> {
    render_pixels(fields, camera, pose, pixels, space, sampling)
        .iter()
        .map(|r| r.last().point.and_then(|p| space.unwarp_point(p)))
        .collect()
}

/// Registers every frame of `setup.pose_order` that has no pose in `poses`, in that order,
/// from every triplet of `setup.triplets` that holds it: the correspondences' points come from
/// the triplets' posed training views ([`view_matches`], each pair of pixels once), their
/// pixels from the frame. Solved poses are written into `poses`; each attempt is returned with
/// its frame.
pub fn register_unposed(
    fields: Fields<'_>,
    setup: &Setup,
    sampling: Sampling,
    poses: &mut [Option<Affine3A>],
) -> Vec<(usize, Result<Registration, RegisterError>)> {
    let mut out = Vec::new();
    for (frame, _) in setup.pose_order() {
        if poses[frame].is_some() {
            continue;
        }
        let views: Vec<(&TripletView, usize)> = setup
            .triplets
            .iter()
            .filter_map(|t| t.frames.iter().position(|f| *f == frame).map(|k| (t, k)))
            .collect();
        let matches = view_matches(setup, &views, poses);
        // Each training view's pixels, rendered along its rays at once.
        let mut by_source: BTreeMap<usize, Vec<&ViewMatch>> = BTreeMap::new();
        for m in &matches {
            by_source.entry(m.source).or_default().push(m);
        }
        let (mut world, mut image) = (Vec::new(), Vec::new());
        for (&source, ms) in &by_source {
            let Some(pose) = poses[source] else {
                continue;
            };
            let pixels: Vec<[f32; 2]> = ms.iter().map(|m| m.pixels[1]).collect();
            let camera = &setup.cameras[source];
            let points = field_points(fields, camera, &pose, &pixels, &setup.space, sampling);
            for (p, m) in points.iter().zip(ms) {
                if let Some(p) = p {
                    world.push(*p);
                    image.push(m.pixels[0]);
                }
            }
        }
        let mut result = if by_source.is_empty() {
            Err(RegisterError::NoPosedAnchor)
        } else {
            solve_pnp(&world, &image, &setup.cameras[frame])
        };
        if let Ok(r) = &mut result {
            polish_view(setup, frame, &matches, poses, &mut r.pose);
            poses[frame] = Some(r.pose);
        }
        out.push((frame, result));
    }
    out
}

/// Every camera's pose: training's ([`current_poses`]), then a registration of each frame
/// that leaves unposed (test views under per-frame poses). A view that cannot be registered
/// keeps no pose, with a warning that says why.
pub fn poses_with_registration(
    state: &TrainState,
    fields: Fields<'_>,
    setup: &Setup,
    sampling: Sampling,
) -> Vec<Option<Affine3A>> {
    let mut poses = current_poses(state, setup);
    register_logged(fields, setup, sampling, &mut poses);
    poses
}

/// [`register_unposed`], each attempt logged: a solved pose at debug level, a failure as a
/// warning (the frame keeps no pose).
pub fn register_logged(
    fields: Fields<'_>,
    setup: &Setup,
    sampling: Sampling,
    poses: &mut [Option<Affine3A>],
) {
    for (frame, result) in register_unposed(fields, setup, sampling, poses) {
        match result {
            Ok(r) => log::debug!(
                "camera {frame}: registered by PnP ({} of {} matches inliers)",
                r.inliers,
                r.matches
            ),
            Err(e) => log::warn!("camera {frame}: no pose: {e}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn camera() -> Pinhole {
        Pinhole {
            fx: 90.0,
            fy: 88.0,
            cx: 47.5,
            cy: 35.5,
            width: 96,
            height: 72,
            distortion: Vec::new(),
        }
    }

    /// Through a distorted lens PnP recovers the pose when it models the lens, and is off by
    /// far more when it does not.
    #[test]
    fn pnp_models_the_lens_distortion() {
        let mut cam = camera();
        cam.distortion = vec![-0.2, 0.05, 0.001, -0.002];
        let truth = Affine3A::from_rotation_translation(
            glam::Quat::from_euler(glam::EulerRot::XYZ, 0.02, 0.04, -0.01),
            Vec3::new(-0.2, 0.1, 0.1),
        );
        let mut rng = SplitMix64::new(5);
        let (mut points, mut pixels) = (Vec::new(), Vec::new());
        for _ in 0..80 {
            let p = Vec3::new(
                rng.unit() * 4.0 - 2.0,
                rng.unit() * 3.0 - 1.5,
                2.5 + rng.unit() * 4.0,
            );
            let c = truth.inverse().transform_point3(p);
            let px = cam.pixel(glam::DVec2::new(f64::from(c.x / c.z), f64::from(c.y / c.z)));
            points.push(p);
            pixels.push([px.x as f32, px.y as f32]);
        }
        let error = |camera: &Pinhole| {
            solve_pnp(&points, &pixels, camera).map_or(f64::INFINITY, |r| {
                crate::geom::sim3::rotation_angle_deg(
                    &(crate::geom::affine_f64(&truth).matrix3.transpose()
                        * crate::geom::affine_f64(&r.pose).matrix3),
                )
            })
        };
        let modelled = error(&cam);
        let ignored = error(&camera());
        assert!(
            modelled < 0.02 && ignored > 5.0 * modelled.max(0.02),
            "{modelled} degrees with the lens modelled, {ignored} with it ignored"
        );
    }

    /// PnP recovers a known pose from exact projections, with a fifth of them replaced by
    /// outliers.
    #[test]
    fn pnp_recovers_a_known_pose_despite_outliers() {
        let cam = camera();
        let truth = Affine3A::from_rotation_translation(
            glam::Quat::from_euler(glam::EulerRot::XYZ, 0.03, -0.05, 0.02),
            Vec3::new(0.3, -0.1, 0.05),
        );
        let mut rng = SplitMix64::new(3);
        let (mut points, mut pixels) = (Vec::new(), Vec::new());
        for i in 0..60 {
            let p = Vec3::new(
                rng.unit() * 4.0 - 2.0,
                rng.unit() * 3.0 - 1.5,
                2.0 + rng.unit() * 5.0,
            );
            let c = truth.inverse().transform_point3(p);
            let mut px = [
                (f64::from(c.x / c.z) * cam.fx + cam.cx) as f32,
                (f64::from(c.y / c.z) * cam.fy + cam.cy) as f32,
            ];
            if i % 5 == 0 {
                px = [rng.unit() * 96.0, rng.unit() * 72.0];
            }
            points.push(p);
            pixels.push(px);
        }
        let r = solve_pnp(&points, &pixels, &cam).unwrap();
        let angle = crate::geom::sim3::rotation_angle_deg(
            &(crate::geom::affine_f64(&truth).matrix3.transpose()
                * crate::geom::affine_f64(&r.pose).matrix3),
        );
        let dt = (r.pose.translation - truth.translation).length();
        assert!(
            angle < 0.01 && dt < 1e-3,
            "rotation off by {angle} deg, centre by {dt}"
        );
        assert!(r.inliers >= 48 && r.inliers <= 50, "inliers {}", r.inliers);
    }

    /// Too few points is an error, not a guess.
    #[test]
    fn pnp_refuses_too_few_matches() {
        let e = solve_pnp(&[Vec3::Z; 5], &[[0.0; 2]; 5], &camera()).unwrap_err();
        assert!(
            matches!(e, RegisterError::TooFewMatches { found: 5 }),
            "{e}"
        );
    }
}
