//! The SaNeRF loss (paper §3.3, DESIGN.md §5): `alpha * L_pr + beta * L_3D`, summed over the
//! coarse and fine passes, and its gradient with respect to every ray's passes.
//! - `L_pr`: mean squared colour error over every ray of the batch, pixels and keypoints
//!   (nerf-pytorch's `img2mse`, a mean over rays and channels).
//! - `L_3D`: for each correspondence whose three expected points exist, the squared
//!   distances of the three pairs, summed; the mean over those correspondences.
//!
//! With a proposal field rendering the coarse pass, that pass enters neither term: it takes
//! the interlevel loss ([`crate::render::proposal`]), a mean over rays, with its own weight.

use glam::Vec3;

use crate::render::batch::{Pass, PassGrad, RayGrad, RayRender};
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
            for (a, b) in [(0, 1), (1, 2), (0, 2)] {
                let d = p[a] - p[b];
                l3d += d.length_squared();
                grad_of(&mut grads[k[a]], is_fine).point += w.beta * 2.0 * d / m;
                grad_of(&mut grads[k[b]], is_fine).point -= w.beta * 2.0 * d / m;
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
    terms.total =
        w.alpha * terms.pr + w.beta * terms.l3d + proposal.unwrap_or(0.0) * terms.interlevel;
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
}
