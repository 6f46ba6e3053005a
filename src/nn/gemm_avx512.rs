//! An AVX-512 GEMM kernel (issue #4). `gemm` 0.18 has AVX-512 microkernels only behind its
//! `nightly` feature, so on a stable toolchain it runs 8-lane AVX2 + FMA kernels; this one
//! keeps `MR` rows of up to 64 outputs (`NV` vectors of 16, the last one masked where the
//! panel ends mid-vector) in registers, at most 24 of the 32 vectors, with one broadcast of
//! `A` and one fused multiply-add a vector for each of `k` terms. [`super::gemm`] picks it
//! where the CPU has AVX-512F; its tests check it against a naive product.
//!
//! Each output element is the sum of its `k` products in order of `k`, one fused
//! multiply-add after another, whichever block of rows it falls in: a row's result does not
//! depend on how many rows the call has, so a product over a chunk of rows gives the rows of
//! the product over all of them bit for bit.
#![expect(
    unsafe_code,
    reason = "SIMD intrinsics, and raw pointers into the operands"
)]

use std::arch::x86_64::{
    __m512, __mmask16, _mm512_fmadd_ps, _mm512_mask_storeu_ps, _mm512_maskz_loadu_ps,
    _mm512_mul_ps, _mm512_set1_ps, _mm512_setzero_ps,
};

use super::gemm::Layout;

/// Terms of `k` per pass over the rows: the weight-gradient products sum over thousands of
/// rows, and a pass's slice of `B` (256 rows of `n`; 64 KB for the hash-grid field's 64)
/// stays in L2 while every block of output rows reads it.
const KC: usize = 256;

/// Whether this CPU runs the kernel (AVX-512F; checked once, then cached by `std`).
pub(crate) fn available() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
}

/// `out (m x n) = alpha * op(a) * op(b) + beta * out`, as `super::gemm::gemm_into` states it.
///
/// # Safety
/// The CPU has AVX-512F ([`available`]); `a` holds `m x k` floats and `b` `k x n`, with
/// `k > 0`; `out` points to `m * n` writable floats that alias neither, and initialised where
/// `beta` is not 0.
#[expect(clippy::too_many_arguments, reason = "the BLAS signature, named")]
pub(crate) unsafe fn gemm(
    a: &[f32],
    a_layout: Layout,
    b: &[f32],
    b_layout: Layout,
    (m, k, n): (usize, usize, usize),
    alpha: f32,
    beta: f32,
    out: *mut f32,
) {
    let (rsa, csa) = a_layout.strides(m, k);
    // The kernel reads `B` a row of `n` at a time, so a transposed `B` is copied row-major
    // first: `k x n` floats against the product's `m x k x n` multiply-adds (a dense layer's
    // weights, for its input gradient; a convolution tile's im2col columns, for its weight
    // gradient).
    let packed;
    let b = match b_layout {
        Layout::Normal => b,
        Layout::Transposed => {
            packed = (0..k * n)
                .map(|i| b[(i % n) * k + i / n])
                .collect::<Vec<f32>>();
            &packed
        }
    };
    for k0 in (0..k).step_by(KC) {
        let pass = Pass {
            a: a[k0 * csa..].as_ptr(),
            rsa,
            csa,
            b: b[k0 * n..].as_ptr(),
            n,
            kc: KC.min(k - k0),
            alpha,
            // The first pass scales what `out` held; the later ones add to it.
            beta: if k0 == 0 { beta } else { 1.0 },
        };
        // SAFETY: the caller's promises; `pass` starts at term `k0 < k` of both operands.
        // Blocks of 12 rows where a row's outputs fill at most 2 vectors, of 6 otherwise: 24
        // accumulators or fewer either way.
        unsafe {
            if n <= 32 {
                rows::<12>(&pass, m, out);
            } else {
                rows::<6>(&pass, m, out);
            }
        }
    }
}

/// One pass over the rows: terms `kc` of `A` (element `[i][t]` at `a + i * rsa + t * csa`)
/// and of `B` (row `t` at `b + t * n`).
struct Pass {
    a: *const f32,
    rsa: usize,
    csa: usize,
    b: *const f32,
    n: usize,
    kc: usize,
    alpha: f32,
    beta: f32,
}

/// Every row of `out` (`m` rows of `n`), `MR` at a time, then one at a time; each block of
/// rows a panel of up to 64 outputs after another, so that the block's slice of `A` stays in
/// L1 while the pass's slice of `B` stays in L2.
///
/// # Safety
/// As [`gemm`]'s, for the pass's terms.
#[target_feature(enable = "avx512f")]
unsafe fn rows<const MR: usize>(pass: &Pass, m: usize, out: *mut f32) {
    let mut i = 0;
    while i < m {
        let height = if i + MR <= m { MR } else { 1 };
        for j in (0..pass.n).step_by(64) {
            let width = (pass.n - j).min(64);
            // The last vector's lanes inside the panel (all 16 where it is whole).
            let lanes = (width - 1) % 16 + 1;
            let last = (u32::MAX >> (32 - lanes)) as __mmask16;
            let at = Panel {
                first: i,
                col: j,
                last,
            };
            // SAFETY: rows `i..i + height` lie inside `A`'s `m` rows and `out`'s, and the
            // panel's `width` columns from `j` inside `B`'s and `out`'s `n`.
            unsafe {
                match (height == MR, width.div_ceil(16)) {
                    (true, 1) => block::<MR, 1>(pass, &at, out),
                    (true, 2) => block::<MR, 2>(pass, &at, out),
                    (true, 3) => block::<MR, 3>(pass, &at, out),
                    (true, _) => block::<MR, 4>(pass, &at, out),
                    (false, 1) => block::<1, 1>(pass, &at, out),
                    (false, 2) => block::<1, 2>(pass, &at, out),
                    (false, 3) => block::<1, 3>(pass, &at, out),
                    (false, _) => block::<1, 4>(pass, &at, out),
                }
            }
        }
        i += height;
    }
}

/// Where a block writes: rows from `first`, columns from `col`, and the lanes of its last
/// vector that lie inside the panel.
struct Panel {
    first: usize,
    col: usize,
    last: __mmask16,
}

/// Rows `first..first + MR`, columns `col..` (`NV` vectors, the last masked by `last`) of
/// `out`: `alpha * sum over t of A[i][t] * B[t][j] + beta * out[i][j]`.
///
/// # Safety
/// As [`rows`], with `first + MR <= m` and the panel's lanes inside `n`.
#[target_feature(enable = "avx512f")]
unsafe fn block<const MR: usize, const NV: usize>(pass: &Pass, at: &Panel, out: *mut f32) {
    let mask = |v: usize| if v + 1 == NV { at.last } else { u16::MAX };
    let mut acc = [[_mm512_setzero_ps(); NV]; MR];
    let mut bv = [_mm512_setzero_ps(); NV];
    // SAFETY: every pointer formed below is inside its operand, where its lanes are not
    // masked off (masked lanes are neither read nor written, and do not fault): `A`'s rows
    // `first..first + MR` and terms `0..kc` of this pass, `B`'s rows `0..kc` and `out`'s rows
    // `first..first + MR`, each at the panel's columns; `out` is read only where `beta` is not
    // 0, where the caller has initialised it.
    unsafe {
        let a = pass.a.add(at.first * pass.rsa);
        for t in 0..pass.kc {
            let bt = pass.b.add(t * pass.n + at.col);
            for (v, b) in bv.iter_mut().enumerate() {
                *b = _mm512_maskz_loadu_ps(mask(v), bt.add(16 * v));
            }
            let a_t = a.add(t * pass.csa);
            for (r, acc) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*a_t.add(r * pass.rsa));
                for (acc, b) in acc.iter_mut().zip(&bv) {
                    *acc = _mm512_fmadd_ps(av, *b, *acc);
                }
            }
        }
        let (alpha, beta) = (_mm512_set1_ps(pass.alpha), _mm512_set1_ps(pass.beta));
        for (r, acc) in acc.iter().enumerate() {
            let row = out.add((at.first + r) * pass.n + at.col);
            for (v, acc) in acc.iter().enumerate() {
                let o = row.add(16 * v);
                let scaled: __m512 = _mm512_mul_ps(alpha, *acc);
                let value = if pass.beta == 0.0 {
                    scaled
                } else {
                    _mm512_fmadd_ps(beta, _mm512_maskz_loadu_ps(mask(v), o), scaled)
                };
                _mm512_mask_storeu_ps(o, mask(v), value);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_values;

    /// `alpha * op(a) * op(b) + beta * c`, in f64, term by term.
    #[expect(clippy::too_many_arguments, reason = "the BLAS signature, named")]
    fn naive(
        a: &[f32],
        at: bool,
        b: &[f32],
        bt: bool,
        (m, k, n): (usize, usize, usize),
        alpha: f32,
        beta: f32,
        c: &[f32],
    ) -> Vec<f64> {
        let ga = |i: usize, t: usize| f64::from(if at { a[t * m + i] } else { a[i * k + t] });
        let gb = |t: usize, j: usize| f64::from(if bt { b[j * k + t] } else { b[t * n + j] });
        (0..m * n)
            .map(|p| {
                let sum: f64 = (0..k).map(|t| ga(p / n, t) * gb(t, p % n)).sum();
                f64::from(alpha) * sum + f64::from(beta) * f64::from(c[p])
            })
            .collect()
    }

    fn run(
        (a, la): (&[f32], Layout),
        (b, lb): (&[f32], Layout),
        shape: (usize, usize, usize),
        (alpha, beta): (f32, f32),
        c: &[f32],
    ) -> Vec<f32> {
        let mut out = c.to_vec();
        // SAFETY: the callers skip where the CPU lacks AVX-512F and give shapes that fit.
        unsafe { gemm(a, la, b, lb, shape, alpha, beta, out.as_mut_ptr()) };
        out
    }

    #[test]
    fn the_avx512_kernel_matches_the_naive_product() {
        if !available() {
            eprintln!("skipped: this CPU lacks AVX-512F");
            return;
        }
        let layouts = [
            (Layout::Normal, Layout::Normal),
            (Layout::Transposed, Layout::Normal),
            (Layout::Normal, Layout::Transposed),
            (Layout::Transposed, Layout::Transposed),
        ];
        // Row counts around each block height (6, 12), `k` past a pass (`KC`), every panel
        // width and more than one panel.
        for (m, k, n) in [
            (1, 1, 16),
            (7, 3, 64),
            (13, 32, 64),
            (64, 600, 64),
            (9, 300, 256),
            (14, 20, 80),
            (19, 63, 4),
            (7, 33, 63),
            (13, 5, 100),
            (6, 70, 1),
            (25, 64, 32),
            (17, 4, 48),
            (30, 257, 16),
        ] {
            let a = test_values(1 + m as u32, m * k);
            let b = test_values(2 + k as u32, k * n);
            let c = test_values(3, m * n);
            for (la, lb) in layouts {
                for (alpha, beta) in [(1.0, 0.0), (0.5, 1.0), (-2.0, 0.25)] {
                    let got = run((&a, la), (&b, lb), (m, k, n), (alpha, beta), &c);
                    let want = naive(
                        &a,
                        la == Layout::Transposed,
                        &b,
                        lb == Layout::Transposed,
                        (m, k, n),
                        alpha,
                        beta,
                        &c,
                    );
                    // f32 sums of up to 600 terms of size 1 against an f64 reference.
                    let tol = 1e-5 * (k as f64).max(1.0) * f64::from(alpha.abs().max(1.0));
                    for (p, (g, w)) in got.iter().zip(&want).enumerate() {
                        assert!(
                            (f64::from(*g) - w).abs() <= tol,
                            "{m}x{k}x{n} {la:?} {lb:?} alpha {alpha} beta {beta} [{p}]: \
                             kernel {g}, naive {w}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn a_rows_result_does_not_depend_on_the_rows_beside_it() {
        if !available() {
            eprintln!("skipped: this CPU lacks AVX-512F");
            return;
        }
        let (m, k, n) = (31, 64, 64);
        let a = test_values(5, m * k);
        let b = test_values(6, k * n);
        let all = run(
            (&a, Layout::Normal),
            (&b, Layout::Normal),
            (m, k, n),
            (1.0, 0.0),
            &vec![0.0; m * n],
        );
        // Rows 5..18: a block of 12 and one alone where the whole product had other blocks.
        let part = run(
            (&a[5 * k..18 * k], Layout::Normal),
            (&b, Layout::Normal),
            (13, k, n),
            (1.0, 0.0),
            &vec![0.0; 13 * n],
        );
        assert_eq!(part, all[5 * n..18 * n], "rows 5..18 differ");
    }
}
