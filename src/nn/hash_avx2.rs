//! AVX2 kernels of the hash encoding ([`super::hash_grid`]), one level at a time: 8 points a
//! vector, one point a lane, each corner's two features loaded as one 64-bit word a lane.
//!
//! They do the scalar kernels' arithmetic in the same order, with no fused multiply-add, so
//! their results are the scalar kernels' bit for bit (the tests in `hash_grid` assert
//! equality): which kernel a CPU runs changes no result, and a checkpoint resumes the same on
//! a CPU without AVX2. The table gradient is scattered by scalar code, point by point and
//! corner by corner, in the scalar kernel's order.
#![expect(
    unsafe_code,
    reason = "SIMD intrinsics, and loads from a table through a raw pointer"
)]

use std::arch::x86_64::{
    __m256, __m256i, _mm256_add_epi32, _mm256_add_ps, _mm256_and_si256, _mm256_castpd_ps,
    _mm256_castps_pd, _mm256_castsi256_ps, _mm256_cvtepi32_ps, _mm256_cvttps_epi32,
    _mm256_loadu_ps, _mm256_max_ps, _mm256_min_epi32, _mm256_min_ps, _mm256_mul_ps,
    _mm256_mullo_epi32, _mm256_permute2f128_ps, _mm256_permute4x64_pd, _mm256_set_epi64x,
    _mm256_set1_epi32, _mm256_set1_ps, _mm256_setzero_ps, _mm256_shuffle_ps, _mm256_slli_epi32,
    _mm256_storeu_ps, _mm256_storeu_si256, _mm256_sub_ps, _mm256_unpackhi_ps, _mm256_unpacklo_ps,
    _mm256_xor_si256,
};

use glam::Vec3;

use super::hash_grid::{FEATURES, Level, PRIMES, Target};

/// Lanes: points per vector.
const LANES: usize = 8;
/// How many blocks ahead the kernels look corners up and prefetch their entries.
const AHEAD_BLOCKS: usize = 2;
/// How many points ahead the kernels prefetch their rows of the encoding (or its gradient).
///
/// A level's pass reads (or writes) two floats of each point's row of `width` floats, one
/// cache line a point at a stride the hardware prefetchers did not follow: before these
/// prefetches a fifth of the backward kernel's samples (`perf`) stalled on that load. With
/// them, `sanerf-bench hash-grid` on the Zen 5 machine, 8 alternating pairs: backward
/// 0.66x and forward 0.90x the time; 16 to 256 points ahead measured alike.
const ROWS_AHEAD: usize = 64;

/// Whether this CPU runs these kernels (AVX2; checked once, then cached by `std`).
pub(crate) fn available() -> bool {
    std::arch::is_x86_feature_detected!("avx2")
}

/// A block of up to 8 points at one level: each corner's offset in the level's table (in
/// floats: entry index times [`FEATURES`]), corner-major, and the points' fractions in their
/// cells.
#[derive(Clone, Copy)]
struct Block {
    off: [[u32; LANES]; 8],
    f: [__m256; 3],
}

impl Block {
    /// Asks for the cache lines of every corner's entry in each target (a hint). Only the
    /// even corners: corner `k + 1` is the next vertex along x, whose entry is the next one
    /// (dense) or one whose index differs from `k`'s in the low bits only (`x ^ (x + 1)`,
    /// hashed), in the same cache line but for one cell in eight or so.
    fn prefetch(&self, targets: &[Target]) {
        for t in targets {
            for corner in self.off.iter().step_by(2) {
                corner.iter().for_each(|o| t.prefetch(*o as usize));
            }
        }
    }
}

/// Loads one coordinate of the (up to 8) points into a vector; missing lanes are 0.
#[target_feature(enable = "avx2")]
fn coordinate(points: &[Vec3], axis: usize) -> __m256 {
    let mut v = [0.0f32; LANES];
    v.iter_mut()
        .zip(points)
        .for_each(|(v, p)| *v = p.to_array()[axis]);
    // SAFETY: `v` is 8 f32s, the 32 bytes that an unaligned load reads.
    unsafe { _mm256_loadu_ps(v.as_ptr()) }
}

/// The corners of up to 8 points: `HashGrid::lookup_frac`'s arithmetic, lane by lane.
#[target_feature(enable = "avx2")]
fn block(lv: &Level<'_>, points: &[Vec3]) -> Block {
    let (zero, one) = (_mm256_setzero_ps(), _mm256_set1_ps(1.0));
    let rf = _mm256_set1_ps(lv.res as f32);
    let top = _mm256_set1_epi32((lv.res - 1) as i32);
    let mut cell = [_mm256_set1_epi32(0); 3];
    let mut f = [zero; 3];
    for axis in 0..3 {
        // Clamp as glam does (`max` then `min`; a NaN lane becomes 0), scale, truncate.
        let v = _mm256_min_ps(_mm256_max_ps(coordinate(points, axis), zero), one);
        let scaled = _mm256_mul_ps(v, rf);
        cell[axis] = _mm256_min_epi32(_mm256_cvttps_epi32(scaled), top);
        f[axis] = _mm256_sub_ps(scaled, _mm256_cvtepi32_ps(cell[axis]));
    }
    let k1 = _mm256_set1_epi32(1);
    let mut idx = [_mm256_set1_epi32(0); 8];
    if lv.dense {
        let side = _mm256_set1_epi32((lv.res + 1) as i32);
        let o = _mm256_add_epi32(
            cell[0],
            _mm256_mullo_epi32(
                side,
                _mm256_add_epi32(cell[1], _mm256_mullo_epi32(side, cell[2])),
            ),
        );
        let (sy, sz) = (lv.res + 1, (lv.res + 1) * (lv.res + 1));
        let offs = [0, 1, sy, sy + 1, sz, sz + 1, sz + sy, sz + sy + 1];
        for (i, off) in idx.iter_mut().zip(offs) {
            *i = _mm256_add_epi32(o, _mm256_set1_epi32(off as i32));
        }
    } else {
        let mul = |v: __m256i, p: u32| _mm256_mullo_epi32(v, _mm256_set1_epi32(p as i32));
        let hx = [cell[0], _mm256_add_epi32(cell[0], k1)];
        let hy = [
            mul(cell[1], PRIMES[1]),
            mul(_mm256_add_epi32(cell[1], k1), PRIMES[1]),
        ];
        let hz = [
            mul(cell[2], PRIMES[2]),
            mul(_mm256_add_epi32(cell[2], k1), PRIMES[2]),
        ];
        let mask = _mm256_set1_epi32(lv.mask as i32);
        for (k, i) in idx.iter_mut().enumerate() {
            let h = _mm256_xor_si256(
                _mm256_xor_si256(hx[k & 1], hy[(k >> 1) & 1]),
                hz[(k >> 2) & 1],
            );
            *i = _mm256_and_si256(h, mask);
        }
    }
    const _: () = assert!(FEATURES == 2, "the offsets double the entry index");
    let mut off = [[0u32; LANES]; 8];
    for (o, i) in off.iter_mut().zip(idx) {
        // SAFETY: `o` is 8 u32s, the 32 bytes that an unaligned store writes.
        unsafe { _mm256_storeu_si256(o.as_mut_ptr().cast(), _mm256_slli_epi32::<1>(i)) };
    }
    Block { off, f }
}

/// The trilinear factors of a block: per axis, `[1 - f, f]`.
#[target_feature(enable = "avx2")]
fn factors(b: &Block) -> [[__m256; 2]; 3] {
    let one = _mm256_set1_ps(1.0);
    b.f.map(|f| [_mm256_sub_ps(one, f), f])
}

/// Corner `k`'s trilinear weight, `wx * wy * wz` in that order.
#[target_feature(enable = "avx2")]
fn weight(w: &[[__m256; 2]; 3], k: usize) -> __m256 {
    _mm256_mul_ps(
        _mm256_mul_ps(w[0][k & 1], w[1][(k >> 1) & 1]),
        w[2][(k >> 2) & 1],
    )
}

/// The two features of every lane's corner at offsets `off` of `table`.
///
/// # Safety
/// Every offset is at most `table.len() - 2`.
#[target_feature(enable = "avx2")]
unsafe fn entries(table: &[f32], off: &[u32; LANES]) -> (__m256, __m256) {
    // Each corner's two features as one 64-bit load, four to a vector. On the Zen 5 machine
    // (`sanerf-bench hash-grid`, medians of 8 alternating rounds) these took 12.8 / 27.6 ns a
    // point and level (forward / backward) where 64-bit gathers (`_mm256_i32gather_pd`) took
    // 13.4 / 30.7, and 512-bit gathers took 1.5x and 1.4x the gathers' time.
    let pair = |lane: usize| {
        // SAFETY: the caller keeps each offset, and the offset plus one, inside `table`: the
        // 8 bytes at float `offset` are the two features.
        unsafe {
            table
                .as_ptr()
                .add(off[lane] as usize)
                .cast::<i64>()
                .read_unaligned()
        }
    };
    // As integers, so that no step treats the bits as a double.
    let lo = _mm256_castsi256_ps(_mm256_set_epi64x(pair(3), pair(2), pair(1), pair(0)));
    let hi = _mm256_castsi256_ps(_mm256_set_epi64x(pair(7), pair(6), pair(5), pair(4)));
    // [a0 b0 a1 b1 | a2 b2 a3 b3] and [a4 b4 a5 b5 | a6 b6 a7 b7] -> [a0 a1 a4 a5 | a2 a3 a6 a7]
    // -> [a0 a1 a2 a3 | a4 a5 a6 a7], and the same for b.
    let order =
        |v: __m256| _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(v)));
    (
        order(_mm256_shuffle_ps::<0b10_00_10_00>(lo, hi)),
        order(_mm256_shuffle_ps::<0b11_01_11_01>(lo, hi)),
    )
}

/// Calls `f(first, count, block)` for each block of 8 points in order, with the block after
/// it already looked up and its entries in every target prefetched.
#[target_feature(enable = "avx2")]
fn for_each_block(
    lv: &Level<'_>,
    points: &[Vec3],
    targets: &[Target],
    mut f: impl FnMut(usize, usize, &Block),
) {
    let blocks: Vec<&[Vec3]> = points.chunks(LANES).collect();
    let look = |b: &[Vec3]| {
        let blk = block(lv, b);
        blk.prefetch(targets);
        blk
    };
    let Some(first) = blocks.first() else {
        return;
    };
    let first = look(first);
    let mut ring = [first; AHEAD_BLOCKS];
    for (slot, b) in ring.iter_mut().zip(&blocks).skip(1) {
        *slot = look(b);
    }
    for (j, pts) in blocks.iter().enumerate() {
        let cur = ring[j % AHEAD_BLOCKS];
        if let Some(b) = blocks.get(j + AHEAD_BLOCKS) {
            ring[j % AHEAD_BLOCKS] = look(b);
        }
        f(j * LANES, pts.len(), &cur);
    }
}

/// Checks that the level's offsets fit the signed 32-bit lanes that compute them.
fn fits(lv: &Level<'_>) -> bool {
    lv.table.len() < i32::MAX as usize
}

/// `HashGrid::forward`'s work at one level: `lw` times the level's two features of each point,
/// into columns `col` and `col + 1` of `out` (rows of `width`). False, with nothing written,
/// where this CPU lacks AVX2 or the table is too large for 32-bit offsets.
pub(crate) fn forward_level(
    lv: &Level<'_>,
    points: &[Vec3],
    lw: f32,
    (width, col): (usize, usize),
    out: &mut [f32],
) -> bool {
    if !available() || !fits(lv) {
        return false;
    }
    // SAFETY: the CPU has AVX2 (checked above).
    unsafe { forward_avx2(lv, points, lw, (width, col), out) };
    true
}

#[target_feature(enable = "avx2")]
fn forward_avx2(
    lv: &Level<'_>,
    points: &[Vec3],
    lw: f32,
    (width, col): (usize, usize),
    out: &mut [f32],
) {
    let lwv = _mm256_set1_ps(lw);
    let rows = Target::of(out);
    for_each_block(lv, points, &[Target::of(lv.table)], |first, n, b| {
        (first + ROWS_AHEAD..first + ROWS_AHEAD + LANES)
            .for_each(|p| rows.prefetch(p * width + col));
        let w = factors(b);
        let (mut a, mut c) = (_mm256_setzero_ps(), _mm256_setzero_ps());
        for k in 0..8 {
            let wk = weight(&w, k);
            // SAFETY: `block` masks hashed offsets to the table and keeps dense ones inside
            // the level's (res + 1)^3 vertices, which fit it; each is twice an entry index,
            // so it and the next float are inside the level's table.
            let (ea, eb) = unsafe { entries(lv.table, &b.off[k]) };
            a = _mm256_add_ps(a, _mm256_mul_ps(wk, ea));
            c = _mm256_add_ps(c, _mm256_mul_ps(wk, eb));
        }
        let (mut va, mut vc) = ([0.0f32; LANES], [0.0f32; LANES]);
        // SAFETY: `va` and `vc` are 8 f32s each, the 32 bytes an unaligned store writes.
        unsafe {
            _mm256_storeu_ps(va.as_mut_ptr(), _mm256_mul_ps(lwv, a));
            _mm256_storeu_ps(vc.as_mut_ptr(), _mm256_mul_ps(lwv, c));
        }
        for lane in 0..n {
            let row = (first + lane) * width + col;
            out[row] = va[lane];
            out[row + 1] = vc[lane];
        }
    });
}

/// `HashGrid`'s backward work at one level, from the gradient `d_enc` of the encoding (rows
/// of `width`, this level's two features at `col`) times `lw`: each point's part of its
/// gradient pushed onto `part`, and the table's gradient added into `grad` (the level's
/// slice), each where given. False, with nothing done, where this CPU lacks AVX2 or the
/// table is too large for 32-bit offsets.
pub(crate) fn backward_level(
    lv: &Level<'_>,
    points: &[Vec3],
    d_enc: &[f32],
    lw: f32,
    (width, col): (usize, usize),
    part: Option<&mut Vec<Vec3>>,
    grad: Option<&mut [f32]>,
) -> bool {
    if !available() || !fits(lv) {
        return false;
    }
    // The scatter writes through a raw pointer at the table's offsets.
    assert!(
        grad.as_deref().is_none_or(|g| g.len() == lv.table.len()),
        "the level's gradient is as long as its table"
    );
    // SAFETY: the CPU has AVX2 (checked above).
    unsafe { backward_avx2(lv, points, d_enc, lw, (width, col), part, grad) };
    true
}

#[target_feature(enable = "avx2")]
fn backward_avx2(
    lv: &Level<'_>,
    points: &[Vec3],
    d_enc: &[f32],
    lw: f32,
    (width, col): (usize, usize),
    mut part: Option<&mut Vec<Vec3>>,
    mut grad: Option<&mut [f32]>,
) {
    let res = _mm256_set1_ps(lv.res as f32);
    let mut targets = vec![Target::of(lv.table)];
    if let Some(g) = grad.as_deref() {
        targets.push(Target::of(g));
    }
    let rows = Target::of(d_enc);
    for_each_block(lv, points, &targets, |first, n, b| {
        (first + ROWS_AHEAD..first + ROWS_AHEAD + LANES)
            .for_each(|p| rows.prefetch(p * width + col));
        let (mut ga, mut gb) = ([0.0f32; LANES], [0.0f32; LANES]);
        for lane in 0..n {
            let row = (first + lane) * width + col;
            ga[lane] = lw * d_enc[row];
            gb[lane] = lw * d_enc[row + 1];
        }
        // SAFETY: `ga` and `gb` are 8 f32s each, the 32 bytes an unaligned load reads.
        let (ga, gb) = unsafe { (_mm256_loadu_ps(ga.as_ptr()), _mm256_loadu_ps(gb.as_ptr())) };
        let w = factors(b);
        if let Some(part) = part.as_deref_mut() {
            // `point_grad`: per axis, the corners' values times the other two axes' factors,
            // signed by the corner's side on that axis, summed in corner order.
            let mut d = [_mm256_setzero_ps(); 3];
            for k in 0..8 {
                // SAFETY: as in `forward_avx2`, the offsets lie inside the level's table.
                let (ea, eb) = unsafe { entries(lv.table, &b.off[k]) };
                let v = _mm256_add_ps(_mm256_mul_ps(ga, ea), _mm256_mul_ps(gb, eb));
                let bits = [k & 1, (k >> 1) & 1, (k >> 2) & 1];
                let others = [
                    _mm256_mul_ps(w[1][bits[1]], w[2][bits[2]]),
                    _mm256_mul_ps(w[0][bits[0]], w[2][bits[2]]),
                    _mm256_mul_ps(w[0][bits[0]], w[1][bits[1]]),
                ];
                for axis in 0..3 {
                    let term = _mm256_mul_ps(v, others[axis]);
                    d[axis] = if bits[axis] == 1 {
                        _mm256_add_ps(d[axis], term)
                    } else {
                        _mm256_sub_ps(d[axis], term)
                    };
                }
            }
            let mut out = [[0.0f32; LANES]; 3];
            for (o, v) in out.iter_mut().zip(d) {
                // SAFETY: `o` is 8 f32s, the 32 bytes an unaligned store writes.
                unsafe { _mm256_storeu_ps(o.as_mut_ptr(), _mm256_mul_ps(v, res)) };
            }
            part.extend((0..n).map(|l| Vec3::new(out[0][l], out[1][l], out[2][l])));
        }
        if let Some(g) = grad.as_deref_mut() {
            // Each corner's `(w_k ga, w_k gb)`, lane by lane as pairs, so that the scatter reads
            // a lane's pair as one 64-bit word.
            let mut pairs = [[0.0f32; 2 * LANES]; 8];
            for (k, row) in pairs.iter_mut().enumerate() {
                let wk = weight(&w, k);
                let (pa, pb) = (_mm256_mul_ps(wk, ga), _mm256_mul_ps(wk, gb));
                // [a0 b0 a1 b1 | a4 b4 a5 b5] and [a2 b2 a3 b3 | a6 b6 a7 b7]
                let (lo, hi) = (_mm256_unpacklo_ps(pa, pb), _mm256_unpackhi_ps(pa, pb));
                // SAFETY: each row is 16 f32s, the two 32-byte unaligned stores' 64 bytes.
                unsafe {
                    _mm256_storeu_ps(row.as_mut_ptr(), _mm256_permute2f128_ps::<0x20>(lo, hi));
                    _mm256_storeu_ps(
                        row.as_mut_ptr().add(LANES),
                        _mm256_permute2f128_ps::<0x31>(lo, hi),
                    );
                }
            }
            let offsets = &b.off;
            let p = g.as_mut_ptr();
            for lane in 0..n {
                for k in 0..8 {
                    let i = offsets[k][lane] as usize;
                    // SAFETY: as in `forward_avx2`, each offset and the next float lie inside
                    // the level's table, whose length `g` has.
                    unsafe {
                        *p.add(i) += pairs[k][2 * lane];
                        *p.add(i + 1) += pairs[k][2 * lane + 1];
                    }
                }
            }
        }
    });
}
