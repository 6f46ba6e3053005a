//! The proposal sampler's loss (mip-NeRF 360's interlevel loss, as nerfacto uses it): a small
//! density-only field renders the coarse samples, and the main field only the samples drawn
//! from its weights. The proposal field is trained to bound the main pass's weights from
//! above, with the main weights held constant, so that its histogram covers wherever the main
//! field puts weight.
//!
//! A sample at `t_i` stands for the interval `[t_i, t_{i+1})` (the last for `[t_n, inf)`), as
//! the compositing's `delta_i = t_{i+1} - t_i` has it. For the main interval `j` with weight
//! `w_j`, `bound_j` is the sum of the proposal weights `w^_i` of the proposal intervals that
//! overlap it, and the ray's loss is `sum_j max(0, w_j - bound_j)^2 / (w_j + EPS)`.
//! Its gradient with respect to `w^_i` is `sum_j -2 max(0, w_j - bound_j) / (w_j + EPS)` over
//! the main intervals that interval `i` overlaps. Sample positions carry no gradient.

/// The guard in the loss's denominator (mip-NeRF 360: float32's epsilon).
pub const EPS: f32 = f32::EPSILON;

/// For main interval `j` of `t` (sorted), the range of proposal intervals of `t_hat`
/// (sorted) that overlap it, as `lo..hi`.
fn overlaps(t_hat: &[f32], t: &[f32], j: usize) -> (usize, usize) {
    // Proposal interval i is [t_hat[i], t_hat[i + 1]) (the last unbounded); main j likewise.
    // They overlap when t_hat[i] < t[j + 1] and t[j] < t_hat[i + 1].
    let lo = t_hat[1..].partition_point(|e| *e <= t[j]);
    let hi = match t.get(j + 1) {
        Some(end) => t_hat.partition_point(|s| s < end),
        None => t_hat.len(),
    };
    (lo, hi.max(lo))
}

/// One ray's interlevel loss and its gradient with respect to the proposal weights `w_hat`
/// (at samples `t_hat`), against the main pass's weights `w` at samples `t` (constants).
///
/// # Panics
/// When `t_hat` and `w_hat`, or `t` and `w`, differ in length, or `t_hat` is empty.
pub fn interlevel(t_hat: &[f32], w_hat: &[f32], t: &[f32], w: &[f32]) -> (f32, Vec<f32>) {
    assert!(
        t_hat.len() == w_hat.len() && t.len() == w.len() && !t_hat.is_empty(),
        "interlevel: sample arrays differ in length"
    );
    let mut prefix = Vec::with_capacity(w_hat.len() + 1);
    prefix.push(0.0f32);
    for wi in w_hat {
        prefix.push(prefix[prefix.len() - 1] + wi);
    }
    // Each main interval's gradient, spread over its proposal range by a difference array.
    let mut spread = vec![0.0f32; w_hat.len() + 1];
    let mut loss = 0.0f32;
    for (j, wj) in w.iter().enumerate() {
        let (lo, hi) = overlaps(t_hat, t, j);
        let bound = prefix[hi] - prefix[lo];
        let excess = (wj - bound).max(0.0);
        if excess > 0.0 {
            let denominator = wj + EPS;
            loss += excess * excess / denominator;
            let g = -2.0 * excess / denominator;
            spread[lo] += g;
            spread[hi] -= g;
        }
    }
    let mut grad = Vec::with_capacity(w_hat.len());
    let mut acc = 0.0f32;
    for s in &spread[..w_hat.len()] {
        acc += s;
        grad.push(acc);
    }
    (loss, grad)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bounds against a direct count of overlapping intervals.
    #[test]
    fn overlaps_are_the_intervals_that_share_length() {
        let t_hat = [0.1f32, 0.2, 0.4, 0.8];
        let t = [0.0f32, 0.15, 0.2, 0.5, 0.9];
        let end = |v: &[f32], i: usize| v.get(i + 1).copied().unwrap_or(f32::INFINITY);
        for j in 0..t.len() {
            let want: Vec<usize> = (0..t_hat.len())
                .filter(|&i| t_hat[i] < end(&t, j) && t[j] < end(&t_hat, i))
                .collect();
            let (lo, hi) = overlaps(&t_hat, &t, j);
            assert_eq!((lo..hi).collect::<Vec<_>>(), want, "main interval {j}");
        }
    }

    /// The loss is zero when the proposal bounds the main weights, and its gradient matches
    /// central differences (float64 sums of the float32 loss; tolerance 1 % + 1e-3).
    #[test]
    fn interlevel_gradient_matches_finite_differences() {
        let t_hat: Vec<f32> = (0..12).map(|i| 0.05 + 0.08 * i as f32).collect();
        let w_hat: Vec<f32> = (0..12)
            .map(|i| 0.02 + 0.05 * ((i as f32 * 1.7).sin() + 1.0))
            .collect();
        let t: Vec<f32> = (0..9)
            .map(|i| 0.03 + 0.11 * i as f32 + 0.01 * (i % 3) as f32)
            .collect();
        let w: Vec<f32> = (0..9)
            .map(|i| 0.1 + 0.09 * (i as f32 * 0.9).cos())
            .collect();
        let (loss, grad) = interlevel(&t_hat, &w_hat, &t, &w);
        assert!(loss > 0.0, "the proposal must not bound these weights");
        assert!(grad.iter().any(|g| *g < 0.0));
        let h = 1e-3f32;
        for i in 0..w_hat.len() {
            let at = |sign: f32| {
                let mut v = w_hat.clone();
                v[i] += sign * h;
                f64::from(interlevel(&t_hat, &v, &t, &w).0)
            };
            let fd = (at(1.0) - at(-1.0)) / (2.0 * f64::from(h));
            let an = f64::from(grad[i]);
            assert!(
                (fd - an).abs() < 0.01 * an.abs().max(fd.abs()) + 1e-3,
                "w_hat[{i}]: analytic {an} vs finite difference {fd}"
            );
        }
        // Proposal weights of 1 on every interval bound any weights in [0, 1].
        let (zero, g) = interlevel(&t_hat, &[1.0; 12], &t, &w);
        assert_eq!(zero, 0.0);
        assert!(g.iter().all(|v| *v == 0.0));
    }
}
