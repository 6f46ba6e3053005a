//! The epipolar polish of per-frame poses: every training camera's pose moved to the minimum of
//! the epipolar constraint over all training triplets' correspondences
//! ([`crate::geom::epipolar_solve`]), from where joint training has brought it.
//!
//! Joint training by Adam walks slowly along the small-motion valley in which a rotation and
//! a stretch of the field's relief trade for part of the baseline; a Levenberg-Marquardt solve
//! of a loss that has no depth in it crosses that valley in a few steps. From the random start
//! itself it does not: with tiny baselines the solve stalls in other minima (the test in
//! `geom::epipolar_solve`), so the polish comes after training has set the baselines.

use std::collections::HashMap;
use std::collections::hash_map::Entry;

use glam::{Affine3A, DAffine3, DVec3};

use super::state::{FramePoses, Setup, TripletView, adams, pose_net_params, predict};
use crate::geom::affine_f64;
use crate::geom::epipolar_solve::{BearingMatch, SolveReport, solve};
use crate::geom::pose::Pose6;
use crate::geom::rays::camera_direction;
use crate::geom::triangulate::depth_quantile;
use crate::nn::adam::AdamConfig;
use crate::nn::pose_net::{OUTPUTS, PoseNet};

/// The fewest matches a registered view is polished from.
const MIN_VIEW_MATCHES: usize = 8;

/// What the learning rate of the fit of the pose net to the polished poses ([`fit_net`]) falls
/// to over the fit, as a fraction of the pose net's. One Adam step per triplet at a constant
/// rate moves the net from triplet to triplet more than towards all of them: on fern (the
/// first polish of a CNN run, 10 passes over 120 triplets at 5e-4) the output RMS after the fit
/// was 0.0374, from 0.0482 before it; falling to 1/10 it was 0.0068, to 1/100 0.0081.
const FIT_LR_DECAY: f32 = 0.1;

/// The quantile of the training correspondences' triangulated depths that [`rescale_to_near`]
/// places: LLFF's loader takes the 0.1 % of COLMAP's cleaned points; SIFT matches have more
/// outliers.
const NEAR_QUANTILE: f64 = 0.01;

/// The least angle between a match's rays for its point to count in [`rescale_to_near`].
const MIN_PARALLAX_DEG: f64 = 1.0;

/// The largest factor (or its inverse) by which [`rescale_to_near`] scales the world. From the
/// per-frame start the first polish scaled fern's and Herz-Jesu-P8's worlds by 1-3, and the
/// reference poses of Herz-Jesu-P8 (metres) by 0.12; on fountain-P11, whose views span 108
/// degrees, training from the random start stalled 80-100 degrees off and the polish's
/// triangulations put the nearest points at 3e-7 of the near plane: a factor of 3.8e6, after
/// which the loss was 4.6e9.
const MAX_RESCALE: f64 = 1e3;

/// The camera-frame bearing of pixel `px` of frame `frame`.
fn pixel_bearing(setup: &Setup, frame: usize, px: [f32; 2]) -> DVec3 {
    camera_direction(&setup.cameras[frame], px[0], px[1]).as_dvec3()
}

/// The camera-frame bearing of correspondence `c` in triplet `t`'s frame `k`.
fn bearing(setup: &Setup, t: &TripletView, c: &[[f32; 2]; 3], k: usize) -> DVec3 {
    pixel_bearing(setup, t.frames[k], c[k])
}

/// Moves `pose`, the registered world_from_camera of view `frame`, to the epipolar minimum of
/// its correspondences `matches` with posed training views ([`view_matches`]), which stay
/// fixed, each weighted by the number of triplets that hold it. `None`, with `pose`
/// unchanged, when there are fewer than [`MIN_VIEW_MATCHES`] matches or the polish does not
/// lower the residual.
pub fn polish_view(
    setup: &Setup,
    frame: usize,
    matches: &[ViewMatch],
    poses: &[Option<Affine3A>],
    pose: &mut Affine3A,
) -> Option<SolveReport> {
    if matches.len() < MIN_VIEW_MATCHES {
        return None;
    }
    let matches: Vec<BearingMatch> = matches
        .iter()
        .map(|m| BearingMatch {
            cameras: [frame, m.source],
            bearings: [
                pixel_bearing(setup, frame, m.pixels[0]),
                pixel_bearing(setup, m.source, m.pixels[1]),
            ],
            weight: f64::from(m.triplets),
        })
        .collect();
    let mut world: Vec<DAffine3> = poses
        .iter()
        .map(|p| p.map_or(DAffine3::IDENTITY, |p| affine_f64(&p)))
        .collect();
    world[frame] = affine_f64(pose);
    let free: Vec<bool> = (0..world.len()).map(|j| j == frame).collect();
    let focal = setup.cameras[frame].fx;
    let report = solve(&mut world, &free, &matches, focal, 2.0, 30);
    (report.rms_px_after < report.rms_px_before).then(|| {
        *pose = world[frame].as_affine3a();
        report
    })
}

/// A correspondence of a view with a posed training view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewMatch {
    /// The training view (frame index).
    pub source: usize,
    /// The pixels: in the view, then in the training view.
    pub pixels: [[f32; 2]; 2],
    /// How many of the triplets hold it.
    pub triplets: u32,
}

/// What registering a view may lean on, from the triplets `views` that hold it (each with the
/// view's place in it): its correspondences with each of the triplets' other frames that is a
/// training view with a pose in `poses` (a registered test view's pose is itself an estimate),
/// each pair of pixels once, in the order in which the triplets first give it, with the number
/// of triplets that give it.
///
/// A pair of views shares its matches with every triplet that holds both, so the triplets
/// repeat each pair: on flower (504x378) a test view lies in 1584 triplets, whose 250 000
/// pairs are about 48 copies each of some 5000. The copies are the same 2D-3D match, so PnP
/// takes each once (a fifth of a second where the copies took 11-14 s); the count says in how
/// many triplets the match held, and the polish weighs each match by it: on fern's 28000-step
/// run (2026-12-22) the test views' position error was 0.040 with the weights and 0.094
/// without them (24.97 and 24.41 dB).
pub fn view_matches(
    setup: &Setup,
    views: &[(&TripletView, usize)],
    poses: &[Option<Affine3A>],
) -> Vec<ViewMatch> {
    let mut at: HashMap<(usize, [u32; 2], [u32; 2]), usize> = HashMap::new();
    let mut out: Vec<ViewMatch> = Vec::new();
    for &(t, k) in views {
        for s in 0..3 {
            let source = t.frames[s];
            if s == k || setup.is_test[source] || poses[source].is_none() {
                continue;
            }
            for c in &t.correspondences {
                let key = (source, c[k].map(f32::to_bits), c[s].map(f32::to_bits));
                match at.entry(key) {
                    Entry::Occupied(e) => out[*e.get()].triplets += 1,
                    Entry::Vacant(e) => {
                        e.insert(out.len());
                        out.push(ViewMatch {
                            source,
                            pixels: [c[k], c[s]],
                            triplets: 1,
                        });
                    }
                }
            }
        }
    }
    out
}

/// Every pair of every training triplet's correspondences, as camera-frame bearings.
pub fn bearing_matches(setup: &Setup) -> Vec<BearingMatch> {
    let mut out = Vec::new();
    for t in setup.train_triplets() {
        for c in &t.correspondences {
            for (a, b) in [(0, 1), (1, 2), (0, 2)] {
                out.push(BearingMatch::new(
                    [t.frames[a], t.frames[b]],
                    [bearing(setup, t, c, a), bearing(setup, t, c, b)],
                ));
            }
        }
    }
    out
}

/// The epipolar solve of the frames of `world` for which `free(k)` holds, the reference always
/// fixed, at the reference camera's focal length (pixels, for the Huber threshold).
fn solve_frames(
    world: &mut [DAffine3],
    setup: &Setup,
    free: impl Fn(usize) -> bool,
    matches: &[BearingMatch],
    (huber_px, steps): (f64, usize),
) -> SolveReport {
    let focal = setup.cameras[setup.reference].fx;
    let mask: Vec<bool> = (0..world.len())
        .map(|k| k != setup.reference && free(k))
        .collect();
    solve(world, &mask, matches, focal, huber_px, steps)
}

/// Scales the world about the world camera's centre (every camera centre times `k`) so that
/// the [`NEAR_QUANTILE`] of the depths of `matches`, triangulated, lies at `near_depth`; the
/// factor `k`, or `None` (nothing changed) where no match triangulates.
///
/// The epipolar residual does not see the scale, and neither does the photometric loss while
/// every surface lies behind the NDC near plane; the field's resolution is finer where the
/// surfaces spread over more of NDC's depth, and so training lets the baselines grow until the
/// nearest surfaces reach the near plane, where the rays no longer sample them: on fern
/// (504x378, 14000 steps) 18 % of COLMAP's points lay in front of it at the run's scale.
///
/// `None`, with `world` unchanged, where no match triangulates or the factor would pass
/// [`MAX_RESCALE`] (the poses are then far from any consistent geometry).
pub fn rescale_to_near(
    world: &mut [DAffine3],
    matches: &[BearingMatch],
    near_depth: f64,
) -> Option<f64> {
    let k = near_factor(world, matches, near_depth)?;
    if !(1.0 / MAX_RESCALE..=MAX_RESCALE).contains(&k) {
        return None;
    }
    scale_world(world, k);
    Some(k)
}

/// The factor that puts the nearest [`NEAR_QUANTILE`] of `matches`' points at `near_depth`.
fn near_factor(world: &[DAffine3], matches: &[BearingMatch], near_depth: f64) -> Option<f64> {
    depth_quantile(world, matches, NEAR_QUANTILE, MIN_PARALLAX_DEG).map(|d| near_depth / d)
}

/// Scales every camera centre by `k` about the world's origin.
fn scale_world(world: &mut [DAffine3], k: f64) {
    for pose in world.iter_mut() {
        pose.translation *= k;
    }
}

/// `poses` (the scene's reference poses, where given) in the world camera's frame, scaled
/// there as [`rescale_to_near`] scales a polished world, since the reference reconstruction's
/// units are its own (so the factor is not bounded as a polish's is); with the factor. `None`
/// where the world camera has no pose or no match triangulates.
pub fn known_at_near(
    poses: &[Option<DAffine3>],
    reference: usize,
    matches: &[BearingMatch],
    near_depth: f64,
) -> Option<(Vec<Option<DAffine3>>, f64)> {
    let r0 = poses.get(reference).copied().flatten()?;
    // Unposed frames stand at the world camera, where scaling leaves them.
    let mut world: Vec<DAffine3> = poses
        .iter()
        .map(|p| r0.inverse() * p.unwrap_or(r0))
        .collect();
    let k = near_factor(&world, matches, near_depth)?;
    scale_world(&mut world, k);
    let placed = poses.iter().zip(world).map(|(p, w)| p.map(|_| w)).collect();
    Some((placed, k))
}

/// What [`polish`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolishReport {
    /// The epipolar solve's report.
    pub solve: SolveReport,
    /// The factor of [`rescale_to_near`], where it ran.
    pub scale: Option<f64>,
}

/// Moves `poses` to the epipolar minimum (Huber threshold `huber_px`, at most `steps`
/// Levenberg-Marquardt steps), the reference camera fixed; residuals are in pixels of the
/// reference camera's focal length. With `near_depth`, then [`rescale_to_near`].
pub fn polish(
    poses: &mut FramePoses,
    setup: &Setup,
    matches: &[BearingMatch],
    (huber_px, steps): (f64, usize),
    near_depth: Option<f64>,
) -> PolishReport {
    let frames = poses.params.len() / 6;
    let mut world: Vec<_> = (0..frames)
        .map(|k| affine_f64(&poses.pose(k).affine()))
        .collect();
    let solve = solve_frames(&mut world, setup, |_| true, matches, (huber_px, steps));
    let scale = near_depth.and_then(|d| rescale_to_near(&mut world, matches, d));
    let placed: Vec<_> = world.into_iter().map(Some).collect();
    // Every frame has a pose, so this cannot fail.
    let _ = poses.start_at(&placed, setup.reference);
    PolishReport { solve, scale }
}

/// What [`polish_net`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NetPolishReport {
    /// The epipolar solve's report.
    pub solve: SolveReport,
    /// RMS difference of the pose net's twelve outputs (translations and Euler radians) from
    /// the polished relative poses over every training triplet: before the fit and after it.
    pub fit_rms: (f32, f32),
    /// The factor of [`rescale_to_near`], where it ran.
    pub scale: Option<f64>,
}

/// The epipolar polish of the pose net's poses (`pose_net.kind = "cnn"`). Every training
/// camera's current pose (`poses`, from [`super::state::current_poses`]) moves to the epipolar
/// minimum as [`polish`] moves per-frame poses, the reference fixed; then the pose net is
/// fitted to the polished poses: `passes` passes over the training triplets, in order, each
/// triplet one step of a fresh Adam (`adam`, its learning rate falling exponentially to
/// [`FIT_LR_DECAY`] of `adam.lr` over the fit) on half the squared difference of the net's
/// outputs from the triplet's polished relative poses (rescaled first with `near_depth`, as
/// [`polish`] does). Returns the polished poses (`None`
/// where `poses` has none, and for test views), the anchors of the steps that follow; `None`
/// alone, with nothing changed, when a training camera has no pose yet.
pub fn polish_net(
    net: &mut PoseNet,
    adam: AdamConfig,
    setup: &Setup,
    poses: &[Option<Affine3A>],
    matches: &[BearingMatch],
    (huber_px, steps, passes): (f64, usize, usize),
    near_depth: Option<f64>,
) -> Option<(Vec<Option<Affine3A>>, NetPolishReport)> {
    let train = |k: usize| !setup.is_test[k];
    let mut world = Vec::with_capacity(poses.len());
    for (k, p) in poses.iter().enumerate() {
        match p {
            Some(p) => world.push(affine_f64(p)),
            None if train(k) => return None,
            None => world.push(DAffine3::IDENTITY),
        }
    }
    let solve_report = solve_frames(&mut world, setup, train, matches, (huber_px, steps));
    let scale = near_depth.and_then(|d| rescale_to_near(&mut world, matches, d));
    let targets: Vec<Affine3A> = world.iter().map(DAffine3::as_affine3a).collect();
    let placed = (0..targets.len())
        .map(|k| train(k).then_some(targets[k]))
        .collect();
    let fit_rms = fit_net(net, adam, setup, &targets, passes);
    let report = NetPolishReport {
        solve: solve_report,
        fit_rms,
        scale,
    };
    Some((placed, report))
}

/// Fits `net` to the relative poses of `world_from_camera` over every training triplet
/// ([`polish_net`]); the RMS output difference before and after.
fn fit_net(
    net: &mut PoseNet,
    adam: AdamConfig,
    setup: &Setup,
    world_from_camera: &[Affine3A],
    passes: usize,
) -> (f32, f32) {
    let triplets: Vec<&TripletView> = setup.train_triplets().collect();
    let targets: Vec<[f32; OUTPUTS]> = triplets
        .iter()
        .map(|t| {
            let anchor_from_world = world_from_camera[t.frames[0]].inverse();
            let rel = [1, 2]
                .map(|k| Pose6::from_affine(&(anchor_from_world * world_from_camera[t.frames[k]])));
            outputs(&rel)
        })
        .collect();
    let forward = |net: &PoseNet, t: &TripletView| {
        let (rel, cache) = predict(net, &setup.images, t.frames);
        (outputs(&rel), cache)
    };
    let squares = |out: &[[f32; OUTPUTS]]| -> f64 {
        out.iter()
            .zip(&targets)
            .flat_map(|(o, y)| o.iter().zip(y).map(|(a, b)| f64::from(a - b).powi(2)))
            .sum()
    };
    let all = |net: &PoseNet| -> Vec<[f32; OUTPUTS]> {
        triplets.iter().map(|t| forward(net, t).0).collect()
    };
    let before = squares(&all(net));
    let schedule = AdamConfig {
        decay_rate: FIT_LR_DECAY,
        decay_steps: ((passes * triplets.len()) as u64).max(1),
        ..adam
    };
    let mut adams = adams(schedule, pose_net_params(net));
    for _ in 0..passes {
        for (t, y) in triplets.iter().zip(&targets) {
            let (o, cache) = forward(net, t);
            let d: [f32; OUTPUTS] = std::array::from_fn(|i| o[i] - y[i]);
            let grads = net.backward(&cache, &d).into_tensors();
            for ((p, a), g) in pose_net_params(net).into_iter().zip(&mut adams).zip(&grads) {
                a.step(p, g);
            }
        }
    }
    let after = if passes == 0 {
        before
    } else {
        squares(&all(net))
    };
    let n = (triplets.len() * OUTPUTS).max(1) as f64;
    let rms = |sum: f64| (sum / n).sqrt() as f32;
    (rms(before), rms(after))
}

/// The pose net's twelve outputs for the two relative poses `rel`.
fn outputs(rel: &[Pose6; 2]) -> [f32; OUTPUTS] {
    let (a, b) = (rel[0].to_array(), rel[1].to_array());
    std::array::from_fn(|i| if i < 6 { a[i] } else { b[i - 6] })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two cameras, and their matches of 101 points at depths 2 to 4 in the world camera's
    /// frame, the nearest 1 % of them (the second) at 2.02.
    fn two_cameras() -> ([DAffine3; 2], Vec<BearingMatch>) {
        let truth = [
            DAffine3::IDENTITY,
            DAffine3::from_translation(DVec3::new(0.5, 0.1, 0.0)),
        ];
        let matches = (0..=100)
            .map(|i| {
                let f = f64::from(i);
                let p = DVec3::new(0.02 * f - 1.0, 0.1 * (0.3 * f).cos(), 2.0 + 0.02 * f);
                BearingMatch::new(
                    [0, 1],
                    [0, 1].map(|k| truth[k].inverse().transform_point3(p)),
                )
            })
            .collect();
        (truth, matches)
    }

    /// [`two_cameras`]' world scaled by 0.6 comes back to where their nearest point is at the
    /// depth asked, 3.03: every centre times 1.5 / 0.6.
    #[test]
    fn rescale_to_near_places_the_nearest_points_at_the_depth_asked() {
        let (truth, matches) = two_cameras();
        let mut world = truth.map(|p| DAffine3::from_translation(0.6 * p.translation));
        let k = rescale_to_near(&mut world, &matches, 3.03).unwrap_or_else(|| panic!("points"));
        assert!((k - 1.5 / 0.6).abs() < 1e-9, "k = {k}");
        for (w, t) in world.iter().zip(&truth) {
            assert!((w.translation - 1.5 * t.translation).length() < 1e-9);
        }
    }

    /// A world whose nearest points would have to grow 1.5e6 times to reach the depth asked
    /// is left as it was.
    #[test]
    fn rescale_to_near_refuses_an_implausible_factor() {
        let (truth, matches) = two_cameras();
        let small = truth.map(|p| DAffine3::from_translation(1e-6 * p.translation));
        let mut world = small;
        assert_eq!(rescale_to_near(&mut world, &matches, 3.03), None);
        assert_eq!(world, small);
        let mut world = small;
        let k = rescale_to_near(&mut world, &matches, 3.03e-4);
        assert!(k.is_some_and(|k| (k - 150.0).abs() < 1e-6), "{k:?}");
    }

    /// Reference poses in units 1e5 times the world's (a factor the polish would refuse) are
    /// still brought to the near scale: their units are their own.
    #[test]
    fn known_at_near_takes_any_factor() {
        let (truth, matches) = two_cameras();
        let poses = truth.map(|t| Some(DAffine3::from_translation(1e5 * t.translation)));
        let (placed, k) =
            known_at_near(&poses, 0, &matches, 3.03).unwrap_or_else(|| panic!("points"));
        assert!((k - 1.5e-5).abs() < 1e-15, "k = {k}");
        let p = placed[1].unwrap_or_else(|| panic!("a posed frame lost its pose"));
        assert!((p.translation - 1.5 * truth[1].translation).length() < 1e-9);
    }

    /// [`two_cameras`], known in another world (rotated, moved and 4 times larger, a third
    /// frame unposed): `known_at_near` brings them back to the world camera's frame at the
    /// scale that puts the nearest point at 3.03, and leaves the third unposed.
    #[test]
    fn known_at_near_expresses_the_poses_in_the_world_camera_at_the_near_scale() {
        let (truth, matches) = two_cameras();
        let other = DAffine3::from_rotation_translation(
            glam::DQuat::from_euler(glam::EulerRot::XYZ, 0.3, -0.2, 1.1),
            DVec3::new(3.0, -1.0, 2.0),
        );
        let known = |t: &DAffine3| Some(other * DAffine3::from_translation(4.0 * t.translation));
        let poses = [known(&truth[0]), known(&truth[1]), None];
        let (placed, k) =
            known_at_near(&poses, 0, &matches, 3.03).unwrap_or_else(|| panic!("points"));
        assert!((k - 1.5 / 4.0).abs() < 1e-9, "k = {k}");
        assert!(placed[2].is_none(), "the unposed frame got a pose");
        for (p, t) in placed.iter().zip(&truth) {
            let p = p.unwrap_or_else(|| panic!("a posed frame lost its pose"));
            assert!(
                (p.translation - 1.5 * t.translation).length() < 1e-9,
                "{p:?}"
            );
            assert!(p.matrix3.abs_diff_eq(glam::DMat3::IDENTITY, 1e-9), "{p:?}");
        }
    }
}
