//! The start's tracks and their bundle adjustment (step 4 of [`super`]): the
//! keypoints joined across the training triplets by their verified matches, triangulated from
//! the posed views, adjusted with the poses, and the views PnP could not register tried again
//! from the adjusted points.

use std::collections::HashMap;

use glam::{DAffine3, DVec3};

use super::{MIN_PARALLAX_DEG, Placed, VERIFIED_PAIRS, normalised, register, training_triplets};
use crate::geom::bundle::{
    BundleOptions, BundleReport, Observation, bundle_adjust, reprojection_errors,
};
use crate::geom::triangulate::closest_point;
use crate::train::state::Setup;

/// Where a track's triangulated point must reproject within this in every view that keeps
/// it, pixels.
const TRACK_PX: f64 = 8.0;

/// Rounds of bundle adjustment; before each after the first, the observations the last left
/// farther than [`OUTLIER_PX`] are dropped.
const BUNDLE_ROUNDS: usize = 2;

/// An observation farther than this after a round of bundle adjustment is an outlier, pixels.
const OUTLIER_PX: f64 = 3.0;

/// A track: its `(frame, pixel)`s ([`tracks`]).
pub(super) type Track = Vec<(usize, [f32; 2])>;

/// The training views' keypoints joined into tracks by the verified pairs ([`VERIFIED_PAIRS`])
/// of every triplet of three training views: each track's `(frame, pixel)`s, in the order first
/// met. A track that would hold two pixels of one frame (matches that disagree) is dropped.
pub(super) fn tracks(setup: &Setup) -> Vec<Track> {
    let mut id: HashMap<(usize, [u32; 2]), usize> = HashMap::new();
    let mut keys: Vec<(usize, [f32; 2])> = Vec::new();
    let mut parent: Vec<usize> = Vec::new();
    fn root(parent: &mut [usize], mut k: usize) -> usize {
        while parent[k] != k {
            parent[k] = parent[parent[k]];
            k = parent[k];
        }
        k
    }
    for t in training_triplets(setup) {
        for c in &t.correspondences {
            let mut node = |k: usize| {
                *id.entry((t.frames[k], c[k].map(f32::to_bits)))
                    .or_insert_with(|| {
                        keys.push((t.frames[k], c[k]));
                        parent.push(parent.len());
                        parent.len() - 1
                    })
            };
            let ends: Vec<usize> = (0..3).map(&mut node).collect();
            for (i, j) in VERIFIED_PAIRS {
                let (a, b) = (root(&mut parent, ends[i]), root(&mut parent, ends[j]));
                if a != b {
                    parent[a.max(b)] = a.min(b);
                }
            }
        }
    }
    let mut at: HashMap<usize, usize> = HashMap::new();
    let mut out: Vec<Track> = Vec::new();
    for (k, key) in keys.into_iter().enumerate() {
        let r = root(&mut parent, k);
        let t = *at.entry(r).or_insert_with(|| {
            out.push(Vec::new());
            out.len() - 1
        });
        out[t].push(key);
    }
    out.retain(|t| {
        let mut frames: Vec<usize> = t.iter().map(|(f, _)| *f).collect();
        frames.sort_unstable();
        frames.windows(2).all(|w| w[0] != w[1])
    });
    out
}

/// Bundle adjustment of the posed views (the reference camera fixed) and the points of
/// `tracks`, each first triangulated from its posed views ([`closest_point`], at
/// [`MIN_PARALLAX_DEG`] or more, reprojecting within [`TRACK_PX`] in every view it keeps).
/// Returns the last round's report and each track's point (`None` for a track left out).
pub(super) fn bundle(
    setup: &Setup,
    poses: &mut [Option<DAffine3>],
    tracks: &[Track],
) -> Option<(BundleReport, Vec<Option<DVec3>>)> {
    let posed: Vec<usize> = (0..poses.len()).filter(|&k| poses[k].is_some()).collect();
    let mut cameras: Vec<DAffine3> = posed.iter().filter_map(|&k| poses[k]).collect();
    let slot: HashMap<usize, usize> = posed.iter().enumerate().map(|(i, &k)| (k, i)).collect();
    let fixed: Vec<bool> = posed.iter().map(|&k| k == setup.reference).collect();
    let (mut points, mut owner) = (Vec::new(), Vec::new());
    let mut observations = Vec::new();
    for (t, track) in tracks.iter().enumerate() {
        let seen: Vec<Observation> = track
            .iter()
            .filter_map(|(frame, px)| {
                Some(Observation {
                    camera: *slot.get(frame)?,
                    point: 0,
                    xy: normalised(setup, *frame, *px).truncate(),
                    focal: setup.cameras[*frame].fx,
                })
            })
            .collect();
        if seen.len() < 2 {
            continue;
        }
        let rays: Vec<(DVec3, DVec3)> = seen
            .iter()
            .map(|o| {
                let c = &cameras[o.camera];
                (c.translation, c.matrix3 * o.xy.extend(1.0))
            })
            .collect();
        let Some((point, angle)) = closest_point(&rays) else {
            continue;
        };
        if angle < MIN_PARALLAX_DEG {
            continue;
        }
        let errors = reprojection_errors(&cameras, &[point], &seen);
        let kept: Vec<Observation> = seen
            .into_iter()
            .zip(errors)
            .filter(|(_, e)| *e <= TRACK_PX)
            .map(|(o, _)| Observation {
                point: points.len(),
                ..o
            })
            .collect();
        if kept.len() >= 2 {
            points.push(point);
            owner.push(t);
            observations.extend(kept);
        }
    }
    if points.is_empty() {
        return None;
    }
    let mut report = None;
    for round in 0..BUNDLE_ROUNDS {
        if round > 0 {
            let errors = reprojection_errors(&cameras, &points, &observations);
            let mut count = vec![0usize; points.len()];
            for (o, e) in observations.iter().zip(&errors) {
                count[o.point] += usize::from(*e <= OUTLIER_PX);
            }
            observations = observations
                .into_iter()
                .zip(errors)
                .filter(|(o, e)| *e <= OUTLIER_PX && count[o.point] >= 2)
                .map(|(o, _)| o)
                .collect();
        }
        report = Some(bundle_adjust(
            &mut cameras,
            &fixed,
            &mut points,
            &observations,
            &BundleOptions::default(),
        ));
    }
    for (&k, c) in posed.iter().zip(cameras) {
        poses[k] = Some(c);
    }
    let mut kept = vec![false; points.len()];
    for o in &observations {
        kept[o.point] = true;
    }
    let mut by_track = vec![None; tracks.len()];
    for (j, t) in owner.into_iter().enumerate() {
        if kept[j] {
            by_track[t] = Some(points[j]);
        }
    }
    report.map(|r| (r, by_track))
}

/// Registers by PnP each unposed training view from the points that the bundle adjustment
/// gave the tracks through it; the views it posed.
pub(super) fn register_from_tracks(
    setup: &Setup,
    poses: &mut [Option<DAffine3>],
    tracks: &[Track],
    points: &[Option<DVec3>],
) -> Vec<Placed> {
    let mut matches: HashMap<usize, Vec<([f32; 2], DVec3)>> = HashMap::new();
    for (track, point) in tracks.iter().zip(points) {
        let Some(point) = point else { continue };
        for (frame, px) in track {
            if poses[*frame].is_none() && !setup.is_test[*frame] {
                matches.entry(*frame).or_default().push((*px, *point));
            }
        }
    }
    let mut frames: Vec<usize> = matches.keys().copied().collect();
    frames.sort_unstable();
    frames
        .into_iter()
        .filter_map(|frame| {
            let (pose, placed) = register(setup, frame, &matches[&frame])?;
            poses[frame] = Some(pose);
            Some(placed)
        })
        .collect()
}
