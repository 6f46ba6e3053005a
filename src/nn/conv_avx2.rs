//! Direct AVX2 + FMA convolution kernels for layers with few output channels
//! ([`super::conv`]), where im2col + GEMM spends its time copying patches: the pose net's
//! first layer (9 channels, 7x7) has an im2col of 441 x 47 628 floats for 16 outputs.
//!
//! Outputs are taken 16 channels at a time (two vectors) and register-blocked over pixels
//! (forward) or taps (weight gradient), so that each load feeds several fused multiply-adds;
//! the forward pass takes one input channel at a time, so that the weights it reads (3 KB for
//! a 7x7 kernel) stay in L1 beside the input rows. The input gradient is taken 16 input
//! channels at a time, over blocks of output pixels. The input is read from a zero-padded
//! copy, so no tap is bounds-tested. The sums run in another order than the GEMM's, with fused
//! multiply-adds: results agree with the im2col + GEMM path to rounding (the tests in `conv`
//! state the tolerance), not bit for bit. Within a kernel the order is fixed by the shape, so
//! the thread count changes no result.
#![expect(
    unsafe_code,
    reason = "SIMD intrinsics, and unchecked reads of the padded input"
)]

use std::arch::x86_64::{
    __m256, _mm256_fmadd_ps, _mm256_loadu_ps, _mm256_set1_ps, _mm256_setzero_ps, _mm256_storeu_ps,
};
use std::ops::Range;

use rayon::prelude::*;

/// Lanes: output channels per vector.
const LANES: usize = 8;
/// Vectors of output channels a kernel computes at once.
const V: usize = 2;
/// Output channels a kernel computes at once.
pub(crate) const GROUP: usize = V * LANES;
/// Pixels a forward block computes at once (`V * PIXELS` accumulators).
pub(crate) const PIXELS: usize = 6;
/// The most outputs (or, for the input gradient, inputs) a layer may have for these kernels:
/// each group of outputs reads the whole input. At 128 (the pose net's fourth layer) they were
/// slower than im2col + GEMM.
const MAX_OUTPUTS: usize = 64;
/// Taps a weight-gradient block computes at once (`V * TAPS` accumulators).
const TAPS: usize = 6;

/// Whether this CPU runs these kernels (AVX2 and FMA; checked once, then cached by `std`).
pub(crate) fn available() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// Whether a layer with `outputs` channels has forward and weight-gradient kernels here.
pub(crate) fn supports(outputs: usize) -> bool {
    outputs > 0 && outputs.is_multiple_of(GROUP) && outputs <= MAX_OUTPUTS
}

/// Weights `outputs x taps` (OIHW) as the forward kernel reads them: per group of
/// [`GROUP`] outputs, `taps x GROUP`, so that one tap's outputs are contiguous vectors.
pub(crate) fn grouped(weight: &[f32], outputs: usize) -> Vec<f32> {
    let taps = weight.len() / outputs.max(1);
    (0..outputs / GROUP)
        .flat_map(|g| (0..taps).flat_map(move |t| (0..GROUP).map(move |o| (g * GROUP + o, t))))
        .map(|(o, t)| weight[o * taps + t])
        .collect()
}

/// A convolution's geometry over a padded input.
pub(crate) struct Shape {
    /// Output channels.
    pub outputs: usize,
    /// Stride.
    pub stride: usize,
    /// Output width.
    pub ow: usize,
}

/// An image zero-padded by `p` on every side: `channels x ph x pw`, `ph = h + 2p`,
/// `pw = w + 2p`, and each tap's offset within it.
pub(crate) struct Padded {
    pub(crate) data: Vec<f32>,
    pub(crate) pw: usize,
    /// The kernel's side `k`: `k * k` taps a channel.
    pub(crate) kernel: usize,
    /// Per tap `(c, ky, kx)`, in the weights' order, `c * ph * pw + ky * pw + kx`: a kernel
    /// row's `k` taps are `k` neighbouring floats.
    pub(crate) taps: Vec<usize>,
}

impl Padded {
    /// The `channels x h x w` image `x`, padded for a `k x k` kernel with padding `p`.
    pub(crate) fn new(x: &[f32], channels: usize, (h, w): (usize, usize), k: usize) -> Self {
        let p = (k - 1) / 2;
        let (ph, pw) = (h + 2 * p, w + 2 * p);
        let len = channels * ph * pw;
        // Each row written once, padding and all: zeroing the buffer first doubled the writes
        // (7 MB for the pose net's first layer).
        let mut data: Vec<f32> = Vec::with_capacity(len);
        data.spare_capacity_mut()[..len]
            .par_chunks_mut(pw)
            .enumerate()
            .with_min_len(64)
            .for_each(|(r, row)| {
                let (c, y) = (r / ph, r % ph);
                let zero = std::mem::MaybeUninit::new(0.0);
                match y.checked_sub(p).filter(|y| *y < h) {
                    Some(y) => {
                        let src = &x[(c * h + y) * w..][..w];
                        row[..p].fill(zero);
                        row[p..p + w]
                            .iter_mut()
                            .zip(src)
                            .for_each(|(d, v)| *d = std::mem::MaybeUninit::new(*v));
                        row[p + w..].fill(zero);
                    }
                    None => row.fill(zero),
                }
            });
        // SAFETY: the rows above cover the first `len` elements, each written.
        unsafe { data.set_len(len) };
        let taps = (0..channels)
            .flat_map(|c| (0..k).flat_map(move |ky| (0..k).map(move |kx| (c, ky, kx))))
            .map(|(c, ky, kx)| c * ph * pw + ky * pw + kx)
            .collect();
        Self {
            data,
            pw,
            kernel: k,
            taps,
        }
    }

    /// Taps a channel.
    pub(crate) fn per_channel(&self) -> usize {
        self.kernel * self.kernel
    }

    /// Where output pixel `(oy, ox)`'s window starts.
    pub(crate) fn base(&self, s: &Shape, oy: usize, ox: usize) -> usize {
        oy * s.stride * self.pw + ox * s.stride
    }

    /// Asserts that every tap of every output pixel of `rows` lies inside the image: the
    /// kernels then read it unchecked.
    fn check(&self, s: &Shape, rows: &Range<usize>) {
        if rows.is_empty() || s.ow == 0 {
            return;
        }
        let last = self.base(s, rows.end - 1, s.ow - 1) + self.taps.iter().max().unwrap_or(&0);
        assert!(last < self.data.len(), "the padded input is too small");
    }
}

/// A vector's lanes.
#[target_feature(enable = "avx2")]
fn lanes(v: __m256) -> [f32; LANES] {
    let mut out = [0.0; LANES];
    // SAFETY: `out` is 8 f32s, the 32 bytes that an unaligned store writes.
    unsafe { _mm256_storeu_ps(out.as_mut_ptr(), v) };
    out
}

/// The output rows `rows` of the convolution, channel-major (`outputs x rows * ow`), from
/// the weights as [`grouped`] orders them and `bias`.
pub(crate) fn forward_rows(
    s: &Shape,
    x: &Padded,
    wt: &[f32],
    bias: &[f32],
    rows: Range<usize>,
) -> Vec<f32> {
    assert!(
        available() && supports(s.outputs),
        "no kernel for this layer"
    );
    assert_eq!(
        wt.len(),
        x.taps.len() * s.outputs,
        "weights and taps differ"
    );
    assert_eq!(bias.len(), s.outputs, "one bias an output");
    x.check(s, &rows);
    let mut y = vec![0.0; s.outputs * rows.len() * s.ow];
    if super::conv_avx512::available() {
        // SAFETY: the CPU has AVX-512F (checked), and the taps and weights were checked above.
        unsafe { super::conv_avx512::forward_kernel(s, x, wt, bias, rows, &mut y) };
    } else {
        // SAFETY: the CPU has AVX2 and FMA (asserted above).
        unsafe { forward_kernel(s, x, wt, bias, rows, &mut y) };
    }
    y
}

/// [`forward_rows`], one group of outputs at a time, row by row, [`PIXELS`] pixels a block
/// (then one at a time). A row's sums are taken one input channel at a time (kept between
/// channels in `partial`), so that the weights a pass reads (one channel's taps, 3 KB for
/// the first layer) stay in L1 beside the input rows; the order of the sums is the taps'.
#[target_feature(enable = "avx2,fma")]
pub(crate) fn forward_kernel(
    s: &Shape,
    x: &Padded,
    wt: &[f32],
    bias: &[f32],
    rows: Range<usize>,
    y: &mut [f32],
) {
    let n = rows.len() * s.ow;
    let kk = x.per_channel();
    let groups = wt
        .chunks_exact(x.taps.len() * GROUP)
        .zip(bias.chunks_exact(GROUP));
    for (g, (wt, bias)) in groups.enumerate() {
        // SAFETY: `bias` holds `GROUP` floats.
        let b: [__m256; V] =
            std::array::from_fn(|v| unsafe { _mm256_loadu_ps(bias.as_ptr().add(v * LANES)) });
        let mut partial = vec![b; s.ow];
        for (t, oy) in rows.clone().enumerate() {
            partial.fill(b);
            for (wt, taps) in wt.chunks_exact(kk * GROUP).zip(x.taps.chunks_exact(kk)) {
                let mut blocks = partial.chunks_exact_mut(PIXELS);
                for (i, acc) in blocks.by_ref().enumerate() {
                    let base = x.base(s, oy, i * PIXELS);
                    let sums = pixels::<PIXELS>(
                        x,
                        (wt, taps),
                        std::array::from_fn(|j| acc[j]),
                        base,
                        s.stride,
                    );
                    acc.copy_from_slice(&sums);
                }
                let done = s.ow - s.ow % PIXELS;
                for (j, acc) in blocks.into_remainder().iter_mut().enumerate() {
                    let base = x.base(s, oy, done + j);
                    *acc = pixels::<1>(x, (wt, taps), [*acc], base, s.stride)[0];
                }
            }
            for (ox, a) in partial.iter().enumerate() {
                for (v, a) in a.iter().enumerate() {
                    for (l, value) in lanes(*a).into_iter().enumerate() {
                        y[(g * GROUP + v * LANES + l) * n + t * s.ow + ox] = value;
                    }
                }
            }
        }
    }
}

/// `P` output pixels, `stride` apart from the window at `base`: each tap's [`V`] weight
/// vectors (`taps.0`, a row of `GROUP` a tap) times each pixel's input at the tap's offset
/// (`taps.1`), onto `acc`.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn pixels<const P: usize>(
    x: &Padded,
    (wt, taps): (&[f32], &[usize]),
    mut acc: [[__m256; V]; P],
    base: usize,
    stride: usize,
) -> [[__m256; V]; P] {
    let data = x.data.as_ptr();
    for (w, off) in wt.chunks_exact(GROUP).zip(taps) {
        // SAFETY: each chunk holds `GROUP` floats.
        let w: [__m256; V] =
            std::array::from_fn(|v| unsafe { _mm256_loadu_ps(w.as_ptr().add(v * LANES)) });
        for (j, acc) in acc.iter_mut().enumerate() {
            // SAFETY: `Padded::check` bounds the last pixel's last tap by the data's length.
            let xv = _mm256_set1_ps(unsafe { *data.add(base + j * stride + off) });
            for (a, w) in acc.iter_mut().zip(&w) {
                *a = _mm256_fmadd_ps(xv, *w, *a);
            }
        }
    }
    acc
}

/// The weight gradient from the output rows `rows`: `outputs x taps` (OIHW),
/// `sum over pixels of dy * input`, where `dy` is those rows' output gradient pixel-major
/// (`rows * ow x outputs`).
pub(crate) fn weight_grad_rows(s: &Shape, x: &Padded, dy: &[f32], rows: Range<usize>) -> Vec<f32> {
    assert!(
        available() && supports(s.outputs),
        "no kernel for this layer"
    );
    assert_eq!(
        dy.len(),
        rows.len() * s.ow * s.outputs,
        "dy is not the rows'"
    );
    x.check(s, &rows);
    let mut dw = vec![0.0; s.outputs * x.taps.len()];
    let bases: Vec<usize> = rows
        .flat_map(|oy| (0..s.ow).map(move |ox| (oy, ox)))
        .map(|(oy, ox)| x.base(s, oy, ox))
        .collect();
    if super::conv_avx512::available() {
        // SAFETY: the CPU has AVX-512F (checked), and the rows' taps were checked above.
        unsafe { super::conv_avx512::weight_grad_kernel(s.outputs, x, dy, &bases, &mut dw) };
    } else {
        // SAFETY: the CPU has AVX2 and FMA (asserted above).
        unsafe { weight_grad_kernel(s.outputs, x, dy, &bases, &mut dw) };
    }
    dw
}

/// [`weight_grad_rows`], one group of outputs at a time, [`TAPS`] taps a block (then one at a
/// time); `bases` holds each pixel's window start.
#[target_feature(enable = "avx2,fma")]
pub(crate) fn weight_grad_kernel(
    outputs: usize,
    x: &Padded,
    dy: &[f32],
    bases: &[usize],
    dw: &mut [f32],
) {
    let taps = x.taps.len();
    for g in 0..outputs / GROUP {
        let mut store = |acc: &[[__m256; V]], first: usize| {
            for (t, a) in acc.iter().enumerate() {
                for (v, a) in a.iter().enumerate() {
                    for (l, value) in lanes(*a).into_iter().enumerate() {
                        dw[(g * GROUP + v * LANES + l) * taps + first + t] = value;
                    }
                }
            }
        };
        let group = (outputs, g * GROUP);
        let mut first = 0;
        while first + TAPS <= taps {
            let acc = tap_block::<TAPS>(x, &x.taps[first..first + TAPS], dy, group, bases);
            store(&acc, first);
            first += TAPS;
        }
        for first in first..taps {
            store(
                &tap_block::<1>(x, &x.taps[first..=first], dy, group, bases),
                first,
            );
        }
    }
}

/// The gradients of `T` taps' weights, for the [`GROUP`] outputs from `group.1` of the
/// `group.0`: over the pixels whose windows start at `bases`, their output gradient (rows of
/// `dy`) times the tap's input.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn tap_block<const T: usize>(
    x: &Padded,
    offsets: &[usize],
    dy: &[f32],
    (outputs, first): (usize, usize),
    bases: &[usize],
) -> [[__m256; V]; T] {
    let mut acc = [[_mm256_setzero_ps(); V]; T];
    let data = x.data.as_ptr();
    let offsets: [usize; T] = std::array::from_fn(|t| offsets[t]);
    for (g, base) in dy.chunks_exact(outputs).zip(bases) {
        let g = &g[first..first + GROUP];
        // SAFETY: `g` holds `GROUP` floats.
        let g: [__m256; V] =
            std::array::from_fn(|v| unsafe { _mm256_loadu_ps(g.as_ptr().add(v * LANES)) });
        for (acc, off) in acc.iter_mut().zip(offsets) {
            // SAFETY: `Padded::check` bounds every pixel's every tap by the data's length.
            let xv = _mm256_set1_ps(unsafe { *data.add(base + off) });
            for (a, g) in acc.iter_mut().zip(&g) {
                *a = _mm256_fmadd_ps(xv, *g, *a);
            }
        }
    }
    acc
}

/// Whether a layer with `inputs` input channels and stride `stride` has an input-gradient
/// kernel here ([`input_grad_rows`]).
pub(crate) fn supports_input_grad(inputs: usize, stride: usize) -> bool {
    inputs > 0 && inputs.is_multiple_of(GROUP) && inputs <= MAX_OUTPUTS && stride > 0
}

/// A layer's geometry for the input gradient.
pub(crate) struct Transposed {
    /// Input channels.
    pub inputs: usize,
    /// Output channels.
    pub outputs: usize,
    /// Kernel size (odd).
    pub kernel: usize,
    /// Stride.
    pub stride: usize,
    /// Input height and width.
    pub hw: (usize, usize),
    /// Output width.
    pub ow: usize,
}

/// Weights `outputs x inputs x k x k` (OIHW) as the input-gradient kernel reads them: per
/// group of [`GROUP`] inputs, per tap `(ky, kx)`, per output, the group's inputs contiguous.
pub(crate) fn by_input(weight: &[f32], t: &Transposed) -> Vec<f32> {
    let kk = t.kernel * t.kernel;
    (0..t.inputs / GROUP)
        .flat_map(|g| (0..kk).flat_map(move |tap| (0..t.outputs).map(move |o| (g, tap, o))))
        .flat_map(|(g, tap, o)| (0..GROUP).map(move |c| (o * t.inputs + g * GROUP + c) * kk + tap))
        .map(|i| weight[i])
        .collect()
}

/// The input gradient reached from the output rows `rows`, `sum over outputs and taps of
/// W * dy` scattered back: the first input row reached, and `inputs x span x w` over the
/// rows reached. `dy` is those rows' output gradient channel-major (`outputs x rows * ow`),
/// `wd` the weights as [`by_input`] orders them.
pub(crate) fn input_grad_rows(
    t: &Transposed,
    wd: &[f32],
    dy: &[f32],
    rows: Range<usize>,
) -> (usize, Vec<f32>) {
    assert!(
        available() && supports_input_grad(t.inputs, t.stride),
        "no kernel for this layer"
    );
    assert_eq!(
        wd.len(),
        t.outputs * t.inputs * t.kernel * t.kernel,
        "weights"
    );
    assert_eq!(
        dy.len(),
        t.outputs * rows.len() * t.ow,
        "dy is not the rows'"
    );
    let ((h, w), k, s) = (t.hw, t.kernel, t.stride);
    let p = (k - 1) / 2;
    if rows.is_empty() || t.ow == 0 {
        return (0, Vec::new());
    }
    // The rows reached, zero-padded: padded rows `rows.start * s ..`, each `pw` pixels of
    // `GROUP` channels, one such image a group.
    let (r0, span_p, pw) = (rows.start * s, (rows.len() - 1) * s + k, w + 2 * p);
    assert!(
        (t.ow - 1) * s + k <= pw,
        "the rows' windows leave the padded image"
    );
    let mut padded = vec![0.0; t.inputs * span_p * pw];
    if super::conv_avx512::available() {
        // SAFETY: the CPU has AVX-512F (checked).
        unsafe {
            super::conv_avx512::input_grad_kernel(t, wd, dy, rows.len(), (span_p, pw), &mut padded);
        }
    } else {
        // SAFETY: the CPU has AVX2 and FMA (asserted above).
        unsafe { input_grad_kernel(t, wd, dy, rows.len(), (span_p, pw), &mut padded) };
    }
    let first = r0.saturating_sub(p);
    let last = (r0 + span_p - p).min(h);
    let span = last - first;
    let mut dx = vec![0.0; t.inputs * span * w];
    dx.par_chunks_mut(w).enumerate().for_each(|(r, row)| {
        let (c, iy) = (r / span, first + r % span);
        let (g, l) = (c / GROUP, c % GROUP);
        let src = &padded[(g * span_p + iy + p - r0) * pw * GROUP..][..pw * GROUP];
        for (ix, d) in row.iter_mut().enumerate() {
            *d = src[(ix + p) * GROUP + l];
        }
    });
    (first, dx)
}

/// [`input_grad_rows`]' sums into the padded rows (`span_p x pw` pixels of [`GROUP`]
/// channels a group), one group of inputs at a time, [`PIXELS`] output pixels a block.
#[target_feature(enable = "avx2,fma")]
pub(crate) fn input_grad_kernel(
    t: &Transposed,
    wd: &[f32],
    dy: &[f32],
    rows: usize,
    (span_p, pw): (usize, usize),
    padded: &mut [f32],
) {
    let (k, s, ow) = (t.kernel, t.stride, t.ow);
    let n = rows * ow;
    let per_tap = t.outputs * GROUP;
    let groups = wd
        .chunks_exact(k * k * per_tap)
        .zip(padded.chunks_exact_mut(span_p * pw * GROUP));
    for (wd, out) in groups {
        let mut add = |acc: &[[__m256; V]], (row, col): (usize, usize)| {
            for (j, a) in acc.iter().enumerate() {
                let at = (row * pw + col + j * s) * GROUP;
                for (v, a) in a.iter().enumerate() {
                    let d = &mut out[at + v * LANES..][..LANES];
                    for (d, value) in d.iter_mut().zip(lanes(*a)) {
                        *d += value;
                    }
                }
            }
        };
        for r in 0..rows {
            let mut ox = 0;
            while ox < ow {
                let block = if ox + PIXELS <= ow { PIXELS } else { 1 };
                for (tap, w) in wd.chunks_exact(per_tap).enumerate() {
                    let (ky, kx) = (tap / k, tap % k);
                    let at = (r * s + ky, ox * s + kx);
                    if block == PIXELS {
                        add(&outputs_sum::<PIXELS>(w, dy, n, r * ow + ox), at);
                    } else {
                        add(&outputs_sum::<1>(w, dy, n, r * ow + ox), at);
                    }
                }
                ox += block;
            }
        }
    }
}

/// For `P` consecutive output pixels from `at` (of `n` a channel in `dy`), one tap's
/// `sum over outputs of dy * W` for a group of [`GROUP`] inputs (`w`: per output, the group).
#[target_feature(enable = "avx2,fma")]
#[inline]
fn outputs_sum<const P: usize>(w: &[f32], dy: &[f32], n: usize, at: usize) -> [[__m256; V]; P] {
    let mut acc = [[_mm256_setzero_ps(); V]; P];
    for (o, w) in w.chunks_exact(GROUP).enumerate() {
        // SAFETY: each chunk holds `GROUP` floats.
        let w: [__m256; V] =
            std::array::from_fn(|v| unsafe { _mm256_loadu_ps(w.as_ptr().add(v * LANES)) });
        let g = &dy[o * n + at..][..P];
        for (acc, g) in acc.iter_mut().zip(g) {
            let gv = _mm256_set1_ps(*g);
            for (a, w) in acc.iter_mut().zip(&w) {
                *a = _mm256_fmadd_ps(gv, *w, *a);
            }
        }
    }
    acc
}
