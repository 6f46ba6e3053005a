//! The coplanarity (epipolar) residual of a match between two cameras, and the Huber loss
//! that the epipolar solve ([`super::epipolar_solve`]) puts on it.
//!
//! Two rays that meet lie in one plane with the baseline: with `b = o_b - o_a` and the
//! world-frame bearings `a` (from `o_a`) and `c` (from `o_b`), `r = b̂ · (â × ĉ) = 0`. The
//! residual is the sine of the angle by which `b̂` leaves the rays' plane, times the sine of the
//! angle between the rays; times the focal length it reads in pixels. It has no depth in it, and
//! it does not see the baseline's length.

use glam::DVec3;

/// `r = b̂ · (â × ĉ)` (0 where a vector has no length).
pub fn residual(o_a: DVec3, a: DVec3, o_b: DVec3, c: DVec3) -> f64 {
    let b = o_b - o_a;
    let (lb, la, lc) = (b.length(), a.length(), c.length());
    if lb < 1e-12 || la < 1e-12 || lc < 1e-12 {
        return 0.0;
    }
    (b / lb).dot((a / la).cross(c / lc))
}

/// Huber weight of IRLS (`rho'(r) / r`) and loss `rho(r)`, threshold `delta`.
pub fn huber(r: f64, delta: f64) -> (f64, f64) {
    if r.abs() <= delta {
        (1.0, 0.5 * r * r)
    } else {
        (delta / r.abs(), delta * (r.abs() - 0.5 * delta))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rays that meet give 0; moving one bearing out of the plane by a small angle `e`
    /// gives about `e` times the sine of the angle between the rays; scaling any vector
    /// changes nothing.
    #[test]
    fn residual_is_zero_for_meeting_rays_and_grows_with_the_miss() {
        let (o_a, o_b) = (DVec3::new(0.1, -0.2, 0.05), DVec3::new(0.5, -0.1, 0.0));
        let p = DVec3::new(0.3, -0.1, 4.0);
        let (a, c) = (p - o_a, p - o_b);
        assert!(residual(o_a, a, o_b, c).abs() < 1e-15);
        let normal = (o_b - o_a).cross(a).normalize();
        let e = 1e-4;
        let tilted = c.normalize() + e * normal;
        let sine = a.normalize().cross(c.normalize()).length();
        let plane = (o_b - o_a).normalize().cross(a.normalize()).length();
        let r = residual(o_a, a, o_b, tilted);
        assert!(
            (r.abs() - e * plane).abs() < 1e-3 * e,
            "{r} vs {} (ray angle sine {sine})",
            e * plane
        );
        assert!((residual(o_a, 3.0 * a, o_b, 0.5 * tilted) - r).abs() < 1e-15);
        assert_eq!(residual(o_a, a, o_a, c), 0.0);
    }
}
