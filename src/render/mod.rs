//! Volume rendering (issue #4): pure math, no ECS, no IO.
//!
//! [`volume`] holds the scalar reference of one ray's compositing, forward and backward,
//! and the expected 3D point of a keypoint ray (DESIGN.md §3). SIMD kernels, when they
//! come, are checked against it. [`batch`] renders batches of rays through the fields;
//! [`occupancy`] measures how much of their sampling lies in empty space; [`proposal`]
//! holds the loss that trains a proposal field's sampling; [`distortion`] the loss that
//! gathers a ray's weights.

pub mod batch;
pub mod distortion;
pub mod occupancy;
pub mod proposal;
pub mod volume;
