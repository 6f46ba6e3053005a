//! The backward pass from the renderer to the pose net's outputs: ray gradients are taken
//! back through the NDC warp to the world rays, then through the composition
//! `world_from_anchor ∘ anchor_from_camera(rel)` to the two relative poses (the anchor's
//! rays carry no pose gradient: its pose is a constant).

use glam::{Affine3A, Vec3};

use super::rays::{RayBatch, Space};
use crate::geom::pose::{Pose6, rays_backward};

/// `dL/d(pose-net outputs)` (12 values: view 1's six, then view 2's) from the gradients with
/// respect to the rendered rays.
pub fn pose_output_grad(
    space: &Space,
    batch: &RayBatch,
    d_origin: &[Vec3],
    d_direction: &[Vec3],
    anchor: &Affine3A,
    rel: &[Pose6; 2],
) -> [f32; 12] {
    let mut d_o: [Vec<Vec3>; 2] = [Vec::new(), Vec::new()];
    let mut d_d: [Vec<Vec3>; 2] = [Vec::new(), Vec::new()];
    let mut d_cam: [Vec<Vec3>; 2] = [Vec::new(), Vec::new()];
    for (k, view) in batch.view.iter().enumerate() {
        if *view == 0 {
            continue;
        }
        let (go, gd) = space.unwarp_grad(batch.world[k], d_origin[k], d_direction[k]);
        let v = usize::from(*view) - 1;
        d_o[v].push(go);
        d_d[v].push(gd);
        d_cam[v].push(batch.d_cam[k]);
    }
    let mut out = [0.0f32; 12];
    for v in 0..2 {
        let p = rays_backward(anchor, rel[v], &d_cam[v], &d_o[v], &d_d[v]);
        out[6 * v..6 * v + 6].copy_from_slice(&p.to_array());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Pinhole;
    use crate::geom::pose::compose;
    use crate::nn::field::{Field, FieldConfig};
    use crate::nn::hash_grid::HashGridConfig;
    use crate::render::batch::{Fields, Sampling, render, render_backward};
    use crate::rng::SplitMix64;
    use crate::synth::{Scene, SceneSpec};
    use crate::train::loss::{LossWeights, sanerf_loss};
    use crate::train::rays::{ImageF32, View, draw_batch};

    /// The end-to-end check: the loss's gradient with respect to each camera parameter (a
    /// pose-net output: Euler angles and translation) through rays, NDC, rendering and both
    /// loss terms, against central differences of the whole forward pass.
    #[test]
    fn loss_gradient_reaches_the_pose_parameters() {
        let scene = Scene::new(SceneSpec {
            views: 3,
            width: 32,
            height: 24,
            ..SceneSpec::default()
        });
        let images: Vec<ImageF32> = (0..3)
            .map(|i| ImageF32::from_rgb8(32, 24, &scene.image(i)))
            .collect();
        let cam = Pinhole::centred(scene.focal, 32, 24);
        let space = Space::Ndc {
            fx: cam.fx as f32,
            fy: cam.fy as f32,
            width: 32.0,
            height: 24.0,
            near: 1.0,
        };
        let mut cfg = FieldConfig::hashgrid();
        cfg.hidden = 16;
        cfg.hash = HashGridConfig {
            levels: 4,
            log2_table: 12,
            base_resolution: 4,
            max_resolution: 32,
        };
        let mut rng = SplitMix64::new(5);
        let mut field = Field::new(cfg, &mut || rng.unit());
        if let Some(g) = &mut field.grid {
            // A smooth, non-trivial field.
            let mut r = SplitMix64::new(9);
            g.table.iter_mut().for_each(|v| *v = r.unit() - 0.5);
        }
        let fields = Fields {
            coarse: &field,
            fine: &field,
            shared: true,
        };
        let s = Sampling {
            coarse: 24,
            fine: 0,
            near: 0.0,
            far: 1.0,
            perturb: true,
        };
        let anchor = Affine3A::IDENTITY;
        let corr = vec![
            [[10.0, 8.0], [12.5, 8.2], [9.1, 11.0]],
            [[20.0, 14.0], [21.0, 13.5], [18.2, 15.1]],
        ];
        let loss_of = |rel: &[Pose6; 2]| {
            let poses = [anchor, compose(&anchor, rel[0]), compose(&anchor, rel[1])];
            let views = [0, 1, 2].map(|k| View {
                image: &images[k],
                camera: &cam,
                pose: poses[k],
            });
            let batch = draw_batch(views, &corr, 12, 2, &space, &mut SplitMix64::new(3));
            let renders = render(fields, &batch.rays, s, 7);
            let (terms, grads) = sanerf_loss(
                &renders,
                &batch.target,
                &batch.keypoints,
                LossWeights {
                    alpha: 1.0,
                    beta: 1.0,
                },
            );
            (terms.total, batch, renders, grads)
        };
        let rel = [
            Pose6 {
                t: Vec3::new(0.05, -0.02, 0.01),
                euler: Vec3::new(0.02, -0.03, 0.01),
            },
            Pose6 {
                t: Vec3::new(-0.04, 0.03, -0.02),
                euler: Vec3::new(-0.01, 0.02, 0.03),
            },
        ];
        let (_, batch, renders, grads) = loss_of(&rel);
        let g = render_backward(fields, &batch.rays, &renders, &grads);
        let an = pose_output_grad(&space, &batch, &g.d_origin, &g.d_direction, &anchor, &rel);
        assert!(
            an.iter().any(|v| v.abs() > 1e-3),
            "no pose gradient: {an:?}"
        );
        let h = 2e-4f32;
        for k in 0..12 {
            let bump = |sign: f32| {
                let mut v = [rel[0].to_array(), rel[1].to_array()];
                v[k / 6][k % 6] += sign * h;
                loss_of(&[Pose6::from_slice(&v[0]), Pose6::from_slice(&v[1])]).0
            };
            let fd = (f64::from(bump(1.0)) - f64::from(bump(-1.0))) / (2.0 * f64::from(h));
            let a = f64::from(an[k]);
            assert!(
                (fd - a).abs() < 0.05 * a.abs().max(fd.abs()) + 2e-3,
                "pose output {k} ({}): analytic {a} vs finite difference {fd}",
                ["tx", "ty", "tz", "rx", "ry", "rz"][k % 6]
            );
        }
    }
}
