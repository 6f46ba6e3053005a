//! Stage `ray_batch` (DESIGN.md §3, the paper's code): `rays_per_image` random pixel rays
//! from each of the triplet's three images, plus the rays through up to `keypoints` of its
//! correspondences with bilinear ground-truth colours; NDC for forward-facing scenes.

use bevy_ecs::prelude::{Commands, IntoScheduleConfigs, IntoSystem, Res, ResMut, Resource};
use bevy_ecs::schedule::Schedule;
use serde::{Deserialize, Serialize};

use super::pose_net::{PoseNetConfig, PredictedPoses};
use super::training::{TrainLog, TrainSetup, Trainer};
use super::{PipelineError, Stage, record_outcome, stage_enabled};
use crate::app::Step;
use crate::channels::proto::RayBatchStats;
use crate::config::{Bound, check};
use crate::train::rays::{RayBatch, View, draw_batch};

/// Topic of the batch's statistics.
pub const STATS_TOPIC: &str = "/ray_batch/stats";

/// Config of `[ray_batch]`.
#[derive(Resource, Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RayBatchConfig {
    /// Random pixel rays per triplet image (the paper's code: 256).
    pub rays_per_image: usize,
    /// Correspondences per step, three rays each (the paper's code: 20).
    pub keypoints: usize,
    /// Warp rays to the reference camera's NDC (forward-facing scenes).
    pub ndc: bool,
    /// NDC: the near plane's depth. Metric: the near bound of the samples.
    pub near: f32,
    /// Metric only: the far bound of the samples.
    pub far: f32,
}

impl Default for RayBatchConfig {
    fn default() -> Self {
        Self {
            rays_per_image: 256,
            keypoints: 20,
            ndc: true,
            near: 1.0,
            far: 6.0,
        }
    }
}

impl RayBatchConfig {
    /// Checks ranges.
    ///
    /// # Errors
    /// `(key, why)` of the first bad value.
    pub fn validate(&self) -> Result<(), (String, String)> {
        if self.rays_per_image == 0 {
            return Err((
                "ray_batch.rays_per_image".into(),
                "must be at least 1".into(),
            ));
        }
        check("ray_batch.near", self.near, Bound::Positive)?;
        if !(self.ndc || self.far.is_finite() && self.far > self.near) {
            return Err(("ray_batch.far".into(), "must exceed ray_batch.near".into()));
        }
        Ok(())
    }
}

/// The step's rays.
#[derive(Resource, Debug, Clone, PartialEq)]
pub struct Rays(pub RayBatch);

#[expect(clippy::too_many_arguments, reason = "one system, its resources named")]
fn ray_batch_system(
    mut commands: Commands,
    cfg: Res<RayBatchConfig>,
    log_cfg: Res<PoseNetConfig>,
    setup: Res<TrainSetup>,
    poses: Res<PredictedPoses>,
    mut trainer: ResMut<Trainer>,
    mut log: ResMut<TrainLog>,
    step: Res<Step>,
) -> Result<(), PipelineError> {
    let s = &setup.setup;
    let t = s.train_triplet(poses.triplet);
    let views = [0, 1, 2].map(|k| View {
        image: &s.images[poses.frames[k]],
        camera: &s.cameras[poses.frames[k]],
        pose: poses.world_from_camera[k],
    });
    let batch = draw_batch(
        views,
        &t.correspondences,
        cfg.rays_per_image,
        cfg.keypoints,
        &s.space,
        &mut trainer.0.rng,
    );
    if log_cfg.log_every > 0 && step.0.is_multiple_of(log_cfg.log_every) {
        let stats = RayBatchStats {
            step: step.0,
            frames: poses.frames.iter().map(|f| *f as u32).collect(),
            pixel_rays: (3 * cfg.rays_per_image) as u32,
            correspondences: batch.keypoints.len() as u32,
        };
        log.writer()?.write(STATS_TOPIC, &stats)?;
    }
    commands.insert_resource(Rays(batch));
    Ok(())
}

/// Adds the stage's system to `schedule` (the `TrainStep` schedule).
pub fn add_to(schedule: &mut Schedule) {
    schedule.add_systems(
        ray_batch_system
            .pipe(record_outcome(Stage::RayBatch))
            .in_set(Stage::RayBatch)
            .run_if(stage_enabled(Stage::RayBatch)),
    );
}
