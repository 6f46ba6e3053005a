//! The SaNeRF loss (paper §3.3, DESIGN.md §5): `alpha * L_pr + beta * L_3D`, summed over the
//! coarse and fine passes, and its gradient with respect to every ray's passes.
//! - `L_pr`: mean squared colour error over every ray of the batch, pixels and keypoints
//!   (nerf-pytorch's `img2mse`, a mean over rays and channels).
//! - `L_3D`: for each correspondence whose three expected points exist, the squared
//!   distances of the three pairs, summed (`s`); the mean over those correspondences. With a
//!   Cauchy scale `c` ([`LossWeights::l3d_cauchy`]; ours, not the paper's) each correspondence
//!   gives `c² ln(1 + s / c²)` instead: `s` where `s` is small against `c²`, and a gradient that
//!   falls as `1 / (1 + s / c²)`, so that a wrong match cannot pull the field's depth (or the
//!   poses) far.
//!
//! With a proposal field rendering the coarse pass, that pass enters neither term: it takes
//! the interlevel loss ([`crate::render::proposal`]), a mean over rays, with its own weight.
//! The distortion loss ([`crate::render::distortion`], ours), where weighted, is a mean over
//! rays of the last pass's.

use glam::Vec3;

use crate::render::batch::{Pass, PassGrad, RayGrad, RayRender};
use crate::render::distortion::distortion;
use crate::render::proposal::interlevel;

/// The loss weights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossWeights {
    /// Weight of `L_pr`.
    pub alpha: f32,
    /// Weight of `L_3D`.
    pub beta: f32,
    /// With a proposal field rendering the coarse pass: the interlevel loss's weight.
    pub proposal: Option<f32>,
    /// `L_3D`'s Cauchy scale, in the rays' space (the module's documentation); `None`: the
    /// paper's squared distances.
    pub l3d_cauchy: Option<f32>,
    /// The distortion loss's weight ([`crate::render::distortion`]; ours), on the last pass;
    /// `None`: no distortion loss.
    pub distortion: Option<f32>,
}

/// The loss's terms for a batch.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LossTerms {
    /// `alpha * L_pr + beta * L_3D`.
    pub total: f32,
    /// `L_pr`, coarse plus fine.
    pub pr: f32,
    /// `L_3D`, coarse plus fine.
    pub l3d: f32,
    /// The interlevel loss (with a proposal field; else 0).
    pub interlevel: f32,
    /// The distortion loss (with its weight; else 0).
    pub distortion: f32,
    /// The last pass's colour MSE (for the training PSNR).
    pub mse: f32,
    /// Correspondences whose three points existed.
    pub matched: u32,
}

fn pass_of(r: &RayRender, fine: bool) -> &Pass {
    if fine {
        r.fine.as_ref().unwrap_or(&r.coarse)
    } else {
        &r.coarse
    }
}

fn grad_of(g: &mut RayGrad, fine: bool) -> &mut PassGrad {
    if fine { &mut g.fine } else { &mut g.coarse }
}

/// The loss and its gradient with respect to each ray's passes.
pub fn sanerf_loss(
    renders: &[RayRender],
    target: &[Vec3],
    keypoints: &[[usize; 3]],
    w: LossWeights,
) -> (LossTerms, Vec<RayGrad>) {
    let n = renders.len().max(1) as f32;
    let mut grads = vec![RayGrad::default(); renders.len()];
    let mut terms = LossTerms::default();
    let fine = renders.first().is_some_and(|r| r.fine.is_some());
    let proposal = w.proposal.filter(|_| fine);
    let passes: &[bool] = match (fine, proposal) {
        (true, Some(_)) => &[true],
        (true, None) => &[false, true],
        (false, _) => &[false],
    };
    for &is_fine in passes {
        let mut se = 0.0f32;
        for ((r, t), g) in renders.iter().zip(target).zip(&mut grads) {
            let e = pass_of(r, is_fine).out.rgb - *t;
            se += e.length_squared();
            grad_of(g, is_fine).out.rgb += w.alpha * 2.0 * e / (3.0 * n);
        }
        let mse = se / (3.0 * n);
        terms.pr += mse;
        if is_fine == fine {
            terms.mse = mse;
        }
        let valid: Vec<([usize; 3], [Vec3; 3])> = keypoints
            .iter()
            .filter_map(|k| {
                let p = [
                    pass_of(&renders[k[0]], is_fine).point?,
                    pass_of(&renders[k[1]], is_fine).point?,
                    pass_of(&renders[k[2]], is_fine).point?,
                ];
                Some((*k, p))
            })
            .collect();
        if is_fine == fine {
            terms.matched = valid.len() as u32;
        }
        if valid.is_empty() {
            continue;
        }
        let m = valid.len() as f32;
        let mut l3d = 0.0;
        for (k, p) in &valid {
            const PAIRS: [(usize, usize); 3] = [(0, 1), (1, 2), (0, 2)];
            let sq: f32 = PAIRS
                .iter()
                .map(|&(a, b)| (p[a] - p[b]).length_squared())
                .sum();
            // The correspondence's term and its derivative with respect to `sq`.
            let (value, slope) = match w.l3d_cauchy {
                Some(c) => {
                    let c2 = c * c;
                    (c2 * (sq / c2).ln_1p(), 1.0 / (1.0 + sq / c2))
                }
                None => (sq, 1.0),
            };
            l3d += value;
            for (a, b) in PAIRS {
                let g = w.beta * slope * 2.0 * (p[a] - p[b]) / m;
                grad_of(&mut grads[k[a]], is_fine).point += g;
                grad_of(&mut grads[k[b]], is_fine).point -= g;
            }
        }
        terms.l3d += l3d / m;
    }
    if let Some(weight) = proposal {
        let mut sum = 0.0;
        for (r, g) in renders.iter().zip(&mut grads) {
            let (c, f) = (&r.coarse, r.last());
            let (loss, d) = interlevel(&c.t, &c.out.weights, &f.t, &f.out.weights);
            sum += loss;
            g.proposal = d.into_iter().map(|v| weight * v / n).collect();
        }
        terms.interlevel = sum / n;
    }
    if let Some(weight) = w.distortion {
        let mut sum = 0.0;
        for (r, g) in renders.iter().zip(&mut grads) {
            let f = r.last();
            let (loss, d) = distortion(&f.t, &f.out.weights);
            sum += loss;
            g.weights = d.into_iter().map(|v| weight * v / n).collect();
        }
        terms.distortion = sum / n;
    }
    terms.total = w.alpha * terms.pr
        + w.beta * terms.l3d
        + proposal.unwrap_or(0.0) * terms.interlevel
        + w.distortion.unwrap_or(0.0) * terms.distortion;
    (terms, grads)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::volume::composite;

    fn ray(rgb: Vec3, depth: f32) -> RayRender {
        // One opaque sample at `depth`, on the ray o = 0, d = z.
        let t = vec![depth, depth + 1.0];
        let sigma = vec![1e4, 0.0];
        let colours = vec![rgb, Vec3::ZERO];
        let delta = vec![1.0, 1e10];
        let out = composite(&sigma, &colours, &t, &delta);
        let point = Some(Vec3::Z * (out.depth / out.opacity));
        RayRender {
            coarse: Pass {
                t,
                delta,
                sigma,
                rgb: colours,
                out,
                point,
                reused: Vec::new(),
                enc: Vec::new(),
            },
            fine: None,
        }
    }

    #[test]
    fn loss_terms_and_gradients_match_their_definitions() {
        let renders = vec![
            ray(Vec3::splat(0.5), 1.0),
            ray(Vec3::ONE, 2.0),
            ray(Vec3::ZERO, 4.0),
        ];
        let target = vec![Vec3::ZERO; 3];
        let (terms, grads) = sanerf_loss(
            &renders,
            &target,
            &[[0, 1, 2]],
            LossWeights {
                alpha: 1.0,
                beta: 0.5,
                proposal: None,
                l3d_cauchy: None,
                distortion: None,
            },
        );
        // L_pr = (3 * 0.25 + 3 * 1 + 0) / 9.
        assert!((terms.pr - 3.75 / 9.0).abs() < 1e-5, "{terms:?}");
        // L_3D = 1 + 4 + 9 (points on z at depths 1, 2, 4).
        assert!((terms.l3d - 14.0).abs() < 1e-3, "{terms:?}");
        assert!((terms.total - (terms.pr + 0.5 * terms.l3d)).abs() < 1e-4);
        // dL/dp0 = beta * 2 * ((p0 - p1) + (p0 - p2)) = 0.5 * 2 * (-1 - 3) = -4 along z.
        assert!(
            (grads[0].coarse.point - Vec3::new(0.0, 0.0, -4.0)).length() < 1e-3,
            "{:?}",
            grads[0]
        );
        assert!((grads[1].coarse.out.rgb - Vec3::splat(2.0 / 9.0)).length() < 1e-6);
    }

    /// The distortion loss: the mean over rays of each last pass's, weighted into the total,
    /// and its gradient with respect to each ray's weights, scaled by its weight over the rays.
    #[test]
    fn the_distortion_term_is_the_mean_of_the_rays_losses() {
        let renders = vec![ray(Vec3::splat(0.5), 1.0), ray(Vec3::ONE, 2.0)];
        let target = vec![Vec3::ZERO; 2];
        let w = |d: Option<f32>| LossWeights {
            alpha: 1.0,
            beta: 0.0,
            proposal: None,
            l3d_cauchy: None,
            distortion: d,
        };
        let (none, plain) = sanerf_loss(&renders, &target, &[], w(None));
        assert!(plain.iter().all(|g| g.weights.is_empty()));
        let (terms, grads) = sanerf_loss(&renders, &target, &[], w(Some(0.3)));
        let each: Vec<(f32, Vec<f32>)> = renders
            .iter()
            .map(|r| distortion(&r.coarse.t, &r.coarse.out.weights))
            .collect();
        let mean = (each[0].0 + each[1].0) / 2.0;
        assert!(
            mean > 0.0 && (terms.distortion - mean).abs() < 1e-6,
            "{terms:?}"
        );
        assert!((terms.total - (none.total + 0.3 * mean)).abs() < 1e-5);
        for (g, (_, d)) in grads.iter().zip(&each) {
            let want: Vec<f32> = d.iter().map(|v| 0.3 * v / 2.0).collect();
            assert_eq!(g.weights, want);
        }
    }

    /// The Cauchy `L_3D`: its value at small distances is the squared one's, and its gradient
    /// with respect to each expected point matches central differences.
    #[test]
    fn cauchy_l3d_matches_its_definition_and_central_differences() {
        let mut renders = vec![
            ray(Vec3::splat(0.5), 1.0),
            ray(Vec3::ONE, 1.3),
            ray(Vec3::ZERO, 2.0),
        ];
        let target = vec![Vec3::splat(0.2); 3];
        let w = |c: f32| LossWeights {
            alpha: 1.0,
            beta: 0.7,
            proposal: None,
            l3d_cauchy: Some(c),
            distortion: None,
        };
        // sq = 0.09 + 0.49 + 1 = 1.58; with c = 100 the term is sq to 1e-4.
        let (far, _) = sanerf_loss(&renders, &target, &[[0, 1, 2]], w(100.0));
        assert!((far.l3d - 1.58).abs() < 1e-3, "{far:?}");
        let c = 0.4;
        let (terms, grads) = sanerf_loss(&renders, &target, &[[0, 1, 2]], w(c));
        let want = c * c * (1.58f32 / (c * c)).ln_1p();
        assert!(
            (terms.l3d - want).abs() < 1e-4,
            "{} against {want}",
            terms.l3d
        );
        let h = 1e-3;
        for i in 0..3 {
            for axis in 0..3 {
                let mut at = |sign: f32| {
                    let p = renders[i].coarse.point.as_mut().unwrap();
                    p[axis] += sign * h;
                    let total = sanerf_loss(&renders, &target, &[[0, 1, 2]], w(c)).0.total;
                    renders[i].coarse.point.as_mut().unwrap()[axis] -= sign * h;
                    total
                };
                let fd = (at(1.0) - at(-1.0)) / (2.0 * h);
                let got = grads[i].coarse.point[axis];
                assert!(
                    (fd - got).abs() <= 2e-3 * (1.0 + fd.abs()),
                    "point {i} axis {axis}: analytic {got}, central difference {fd}"
                );
            }
        }
    }
}
