//! The paper code's trajectory error (`ate_sanerf_code`, DESIGN.md §4), labelled as such
//! wherever it is reported, so that our figures can be set beside the paper's.
//!
//! SaNeRF's `poses_eval.py` (XTU-PR-LAB/SaNerf) does not align the trajectory as a whole.
//! For each camera other than the reference it takes the camera's centre in the reference
//! camera's frame, with nerf-pytorch's axes (x right, y up, z back) and in `load_llff`'s units
//! (the scene scaled by `1 / (0.75 * smallest near bound)`), and fits the estimate's three
//! coordinates to the reference's three by a scale (of either sign) and an offset: a
//! least-squares line through three points. The error is the mean absolute residual over
//! every camera's three coordinates. With two free numbers per camera against three, it reads
//! well below a standard Sim(3) ATE, and it is not invariant to the frame's axes; it is kept
//! only for comparison with the paper.

use glam::{DAffine3, DVec3};

/// `load_llff`'s scale for a scene whose smallest near bound is `near` (`bd_factor` 0.75).
fn llff_scale(near: f64) -> f64 {
    1.0 / (0.75 * near)
}

/// The centre of `pose` in the frame of `anchor`, with nerf-pytorch's camera axes.
fn centre_in_anchor_gl(anchor: &DAffine3, pose: &DAffine3) -> DVec3 {
    let c = anchor.matrix3.transpose() * (pose.translation - anchor.translation);
    DVec3::new(c.x, -c.y, -c.z)
}

/// The paper code's ATE of `estimate` against `reference` (camera by camera, `None` where a
/// camera has no pose; OpenCV camera axes), relative to camera `anchor`: in `load_llff` units
/// where the reference's smallest near bound `near` is known, else in the reference's own.
/// Cameras with both poses count, the anchor excepted. `None` when the anchor lacks a pose or
/// no other camera counts.
///
/// Where the estimate's three coordinates are equal, the fitted scale is taken as 0 (the
/// residual is then the reference coordinates' spread about their mean); the paper code
/// divides by zero there.
pub fn ate_sanerf_code(
    reference: &[Option<DAffine3>],
    estimate: &[Option<DAffine3>],
    anchor: usize,
    near: Option<f64>,
) -> Option<f64> {
    let unit_scale = near.map_or(1.0, llff_scale);
    let (Some(Some(r0)), Some(Some(e0))) = (reference.get(anchor), estimate.get(anchor)) else {
        return None;
    };
    let (mut sum, mut n) = (0.0, 0usize);
    for (k, (r, e)) in reference.iter().zip(estimate).enumerate() {
        let (Some(r), Some(e)) = (r, e) else {
            continue;
        };
        if k == anchor {
            continue;
        }
        let g = (centre_in_anchor_gl(r0, r) * unit_scale).to_array();
        let p = centre_in_anchor_gl(e0, e).to_array();
        let mean = |v: &[f64; 3]| v.iter().sum::<f64>() / 3.0;
        let (mg, mp) = (mean(&g), mean(&p));
        let (mut cov, mut var) = (0.0, 0.0);
        for (gi, pi) in g.iter().zip(&p) {
            cov += (gi - mg) * (pi - mp);
            var += (pi - mp) * (pi - mp);
        }
        let b = if var > 0.0 { cov / var } else { 0.0 };
        sum += g
            .iter()
            .zip(&p)
            .map(|(gi, pi)| (b * (pi - mp) + mg - gi).abs())
            .sum::<f64>();
        n += 3;
    }
    (n > 0).then(|| sum / n as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{DMat3, DQuat};

    /// `R = Rx(a) Ry(b) Rz(c)`, centre `c`.
    fn pose([a, b, c]: [f64; 3], centre: [f64; 3]) -> Option<DAffine3> {
        let r = DQuat::from_rotation_x(a) * DQuat::from_rotation_y(b) * DQuat::from_rotation_z(c);
        Some(DAffine3::from_rotation_translation(
            r,
            DVec3::from_array(centre),
        ))
    }

    /// Poses whose reference-frame centres were fed to the paper code's own procedure
    /// (`compute_similarity_transform` with `compute_optimal_scale=True`, per camera, then the
    /// mean of the absolute residuals), run with numpy 2 on the same numbers, which printed
    /// 0.0670886046.
    #[test]
    fn matches_the_paper_codes_procedure() {
        let reference = vec![
            pose([0.1, -0.2, 0.05], [0.5, 1.0, -0.3]),
            pose([0.12, -0.15, 0.0], [0.9, 1.1, -0.2]),
            pose([0.05, -0.25, 0.1], [0.2, 0.7, -0.35]),
            pose([0.0, -0.1, 0.02], [0.6, 1.4, 0.1]),
            None,
        ];
        let estimate = vec![
            pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
            pose([0.03, 0.04, -0.05], [0.2, 0.05, 0.1]),
            pose([-0.02, -0.06, 0.04], [-0.15, -0.2, -0.02]),
            None,
            pose([0.0, 0.0, 0.0], [1.0, 1.0, 1.0]),
        ];
        // A near bound of 2/3: `load_llff`'s scale 2.
        let e = ate_sanerf_code(&reference, &estimate, 0, Some(2.0 / 3.0)).unwrap_or(f64::NAN);
        assert!(
            (e - 0.067_088_604_6).abs() < 1e-9,
            "got {e}, numpy 0.0670886046"
        );
    }

    /// A similar copy of the reference (any rotation of the world, scale and offset) scores 0,
    /// and an anchor without a pose gives no figure.
    #[test]
    fn a_similar_copy_scores_zero() {
        let world = DAffine3::from_mat3_translation(
            DMat3::from_quat(DQuat::from_euler(glam::EulerRot::YXZ, 0.7, -0.3, 1.2)),
            DVec3::new(3.0, -1.0, 2.0),
        );
        let reference: Vec<Option<DAffine3>> = (0..5)
            .map(|i| {
                let t = f64::from(i);
                pose([0.02 * t, -0.05 * t, 0.0], [t, 0.3 * t * t, -0.2 * t])
            })
            .collect();
        let estimate: Vec<Option<DAffine3>> = reference
            .iter()
            .map(|p| {
                p.map(|p| {
                    let mut q = world * p;
                    q.translation *= 0.25;
                    q
                })
            })
            .collect();
        let e = ate_sanerf_code(&reference, &estimate, 2, None).unwrap_or(f64::NAN);
        assert!(e < 1e-12, "got {e}");
        assert_eq!(ate_sanerf_code(&reference, &estimate, 7, None), None);
    }
}
