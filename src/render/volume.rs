//! One ray's volume rendering, the scalar reference (nerf-pytorch's `raw2outputs`):
//! `alpha_i = 1 - exp(-sigma_i delta_i)`, `T_i = prod_{j<i} (1 - alpha_j)`,
//! `w_i = T_i alpha_i`, colour `sum w_i c_i`, depth `sum w_i t_i`, opacity `sum w_i`,
//! and the expected point `o + d * (sum w_i t_i) / (sum w_i)`.
//!
//! Backward: with `g_i = dL/dw_i`, `dL/dsigma_k = delta_k (T_{k+1} g_k - sum_{i>k} w_i g_i)`
//! (`dw_k/dsigma_k = delta_k T_{k+1}`, `dw_i/dsigma_k = -delta_k w_i` for `i > k`), in O(n).

use glam::Vec3;

/// Opacity below which a ray's expected point is masked (DESIGN.md §3).
pub const MIN_OPACITY: f32 = 1e-6;

/// What one ray renders to.
#[derive(Debug, Clone, PartialEq)]
pub struct RayOutput {
    /// Composited colour.
    pub rgb: Vec3,
    /// Expected depth `sum w_i t_i`.
    pub depth: f32,
    /// Opacity `sum w_i`.
    pub opacity: f32,
    /// Per-sample weights.
    pub weights: Vec<f32>,
    /// Transmittance before each sample, and after the last (`n + 1` values).
    pub transmittance: Vec<f32>,
}

/// Composites `n` samples: densities `sigma`, colours `rgb`, distances `t` along the ray and
/// interval lengths `delta`.
///
/// # Panics
/// When the lengths differ.
pub fn composite(sigma: &[f32], rgb: &[Vec3], t: &[f32], delta: &[f32]) -> RayOutput {
    let n = sigma.len();
    assert!(
        rgb.len() == n && t.len() == n && delta.len() == n,
        "sample arrays differ in length"
    );
    let mut weights = Vec::with_capacity(n);
    let mut transmittance = Vec::with_capacity(n + 1);
    let mut tr = 1.0f32;
    let (mut colour, mut depth, mut opacity) = (Vec3::ZERO, 0.0, 0.0);
    for i in 0..n {
        transmittance.push(tr);
        let keep = (-sigma[i] * delta[i]).exp();
        let w = tr * (1.0 - keep);
        weights.push(w);
        colour += w * rgb[i];
        depth += w * t[i];
        opacity += w;
        tr *= keep;
    }
    transmittance.push(tr);
    RayOutput {
        rgb: colour,
        depth,
        opacity,
        weights,
        transmittance,
    }
}

/// `dL/dsigma` from `dL/dw` (the weights' gradient), given the forward's output.
pub fn weights_backward(out: &RayOutput, delta: &[f32], d_weights: &[f32]) -> Vec<f32> {
    let n = out.weights.len();
    let mut d_sigma = vec![0.0; n];
    let mut suffix = 0.0f32; // sum_{i>k} w_i g_i
    for k in (0..n).rev() {
        d_sigma[k] = delta[k] * (out.transmittance[k + 1] * d_weights[k] - suffix);
        suffix += out.weights[k] * d_weights[k];
    }
    d_sigma
}

/// The gradient of a loss with respect to a ray's colour, depth and opacity.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RayOutputGrad {
    /// `dL/d colour`.
    pub rgb: Vec3,
    /// `dL/d depth`.
    pub depth: f32,
    /// `dL/d opacity`.
    pub opacity: f32,
}

/// Gradients of [`composite`]: `dL/dsigma` and `dL/drgb` per sample, from `grad` plus any
/// extra `dL/dw` (e.g. from [`expected_point_backward`]).
pub fn composite_backward(
    out: &RayOutput,
    rgb: &[Vec3],
    t: &[f32],
    delta: &[f32],
    grad: RayOutputGrad,
    extra_d_weights: Option<&[f32]>,
) -> (Vec<f32>, Vec<Vec3>) {
    let g: Vec<f32> = (0..out.weights.len())
        .map(|i| {
            grad.rgb.dot(rgb[i])
                + grad.depth * t[i]
                + grad.opacity
                + extra_d_weights.map_or(0.0, |e| e[i])
        })
        .collect();
    let d_sigma = weights_backward(out, delta, &g);
    let d_colour = out.weights.iter().map(|w| *w * grad.rgb).collect();
    (d_sigma, d_colour)
}

/// The expected 3D point `o + d * depth / opacity` of a ray; `None` when its opacity is below
/// [`MIN_OPACITY`] (the point is masked).
pub fn expected_point(origin: Vec3, direction: Vec3, out: &RayOutput) -> Option<Vec3> {
    (out.opacity >= MIN_OPACITY).then(|| origin + direction * (out.depth / out.opacity))
}

/// Gradients of [`expected_point`] from `dL/dp`: with respect to the origin, the direction
/// and the weights (add the last to [`composite_backward`]'s `extra_d_weights`). Zero when masked.
pub fn expected_point_backward(
    direction: Vec3,
    out: &RayOutput,
    t: &[f32],
    d_point: Vec3,
) -> (Vec3, Vec3, Vec<f32>) {
    let n = out.weights.len();
    if out.opacity < MIN_OPACITY {
        return (Vec3::ZERO, Vec3::ZERO, vec![0.0; n]);
    }
    let s = out.depth / out.opacity;
    let along = d_point.dot(direction);
    // d(depth / opacity)/dw_i = (t_i - s) / opacity.
    let d_weights = t.iter().map(|ti| along * (ti - s) / out.opacity).collect();
    (d_point, d_point * s, d_weights)
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Ray {
        sigma: Vec<f32>,
        rgb: Vec<Vec3>,
        t: Vec<f32>,
        delta: Vec<f32>,
    }

    fn ray() -> Ray {
        let n = 12;
        let t: Vec<f32> = (0..n).map(|i| 2.0 + 0.25 * i as f32).collect();
        Ray {
            sigma: (0..n)
                .map(|i| 0.3 + 1.7 * ((i as f32) * 0.9).sin().abs())
                .collect(),
            rgb: (0..n)
                .map(|i| Vec3::new(0.1 * i as f32 % 1.0, 0.5, 1.0 - 0.07 * i as f32))
                .collect(),
            delta: vec![0.25; n],
            t,
        }
    }

    /// Central differences in f64 of `loss` over the `k`th entry of a copy of `x`.
    fn fd(x: &[f32], k: usize, eps: f32, loss: &dyn Fn(&[f32]) -> f32) -> f32 {
        let (mut p, mut m) = (x.to_vec(), x.to_vec());
        p[k] += eps;
        m[k] -= eps;
        ((f64::from(loss(&p)) - f64::from(loss(&m))) / (2.0 * f64::from(eps))) as f32
    }

    #[test]
    fn weights_sum_to_opacity_and_transmittance_closes() {
        let r = ray();
        let out = composite(&r.sigma, &r.rgb, &r.t, &r.delta);
        let sum: f32 = out.weights.iter().sum();
        assert!((sum - out.opacity).abs() < 1e-6);
        assert!((out.opacity + out.transmittance[12] - 1.0).abs() < 1e-5);
        assert!(out.weights.iter().all(|w| w.is_finite() && *w >= 0.0));
    }

    #[test]
    fn composite_backward_matches_finite_differences() {
        let r = ray();
        let (d_rgb, d_depth, d_opacity) = (Vec3::new(0.7, -0.3, 0.2), 0.15, -0.4);
        let loss = |sigma: &[f32], rgb: &[Vec3]| {
            let o = composite(sigma, rgb, &r.t, &r.delta);
            o.rgb.dot(d_rgb) + d_depth * o.depth + d_opacity * o.opacity
        };
        let out = composite(&r.sigma, &r.rgb, &r.t, &r.delta);
        let grad = RayOutputGrad {
            rgb: d_rgb,
            depth: d_depth,
            opacity: d_opacity,
        };
        let (d_sigma, d_colour) = composite_backward(&out, &r.rgb, &r.t, &r.delta, grad, None);
        // eps 1e-2, tolerance |fd - a| <= 1e-3 + 1e-2 |a| (f32 forward passes).
        for (k, &a) in d_sigma.iter().enumerate() {
            let num = fd(&r.sigma, k, 1e-2, &|s| loss(s, &r.rgb));
            assert!(
                (num - a).abs() <= 1e-3 + 1e-2 * a.abs(),
                "dsigma[{k}]: finite difference {num} vs analytic {a}"
            );
        }
        let flat: Vec<f32> = r.rgb.iter().flat_map(|c| c.to_array()).collect();
        for k in 0..flat.len() {
            let num = fd(&flat, k, 1e-2, &|f| {
                loss(
                    &r.sigma,
                    &f.chunks_exact(3).map(Vec3::from_slice).collect::<Vec<_>>(),
                )
            });
            let a = d_colour[k / 3][k % 3];
            assert!(
                (num - a).abs() <= 1e-3 + 1e-2 * a.abs(),
                "drgb[{k}]: finite difference {num} vs analytic {a}"
            );
        }
    }

    #[test]
    fn expected_point_backward_matches_finite_differences() {
        let r = ray();
        let (origin, direction, d_point) = (
            Vec3::new(0.1, -0.2, 0.3),
            Vec3::new(0.2, 0.1, 1.0),
            Vec3::new(0.5, -1.0, 0.25),
        );
        let point = |o: Vec3, d: Vec3, sigma: &[f32]| {
            let out = composite(sigma, &r.rgb, &r.t, &r.delta);
            expected_point(o, d, &out).map_or(0.0, |p| p.dot(d_point))
        };
        let out = composite(&r.sigma, &r.rgb, &r.t, &r.delta);
        let (d_o, d_d, d_w) = expected_point_backward(direction, &out, &r.t, d_point);
        let no_grad = RayOutputGrad::default();
        let (d_sigma, _) = composite_backward(&out, &r.rgb, &r.t, &r.delta, no_grad, Some(&d_w));
        for k in 0..3 {
            let o = origin.to_array();
            let num = fd(&o, k, 1e-2, &|o| {
                point(Vec3::from_slice(o), direction, &r.sigma)
            });
            assert!(
                (num - d_o[k]).abs() < 1e-3,
                "d origin[{k}]: {num} vs {}",
                d_o[k]
            );
            let d = direction.to_array();
            let num = fd(&d, k, 1e-2, &|d| {
                point(origin, Vec3::from_slice(d), &r.sigma)
            });
            assert!(
                (num - d_d[k]).abs() <= 1e-3 + 1e-2 * d_d[k].abs(),
                "d direction[{k}]: {num} vs {}",
                d_d[k]
            );
        }
        for (k, &a) in d_sigma.iter().enumerate() {
            let num = fd(&r.sigma, k, 1e-2, &|s| point(origin, direction, s));
            assert!(
                (num - a).abs() <= 2e-3 + 2e-2 * a.abs(),
                "dsigma[{k}]: finite difference {num} vs analytic {a}"
            );
        }
    }

    #[test]
    fn an_empty_ray_masks_its_point() {
        let out = composite(&[0.0; 4], &[Vec3::ONE; 4], &[1.0, 2.0, 3.0, 4.0], &[1.0; 4]);
        assert!(expected_point(Vec3::ZERO, Vec3::Z, &out).is_none());
        let (d_o, _, d_w) =
            expected_point_backward(Vec3::Z, &out, &[1.0, 2.0, 3.0, 4.0], Vec3::ONE);
        assert_eq!(d_o, Vec3::ZERO);
        assert!(d_w.iter().all(|g| *g == 0.0));
    }
}
