//! Bundle adjustment: Levenberg-Marquardt over camera poses and 3D points, minimising the Huber
//! loss of the reprojection errors in pixels. The points are eliminated by the Schur
//! complement, and the reduced camera system (six unknowns a free camera, a few dozen cameras)
//! is solved densely by Cholesky.
//!
//! The fixed cameras hold the world's frame; its scale is free (no residual sees it), and the
//! damping keeps the step from moving it far.

use glam::{DAffine3, DMat3, DVec2, DVec3};
use nalgebra::{DMatrix, DVector, Matrix3, SMatrix, Vector3};

type Mat2x6 = SMatrix<f64, 2, 6>;
type Mat2x3 = SMatrix<f64, 2, 3>;
type Mat6 = SMatrix<f64, 6, 6>;
type Mat6x3 = SMatrix<f64, 6, 3>;
type Vec6 = SMatrix<f64, 6, 1>;

/// One camera's view of one point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// The camera.
    pub camera: usize,
    /// The point.
    pub point: usize,
    /// Normalised image coordinates: the camera-frame point's `(x / z, y / z)`.
    pub xy: DVec2,
    /// Pixels per normalised unit (the camera's focal length): the residual's scale.
    pub focal: f64,
}

/// How a solve runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BundleOptions {
    /// Where the Huber loss turns from quadratic to linear, pixels.
    pub huber_px: f64,
    /// The most Levenberg-Marquardt iterations (accepted or not).
    pub max_iterations: usize,
}

impl Default for BundleOptions {
    fn default() -> Self {
        Self {
            huber_px: 1.0,
            max_iterations: 200,
        }
    }
}

/// What a solve did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BundleReport {
    /// The observations.
    pub observations: usize,
    /// RMS reprojection error in pixels at the start.
    pub rms_px_before: f64,
    /// RMS reprojection error in pixels at the end.
    pub rms_px_after: f64,
    /// Accepted steps.
    pub steps: usize,
}

/// A point in front of a camera nearer than this (camera-frame z) counts as behind it.
const MIN_DEPTH: f64 = 1e-9;
/// The error charged to an observation of a point behind its camera, pixels.
const BEHIND_PX: f64 = 1e3;
/// The smallest damping, relative to the system's diagonal (one scale of the world is free,
/// and an undamped system is singular along it).
const MIN_LAMBDA: f64 = 1e-6;

/// A camera as `camera_from_world`: `x_c = r x + t`.
#[derive(Debug, Clone, Copy)]
struct View {
    r: DMat3,
    t: DVec3,
}

impl View {
    fn of(world_from_camera: &DAffine3) -> Self {
        let r = world_from_camera.matrix3.transpose();
        Self {
            r,
            t: -(r * world_from_camera.translation),
        }
    }

    fn world_from_camera(&self) -> DAffine3 {
        let r = self.r.transpose();
        DAffine3::from_mat3_translation(r, -(r * self.t))
    }

    /// Turned by `exp(w)` and moved by `v` in the camera's frame: `x_c' = exp(w) x_c + v`.
    fn moved(&self, d: &Vec6) -> Self {
        let w = DVec3::new(d[0], d[1], d[2]);
        let turn = super::rotation_from_vector(w);
        Self {
            r: turn * self.r,
            t: turn * self.t + DVec3::new(d[3], d[4], d[5]),
        }
    }
}

/// The reprojection error of `o` in pixels, with its Jacobians with respect to the camera's
/// step (`w`, `v` of [`View::moved`]) and the point; `None` where the point is behind the
/// camera.
fn residual(view: &View, point: DVec3, o: &Observation) -> Option<(DVec2, Mat2x6, Mat2x3)> {
    let x = view.r * point + view.t;
    if x.z < MIN_DEPTH {
        return None;
    }
    let (iz, f) = (1.0 / x.z, o.focal);
    let e = f * (DVec2::new(x.x * iz, x.y * iz) - o.xy);
    let dpi = Mat2x3::new(
        f * iz,
        0.0,
        -f * x.x * iz * iz,
        0.0,
        f * iz,
        -f * x.y * iz * iz,
    );
    // d x_c / d w = -[x_c]_x, d x_c / d v = I.
    let minus_skew = Matrix3::new(0.0, x.z, -x.y, -x.z, 0.0, x.x, x.y, -x.x, 0.0);
    let mut jc = Mat2x6::zeros();
    jc.fixed_view_mut::<2, 3>(0, 0)
        .copy_from(&(dpi * minus_skew));
    jc.fixed_view_mut::<2, 3>(0, 3).copy_from(&dpi);
    let r = &view.r;
    let rot = Matrix3::new(
        r.x_axis.x, r.y_axis.x, r.z_axis.x, r.x_axis.y, r.y_axis.y, r.z_axis.y, r.x_axis.z,
        r.y_axis.z, r.z_axis.z,
    );
    Some((e, jc, dpi * rot))
}

/// The Huber loss of an error of length `e` (`e^2` within `d`, `2 d e - d^2` beyond) and its
/// IRLS weight.
fn huber(e: f64, d: f64) -> (f64, f64) {
    if e <= d {
        (e * e, 1.0)
    } else {
        (2.0 * d * e - d * d, d / e)
    }
}

/// The total Huber loss and the sum of squared errors.
fn cost(views: &[View], points: &[DVec3], observations: &[Observation], d: f64) -> (f64, f64) {
    observations.iter().fold((0.0, 0.0), |(c, s), o| {
        let e = residual(&views[o.camera], points[o.point], o)
            .map_or(BEHIND_PX, |(e, _, _)| e.length());
        (c + huber(e, d).0, s + e * e)
    })
}

/// Each observation's reprojection error in pixels at the poses `world_from_camera` and the
/// points ([`f64::INFINITY`] behind its camera).
pub fn reprojection_errors(
    world_from_camera: &[DAffine3],
    points: &[DVec3],
    observations: &[Observation],
) -> Vec<f64> {
    let views: Vec<View> = world_from_camera.iter().map(View::of).collect();
    observations
        .iter()
        .map(|o| {
            residual(&views[o.camera], points[o.point], o)
                .map_or(f64::INFINITY, |(e, _, _)| e.length())
        })
        .collect()
}

/// Moves the cameras not `fixed` and every point to lower the Huber loss of the reprojection
/// errors of `observations`. Each observation's camera and point must index into
/// `world_from_camera` and `points`.
pub fn bundle_adjust(
    world_from_camera: &mut [DAffine3],
    fixed: &[bool],
    points: &mut [DVec3],
    observations: &[Observation],
    options: &BundleOptions,
) -> BundleReport {
    let d = options.huber_px;
    let mut views: Vec<View> = world_from_camera.iter().map(View::of).collect();
    // The free cameras' places in the reduced system.
    let mut slot = vec![None; views.len()];
    let mut free = 0;
    for (k, s) in slot.iter_mut().enumerate() {
        if !fixed.get(k).copied().unwrap_or(false) {
            *s = Some(free);
            free += 1;
        }
    }
    // Each point's observations.
    let mut by_point: Vec<Vec<usize>> = vec![Vec::new(); points.len()];
    for (i, o) in observations.iter().enumerate() {
        by_point[o.point].push(i);
    }
    let n = observations.len().max(1) as f64;
    let (mut current, squares) = cost(&views, points, observations, d);
    let rms_px_before = (squares / n).sqrt();
    let mut rms = rms_px_before;
    let mut lambda: f64 = 1e-3;
    let mut steps = 0;
    for _ in 0..options.max_iterations {
        // Normal equations: camera blocks u, point blocks v, cross terms per observation.
        let mut u = vec![Mat6::zeros(); free];
        let mut gc = vec![Vec6::zeros(); free];
        let mut v = vec![Matrix3::<f64>::zeros(); points.len()];
        let mut gp = vec![Vector3::<f64>::zeros(); points.len()];
        let mut cross = vec![Mat6x3::zeros(); observations.len()];
        for (i, o) in observations.iter().enumerate() {
            let Some((e, jc, jp)) = residual(&views[o.camera], points[o.point], o) else {
                continue;
            };
            let w = huber(e.length(), d).1;
            let e = nalgebra::Vector2::new(e.x, e.y);
            v[o.point] += w * jp.transpose() * jp;
            gp[o.point] += w * jp.transpose() * e;
            if let Some(c) = slot[o.camera] {
                u[c] += w * jc.transpose() * jc;
                gc[c] += w * jc.transpose() * e;
                cross[i] = w * jc.transpose() * jp;
            }
        }
        // Some(converged) once a step is accepted.
        let mut accepted = None;
        while accepted.is_none() && lambda < 1e12 {
            let damp = 1.0 + lambda.max(MIN_LAMBDA);
            let mut s = DMatrix::<f64>::zeros(6 * free, 6 * free);
            let mut b = DVector::<f64>::zeros(6 * free);
            for c in 0..free {
                let mut block = u[c];
                for k in 0..6 {
                    block[(k, k)] = block[(k, k)] * damp + 1e-12;
                }
                s.fixed_view_mut::<6, 6>(6 * c, 6 * c).copy_from(&block);
                b.fixed_rows_mut::<6>(6 * c).copy_from(&gc[c]);
            }
            let mut inverse = vec![None; points.len()];
            for (j, obs) in by_point.iter().enumerate() {
                let mut vj = v[j];
                for k in 0..3 {
                    vj[(k, k)] = vj[(k, k)] * damp + 1e-12;
                }
                let Some(vi) = vj.try_inverse() else {
                    continue;
                };
                inverse[j] = Some(vi);
                for &a in obs {
                    let Some(ca) = slot[observations[a].camera] else {
                        continue;
                    };
                    let wv = cross[a] * vi;
                    let mut rows = b.fixed_rows_mut::<6>(6 * ca);
                    rows -= wv * gp[j];
                    for &bb in obs {
                        let Some(cb) = slot[observations[bb].camera] else {
                            continue;
                        };
                        let mut block = s.fixed_view_mut::<6, 6>(6 * ca, 6 * cb);
                        block -= wv * cross[bb].transpose();
                    }
                }
            }
            let Some(chol) = s.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let dc = -chol.solve(&b);
            let trial: Vec<View> = views
                .iter()
                .enumerate()
                .map(|(k, view)| match slot[k] {
                    Some(c) => view.moved(&dc.fixed_rows::<6>(6 * c).into_owned()),
                    None => *view,
                })
                .collect();
            let moved: Vec<DVec3> = points
                .iter()
                .enumerate()
                .map(|(j, p)| {
                    let Some(vi) = inverse[j] else {
                        return *p;
                    };
                    let mut rhs = gp[j];
                    for &a in &by_point[j] {
                        if let Some(ca) = slot[observations[a].camera] {
                            rhs += cross[a].transpose() * dc.fixed_rows::<6>(6 * ca);
                        }
                    }
                    let dp = -(vi * rhs);
                    *p + DVec3::new(dp[0], dp[1], dp[2])
                })
                .collect();
            let (next, squares) = cost(&trial, &moved, observations, d);
            if next < current {
                accepted = Some(current - next <= 1e-9 * current);
                views = trial;
                points.copy_from_slice(&moved);
                current = next;
                rms = (squares / n).sqrt();
                lambda = (lambda / 3.0).max(MIN_LAMBDA);
                steps += 1;
            } else {
                lambda *= 4.0;
            }
        }
        if accepted != Some(false) {
            break;
        }
    }
    for (pose, view) in world_from_camera.iter_mut().zip(&views) {
        *pose = view.world_from_camera();
    }
    BundleReport {
        observations: observations.len(),
        rms_px_before,
        rms_px_after: rms,
        steps,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::sim3::rotation_angle_deg;

    /// A ring of cameras looking at a cloud of points near the origin.
    fn scene() -> (Vec<DAffine3>, Vec<DVec3>, Vec<Observation>) {
        let cameras: Vec<DAffine3> = (0..5)
            .map(|k| {
                let a = (k as f64 - 2.0) * 0.25;
                let centre = DVec3::new(3.0 * a.sin(), 0.2 * k as f64 - 0.4, -3.0 * a.cos());
                // Look at the origin: the camera's +z towards it, +y roughly down.
                let z = (-centre).normalize();
                let x = DVec3::Y.cross(z).normalize();
                let y = z.cross(x);
                DAffine3::from_mat3_translation(DMat3::from_cols(x, y, z), centre)
            })
            .collect();
        let points: Vec<DVec3> = (0..60)
            .map(|i| {
                let f = i as f64;
                DVec3::new(
                    (f * 0.37).sin(),
                    (f * 0.71).cos() * 0.8,
                    (f * 1.13).sin() * 0.6,
                )
            })
            .collect();
        let mut observations = Vec::new();
        for (c, pose) in cameras.iter().enumerate() {
            let view = View::of(pose);
            for (p, x) in points.iter().enumerate() {
                let xc = view.r * *x + view.t;
                observations.push(Observation {
                    camera: c,
                    point: p,
                    xy: DVec2::new(xc.x / xc.z, xc.y / xc.z),
                    focal: 400.0,
                });
            }
        }
        (cameras, points, observations)
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let (cameras, points, observations) = scene();
        let o = Observation {
            xy: observations[7].xy + DVec2::new(0.01, -0.02),
            ..observations[7]
        };
        let view = View::of(&cameras[o.camera]);
        let point = points[o.point] + DVec3::new(0.05, -0.03, 0.02);
        let (_, jc, jp) = residual(&view, point, &o).expect("in front");
        let h = 1e-6;
        for k in 0..6 {
            let mut d = Vec6::zeros();
            d[k] = h;
            let plus = residual(&view.moved(&d), point, &o).expect("in front").0;
            d[k] = -h;
            let minus = residual(&view.moved(&d), point, &o).expect("in front").0;
            let fd = (plus - minus) / (2.0 * h);
            for r in 0..2 {
                let a = jc[(r, k)];
                assert!(
                    (fd[r] - a).abs() <= 1e-5 * (1.0 + a.abs()),
                    "camera step {k}, row {r}: finite difference {} vs analytic {a}",
                    fd[r]
                );
            }
        }
        for k in 0..3 {
            let mut step = DVec3::ZERO;
            step[k] = h;
            let plus = residual(&view, point + step, &o).expect("in front").0;
            let minus = residual(&view, point - step, &o).expect("in front").0;
            let fd = (plus - minus) / (2.0 * h);
            for r in 0..2 {
                let a = jp[(r, k)];
                assert!(
                    (fd[r] - a).abs() <= 1e-5 * (1.0 + a.abs()),
                    "point step {k}, row {r}: finite difference {} vs analytic {a}",
                    fd[r]
                );
            }
        }
    }

    #[test]
    fn recovers_perturbed_cameras_and_points() {
        let (truth, true_points, observations) = scene();
        let mut cameras = truth.clone();
        // Two cameras fixed (the world's frame and its scale); the others turned by about 3
        // degrees and moved by 0.15.
        for (k, pose) in cameras.iter_mut().enumerate().skip(2) {
            let turn = DMat3::from_axis_angle(DVec3::new(1.0, k as f64, 0.5).normalize(), 0.05);
            pose.matrix3 = turn * pose.matrix3;
            pose.translation += DVec3::new(0.1, -0.05 * k as f64, 0.08);
        }
        let mut points: Vec<DVec3> = true_points
            .iter()
            .enumerate()
            .map(|(i, p)| *p + 0.05 * DVec3::new((i as f64).sin(), (i as f64).cos(), 0.3))
            .collect();
        let fixed = [true, true, false, false, false];
        let report = bundle_adjust(
            &mut cameras,
            &fixed,
            &mut points,
            &observations,
            &BundleOptions::default(),
        );
        assert!(report.rms_px_before > 5.0, "{report:?}");
        assert!(report.rms_px_after < 1e-6, "{report:?}");
        for (k, (a, b)) in cameras.iter().zip(&truth).enumerate() {
            let angle = rotation_angle_deg(&(a.matrix3.transpose() * b.matrix3));
            assert!(angle < 1e-5, "camera {k}: {a:?} vs {b:?}");
            assert!(
                (a.translation - b.translation).length() < 1e-6,
                "camera {k}: {a:?} vs {b:?}"
            );
        }
        for (a, b) in points.iter().zip(&true_points) {
            assert!((*a - *b).length() < 1e-6, "{a} vs {b}");
        }
    }

    #[test]
    fn the_huber_loss_bounds_an_outlier() {
        let (truth, true_points, mut observations) = scene();
        // One observation 50 px off: the others still pin the cameras.
        observations[11].xy += DVec2::new(50.0 / 400.0, 0.0);
        let mut cameras = truth.clone();
        cameras[3].translation += DVec3::new(0.05, 0.0, 0.0);
        let mut points = true_points.clone();
        bundle_adjust(
            &mut cameras,
            &[true, true, false, false, false],
            &mut points,
            &observations,
            &BundleOptions::default(),
        );
        let errors = reprojection_errors(&cameras, &points, &observations);
        assert!(
            errors[11] > 40.0,
            "the outlier stays an outlier: {}",
            errors[11]
        );
        for (k, (a, b)) in cameras.iter().zip(&truth).enumerate() {
            assert!(
                (a.translation - b.translation).length() < 0.01,
                "camera {k} moved: {a:?} vs {b:?}"
            );
        }
    }
}
