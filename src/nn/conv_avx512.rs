//! AVX-512 versions of `conv_avx2`'s kernels: a group of 16 channels is one 512-bit vector,
//! so each tap's weights (or each pixel's output gradient) are one load and each input value
//! one broadcast fused multiply-add, over blocks of [`PIXELS`] pixels (forward), [`TAPS`] taps
//! (weight gradient) or the AVX2 kernel's 6 pixels (input gradient). The forward kernel takes
//! two groups at a time where there are two, and a lone group's output rows two at a time, so
//! that each broadcast feeds two fused multiply-adds; the weight gradient of a lone group takes
//! a kernel row of taps for two neighbouring pixels at once, to the same end.
//!
//! Every lane does the AVX2 kernel's arithmetic in the same order (forward: from the bias,
//! input channel by channel, tap by tap; weight gradient: pixel by pixel; input gradient:
//! output by output, then the taps' sums block by block), so the results are the AVX2
//! kernels' bit for bit (the tests below assert it): a CPU with AVX-512 changes no result of
//! the pose net. On the Zen 5 machine (`sanerf-bench pose-net --layers`, one thread, medians
//! of four alternating rounds) the first three layers' forward passes took 0.73x, 0.79x and
//! 0.88x the AVX2 kernels' time, and their backward passes about 0.90x, 0.83x and 0.88x; then
//! (five alternating rounds each) the two groups at a time 0.80x and 0.83x the second and third
//! layers' forward time, and the pairs of rows 0.85x the first layer's; the weight gradient by
//! kernel rows 0.84x the first layer's backward time (alternating inside one process).
//!
//! Tried and not kept: an input split by column parity, so that 16 neighbouring output pixels
//! are one vector load a tap (blocks of 4 outputs by 6 vectors): the same time on the first
//! layer, 0.85x on the third; and two rows of two groups (6 pixels a block): 1.75x slower.
#![expect(
    unsafe_code,
    reason = "SIMD intrinsics, and unchecked reads of the padded input"
)]

use std::arch::x86_64::{
    __m512, _mm512_add_ps, _mm512_fmadd_ps, _mm512_loadu_ps, _mm512_set1_ps, _mm512_setzero_ps,
    _mm512_storeu_ps,
};
use std::ops::Range;

use super::conv_avx2::{GROUP, PIXELS as GRAD_PIXELS, Padded, Shape, Transposed};

const _: () = assert!(GROUP == 16, "a group of channels is one 512-bit vector");

/// Pixels a forward block computes at once (one accumulator each).
const PIXELS: usize = 12;
/// Taps a weight-gradient block computes at once (one accumulator each).
const TAPS: usize = 12;
/// Groups of outputs the forward kernel computes at once.
const GANG: usize = 2;

/// Whether this CPU runs this kernel (AVX-512F; checked once, then cached by `std`).
pub(crate) fn available() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
}

/// `conv_avx2::forward_rows`' sums into `y` (zeroed, `outputs x rows * ow`).
///
/// # Safety
/// The CPU has AVX-512F; the caller has checked the taps of `rows` against `x`
/// (`Padded::check`) and the weights' length.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn forward_kernel(
    s: &Shape,
    x: &Padded,
    wt: &[f32],
    bias: &[f32],
    rows: Range<usize>,
    y: &mut [f32],
) {
    let per_group = x.taps.len() * GROUP;
    let groups: Vec<(&[f32], &[f32])> = wt
        .chunks_exact(per_group)
        .zip(bias.chunks_exact(GROUP))
        .collect();
    // Two groups at a time where there are two: each input value's broadcast then feeds two
    // fused multiply-adds. A single group of a stride-2 layer (the pose net's first layer's 16
    // outputs) takes its rows two at a time instead.
    for (i, gs) in groups.chunks(GANG).enumerate() {
        let first = i * GANG;
        // SAFETY: as this function's.
        unsafe {
            match gs {
                [a, b] => gang::<2>(s, x, [*a, *b], rows.clone(), first, y),
                [a] if s.stride == 2 => paired(s, x, *a, rows.clone(), first, y),
                [a] => gang::<1>(s, x, [*a], rows.clone(), first, y),
                _ => unreachable!("chunks of at most GANG"),
            }
        }
    }
}

/// [`forward_kernel`]'s sums for the `G` groups of outputs from group `first`, given as their
/// grouped weights and biases, row by row.
///
/// # Safety
/// As [`forward_kernel`]'s.
#[target_feature(enable = "avx512f")]
unsafe fn gang<const G: usize>(
    s: &Shape,
    x: &Padded,
    groups: [(&[f32], &[f32]); G],
    rows: Range<usize>,
    first: usize,
    y: &mut [f32],
) {
    let n = rows.len() * s.ow;
    // SAFETY: each bias chunk holds `GROUP` (16) floats.
    let b: [__m512; G] = groups.map(|g| unsafe { _mm512_loadu_ps(g.1.as_ptr()) });
    let mut partial = vec![b; s.ow];
    for (t, oy) in rows.enumerate() {
        partial.fill(b);
        // SAFETY: as this function's.
        unsafe { row(s, x, groups.map(|g| g.0), oy, &mut partial) };
        store(&partial, (first, t, s.ow, n), y);
    }
}

/// [`gang`] for the one group `(weights, bias)` of a stride-2 layer, its rows two at a time
/// ([`pair`]), a last odd row alone.
///
/// # Safety
/// As [`forward_kernel`]'s.
#[target_feature(enable = "avx512f")]
unsafe fn paired(
    s: &Shape,
    x: &Padded,
    (weights, bias): (&[f32], &[f32]),
    rows: Range<usize>,
    first: usize,
    y: &mut [f32],
) {
    let n = rows.len() * s.ow;
    // SAFETY: the bias chunk holds `GROUP` (16) floats.
    let b = [unsafe { _mm512_loadu_ps(bias.as_ptr()) }];
    let (mut upper, mut lower) = (vec![b; s.ow], vec![b; s.ow]);
    for t in (0..rows.len()).step_by(2) {
        upper.fill(b);
        let oy = rows.start + t;
        if t + 1 < rows.len() {
            lower.fill(b);
            // SAFETY: as this function's; both rows are among the checked ones.
            unsafe { pair(s, x, weights, oy, (&mut upper, &mut lower)) };
            store(&lower, (first, t + 1, s.ow, n), y);
        } else {
            // SAFETY: as this function's.
            unsafe { row(s, x, [weights], oy, &mut upper) };
        }
        store(&upper, (first, t, s.ow, n), y);
    }
}

/// Writes a row's sums (`G` groups a pixel) into `y` (`outputs x n`, the row `t`'s `ow`
/// pixels from `t * ow`), from group `first`.
#[target_feature(enable = "avx512f")]
fn store<const G: usize>(
    partial: &[[__m512; G]],
    (first, t, ow, n): (usize, usize, usize, usize),
    y: &mut [f32],
) {
    for (ox, a) in partial.iter().enumerate() {
        for (i, v) in a.iter().enumerate() {
            for (l, value) in lanes(*v).into_iter().enumerate() {
                y[((first + i) * GROUP + l) * n + t * ow + ox] = value;
            }
        }
    }
}

/// Output row `oy`'s sums onto `partial`, input channel by input channel, [`PIXELS`] pixels
/// a block.
///
/// # Safety
/// As [`forward_kernel`]'s, for this row.
#[target_feature(enable = "avx512f")]
unsafe fn row<const G: usize>(
    s: &Shape,
    x: &Padded,
    weights: [&[f32]; G],
    oy: usize,
    partial: &mut [[__m512; G]],
) {
    let kk = x.per_channel();
    for (c, taps) in x.taps.chunks_exact(kk).enumerate() {
        let w = weights.map(|g| &g[c * kk * GROUP..(c + 1) * kk * GROUP]);
        let mut blocks = partial.chunks_exact_mut(PIXELS);
        for (i, acc) in blocks.by_ref().enumerate() {
            let base = x.base(s, oy, i * PIXELS);
            let start = std::array::from_fn(|j| acc[j]);
            // SAFETY: the caller checked every tap of these pixels.
            let sums = unsafe {
                if s.stride == 2 {
                    pixels::<PIXELS, G, 2>(x, (w, taps), start, base, 2)
                } else {
                    pixels::<PIXELS, G, 0>(x, (w, taps), start, base, s.stride)
                }
            };
            acc.copy_from_slice(&sums);
        }
        let done = s.ow - s.ow % PIXELS;
        for (j, acc) in blocks.into_remainder().iter_mut().enumerate() {
            let base = x.base(s, oy, done + j);
            // SAFETY: as above.
            *acc = unsafe { pixels::<1, G, 0>(x, (w, taps), [*acc], base, s.stride)[0] };
        }
    }
}

/// Output rows `oy` and `oy + 1` of one group of a stride-2 layer at once, onto `upper` and
/// `lower`: the lower row's tap row `ky` is the upper's `ky + 2`, so each input value of the
/// rows they share feeds both rows' sums, one load for two fused multiply-adds (the first
/// layer has 16 outputs, one vector, so a row alone spends a load on each). Each sum still
/// takes its taps in order, input channel, then row, then column.
///
/// # Safety
/// As [`forward_kernel`]'s, for both rows.
#[target_feature(enable = "avx512f")]
unsafe fn pair(
    s: &Shape,
    x: &Padded,
    weights: &[f32],
    oy: usize,
    (upper, lower): (&mut [[__m512; 1]], &mut [[__m512; 1]]),
) {
    let (k, kk) = (x.kernel, x.per_channel());
    for (c, taps) in x.taps.chunks_exact(kk).enumerate() {
        let w = &weights[c * kk * GROUP..(c + 1) * kk * GROUP];
        let mut blocks = upper
            .chunks_exact_mut(PIXELS)
            .zip(lower.chunks_exact_mut(PIXELS));
        for (i, (a, b)) in blocks.by_ref().enumerate() {
            let base = x.base(s, oy, i * PIXELS) + taps[0];
            let start = (
                std::array::from_fn(|j| a[j][0]),
                std::array::from_fn(|j| b[j][0]),
            );
            // SAFETY: the caller checked every tap of these pixels in both rows.
            let (sa, sb) = unsafe { pixels_pair::<PIXELS>(x, w, k, start, base) };
            a.iter_mut().zip(sa).for_each(|(a, v)| a[0] = v);
            b.iter_mut().zip(sb).for_each(|(b, v)| b[0] = v);
        }
        let done = s.ow - s.ow % PIXELS;
        let rest = upper[done..].iter_mut().zip(&mut lower[done..]);
        for (j, (a, b)) in rest.enumerate() {
            let base = x.base(s, oy, done + j) + taps[0];
            // SAFETY: as above.
            let (sa, sb) = unsafe { pixels_pair::<1>(x, w, k, ([a[0]], [b[0]]), base) };
            (a[0], b[0]) = (sa[0], sb[0]);
        }
    }
}

/// [`pair`]'s sums for `P` pixels of one input channel (weights `w`, `k x k` taps of `GROUP`),
/// whose upper row's window starts at `base` in that channel.
///
/// # Safety
/// Every tap of the `P` pixels in both rows lies inside `x`.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn pixels_pair<const P: usize>(
    x: &Padded,
    w: &[f32],
    k: usize,
    (mut a, mut b): ([__m512; P], [__m512; P]),
    base: usize,
) -> ([__m512; P], [__m512; P]) {
    let data = x.data.as_ptr();
    // SAFETY: `w` holds `k * k` taps of `GROUP` floats.
    let weight =
        |ky: usize, kx: usize| unsafe { _mm512_loadu_ps(w.as_ptr().add((ky * k + kx) * GROUP)) };
    // Input row `j` of the window: the upper row's tap row `j`, the lower's `j - 2`.
    for j in 0..k + 2 {
        for kx in 0..k {
            let at = base + j * x.pw + kx;
            // SAFETY: the caller bounds both rows' taps by the data's length.
            let input = |p: usize| _mm512_set1_ps(unsafe { *data.add(at + 2 * p) });
            match (j < k, j >= 2) {
                (true, false) => {
                    let wa = weight(j, kx);
                    for (p, a) in a.iter_mut().enumerate() {
                        *a = _mm512_fmadd_ps(input(p), wa, *a);
                    }
                }
                (true, true) => {
                    let (wa, wb) = (weight(j, kx), weight(j - 2, kx));
                    for (p, (a, b)) in a.iter_mut().zip(b.iter_mut()).enumerate() {
                        let v = input(p);
                        *a = _mm512_fmadd_ps(v, wa, *a);
                        *b = _mm512_fmadd_ps(v, wb, *b);
                    }
                }
                (false, _) => {
                    let wb = weight(j - 2, kx);
                    for (p, b) in b.iter_mut().enumerate() {
                        *b = _mm512_fmadd_ps(input(p), wb, *b);
                    }
                }
            }
        }
    }
    (a, b)
}

/// `P` output pixels, `stride` apart from the window at `base` (`S` where not 0), for `G`
/// groups of outputs: each tap's weight vectors (`taps.0`, each a row of `GROUP` a tap) times
/// each pixel's input at the tap's offset (`taps.1`), onto `acc`.
///
/// # Safety
/// Every tap of the `P` pixels lies inside `x`.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn pixels<const P: usize, const G: usize, const S: usize>(
    x: &Padded,
    (wt, taps): ([&[f32]; G], &[usize]),
    mut acc: [[__m512; G]; P],
    base: usize,
    stride: usize,
) -> [[__m512; G]; P] {
    let stride = if S > 0 { S } else { stride };
    let data = x.data.as_ptr();
    for (t, off) in taps.iter().enumerate() {
        // SAFETY: each group's row holds `GROUP` (16) floats a tap.
        let w: [__m512; G] =
            std::array::from_fn(|i| unsafe { _mm512_loadu_ps(wt[i].as_ptr().add(t * GROUP)) });
        for a in acc.iter_mut().enumerate() {
            let (j, a) = a;
            // SAFETY: the caller bounds every pixel's every tap by the data's length.
            let xv = _mm512_set1_ps(unsafe { *data.add(base + j * stride + off) });
            for (a, w) in a.iter_mut().zip(&w) {
                *a = _mm512_fmadd_ps(xv, *w, *a);
            }
        }
    }
    acc
}

/// A vector's lanes.
#[target_feature(enable = "avx512f")]
fn lanes(v: __m512) -> [f32; GROUP] {
    let mut out = [0.0; GROUP];
    // SAFETY: `out` is 16 f32s, the 64 bytes that an unaligned store writes.
    unsafe { _mm512_storeu_ps(out.as_mut_ptr(), v) };
    out
}

/// `conv_avx2::weight_grad_rows`' sums into `dw` (`outputs x taps`), one group of outputs
/// at a time, [`TAPS`] taps a block (then one at a time); `bases` holds each pixel's window
/// start.
///
/// # Safety
/// The CPU has AVX-512F; every tap of every pixel lies inside `x` (`Padded::check`), and `dy`
/// holds `outputs` floats for each of `bases`.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn weight_grad_kernel(
    outputs: usize,
    x: &Padded,
    dy: &[f32],
    bases: &[usize],
    dw: &mut [f32],
) {
    let taps = x.taps.len();
    if outputs == GROUP {
        // SAFETY: as this function's.
        match x.kernel {
            7 => return unsafe { by_kernel_row::<7>(x, dy, bases, dw) },
            5 => return unsafe { by_kernel_row::<5>(x, dy, bases, dw) },
            3 => return unsafe { by_kernel_row::<3>(x, dy, bases, dw) },
            _ => {}
        }
    }
    for g in 0..outputs / GROUP {
        let mut store = |acc: &[__m512], first: usize| {
            for (t, a) in acc.iter().enumerate() {
                for (l, value) in lanes(*a).into_iter().enumerate() {
                    dw[(g * GROUP + l) * taps + first + t] = value;
                }
            }
        };
        let group = (outputs, g * GROUP);
        let mut first = 0;
        while first + TAPS <= taps {
            // SAFETY: the caller bounds every pixel's every tap.
            let acc =
                unsafe { tap_block::<TAPS>(x, &x.taps[first..first + TAPS], dy, group, bases) };
            store(&acc, first);
            first += TAPS;
        }
        for first in first..taps {
            // SAFETY: as above.
            let acc = unsafe { tap_block::<1>(x, &x.taps[first..=first], dy, group, bases) };
            store(&acc, first);
        }
    }
}

/// [`weight_grad_kernel`] for a layer of one group of outputs (the pose net's first layer's
/// 16) and `K x K` taps, one kernel row `(c, ky)` at a time: its `K` taps' inputs for two
/// neighbouring pixels of an output row (stride 2, windows 2 apart) are `K + 2` neighbouring
/// floats (`Padded::taps`), so each broadcast feeds up to two fused multiply-adds, where a
/// block of taps spent one load on each. Each tap's sum still runs pixel by pixel in order.
///
/// # Safety
/// As [`weight_grad_kernel`]'s, and `K` is `x`'s kernel.
#[target_feature(enable = "avx512f")]
unsafe fn by_kernel_row<const K: usize>(x: &Padded, dy: &[f32], bases: &[usize], dw: &mut [f32]) {
    debug_assert_eq!(x.kernel, K, "the kernel's side");
    let taps = x.taps.len();
    let data = x.data.as_ptr();
    for (r, row) in x.taps.chunks_exact(K).enumerate() {
        let mut acc = [_mm512_setzero_ps(); K];
        let mut p = 0;
        while p < bases.len() {
            let at = bases[p] + row[0];
            // SAFETY: `dy` holds `GROUP` (16) floats a pixel (this function's contract).
            let g0 = unsafe { _mm512_loadu_ps(dy.as_ptr().add(p * GROUP)) };
            // SAFETY: the caller bounds every pixel's every tap by the data's length.
            let input = |i: usize| _mm512_set1_ps(unsafe { *data.add(at + i) });
            if p + 1 < bases.len() && bases[p + 1] == bases[p] + 2 {
                // SAFETY: as above, for the next pixel.
                let g1 = unsafe { _mm512_loadu_ps(dy.as_ptr().add((p + 1) * GROUP)) };
                // Input `i` is tap `i` of pixel `p` and tap `i - 2` of pixel `p + 1`; each
                // tap takes pixel `p` first.
                for i in 0..K + 2 {
                    let xv = input(i);
                    if i < K {
                        acc[i] = _mm512_fmadd_ps(xv, g0, acc[i]);
                    }
                    if i >= 2 {
                        acc[i - 2] = _mm512_fmadd_ps(xv, g1, acc[i - 2]);
                    }
                }
                p += 2;
            } else {
                for (i, a) in acc.iter_mut().enumerate() {
                    *a = _mm512_fmadd_ps(input(i), g0, *a);
                }
                p += 1;
            }
        }
        for (kx, a) in acc.iter().enumerate() {
            for (l, value) in lanes(*a).into_iter().enumerate() {
                dw[l * taps + r * K + kx] = value;
            }
        }
    }
}

/// The gradients of `T` taps' weights, for the [`GROUP`] outputs from `group.1` of the
/// `group.0`: over the pixels whose windows start at `bases`, their output gradient (rows of
/// `dy`) times the tap's input.
///
/// # Safety
/// Every pixel's every tap lies inside `x`.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn tap_block<const T: usize>(
    x: &Padded,
    offsets: &[usize],
    dy: &[f32],
    (outputs, first): (usize, usize),
    bases: &[usize],
) -> [__m512; T] {
    let mut acc = [_mm512_setzero_ps(); T];
    let data = x.data.as_ptr();
    let offsets: [usize; T] = std::array::from_fn(|t| offsets[t]);
    for (g, base) in dy.chunks_exact(outputs).zip(bases) {
        let g = &g[first..first + GROUP];
        // SAFETY: `g` holds `GROUP` (16) floats.
        let g = unsafe { _mm512_loadu_ps(g.as_ptr()) };
        for (a, off) in acc.iter_mut().zip(offsets) {
            // SAFETY: the caller bounds every pixel's every tap by the data's length.
            let xv = _mm512_set1_ps(unsafe { *data.add(base + off) });
            *a = _mm512_fmadd_ps(xv, g, *a);
        }
    }
    acc
}

/// `conv_avx2::input_grad_rows`' sums into the padded rows (`span_p x pw` pixels of
/// [`GROUP`] channels a group), one group of inputs at a time, `conv_avx2`'s blocks of output
/// pixels (then one at a time); `rows` output rows of `dy`. The blocks must be the AVX2
/// kernel's: neighbouring pixels' windows overlap, and the blocks set the order in which their
/// taps add to a shared input pixel.
///
/// # Safety
/// The CPU has AVX-512F; the shapes are those `input_grad_rows` asserts.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn input_grad_kernel(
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
        let mut add = |acc: &[__m512], (row, col): (usize, usize)| {
            for (j, a) in acc.iter().enumerate() {
                let d = &mut out[(row * pw + col + j * s) * GROUP..][..GROUP];
                // SAFETY: `d` holds `GROUP` (16) floats, what a load and a store touch.
                unsafe {
                    _mm512_storeu_ps(
                        d.as_mut_ptr(),
                        _mm512_add_ps(_mm512_loadu_ps(d.as_ptr()), *a),
                    );
                };
            }
        };
        for r in 0..rows {
            let mut ox = 0;
            while ox < ow {
                let block = if ox + GRAD_PIXELS <= ow {
                    GRAD_PIXELS
                } else {
                    1
                };
                for (tap, w) in wd.chunks_exact(per_tap).enumerate() {
                    let at = (r * s + tap / k, ox * s + tap % k);
                    if block == GRAD_PIXELS {
                        add(&outputs_sum::<GRAD_PIXELS>(w, dy, n, r * ow + ox), at);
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
#[target_feature(enable = "avx512f")]
#[inline]
fn outputs_sum<const P: usize>(w: &[f32], dy: &[f32], n: usize, at: usize) -> [__m512; P] {
    let mut acc = [_mm512_setzero_ps(); P];
    for (o, w) in w.chunks_exact(GROUP).enumerate() {
        // SAFETY: each chunk holds `GROUP` (16) floats.
        let w = unsafe { _mm512_loadu_ps(w.as_ptr()) };
        let g = &dy[o * n + at..][..P];
        for (a, g) in acc.iter_mut().zip(g) {
            *a = _mm512_fmadd_ps(_mm512_set1_ps(*g), w, *a);
        }
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::super::conv_avx2::{self as avx2, Padded, Shape};
    use super::super::test_values;

    /// The pose net's first three layers' channels and kernels, and one with few inputs.
    // 48 outputs: a pair of groups, then one alone.
    const LAYERS: [(usize, usize, usize); 5] = [
        (9, 16, 7),
        (16, 32, 5),
        (32, 64, 3),
        (3, 16, 3),
        (16, 48, 3),
    ];

    /// Whether both kernels run here; if not, says that the test is skipped.
    fn runs() -> bool {
        let both = super::available() && avx2::available();
        if !both {
            eprintln!("skipped: this CPU lacks AVX-512F or AVX2");
        }
        both
    }

    /// A stride-2 layer's padded input (`inputs x h x w`), shape, and output rows from a third
    /// of the way down (rows that do not start at the top).
    fn case(
        (inputs, outputs, k): (usize, usize, usize),
        (h, w): (usize, usize),
    ) -> (Padded, Shape, std::ops::Range<usize>) {
        let x = test_values(inputs as u32, inputs * h * w);
        let p = (k - 1) / 2;
        let (oh, ow) = ((h + 2 * p - k) / 2 + 1, (w + 2 * p - k) / 2 + 1);
        let s = Shape {
            outputs,
            stride: 2,
            ow,
        };
        (Padded::new(&x, inputs, (h, w), k), s, oh / 3..oh)
    }

    /// Where `a` and `b` first differ in their bits, if anywhere.
    fn first_difference(a: &[f32], b: &[f32]) -> Option<(usize, f32, f32)> {
        assert_eq!(a.len(), b.len());
        let at = a
            .iter()
            .zip(b)
            .position(|(x, y)| x.to_bits() != y.to_bits())?;
        Some((at, a[at], b[at]))
    }

    #[test]
    fn the_avx512_forward_kernel_equals_the_avx2_one_bit_for_bit() {
        if !runs() {
            return;
        }
        // Widths whose output rows end in a partial block of pixels; even and odd counts
        // of rows (a single group takes them in pairs).
        for layer in LAYERS {
            for hw in [(9, 31), (12, 50), (5, 2), (7, 20)] {
                let (x, s, rows) = case(layer, hw);
                let (inputs, outputs, k) = layer;
                let wt = avx2::grouped(&test_values(7, outputs * inputs * k * k), outputs);
                let bias = test_values(9, outputs);
                // `forward_rows` asserts the shapes and bounds that the kernels rely on.
                let dispatched = avx2::forward_rows(&s, &x, &wt, &bias, rows.clone());
                let n = outputs * rows.len() * s.ow;
                let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
                // SAFETY: the CPU has both kernels' features (checked above), and
                // `forward_rows` checked these rows' taps and the weights.
                unsafe {
                    avx2::forward_kernel(&s, &x, &wt, &bias, rows.clone(), &mut a);
                    super::forward_kernel(&s, &x, &wt, &bias, rows, &mut b);
                }
                assert_eq!(b, dispatched);
                assert_eq!(first_difference(&a, &b), None, "{layer:?}, {hw:?}");
            }
        }
    }

    #[test]
    fn the_avx512_weight_gradient_kernel_equals_the_avx2_one_bit_for_bit() {
        if !runs() {
            return;
        }
        // Tap counts that end in a partial block of taps (9 * 49, 16 * 25, 32 * 9, 3 * 9).
        for layer in LAYERS {
            for hw in [(9, 31), (5, 2)] {
                let (x, s, rows) = case(layer, hw);
                let dy = test_values(11, rows.len() * s.ow * s.outputs);
                // `weight_grad_rows` asserts the shapes and bounds that the kernels rely on.
                let dispatched = avx2::weight_grad_rows(&s, &x, &dy, rows.clone());
                let bases: Vec<usize> = rows
                    .flat_map(|oy| (0..s.ow).map(move |ox| (oy, ox)))
                    .map(|(oy, ox)| x.base(&s, oy, ox))
                    .collect();
                let n = s.outputs * x.taps.len();
                let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
                // SAFETY: the CPU has both kernels' features (checked above), and
                // `weight_grad_rows` checked these rows' taps.
                unsafe {
                    avx2::weight_grad_kernel(s.outputs, &x, &dy, &bases, &mut a);
                    super::weight_grad_kernel(s.outputs, &x, &dy, &bases, &mut b);
                }
                assert_eq!(b, dispatched);
                assert_eq!(first_difference(&a, &b), None, "{layer:?}, {hw:?}");
            }
        }
    }

    #[test]
    fn the_avx512_input_gradient_kernel_equals_the_avx2_one_bit_for_bit() {
        if !runs() {
            return;
        }
        // The pose net's second and third layers, and one with as many outputs as inputs.
        for (inputs, outputs, k) in [(16, 32, 5), (32, 64, 3), (16, 16, 3)] {
            for (h, w) in [(9, 31), (12, 50), (5, 2)] {
                let p = (k - 1) / 2;
                let (oh, ow) = ((h + 2 * p - k) / 2 + 1, (w + 2 * p - k) / 2 + 1);
                let t = avx2::Transposed {
                    inputs,
                    outputs,
                    kernel: k,
                    stride: 2,
                    hw: (h, w),
                    ow,
                };
                let wd = avx2::by_input(&test_values(7, outputs * inputs * k * k), &t);
                let rows = oh / 3..oh;
                let dy = test_values(13, outputs * rows.len() * ow);
                // `input_grad_rows` asserts the shapes that the kernels rely on (the tests in
                // `conv` check what it returns against the im2col path).
                avx2::input_grad_rows(&t, &wd, &dy, rows.clone());
                let (span_p, pw) = ((rows.len() - 1) * 2 + k, w + 2 * p);
                let n = inputs * span_p * pw;
                let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
                // SAFETY: the CPU has both kernels' features (checked above), and
                // `input_grad_rows` checked these shapes.
                unsafe {
                    avx2::input_grad_kernel(&t, &wd, &dy, rows.len(), (span_p, pw), &mut a);
                    super::input_grad_kernel(&t, &wd, &dy, rows.len(), (span_p, pw), &mut b);
                }
                assert_eq!(
                    first_difference(&a, &b),
                    None,
                    "{inputs} -> {outputs}, k {k}, {h} x {w}"
                );
            }
        }
    }
}
