//! Dense numerical kernels shared by the stages: no ECS, no IO.
//!
//! - [`gemm`]: row-major sgemm with either operand transposed.
//! - [`layers`]: dense, ReLU, softplus, sigmoid and positional encoding, each with a
//!   hand-written backward pass checked against finite differences.
//! - [`conv`]: Conv2d (im2col + GEMM, or direct AVX2 kernels for the layers with 16, 32 or
//!   64 outputs, `conv_avx2`, which run as AVX-512, `conv_avx512`, bit for bit the same, where
//!   the CPU has it) and global average pooling, with backward passes.
//! - [`pose_net`]: the paper code's pose network, forward and backward.
//! - [`adam`]: Adam with bias correction and exponential learning-rate decay.
//! - [`hash_grid`]: instant-ngp's multiresolution hash encoding, forward and backward; its
//!   level kernels run as AVX2 (`hash_avx2`, bit-identical to the scalar ones) where the CPU
//!   has it.
//!
//! GEMM comes from `gemm` 0.18 (runtime AVX/FMA dispatch), behind a safe, bounds-checked
//! wrapper. On the hash-grid field's shapes (6144 rows of 32 or 64 into 64 or 4, one thread)
//! it ran the forward and input-gradient products 1.25-1.46x faster than `matrixmultiply`
//! and the weight gradients at 0.86-1.04x; on the MLP field's 256-wide shapes 0.97-1.08x
//! (a bench binary, five rounds each, medians, 2026-12-18). `gemm` runs AVX-512 only with its
//! `nightly` feature, so where the CPU has AVX-512F every product runs our kernel
//! (`gemm_avx512`) instead.

pub mod adam;
pub mod conv;
#[cfg(target_arch = "x86_64")]
mod conv_avx2;
#[cfg(target_arch = "x86_64")]
mod conv_avx512;
pub mod field;
pub mod gemm;
#[cfg(target_arch = "x86_64")]
mod gemm_avx512;
#[cfg(target_arch = "x86_64")]
mod hash_avx2;
pub mod hash_grid;
pub mod layers;
pub mod pose_net;

/// Whether the kernels that have SIMD versions run them, where the CPU has them (see
/// `hash_avx2`, `conv_avx2` and `conv_avx512`, `gemm_avx512` and Adam's AVX loop): unless
/// `SANERF_SCALAR` is set to `1` (read once).
pub(crate) fn simd() -> bool {
    static SCALAR: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    !*SCALAR.get_or_init(|| std::env::var("SANERF_SCALAR").is_ok_and(|v| v == "1"))
}

/// Deterministic values in [-1, 1) for the tests of this module's kernels.
#[cfg(test)]
pub(crate) fn test_values(seed: u32, n: usize) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (s >> 8) as f32 / (1u32 << 24) as f32 * 2.0 - 1.0
        })
        .collect()
}
