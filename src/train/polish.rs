//! The epipolar polish of per-frame poses: every training camera's pose moved to the minimum of
//! the epipolar constraint over all training triplets' correspondences
//! ([`crate::geom::epipolar_solve`]), from where joint training has brought it.
//!
//! Joint training by Adam walks slowly along the small-motion valley in which a rotation and
//! a stretch of the field's relief trade for part of the baseline; a Levenberg-Marquardt solve
//! of a loss that has no depth in it crosses that valley in a few steps. From the random start
//! itself it does not: with tiny baselines the solve stalls in other minima (the test in
//! `geom::epipolar_solve`), so the polish comes after training has set the baselines.

use glam::{Affine3A, DAffine3, DVec3};

use super::state::{FramePoses, Setup, TripletView};
use crate::geom::affine_f64;
use crate::geom::epipolar_solve::{BearingMatch, SolveReport, solve};
use crate::geom::rays::camera_direction;

/// The fewest matches a registered view is polished from.
const MIN_VIEW_MATCHES: usize = 8;

/// The camera-frame bearing of correspondence `c` in triplet `t`'s frame `k`.
fn bearing(setup: &Setup, t: &TripletView, c: &[[f32; 2]; 3], k: usize) -> DVec3 {
    camera_direction(&setup.cameras[t.frames[k]], c[k][0], c[k][1]).as_dvec3()
}

/// Moves `pose`, a view's registered world_from_camera (`t.frames[k]` is the view), to the
/// epipolar minimum of its correspondences in triplet `t` with those of the triplet's other
/// frames that have a pose in `poses`, which stay fixed. `None`, with `pose` unchanged, when
/// fewer than [`MIN_VIEW_MATCHES`] such matches exist or the polish does not lower the residual.
pub fn polish_view(
    setup: &Setup,
    t: &TripletView,
    k: usize,
    poses: &[Option<Affine3A>],
    pose: &mut Affine3A,
) -> Option<SolveReport> {
    let frame = t.frames[k];
    let others: Vec<usize> = (0..3)
        .filter(|s| *s != k && poses[t.frames[*s]].is_some())
        .collect();
    let matches: Vec<BearingMatch> = t
        .correspondences
        .iter()
        .flat_map(|c| {
            others.iter().map(move |s| BearingMatch {
                cameras: [frame, t.frames[*s]],
                bearings: [bearing(setup, t, c, k), bearing(setup, t, c, *s)],
            })
        })
        .collect();
    if matches.len() < MIN_VIEW_MATCHES {
        return None;
    }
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

/// Every pair of every training triplet's correspondences, as camera-frame bearings.
pub fn bearing_matches(setup: &Setup) -> Vec<BearingMatch> {
    let mut out = Vec::new();
    for t in &setup.train_triplets {
        for c in &t.correspondences {
            for (a, b) in [(0, 1), (1, 2), (0, 2)] {
                out.push(BearingMatch {
                    cameras: [t.frames[a], t.frames[b]],
                    bearings: [bearing(setup, t, c, a), bearing(setup, t, c, b)],
                });
            }
        }
    }
    out
}

/// Moves `poses` to the epipolar minimum (Huber threshold `huber_px`, at most `steps`
/// Levenberg-Marquardt steps), the reference camera fixed; residuals are in pixels of the
/// reference camera's focal length.
pub fn polish(
    poses: &mut FramePoses,
    setup: &Setup,
    matches: &[BearingMatch],
    huber_px: f64,
    steps: usize,
) -> SolveReport {
    let frames = poses.params.len() / 6;
    let mut world: Vec<_> = (0..frames)
        .map(|k| affine_f64(&poses.pose(k).affine()))
        .collect();
    let focal = setup.cameras[setup.reference].fx;
    let free: Vec<bool> = (0..frames).map(|k| k != setup.reference).collect();
    let report = solve(&mut world, &free, matches, focal, huber_px, steps);
    let placed: Vec<_> = world.into_iter().map(Some).collect();
    // Every frame has a pose, so this cannot fail.
    let _ = poses.start_at(&placed, setup.reference);
    report
}
