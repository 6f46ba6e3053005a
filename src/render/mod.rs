//! Volume rendering (issue #4): pure math, no ECS, no IO.
//!
//! [`volume`] holds the scalar reference of one ray's compositing, forward and backward,
//! and the expected 3D point of a keypoint ray (DESIGN.md §3). SIMD kernels, when they
//! come, are checked against it.

pub mod batch;
pub mod volume;
