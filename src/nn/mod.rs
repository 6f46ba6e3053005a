//! Dense numerical kernels shared by the stages: no ECS, no IO.
//!
//! GEMM comes from `matrixmultiply` (runtime AVX/FMA dispatch; DESIGN.md §3 measured
//! it at 94-131 GFLOP/s on one core here), behind a safe, bounds-checked wrapper.

pub mod gemm;
