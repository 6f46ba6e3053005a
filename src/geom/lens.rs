//! OpenCV's "plumb_bob" lens distortion (Brown-Conrady: `k1 k2 p1 p2 k3`), on normalised image
//! coordinates. COLMAP's SIMPLE_RADIAL and RADIAL models are its `k1` and `k1 k2` cases: LLFF's
//! scenes were posed with SIMPLE_RADIAL and their images keep the distortion (fern's k1 0.020,
//! flower's 0.025, up to about 3.5 px at the corners of a 504x378 image).

use glam::DVec2;

/// The coefficients `k1 k2 p1 p2 k3`, missing ones zero.
fn coefficients(d: &[f64]) -> [f64; 5] {
    let mut c = [0.0; 5];
    for (dst, v) in c.iter_mut().zip(d) {
        *dst = *v;
    }
    c
}

/// The distorted normalised coordinates of the undistorted ones `p` (OpenCV's `projectPoints`
/// model).
pub fn distort(d: &[f64], p: DVec2) -> DVec2 {
    let [k1, k2, p1, p2, k3] = coefficients(d);
    let (x, y) = (p.x, p.y);
    let r2 = x * x + y * y;
    let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
    DVec2::new(
        x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
        y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
    )
}

/// The Jacobian of [`distort`] at `p`, columns `d/dx` and `d/dy`.
fn distort_jacobian(d: &[f64], p: DVec2) -> [DVec2; 2] {
    let [k1, k2, p1, p2, k3] = coefficients(d);
    let (x, y) = (p.x, p.y);
    let r2 = x * x + y * y;
    let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
    // d radial / d r2.
    let slope = k1 + r2 * (2.0 * k2 + 3.0 * r2 * k3);
    let dxx = radial + 2.0 * x * x * slope + 2.0 * p1 * y + 6.0 * p2 * x;
    let dxy = 2.0 * x * y * slope + 2.0 * p1 * x + 2.0 * p2 * y;
    let dyx = 2.0 * x * y * slope + 2.0 * p1 * x + 2.0 * p2 * y;
    let dyy = radial + 2.0 * y * y * slope + 6.0 * p1 * y + 2.0 * p2 * x;
    [DVec2::new(dxx, dyx), DVec2::new(dxy, dyy)]
}

/// The undistorted normalised coordinates whose [`distort`] is `q`: Newton's method from `q`,
/// to a step below 1e-13 or 20 iterations. `None` when it does not converge (far outside the
/// image, where a polynomial model folds over).
pub fn undistort(d: &[f64], q: DVec2) -> Option<DVec2> {
    let mut p = q;
    for _ in 0..20 {
        let r = distort(d, p) - q;
        let [a, b] = distort_jacobian(d, p);
        let det = a.x * b.y - b.x * a.y;
        if !det.is_finite() || det.abs() < 1e-12 {
            return None;
        }
        let step = DVec2::new(b.y * r.x - b.x * r.y, a.x * r.y - a.y * r.x) / det;
        p -= step;
        if step.length() < 1e-13 {
            return p.is_finite().then_some(p);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    const OPENCV: [f64; 5] = [-0.28, 0.07, 0.0012, -0.0009, 0.011];

    /// `undistort` inverts `distort` over the image of a wide lens and of LLFF's flower.
    #[test]
    fn undistort_inverts_distort() {
        for d in [&OPENCV[..], &[0.025][..]] {
            let mut worst = 0.0f64;
            for i in -10..=10 {
                for j in -8..=8 {
                    let p = DVec2::new(f64::from(i) * 0.06, f64::from(j) * 0.06);
                    let q = distort(d, p);
                    let back =
                        undistort(d, q).unwrap_or_else(|| panic!("{d:?}: no inverse at {q}"));
                    worst = worst.max((back - p).length());
                }
            }
            assert!(worst < 1e-12, "{d:?}: round trip off by {worst:e}");
        }
    }

    /// The Jacobian matches central differences.
    #[test]
    fn distort_jacobian_matches_central_differences() {
        let p = DVec2::new(0.31, -0.22);
        let [a, b] = distort_jacobian(&OPENCV, p);
        let h = 1e-6;
        let dx =
            (distort(&OPENCV, p + DVec2::X * h) - distort(&OPENCV, p - DVec2::X * h)) / (2.0 * h);
        let dy =
            (distort(&OPENCV, p + DVec2::Y * h) - distort(&OPENCV, p - DVec2::Y * h)) / (2.0 * h);
        assert!((a - dx).length() < 1e-8, "d/dx analytic {a} numeric {dx}");
        assert!((b - dy).length() < 1e-8, "d/dy analytic {b} numeric {dy}");
    }

    /// SIMPLE_RADIAL as COLMAP writes it: `x (1 + k r^2)`; no coefficients, no change.
    #[test]
    fn simple_radial_and_none() {
        let p = DVec2::new(0.5, 0.25);
        let q = distort(&[0.025], p);
        let r2 = 0.5 * 0.5 + 0.25 * 0.25;
        assert!((q - p * (1.0 + 0.025 * r2)).length() < 1e-15);
        assert_eq!(distort(&[], p), p);
        assert_eq!(undistort(&[], p), Some(p));
    }
}
