//! A start for per-frame poses from the SIFT correspondences alone, as incremental SfM starts
//! (`pose_net.start = "sfm"`; ours, not the paper's, whose poses start at random):
//!
//! 1. the reference camera (the world frame) and the training view that shares the most
//!    correspondences with it: their relative pose from the essential matrix (OpenCV's
//!    five-point solver inside RANSAC, then the cheirality check), the baseline of length 1;
//! 2. then, one at a time, the unposed training view with the most 2D-3D matches: each
//!    correspondence of a triplet whose other two views have poses, triangulated from them
//!    (the midpoint of the rays, at [`MIN_PARALLAX_DEG`] or more), is a 3D point for the
//!    view's pixel; the view's pose comes from PnP inside RANSAC ([`solve_pnp`]);
//!    a view that fails is tried again after the next one is posed;
//! 3. two rounds of resection: each view again by PnP, from the points that all the others
//!    triangulate (the reference camera and the world's scale stay);
//! 4. bundle adjustment ([`crate::geom::bundle`]) of the posed views and of the tracks (the
//!    keypoints joined across triplets by their verified matches), the reference camera fixed:
//!    two rounds, the second without the observations the first left 3 px off (`tracks.rs`). A
//!    view that PnP could not register is tried again from the tracks' adjusted points, and
//!    if one is posed the adjustment runs again.
//!
//! The adjustment took fountain-P11's start (504x336) from 0.80 % of the path and 0.80 degrees
//! aligned to 0.045 % and 0.10, Herz-Jesu-P8's from 0.61 % and 2.13 degrees to 0.037 % and 0.37,
//! and flower's from 1.3 % and 6.70 to 0.30 % and 1.13.
//!
//! No epipolar solve ([`crate::geom::epipolar_solve`]) follows. On fountain-P11 (504x336) it
//! moved the start from 1.4 to 11 degrees after the Sim(3) alignment, and the reference poses
//! to 23 degrees, while the residuals' median fell from 0.056 to 0.044 px: with few
//! correspondences between the widest pairs, its minimum lies away from the truth. Resection
//! took the same start from 1.44 degrees and 1.1 % of the path to 0.80 degrees and 0.80 %.
//!
//! From the per-frame random start (+-0.01) training reaches views within about 20 degrees of
//! each other (fern, flower, Herz-Jesu-P8), not the wider spreads of fountain-P11, dtu_scan24
//! or templeRing, whose first polish ends 80-170 degrees off. Nothing here trains or reads the
//! field.

use std::collections::hash_map::Entry;
use std::collections::{HashMap, HashSet};

use glam::{DAffine3, DVec3, Vec3};
use opencv::core::{Mat, Point2d, Vector};
use opencv::prelude::*;

mod tracks;

use super::register::{rotation_translation, solve_pnp};
use super::state::Setup;
use crate::geom::affine_f64;
use crate::geom::bundle::BundleReport;
use crate::geom::triangulate::midpoint;
use tracks::{bundle, register_from_tracks, tracks};

/// The pairs of a triplet's frames whose matches were verified: the anchor's with each of the
/// others. The third pair's match is only implied (both are the anchor keypoint's verified
/// matches), and a match that slid along the anchor pair's epipolar line passes that pair's
/// check: on fountain-P11 (504x336) at the reference poses the residuals of all three pairs
/// had a 99th percentile of 11 px (8 px without the third pairs) and a median of 0.06 px.
const VERIFIED_PAIRS: [(usize, usize); 2] = [(0, 1), (0, 2)];

/// The fewest correspondences the first pair's essential matrix is solved from.
pub const MIN_PAIR_MATCHES: usize = 30;

/// The fewest 2D-3D matches a view is registered from.
pub const MIN_VIEW_POINTS: usize = 12;

/// The least angle between two rays for their point to count.
pub const MIN_PARALLAX_DEG: f64 = 1.0;

/// RANSAC's threshold for the essential matrix, pixels.
const ESSENTIAL_PX: f64 = 1.0;

/// How far, in baselines, the first pair's triangulated points may lie when too few lie within
/// OpenCV's 50.
const FAR_BASELINES: f64 = 1000.0;

/// Rounds of resection after every view is registered: each view again by PnP, from the points
/// that all the others triangulate.
const RESECTION_ROUNDS: usize = 2;

/// One view's registration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placed {
    /// The frame.
    pub frame: usize,
    /// 2D-3D matches offered to PnP.
    pub matches: usize,
    /// RANSAC's inliers among them.
    pub inliers: usize,
}

/// What [`sfm_start`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct SfmStart {
    /// world_from_camera per frame, in the reference camera's frame; `None` for test views
    /// and for training views it could not register.
    pub poses: Vec<Option<DAffine3>>,
    /// The reference camera's partner in the first pair, with the essential matrix's inliers
    /// that passed the cheirality check, of the pair's correspondences.
    pub partner: Placed,
    /// The other views, in the order in which they were registered.
    pub registered: Vec<Placed>,
    /// The last round of resection.
    pub resected: Vec<Placed>,
    /// The bundle adjustment's last round; `None` where no track had a point.
    pub bundle: Option<BundleReport>,
}

/// Why there is no start.
#[derive(Debug, thiserror::Error)]
pub enum SfmError {
    /// No training view shares enough correspondences with the reference camera.
    #[error(
        "no training view shares {MIN_PAIR_MATCHES} correspondences with the reference camera \
         (the most: {best})"
    )]
    NoPartner {
        /// The most any view shares.
        best: usize,
    },
    /// OpenCV failed, or the essential matrix had too few inliers.
    #[error("the first pair's relative pose: {0}")]
    Pair(String),
}

/// Normalised image coordinates of pixel `px` of frame `frame` (OpenCV pixel centres), the lens
/// distortion undone, in `f64` throughout: [`super::polish`]'s bearing rounds through `f32`,
/// which on Herz-Jesu-P8 changed RANSAC's inliers and the start (2.13 -> 2.27 degrees aligned).
fn normalised(setup: &Setup, frame: usize, px: [f32; 2]) -> DVec3 {
    setup.cameras[frame]
        .normalised(f64::from(px[0]), f64::from(px[1]))
        .extend(1.0)
}

/// The correspondences of each pair of training views `(a, b)`, `a < b`, from the verified
/// pairs ([`VERIFIED_PAIRS`]) of every triplet of three training views: each pair of pixels
/// once, with the number of triplets that hold it.
type PairPixels = HashMap<(usize, usize), Vec<([[f32; 2]; 2], u32)>>;

fn pair_pixels(setup: &Setup) -> PairPixels {
    let mut at: HashMap<(usize, usize, [u32; 4]), usize> = HashMap::new();
    let mut out = PairPixels::new();
    for t in training_triplets(setup) {
        for c in &t.correspondences {
            for (i, j) in VERIFIED_PAIRS {
                let (mut a, mut b) = ((t.frames[i], c[i]), (t.frames[j], c[j]));
                if a.0 > b.0 {
                    std::mem::swap(&mut a, &mut b);
                }
                let bits = [a.1[0], a.1[1], b.1[0], b.1[1]].map(f32::to_bits);
                let list = out.entry((a.0, b.0)).or_default();
                match at.entry((a.0, b.0, bits)) {
                    Entry::Occupied(e) => list[*e.get()].1 += 1,
                    Entry::Vacant(e) => {
                        e.insert(list.len());
                        list.push(([a.1, b.1], 1));
                    }
                }
            }
        }
    }
    out
}

fn training_triplets(setup: &Setup) -> impl Iterator<Item = &super::state::TripletView> {
    setup
        .triplets
        .iter()
        .filter(|t| t.frames.iter().all(|f| !setup.is_test[*f]))
}

/// The pose of `b` (world_from_camera) with `a` at the identity, from their correspondences
/// `pixels` (`a`'s pixel, then `b`'s), the baseline of length 1; with the inliers.
fn relative_pose(
    setup: &Setup,
    (a, b): (usize, usize),
    pixels: &[[[f32; 2]; 2]],
) -> Result<(DAffine3, usize), SfmError> {
    let cv = |e: opencv::Error| SfmError::Pair(e.message);
    let points = |k: usize, frame: usize| -> Vector<Point2d> {
        pixels
            .iter()
            .map(|p| {
                let n = normalised(setup, frame, p[k]);
                Point2d::new(n.x, n.y)
            })
            .collect()
    };
    let (pa, pb) = (points(0, a), points(1, b));
    let eye =
        Mat::from_slice_2d(&[[1.0f64, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]).map_err(cv)?;
    let mut mask = Mat::default();
    let e = opencv::calib3d::find_essential_mat(
        &pa,
        &pb,
        &eye,
        opencv::calib3d::RANSAC,
        0.999,
        ESSENTIAL_PX / setup.cameras[a].fx,
        1000,
        &mut mask,
    )
    .map_err(cv)?;
    if e.rows() < 3 || e.cols() != 3 {
        return Err(SfmError::Pair(format!(
            "no essential matrix from {} correspondences",
            pixels.len()
        )));
    }
    // With several solutions OpenCV stacks them: each one's pose, and the one that the most
    // correspondences pass (RANSAC's inliers in front of both cameras).
    let mut best: Option<(i32, Mat, Mat)> = None;
    for k in 0..e.rows() / 3 {
        let mut e3 = [[0.0f64; 3]; 3];
        for (r, row) in e3.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = *e.at_2d::<f64>(3 * k + r as i32, c as i32).map_err(cv)?;
            }
        }
        let e3 = Mat::from_slice_2d(&e3).map_err(cv)?;
        // OpenCV drops points beyond 50 baselines as at infinity; a forward-facing pair's short
        // baseline can put most of them there (fern_small's first pair with its lens modelled:
        // 28 of 67 inliers within 50), so then FAR_BASELINES.
        for far in [50.0, FAR_BASELINES] {
            let (mut r, mut t) = (Mat::default(), Mat::default());
            let mut m = mask.try_clone().map_err(cv)?;
            let n = opencv::calib3d::recover_pose_triangulated(
                &e3,
                &pa,
                &pb,
                &eye,
                &mut r,
                &mut t,
                far,
                &mut m,
                &mut opencv::core::no_array(),
            )
            .map_err(cv)?;
            if best.as_ref().is_none_or(|b| n > b.0) {
                best = Some((n, r, t));
            }
            if usize::try_from(n).unwrap_or(0) >= MIN_PAIR_MATCHES {
                break;
            }
        }
    }
    let Some((inliers, r, t)) = best else {
        return Err(SfmError::Pair(format!(
            "no essential matrix from {} correspondences",
            pixels.len()
        )));
    };
    let inliers = usize::try_from(inliers).unwrap_or(0);
    if inliers < MIN_PAIR_MATCHES {
        return Err(SfmError::Pair(format!(
            "{inliers} of {} correspondences passed the essential matrix and the cheirality \
             check, fewer than {MIN_PAIR_MATCHES}",
            pixels.len()
        )));
    }
    // OpenCV's (R, t) maps a's camera frame to b's: x_b = R x_a + t.
    let (rot, t) = rotation_translation(&r, &t).map_err(cv)?;
    let pose = DAffine3::from_mat3_translation(rot.transpose(), -(rot.transpose() * t));
    Ok((pose, inliers))
}

/// The pose of `frame` by PnP from `matches` (its pixels and their points), where RANSAC keeps
/// [`MIN_VIEW_POINTS`].
fn register(
    setup: &Setup,
    frame: usize,
    matches: &[([f32; 2], DVec3)],
) -> Option<(DAffine3, Placed)> {
    let world: Vec<Vec3> = matches.iter().map(|(_, p)| p.as_vec3()).collect();
    let image: Vec<[f32; 2]> = matches.iter().map(|(px, _)| *px).collect();
    let reg = solve_pnp(&world, &image, &setup.cameras[frame]).ok()?;
    (reg.inliers >= MIN_VIEW_POINTS).then(|| {
        let placed = Placed {
            frame,
            matches: reg.matches,
            inliers: reg.inliers,
        };
        (affine_f64(&reg.pose), placed)
    })
}

/// Per unposed training view (not in `failed`): its pixels with a 3D point, triangulated from
/// the two posed views of a triplet that holds it, each pixel once (its first point).
fn view_points(
    setup: &Setup,
    poses: &[Option<DAffine3>],
    failed: &[bool],
) -> HashMap<usize, Vec<([f32; 2], DVec3)>> {
    let mut seen: HashSet<(usize, [u32; 2])> = HashSet::new();
    let mut out: HashMap<usize, Vec<([f32; 2], DVec3)>> = HashMap::new();
    for t in training_triplets(setup) {
        for k in 0..3 {
            let frame = t.frames[k];
            if poses[frame].is_some() || failed[frame] {
                continue;
            }
            let (s1, s2) = (t.frames[(k + 1) % 3], t.frames[(k + 2) % 3]);
            let (Some(p1), Some(p2)) = (poses[s1], poses[s2]) else {
                continue;
            };
            for c in &t.correspondences {
                let ray = |p: &DAffine3, frame: usize, px: [f32; 2]| {
                    (p.translation, p.matrix3 * normalised(setup, frame, px))
                };
                let a = ray(&p1, s1, c[(k + 1) % 3]);
                let b = ray(&p2, s2, c[(k + 2) % 3]);
                let Some((point, angle)) = midpoint(a, b) else {
                    continue;
                };
                if angle < MIN_PARALLAX_DEG || !seen.insert((frame, c[k].map(f32::to_bits))) {
                    continue;
                }
                out.entry(frame).or_default().push((c[k], point));
            }
        }
    }
    out
}

/// The start: see the module's documentation.
///
/// # Errors
/// Where no training view shares [`MIN_PAIR_MATCHES`] correspondences with the reference
/// camera, or their relative pose has fewer inliers.
pub fn sfm_start(setup: &Setup) -> Result<SfmStart, SfmError> {
    let n = setup.images.len();
    let r = setup.reference;
    let pairs = pair_pixels(setup);
    let shared = |k: usize| {
        let key = if k < r { (k, r) } else { (r, k) };
        pairs.get(&key).map_or(0, Vec::len)
    };
    let partner = (0..n)
        .filter(|&k| k != r && !setup.is_test[k])
        .max_by_key(|&k| (shared(k), std::cmp::Reverse(k)))
        .filter(|&k| shared(k) >= MIN_PAIR_MATCHES)
        .ok_or_else(|| SfmError::NoPartner {
            best: (0..n).filter(|&k| k != r).map(shared).max().unwrap_or(0),
        })?;
    let key = (r.min(partner), r.max(partner));
    let pixels: Vec<[[f32; 2]; 2]> = pairs[&key]
        .iter()
        .map(|(p, _)| if r < partner { *p } else { [p[1], p[0]] })
        .collect();
    let (pose, inliers) = relative_pose(setup, (r, partner), &pixels)?;
    let mut poses: Vec<Option<DAffine3>> = vec![None; n];
    poses[r] = Some(DAffine3::IDENTITY);
    poses[partner] = Some(pose);
    let mut failed = vec![false; n];
    let mut registered = Vec::new();
    loop {
        let points = view_points(setup, &poses, &failed);
        let Some((&frame, matches)) = points
            .iter()
            .filter(|(_, m)| m.len() >= MIN_VIEW_POINTS)
            .max_by_key(|(f, m)| (m.len(), std::cmp::Reverse(**f)))
        else {
            break;
        };
        match register(setup, frame, matches) {
            Some((pose, placed)) => {
                poses[frame] = Some(pose);
                registered.push(placed);
                // More posed views triangulate more points: try the others again.
                failed.fill(false);
            }
            None => failed[frame] = true,
        }
    }
    // Each view again from the points of all the others (resection; the reference and the
    // world's scale stay).
    let mut resected = Vec::new();
    for _ in 0..RESECTION_ROUNDS {
        resected.clear();
        let posed: Vec<usize> = (0..n).filter(|&k| k != r && poses[k].is_some()).collect();
        for frame in posed {
            let mut others = poses.clone();
            others[frame] = None;
            let points = view_points(setup, &others, &vec![false; n]);
            if let Some((pose, placed)) = points.get(&frame).and_then(|m| register(setup, frame, m))
            {
                poses[frame] = Some(pose);
                resected.push(placed);
            }
        }
    }
    let tracks = tracks(setup);
    let mut bundled = bundle(setup, &mut poses, &tracks);
    // The views that failed, from the adjusted points of the tracks through them.
    if let Some((_, points)) = &bundled {
        let late = register_from_tracks(setup, &mut poses, &tracks, points);
        if !late.is_empty() {
            registered.extend(late);
            bundled = bundle(setup, &mut poses, &tracks);
        }
    }
    let bundle = bundled.map(|(report, _)| report);
    Ok(SfmStart {
        poses,
        partner: Placed {
            frame: partner,
            matches: pixels.len(),
            inliers,
        },
        registered,
        resected,
        bundle,
    })
}
