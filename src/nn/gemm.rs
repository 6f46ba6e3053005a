//! A safe wrapper over `gemm::gemm` for row-major `f32` matrices, or over our AVX-512 kernel
//! (`gemm_avx512`) where the CPU has AVX-512F.
#![expect(unsafe_code, reason = "gemm takes raw pointers and strides")]

/// How an operand is stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// Stored as the matrix itself, row-major.
    Normal,
    /// Stored as its transpose, row-major.
    Transposed,
}

impl Layout {
    /// The row and column strides, in elements, of an operand whose matrix is `rows x cols`
    /// stored this way.
    pub(crate) fn strides(self, rows: usize, cols: usize) -> (usize, usize) {
        match self {
            Self::Normal => (cols, 1),
            Self::Transposed => (1, rows),
        }
    }
}

/// `out (m x n) = alpha * op(a) (m x k) * op(b) (k x n) + beta * out`, all row-major and
/// contiguous; `op` reads an operand as stored or transposed.
///
/// # Panics
/// When a slice's length does not match its shape.
#[expect(clippy::too_many_arguments, reason = "the BLAS signature, named")]
pub fn gemm(
    a: &[f32],
    a_layout: Layout,
    b: &[f32],
    b_layout: Layout,
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    beta: f32,
    out: &mut [f32],
) {
    assert_shapes(a, b, (m, k, n));
    assert_eq!(out.len(), m * n, "out is not {m}x{n}");
    if k == 0 {
        out.iter_mut().for_each(|v| *v *= beta);
        return;
    }
    // SAFETY: the shapes of `a` and `b` are asserted above; `out` is a unique borrow of m*n
    // initialised floats.
    unsafe {
        gemm_into(
            a,
            a_layout,
            b,
            b_layout,
            (m, k, n),
            alpha,
            beta,
            out.as_mut_ptr(),
        );
    }
}

/// `op(a) (m x k) * op(b) (k x n)` into a new `m x n` matrix, row-major: [`gemm`] with `alpha`
/// 1 and `beta` 0, without first zeroing the output, which gemm writes whole (a training step's
/// layer gradients spent about 1 % of its time on that zeroing).
///
/// # Panics
/// When a slice's length does not match its shape.
pub fn product(
    a: &[f32],
    a_layout: Layout,
    b: &[f32],
    b_layout: Layout,
    (m, k, n): (usize, usize, usize),
) -> Vec<f32> {
    assert_shapes(a, b, (m, k, n));
    if k == 0 {
        return vec![0.0; m * n];
    }
    let mut out = Vec::with_capacity(m * n);
    // SAFETY: the shapes of `a` and `b` are asserted above; `out` has room for m*n floats;
    // with `beta` 0 gemm does not read them, and it writes every one of them (k > 0), so all
    // m*n are initialised before `set_len`.
    unsafe {
        gemm_into(
            a,
            a_layout,
            b,
            b_layout,
            (m, k, n),
            1.0,
            0.0,
            out.as_mut_ptr(),
        );
        out.set_len(m * n);
    }
    out
}

/// Panics unless `a` holds `m x k` floats and `b` `k x n`.
fn assert_shapes(a: &[f32], b: &[f32], (m, k, n): (usize, usize, usize)) {
    assert_eq!(a.len(), m * k, "a is not {m}x{k}");
    assert_eq!(b.len(), k * n, "b is not {k}x{n}");
}

/// `out = alpha * op(a) * op(b) + beta * out` through gemm, for `k > 0`.
///
/// # Safety
/// `a` holds `m x k` floats and `b` `k x n` (the callers' [`assert_shapes`]); `out` points to
/// `m * n` writable floats that alias neither `a` nor `b`, initialised where `beta` is not 0.
#[expect(clippy::too_many_arguments, reason = "the BLAS signature, named")]
unsafe fn gemm_into(
    a: &[f32],
    a_layout: Layout,
    b: &[f32],
    b_layout: Layout,
    (m, k, n): (usize, usize, usize),
    alpha: f32,
    beta: f32,
    out: *mut f32,
) {
    if m == 0 || n == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if super::simd() && super::gemm_avx512::available() {
        // SAFETY: the CPU has AVX-512F (checked just above); the rest is this function's own
        // contract, which the kernel's is.
        unsafe { super::gemm_avx512::gemm(a, a_layout, b, b_layout, (m, k, n), alpha, beta, out) };
        return;
    }
    let signed = |(r, c): (usize, usize)| (r as isize, c as isize);
    let ((rsa, csa), (rsb, csb)) = (
        signed(a_layout.strides(m, k)),
        signed(b_layout.strides(k, n)),
    );
    // SAFETY: the caller gives `a` exactly m*k elements, `b` k*n and `out` m*n. With the
    // strides chosen for each layout, every index gemm forms, i*rs + j*cs for i, j inside the
    // operand's shape, lies in 0..len of its operand. `out` aliases neither input (the
    // caller's promise). gemm's `dst = alpha dst + beta lhs rhs` names the scales the other
    // way round from BLAS; `read_dst` is false when `beta` is 0, so `out` may hold anything
    // then.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out,
            1,
            n as isize,
            beta != 0.0,
            a.as_ptr(),
            csa,
            rsa,
            b.as_ptr(),
            csb,
            rsb,
            beta,
            alpha,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// `out (n x m) = a (n x k) * b^T`, with `b` given as `m x k`.
///
/// # Panics
/// When a slice's length does not match its shape.
pub fn matmul_abt(a: &[f32], b: &[f32], n: usize, m: usize, k: usize, out: &mut [f32]) {
    gemm(
        a,
        Layout::Normal,
        b,
        Layout::Transposed,
        n,
        k,
        m,
        1.0,
        0.0,
        out,
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &[f32], at: bool, b: &[f32], bt: bool, m: usize, k: usize, n: usize) -> Vec<f32> {
        let ga = |i: usize, t: usize| if at { a[t * m + i] } else { a[i * k + t] };
        let gb = |t: usize, j: usize| if bt { b[j * k + t] } else { b[t * n + j] };
        (0..m * n)
            .map(|p| (0..k).map(|t| ga(p / n, t) * gb(t, p % n)).sum())
            .collect()
    }

    #[test]
    fn every_layout_matches_the_naive_product() {
        let (m, k, n) = (7, 13, 5);
        let a: Vec<f32> = (0..m * k)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.25)
            .collect();
        let b: Vec<f32> = (0..k * n)
            .map(|i| ((i * 17 % 7) as f32 - 3.0) * 0.5)
            .collect();
        for (la, lb) in [
            (Layout::Normal, Layout::Normal),
            (Layout::Transposed, Layout::Normal),
            (Layout::Normal, Layout::Transposed),
            (Layout::Transposed, Layout::Transposed),
        ] {
            let mut out = vec![1.0; m * n];
            gemm(&a, la, &b, lb, m, k, n, 1.0, 0.5, &mut out);
            let want = naive(
                &a,
                la == Layout::Transposed,
                &b,
                lb == Layout::Transposed,
                m,
                k,
                n,
            );
            for (p, (got, want)) in out.iter().zip(&want).enumerate() {
                assert!(
                    (got - (want + 0.5)).abs() < 1e-4,
                    "{la:?} {lb:?} [{p}]: {got} != {}",
                    want + 0.5
                );
            }
            let fresh = product(&a, la, &b, lb, (m, k, n));
            let mut zeroed = vec![0.0; m * n];
            gemm(&a, la, &b, lb, m, k, n, 1.0, 0.0, &mut zeroed);
            assert_eq!(
                fresh, zeroed,
                "{la:?} {lb:?}: product differs from gemm into zeros"
            );
        }
    }
}
