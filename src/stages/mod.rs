//! The eight pipeline stages (DESIGN.md §1), one file each, and what they share.
//!
//! `Preprocess` runs ingest → sift_triplets → reference_frame once; `TrainStep`
//! runs pose_net → ray_batch → render → loss → metrics once per step. Each stage
//! is a system in its [`Stage`] set; a stage skips itself when its output
//! resource already exists (restored by resume), and every stage stops when an
//! earlier one failed or the [`RunPlan`] excludes it.

pub mod ingest;
pub mod loss;
pub mod metrics;
pub mod pose_net;
pub mod ray_batch;
pub mod reference_frame;
pub mod render;
pub mod sift_triplets;
pub mod training;

use bevy_ecs::prelude::{In, Res, ResMut, Resource, SystemSet};
use serde::{Deserialize, Serialize};

use crate::channels::{LogError, ReadError};

/// A pipeline stage. One name per stage everywhere: this variant, `src/stages/<stage>.rs`,
/// the `[<stage>]` config section, the `/<stage>/...` topics and `tests/stage_<stage>.rs`.
#[derive(
    SystemSet,
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "snake_case")]
#[clap(rename_all = "snake_case")]
pub enum Stage {
    /// Reads and validates the images, intrinsics and reference poses.
    Ingest,
    /// SIFT features, pair matches and triplets.
    SiftTriplets,
    /// The paper's reference frame and the coverage check.
    ReferenceFrame,
    /// Pose-net forward pass on the step's triplet.
    PoseNet,
    /// Random pixel rays plus keypoint rays.
    RayBatch,
    /// CPU volume rendering, coarse then fine.
    Render,
    /// L_pr + L_3D, backward pass and Adam step.
    Loss,
    /// PSNR, SSIM, ATE and checkpoints.
    Metrics,
}

impl Stage {
    /// Every stage, in pipeline order.
    pub const ALL: [Self; 8] = [
        Self::Ingest,
        Self::SiftTriplets,
        Self::ReferenceFrame,
        Self::PoseNet,
        Self::RayBatch,
        Self::Render,
        Self::Loss,
        Self::Metrics,
    ];

    /// The snake_case name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Ingest => "ingest",
            Self::SiftTriplets => "sift_triplets",
            Self::ReferenceFrame => "reference_frame",
            Self::PoseNet => "pose_net",
            Self::RayBatch => "ray_batch",
            Self::Render => "render",
            Self::Loss => "loss",
            Self::Metrics => "metrics",
        }
    }

    /// Position in the pipeline, from 0.
    pub fn index(self) -> usize {
        Self::ALL.iter().position(|s| *s == self).unwrap_or(0)
    }

    /// Whether the stage runs once, in `Preprocess` (else once per step, in `TrainStep`).
    pub fn is_preprocess(self) -> bool {
        self <= Self::ReferenceFrame
    }

    /// The stage's MCAP file in the run folder. Training stages share `03_train.segNNN.mcap`.
    pub fn file_name(self) -> String {
        if self.is_preprocess() {
            format!("{:02}_{}.mcap", self.index(), self.name())
        } else {
            "03_train.seg000.mcap".to_owned()
        }
    }
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Why a stage stopped the run.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// Ingest failed on its input.
    #[error(transparent)]
    Ingest(#[from] ingest::IngestError),
    /// SIFT or matching failed.
    #[error(transparent)]
    Sift(#[from] sift_triplets::SiftError),
    /// No reference frame, or frames not covered.
    #[error(transparent)]
    ReferenceFrame(#[from] reference_frame::ReferenceFrameError),
    /// The log could not be written.
    #[error(transparent)]
    Log(#[from] LogError),
    /// A stored stage could not be reloaded.
    #[error(transparent)]
    Read(#[from] ReadError),
    /// A stored stage was readable but its content was not what the stage writes.
    #[error("{path}: cannot restore stage `{stage}`: {why}")]
    Restore {
        /// The stage file.
        path: String,
        /// The stage.
        stage: Stage,
        /// What was wrong.
        why: String,
    },
    /// Training cannot start or continue.
    #[error("{why}")]
    Train {
        /// What is wrong.
        why: String,
    },
    /// A non-finite value appeared; no parameter was updated at this step.
    #[error(
        "training diverged at step {step}: {what} is not finite; the last checkpoint is the last good state: resume it with a lower learning rate (--resume --set loss.lr=... or pose_net.lr=...)"
    )]
    Diverged {
        /// The step.
        step: u64,
        /// What was not finite.
        what: String,
    },
}

/// Which stages this run executes (set from `--from`, `--until`, `--only`).
#[derive(Resource, Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunPlan {
    /// First stage to compute; earlier ones must be restored.
    pub first: Stage,
    /// Last stage to run; the run stops cleanly after it.
    pub last: Stage,
}

impl Default for RunPlan {
    fn default() -> Self {
        Self {
            first: Stage::Ingest,
            last: Stage::Metrics,
        }
    }
}

/// The outcome so far: the first stage error, which stops every later stage.
#[derive(Resource, Debug, Default)]
pub struct RunStatus {
    /// The stage that failed and why.
    pub failure: Option<(Stage, PipelineError)>,
}

/// Run condition: `stage` is in the plan and no earlier stage failed.
pub fn stage_enabled(stage: Stage) -> impl FnMut(Res<RunPlan>, Res<RunStatus>) -> bool + Clone {
    move |plan: Res<RunPlan>, status: Res<RunStatus>| {
        status.failure.is_none() && plan.first <= stage && stage <= plan.last
    }
}

/// Pipes a stage system's result into [`RunStatus`].
pub fn record_outcome(
    stage: Stage,
) -> impl FnMut(In<Result<(), PipelineError>>, ResMut<RunStatus>) + Clone {
    move |In(result): In<Result<(), PipelineError>>, mut status: ResMut<RunStatus>| {
        if let Err(e) = result
            && status.failure.is_none()
        {
            status.failure = Some((stage, e));
        }
    }
}
