//! Stage `render`: CPU volume rendering of the step's rays, coarse then fine
//! ([`crate::render::batch`]), through the field profile of DESIGN.md §3.

use bevy_ecs::prelude::{Commands, IntoScheduleConfigs, IntoSystem, Res, ResMut, Resource};
use bevy_ecs::schedule::Schedule;
use serde::{Deserialize, Serialize};

use super::ray_batch::Rays;
use super::training::{LastStep, TrainSetup, Trainer};
use super::{PipelineError, Stage, record_outcome, stage_enabled};
use crate::app::{Seed, Step};
use crate::nn::field::{FieldConfig, FieldKind};
use crate::nn::hash_grid::HashGridConfig;
use crate::render::batch::{Fields, RayRender, Sampling, render_for_backward};
use crate::train::state::TrainState;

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
    /// Coarse-to-fine (hashgrid): the finer levels open one by one over this fraction of the
    /// steps (BARF's schedule for encodings); 0 opens them all from the start.
    pub coarse_to_fine: f32,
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
            coarse_to_fine: 0.0,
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

    /// Whether the fine samples have their own field.
    pub fn separate_fine_field(&self) -> bool {
        self.fine_samples > 0 && self.fine_field.unwrap_or(self.field == FieldKind::Mlp)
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
        if self.hash.levels == 0 || !(4..=24).contains(&self.hash.log2_table) {
            return bad("hash", "needs levels >= 1 and log2_table in 4..=24");
        }
        if (0..3).any(|k| self.box_max[k] <= self.box_min[k]) {
            return bad("box_max", "must exceed box_min on every axis");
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

/// The fields of a state.
pub fn fields(state: &TrainState) -> Fields<'_> {
    Fields::new(&state.coarse, state.fine.as_ref())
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
    mut trainer: ResMut<Trainer>,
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
    let out = render_for_backward(fields(&trainer.0), &rays.0.rays, s, salt);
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
