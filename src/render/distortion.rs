//! mip-NeRF 360's distortion loss (Barron et al. 2022, eq. 15; nerfacto's `distortion_loss`),
//! ours, not the SaNeRF paper's: it pulls a ray's weights together into as short a stretch of
//! the ray as they can take, which removes floaters, the semi-transparent clouds that the
//! training views do not see through but the test views do.
//!
//! A sample at `t_i` stands for the interval `[t_i, t_{i+1})`, as the compositing's
//! `delta_i = t_{i+1} - t_i` has it, and the last, unbounded one for the point `t_n`. With
//! midpoints `m_i` and widths `d_i`, one ray's loss is
//! `sum_{i,j} w_i w_j |m_i - m_j| + (1/3) sum_i w_i^2 d_i`. In NDC `t` runs from 0 at the near
//! plane to 1 at infinity: already the normalised distance of mip-NeRF 360's `s`.
//!
//! Its gradient, `dL/dw_k = 2 sum_j w_j |m_k - m_j| + (2/3) w_k d_k`, takes O(n) with the
//! midpoints sorted: `sum_j w_j |m_k - m_j| = m_k (2 A_k - W) + S - 2 B_k`, where `A_k` and
//! `B_k` are the sums of `w_j` and `w_j m_j` over `j < k`, `W` and `S` over every `j`. Sample
//! positions carry no gradient.

/// One ray's distortion loss at samples `t` (sorted) with weights `w`, and its gradient with
/// respect to `w`.
///
/// # Panics
/// When `t` and `w` differ in length.
pub fn distortion(t: &[f32], w: &[f32]) -> (f32, Vec<f32>) {
    assert_eq!(
        t.len(),
        w.len(),
        "distortion: sample arrays differ in length"
    );
    let interval = |i: usize| match t.get(i + 1) {
        Some(end) => (0.5 * (t[i] + end), end - t[i]),
        None => (t[i], 0.0),
    };
    let (total_w, total_wm) = (0..t.len()).fold((0.0f32, 0.0f32), |(a, b), i| {
        (a + w[i], b + w[i] * interval(i).0)
    });
    let (mut below_w, mut below_wm) = (0.0f32, 0.0f32);
    let mut loss = 0.0f32;
    let mut grad = Vec::with_capacity(t.len());
    for (i, wi) in w.iter().enumerate() {
        let (m, d) = interval(i);
        let spread = m * (2.0 * below_w - total_w) + total_wm - 2.0 * below_wm;
        loss += wi * spread + wi * wi * d / 3.0;
        grad.push(2.0 * spread + 2.0 * wi * d / 3.0);
        below_w += wi;
        below_wm += wi * m;
    }
    (loss, grad)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The loss by its definition, a double sum, in float64.
    fn direct(t: &[f64], w: &[f64]) -> f64 {
        let n = t.len();
        let iv = |i: usize| match t.get(i + 1) {
            Some(end) => (0.5 * (t[i] + end), end - t[i]),
            None => (t[i], 0.0),
        };
        let mut l = 0.0;
        for i in 0..n {
            for j in 0..n {
                l += w[i] * w[j] * (iv(i).0 - iv(j).0).abs();
            }
            l += w[i] * w[i] * iv(i).1 / 3.0;
        }
        l
    }

    /// The O(n) loss equals the double sum, and its gradient matches central differences of
    /// the double sum (float64; tolerance 1e-4 relative + 1e-5).
    #[test]
    fn distortion_matches_its_definition_and_central_differences() {
        let t = [0.05f32, 0.1, 0.22, 0.3, 0.31, 0.5, 0.72, 0.9];
        let w = [0.02f32, 0.1, 0.4, 0.05, 0.2, 0.01, 0.15, 0.03];
        let (loss, grad) = distortion(&t, &w);
        let t64: Vec<f64> = t.iter().map(|v| f64::from(*v)).collect();
        let w64: Vec<f64> = w.iter().map(|v| f64::from(*v)).collect();
        let want = direct(&t64, &w64);
        assert!(
            (f64::from(loss) - want).abs() < 1e-5,
            "{loss} against the double sum's {want}"
        );
        let h = 1e-6;
        for k in 0..w.len() {
            let at = |s: f64| {
                let mut v = w64.clone();
                v[k] += s * h;
                direct(&t64, &v)
            };
            let fd = (at(1.0) - at(-1.0)) / (2.0 * h);
            let got = f64::from(grad[k]);
            assert!(
                (fd - got).abs() < 1e-4 * fd.abs() + 1e-5,
                "weight {k}: analytic {got}, central difference {fd}"
            );
        }
    }

    /// All the weight in one interval costs a third of its width times the weight squared;
    /// the same weight split between two far intervals costs more.
    #[test]
    fn concentrated_weights_cost_less_than_spread_ones() {
        let t = [0.1f32, 0.2, 0.8, 0.9];
        let (one, _) = distortion(&t, &[0.0, 1.0, 0.0, 0.0]);
        assert!((one - 0.6 / 3.0).abs() < 1e-6, "{one}");
        let (near, _) = distortion(&t, &[0.5, 0.5, 0.0, 0.0]);
        let (far, _) = distortion(&t, &[0.5, 0.0, 0.5, 0.0]);
        assert!(near < far, "{near} against {far}");
    }
}
