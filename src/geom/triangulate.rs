//! Matched bearings to 3D points (the midpoint of the two rays' closest approach), and the
//! scene's near depth in the world camera's frame: what sets the scale of the world where one
//! overall scale is free (per-frame poses from a random start, polished by a residual that
//! does not see the baseline's length).

use glam::{DAffine3, DVec3};

use super::epipolar_solve::BearingMatch;

/// The midpoint of the closest approach of the rays `origin + s * direction` of two cameras,
/// and the angle between the rays in degrees; `None` where the rays are parallel or the point
/// lies behind either camera.
pub fn midpoint(a: (DVec3, DVec3), b: (DVec3, DVec3)) -> Option<(DVec3, f64)> {
    let ((oa, da), (ob, db)) = (a, b);
    let (da, db) = (da.try_normalize()?, db.try_normalize()?);
    // Minimise |oa + s da - ob - u db|^2 over (s, u).
    let w = oa - ob;
    let c = da.dot(db);
    let den = 1.0 - c * c;
    if den < 1e-12 {
        return None;
    }
    let (p, q) = (da.dot(w), db.dot(w));
    let s = (c * q - p) / den;
    let u = (q - c * p) / den;
    if s <= 0.0 || u <= 0.0 {
        return None;
    }
    let angle = c.clamp(-1.0, 1.0).acos().to_degrees();
    Some(((oa + s * da + ob + u * db) / 2.0, angle))
}

/// The point nearest, in the least-squares sense, to the rays `origin + s * direction` (any
/// number, two or more, not all parallel), with the largest angle between two of them in
/// degrees; `None` where they are (nearly) parallel.
pub fn closest_point(rays: &[(DVec3, DVec3)]) -> Option<(DVec3, f64)> {
    let mut a = glam::DMat3::ZERO;
    let mut b = DVec3::ZERO;
    let mut dirs = Vec::with_capacity(rays.len());
    for (o, d) in rays {
        let d = d.try_normalize()?;
        // The projector onto the plane normal to d.
        let p = glam::DMat3::IDENTITY - glam::DMat3::from_cols(d * d.x, d * d.y, d * d.z);
        a += p;
        b += p * *o;
        dirs.push(d);
    }
    let mut widest: f64 = 1.0;
    for (i, u) in dirs.iter().enumerate() {
        for v in &dirs[i + 1..] {
            widest = widest.min(u.dot(*v));
        }
    }
    let angle = widest.clamp(-1.0, 1.0).acos().to_degrees();
    if angle < 1e-6 || a.determinant().abs() < 1e-12 {
        return None;
    }
    Some((a.inverse() * b, angle))
}

/// The `quantile` (0 to 1) of the depths along the world camera's axis (world +z, the
/// reference camera's viewing direction) of the points that `matches` triangulate to at the
/// poses `world_from_camera`, counting those whose rays meet at `min_angle_deg` or more (with
/// less parallax a bearing's noise moves the point along the ray without bound) and that lie
/// in front of the world camera. `None` where no match qualifies.
pub fn depth_quantile(
    world_from_camera: &[DAffine3],
    matches: &[BearingMatch],
    quantile: f64,
    min_angle_deg: f64,
) -> Option<f64> {
    let ray = |k: usize, b: DVec3| -> Option<(DVec3, DVec3)> {
        let pose = world_from_camera.get(k)?;
        Some((pose.translation, pose.matrix3 * b))
    };
    let mut depths: Vec<f64> = matches
        .iter()
        .filter_map(|m| {
            let a = ray(m.cameras[0], m.bearings[0])?;
            let b = ray(m.cameras[1], m.bearings[1])?;
            let (p, angle) = midpoint(a, b)?;
            (angle >= min_angle_deg && p.z > 0.0).then_some(p.z)
        })
        .collect();
    if depths.is_empty() {
        return None;
    }
    depths.sort_by(f64::total_cmp);
    let i = ((depths.len() - 1) as f64 * quantile.clamp(0.0, 1.0)).round() as usize;
    Some(depths[i])
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DQuat;

    #[test]
    fn midpoint_of_two_rays_through_a_point_is_the_point() {
        let p = DVec3::new(0.3, -0.2, 4.0);
        let (oa, ob) = (DVec3::ZERO, DVec3::new(0.5, 0.1, 0.2));
        let (q, angle) =
            midpoint((oa, p - oa), (ob, 2.0 * (p - ob))).unwrap_or_else(|| panic!("the rays meet"));
        assert!((q - p).length() < 1e-12, "{q} against {p}");
        let want = (p - oa).angle_between(p - ob).to_degrees();
        assert!((angle - want).abs() < 1e-9, "{angle} against {want}");
        // Behind the second camera: no point.
        assert!(midpoint((oa, p - oa), (ob, ob - p)).is_none());
    }

    #[test]
    fn closest_point_of_rays_through_a_point_is_the_point() {
        let p = DVec3::new(0.3, -0.2, 4.0);
        let origins = [
            DVec3::ZERO,
            DVec3::new(0.5, 0.1, 0.2),
            DVec3::new(-0.4, 0.3, 0.0),
        ];
        let rays: Vec<(DVec3, DVec3)> = origins.iter().map(|o| (*o, 3.0 * (p - *o))).collect();
        let (q, angle) = closest_point(&rays).unwrap_or_else(|| panic!("the rays meet"));
        assert!((q - p).length() < 1e-9, "{q} against {p}");
        let want = (p - origins[1]).angle_between(p - origins[2]).to_degrees();
        assert!((angle - want).abs() < 1e-9, "{angle} against {want}");
        // Two rays: the midpoint's answer.
        let skew = [
            (DVec3::ZERO, DVec3::new(0.1, 0.0, 1.0)),
            (DVec3::X, DVec3::new(-0.1, 0.05, 1.0)),
        ];
        let (m, _) = midpoint(skew[0], skew[1]).unwrap_or_else(|| panic!("they pass close"));
        let (c, _) = closest_point(&skew).unwrap_or_else(|| panic!("they pass close"));
        assert!((m - c).length() < 1e-9, "{m} against {c}");
        assert!(closest_point(&[(DVec3::ZERO, DVec3::Z), (DVec3::X, DVec3::Z)]).is_none());
    }

    /// Points at known depths seen by three cameras: the quantiles of the triangulated depths
    /// are the points' own, and pairs with too little parallax are left out.
    #[test]
    fn depth_quantile_reads_the_depths_of_the_points_seen() {
        let poses = [
            DAffine3::IDENTITY,
            DAffine3::from_rotation_translation(
                DQuat::from_rotation_y(0.05),
                DVec3::new(0.4, 0.0, 0.0),
            ),
            DAffine3::from_rotation_translation(
                DQuat::from_rotation_x(-0.03),
                DVec3::new(0.0, 0.3, 0.1),
            ),
        ];
        let points: Vec<DVec3> = (0..101)
            .map(|i| {
                let f = f64::from(i);
                DVec3::new(0.01 * f - 0.5, 0.3 * (0.1 * f).sin(), 2.0 + 0.02 * f)
            })
            .collect();
        let bearing = |k: usize, p: DVec3| {
            let q = poses[k].inverse().transform_point3(p);
            q / q.z
        };
        let matches: Vec<BearingMatch> = points
            .iter()
            .flat_map(|p| {
                [(0, 1), (1, 2), (0, 2)]
                    .map(|(a, b)| BearingMatch::new([a, b], [bearing(a, *p), bearing(b, *p)]))
            })
            .collect();
        for (q, want) in [(0.0, 2.0), (0.5, 3.0), (1.0, 4.0)] {
            let got = depth_quantile(&poses, &matches, q, 0.0).unwrap_or_else(|| panic!("points"));
            assert!(
                (got - want).abs() < 1e-9,
                "quantile {q}: {got} against {want}"
            );
        }
        assert_eq!(depth_quantile(&poses, &matches, 0.5, 90.0), None);
    }
}
