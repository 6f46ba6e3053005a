//! A safe wrapper over `matrixmultiply::sgemm` for row-major `f32` matrices.
#![expect(
    unsafe_code,
    reason = "matrixmultiply's sgemm takes raw pointers and strides"
)]

/// `out (n x m) = a (n x k) * b^T`, with `b` given as `m x k`, all row-major and contiguous.
///
/// # Panics
/// When a slice's length does not match its shape.
pub fn matmul_abt(a: &[f32], b: &[f32], n: usize, m: usize, k: usize, out: &mut [f32]) {
    assert_eq!(a.len(), n * k, "a is not {n}x{k}");
    assert_eq!(b.len(), m * k, "b is not {m}x{k}");
    assert_eq!(out.len(), n * m, "out is not {n}x{m}");
    if n == 0 || m == 0 {
        return;
    }
    if k == 0 {
        out.fill(0.0);
        return;
    }
    let (mi, ki) = (m as isize, k as isize);
    // SAFETY: the asserts above make `a` n x k with row stride k, `b` m x k with row stride k
    // (read as its transpose: k x m with row stride 1 and column stride k), and `out` n x m
    // with row stride m; every index sgemm forms stays inside these slices, which do not alias
    // (`out` is a unique borrow). beta = 0 means `out` is only written.
    unsafe {
        matrixmultiply::sgemm(
            n,
            k,
            m,
            1.0,
            a.as_ptr(),
            ki,
            1,
            b.as_ptr(),
            1,
            ki,
            0.0,
            out.as_mut_ptr(),
            mi,
            1,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_naive_product() {
        let (n, m, k) = (7, 5, 13);
        let a: Vec<f32> = (0..n * k)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.25)
            .collect();
        let b: Vec<f32> = (0..m * k)
            .map(|i| ((i * 17 % 7) as f32 - 3.0) * 0.5)
            .collect();
        let mut out = vec![f32::NAN; n * m];
        matmul_abt(&a, &b, n, m, k, &mut out);
        for r in 0..n {
            for c in 0..m {
                let want: f32 = (0..k).map(|t| a[r * k + t] * b[c * k + t]).sum();
                assert!(
                    (out[r * m + c] - want).abs() < 1e-4,
                    "({r}, {c}): {} != {want}",
                    out[r * m + c]
                );
            }
        }
    }
}
