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

/// Adds one step's `grads` (one tensor per parameter group) to the block's running `sum`
/// (tensors and their step count); where `closes`, returns the block's mean and empties the
/// sum. A block of one step returns `grads` as they are.
pub fn accumulate(
    sum: &mut (Vec<Vec<f32>>, u32),
    grads: Vec<Vec<f32>>,
    closes: bool,
) -> Option<Vec<Vec<f32>>> {
    if sum.0.is_empty() {
        sum.0 = grads;
    } else {
        for (a, g) in sum.0.iter_mut().zip(&grads) {
            a.iter_mut().zip(g).for_each(|(a, g)| *a += g);
        }
    }
    sum.1 += 1;
    if !closes {
        return None;
    }
    let (mut mean, n) = std::mem::take(sum);
    if n > 1 {
        let inv = 1.0 / n as f32;
        mean.iter_mut().flatten().for_each(|v| *v *= inv);
    }
    Some(mean)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accumulate_returns_each_blocks_mean_and_a_single_step_as_it_is() {
        let mut sum = (Vec::new(), 0);
        let g = |v: f32| vec![vec![v, 2.0 * v], vec![-v]];
        assert_eq!(accumulate(&mut sum, g(0.1), true), Some(g(0.1)));
        assert_eq!(sum, (Vec::new(), 0));
        assert_eq!(accumulate(&mut sum, g(1.0), false), None);
        assert_eq!(accumulate(&mut sum, g(2.0), false), None);
        assert_eq!(sum.1, 2);
        let mean = accumulate(&mut sum, g(6.0), true).expect("the block closes");
        assert_eq!(mean, g(3.0));
        assert_eq!(sum, (Vec::new(), 0), "emptied for the next block");
    }
    use crate::geom::Pinhole;
    use crate::geom::pose::compose;
    use crate::nn::field::Field;
    use crate::render::batch::{
        Fields, RayGrad, RayRender, Sampling, render_backward, render_for_backward,
    };
    use crate::rng::SplitMix64;
    use crate::synth::{Scene, SceneSpec};
    use crate::train::loss::{LossWeights, sanerf_loss};
    use crate::train::rays::{ImageF32, View, draw_batch};

    /// A small generated triplet (32x24), its camera in NDC, and a non-trivial hash field.
    struct Fixture {
        images: Vec<ImageF32>,
        cam: Pinhole,
        space: Space,
        field: Field,
    }

    const SAMPLING: Sampling = Sampling {
        coarse: 24,
        fine: 0,
        near: 0.0,
        far: 1.0,
        perturb: true,
    };

    impl Fixture {
        fn new() -> Self {
            let (w, h) = (32usize, 24usize);
            let scene = Scene::new(SceneSpec {
                views: 3,
                width: w as u32,
                height: h as u32,
                ..SceneSpec::default()
            });
            let images = (0..3)
                .map(|i| ImageF32::from_rgb8(w, h, &scene.image(i)))
                .collect();
            let cam = Pinhole::centred(scene.focal, w as u32, h as u32);
            let space = Space::ndc(&cam, 1.0);
            let field = crate::nn::field::small_hash_field(5, 9, 1.0);
            Self {
                images,
                cam,
                space,
                field,
            }
        }

        fn fields(&self) -> Fields<'_> {
            Fields::new(&self.field, None)
        }

        /// The loss of a fixed batch (seeded pixels, two correspondences) at the three poses.
        fn loss_at(&self, poses: &[Affine3A; 3]) -> (f32, RayBatch, Vec<RayRender>, Vec<RayGrad>) {
            let corr = [
                [[10.0, 8.0], [12.5, 8.2], [9.1, 11.0]],
                [[20.0, 14.0], [21.0, 13.5], [18.2, 15.1]],
            ];
            let views = [0, 1, 2].map(|k| View {
                image: &self.images[k],
                camera: &self.cam,
                pose: poses[k],
            });
            let batch = draw_batch(views, &corr, 12, 2, &self.space, &mut SplitMix64::new(3));
            let renders = render_for_backward(self.fields(), &batch.rays, SAMPLING, 7);
            let w = LossWeights {
                alpha: 1.0,
                beta: 1.0,
                proposal: None,
                l3d_cauchy: None,
                distortion: None,
            };
            let (terms, grads) = sanerf_loss(&renders, &batch.target, &batch.keypoints, w);
            (terms.total, batch, renders, grads)
        }
    }

    /// The end-to-end check: the loss's gradient with respect to each camera parameter (a
    /// pose-net output: Euler angles and translation) through rays, NDC, rendering and both
    /// loss terms, against central differences of the whole forward pass.
    #[test]
    fn loss_gradient_reaches_the_pose_parameters() {
        let fx = Fixture::new();
        let (space, fields) = (&fx.space, fx.fields());
        let anchor = Affine3A::IDENTITY;
        let loss_of = |rel: &[Pose6; 2]| {
            let poses = [anchor, compose(&anchor, rel[0]), compose(&anchor, rel[1])];
            fx.loss_at(&poses)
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
        let an = pose_output_grad(space, &batch, &g.d_origin, &g.d_direction, &anchor, &rel);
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

    /// The end-to-end check from a pose-net weight: the loss's gradient with respect to weights
    /// of the first and the last convolution, through the pose net, the composition onto the
    /// anchor, rays, NDC, rendering and both loss terms, against central differences of the
    /// whole forward pass.
    #[test]
    fn loss_gradient_reaches_the_pose_net_weights() {
        use crate::nn::pose_net::{Init, PoseNet};
        use crate::train::state::predict;
        let fx = Fixture::new();
        let (images, space, fields) = (&fx.images, &fx.space, fx.fields());
        let mut net = PoseNet::with_init(3, Init::He);
        // A larger output scale than the paper's 0.01, so that a weight's effect on the loss
        // stands well above f32 rounding.
        net.scale = 0.5;
        let anchor = Affine3A::IDENTITY;
        let loss_of = |net: &PoseNet| {
            let (rel, cache) = predict(net, images, [0, 1, 2]);
            let poses = [anchor, compose(&anchor, rel[0]), compose(&anchor, rel[1])];
            let (loss, batch, renders, grads) = fx.loss_at(&poses);
            (loss, batch, renders, grads, rel, cache)
        };
        let (_, batch, renders, grads, rel, cache) = loss_of(&net);
        let g = render_backward(fields, &batch.rays, &renders, &grads);
        let d_out = pose_output_grad(space, &batch, &g.d_origin, &g.d_direction, &anchor, &rel);
        let pg = net.backward(&cache, &d_out);
        let last = net.layers.len() - 1;
        // In each checked layer, the two weights with the largest gradient, and one more.
        let mut picks = Vec::new();
        for layer in [last, 0] {
            let g = &pg.weights[layer];
            let mut order: Vec<usize> = (0..g.len()).collect();
            order.sort_by(|a, b| g[*b].abs().total_cmp(&g[*a].abs()));
            picks.extend([order[0], order[1], order[g.len() / 7]].map(|i| (layer, i)));
        }
        let mut checked = 0;
        for (layer, idx) in picks {
            let an = f64::from(pg.weights[layer][idx]);
            let step = if layer == 0 { 5e-4f32 } else { 1e-2 };
            let bump = |sign: f32| {
                let mut n = net.clone();
                n.layers[layer].weight[idx] += sign * step;
                f64::from(loss_of(&n).0)
            };
            let fd = (bump(1.0) - bump(-1.0)) / (2.0 * f64::from(step));
            eprintln!("layer {layer} weight {idx}: analytic {an:.6} finite difference {fd:.6}");
            assert!(
                (fd - an).abs() < 0.03 * an.abs().max(fd.abs()) + 1e-4,
                "layer {layer} weight {idx}: analytic {an} vs finite difference {fd}"
            );
            checked += usize::from(an.abs() > 1e-3);
        }
        assert!(checked >= 4, "too few weights with a gradient to check");
    }
}
