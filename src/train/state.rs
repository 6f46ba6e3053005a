//! What training optimises and what a checkpoint holds ([`TrainState`]), what it reads
//! ([`Setup`], rebuilt from the preprocessing stages), and the pose net's use: the network
//! input of a triplet, its two relative poses composed onto the anchor's (gradient cut), and
//! every camera's current pose.

use glam::{Affine3A, DAffine3};
use serde::{Deserialize, Serialize};

use super::rays::{ImageF32, Space};
use crate::geom::Pinhole;
use crate::geom::pose::{Pose6, compose, mean_pose};
use crate::nn::adam::{Adam, AdamConfig};
use crate::nn::field::Field;
use crate::nn::pose_net::{Init, OUTPUTS, PoseNet, PoseNetCache};
use crate::rng::SplitMix64;

/// A triplet usable for training or for a pose: three frames and the pixel positions of
/// their correspondences.
#[derive(Debug, Clone, PartialEq)]
pub struct TripletView {
    /// `[anchor, i, j]`.
    pub frames: [usize; 3],
    /// Per correspondence, its pixel in each frame.
    pub correspondences: Vec<[[f32; 2]; 3]>,
}

/// What training reads, derived from the preprocessing stages.
#[derive(Debug, Clone, PartialEq)]
pub struct Setup {
    /// Images in [0, 1].
    pub images: Vec<ImageF32>,
    /// Intrinsics per image.
    pub cameras: Vec<Pinhole>,
    /// The reference frame (its camera frame is the world frame).
    pub reference: usize,
    /// Test views: never in a loss.
    pub is_test: Vec<bool>,
    /// Every triplet whose anchor is reached, test views' included, fewest anchor hops first:
    /// what the two fields below index, and what a view that training leaves without a pose
    /// is registered from ([`super::register`]).
    pub triplets: Vec<TripletView>,
    /// The training triplets ([`Setup::train_triplet`]), as indices into `triplets`: those
    /// of three training views whose anchor is one hop nearer the reference than the others.
    pub train: Vec<usize>,
    /// Per frame: the triplet (an index into `triplets`; anchor with the fewest hops) whose
    /// forward pass gives its pose, in an order where every anchor comes before the frames it
    /// poses ([`Setup::pose_order`]).
    pub pose_order: Vec<(usize, usize)>,
    /// How rays are warped.
    pub space: Space,
}

impl Setup {
    /// Training triplet `k` (of `train.len()`).
    pub fn train_triplet(&self, k: usize) -> &TripletView {
        &self.triplets[self.train[k]]
    }

    /// The training triplets, in order.
    pub fn train_triplets(&self) -> impl ExactSizeIterator<Item = &TripletView> {
        self.train.iter().map(|&k| &self.triplets[k])
    }

    /// The posed frames in pose order, each with the triplet whose forward pass poses it.
    pub fn pose_order(&self) -> impl Iterator<Item = (usize, &TripletView)> {
        self.pose_order.iter().map(|&(f, k)| (f, &self.triplets[k]))
    }
}

/// The optimised parameters with their optimiser states, the RNG and the step: everything a
/// checkpoint holds, so that a resumed run equals an uninterrupted one.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct TrainState {
    /// Steps taken.
    pub step: u64,
    /// The RNG of triplet and pixel draws.
    pub rng: SplitMix64,
    /// The pose net.
    pub pose_net: PoseNet,
    /// The coarse field (also the fine one when `fine` is `None`).
    pub coarse: Field,
    /// A separate fine field (the paper's MLP profile).
    pub fine: Option<Field>,
    /// Adam per pose-net tensor.
    pub pose_adam: Vec<Adam>,
    /// Adam per coarse-field tensor.
    pub coarse_adam: Vec<Adam>,
    /// Adam per fine-field tensor.
    pub fine_adam: Vec<Adam>,
    /// Per frame, its last predicted world_from_camera (3x4, row-major), which anchors use.
    pub poses: Vec<Option<[f32; 12]>>,
    /// With `pose_net.kind = "per_frame"`: each frame's own pose parameters, used instead of
    /// the pose net.
    #[serde(default)]
    pub frame_poses: Option<FramePoses>,
    /// With `pose_net.accumulate` > 1: the pose net's gradients summed over the steps of the
    /// current block so far, and how many steps they hold (empty between blocks). Checkpoints
    /// keep it as an attachment of its own, so that they read as before where it is empty.
    #[serde(skip)]
    pub pose_grad_sum: (Vec<Vec<f32>>, u32),
}

/// Free pose parameters per frame (t, Euler) in the reference camera's frame, as BARF
/// optimises them, with their Adam state.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct FramePoses {
    /// Six values per frame.
    pub params: Vec<f32>,
    /// Adam over all of them.
    pub adam: Adam,
}

impl FramePoses {
    /// Small seeded random poses (uniform in +-`spread` for every value), the reference's zero.
    pub fn new(frames: usize, reference: usize, spread: f32, seed: u64, adam: AdamConfig) -> Self {
        let mut rng = SplitMix64::new(seed ^ 0xfa3e);
        let mut params: Vec<f32> = (0..6 * frames)
            .map(|_| (2.0 * rng.unit() - 1.0) * spread)
            .collect();
        params[6 * reference..6 * reference + 6].fill(0.0);
        Self {
            adam: Adam::new(adam, params.len()),
            params,
        }
    }

    /// Moves every frame to its pose in `poses` (`world_from_camera`), expressed in the frame of
    /// `reference` (the run's world frame). `Err(k)`, with nothing changed, when frame `k` has
    /// no pose.
    pub fn start_at(&mut self, poses: &[Option<DAffine3>], reference: usize) -> Result<(), usize> {
        let pose = |k: usize| poses.get(k).copied().flatten().ok_or(k);
        let r0 = pose(reference)?;
        let mut params = Vec::with_capacity(self.params.len());
        for k in 0..self.params.len() / 6 {
            let rel = (r0.inverse() * pose(k)?).as_affine3a();
            params.extend(Pose6::from_affine(&rel).to_array());
        }
        self.params = params;
        Ok(())
    }

    /// Frame `k`'s pose.
    pub fn pose(&self, k: usize) -> Pose6 {
        Pose6::from_slice(&self.params[6 * k..6 * k + 6])
    }

    /// The parameters' gradient from `d_out`: `dL/d(t, Euler)` of `frames[0]`, then of
    /// `frames[1]`. The reference's pose stays fixed.
    pub fn grad(&self, frames: [usize; 2], reference: usize, d_out: &[f32; 12]) -> Vec<f32> {
        let mut g = vec![0.0; self.params.len()];
        for (v, k) in frames.into_iter().enumerate() {
            if k != reference {
                for (a, b) in g[6 * k..6 * k + 6].iter_mut().zip(&d_out[6 * v..6 * v + 6]) {
                    *a += b;
                }
            }
        }
        g
    }
}

/// A pose-net tensor list: each layer's weight then bias.
pub fn pose_net_params(net: &mut PoseNet) -> Vec<&mut [f32]> {
    net.layers
        .iter_mut()
        .flat_map(|l| [l.weight.as_mut_slice(), l.bias.as_mut_slice()])
        .collect()
}

pub(super) fn adams(config: AdamConfig, params: Vec<&mut [f32]>) -> Vec<Adam> {
    params.iter().map(|p| Adam::new(config, p.len())).collect()
}

/// 3x4 row-major of an affine map.
pub fn rows(a: &Affine3A) -> [f32; 12] {
    let m = a.matrix3;
    let t = a.translation;
    [
        m.x_axis.x, m.y_axis.x, m.z_axis.x, t.x, m.x_axis.y, m.y_axis.y, m.z_axis.y, t.y,
        m.x_axis.z, m.y_axis.z, m.z_axis.z, t.z,
    ]
}

/// The affine map of 3x4 row-major values.
pub fn affine(r: &[f32; 12]) -> Affine3A {
    Affine3A::from_cols_array(&[
        r[0], r[4], r[8], r[1], r[5], r[9], r[2], r[6], r[10], r[3], r[7], r[11],
    ])
}

impl TrainState {
    /// A fresh state: networks from `seed`, Adam for each group.
    pub fn new(
        frames: usize,
        seed: u64,
        fields: (Field, Option<Field>),
        pose_net: (Init, AdamConfig),
        field_adam: AdamConfig,
    ) -> Self {
        let (mut coarse, mut fine) = fields;
        let (init, pose_adam) = pose_net;
        let mut pose_net = PoseNet::with_init(seed ^ 0x9a5e, init);
        let pa = adams(pose_adam, pose_net_params(&mut pose_net));
        let ca = adams(field_adam, coarse.params_mut());
        let fa = fine
            .as_mut()
            .map_or_else(Vec::new, |f| adams(field_adam, f.params_mut()));
        Self {
            step: 0,
            rng: SplitMix64::new(seed),
            pose_net,
            coarse,
            fine,
            pose_adam: pa,
            coarse_adam: ca,
            fine_adam: fa,
            poses: vec![None; frames],
            frame_poses: None,
            pose_grad_sum: (Vec::new(), 0),
        }
    }

    /// The world_from_camera an anchor lends (identity for the reference or before any
    /// prediction).
    pub fn anchor_pose(&self, frame: usize, reference: usize) -> Affine3A {
        if frame == reference {
            return Affine3A::IDENTITY;
        }
        self.poses
            .get(frame)
            .copied()
            .flatten()
            .map_or(Affine3A::IDENTITY, |r| affine(&r))
    }
}

/// The pose net's input for a triplet: the three images' channels stacked, in [-1, 1],
/// channel-major (`9 x h x w`).
pub fn net_input(images: &[ImageF32], frames: [usize; 3]) -> Vec<f32> {
    let (w, h) = (images[frames[0]].width, images[frames[0]].height);
    let mut x = Vec::with_capacity(9 * w * h);
    for f in frames {
        for c in 0..3 {
            x.extend(images[f].rgb.iter().map(|p| 2.0 * p[c] - 1.0));
        }
    }
    x
}

/// A pose-net pass on a triplet: the two relative poses and the cache for the backward pass.
pub fn predict(
    net: &PoseNet,
    images: &[ImageF32],
    frames: [usize; 3],
) -> ([Pose6; 2], PoseNetCache) {
    let (w, h) = (images[frames[0]].width, images[frames[0]].height);
    let (out, cache) = net.forward(net_input(images, frames), h, w);
    let o: [f32; OUTPUTS] = out;
    (
        [Pose6::from_slice(&o[0..6]), Pose6::from_slice(&o[6..12])],
        cache,
    )
}

/// Every camera's latest pose without a forward pass of the pose net: per-frame poses as
/// they are, the pose net's as it last predicted them (`TrainState::poses`); `None` for a
/// camera that has none yet, and for test views.
pub fn latest_poses(state: &TrainState, setup: &Setup) -> Vec<Option<Affine3A>> {
    if state.frame_poses.is_some() {
        return current_poses(state, setup);
    }
    let mut poses: Vec<Option<Affine3A>> = state
        .poses
        .iter()
        .enumerate()
        .map(|(k, p)| p.as_ref().filter(|_| !setup.is_test[k]).map(affine))
        .collect();
    poses.resize(setup.images.len(), None);
    poses[setup.reference] = Some(Affine3A::IDENTITY);
    poses
}

/// Every camera's current world_from_camera from fresh pose-net passes along
/// [`Setup::pose_order`], or from the per-frame parameters (the reference is the identity; an
/// uncovered frame, and with per-frame poses a test view, is `None`).
pub fn current_poses(state: &TrainState, setup: &Setup) -> Vec<Option<Affine3A>> {
    let mut poses = vec![None; setup.images.len()];
    poses[setup.reference] = Some(Affine3A::IDENTITY);
    if let Some(fp) = &state.frame_poses {
        // Per-frame poses of test views never move from their start: no pose.
        for (frame, _) in setup.pose_order() {
            if !setup.is_test[frame] {
                poses[frame] = Some(fp.pose(frame).affine());
            }
        }
        return poses;
    }
    for (frame, t) in setup.pose_order() {
        let Some(anchor) = poses[t.frames[0]] else {
            continue;
        };
        let (rel, _) = predict(&state.pose_net, &setup.images, t.frames);
        let k = usize::from(t.frames[2] == frame);
        poses[frame] = Some(compose(&anchor, rel[k]));
    }
    poses
}

/// Each of `frames`' poses as the mean ([`mean_pose`]) of the pose net's predictions from
/// every triplet of `setup.triplets` that holds it after its anchor and whose anchor has a
/// pose in `poses`: each stacks it with another partner, and so is a prediction of its own,
/// where [`current_poses`] takes the one triplet of [`Setup::pose_order`]. Indexed by frame,
/// with how many predictions each mean averaged; `None` for a frame not in `frames`, or where
/// no triplet qualifies. One forward pass per triplet, however many of `frames` it holds.
pub fn mean_predictions(
    state: &TrainState,
    setup: &Setup,
    frames: &[usize],
    poses: &[Option<Affine3A>],
) -> Vec<Option<(Affine3A, usize)>> {
    let mut wanted = vec![false; setup.images.len()];
    for &f in frames {
        wanted[f] = true;
    }
    let mut predictions = vec![Vec::new(); setup.images.len()];
    for t in &setup.triplets {
        if !t.frames[1..].iter().any(|&f| wanted[f]) {
            continue;
        }
        let Some(anchor) = poses[t.frames[0]] else {
            continue;
        };
        let (rel, _) = predict(&state.pose_net, &setup.images, t.frames);
        for (k, &f) in t.frames[1..].iter().enumerate() {
            if wanted[f] {
                predictions[f].push(compose(&anchor, rel[k]));
            }
        }
    }
    predictions
        .iter()
        .map(|p| mean_pose(p).map(|m| (m, p.len())))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    /// Per-frame poses: a random start that leaves the reference at the identity, and each
    /// view's gradient reaching its own six parameters only.
    #[test]
    fn frame_poses_start_random_and_route_gradients_to_their_frames() {
        let fp = FramePoses::new(4, 2, 0.01, 7, AdamConfig::default());
        assert_eq!(fp.pose(2).to_array(), [0.0; 6]);
        for k in [0, 1, 3] {
            let p = fp.pose(k).to_array();
            assert!(p.iter().all(|v| v.abs() <= 0.01) && p.iter().any(|v| *v != 0.0));
        }
        let d: [f32; 12] = std::array::from_fn(|i| i as f32 + 1.0);
        let g = fp.grad([3, 0], 2, &d);
        assert_eq!(&g[18..24], &d[0..6]);
        assert_eq!(&g[0..6], &d[6..12]);
        assert!(g[6..18].iter().all(|v| *v == 0.0));
        // The reference's pose never moves.
        let g = fp.grad([2, 1], 2, &d);
        assert!(g[12..18].iter().all(|v| *v == 0.0));
        assert_eq!(&g[6..12], &d[6..12]);
    }

    /// Starting at given poses expresses them in the reference's frame, and a frame without
    /// one is named, with nothing changed.
    #[test]
    fn frame_poses_start_at_poses_relative_to_the_reference() {
        let pose = |x: f64, turn: f64| {
            Some(DAffine3::from_rotation_translation(
                glam::DQuat::from_rotation_y(turn),
                glam::DVec3::new(x, 0.5, 2.0),
            ))
        };
        let poses = [pose(1.0, 0.1), pose(0.0, 0.0), pose(-1.0, -0.2)];
        let mut fp = FramePoses::new(3, 1, 0.01, 7, AdamConfig::default());
        assert_eq!(fp.start_at(&poses, 1), Ok(()));
        assert!(fp.pose(1).to_array().iter().all(|v| v.abs() < 1e-6));
        let p = fp.pose(2);
        assert!((p.t - Vec3::new(-1.0, 0.0, 0.0)).length() < 1e-6, "{p:?}");
        assert!(
            (p.euler - Vec3::new(0.0, -0.2, 0.0)).length() < 1e-6,
            "{p:?}"
        );
        let before = fp.params.clone();
        assert_eq!(fp.start_at(&[poses[0], poses[1], None], 1), Err(2));
        assert_eq!(fp.params, before);
    }

    /// The pose net with Adam fits one triplet's target poses: the optimiser wiring
    /// (tensor order, gradients, steps) works, and how fast the outputs can move.
    #[test]
    fn the_pose_net_fits_a_target_with_adam() {
        let images: Vec<ImageF32> = (0..3)
            .map(|k| ImageF32 {
                width: 32,
                height: 24,
                rgb: (0..32 * 24)
                    .map(|i| {
                        Vec3::new(
                            ((i * (k + 3)) % 17) as f32 / 17.0,
                            ((i / 32) % 5) as f32 / 5.0,
                            0.5,
                        )
                    })
                    .collect(),
            })
            .collect();
        let mut net = PoseNet::with_init(1, Init::He);
        let cfg = AdamConfig {
            lr: 1e-3,
            decay_steps: 0,
            ..AdamConfig::default()
        };
        let mut adam = adams(cfg, pose_net_params(&mut net));
        let target = [
            0.3f32, -0.1, 0.05, 0.05, -0.03, 0.02, -0.2, 0.1, 0.0, 0.0, 0.04, -0.05,
        ];
        let mut err = f32::MAX;
        for _ in 0..300 {
            let (rel, cache) = predict(&net, &images, [0, 1, 2]);
            let out: Vec<f32> = rel.iter().flat_map(|p| p.to_array()).collect();
            let mut d = [0.0f32; 12];
            err = 0.0;
            for k in 0..12 {
                d[k] = 2.0 * (out[k] - target[k]);
                err += (out[k] - target[k]).powi(2);
            }
            let g = net.backward(&cache, &d);
            let grads = g.into_tensors();
            for ((p, a), gr) in pose_net_params(&mut net)
                .into_iter()
                .zip(&mut adam)
                .zip(&grads)
            {
                a.step(p, gr);
            }
        }
        assert!(err < 1e-3, "squared error after 300 steps: {err}");
    }
}
