//! The multiresolution hash encoding of instant-ngp (Müller et al. 2022) with DESIGN.md §3's
//! constants: `levels` grids from `base_resolution` to `max_resolution` (geometric), two
//! features per entry, `2^log2_table` entries per level, dense indexing while a level's grid
//! fits its table and the hash `(x · 1) ⊕ (y · 2654435761) ⊕ (z · 805459861) mod T` above it,
//! and trilinear interpolation of the 8 corners.
//!
//! Inputs are points in the unit cube (clamped). The backward pass gives the gradient with
//! respect to the points (the pose gradient flows through it) and scatters the gradient into
//! the tables one level per task, each level's samples in order, so it is bit-identical for
//! any thread count.
//!
//! Every kernel runs level by level and is bound by the latency of its random table accesses,
//! so each looks its corners up 8 points ahead and prefetches them (`for_each_prefetched`):
//! measured with `sanerf-bench train-step --field hashgrid` (1 thread, loaded machine), 2.4x
//! the render rate and 1.8x the training rate of the same loops without it.
//!
//! On a CPU with AVX2 the level kernels run as `hash_avx2`'s, 8 points a vector, with
//! the same results bit for bit; `SANERF_SCALAR=1` in the environment keeps the scalar ones
//! (for comparisons).

use glam::Vec3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

#[cfg(target_arch = "x86_64")]
use super::hash_avx2 as avx2;
use super::simd;

/// Where there are no SIMD kernels, the scalar ones run.
#[cfg(not(target_arch = "x86_64"))]
mod avx2 {
    use super::{Level, Vec3};

    pub(crate) fn forward_level(
        _: &Level<'_>,
        _: &[Vec3],
        _: f32,
        _: (usize, usize),
        _: &mut [f32],
    ) -> bool {
        false
    }

    pub(crate) fn backward_level(
        _: &Level<'_>,
        _: &[Vec3],
        _: &[f32],
        _: f32,
        _: (usize, usize),
        _: Option<&mut Vec<Vec3>>,
        _: Option<&mut [f32]>,
    ) -> bool {
        false
    }
}

/// Features per table entry.
pub const FEATURES: usize = 2;
pub(crate) const PRIMES: [u32; 3] = [1, 2_654_435_761, 805_459_861];
/// How many points ahead the kernels look up and prefetch a level's table entries.
const AHEAD: usize = 8;

/// Where a kernel's prefetches go: a slice's start and length, held as an address so that the
/// kernel may write the slice meanwhile (a prefetch reads nothing into the program).
#[derive(Clone, Copy)]
pub(crate) struct Target {
    start: *const f32,
    len: usize,
}

impl Target {
    pub(crate) fn of(slice: &[f32]) -> Self {
        Self {
            start: slice.as_ptr(),
            len: slice.len(),
        }
    }

    /// Asks the CPU to start loading the cache line of element `i`: a hint that changes no
    /// result.
    #[inline(always)]
    pub(crate) fn prefetch(self, i: usize) {
        if i >= self.len {
            return;
        }
        let at = self.start.wrapping_add(i);
        #[cfg(target_arch = "x86_64")]
        #[expect(
            unsafe_code,
            reason = "the prefetch intrinsic is unsafe only for its target feature"
        )]
        // SAFETY: `_mm_prefetch` needs SSE, which every x86_64 CPU has (it is in the target's
        // baseline). `at` lies inside the slice (i < len), and a prefetch neither reads into the
        // program nor faults.
        unsafe {
            use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
            _mm_prefetch::<_MM_HINT_T0>(at.cast());
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = at;
    }
}

/// Calls `f(i, offsets, extra)` for each point in order, where `look` gives a point's 8 table
/// offsets and what else the kernel needs. The loads of a level's corners are random and bound
/// by latency, so the lookups run [`AHEAD`] points early, in a ring, and each prefetches its
/// entries of every `(target, base)` (indexed by offset minus `base`) for when its point comes.
#[inline(always)]
fn for_each_prefetched<T: Copy + Default>(
    points: &[Vec3],
    look: impl Fn(Vec3) -> ([usize; 8], T),
    targets: &[(Target, usize)],
    mut f: impl FnMut(usize, [usize; 8], T),
) {
    let fetch = |p: Vec3| {
        let l = look(p);
        for &(target, base) in targets {
            l.0.iter().for_each(|i| target.prefetch(i - base));
        }
        l
    };
    let mut ring = [([0usize; 8], T::default()); AHEAD];
    for (slot, p) in ring.iter_mut().zip(points) {
        *slot = fetch(*p);
    }
    for i in 0..points.len() {
        let (idx, extra) = ring[i % AHEAD];
        if let Some(p) = points.get(i + AHEAD) {
            ring[i % AHEAD] = fetch(*p);
        }
        f(i, idx, extra);
    }
}

/// Adds `w_k * (ga, gb)` to the two features of corner `k` in one level's table gradient `g`,
/// whose entry `i` is at table offset `base + i`, for the 8 corners at offsets `idx`.
#[inline(always)]
fn scatter(g: &mut [f32], base: usize, idx: [usize; 8], w: [f32; 8], (ga, gb): (f32, f32)) {
    for k in 0..8 {
        let i = idx[k] - base;
        g[i] += w[k] * ga;
        g[i + 1] += w[k] * gb;
    }
}

/// Zeroes the point gradients `d` along the axes on which their points lie outside the unit
/// cube, where the encoding clamps them.
fn mask_outside(points: &[Vec3], d: &mut [Vec3]) {
    for (p, d) in points.iter().zip(d) {
        let inside = |v: f32| if (0.0..=1.0).contains(&v) { 1.0 } else { 0.0 };
        *d *= Vec3::new(inside(p.x), inside(p.y), inside(p.z));
    }
}

/// One level of a grid as the SIMD kernels see it.
pub(crate) struct Level<'a> {
    /// The level's entries, [`FEATURES`] floats each.
    pub(crate) table: &'a [f32],
    /// Its grid resolution.
    pub(crate) res: u32,
    /// Whether its `(res + 1)^3` vertices index the table directly (else they are hashed).
    pub(crate) dense: bool,
    /// Entries minus one (a power of two minus one).
    pub(crate) mask: u32,
}

/// Shape of a hash encoding.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct HashGridConfig {
    /// Number of levels (16).
    pub levels: usize,
    /// Entries per level, as a power of two (19).
    pub log2_table: u32,
    /// Resolution of the coarsest level (16).
    pub base_resolution: u32,
    /// Resolution of the finest level (2048).
    pub max_resolution: u32,
}

impl Default for HashGridConfig {
    fn default() -> Self {
        Self {
            levels: 16,
            log2_table: 19,
            base_resolution: 16,
            max_resolution: 2048,
        }
    }
}

/// A hash encoding and its tables.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct HashGrid {
    /// Its shape.
    pub config: HashGridConfig,
    /// Grid resolution of each level.
    pub resolutions: Vec<u32>,
    /// `levels * 2^log2_table * FEATURES` values, level-major.
    pub table: Vec<f32>,
    /// Per level, a weight in [0, 1] on its features (coarse-to-fine training opens the
    /// finer levels over time, as BARF does for positional encodings); all 1 by default.
    #[serde(default)]
    pub level_weights: Vec<f32>,
}

/// One level's 8 corners of a point: table indices, weights and the weights' gradients.
struct Corners {
    index: [usize; 8],
    weight: [f32; 8],
    d_weight: [Vec3; 8],
}

impl HashGrid {
    /// A grid whose entries are uniform in `[-1e-4, 1e-4)` (instant-ngp), drawn from `uniform`.
    pub fn new(config: HashGridConfig, uniform: &mut impl FnMut() -> f32) -> Self {
        let levels = config.levels.max(1);
        let growth = if levels > 1 {
            ((f64::from(config.max_resolution).ln() - f64::from(config.base_resolution).ln())
                / (levels - 1) as f64)
                .exp()
        } else {
            1.0
        };
        let resolutions = (0..levels)
            .map(|l| (f64::from(config.base_resolution) * growth.powi(l as i32)).round() as u32)
            .collect();
        let len = levels * (1usize << config.log2_table) * FEATURES;
        let table = (0..len).map(|_| (uniform() * 2.0 - 1.0) * 1e-4).collect();
        Self {
            config,
            level_weights: vec![1.0; levels],
            resolutions,
            table,
        }
    }

    /// Output width: `levels * FEATURES`.
    pub fn width(&self) -> usize {
        self.resolutions.len() * FEATURES
    }

    fn weight(&self, level: usize) -> f32 {
        self.level_weights.get(level).copied().unwrap_or(1.0)
    }

    /// Opens the levels coarse to fine: with `progress` in [0, 1], level `l` of `L` gets weight
    /// `clamp(progress * L - l, 0, 1)`, the first level always 1.
    pub fn set_progress(&mut self, progress: f32) {
        let n = self.resolutions.len();
        self.level_weights = (0..n)
            .map(|l| {
                if l == 0 {
                    1.0
                } else {
                    (progress * n as f32 - l as f32).clamp(0.0, 1.0)
                }
            })
            .collect();
    }

    fn table_len(&self) -> usize {
        1usize << self.config.log2_table
    }

    fn level(&self, level: usize) -> Level<'_> {
        let (res, size) = (self.resolutions[level], self.table_len());
        let per_level = size * FEATURES;
        Level {
            table: &self.table[level * per_level..(level + 1) * per_level],
            res,
            dense: (u64::from(res) + 1).pow(3) <= size as u64,
            mask: (size - 1) as u32,
        }
    }

    fn corners(&self, level: usize, p: Vec3) -> Corners {
        let res = self.resolutions[level];
        let size = self.table_len();
        let scaled = p.clamp(Vec3::ZERO, Vec3::ONE) * res as f32;
        let cell = scaled
            .floor()
            .min(Vec3::splat(res as f32 - 1.0))
            .max(Vec3::ZERO);
        let f = scaled - cell;
        let c = [cell.x as u32, cell.y as u32, cell.z as u32];
        let side = u64::from(res) + 1;
        let dense = side * side * side <= size as u64;
        let mut out = Corners {
            index: [0; 8],
            weight: [0.0; 8],
            d_weight: [Vec3::ZERO; 8],
        };
        for k in 0..8 {
            let bit = [k & 1, (k >> 1) & 1, (k >> 2) & 1];
            let v = [
                c[0] + bit[0] as u32,
                c[1] + bit[1] as u32,
                c[2] + bit[2] as u32,
            ];
            let idx = if dense {
                (u64::from(v[0]) + side * (u64::from(v[1]) + side * u64::from(v[2]))) as usize
            } else {
                let h = v[0].wrapping_mul(PRIMES[0])
                    ^ v[1].wrapping_mul(PRIMES[1])
                    ^ v[2].wrapping_mul(PRIMES[2]);
                h as usize & (size - 1)
            };
            let w = |axis: usize, fa: f32| if bit[axis] == 1 { fa } else { 1.0 - fa };
            let dw = |axis: usize| if bit[axis] == 1 { 1.0 } else { -1.0 };
            let (wx, wy, wz) = (w(0, f.x), w(1, f.y), w(2, f.z));
            out.index[k] = (level * size + idx) * FEATURES;
            out.weight[k] = wx * wy * wz;
            out.d_weight[k] =
                Vec3::new(dw(0) * wy * wz, wx * dw(1) * wz, wx * wy * dw(2)) * res as f32;
        }
        out
    }

    /// The 8 corners of `p` at `level` without the weights' gradients: table offsets (of the
    /// entry's first feature) and trilinear weights. The hot path of [`HashGrid::forward`].
    #[inline]
    fn lookup(&self, level: usize, p: Vec3) -> ([usize; 8], [f32; 8]) {
        let (idx, w, _) = self.lookup_frac(level, p);
        (idx, w)
    }

    /// As [`HashGrid::lookup`], with the fractional position in the cell.
    #[inline]
    fn lookup_frac(&self, level: usize, p: Vec3) -> ([usize; 8], [f32; 8], Vec3) {
        let res = self.resolutions[level];
        let size = self.table_len();
        let rf = res as f32;
        let scaled = p.clamp(Vec3::ZERO, Vec3::ONE) * rf;
        // `scaled` is not negative, so truncation is the floor (a conversion, where `floor`
        // is a libm call on the baseline x86_64 target); NaN gives cell 0 either way.
        let cell = |v: f32| (v as u32).min(res - 1);
        let (x, y, z) = (cell(scaled.x), cell(scaled.y), cell(scaled.z));
        let (fx, fy, fz) = (
            scaled.x - x as f32,
            scaled.y - y as f32,
            scaled.z - z as f32,
        );
        let side = res as usize + 1;
        let base = level * size;
        let mut idx = [0usize; 8];
        if (side as u64).pow(3) <= size as u64 {
            let o = x as usize + side * (y as usize + side * z as usize);
            let (sy, sz) = (side, side * side);
            let offs = [0, 1, sy, sy + 1, sz, sz + 1, sz + sy, sz + sy + 1];
            for k in 0..8 {
                idx[k] = (base + o + offs[k]) * FEATURES;
            }
        } else {
            let hx = [x, x + 1];
            let hy = [y.wrapping_mul(PRIMES[1]), (y + 1).wrapping_mul(PRIMES[1])];
            let hz = [z.wrapping_mul(PRIMES[2]), (z + 1).wrapping_mul(PRIMES[2])];
            for k in 0..8 {
                let h = hx[k & 1] ^ hy[(k >> 1) & 1] ^ hz[(k >> 2) & 1];
                idx[k] = (base + (h as usize & (size - 1))) * FEATURES;
            }
        }
        let wx = [1.0 - fx, fx];
        let wy = [1.0 - fy, fy];
        let wz = [1.0 - fz, fz];
        let mut w = [0.0f32; 8];
        for k in 0..8 {
            w[k] = wx[k & 1] * wy[(k >> 1) & 1] * wz[(k >> 2) & 1];
        }
        (idx, w, Vec3::new(fx, fy, fz))
    }

    /// Encodes `points` (unit cube) to `points.len() * width()` features, point-major.
    /// Level by level over all points, so that a level's table stays in cache; checked against
    /// [`HashGrid::forward_reference`].
    pub fn forward(&self, points: &[Vec3]) -> Vec<f32> {
        self.forward_as(points, simd())
    }

    fn forward_as(&self, points: &[Vec3], simd: bool) -> Vec<f32> {
        let width = self.width();
        let mut out = vec![0.0; points.len() * width];
        for level in 0..self.resolutions.len() {
            let lw = self.weight(level);
            if lw == 0.0 {
                continue;
            }
            let at = (width, level * FEATURES);
            if simd && avx2::forward_level(&self.level(level), points, lw, at, &mut out) {
                continue;
            }
            let look = |p: Vec3| self.lookup(level, p);
            for_each_prefetched(
                points,
                look,
                &[(Target::of(&self.table), 0)],
                |i, idx, w| {
                    let row = &mut out[i * width..(i + 1) * width];
                    let (mut a, mut b) = (0.0f32, 0.0f32);
                    for k in 0..8 {
                        let e = &self.table[idx[k]..idx[k] + 2];
                        a += w[k] * e[0];
                        b += w[k] * e[1];
                    }
                    row[level * FEATURES] = lw * a;
                    row[level * FEATURES + 1] = lw * b;
                },
            );
        }
        out
    }

    /// The scalar reference of [`HashGrid::forward`]: point by point, through `corners`.
    pub fn forward_reference(&self, points: &[Vec3]) -> Vec<f32> {
        let width = self.width();
        let mut out = vec![0.0; points.len() * width];
        for (p, row) in points.iter().zip(out.chunks_exact_mut(width)) {
            for level in 0..self.resolutions.len() {
                let c = self.corners(level, *p);
                let (mut a, mut b) = (0.0f32, 0.0f32);
                for k in 0..8 {
                    a += c.weight[k] * self.table[c.index[k]];
                    b += c.weight[k] * self.table[c.index[k] + 1];
                }
                let w = self.weight(level);
                row[level * FEATURES] = w * a;
                row[level * FEATURES + 1] = w * b;
            }
        }
        out
    }

    /// The gradient with respect to the points from `d_enc` (`points.len() * width()`).
    /// Points outside the unit cube get zero along the clamped axes.
    pub fn backward_points(&self, points: &[Vec3], d_enc: &[f32]) -> Vec<Vec3> {
        self.backward_points_as(points, d_enc, simd())
    }

    fn backward_points_as(&self, points: &[Vec3], d_enc: &[f32], simd: bool) -> Vec<Vec3> {
        let mut out = vec![Vec3::ZERO; points.len()];
        let mut part = Vec::with_capacity(points.len());
        for level in 0..self.resolutions.len() {
            if self.weight(level) == 0.0 {
                continue;
            }
            part.clear();
            self.backward_level(level, (points, d_enc), Some(&mut part), None, simd);
            out.iter_mut().zip(&part).for_each(|(a, b)| *a += *b);
        }
        mask_outside(points, &mut out);
        out
    }

    /// One level's backward work on a batch of `points` whose encoding's gradient is
    /// `d_enc`: each point's part of its gradient pushed onto `part`, and the table's gradient
    /// scattered into `grad` (the level's slice of the table's gradient), each where given.
    fn backward_level(
        &self,
        level: usize,
        (points, d_enc): (&[Vec3], &[f32]),
        mut part: Option<&mut Vec<Vec3>>,
        mut grad: Option<&mut [f32]>,
        simd: bool,
    ) {
        let (width, lw) = (self.width(), self.weight(level));
        let at = (width, level * FEATURES);
        let lv = self.level(level);
        if simd
            && avx2::backward_level(
                &lv,
                points,
                d_enc,
                lw,
                at,
                part.as_deref_mut(),
                grad.as_deref_mut(),
            )
        {
            return;
        }
        let (base, res) = (level * lv.table.len(), lv.res as f32);
        let mut targets = vec![(Target::of(&self.table), 0)];
        if let Some(g) = grad.as_deref() {
            targets.push((Target::of(g), base));
        }
        let look = |p: Vec3| {
            let (idx, w, f) = self.lookup_frac(level, p);
            (idx, (w, f))
        };
        for_each_prefetched(points, look, &targets, |j, idx, (cw, f)| {
            let d = &d_enc[j * width..(j + 1) * width];
            let gab = (lw * d[level * FEATURES], lw * d[level * FEATURES + 1]);
            if let Some(part) = part.as_deref_mut() {
                part.push(self.point_grad(idx, f, gab, res));
            }
            if let Some(g) = grad.as_deref_mut() {
                scatter(g, base, idx, cw, gab);
            }
        });
    }

    /// One level's part of a point's gradient: the gradient `(ga, gb)` of the level's two
    /// features through the trilinear weights at the fraction `f` of the cell (of side
    /// `1 / res`) whose corners are the table offsets `idx`.
    #[inline]
    fn point_grad(&self, idx: [usize; 8], f: Vec3, (ga, gb): (f32, f32), res: f32) -> Vec3 {
        let v = idx.map(|i| ga * self.table[i] + gb * self.table[i + 1]);
        // d/df of the trilinear sum, per axis: differences along that axis.
        let (wx, wy, wz) = ([1.0 - f.x, f.x], [1.0 - f.y, f.y], [1.0 - f.z, f.z]);
        let mut dd = Vec3::ZERO;
        for (k, vk) in v.iter().enumerate() {
            let (bx, by, bz) = (k & 1, (k >> 1) & 1, (k >> 2) & 1);
            let sgn = |b: usize| if b == 1 { 1.0 } else { -1.0 };
            dd += *vk
                * Vec3::new(
                    sgn(bx) * wy[by] * wz[bz],
                    wx[bx] * sgn(by) * wz[bz],
                    wx[bx] * wy[by] * sgn(bz),
                );
        }
        dd * res
    }

    /// [`HashGrid::backward_points`] of every `(points, d_enc)` batch, and
    /// [`HashGrid::accumulate_table_grad`] of them all into `grad`, in one pass that looks each
    /// point's corners up once a level (the two functions look them up once each). One rayon
    /// task per level for both; each level's part of the points' gradients is kept apart and
    /// the parts are summed in level order, so that both results are bit-identical to those
    /// two functions' for any thread count.
    pub fn backward(&self, batches: &[(&[Vec3], &[f32])], grad: &mut [f32]) -> Vec<Vec<Vec3>> {
        self.backward_as(batches, grad, true, simd())
    }

    /// [`HashGrid::backward`], with the points' gradients only when `points` (else empty).
    fn backward_as(
        &self,
        batches: &[(&[Vec3], &[f32])],
        grad: &mut [f32],
        points: bool,
        simd: bool,
    ) -> Vec<Vec<Vec3>> {
        let per_level = self.table_len() * FEATURES;
        let total: usize = batches.iter().map(|(p, _)| p.len()).sum();
        let parts: Vec<Vec<Vec3>> = grad
            .par_chunks_mut(per_level)
            .enumerate()
            .map(|(level, g)| {
                if self.weight(level) == 0.0 {
                    return Vec::new();
                }
                let mut part = Vec::with_capacity(if points { total } else { 0 });
                for batch in batches {
                    let p = points.then_some(&mut part);
                    self.backward_level(level, *batch, p, Some(&mut *g), simd);
                }
                part
            })
            .collect();
        if !points {
            return Vec::new();
        }
        let mut out = Vec::with_capacity(batches.len());
        let mut first = 0;
        for (points, _) in batches {
            let mut d = vec![Vec3::ZERO; points.len()];
            for part in parts.iter().filter(|p| !p.is_empty()) {
                d.iter_mut()
                    .zip(&part[first..first + points.len()])
                    .for_each(|(a, b)| *a += *b);
            }
            mask_outside(points, &mut d);
            first += points.len();
            out.push(d);
        }
        out
    }

    /// The scalar reference of [`HashGrid::backward_points`]: point by point, through `corners`.
    pub fn backward_points_reference(&self, points: &[Vec3], d_enc: &[f32]) -> Vec<Vec3> {
        let width = self.width();
        points
            .iter()
            .zip(d_enc.chunks_exact(width))
            .map(|(p, g)| {
                let mut d = Vec3::ZERO;
                for level in 0..self.resolutions.len() {
                    let c = self.corners(level, *p);
                    let w = self.weight(level);
                    let (ga, gb) = (w * g[level * FEATURES], w * g[level * FEATURES + 1]);
                    for k in 0..8 {
                        let v = ga * self.table[c.index[k]] + gb * self.table[c.index[k] + 1];
                        d += v * c.d_weight[k];
                    }
                }
                let inside = |v: f32| if (0.0..=1.0).contains(&v) { 1.0 } else { 0.0 };
                d * Vec3::new(inside(p.x), inside(p.y), inside(p.z))
            })
            .collect()
    }

    /// Adds the tables' gradient from every `(points, d_enc)` batch to `grad` (the table's
    /// length). One rayon task per level; within a level, batches and points in order.
    pub fn accumulate_table_grad(&self, batches: &[(&[Vec3], &[f32])], grad: &mut [f32]) {
        self.backward_as(batches, grad, false, simd());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_values;

    fn grid(log2_table: u32) -> HashGrid {
        let mut vals = test_values(7, 1 << 22).into_iter();
        let mut g = HashGrid::new(
            HashGridConfig {
                levels: 4,
                log2_table,
                base_resolution: 4,
                max_resolution: 64,
            },
            &mut || 0.5,
        );
        // Entries of order 1, so that differences are well above rounding.
        g.table
            .iter_mut()
            .for_each(|v| *v = vals.next().unwrap_or(0.0));
        g
    }

    fn points(n: usize) -> Vec<Vec3> {
        let v = test_values(3, 3 * n);
        v.chunks_exact(3)
            .map(|c| Vec3::new(c[0], c[1], c[2]) * 0.45 + 0.5)
            .collect()
    }

    #[test]
    fn levels_grow_geometrically_and_switch_to_hashing() {
        let g = grid(10);
        assert_eq!(g.resolutions, vec![4, 10, 25, 64]);
        // Level 0 (5^3 = 125 <= 1024 vertices) is dense: distinct vertices, distinct entries.
        let c = g.corners(0, Vec3::splat(0.3));
        let mut idx = c.index.to_vec();
        idx.sort_unstable();
        idx.dedup();
        assert_eq!(idx.len(), 8);
        // Trilinear weights sum to one.
        for level in 0..4 {
            let c = g.corners(level, Vec3::new(0.31, 0.77, 0.05));
            assert!((c.weight.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn encoding_is_exact_at_grid_vertices() {
        let g = grid(10);
        // At a vertex of level 0 the encoding is that vertex's entry.
        let p = Vec3::new(1.0, 2.0, 3.0) / 4.0;
        let e = g.forward(&[p]);
        let c = g.corners(0, p);
        let k = (0..8)
            .max_by(|a, b| c.weight[*a].total_cmp(&c.weight[*b]))
            .unwrap_or(0);
        assert!((c.weight[k] - 1.0).abs() < 1e-6);
        assert_eq!(e[0], g.table[c.index[k]]);
    }

    #[test]
    fn point_gradient_matches_finite_differences() {
        let g = grid(12);
        let pts = points(20);
        let d_enc = test_values(11, pts.len() * g.width());
        let loss = |p: &[Vec3]| -> f64 {
            g.forward(p)
                .iter()
                .zip(&d_enc)
                .map(|(a, b)| f64::from(*a) * f64::from(*b))
                .sum()
        };
        let an = g.backward_points(&pts, &d_enc);
        let eps = 1e-4;
        for (i, p) in pts.iter().enumerate() {
            for axis in 0..3 {
                let (mut plus, mut minus) = (pts.clone(), pts.clone());
                plus[i][axis] += eps;
                minus[i][axis] -= eps;
                let fd = (loss(&plus) - loss(&minus)) / (2.0 * f64::from(eps));
                let a = f64::from(an[i][axis]);
                assert!(
                    (fd - a).abs() < 2e-2 * (1.0 + a.abs()),
                    "point {i} {p} axis {axis}: analytic {a} vs finite difference {fd}"
                );
            }
        }
    }

    #[test]
    fn table_gradient_matches_finite_differences_and_is_deterministic() {
        let mut g = grid(8);
        let pts = points(50);
        let d_enc = test_values(5, pts.len() * g.width());
        let mut grad = vec![0.0; g.table.len()];
        g.accumulate_table_grad(&[(&pts, &d_enc)], &mut grad);
        // The loss is linear in the table: dL/dtable_i is L(e_i) exactly.
        for i in (0..g.table.len()).step_by(37) {
            let keep = g.table[i];
            let base: f64 = g
                .forward(&pts)
                .iter()
                .zip(&d_enc)
                .map(|(a, b)| f64::from(a * b))
                .sum();
            g.table[i] = keep + 0.5;
            let bumped: f64 = g
                .forward(&pts)
                .iter()
                .zip(&d_enc)
                .map(|(a, b)| f64::from(a * b))
                .sum();
            g.table[i] = keep;
            let fd = (bumped - base) / 0.5;
            assert!(
                (fd - f64::from(grad[i])).abs() < 1e-3,
                "entry {i}: analytic {} vs finite difference {fd}",
                grad[i]
            );
        }
        // The same in one task and in many: bit-identical.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let mut one = vec![0.0; g.table.len()];
        pool.install(|| g.accumulate_table_grad(&[(&pts, &d_enc)], &mut one));
        assert_eq!(one, grad);
    }

    #[test]
    fn the_simd_kernels_equal_the_scalar_ones_bit_for_bit() {
        #[cfg(target_arch = "x86_64")]
        if !avx2::available() {
            eprintln!("this CPU has no AVX2: the SIMD kernels are not run here");
        }
        // All levels hashed but the first; dense and hashed ones; point counts that leave a
        // partial block of 8 and one that is a single partial block.
        for (log2, n) in [(8, 301), (14, 300), (14, 3), (20, 77)] {
            let mut g = grid(log2);
            g.set_progress(0.6);
            let mut pts = points(n);
            // Outside the cube, on its faces, and NaN: the clamp's cases.
            pts[1] = Vec3::new(1.2, -0.5, 0.5);
            pts[2] = Vec3::new(1.0, 0.0, f32::NAN);
            assert_eq!(
                g.forward_as(&pts, true),
                g.forward_as(&pts, false),
                "forward, 2^{log2}"
            );
            let d_enc = test_values(12, pts.len() * g.width());
            assert_eq!(
                g.backward_points_as(&pts, &d_enc, true),
                g.backward_points_as(&pts, &d_enc, false),
                "point gradients, 2^{log2}"
            );
            let (mut simd, mut scalar) = (vec![0.0; g.table.len()], vec![0.0; g.table.len()]);
            let batches = [
                (pts.as_slice(), d_enc.as_slice()),
                (&pts[..n / 2], &d_enc[..n / 2 * g.width()]),
            ];
            let a = g.backward_as(&batches, &mut simd, true, true);
            let b = g.backward_as(&batches, &mut scalar, true, false);
            assert_eq!(a, b, "fused point gradients, 2^{log2}");
            assert!(simd == scalar, "table gradient, 2^{log2}");
        }
    }

    #[test]
    fn the_fast_encoding_matches_the_scalar_reference() {
        // 3 points: fewer than the prefetch ring holds.
        for (log2, n) in [(8, 300), (14, 300), (14, 3)] {
            let mut g = grid(log2);
            g.set_progress(0.6);
            let pts = points(n);
            let fast = g.forward(&pts);
            let slow = g.forward_reference(&pts);
            for (i, (a, b)) in fast.iter().zip(&slow).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-6 * (1.0 + b.abs()),
                    "value {i}: fast {a} vs reference {b}"
                );
            }
            let d_enc = test_values(12, pts.len() * g.width());
            let fast = g.backward_points(&pts, &d_enc);
            let slow = g.backward_points_reference(&pts, &d_enc);
            for (i, (a, b)) in fast.iter().zip(&slow).enumerate() {
                assert!(
                    (*a - *b).length() <= 1e-4 * (1.0 + b.length()),
                    "point {i}: fast {a} vs reference {b}"
                );
            }
        }
    }

    #[test]
    fn the_fused_backward_equals_the_two_passes_bit_for_bit() {
        let mut g = grid(8);
        // Some levels half open and one closed, so that weights and skips are both covered.
        g.set_progress(0.6);
        let mut a = points(40);
        // Points outside the unit cube, whose clamped axes get no gradient.
        a[3] = Vec3::new(1.2, 0.5, -0.1);
        a[7] = Vec3::new(0.3, -0.4, 1.5);
        let b = points(9);
        let (da, db) = (
            test_values(13, a.len() * g.width()),
            test_values(14, b.len() * g.width()),
        );
        let batches = [(a.as_slice(), da.as_slice()), (b.as_slice(), db.as_slice())];
        let mut two = vec![0.0; g.table.len()];
        g.accumulate_table_grad(&batches, &mut two);
        let separate = [g.backward_points(&a, &da), g.backward_points(&b, &db)];
        for threads in [1, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut one = vec![0.0; g.table.len()];
            let fused = pool.install(|| g.backward(&batches, &mut one));
            assert_eq!(one, two, "table gradient, {threads} threads");
            assert_eq!(fused, separate, "point gradients, {threads} threads");
        }
        assert!(separate[0][3].x == 0.0 && separate[0][3].z == 0.0 && separate[0][3].y != 0.0);
    }
}
