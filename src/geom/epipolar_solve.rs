//! Camera poses from the epipolar constraint alone: Levenberg-Marquardt over the rotations and
//! centres of the cameras it may move (the others, the world's camera among them, held fixed),
//! minimising the Huber loss of the
//! coplanarity residuals ([`super::coplanarity`]) of matched bearings, in pixels. The residual
//! has no depth in it, so a pose error that the field's relief can absorb under the photometric
//! loss (the small-motion rotation-translation ambiguity) is not flat here.
//!
//! The residual does not see the baseline's length: one overall scale is free, and the solve
//! leaves it where it was (the cost is flat along it, so no step moves it).
//!
//! It is a polish, not an initialisation: from tiny random baselines (+-0.01, the per-frame
//! start) it stalls in other minima. On the test's noise-free scene it stopped at an RMS of
//! 0.1-0.2 px with cameras 1.8-2 degrees off, where from a start within 2 degrees and a third of
//! the baseline it reaches the truth.

use glam::{DAffine3, DVec3};
use nalgebra::{DMatrix, DVector};

use super::coplanarity::{huber, residual};

/// One match between two cameras: camera-frame bearings (any length).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BearingMatch {
    /// The cameras.
    pub cameras: [usize; 2],
    /// Camera `cameras[0]`'s bearing, then camera `cameras[1]`'s.
    pub bearings: [DVec3; 2],
    /// How many times the match counts in the loss (1 for one observation; a weight of `k`
    /// solves as `k` copies of the match would).
    pub weight: f64,
}

impl BearingMatch {
    /// A match of weight 1.
    pub fn new(cameras: [usize; 2], bearings: [DVec3; 2]) -> Self {
        Self {
            cameras,
            bearings,
            weight: 1.0,
        }
    }
}

/// What a solve did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolveReport {
    /// RMS residual in pixels at the start.
    pub rms_px_before: f64,
    /// RMS residual in pixels at the end.
    pub rms_px_after: f64,
    /// Accepted Levenberg-Marquardt steps.
    pub steps: usize,
}

/// A camera's pose moved by `d` = (centre offset, rotation vector applied on the right).
fn moved(pose: &DAffine3, d: &[f64]) -> DAffine3 {
    let w = DVec3::new(d[3], d[4], d[5]);
    let turn = super::rotation_from_vector(w);
    DAffine3 {
        matrix3: pose.matrix3 * turn,
        translation: pose.translation + DVec3::new(d[0], d[1], d[2]),
    }
}

fn match_residual(poses: &[DAffine3], m: &BearingMatch, focal: f64) -> f64 {
    let [a, b] = m.cameras;
    pair_residual(&poses[a], &poses[b], m, focal)
}

fn pair_residual(pa: &DAffine3, pb: &DAffine3, m: &BearingMatch, focal: f64) -> f64 {
    focal
        * residual(
            pa.translation,
            pa.matrix3 * m.bearings[0],
            pb.translation,
            pb.matrix3 * m.bearings[1],
        )
}

fn cost(poses: &[DAffine3], matches: &[BearingMatch], focal: f64, delta: f64) -> f64 {
    matches
        .iter()
        .map(|m| m.weight * huber(match_residual(poses, m, focal), delta).1)
        .sum()
}

/// The total weight of `matches`.
fn weight(matches: &[BearingMatch]) -> f64 {
    matches.iter().map(|m| m.weight).sum()
}

fn rms(poses: &[DAffine3], matches: &[BearingMatch], focal: f64) -> f64 {
    let n = weight(matches);
    if n <= 0.0 {
        return 0.0;
    }
    (matches
        .iter()
        .map(|m| m.weight * match_residual(poses, m, focal).powi(2))
        .sum::<f64>()
        / n)
        .sqrt()
}

/// Minimises the Huber loss (threshold `huber_px`) of every match's residual times `focal` over
/// the poses (`world_from_camera`) of the cameras `k` with `free[k]`, for at most `max_steps`
/// steps.
pub fn solve(
    poses: &mut [DAffine3],
    free: &[bool],
    matches: &[BearingMatch],
    focal: f64,
    huber_px: f64,
    max_steps: usize,
) -> SolveReport {
    // Parameter slots: 6 per free camera.
    let slot: Vec<Option<usize>> = (0..poses.len())
        .scan(0, |next, k| {
            Some(free.get(k).copied().unwrap_or(false).then(|| {
                *next += 1;
                *next - 1
            }))
        })
        .collect();
    let n = 6 * slot.iter().flatten().count();
    let rms_px_before = rms(poses, matches, focal);
    let mut current = cost(poses, matches, focal, huber_px);
    let mut lambda = 1e-3;
    let mut steps = 0;
    let h = 1e-7;
    for _ in 0..4 * max_steps {
        if steps >= max_steps || n == 0 {
            break;
        }
        // Normal equations of the IRLS-weighted linearisation, from central differences
        // (each residual depends on its two cameras' 12 parameters).
        let mut jtj = DMatrix::<f64>::zeros(n, n);
        let mut jtr = DVector::<f64>::zeros(n);
        for m in matches {
            let r = match_residual(poses, m, focal);
            let w = huber(r, huber_px).0 * m.weight;
            let mut cols = [(0usize, 0.0f64); 12];
            let mut used = 0;
            for (side, cam) in m.cameras.into_iter().enumerate() {
                let Some(s) = slot[cam] else { continue };
                let [pa, pb] = m.cameras.map(|k| poses[k]);
                for p in 0..6 {
                    let at = |sign: f64| {
                        let mut d = [0.0; 6];
                        d[p] = sign * h;
                        let q = moved(&poses[cam], &d);
                        if side == 0 {
                            pair_residual(&q, &pb, m, focal)
                        } else {
                            pair_residual(&pa, &q, m, focal)
                        }
                    };
                    let g = (at(1.0) - at(-1.0)) / (2.0 * h);
                    cols[used] = (6 * s + p, g);
                    used += 1;
                }
            }
            for &(i, gi) in &cols[..used] {
                jtr[i] += w * gi * r;
                for &(j, gj) in &cols[..used] {
                    jtj[(i, j)] += w * gi * gj;
                }
            }
        }
        let mut a = jtj.clone();
        let scale = (0..n).map(|i| jtj[(i, i)]).fold(0.0, f64::max).max(1e-12);
        for i in 0..n {
            a[(i, i)] += lambda * jtj[(i, i)] + 1e-9 * scale;
        }
        let Some(delta) = a.cholesky().map(|c| c.solve(&(-&jtr))) else {
            lambda *= 10.0;
            continue;
        };
        let trial: Vec<DAffine3> = poses
            .iter()
            .enumerate()
            .map(|(k, p)| match slot[k] {
                Some(s) => moved(p, &delta.as_slice()[6 * s..6 * s + 6]),
                None => *p,
            })
            .collect();
        let c = cost(&trial, matches, focal, huber_px);
        if c < current {
            let done = current - c <= 1e-10 * current || c <= 1e-24 * weight(matches);
            poses.copy_from_slice(&trial);
            current = c;
            lambda = (lambda / 3.0).max(1e-9);
            steps += 1;
            if done {
                break;
            }
        } else {
            lambda *= 4.0;
            if lambda > 1e8 {
                break;
            }
        }
    }
    SolveReport {
        rms_px_before,
        rms_px_after: rms(poses, matches, focal),
        steps,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::sim3::rotation_angle_deg;
    use crate::rng::SplitMix64;
    use glam::DMat3;

    /// Six forward-facing cameras on a small baseline, 150 points 3-6 in front, and the
    /// projected bearings of each point in every pair, with pixel noise of `noise_px`.
    fn scene(noise_px: f64) -> (Vec<DAffine3>, Vec<BearingMatch>) {
        let mut rng = SplitMix64::new(5);
        let mut u = || 2.0 * f64::from(rng.unit()) - 1.0;
        let poses: Vec<DAffine3> = (0..6)
            .map(|k| {
                let c = DVec3::new(0.15 * (k % 3) as f64 - 0.15, 0.1 * (k / 3) as f64, 0.0);
                let turn =
                    DMat3::from_euler(glam::EulerRot::XYZ, 0.02 * u(), 0.02 * u(), 0.01 * u());
                if k == 0 {
                    DAffine3::IDENTITY
                } else {
                    DAffine3::from_mat3_translation(turn, c + DVec3::new(0.15, 0.0, 0.0))
                }
            })
            .collect();
        // About the field of view of the generated scenes (focal 0.9 of the width).
        let points: Vec<DVec3> = (0..150)
            .map(|_| {
                let z = 4.5 + 1.5 * u();
                DVec3::new(0.5 * z * u(), 0.4 * z * u(), z)
            })
            .collect();
        let focal = 100.0;
        let mut matches = Vec::new();
        for p in &points {
            let mut bearing = |k: usize| {
                let q = poses[k].inverse().transform_point3(*p);
                let q = q / q.z;
                q + DVec3::new(u(), u(), 0.0) * noise_px / focal
            };
            let b: Vec<DVec3> = (0..poses.len()).map(&mut bearing).collect();
            for a in 0..poses.len() {
                for c in a + 1..poses.len() {
                    matches.push(BearingMatch::new([a, c], [b[a], b[c]]));
                }
            }
        }
        (poses, matches)
    }

    /// From poses off by up to 2.3 degrees and a third of the baseline (as joint training
    /// leaves them), the solve reaches the true rotations and centre directions: to 1e-3
    /// degrees without noise, and to 0.3 degrees with noise of up to 0.3 px (centres to 1e-4
    /// and 0.03, a tenth of the baseline's step).
    #[test]
    fn polishes_poses_to_the_truth() {
        for (noise, tol_deg, tol_centre) in [(0.0, 1e-3, 1e-4), (0.3, 0.3, 0.03)] {
            let (truth, matches) = scene(noise);
            let mut rng = SplitMix64::new(9);
            let mut u = || 2.0 * f64::from(rng.unit()) - 1.0;
            let mut poses: Vec<DAffine3> = truth
                .iter()
                .enumerate()
                .map(|(k, t)| {
                    if k == 0 {
                        return *t;
                    }
                    let turn =
                        DMat3::from_euler(glam::EulerRot::XYZ, 0.04 * u(), 0.04 * u(), 0.04 * u());
                    let shift = DVec3::new(u(), u(), u()) * 0.1;
                    DAffine3::from_mat3_translation(t.matrix3 * turn, t.translation + shift)
                })
                .collect();
            let free: Vec<bool> = (0..poses.len()).map(|k| k != 0).collect();
            let report = solve(&mut poses, &free, &matches, 100.0, 2.0, 100);
            assert!(report.rms_px_after < report.rms_px_before, "{report:?}");
            // The centres up to the free scale, which the solve keeps near the start's.
            let scale = poses[1].translation.length() / truth[1].translation.length();
            for (k, (p, t)) in poses.iter().zip(&truth).enumerate() {
                let angle = rotation_angle_deg(&(t.matrix3.transpose() * p.matrix3));
                let off = (p.translation / scale - t.translation).length();
                eprintln!(
                    "noise {noise} px: camera {k} {angle:.4} deg, centre {off:.4} off ({report:?})"
                );
                assert!(
                    angle < tol_deg && off < tol_centre,
                    "noise {noise} px: camera {k} is {angle} deg and {off} off ({report:?})"
                );
            }
        }
    }
}
