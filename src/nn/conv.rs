//! Conv2d (stride 2, zero padding `(k - 1) / 2`, as the pose net's layers) by im2col + GEMM,
//! and global average pooling, each with its backward pass. Tensors are one image, CHW.
//!
//! Layers with 16, 32 or 64 outputs (the pose net's first three) run direct AVX2 kernels
//! (`conv_avx2`) where the CPU has them, unless `SANERF_SCALAR=1`: their im2col is many taps
//! deep for few outputs, and copying it cost more than the products. The input gradient of
//! such a layer is direct too where its inputs are 16, 32 or 64 (the second and third
//! layers'), and `col2im(W^T dy)` otherwise. On the fourth layer (128 outputs) the direct
//! kernels were slower than im2col + GEMM. Where the CPU has AVX-512F, the direct kernels run as
//! `conv_avx512`'s, with the same results bit for bit. The GEMM path splits a layer into tiles
//! of rows and blocks of output channels (`Conv2d::gemm_split`), so that the deep layers,
//! with few rows and many weights, read their weights once and still split between threads.

use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
use super::conv_avx2 as avx2;
use super::gemm::{Layout, gemm};

/// im2col columns per tile of output rows (see [`Conv2d::forward`]).
const TILE_COLUMNS: usize = 2048;
/// Fewest tiles a layer is split into (where it has as many output rows).
const MIN_TILES: usize = 4;
/// Fewest output channels a block of [`Conv2d::forward_gemm`] holds.
const MIN_BLOCK_OUTPUTS: usize = 16;
/// Fewest image rows a parallel task of [`Conv2d::by_phase`] copies.
const ROWS_PER_TASK: usize = 64;

/// Part of a forward pass: its output rows, its output channels, and their values
/// (`channels x rows * ow`).
type Part = (std::ops::Range<usize>, std::ops::Range<usize>, Vec<f32>);

/// A 2-D convolution, weights `outputs x (inputs * k * k)` row-major (PyTorch's OIHW).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Conv2d {
    /// Input channels.
    pub inputs: usize,
    /// Output channels.
    pub outputs: usize,
    /// Kernel size (odd).
    pub kernel: usize,
    /// Stride.
    pub stride: usize,
    /// Weights.
    pub weight: Vec<f32>,
    /// Biases.
    pub bias: Vec<f32>,
}

/// Gradients of a [`Conv2d`].
#[derive(Debug, Clone, PartialEq)]
pub struct Conv2dGrad {
    /// With respect to the input image (empty when not asked for).
    pub input: Vec<f32>,
    /// With respect to the weights.
    pub weight: Vec<f32>,
    /// With respect to the biases.
    pub bias: Vec<f32>,
}

/// How a layer reads its input: as im2col patches (from the [`Conv2d::by_phase`] copy), or
/// zero-padded for the direct kernels.
enum Input<'a> {
    Patches(std::borrow::Cow<'a, [f32]>),
    #[cfg(target_arch = "x86_64")]
    Padded(avx2::Padded),
}

/// `0..len` in consecutive spans of `size` (at least 1), the last one shorter where `size`
/// does not divide `len`.
fn spans(len: usize, size: usize) -> Vec<std::ops::Range<usize>> {
    let size = size.max(1);
    (0..len)
        .step_by(size)
        .map(|a| a..(a + size).min(len))
        .collect()
}

impl Conv2d {
    fn padding(&self) -> usize {
        (self.kernel - 1) / 2
    }

    /// Whether this layer runs the direct kernels here (see the module's notes).
    fn direct(&self) -> bool {
        #[cfg(target_arch = "x86_64")]
        return super::simd() && avx2::available() && avx2::supports(self.outputs);
        #[cfg(not(target_arch = "x86_64"))]
        false
    }

    /// The input as the chosen path reads it.
    fn input<'a>(&self, x: &'a [f32], h: usize, w: usize, direct: bool) -> Input<'a> {
        #[cfg(target_arch = "x86_64")]
        if direct {
            return Input::Padded(avx2::Padded::new(x, self.inputs, (h, w), self.kernel));
        }
        let _ = (h, direct); // read by the direct path alone
        Input::Patches(self.by_phase(x, w))
    }

    #[cfg(target_arch = "x86_64")]
    fn shape(&self, ow: usize) -> avx2::Shape {
        avx2::Shape {
            outputs: self.outputs,
            stride: self.stride,
            ow,
        }
    }

    /// Output height and width for an input of `h` x `w`.
    pub fn output_size(&self, h: usize, w: usize) -> (usize, usize) {
        let p = self.padding();
        (
            (h + 2 * p - self.kernel) / self.stride + 1,
            (w + 2 * p - self.kernel) / self.stride + 1,
        )
    }

    /// Calls `f(column, pixel, len)` for every run of im2col entries of the output rows `rows`
    /// that hold pixels of the `inputs x h x w` image: entries `column..column + len` hold the
    /// pixels `pixel, pixel + stride, ...` (entries in the zero padding are skipped). Column
    /// indices count within those rows; pixel indices count in a buffer holding only the input
    /// rows `window` of each channel, which must cover every row those output rows read.
    fn for_each_run(
        &self,
        h: usize,
        w: usize,
        rows: std::ops::Range<usize>,
        window: std::ops::Range<usize>,
        mut f: impl FnMut(usize, usize, usize),
    ) {
        let (_, ow) = self.output_size(h, w);
        let n = rows.len() * ow;
        let (k, p, s) = (self.kernel, self.padding(), self.stride);
        for kx in 0..k {
            // The outputs whose tap kx lands inside the row: p <= ox * s + kx < w + p.
            let first = p.saturating_sub(kx).div_ceil(s);
            let end = (w + p).saturating_sub(kx).div_ceil(s).min(ow);
            if first >= end {
                continue;
            }
            let len = end - first;
            for c in 0..self.inputs {
                for ky in 0..k {
                    let row = (c * k + ky) * k + kx;
                    for (t, oy) in rows.clone().enumerate() {
                        let Some(iy) = (oy * s + ky).checked_sub(p).filter(|iy| *iy < h) else {
                            continue;
                        };
                        let base = (c * window.len() + iy - window.start) * w;
                        f(row * n + t * ow + first, base + first * s + kx - p, len);
                    }
                }
            }
        }
    }

    /// `x` (rows of `w`) with each row's columns grouped by their remainder modulo the
    /// stride, in order within a group: a run of [`Conv2d::for_each_run`], every stride-th
    /// pixel of a row, is then contiguous, and im2col copies it as a slice (it gathered it
    /// element by element). Stride 1 leaves `x` as it is.
    fn by_phase<'a>(&self, x: &'a [f32], w: usize) -> std::borrow::Cow<'a, [f32]> {
        let s = self.stride;
        if s == 1 || w == 0 {
            return std::borrow::Cow::Borrowed(x);
        }
        let mut out = vec![0.0; x.len() - x.len() % w];
        out.par_chunks_mut(w)
            .zip(x.par_chunks_exact(w))
            .with_min_len(ROWS_PER_TASK)
            .for_each(|(out, row)| {
                let mut at = 0;
                for r in 0..s.min(w) {
                    for v in row[r..].iter().step_by(s) {
                        out[at] = *v;
                        at += 1;
                    }
                }
            });
        std::borrow::Cow::Owned(out)
    }

    /// Where column `cx` of a row of `w` lies in [`Conv2d::by_phase`]'s order.
    fn phase_column(&self, w: usize, cx: usize) -> usize {
        let s = self.stride;
        (0..cx % s).map(|q| (w - q).div_ceil(s)).sum::<usize>() + cx / s
    }

    /// `(inputs * k * k) x (rows * ow)` patches for the output rows `rows` of the image whose
    /// [`Conv2d::by_phase`] order is `xs`.
    fn im2col(&self, xs: &[f32], h: usize, w: usize, rows: std::ops::Range<usize>) -> Vec<f32> {
        let (_, ow) = self.output_size(h, w);
        let mut cols = vec![0.0; self.inputs * self.kernel * self.kernel * rows.len() * ow];
        self.for_each_run(h, w, rows, 0..h, |col, pixel, len| {
            let cx = pixel % w.max(1);
            let src = pixel - cx + self.phase_column(w, cx);
            cols[col..col + len].copy_from_slice(&xs[src..src + len]);
        });
        cols
    }

    /// The output-row tiles the work is split into: each at most about [`TILE_COLUMNS`]
    /// columns of im2col, so that a tile's patches stay in cache, and at least [`MIN_TILES`]
    /// of them where there are as many rows, so that the deep layers' few rows still split
    /// between threads. Fixed by the shape alone, so the result does not depend on the
    /// thread count.
    fn tiles(&self, h: usize, w: usize) -> Vec<std::ops::Range<usize>> {
        let (oh, ow) = self.output_size(h, w);
        let r = (TILE_COLUMNS / ow.max(1))
            .min(oh.div_ceil(MIN_TILES))
            .max(1);
        spans(oh, r)
    }

    /// The convolution of the `inputs x h x w` image `x`: `outputs x oh x ow`. Tiles of
    /// output rows run in parallel, each an im2col + GEMM or a direct kernel.
    pub fn forward(&self, x: &[f32], h: usize, w: usize) -> Vec<f32> {
        self.forward_as(x, h, w, self.direct())
    }

    fn forward_as(&self, x: &[f32], h: usize, w: usize, direct: bool) -> Vec<f32> {
        let (oh, ow) = self.output_size(h, w);
        let parts = match self.input(x, h, w, direct) {
            Input::Patches(xs) => self.forward_gemm(&xs, h, w),
            #[cfg(target_arch = "x86_64")]
            Input::Padded(padded) => {
                let wt = avx2::grouped(&self.weight, self.outputs);
                let shape = self.shape(ow);
                self.tiles(h, w)
                    .into_par_iter()
                    .map(|rows| {
                        let y = avx2::forward_rows(&shape, &padded, &wt, &self.bias, rows.clone());
                        (rows, 0..self.outputs, y)
                    })
                    .collect()
            }
        };
        let mut y = vec![0.0; self.outputs * oh * ow];
        y.par_chunks_mut(oh * ow).enumerate().for_each(|(o, y)| {
            for (rows, outputs, part) in parts.iter().filter(|p| p.1.contains(&o)) {
                let n = rows.len() * ow;
                let at = rows.start * ow;
                let from = (o - outputs.start) * n;
                y[at..at + n].copy_from_slice(&part[from..from + n]);
            }
        });
        y
    }

    /// How [`Conv2d::forward_gemm`] splits an `oh x ow` output: into how many tiles of rows,
    /// each split into how many blocks of output channels. At least [`MIN_TILES`] parts where
    /// the shape allows, rows of at most about [`TILE_COLUMNS`] columns of im2col a tile, and
    /// of those splits the one that reads the least: each tile reads every weight, and each
    /// block every patch of its tile.
    fn gemm_split(&self, oh: usize, ow: usize) -> (usize, usize) {
        let ckk = self.inputs * self.kernel * self.kernel;
        let fewest_tiles = oh.div_ceil((TILE_COLUMNS / ow.max(1)).max(1)).max(1);
        let (weights, patches) = (self.outputs * ckk, ckk * oh * ow);
        (0..)
            .map(|e| 1usize << e)
            .take_while(|b| *b == 1 || b * MIN_BLOCK_OUTPUTS <= self.outputs)
            .map(|b| (MIN_TILES.div_ceil(b).max(fewest_tiles).min(oh.max(1)), b))
            .min_by_key(|(t, b)| t * weights + b * patches)
            .unwrap_or((1, 1))
    }

    /// The im2col + GEMM forward pass from the [`Conv2d::by_phase`] copy `xs`, in parts. Each
    /// tile of rows (at most about [`TILE_COLUMNS`] columns of im2col) takes its patches once;
    /// then its blocks of output channels multiply them in parallel, so that a deep layer,
    /// whose few rows make one tile, still splits between threads and reads its weights (2.4
    /// MB for the pose net's 256-channel 3x3 layers) once, where tiles of rows each read all
    /// of them. Our AVX-512 GEMM sums every output's products in order whatever the part's
    /// shape (a test asserts the bits); `gemm`'s kernels, elsewhere, may round by shape, still
    /// the same for any thread count since the parts depend on the layer's shape alone.
    fn forward_gemm(&self, xs: &[f32], h: usize, w: usize) -> Vec<Part> {
        let (oh, ow) = self.output_size(h, w);
        let ckk = self.inputs * self.kernel * self.kernel;
        let (row_tiles, splits) = self.gemm_split(oh, ow);
        let tiles = spans(oh, oh.div_ceil(row_tiles));
        let blocks = spans(self.outputs, self.outputs.div_ceil(splits));
        // A tile's patches live while its blocks multiply them, so that only the tiles in
        // flight hold theirs (a first layer on this path has 84 MB of them in all).
        tiles
            .into_par_iter()
            .flat_map(|rows| {
                let cols = self.im2col(xs, h, w, rows.clone());
                let n = rows.len() * ow;
                blocks
                    .par_iter()
                    .map(|outputs| {
                        let mut y: Vec<f32> = self.bias[outputs.clone()]
                            .iter()
                            .flat_map(|b| std::iter::repeat_n(*b, n))
                            .collect();
                        gemm(
                            &self.weight[outputs.start * ckk..outputs.end * ckk],
                            Layout::Normal,
                            &cols,
                            Layout::Normal,
                            outputs.len(),
                            ckk,
                            n,
                            1.0,
                            1.0,
                            &mut y,
                        );
                        (rows.clone(), outputs.clone(), y)
                    })
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    /// Gradients from `dy` (`outputs x oh x ow`): `dW = dy cols^T`, `db = sum dy`,
    /// `dx = col2im(W^T dy)`. Per tile of output rows, in parallel; the tiles' `dW` and
    /// `dx` are summed in tile order. With `input` false, `dx` is not formed (left empty):
    /// a first layer's input is data.
    pub fn backward(&self, x: &[f32], h: usize, w: usize, dy: &[f32], input: bool) -> Conv2dGrad {
        self.backward_as(x, (h, w), dy, input, self.direct())
    }

    fn backward_as(
        &self,
        x: &[f32],
        (h, w): (usize, usize),
        dy: &[f32],
        input: bool,
        direct: bool,
    ) -> Conv2dGrad {
        let (oh, ow) = self.output_size(h, w);
        let ckk = self.inputs * self.kernel * self.kernel;
        let (k, p, s) = (self.kernel, self.padding(), self.stride);
        let source = self.input(x, h, w, direct);
        #[cfg(target_arch = "x86_64")]
        let transposed =
            (input && direct && avx2::supports_input_grad(self.inputs, s)).then(|| {
                let t = avx2::Transposed {
                    inputs: self.inputs,
                    outputs: self.outputs,
                    kernel: k,
                    stride: s,
                    hw: (h, w),
                    ow,
                };
                let wd = avx2::by_input(&self.weight, &t);
                (t, wd)
            });
        // Per tile: its dW, the first input row it reaches, and dx over the rows it reaches.
        let parts: Vec<(Vec<f32>, usize, Vec<f32>)> = self
            .tiles(h, w)
            .into_par_iter()
            .map(|rows| {
                let n = rows.len() * ow;
                let mut dy_t = Vec::with_capacity(self.outputs * n);
                for o in 0..self.outputs {
                    let at = o * oh * ow + rows.start * ow;
                    dy_t.extend_from_slice(&dy[at..at + n]);
                }
                let weight = match &source {
                    Input::Patches(xs) => {
                        let cols = self.im2col(xs, h, w, rows.clone());
                        let mut weight = vec![0.0; self.outputs * ckk];
                        gemm(
                            &dy_t,
                            Layout::Normal,
                            &cols,
                            Layout::Transposed,
                            self.outputs,
                            n,
                            ckk,
                            1.0,
                            0.0,
                            &mut weight,
                        );
                        weight
                    }
                    #[cfg(target_arch = "x86_64")]
                    Input::Padded(padded) => {
                        let mut by_pixel = vec![0.0; n * self.outputs];
                        for (o, row) in dy_t.chunks_exact(n.max(1)).enumerate() {
                            for (i, v) in row.iter().enumerate() {
                                by_pixel[i * self.outputs + o] = *v;
                            }
                        }
                        avx2::weight_grad_rows(&self.shape(ow), padded, &by_pixel, rows.clone())
                    }
                };
                if !input {
                    return (weight, 0, Vec::new());
                }
                #[cfg(target_arch = "x86_64")]
                if let Some((t, wd)) = &transposed {
                    let (first, dx) = avx2::input_grad_rows(t, wd, &dy_t, rows.clone());
                    return (weight, first, dx);
                }
                let mut dcols = vec![0.0; ckk * n];
                gemm(
                    &self.weight,
                    Layout::Transposed,
                    &dy_t,
                    Layout::Normal,
                    ckk,
                    self.outputs,
                    n,
                    1.0,
                    0.0,
                    &mut dcols,
                );
                // col2im into the input rows this tile reads.
                let first = (rows.start * s).saturating_sub(p);
                let last = ((rows.end - 1) * s + k - p).min(h);
                let span = last - first;
                let mut dx = vec![0.0; self.inputs * span * w];
                self.for_each_run(h, w, rows, first..last, |col, pixel, len| {
                    let dst = dx[pixel..].iter_mut().step_by(s);
                    dst.zip(&dcols[col..col + len]).for_each(|(d, g)| *d += g);
                });
                (weight, first, dx)
            })
            .collect();
        // The tiles' sums, in tile order for every element; the elements in parallel.
        let mut weight = vec![0.0; self.outputs * ckk];
        weight
            .par_chunks_mut(ckk)
            .enumerate()
            .for_each(|(o, weight)| {
                for (dw, _, _) in &parts {
                    let dw = &dw[o * ckk..(o + 1) * ckk];
                    weight.iter_mut().zip(dw).for_each(|(a, b)| *a += b);
                }
            });
        let mut dx_all = vec![0.0; if input { self.inputs * h * w } else { 0 }];
        dx_all
            .par_chunks_mut((h * w).max(1))
            .enumerate()
            .for_each(|(c, dx_c)| {
                for (_, first, dx) in &parts {
                    let span = dx.len() / (self.inputs * w).max(1);
                    let src = &dx[c * span * w..(c + 1) * span * w];
                    let at = first * w;
                    dx_c[at..at + span * w]
                        .iter_mut()
                        .zip(src)
                        .for_each(|(a, b)| *a += b);
                }
            });
        let bias = dy.chunks_exact(oh * ow).map(|c| c.iter().sum()).collect();
        Conv2dGrad {
            input: dx_all,
            weight,
            bias,
        }
    }
}

/// Global average pooling of a `channels x h x w` tensor: one mean per channel.
pub fn global_average_pool(x: &[f32], channels: usize) -> Vec<f32> {
    let hw = x.len() / channels.max(1);
    x.chunks_exact(hw.max(1))
        .map(|c| c.iter().sum::<f32>() / hw as f32)
        .collect()
}

/// Gradient of [`global_average_pool`]: each channel's `dy / (h w)` spread over its pixels.
pub fn global_average_pool_backward(dy: &[f32], hw: usize) -> Vec<f32> {
    dy.iter()
        .flat_map(|g| std::iter::repeat_n(g / hw as f32, hw))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_values as values;

    fn conv(kernel: usize) -> Conv2d {
        let (inputs, outputs) = (2, 3);
        Conv2d {
            inputs,
            outputs,
            kernel,
            stride: 2,
            weight: values(1, outputs * inputs * kernel * kernel),
            bias: values(2, outputs),
        }
    }

    /// The convolution by its definition, for checking im2col + GEMM.
    fn direct(c: &Conv2d, x: &[f32], h: usize, w: usize) -> Vec<f32> {
        let (oh, ow) = c.output_size(h, w);
        let p = c.padding() as isize;
        let mut y = vec![0.0; c.outputs * oh * ow];
        for o in 0..c.outputs {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut acc = c.bias[o];
                    for i in 0..c.inputs {
                        for ky in 0..c.kernel {
                            for kx in 0..c.kernel {
                                let (iy, ix) =
                                    ((oy * 2 + ky) as isize - p, (ox * 2 + kx) as isize - p);
                                if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                                    acc += c.weight
                                        [((o * c.inputs + i) * c.kernel + ky) * c.kernel + kx]
                                        * x[(i * h + iy as usize) * w + ix as usize];
                                }
                            }
                        }
                    }
                    y[(o * oh + oy) * ow + ox] = acc;
                }
            }
        }
        y
    }

    #[test]
    fn forward_matches_the_definition_for_every_kernel_size() {
        let (h, w) = (9, 8);
        let x = values(3, 2 * h * w);
        for k in [7, 5, 3] {
            let c = conv(k);
            let (got, want) = (c.forward(&x, h, w), direct(&c, &x, h, w));
            assert_eq!(c.output_size(h, w), (5, 4));
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                assert!((a - b).abs() < 1e-5, "k {k} [{i}]: {a} != {b}");
            }
            // Images narrower than the padding: every tap row is clipped.
            for (h, w) in [(2, 3), (1, 1), (3, 2)] {
                let x = values(4, 2 * h * w);
                let (got, want) = (c.forward(&x, h, w), direct(&c, &x, h, w));
                assert_eq!(got.len(), want.len());
                for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                    assert!((a - b).abs() < 1e-5, "k {k} {h}x{w} [{i}]: {a} != {b}");
                }
            }
        }
    }

    /// Checks `c.backward` at `(h, w)` against central differences (step `eps`) of
    /// `L = sum(dy * forward(x))` at the input entries `inputs` and the weights `weights`,
    /// within `tol * max(1, |fd|)`; the loss is linear in each, so the differences are exact
    /// up to f32 rounding. Returns the gradients.
    #[expect(
        clippy::too_many_arguments,
        reason = "a test helper, its settings named"
    )]
    fn check_gradients(
        c: &Conv2d,
        x: &[f32],
        (h, w): (usize, usize),
        dy: &[f32],
        inputs: &[usize],
        weights: &[usize],
        eps: f32,
        tol: f32,
    ) -> Conv2dGrad {
        let loss = |c: &Conv2d, x: &[f32]| -> f64 {
            c.forward(x, h, w)
                .iter()
                .zip(dy)
                .map(|(y, g)| f64::from(*y) * f64::from(*g))
                .sum()
        };
        let g = c.backward(x, h, w, dy, true);
        // Without the input's gradient, the parameters' gradients are the same bits.
        let params_only = c.backward(x, h, w, dy, false);
        assert!(params_only.input.is_empty());
        assert_eq!(
            (&params_only.weight, &params_only.bias),
            (&g.weight, &g.bias)
        );
        let fd = |p: f64, m: f64| ((p - m) / (2.0 * f64::from(eps))) as f32;
        for &i in inputs {
            let (mut p, mut m) = (x.to_vec(), x.to_vec());
            p[i] += eps;
            m[i] -= eps;
            let d = fd(loss(c, &p), loss(c, &m));
            assert!(
                (d - g.input[i]).abs() < tol * d.abs().max(1.0),
                "k {} dx[{i}]: finite difference {d} vs analytic {}",
                c.kernel,
                g.input[i]
            );
        }
        for &i in weights {
            let (mut p, mut m) = (c.clone(), c.clone());
            p.weight[i] += eps;
            m.weight[i] -= eps;
            let d = fd(loss(&p, x), loss(&m, x));
            assert!(
                (d - g.weight[i]).abs() < tol * d.abs().max(1.0),
                "k {} dW[{i}]: finite difference {d} vs analytic {}",
                c.kernel,
                g.weight[i]
            );
        }
        g
    }

    #[test]
    fn backward_matches_finite_differences() {
        let (h, w) = (7, 6);
        let x = values(4, 2 * h * w);
        for k in [7, 5, 3] {
            let c = conv(k);
            let (oh, ow) = c.output_size(h, w);
            let dy = values(5, 3 * oh * ow);
            let all_x: Vec<usize> = (0..x.len()).collect();
            let all_w: Vec<usize> = (0..c.weight.len()).collect();
            let g = check_gradients(&c, &x, (h, w), &dy, &all_x, &all_w, 1e-2, 2e-3);
            let sums: Vec<f32> = dy.chunks_exact(oh * ow).map(|c| c.iter().sum()).collect();
            assert_eq!(g.bias, sums);
        }
    }

    /// An image wide enough for several tiles (one output row each): forward against the
    /// definition, backward against central differences at sampled entries (tile
    /// boundaries included), and bit-identical results in a 1-thread and a 2-thread pool.
    #[test]
    fn tiled_forward_and_backward_match_and_do_not_depend_on_threads() {
        let (h, w) = (9, 2 * TILE_COLUMNS + 40);
        let x = values(6, 2 * h * w);
        for k in [7, 3] {
            let c = conv(k);
            let (oh, ow) = c.output_size(h, w);
            assert!(c.tiles(h, w).len() >= oh, "one row per tile");
            let (got, want) = (c.forward(&x, h, w), direct(&c, &x, h, w));
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                assert!((a - b).abs() < 1e-4, "k {k} [{i}]: {a} != {b}");
            }
            let dy = values(7, 3 * oh * ow);
            // Input rows 1..4 are read by two tiles (stride 2); columns at both ends.
            let xs: Vec<usize> = [(0, 0), (1, 5), (2, w / 2), (3, w - 1), (4, 17), (8, w - 3)]
                .iter()
                .map(|(row, col)| row * w + col)
                .collect();
            let ws = [0, 5, c.weight.len() - 1];
            check_gradients(&c, &x, (h, w), &dy, &xs, &ws, 1e-1, 2e-2);
            assert_thread_independent(&c, &x, (h, w), &dy, &format!("k {k}"));
        }
    }

    /// Asserts that `c`'s forward and backward passes give the same bits in a 1-thread and a
    /// 2-thread pool.
    #[test]
    fn a_deep_layer_splits_its_channels_and_keeps_every_sum() {
        // The shape of the pose net's 256-channel layers, smaller: 3 x 4 outputs, whose
        // weights outweigh their patches, so the GEMM path splits the channels.
        let (h, w) = (6, 8);
        let c = Conv2d {
            inputs: 32,
            outputs: 64,
            kernel: 3,
            stride: 2,
            weight: values(8, 64 * 32 * 9),
            bias: values(9, 64),
        };
        let (oh, ow) = c.output_size(h, w);
        assert_eq!(
            c.gemm_split(oh, ow),
            (1, 4),
            "one tile of rows, four blocks of channels"
        );
        let x = values(10, 32 * h * w);
        let got = c.forward_as(&x, h, w, false);
        // The same products as one GEMM over every channel.
        let cols = c.im2col(&c.by_phase(&x, w), h, w, 0..oh);
        let mut want: Vec<f32> = c
            .bias
            .iter()
            .flat_map(|b| std::iter::repeat_n(*b, oh * ow))
            .collect();
        let ckk = 32 * 9;
        gemm(
            &c.weight,
            Layout::Normal,
            &cols,
            Layout::Normal,
            64,
            ckk,
            oh * ow,
            1.0,
            1.0,
            &mut want,
        );
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got), bits(&want), "the blocks change a sum");
        for (i, (a, b)) in got.iter().zip(&direct(&c, &x, h, w)).enumerate() {
            assert!((a - b).abs() < 1e-4, "[{i}]: {a} != {b}");
        }
    }

    fn assert_thread_independent(
        c: &Conv2d,
        x: &[f32],
        (h, w): (usize, usize),
        dy: &[f32],
        what: &str,
    ) {
        let pool = |n: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .unwrap()
                .install(|| (c.forward(x, h, w), c.backward(x, h, w, dy, true)))
        };
        let (one, two) = (pool(1), pool(2));
        assert!(
            one.0 == two.0 && one.1 == two.1,
            "{what}: threads change the result"
        );
    }

    /// The direct kernels against the im2col + GEMM path and the definition, for every output
    /// count they serve and every kernel size, on sizes that leave partial pixel and tap
    /// blocks; and the same bits in a 1-thread and a 2-thread pool.
    #[test]
    fn the_direct_kernels_match_the_gemm_path() {
        if !c_direct_available() {
            eprintln!("this CPU has no AVX2 and FMA: the direct kernels are not run here");
            return;
        }
        let (h, w) = (23, 2 * TILE_COLUMNS / 9 + 13);
        let layers = [
            (9, 16, 7),
            (16, 32, 5),
            (32, 64, 3),
            (3, 16, 3),
            (2, 32, 7),
            (32, 16, 3),
        ];
        for (inputs, outputs, k) in layers {
            let c = Conv2d {
                inputs,
                outputs,
                kernel: k,
                stride: 2,
                weight: values(8, outputs * inputs * k * k),
                bias: values(9, outputs),
            };
            assert!(c.direct(), "{outputs} outputs run the direct kernels");
            let x = values(10, inputs * h * w);
            let (oh, ow) = c.output_size(h, w);
            let dy = values(11, outputs * oh * ow);
            let (got, gemm) = (c.forward_as(&x, h, w, true), c.forward_as(&x, h, w, false));
            let want = direct(&c, &x, h, w);
            for (i, ((a, b), d)) in got.iter().zip(&gemm).zip(&want).enumerate() {
                // Sums of up to 441 products of values in [-1, 1], in other orders.
                assert!(
                    (a - d).abs() < 1e-4 && (a - b).abs() < 1e-4,
                    "{inputs}x{outputs} k{k} [{i}]: direct {a}, gemm {b}, definition {d}"
                );
            }
            let (got, gemm) = (
                c.backward_as(&x, (h, w), &dy, true, true),
                c.backward_as(&x, (h, w), &dy, true, false),
            );
            // Sums over up to 2500 pixels: relative to the largest gradient.
            let scale = gemm.weight.iter().fold(1.0f32, |m, v| m.max(v.abs()));
            for (i, (a, b)) in got.weight.iter().zip(&gemm.weight).enumerate() {
                assert!(
                    (a - b).abs() < 1e-5 * scale,
                    "{inputs}x{outputs} k{k} dW[{i}]: direct {a}, gemm {b}"
                );
            }
            let scale = gemm.input.iter().fold(1.0f32, |m, v| m.max(v.abs()));
            for (i, (a, b)) in got.input.iter().zip(&gemm.input).enumerate() {
                assert!(
                    (a - b).abs() < 1e-5 * scale,
                    "{inputs}x{outputs} k{k} dx[{i}]: direct {a}, gemm {b}"
                );
            }
            assert_eq!(got.bias, gemm.bias);
            // And the direct path against central differences, at the corners and inside.
            let xs = [0, w - 1, 5 * w + 7, (h - 1) * w + w / 2, x.len() - 1];
            let ws = [0, c.weight.len() / 2, c.weight.len() - 1];
            check_gradients(&c, &x, (h, w), &dy, &xs, &ws, 1e-1, 2e-2);
            assert_thread_independent(&c, &x, (h, w), &dy, &format!("{inputs}x{outputs} k{k}"));
        }
    }

    fn c_direct_available() -> bool {
        #[cfg(target_arch = "x86_64")]
        return crate::nn::simd() && avx2::available();
        #[cfg(not(target_arch = "x86_64"))]
        false
    }

    #[test]
    fn pooling_and_its_backward() {
        let x = vec![1.0, 2.0, 3.0, 4.0, 10.0, 20.0, 30.0, 40.0];
        assert_eq!(global_average_pool(&x, 2), vec![2.5, 25.0]);
        assert_eq!(
            global_average_pool_backward(&[4.0, 8.0], 4),
            vec![1.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 2.0]
        );
    }
}
