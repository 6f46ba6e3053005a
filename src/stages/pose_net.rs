//! Stage `pose_net` (paper §3.2): draws the step's triplet uniformly from the training
//! triplets, runs the pose net on the anchor image stacked with the other two, and composes
//! the two relative poses onto the anchor's last pose with its gradient cut
//! (`T_i = T_anchor.detach() ∘ T_rel`, DESIGN.md §5). The last prediction per frame wins.

use bevy_ecs::prelude::{Commands, IntoScheduleConfigs, IntoSystem, Res, ResMut, Resource};
use bevy_ecs::schedule::Schedule;
use glam::{Affine3A, Quat};
use serde::{Deserialize, Serialize};

use super::metrics::poses_in_frame;
use super::training::{TrainLog, TrainSetup, Trainer};
use super::{PipelineError, Stage, record_outcome, stage_enabled};
use crate::app::Step;
use crate::channels::camera_frame;
use crate::config::{Bound, check};
use crate::geom::pose::{Pose6, compose};
use crate::nn::adam::AdamConfig;
use crate::nn::pose_net::{Init, PoseNetCache};
use crate::train::polish::{bearing_matches, polish, polish_net};
use crate::train::state::{current_poses, latest_poses, predict, rows};

/// Topic of the step's two predicted transforms.
pub const TF_TOPIC: &str = "/pose_net/tf";
/// Every camera's latest pose (foxglove.PosesInFrame, camera-index order, the identity where
/// a camera has none yet), logged with `/pose_net/tf`.
pub const TRAJECTORY_TOPIC: &str = "/pose_net/trajectory";

/// Config of `[pose_net]`.
#[derive(Resource, Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PoseNetConfig {
    /// Adam learning rate of the pose net (the paper's code: 5e-4).
    pub lr: f32,
    /// Learning-rate decay factor per `decay_steps`.
    pub decay_rate: f32,
    /// Steps per `decay_rate` factor (0: no decay).
    pub decay_steps: u64,
    /// Log `/pose_net/tf` and `/pose_net/trajectory` every this many steps.
    pub log_every: u64,
    /// Weight initialisation: `he` (default) or `xavier` (the paper's code).
    pub init: Init,
    /// Scale of the network's outputs (the paper's code: 0.01).
    pub output_scale: f32,
    /// What represents the poses: `cnn` (the paper's pose net, default) or `per_frame` (free
    /// parameters per frame, as BARF has them: an ablation of the network).
    pub kind: PoseModel,
    /// `per_frame`: the start is uniform in +-`spread` for every value (t and Euler radians).
    pub spread: f32,
    /// `per_frame`: where the poses start: `random` (within `spread`, the method's start),
    /// `sfm` (from the SIFT correspondences alone, as incremental SfM starts: an essential
    /// matrix, then PnP view by view, then resection, a bundle adjustment and `rescale_near`;
    /// ours, for
    /// views too far apart for the random start; the poses then stay there for
    /// `epipolar_hold` steps) or `reference` (the scene's reference poses in the reference
    /// camera's frame; a diagnostic: how far training moves the true poses measures the bias
    /// of the model and its loss).
    pub start: PoseStart,
    /// Diagnostic: train the field at the scene's reference poses (expressed in the reference
    /// camera's frame) instead of the pose net's, as posed NeRF does. Needs reference poses
    /// and `kind = "per_frame"`, whose poses start at the reference and stay there. With
    /// `rescale_near`, the reference is scaled as a polish would scale the world (the
    /// reference's units are its own; fern's are 15 times the scale a polish sets).
    pub known_poses: bool,
    /// Every this many steps (0: never), before the step, move every training camera to the
    /// minimum of the epipolar constraint over all training correspondences, by
    /// Levenberg-Marquardt from where training has brought it (ours, not the paper's). With
    /// `kind = "cnn"` the pose net is then fitted to the polished poses
    /// (`epipolar_fit_passes`).
    pub epipolar_every: u64,
    /// The last step at which the epipolar polish may run (0: no limit); later steps leave
    /// the poses to the photometric and 3D losses alone.
    pub epipolar_until: u64,
    /// Levenberg-Marquardt steps of each epipolar polish.
    pub epipolar_steps: usize,
    /// Steps after each epipolar polish in which the poses stay where it put them, while the
    /// field's relief catches up with them (without, the stale field pulls them back).
    pub epipolar_hold: u64,
    /// Huber threshold of the epipolar polish, pixels.
    pub epipolar_huber_px: f64,
    /// `cnn`: passes over the training triplets that fit the pose net to the polished poses
    /// after the first epipolar polish (one Adam step per triplet and pass, the rate falling
    /// from `lr` to a tenth of it over the fit: a pose-net forward and backward pass each,
    /// 40-90 ms on one core at 504x378). Later polishes: `epipolar_refit_steps`.
    pub epipolar_fit_passes: usize,
    /// `cnn`: pose-net steps (one triplet each) of the fit after every polish but the first,
    /// rounded up to whole passes over the training triplets (ours). The first fit moves the
    /// net far, from where the random start and photometric training left it (fern: output RMS
    /// 0.113 from the polished poses); later ones correct a net that sits near the polished
    /// poses, which a fresh Adam at `lr` first throws off (fern's second polish: RMS 0.014
    /// before the fit, 0.016-0.030 over its first 17 passes, 0.0044 after all 30). In steps,
    /// not passes, so that a scene of few triplets gets enough: 1200 are 10 passes of fern's
    /// 120 triplets, 4 of flower's 378 and 58 of the generated scene's 21 (whose fit at step
    /// 1000 ended at an output RMS of 0.0033 after 10 passes, 0.0003 after 57).
    pub epipolar_refit_steps: usize,
    /// `cnn`: the learning rate at which the fits after every polish but the first start,
    /// falling to a tenth over each (the first starts at `lr`). Fern's second polish, 10 passes:
    /// output RMS 0.0027 from 5e-5 or 1e-4, 0.0025 from 2.5e-5, against 0.0044 after 30 passes
    /// from 5e-4; flower's third: 0.0026 before the fit, 0.0016 after 4 passes from 5e-5 (0.0014
    /// after 10), 0.0046 after 30 from 5e-4 (tools/EXPERIMENTS.md, "The pose net's fit after
    /// later polishes").
    pub epipolar_refit_lr: f32,
    /// Where set (0: never; default 1.333, as every real-scene preset), each epipolar polish,
    /// the sfm start and known poses then scale the world about the reference camera so that
    /// the nearest 1 % of the training correspondences, triangulated at the polished poses,
    /// lie at this many times `ray_batch.near` (LLFF's loader: 1 / 0.75 = 1.33). Nothing else
    /// fixes the scale, and training lets it grow until the nearest surfaces cross the near
    /// plane, in front of which no ray samples them.
    pub rescale_near: f64,
    /// `cnn`: the pose net takes one Adam step every this many steps, with the mean of their
    /// gradients (blocks of steps counted from step 0; ours, not the paper's), from the first
    /// epipolar polish on (from step 0 without one). Every step's triplet moves the shared
    /// weights, and so the poses of every other frame; the mean over a block moves them by what
    /// the block's triplets agree on. Before the first polish the net steps every step: it has
    /// to move far there, and averaged it did not (fern: tools/EXPERIMENTS.md).
    pub accumulate: u64,
}

impl Default for PoseNetConfig {
    fn default() -> Self {
        Self {
            lr: 5e-4,
            decay_rate: 0.1,
            decay_steps: 250_000,
            log_every: 10,
            init: Init::He,
            output_scale: crate::nn::pose_net::OUTPUT_SCALE,
            kind: PoseModel::Cnn,
            spread: 0.01,
            start: PoseStart::Random,
            known_poses: false,
            epipolar_every: 0,
            epipolar_until: 0,
            epipolar_steps: 30,
            epipolar_hold: 100,
            epipolar_huber_px: 2.0,
            epipolar_fit_passes: 30,
            epipolar_refit_steps: 1200,
            epipolar_refit_lr: 5e-5,
            rescale_near: 1.333,
            accumulate: 1,
        }
    }
}

/// Where per-frame poses start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseStart {
    /// Uniform in +-`spread`, the reference camera at the identity.
    #[default]
    Random,
    /// The scene's reference poses (which it must have).
    Reference,
    /// From the SIFT correspondences alone ([`crate::train::sfm_start`]).
    Sfm,
}

/// What represents the poses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseModel {
    /// The paper's CNN on the stacked triplet.
    #[default]
    Cnn,
    /// Six free parameters per frame, from a small random start.
    PerFrame,
}

impl PoseNetConfig {
    /// Whether the epipolar polish runs before `step`.
    pub fn polishes_at(&self, step: u64) -> bool {
        self.epipolar_every > 0
            && step > 0
            && step.is_multiple_of(self.epipolar_every)
            && (self.epipolar_until == 0 || step <= self.epipolar_until)
    }

    /// `cnn`: the passes over `triplets` training triplets and the starting learning rate of
    /// the pose net's fit after the polish before `step`: `epipolar_fit_passes` from `lr` after
    /// the first polish, and `epipolar_refit_steps` in whole passes (at least one) from
    /// `epipolar_refit_lr` after every later one.
    pub fn fit_at(&self, step: u64, triplets: usize) -> (usize, f32) {
        if step <= self.epipolar_every {
            (self.epipolar_fit_passes, self.lr)
        } else {
            let passes = self.epipolar_refit_steps.div_ceil(triplets.max(1)).max(1);
            (passes, self.epipolar_refit_lr)
        }
    }

    /// Whether `step` leaves the poses where the last epipolar polish (or the `sfm` start) put
    /// them.
    pub fn holds_poses_at(&self, step: u64) -> bool {
        if self.start == PoseStart::Sfm && step < self.epipolar_hold {
            return true;
        }
        self.epipolar_every > 0
            && step % self.epipolar_every < self.epipolar_hold
            && self.polishes_at(step - step % self.epipolar_every)
    }

    /// Why these settings are not known to converge on real photographs, where they are not:
    /// poses from the random start with no epipolar polish converge on the generated scene but
    /// have not on a real one (fern at 504x378 with per-frame poses: 3.68 degrees, 5.0 % of the
    /// path; the quickstart's scene with the CNN, 126x94 and 600 steps: 5.8 degrees, 30 %).
    pub fn unproven(&self) -> Option<&'static str> {
        let random = self.start == PoseStart::Random && !self.known_poses;
        (random && self.epipolar_every == 0).then_some(
            "poses from the random start with no epipolar polish (pose_net.epipolar_every = 0) \
             have not converged on real photographs; pipelines/fern.toml (the polish) and \
             pipelines/quickstart.toml (pose_net.start = \"sfm\") have",
        )
    }

    /// The steps whose mean gradient the pose net's Adam step at `step` takes: `accumulate`,
    /// or 1 before the first epipolar polish.
    pub fn block_at(&self, step: u64) -> u64 {
        let first_polish = self.epipolar_every;
        if self.polishes_at(first_polish) && step < first_polish {
            1
        } else {
            self.accumulate
        }
    }

    /// The pose net's Adam settings.
    pub fn adam(&self) -> AdamConfig {
        AdamConfig {
            lr: self.lr,
            decay_rate: self.decay_rate,
            decay_steps: self.decay_steps,
            ..AdamConfig::default()
        }
    }

    /// Checks ranges.
    ///
    /// # Errors
    /// `(key, why)` of the first bad value.
    pub fn validate(&self) -> Result<(), (String, String)> {
        check("pose_net.lr", self.lr, Bound::Positive)?;
        check("pose_net.output_scale", self.output_scale, Bound::Positive)?;
        check("pose_net.spread", self.spread, Bound::NonNegative)?;
        check("pose_net.decay_rate", self.decay_rate, Bound::Fraction)?;
        check(
            "pose_net.epipolar_huber_px",
            self.epipolar_huber_px,
            Bound::Positive,
        )?;
        check(
            "pose_net.epipolar_refit_lr",
            self.epipolar_refit_lr,
            Bound::Positive,
        )?;
        check(
            "pose_net.rescale_near",
            self.rescale_near,
            Bound::NonNegative,
        )?;
        if self.accumulate == 0 {
            return Err((
                "pose_net.accumulate".into(),
                "must be 1 (a step each step) or more".into(),
            ));
        }
        if self.accumulate > 1 && self.kind != PoseModel::Cnn {
            return Err((
                "pose_net.accumulate".into(),
                "needs pose_net.kind = \"cnn\" (per-frame poses step every step)".into(),
            ));
        }
        if self.start != PoseStart::Random && self.kind != PoseModel::PerFrame {
            return Err((
                "pose_net.start".into(),
                "anything but \"random\" needs pose_net.kind = \"per_frame\"".into(),
            ));
        }
        if self.known_poses && self.start == PoseStart::Sfm {
            return Err((
                "pose_net.start".into(),
                "\"sfm\" cannot start known poses (pose_net.known_poses), which start at the \
                 reference"
                    .into(),
            ));
        }
        if self.known_poses && self.kind != PoseModel::PerFrame {
            return Err((
                "pose_net.known_poses".into(),
                "needs pose_net.kind = \"per_frame\" (the run's poses are then the known ones)"
                    .into(),
            ));
        }
        Ok(())
    }
}

/// The step's triplet and its poses.
#[derive(Resource, Debug, Clone)]
pub struct PredictedPoses {
    /// `[anchor, i, j]`.
    pub frames: [usize; 3],
    /// Index into the training triplets.
    pub triplet: usize,
    /// What the two relative poses are composed onto, a constant: the anchor's
    /// world_from_camera (the identity for per-frame poses, which are absolute).
    pub anchor: Affine3A,
    /// The two relative poses.
    pub rel: [Pose6; 2],
    /// world_from_camera of the three frames.
    pub world_from_camera: [Affine3A; 3],
    /// What made the two relative poses, for their backward pass.
    pub source: PoseSource,
}

/// What made a step's relative poses.
#[derive(Debug, Clone)]
pub enum PoseSource {
    /// The pose net, with its forward pass's cache.
    Net(PoseNetCache),
    /// Each frame's own parameters (`TrainState::frame_poses`).
    PerFrame,
}

fn frame_transform(
    parent: &str,
    child: String,
    pose: &Affine3A,
) -> foxglove::messages::FrameTransform {
    let (_, rot, t) = pose.to_scale_rotation_translation();
    let q: Quat = rot;
    foxglove::messages::FrameTransform {
        timestamp: None,
        parent_frame_id: parent.to_owned(),
        child_frame_id: child,
        translation: Some(foxglove::messages::Vector3 {
            x: f64::from(t.x),
            y: f64::from(t.y),
            z: f64::from(t.z),
        }),
        rotation: Some(foxglove::messages::Quaternion {
            x: f64::from(q.x),
            y: f64::from(q.y),
            z: f64::from(q.z),
            w: f64::from(q.w),
        }),
    }
}

/// Foxglove transforms of `(frame, world_from_camera)`, children of `parent`.
pub fn frame_transforms(
    parent: &str,
    poses: &[(usize, Affine3A)],
) -> foxglove::messages::FrameTransforms {
    foxglove::messages::FrameTransforms {
        transforms: poses
            .iter()
            .map(|(k, p)| frame_transform(parent, camera_frame(*k), p))
            .collect(),
    }
}

/// The RMS residual in pixels above which a polish's end is logged as a warning (2026-12-23:
/// fern's polishes ended at 0.36 px, Herz-Jesu-P8's at 0.27, flower's first at 0.34; from the
/// random start fountain-P11's first ended at 1.3 and dtu_scan24's at 2.5).
const POLISH_WARN_PX: f64 = 1.0;

/// Before the step's forward pass, at `epipolar_every`: the epipolar polish of the per-frame
/// poses ([`polish`]), or of the pose net's ([`polish_net`]), with the Adam momentum of the
/// poses cleared.
fn epipolar_polish_system(
    cfg: Res<PoseNetConfig>,
    setup: Res<TrainSetup>,
    mut trainer: ResMut<Trainer>,
    step: Res<Step>,
    loss: Res<super::loss::LossConfig>,
    rays: Res<super::ray_batch::RayBatchConfig>,
) {
    let s = &setup.setup;
    if !cfg.polishes_at(step.0) || loss.freeze_poses || cfg.known_poses {
        return;
    }
    let near_depth = (cfg.rescale_near > 0.0).then(|| cfg.rescale_near * f64::from(rays.near));
    let rescaled = |scale: Option<f64>| match (near_depth, scale) {
        (None, _) => String::new(),
        (Some(_), Some(k)) => format!("; the world scaled by {k:.3}"),
        (Some(_), None) => "; no plausible triangulation, the scale kept".into(),
    };
    let check = |rms: f64| {
        if rms > POLISH_WARN_PX {
            log::warn!(
                "step {}: the epipolar polish ended at {rms:.3} px RMS, above {POLISH_WARN_PX} \
                 px: the poses are not at a consistent geometry. The random start reaches \
                 views that lie close together (README, \"The other scenes\"); for views far \
                 apart, try pose_net.start = \"sfm\"",
                step.0
            );
        }
    };
    let matches = bearing_matches(s);
    let state = &mut trainer.0;
    let Some(fp) = &mut state.frame_poses else {
        let poses = current_poses(state, s);
        let (passes, lr) = cfg.fit_at(step.0, s.train_triplets().count());
        let settings = (cfg.epipolar_huber_px, cfg.epipolar_steps, passes);
        let Some((placed, r)) = polish_net(
            &mut state.pose_net,
            AdamConfig { lr, ..cfg.adam() },
            s,
            &poses,
            &matches,
            settings,
            near_depth,
        ) else {
            log::warn!(
                "step {}: no epipolar polish: a training camera has no pose yet",
                step.0
            );
            return;
        };
        for (k, p) in placed.iter().enumerate() {
            if let Some(p) = p {
                state.poses[k] = Some(rows(p));
            }
        }
        for a in &mut state.pose_adam {
            a.m.fill(0.0);
        }
        // Gradients taken at the poses before the polish point nowhere now.
        state.pose_grad_sum = (Vec::new(), 0);
        log::info!(
            "step {}: epipolar polish of {} matches, RMS {:.3} -> {:.3} px in {} steps; pose net \
             fitted in {} passes, output RMS {:.5} -> {:.5}{}",
            step.0,
            matches.len(),
            r.solve.rms_px_before,
            r.solve.rms_px_after,
            r.solve.steps,
            passes,
            r.fit_rms.0,
            r.fit_rms.1,
            rescaled(r.scale)
        );
        check(r.solve.rms_px_after);
        return;
    };
    let settings = (cfg.epipolar_huber_px, cfg.epipolar_steps);
    let r = polish(fp, s, &matches, settings, near_depth);
    // The momentum pointed where training was taking the poses before they moved.
    fp.adam.m.fill(0.0);
    log::info!(
        "step {}: epipolar polish of {} matches, RMS {:.3} -> {:.3} px in {} steps{}",
        step.0,
        matches.len(),
        r.solve.rms_px_before,
        r.solve.rms_px_after,
        r.solve.steps,
        rescaled(r.scale)
    );
    check(r.solve.rms_px_after);
}

fn pose_net_system(
    mut commands: Commands,
    cfg: Res<PoseNetConfig>,
    setup: Res<TrainSetup>,
    mut trainer: ResMut<Trainer>,
    mut log: ResMut<TrainLog>,
    step: Res<Step>,
) -> Result<(), PipelineError> {
    let s = &setup.setup;
    let state = &mut trainer.0;
    let triplet = state.rng.below(s.train.len());
    let frames = s.train_triplet(triplet).frames;
    let (anchor, rel, source, anchor_pose) = match &state.frame_poses {
        Some(fp) => {
            let own = fp.pose(frames[0]).affine();
            let rel = [fp.pose(frames[1]), fp.pose(frames[2])];
            (Affine3A::IDENTITY, rel, PoseSource::PerFrame, own)
        }
        None => {
            let anchor = state.anchor_pose(frames[0], s.reference);
            let (rel, cache) = predict(&state.pose_net, &s.images, frames);
            (anchor, rel, PoseSource::Net(cache), anchor)
        }
    };
    // Known poses are per-frame poses that start at the reference and never move.
    let world_from_camera = [
        anchor_pose,
        compose(&anchor, rel[0]),
        compose(&anchor, rel[1]),
    ];
    for k in 1..3 {
        state.poses[frames[k]] = Some(rows(&world_from_camera[k]));
    }
    if cfg.log_every > 0 && step.0.is_multiple_of(cfg.log_every) {
        let tf = frame_transforms(
            "reference",
            &[
                (frames[1], world_from_camera[1]),
                (frames[2], world_from_camera[2]),
            ],
        );
        let w = log.writer()?;
        w.write(TF_TOPIC, &tf)?;
        let trajectory = poses_in_frame(&latest_poses(state, s));
        w.write(TRAJECTORY_TOPIC, &trajectory)?;
    }
    commands.insert_resource(PredictedPoses {
        frames,
        triplet,
        anchor,
        rel,
        world_from_camera,
        source,
    });
    Ok(())
}

/// Adds the stage's systems to `schedule` (the `TrainStep` schedule): the epipolar polish,
/// then the forward pass.
pub fn add_to(schedule: &mut Schedule) {
    schedule.add_systems(
        (
            epipolar_polish_system,
            pose_net_system.pipe(record_outcome(Stage::PoseNet)),
        )
            .chain()
            .in_set(Stage::PoseNet)
            .run_if(stage_enabled(Stage::PoseNet)),
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The sfm start needs per-frame poses, does not mix with known poses, and holds the
    /// poses for `epipolar_hold` steps from step 0.
    #[test]
    fn the_sfm_start_is_validated_and_held() {
        let sfm = PoseNetConfig {
            kind: PoseModel::PerFrame,
            start: PoseStart::Sfm,
            epipolar_hold: 10,
            ..PoseNetConfig::default()
        };
        assert_eq!(sfm.validate(), Ok(()));
        let held: Vec<u64> = (0..50).filter(|&s| sfm.holds_poses_at(s)).collect();
        assert_eq!(held, (0..10).collect::<Vec<u64>>());
        for bad in [
            PoseNetConfig {
                kind: PoseModel::Cnn,
                ..sfm.clone()
            },
            PoseNetConfig {
                known_poses: true,
                ..sfm.clone()
            },
        ] {
            let err = bad.validate().unwrap_err();
            assert_eq!(err.0, "pose_net.start", "{err:?}");
        }
    }

    /// Only the random start with no polish is flagged: not the polish, the sfm start or
    /// known poses.
    #[test]
    fn the_random_start_without_the_polish_is_flagged_as_unproven() {
        let defaults = PoseNetConfig::default();
        assert!(
            defaults
                .unproven()
                .is_some_and(|w| w.contains("epipolar_every"))
        );
        let per_frame = PoseNetConfig {
            kind: PoseModel::PerFrame,
            ..PoseNetConfig::default()
        };
        assert!(per_frame.unproven().is_some());
        for fine in [
            PoseNetConfig {
                epipolar_every: 500,
                ..PoseNetConfig::default()
            },
            PoseNetConfig {
                start: PoseStart::Sfm,
                ..per_frame.clone()
            },
            PoseNetConfig {
                known_poses: true,
                ..per_frame.clone()
            },
        ] {
            assert_eq!(fine.unproven(), None, "{fine:?}");
        }
    }

    /// Blocks of gradients need at least one step each, and the pose net to average over.
    #[test]
    fn accumulate_is_validated() {
        let block = |accumulate, kind| PoseNetConfig {
            accumulate,
            kind,
            ..PoseNetConfig::default()
        };
        assert_eq!(block(32, PoseModel::Cnn).validate(), Ok(()));
        for bad in [block(0, PoseModel::Cnn), block(2, PoseModel::PerFrame)] {
            let err = bad.validate().unwrap_err();
            assert_eq!(err.0, "pose_net.accumulate", "{err:?}");
        }
        assert_eq!(block(1, PoseModel::PerFrame).validate(), Ok(()));
        // Averaging starts at the first polish, or at step 0 where none comes.
        let polished = PoseNetConfig {
            epipolar_every: 100,
            ..block(8, PoseModel::Cnn)
        };
        let blocks: Vec<u64> = [0, 99, 100, 250].map(|s| polished.block_at(s)).to_vec();
        assert_eq!(blocks, [1, 1, 8, 8]);
        assert_eq!(block(8, PoseModel::Cnn).block_at(0), 8);
    }

    #[test]
    fn the_polish_schedule_stops_at_epipolar_until_and_holds_only_after_a_polish() {
        let cfg = PoseNetConfig {
            epipolar_every: 100,
            epipolar_hold: 10,
            epipolar_until: 200,
            ..PoseNetConfig::default()
        };
        let polished: Vec<u64> = (0..500).filter(|&s| cfg.polishes_at(s)).collect();
        assert_eq!(polished, [100, 200]);
        let held: Vec<u64> = (0..500).filter(|&s| cfg.holds_poses_at(s)).collect();
        let want: Vec<u64> = (100..110).chain(200..210).collect();
        assert_eq!(held, want);
        let open = PoseNetConfig {
            epipolar_until: 0,
            ..cfg
        };
        assert_eq!((0..500).filter(|&s| open.polishes_at(s)).count(), 4);
        assert!(open.holds_poses_at(405) && !open.holds_poses_at(410));
    }
}
