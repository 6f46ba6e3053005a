//! Test-time photometric refinement of one view's pose against a frozen field (BARF's
//! evaluation protocol): starting from the pose net's prediction, per-view Adam moves a
//! relative pose `(t, Euler)` composed onto it, `world_from_camera = init ∘ delta`, to fit
//! the view's own pixels. The field is borrowed immutably, so refinement cannot move it,
//! and it never touches training views or their poses.

use glam::{Affine3A, Vec3};
use serde::{Deserialize, Serialize};

use super::rays::{ImageF32, Space};
use crate::geom::Pinhole;
use crate::geom::pose::{Pose6, compose, rays_backward};
use crate::geom::rays::{Ray, camera_direction, ray_from_pixel};
use crate::nn::adam::{Adam, AdamConfig};
use crate::render::batch::{
    Fields, PassGrad, RayGrad, Sampling, render_for_backward, render_ray_backward,
};
use crate::rng::SplitMix64;

/// Settings of the refinement.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RefineConfig {
    /// Adam iterations per view (0: no refinement).
    pub iters: usize,
    /// Random pixels per iteration.
    pub rays: usize,
    /// Adam learning rate of the six pose parameters.
    pub lr: f32,
    /// Seed of the pixel draws and the sample jitter.
    pub seed: u64,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self {
            iters: 100,
            rays: 512,
            lr: 1e-3,
            seed: 0,
        }
    }
}

/// What the refinement did: the refined pose and the photometric loss per iteration.
#[derive(Debug, Clone, PartialEq)]
pub struct Refined {
    /// `init ∘ delta`.
    pub pose: Affine3A,
    /// The relative pose found.
    pub delta: Pose6,
    /// Mean squared colour error of each iteration's batch (before its update).
    pub losses: Vec<f32>,
}

/// Refines `init`, the pose of `camera` whose pixels are `image`, against `fields`.
pub fn refine_pose(
    fields: Fields<'_>,
    camera: &Pinhole,
    image: &ImageF32,
    init: &Affine3A,
    space: &Space,
    sampling: Sampling,
    cfg: &RefineConfig,
) -> Refined {
    let mut rng = SplitMix64::new(cfg.seed);
    let mut delta = Pose6::default();
    let mut adam = Adam::new(
        AdamConfig {
            lr: cfg.lr,
            decay_steps: 0,
            ..AdamConfig::default()
        },
        6,
    );
    let mut losses = Vec::with_capacity(cfg.iters);
    for it in 0..cfg.iters {
        let pose = compose(init, delta);
        let mut d_cam = Vec::with_capacity(cfg.rays);
        let mut world: Vec<Ray> = Vec::with_capacity(cfg.rays);
        let mut target = Vec::with_capacity(cfg.rays);
        for _ in 0..cfg.rays {
            let (x, y) = (rng.below(image.width), rng.below(image.height));
            let (xf, yf) = (x as f32, y as f32);
            d_cam.push(camera_direction(camera, xf, yf));
            world.push(ray_from_pixel(camera, &pose, xf, yf));
            target.push(image.at(x, y));
        }
        let rays: Vec<Ray> = world.iter().map(|r| space.warp(*r)).collect();
        let renders = render_for_backward(fields, &rays, sampling, cfg.seed ^ (it as u64 + 1));
        // L = mean over rays of |c - target|^2, for the coarse and the fine pass.
        let n = rays.len().max(1) as f32;
        let mut loss = 0.0;
        let grads: Vec<RayGrad> = renders
            .iter()
            .zip(&target)
            .map(|(r, t)| {
                let pass = |rgb: Vec3| {
                    let mut g = PassGrad::default();
                    g.out.rgb = 2.0 * (rgb - *t) / n;
                    g
                };
                loss += (r.last().out.rgb - *t).length_squared() / n;
                RayGrad {
                    coarse: pass(r.coarse.out.rgb),
                    fine: r
                        .fine
                        .as_ref()
                        .map_or_else(PassGrad::default, |f| pass(f.out.rgb)),
                    ..RayGrad::default()
                }
            })
            .collect();
        losses.push(loss);
        let (g_origin, g_direction) = render_ray_backward(fields, &rays, &renders, &grads);
        let (mut d_o, mut d_d) = (
            Vec::with_capacity(rays.len()),
            Vec::with_capacity(rays.len()),
        );
        for (k, w) in world.iter().enumerate() {
            let (go, gd) = space.unwarp_grad(*w, g_origin[k], g_direction[k]);
            d_o.push(go);
            d_d.push(gd);
        }
        let grad = rays_backward(init, delta, &d_cam, &d_o, &d_d).to_array();
        if grad.iter().any(|v| !v.is_finite()) {
            break;
        }
        let mut params = delta.to_array();
        adam.step(&mut params, &grad);
        delta = Pose6::from_slice(&params);
    }
    Refined {
        pose: compose(init, delta),
        delta,
        losses,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::eval::render_view;

    /// A test whose answer is exact: the target image is rendered by the field itself at a
    /// known pose, so the refinement must bring a perturbed pose back to it.
    #[test]
    fn refinement_recovers_a_perturbed_pose_of_a_self_rendered_view() {
        let (w, h) = (40u32, 30u32);
        let cam = Pinhole::centred(36.0, w, h);
        let space = Space::ndc(&cam, 1.0);
        let field = crate::nn::field::small_hash_field(5, 9, 2.0);
        let before = field.clone();
        let fields = Fields::new(&field, None);
        let sampling = Sampling {
            coarse: 16,
            fine: 0,
            near: 0.0,
            far: 1.0,
            perturb: false,
        };
        let truth = Affine3A::from_translation(Vec3::new(0.02, -0.01, 0.0));
        let rgb = render_view(fields, &cam, &truth, &space, sampling);
        let image = ImageF32 {
            width: w as usize,
            height: h as usize,
            rgb,
        };
        let off = Pose6 {
            t: Vec3::new(0.03, -0.02, 0.0),
            euler: Vec3::new(0.01, -0.012, 0.008),
        };
        let init = compose(&truth, off);
        let cfg = RefineConfig {
            iters: 300,
            rays: 256,
            lr: 2e-3,
            seed: 1,
        };
        let r = refine_pose(fields, &cam, &image, &init, &space, sampling, &cfg);
        let err = |p: &Affine3A| {
            let d = truth.inverse() * *p;
            let rot = glam::Quat::from_mat3a(&d.matrix3)
                .to_axis_angle()
                .1
                .to_degrees();
            (Vec3::from(d.translation).length(), rot)
        };
        let (t0, r0) = err(&init);
        let (t1, r1) = err(&r.pose);
        eprintln!(
            "translation {t0:.4} -> {t1:.4}, rotation {r0:.3} -> {r1:.3} deg, loss {:.5} -> {:.5}",
            r.losses[0],
            r.losses[r.losses.len() - 1]
        );
        assert!(t1 < 0.2 * t0, "translation error {t0} -> {t1}");
        assert!(r1 < 0.2 * r0, "rotation error {r0} -> {r1} deg");
        assert!(field == before, "refinement changed the field");
    }
}
