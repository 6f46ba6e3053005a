//! Stage `loss` (paper §3.3): `alpha * L_pr + beta * L_3D`, the backward pass through the
//! renderer, the fields, the NDC warp, the pose composition and the pose net, then one Adam
//! step of every group. A non-finite loss or gradient stops the run before any parameter
//! moves (the last checkpoint stays the last good state).

use std::time::Instant;

use bevy_ecs::prelude::{Commands, IntoScheduleConfigs, IntoSystem, Res, ResMut, Resource};
use bevy_ecs::schedule::Schedule;
use serde::{Deserialize, Serialize};

use super::pose_net::{PoseSource, PredictedPoses};
use super::ray_batch::Rays;
use super::render::{RenderConfig, Renders};
use super::training::{TrainLog, TrainSetup, Trainer};
use super::{PipelineError, Stage, record_outcome, stage_enabled};
use crate::app::Step;
use crate::channels::proto::Scalar;
use crate::config::{Bound, check};
use crate::nn::adam::AdamConfig;
use crate::nn::field::FieldKind;
use crate::render::batch::render_backward;
use crate::train::loss::{LossTerms, LossWeights, sanerf_loss};
use crate::train::state::pose_net_params;
use crate::train::step::{accumulate, pose_output_grad};

/// Config of `[loss]`.
#[derive(Resource, Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LossConfig {
    /// Weight of the photometric term `L_pr` (the paper's code: 1).
    pub alpha: f32,
    /// Weight of the 3D-consistency term `L_3D` (the paper's code: 1).
    pub beta: f32,
    /// The fields' Adam learning rate; default 1e-2 (hashgrid) or 5e-4 (mlp).
    pub lr: Option<f32>,
    /// Learning-rate decay factor per `decay_steps`.
    pub decay_rate: f32,
    /// Steps per `decay_rate` factor (0: no decay).
    pub decay_steps: u64,
    /// The fields' Adam second-moment decay (0.999; instant-ngp: 0.99).
    pub beta2: f32,
    /// The fields' Adam denominator guard (1e-8; instant-ngp: 1e-15).
    pub eps: f32,
    /// Weight of the interlevel loss that trains a proposal field (`render.proposal`;
    /// nerfacto: 1).
    pub interlevel: f32,
    /// `L_3D`'s Cauchy scale in the rays' space (NDC, or the metric frame), ours: each
    /// correspondence gives `c² ln(1 + s / c²)` of its squared distances `s`, so that a wrong
    /// match's pull fades (0: the paper's squared distances).
    pub l3d_cauchy: f32,
    /// Weight of mip-NeRF 360's distortion loss on the last pass's weights, ours (nerfacto:
    /// 0.002; 0: none). It gathers each ray's weights, against floaters.
    pub distortion: f32,
    /// Cut the gradient into the poses (an ablation: poses then never move; nor does the
    /// epipolar polish move them).
    pub freeze_poses: bool,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            alpha: 1.0,
            beta: 1.0,
            lr: None,
            decay_rate: 0.1,
            decay_steps: 250_000,
            beta2: 0.999,
            eps: 1e-8,
            interlevel: 1.0,
            l3d_cauchy: 0.0,
            distortion: 0.0,
            freeze_poses: false,
        }
    }
}

impl LossConfig {
    /// The fields' Adam settings for `field`.
    pub fn adam(&self, field: FieldKind) -> AdamConfig {
        AdamConfig {
            lr: self.lr.unwrap_or(match field {
                FieldKind::Hashgrid => 1e-2,
                FieldKind::Mlp => 5e-4,
            }),
            decay_rate: self.decay_rate,
            decay_steps: self.decay_steps,
            beta2: self.beta2,
            eps: self.eps,
            ..AdamConfig::default()
        }
    }

    /// Checks ranges.
    ///
    /// # Errors
    /// `(key, why)` of the first bad value.
    pub fn validate(&self) -> Result<(), (String, String)> {
        if let Some(lr) = self.lr {
            check("loss.lr", lr, Bound::Positive)?;
        }
        check("loss.alpha", self.alpha, Bound::NonNegative)?;
        check("loss.beta", self.beta, Bound::NonNegative)?;
        check("loss.interlevel", self.interlevel, Bound::NonNegative)?;
        check("loss.l3d_cauchy", self.l3d_cauchy, Bound::NonNegative)?;
        check("loss.distortion", self.distortion, Bound::NonNegative)?;
        check("loss.beta2", self.beta2, Bound::BelowOne)?;
        check("loss.eps", self.eps, Bound::Positive)?;
        check("loss.decay_rate", self.decay_rate, Bound::Fraction)
    }
}

/// The step's loss and timing, for the metrics stage.
#[derive(Resource, Debug, Clone, Copy, PartialEq)]
pub struct StepLoss {
    /// The terms.
    pub terms: LossTerms,
    /// Rays in the batch.
    pub rays: usize,
    /// Seconds of render + loss (forward and backward).
    pub secs: f64,
}

fn finite(v: &[f32]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// The environment variable of the NaN fault injection (for tests).
pub const INJECT_NAN_AT_STEP: &str = "SANERF_INJECT_NAN_AT_STEP";

/// Whether to inject a NaN at `step`: with `SANERF_INJECT_NAN_AT_STEP=N`, the field
/// gradient of step N gets a NaN, as a broken kernel would give it, so that a test sees
/// the divergence guard act on a real NaN.
fn inject_nan(step: u64) -> bool {
    static AT: std::sync::OnceLock<Option<u64>> = std::sync::OnceLock::new();
    *AT.get_or_init(|| {
        std::env::var(INJECT_NAN_AT_STEP)
            .ok()
            .and_then(|v| v.parse().ok())
    }) == Some(step)
}

#[expect(clippy::too_many_arguments, reason = "one system, its resources named")]
fn loss_system(
    mut commands: Commands,
    cfg: Res<LossConfig>,
    setup: Res<TrainSetup>,
    poses: Res<PredictedPoses>,
    rays: Res<Rays>,
    renders: Res<Renders>,
    mut trainer: ResMut<Trainer>,
    mut log: ResMut<TrainLog>,
    step: Res<Step>,
    pose_cfg: Res<super::pose_net::PoseNetConfig>,
    render_cfg: Res<RenderConfig>,
) -> Result<(), PipelineError> {
    let started = Instant::now();
    let b = &rays.0;
    let w = LossWeights {
        alpha: cfg.alpha,
        beta: cfg.beta,
        proposal: render_cfg.proposal.then_some(cfg.interlevel),
        l3d_cauchy: (cfg.l3d_cauchy > 0.0).then_some(cfg.l3d_cauchy),
        distortion: (cfg.distortion > 0.0).then_some(cfg.distortion),
    };
    let (terms, grads) = sanerf_loss(&renders.0, &b.target, &b.keypoints, w);
    let diverged = |what: &str| PipelineError::Diverged {
        step: step.0,
        what: what.to_owned(),
    };
    if !terms.total.is_finite() {
        return Err(diverged("the loss"));
    }
    let state = &trainer.0;
    let mut g = render_backward(render_cfg.fields(state), &b.rays, &renders.0, &grads);
    if inject_nan(step.0)
        && let Some(v) = g.coarse.first_mut().and_then(|t| t.first_mut())
    {
        *v = f32::NAN;
    }
    // Back to world rays, then to each non-anchor view's relative pose.
    let mut d_out = pose_output_grad(
        &setup.setup.space,
        b,
        &g.d_origin,
        &g.d_direction,
        &poses.anchor,
        &poses.rel,
    );
    if step.0.is_multiple_of(50) {
        log::debug!(
            "step {}: {terms:?}, dL/d(pose outputs) {d_out:?}, rel {:?}",
            step.0,
            poses.rel
        );
    }
    if cfg.freeze_poses || pose_cfg.known_poses {
        d_out = [0.0; 12];
    }
    let held = pose_cfg.holds_poses_at(step.0);
    let pose_grads = match &poses.source {
        PoseSource::Net(cache) if !held => state.pose_net.backward(cache, &d_out).into_tensors(),
        // Held: the net does not move, so its backward pass is not needed.
        PoseSource::Net(_) => Vec::new(),
        PoseSource::PerFrame => {
            let [_, i, j] = poses.frames;
            let fp = state.frame_poses.as_ref();
            vec![fp.map_or_else(Vec::new, |fp| {
                fp.grad([i, j], setup.setup.reference, &d_out)
            })]
        }
    };
    if !pose_grads.iter().all(|t| finite(t)) || !finite(&d_out) {
        return Err(diverged("the pose-net gradient"));
    }
    if !g.coarse.iter().chain(&g.fine).all(|t| finite(t)) {
        return Err(diverged("the field gradient"));
    }
    let state = &mut trainer.0;
    let lr = state.coarse_adam.first().map_or(0.0, |a| a.lr());
    match (&poses.source, &mut state.frame_poses) {
        (PoseSource::PerFrame, Some(fp)) if !held => {
            fp.adam.step(&mut fp.params, &pose_grads[0]);
        }
        // Held after an epipolar polish (or, without per-frame poses, nothing to move).
        (PoseSource::PerFrame, _) => {}
        (PoseSource::Net(_), _) if !held => {
            // Blocks end where the step count does, not at the run's last step, so that a
            // run continued to more steps equals one that ran them uninterrupted.
            let closes = (step.0 + 1).is_multiple_of(pose_cfg.block_at(step.0));
            if let Some(mean) = accumulate(&mut state.pose_grad_sum, pose_grads, closes) {
                for ((p, a), gr) in pose_net_params(&mut state.pose_net)
                    .into_iter()
                    .zip(&mut state.pose_adam)
                    .zip(&mean)
                {
                    a.step(p, gr);
                }
            }
        }
        // Held after an epipolar polish and the pose net's fit to it.
        (PoseSource::Net(_), _) => {}
    }
    for ((p, a), gr) in state
        .coarse
        .params_mut()
        .into_iter()
        .zip(&mut state.coarse_adam)
        .zip(&g.coarse)
    {
        a.step(p, gr);
    }
    if let Some(fine) = &mut state.fine {
        for ((p, a), gr) in fine
            .params_mut()
            .into_iter()
            .zip(&mut state.fine_adam)
            .zip(&g.fine)
        {
            a.step(p, gr);
        }
    }
    state.step = step.0 + 1;
    let w = log.writer()?;
    for (topic, value, logged) in [
        ("/loss/total", terms.total, true),
        ("/loss/pr", terms.pr, true),
        ("/loss/l3d", terms.l3d, true),
        ("/loss/lr", lr, true),
        ("/loss/interlevel", terms.interlevel, render_cfg.proposal),
        ("/loss/distortion", terms.distortion, cfg.distortion > 0.0),
    ] {
        if !logged {
            continue;
        }
        w.write(
            topic,
            &Scalar {
                step: step.0,
                value: f64::from(value),
            },
        )?;
    }
    commands.insert_resource(StepLoss {
        terms,
        rays: b.rays.len(),
        secs: started.elapsed().as_secs_f64(),
    });
    Ok(())
}

/// Adds the stage's system to `schedule` (the `TrainStep` schedule).
pub fn add_to(schedule: &mut Schedule) {
    schedule.add_systems(
        loss_system
            .pipe(record_outcome(Stage::Loss))
            .in_set(Stage::Loss)
            .run_if(stage_enabled(Stage::Loss)),
    );
}
