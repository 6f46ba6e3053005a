//! Stage `metrics`: every `every` steps (and at the last), the training PSNR and rays/s;
//! every camera's current pose from fresh pose-net passes (`/metrics/poses`); against
//! reference poses when the scene has them, the Sim(3) ATE and rotation error with the
//! aligned poses (`/metrics/aligned_tf`); the test views' PSNR and SSIM, rendered at their
//! pose-net poses (test pixels never enter a loss). Every `checkpoint_every` steps, and at
//! the last, a checkpoint, and a StageEnd mark on the segment naming it.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use bevy_ecs::prelude::{IntoScheduleConfigs, IntoSystem, Res, ResMut, Resource};
use bevy_ecs::schedule::Schedule;
use glam::{Affine3A, DAffine3, DVec3};
use serde::{Deserialize, Serialize};

use super::ingest::ReferencePoses;
use super::loss::StepLoss;
use super::pose_net::frame_transforms;
use super::render::RenderConfig;
use super::training::{
    CheckpointHash, LastStep, Progress, TrainClock, TrainLog, TrainSetup, Trainer,
};
use super::{PipelineError, Stage, record_outcome, stage_enabled};
use crate::app::Step;
use crate::channels::proto::{CameraErrors, Scalar};
use crate::channels::{McapLog, Tensor, checkpoint_name, prune_checkpoints, write_checkpoint};
use crate::geom::affine_f64;
use crate::geom::code_ate::ate_sanerf_code;
use crate::geom::sim3::{path_extent, pose_errors, rotation_angle_deg};
use crate::metrics::{ImageF, psnr, ssim};
use crate::train::eval::render_view;
use crate::train::register::poses_with_registration;
use crate::train::state::TrainState;

/// Config of `[metrics]`.
#[derive(Resource, Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct MetricsConfig {
    /// Evaluate every this many steps (and at the last step).
    pub every: u64,
    /// Write a checkpoint every this many steps (and at the last step).
    pub checkpoint_every: u64,
    /// Keep this many of the newest checkpoints, removing older ones as new ones are
    /// written (0 keeps every one). A fern checkpoint is about 70 MB.
    pub keep_checkpoints: usize,
    /// Render the test views for PSNR and SSIM.
    pub test_views: bool,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        Self {
            every: 100,
            checkpoint_every: 500,
            keep_checkpoints: 3,
            test_views: true,
        }
    }
}

/// The latest evaluation.
#[derive(Resource, Debug, Clone, PartialEq, Default, Serialize)]
pub struct Metrics {
    /// Step of the evaluation.
    pub step: u64,
    /// Training-batch PSNR (last pass).
    pub train_psnr: f64,
    /// Test-view PSNR (mean over test views).
    pub test_psnr: Option<f64>,
    /// Test-view SSIM (mean).
    pub test_ssim: Option<f64>,
    /// Sim(3)-aligned ATE (RMSE of camera centres) over the training cameras, to which the
    /// alignment is fitted.
    pub ate: Option<f64>,
    /// Mean rotation error after alignment, degrees.
    pub rot_err_deg: Option<f64>,
    /// Relative pose error of consecutive cameras: translation RMSE (reference units).
    pub rpe_t: Option<f64>,
    /// Relative pose error: mean rotation error, degrees.
    pub rpe_rot_deg: Option<f64>,
    /// The extent of the reference camera path (max distance between two centres).
    pub path_extent: Option<f64>,
    /// The paper code's ATE, labelled as such (`geom::code_ate`): in `load_llff`'s units where
    /// the scene gives depth bounds, else in the reference's.
    pub ate_sanerf_code: Option<f64>,
}

const CHECKPOINT_MEDIA: &str = "application/x-bincode";
/// Name of the training-state attachment of a checkpoint.
pub const STATE_TENSOR: &str = "train_state";
/// Name of the config-hash attachment of a checkpoint.
pub const HASH_TENSOR: &str = "config_hash";
/// Name of the attachment of a checkpoint that holds `TrainState::pose_grad_sum` where it is
/// not empty (`pose_net.accumulate`).
pub const GRAD_SUM_TENSOR: &str = "pose_grad_sum";

fn encode<T: serde::Serialize>(value: &T) -> Result<Vec<u8>, PipelineError> {
    bincode::serde::encode_to_vec(value, bincode::config::standard()).map_err(|e| {
        PipelineError::Train {
            why: format!("encoding the checkpoint: {e}"),
        }
    })
}

/// Writes `state` as checkpoint `ckpt/step_NNNNNN.mcap` of `run_dir`; returns its name.
///
/// # Errors
/// When encoding or writing fails.
pub fn save_checkpoint(
    run_dir: &std::path::Path,
    state: &TrainState,
    hash: &str,
) -> Result<String, PipelineError> {
    let name = checkpoint_name(state.step);
    let mut tensors = vec![
        Tensor {
            name: STATE_TENSOR.into(),
            media_type: CHECKPOINT_MEDIA.into(),
            shape: Vec::new(),
            data: encode(state)?,
        },
        Tensor {
            name: HASH_TENSOR.into(),
            media_type: "text/plain".into(),
            shape: Vec::new(),
            data: hash.as_bytes().to_vec(),
        },
    ];
    if state.pose_grad_sum.1 > 0 {
        tensors.push(Tensor {
            name: GRAD_SUM_TENSOR.into(),
            media_type: CHECKPOINT_MEDIA.into(),
            shape: Vec::new(),
            data: encode(&state.pose_grad_sum)?,
        });
    }
    let meta = BTreeMap::from([
        ("step".to_owned(), state.step.to_string()),
        ("config_hash".to_owned(), hash.to_owned()),
    ]);
    write_checkpoint(&run_dir.join(&name), &tensors, meta)?;
    Ok(name)
}

/// Reads a checkpoint written by [`save_checkpoint`]: its state and config hash.
///
/// # Errors
/// A message naming the file when it is unreadable or not a sanerf checkpoint.
pub fn load_checkpoint(path: &std::path::Path) -> Result<(TrainState, String), String> {
    let tensors = crate::channels::read_checkpoint(path).map_err(|e| e.to_string())?;
    let get = |n: &str| tensors.iter().find(|t| t.name == n);
    let state = get(STATE_TENSOR)
        .ok_or_else(|| format!("{}: no `{STATE_TENSOR}` attachment", path.display()))?;
    let hash = get(HASH_TENSOR)
        .map(|t| String::from_utf8_lossy(&t.data).into_owned())
        .unwrap_or_default();
    fn decode<T: serde::de::DeserializeOwned>(t: &Tensor) -> Result<T, String> {
        bincode::serde::decode_from_slice(&t.data, bincode::config::standard())
            .map(|(v, _)| v)
            .map_err(|e| e.to_string())
    }
    let bad = |e: String| format!("{}: not a training state: {e}", path.display());
    let mut s: TrainState = decode(state).map_err(bad)?;
    if let Some(sum) = get(GRAD_SUM_TENSOR) {
        s.pose_grad_sum = decode(sum).map_err(bad)?;
    }
    Ok((s, hash))
}

/// `poses` as foxglove.PosesInFrame in the reference camera's frame (identity where a
/// camera has none), in camera-index order.
pub fn poses_in_frame(poses: &[Option<Affine3A>]) -> foxglove::messages::PosesInFrame {
    foxglove::messages::PosesInFrame {
        timestamp: None,
        frame_id: "reference".into(),
        poses: poses
            .iter()
            .map(|p| {
                let (_, q, t) = p
                    .unwrap_or(Affine3A::IDENTITY)
                    .to_scale_rotation_translation();
                foxglove::messages::Pose {
                    position: Some(foxglove::messages::Vector3 {
                        x: f64::from(t.x),
                        y: f64::from(t.y),
                        z: f64::from(t.z),
                    }),
                    orientation: Some(foxglove::messages::Quaternion {
                        x: f64::from(q.x),
                        y: f64::from(q.y),
                        z: f64::from(q.z),
                        w: f64::from(q.w),
                    }),
                }
            })
            .collect(),
    }
}

/// What [`evaluate`] finds: the metrics, every camera's pose, and with reference poses the
/// estimated poses aligned to them with the per-camera errors.
pub type Evaluation = (
    Metrics,
    Vec<Option<Affine3A>>,
    Option<(Vec<DAffine3>, CameraErrors)>,
);

/// The evaluation of `state` (pure but for rendering): poses, pose errors and test views.
pub fn evaluate(
    state: &TrainState,
    setup: &TrainSetup,
    render_cfg: &RenderConfig,
    reference: Option<&ReferencePoses>,
    test_views: bool,
) -> Evaluation {
    let s = &setup.setup;
    let poses = poses_with_registration(
        state,
        render_cfg.fields(state),
        s,
        render_cfg.sampling(setup.t_range, false),
    );
    let mut m = Metrics {
        step: state.step,
        ..Metrics::default()
    };
    let mut aligned = None;
    if let Some(refs) = reference
        && log::log_enabled!(log::Level::Debug)
        && let Some(Some(r0)) = refs.poses.get(s.reference)
    {
        for (k, p) in poses.iter().enumerate() {
            if let (Some(p), Some(Some(rk))) = (p, refs.poses.get(k)) {
                let rel = r0.inverse() * *rk;
                let e = affine_f64(p);
                let delta = rel.matrix3.transpose() * e.matrix3;
                let angle = rotation_angle_deg(&delta);
                let (axis, a) = glam::DQuat::from_mat3(&delta).to_axis_angle();
                log::debug!(
                    "camera {k}: centre {:.3} (reference frame: {:.3}), rotation differs by {angle:.2} deg (rotation vector {:.2} deg)",
                    e.translation,
                    rel.translation,
                    axis * a.to_degrees()
                );
            }
        }
    }
    if let Some(refs) = reference {
        let estimate: Vec<Option<DAffine3>> =
            poses.iter().map(|p| p.as_ref().map(affine_f64)).collect();
        m.ate_sanerf_code = ate_sanerf_code(&refs.poses, &estimate, s.reference, refs.near);
        if let Some(pe) = pose_errors(&refs.poses, &estimate, &s.is_test) {
            let te = &pe.trajectory;
            m.ate = Some(te.ate_rmse);
            m.rot_err_deg = Some(
                te.rotation_error_deg.iter().sum::<f64>()
                    / te.rotation_error_deg.len().max(1) as f64,
            );
            if let Some(rpe) = &pe.relative {
                m.rpe_t = Some(rpe.translation_rmse);
                m.rpe_rot_deg = Some(rpe.rotation_mean_deg);
            }
            let centres: Vec<DVec3> = pe
                .cameras
                .iter()
                .filter_map(|k| refs.poses[*k].map(|p| p.translation))
                .collect();
            m.path_extent = Some(path_extent(&centres));
            let n = s.images.len();
            let mut errors = CameraErrors {
                step: state.step,
                is_test: s.is_test.clone(),
                position_error: vec![f64::NAN; n],
                rotation_error_deg: vec![f64::NAN; n],
            };
            for (i, k) in pe.cameras.iter().enumerate() {
                errors.position_error[*k] = pe.position_error[i];
                errors.rotation_error_deg[*k] = pe.rotation_error_deg[i];
            }
            aligned = Some((pe.aligned, errors));
        }
    }
    if test_views {
        let sampling = render_cfg.sampling(setup.t_range, false);
        let (mut p_sum, mut s_sum, mut n) = (0.0, 0.0, 0);
        for k in (0..s.images.len()).filter(|k| s.is_test[*k]) {
            let Some(pose) = poses[k] else {
                continue;
            };
            let cam = &s.cameras[k];
            let rgb = render_view(render_cfg.fields(state), cam, &pose, &s.space, sampling);
            let (w, h) = (s.images[k].width, s.images[k].height);
            let pred = ImageF::from_rgb(w, h, &rgb);
            let truth = ImageF::from_rgb(w, h, &s.images[k].rgb);
            p_sum += psnr(&pred.data, &truth.data);
            s_sum += ssim(&pred, &truth);
            n += 1;
        }
        if n > 0 {
            m.test_psnr = Some(p_sum / f64::from(n));
            m.test_ssim = Some(s_sum / f64::from(n));
        }
    }
    (m, poses, aligned)
}

#[expect(clippy::too_many_arguments, reason = "one system, its resources named")]
fn metrics_system(
    cfg: Res<MetricsConfig>,
    render_cfg: Res<RenderConfig>,
    setup: Res<TrainSetup>,
    trainer: Res<Trainer>,
    loss: Res<StepLoss>,
    reference: Option<Res<ReferencePoses>>,
    mcap: Res<McapLog>,
    mut log: ResMut<TrainLog>,
    mut progress: ResMut<Progress>,
    step: Res<Step>,
    last: Res<LastStep>,
    mut clock: ResMut<TrainClock>,
    ckpt_hash: Res<CheckpointHash>,
) -> Result<(), PipelineError> {
    let is_last = step.0 == last.0;
    let train_psnr = -10.0 * f64::from(loss.terms.mse.max(1e-12)).log10();
    let every = cfg.every.max(1);
    if step.0.is_multiple_of(every) || is_last {
        // Training rays per second since the last evaluation (the evaluation's own time excluded).
        let secs = clock.since.elapsed().as_secs_f64().max(1e-9);
        let rays_per_s = (step.0 + 1 - clock.step) as f64 * loss.rays as f64 / secs;
        let (mut m, poses, aligned) = evaluate(
            &trainer.0,
            &setup,
            &render_cfg,
            reference.as_deref(),
            cfg.test_views,
        );
        m.train_psnr = train_psnr;
        let w = log.writer()?;
        let scalar = |v: f64| Scalar {
            step: step.0,
            value: v,
        };
        w.write("/metrics/train_psnr", &scalar(train_psnr))?;
        w.write("/metrics/rays_per_s", &scalar(rays_per_s))?;
        for (topic, v) in [
            ("/metrics/test_psnr", m.test_psnr),
            ("/metrics/test_ssim", m.test_ssim),
            ("/metrics/ate", m.ate),
            ("/metrics/ate_sanerf_code", m.ate_sanerf_code),
            ("/metrics/rot_err_deg", m.rot_err_deg),
            ("/metrics/rpe_t", m.rpe_t),
            ("/metrics/rpe_rot_deg", m.rpe_rot_deg),
        ] {
            if let Some(v) = v {
                w.write(topic, &scalar(v))?;
            }
        }
        w.write("/metrics/poses", &poses_in_frame(&poses))?;
        if let Some((aligned, errors)) = aligned {
            let tf: Vec<(usize, Affine3A)> = aligned
                .iter()
                .enumerate()
                .map(|(k, a)| {
                    (
                        k,
                        Affine3A::from_cols_array(&a.to_cols_array().map(|v| v as f32)),
                    )
                })
                .collect();
            w.write(
                "/metrics/aligned_tf",
                &frame_transforms("reference_world", &tf),
            )?;
            w.write("/metrics/cameras", &errors)?;
        }
        let fmt =
            |v: Option<f64>, unit: &str| v.map_or(String::new(), |v| format!(" {v:.3}{unit}"));
        progress.0 = format!(
            "loss {:.4} psnr {train_psnr:.2} {rays_per_s:.0} rays/s{}{}{}",
            loss.terms.total,
            fmt(m.test_psnr, " dB test"),
            fmt(m.ate, " ATE"),
            fmt(m.rot_err_deg, " deg"),
        );
        log::info!("step {}: {}", step.0, progress.0);
        *clock = TrainClock {
            since: Instant::now(),
            step: step.0 + 1,
        };
        if is_last {
            log::info!(
                "final metrics: {}",
                serde_json::to_string(&m).unwrap_or_default()
            );
        }
    }
    let ck = cfg.checkpoint_every.max(1);
    if ((step.0 + 1).is_multiple_of(ck) || is_last)
        && let Some(dir) = mcap
            .stage_path(Stage::Loss)
            .and_then(|p| p.parent().map(PathBuf::from))
    {
        let name = save_checkpoint(&dir, &trainer.0, &ckpt_hash.0)?;
        log.writer()?.mark(&name, step.0 + 1)?;
        // Only once the stage's mark names the new checkpoint; a failure costs disk, not
        // the run.
        match prune_checkpoints(&dir.join("ckpt"), trainer.0.step, cfg.keep_checkpoints) {
            Ok(removed) => {
                for p in removed {
                    log::debug!("removed the older checkpoint {}", p.display());
                }
            }
            Err(e) => log::warn!("{e}; older checkpoints are kept"),
        }
    }
    Ok(())
}

/// Adds the stage's system to `schedule` (the `TrainStep` schedule).
pub fn add_to(schedule: &mut Schedule) {
    schedule.add_systems(
        metrics_system
            .pipe(record_outcome(Stage::Metrics))
            .in_set(Stage::Metrics)
            .run_if(stage_enabled(Stage::Metrics)),
    );
}
