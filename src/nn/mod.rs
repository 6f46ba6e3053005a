//! Dense numerical kernels shared by the stages: no ECS, no IO.
//!
//! - [`gemm`]: row-major sgemm with either operand transposed.
//! - [`layers`]: dense, ReLU, softplus, sigmoid and positional encoding, each with a
//!   hand-written backward pass checked against finite differences.
//! - [`conv`]: Conv2d (im2col + GEMM) and global average pooling, with backward passes.
//! - [`pose_net`]: the paper code's pose network, forward and backward.
//! - [`adam`]: Adam with bias correction and exponential learning-rate decay.
//!
//! GEMM comes from `matrixmultiply` (runtime AVX/FMA dispatch; DESIGN.md §3 measured
//! it at 94-131 GFLOP/s on one core here), behind a safe, bounds-checked wrapper.

pub mod adam;
pub mod conv;
pub mod gemm;
pub mod layers;
pub mod pose_net;
