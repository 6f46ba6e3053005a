//! sanerf: pose-free NeRF (SaNeRF, *Structure-Aware NeRF without Posed Camera via
//! Epipolar Constraint*) on the CPU, built as a pipeline of `bevy_ecs` stages.
//!
//! Every stage writes typed protobuf channels into its own MCAP file under
//! `runs/<run-id>/`; a stage is complete when its `StageEnd` is readable, and a
//! resumed run reloads complete stages from those files (see `DESIGN.md` §2).
//!
//! Layers: [`geom`] is pure math; [`formats`] reads scene files; [`channels`]
//! writes and reads the MCAP logs; [`stages`] holds one file per pipeline stage;
//! [`app`] builds the `World` and its schedules; [`runner`] drives a run.

pub mod app;
pub mod channels;
pub mod config;
pub mod formats;
pub mod geom;
pub mod metrics;
pub mod nn;
pub mod render;
pub mod rng;
pub mod runner;
pub mod stages;
pub mod synth;
pub mod train;

/// mimalloc serves every allocation of the binaries and tests that link sanerf. The system
/// allocator returns each large buffer of a training step (a hash table's gradient is 64 MB)
/// to the kernel and faults it back in, page by page, on the next step: a 504x378 fern run of
/// 4000 steps took 105 million minor page faults.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;
