//! Stage `render`: CPU volume rendering of the step's rays, coarse then fine
//! ([`crate::render::batch`]), through the field profile of DESIGN.md §3. It logs the
//! keypoint rays' expected 3D points (`/render/keypoints3d`, foxglove.PointCloud, in the
//! reference camera's frame, coloured by their pixels) every `log_every` steps, and renders
//! of the step's three views at their current poses (`/render/camNN/rgb`,
//! foxglove.RawImage, `image_width` wide) every `image_every` steps and at the last.

use bevy_ecs::prelude::{Commands, IntoScheduleConfigs, IntoSystem, Res, ResMut, Resource};
use bevy_ecs::schedule::Schedule;
use serde::{Deserialize, Serialize};

use super::pose_net::PredictedPoses;
use super::ray_batch::Rays;
use super::training::{LastStep, TrainLog, TrainSetup, Trainer};
use super::{PipelineError, Stage, record_outcome, stage_enabled};
use crate::app::{Seed, Step};
use crate::channels::messages::{point_cloud, rgb8_image};
use crate::channels::{camera_frame, camera_topic};
use crate::nn::field::{FieldConfig, FieldKind};
use crate::nn::hash_grid::HashGridConfig;
use crate::render::batch::{Fields, RayRender, Sampling, render_for_backward};
use crate::train::eval::{keypoint_points, render_view};
use crate::train::state::TrainState;

/// The step's keypoint rays' expected 3D points, in the reference camera's frame.
pub const KEYPOINTS_TOPIC: &str = "/render/keypoints3d";

/// Config of `[render]`.
#[derive(Resource, Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RenderConfig {
    /// `hashgrid` (the CPU default) or `mlp` (the paper's code).
    pub field: FieldKind,
    /// Hidden width; default 64 (hashgrid) or 256 (mlp).
    pub hidden: Option<usize>,
    /// Hidden layers; default 2 (hashgrid) or 8 (mlp).
    pub depth: Option<usize>,
    /// Positional-encoding frequencies (mlp).
    pub frequencies: usize,
    /// The hash encoding (hashgrid).
    pub hash: HashGridConfig,
    /// Min corner of the box the hash grid spans (NDC by default).
    pub box_min: [f32; 3],
    /// Max corner.
    pub box_max: [f32; 3],
    /// Coarse samples per ray (the paper's code: 64).
    pub coarse_samples: usize,
    /// Fine (importance) samples per ray (the paper's code: 64; 0: coarse only).
    pub fine_samples: usize,
    /// A separate fine field; default: yes for mlp (the paper's code), no for hashgrid.
    pub fine_field: Option<bool>,
    /// A proposal field (mip-NeRF 360's, as nerfacto uses it) renders the coarse samples: a
    /// small density-only hash field trained by the interlevel loss (`loss.interlevel`), so
    /// that the field renders only the `fine_samples` drawn from its weights.
    pub proposal: bool,
    /// The proposal field's hidden width (one hidden layer).
    pub proposal_hidden: usize,
    /// The proposal field's hash encoding.
    pub proposal_hash: HashGridConfig,
    /// Coarse-to-fine (hashgrid): the finer levels open one by one over this fraction of the
    /// steps (BARF's schedule for encodings); 0 opens them all from the start.
    pub coarse_to_fine: f32,
    /// Log `/render/keypoints3d` (the step's keypoint rays' expected 3D points) every this
    /// many steps (0: never).
    pub log_every: u64,
    /// Render the step's three views at their current poses into `/render/camNN/rgb` every
    /// this many steps and at the last step (0: never).
    pub image_every: u64,
    /// Width of those renders in pixels (at most the image's own; the height keeps the
    /// aspect ratio).
    pub image_width: u32,
}

impl Default for RenderConfig {
    fn default() -> Self {
        let f = FieldConfig::hashgrid();
        Self {
            field: FieldKind::Hashgrid,
            hidden: None,
            depth: None,
            frequencies: f.frequencies,
            hash: f.hash,
            box_min: f.box_min,
            box_max: f.box_max,
            coarse_samples: 64,
            fine_samples: 64,
            fine_field: None,
            proposal: false,
            proposal_hidden: 16,
            proposal_hash: HashGridConfig {
                levels: 5,
                log2_table: 16,
                base_resolution: 16,
                max_resolution: 256,
            },
            coarse_to_fine: 0.0,
            log_every: 10,
            image_every: 1000,
            image_width: 128,
        }
    }
}

impl RenderConfig {
    /// The field's shape with the kind's defaults filled in.
    pub fn field_config(&self) -> FieldConfig {
        let base = match self.field {
            FieldKind::Hashgrid => FieldConfig::hashgrid(),
            FieldKind::Mlp => FieldConfig::mlp(),
        };
        FieldConfig {
            kind: self.field,
            hidden: self.hidden.unwrap_or(base.hidden),
            depth: self.depth.unwrap_or(base.depth),
            frequencies: self.frequencies,
            hash: self.hash,
            box_min: self.box_min,
            box_max: self.box_max,
        }
    }

    /// The proposal field's shape: a hash encoding, one hidden layer, in the field's box.
    pub fn proposal_config(&self) -> FieldConfig {
        FieldConfig {
            kind: FieldKind::Hashgrid,
            hidden: self.proposal_hidden,
            depth: 1,
            hash: self.proposal_hash,
            ..self.field_config()
        }
    }

    /// Whether the fine samples have their own field (always with a proposal field).
    pub fn separate_fine_field(&self) -> bool {
        self.fine_samples > 0
            && (self.proposal || self.fine_field.unwrap_or(self.field == FieldKind::Mlp))
    }

    /// The fields of a state that this config made.
    pub fn fields<'a>(&self, state: &'a TrainState) -> Fields<'a> {
        match &state.fine {
            Some(main) if self.proposal => Fields::with_proposal(&state.coarse, main),
            fine => Fields::new(&state.coarse, fine.as_ref()),
        }
    }

    /// Checks ranges.
    ///
    /// # Errors
    /// `(key, why)` of the first bad value.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let bad = |k: &str, w: &str| Err((format!("render.{k}"), w.to_owned()));
        if self.coarse_samples < 3 {
            return bad("coarse_samples", "must be at least 3");
        }
        for (key, hash) in [("hash", &self.hash), ("proposal_hash", &self.proposal_hash)] {
            if hash.levels == 0 || !(4..=24).contains(&hash.log2_table) {
                return bad(key, "needs levels >= 1 and log2_table in 4..=24");
            }
        }
        if self.proposal && self.fine_samples == 0 {
            return bad("fine_samples", "must be at least 1 with a proposal field");
        }
        if self.proposal && self.fine_field == Some(false) {
            return bad("fine_field", "cannot be false with a proposal field");
        }
        if self.proposal && self.proposal_hidden == 0 {
            return bad("proposal_hidden", "must be at least 1");
        }
        if (0..3).any(|k| self.box_max[k] <= self.box_min[k]) {
            return bad("box_max", "must exceed box_min on every axis");
        }
        if self.image_every > 0 && self.image_width < 8 {
            return bad("image_width", "must be at least 8 pixels");
        }
        Ok(())
    }

    /// The sampling of a pass over `t_range`.
    pub fn sampling(&self, t_range: (f32, f32), perturb: bool) -> Sampling {
        Sampling {
            coarse: self.coarse_samples,
            fine: self.fine_samples,
            near: t_range.0,
            far: t_range.1,
            perturb,
        }
    }
}

/// The step's renders, one per ray of [`Rays`].
#[derive(Resource, Debug, Clone, PartialEq)]
pub struct Renders(pub Vec<RayRender>);

#[expect(clippy::too_many_arguments, reason = "one system, its resources named")]
fn render_system(
    mut commands: Commands,
    cfg: Res<RenderConfig>,
    setup: Res<TrainSetup>,
    rays: Res<Rays>,
    poses: Res<PredictedPoses>,
    mut trainer: ResMut<Trainer>,
    mut log: ResMut<TrainLog>,
    seed: Res<Seed>,
    step: Res<Step>,
    last: Res<LastStep>,
) -> Result<(), PipelineError> {
    if cfg.coarse_to_fine > 0.0 {
        let progress = step.0 as f32 / ((last.0 + 1) as f32 * cfg.coarse_to_fine);
        let state = &mut trainer.0;
        for f in std::iter::once(&mut state.coarse).chain(state.fine.as_mut()) {
            if let Some(g) = &mut f.grid {
                g.set_progress(progress.min(1.0));
            }
        }
    }
    let s = cfg.sampling(setup.t_range, true);
    let salt = seed.0.wrapping_mul(0x9e37_79b9).wrapping_add(step.0);
    let out = render_for_backward(cfg.fields(&trainer.0), &rays.0.rays, s, salt);
    let space = &setup.setup.space;
    if cfg.log_every > 0 && step.0.is_multiple_of(cfg.log_every) {
        let (points, colours) = keypoint_points(&rays.0, &out, space);
        let cloud = point_cloud(&points, &colours, "reference");
        log.writer()?.write(KEYPOINTS_TOPIC, &cloud)?;
    }
    if cfg.image_every > 0 && (step.0.is_multiple_of(cfg.image_every) || step.0 == last.0) {
        let sampling = cfg.sampling(setup.t_range, false);
        for (frame, pose) in poses.frames.iter().zip(&poses.world_from_camera) {
            let full = &setup.setup.cameras[*frame];
            let w = cfg.image_width.min(full.width);
            let h = ((u64::from(full.height) * u64::from(w)) / u64::from(full.width)).max(1);
            let cam = full.resized(w, h as u32);
            let rgb = render_view(cfg.fields(&trainer.0), &cam, pose, space, sampling);
            let image = rgb8_image(&rgb, cam.width, cam.height, camera_frame(*frame));
            log.writer()?
                .write(&camera_topic("render", *frame, "rgb"), &image)?;
        }
    }
    commands.insert_resource(Renders(out));
    Ok(())
}

/// Adds the stage's system to `schedule` (the `TrainStep` schedule).
pub fn add_to(schedule: &mut Schedule) {
    schedule.add_systems(
        render_system
            .pipe(record_outcome(Stage::Render))
            .in_set(Stage::Render)
            .run_if(stage_enabled(Stage::Render)),
    );
}
