//! Evaluation renders: a whole view, or chosen pixels, at a given pose, with unjittered samples.

use glam::{Affine3A, Vec3};

use super::rays::Space;
use crate::geom::Pinhole;
use crate::geom::rays::{Ray, ray_from_pixel};
use crate::render::batch::{Fields, RayRender, Sampling, render};

/// The colours of every pixel of `camera` at `pose`, row-major.
pub fn render_view(
    fields: Fields<'_>,
    camera: &Pinhole,
    pose: &Affine3A,
    space: &Space,
    sampling: Sampling,
) -> Vec<Vec3> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let pixels: Vec<[f32; 2]> = (0..h)
        .flat_map(|y| (0..w).map(move |x| [x as f32, y as f32]))
        .collect();
    render_pixels(fields, camera, pose, &pixels, space, sampling)
        .iter()
        .map(|r| r.last().out.rgb.clamp(Vec3::ZERO, Vec3::ONE))
        .collect()
}

/// The renders of the rays through `pixels` (OpenCV pixel centres) of `camera` at `pose`,
/// warped into `space`, with unjittered samples.
pub fn render_pixels(
    fields: Fields<'_>,
    camera: &Pinhole,
    pose: &Affine3A,
    pixels: &[[f32; 2]],
    space: &Space,
    sampling: Sampling,
) -> Vec<RayRender> {
    let rays: Vec<Ray> = pixels
        .iter()
        .map(|p| space.warp(ray_from_pixel(camera, pose, p[0], p[1])))
        .collect();
    let s = Sampling {
        perturb: false,
        ..sampling
    };
    render(fields, &rays, s, 0)
}

/// The expected 3D points of a batch's keypoint rays (the fine pass's, else the coarse's) in
/// the world frame, with the rays' ground-truth colours: per correspondence of
/// `batch.keypoints`, its three views' points, those that exist (a ray whose opacity
/// vanishes, or whose point lies at NDC's infinity, has none).
pub fn keypoint_points(
    batch: &super::rays::RayBatch,
    renders: &[RayRender],
    space: &Space,
) -> (Vec<Vec3>, Vec<Vec3>) {
    batch
        .keypoints
        .iter()
        .flatten()
        .filter_map(|&k| {
            let p = space.unwarp_point(renders.get(k)?.last().point?)?;
            p.is_finite().then(|| (p, batch.target[k]))
        })
        .unzip()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::field::small_hash_field;
    use crate::train::rays::RayBatch;

    #[test]
    fn keypoint_points_lie_on_their_world_rays_with_their_colours() {
        let camera = Pinhole::centred(40.0, 32, 24);
        let space = Space::ndc(&camera, 1.0);
        let pose = Affine3A::from_translation(glam::Vec3::new(0.1, -0.05, 0.2))
            * Affine3A::from_rotation_y(0.05);
        let pixels = [
            (3.0, 4.0),
            (16.0, 12.0),
            (30.0, 20.0),
            (8.0, 19.0),
            (25.0, 2.0),
        ];
        let world: Vec<Ray> = pixels
            .iter()
            .map(|(x, y)| ray_from_pixel(&camera, &pose, *x, *y))
            .collect();
        let target: Vec<Vec3> = (0..world.len())
            .map(|k| Vec3::new(0.1 * k as f32, 0.5, 1.0 - 0.2 * k as f32))
            .collect();
        let batch = RayBatch {
            view: vec![0; world.len()],
            d_cam: world.iter().map(|r| r.direction).collect(),
            rays: world.iter().map(|r| space.warp(*r)).collect(),
            world: world.clone(),
            target: target.clone(),
            keypoints: vec![[4, 0, 2], [1, 3, 0]],
        };
        let field = small_hash_field(3, 4, 2.0);
        let s = Sampling {
            coarse: 16,
            fine: 16,
            near: 0.0,
            far: 1.0,
            perturb: false,
        };
        let renders = render(Fields::new(&field, None), &batch.rays, s, 0);
        let (points, colours) = keypoint_points(&batch, &renders, &space);
        assert_eq!(points.len(), 6, "every keypoint ray has a point here");
        for (i, (p, c)) in points.iter().zip(&colours).enumerate() {
            let k = batch.keypoints[i / 3][i % 3];
            assert_eq!(*c, target[k], "point {i}: the colour of ray {k}");
            let (o, d) = (world[k].origin, world[k].direction.normalize_or_zero());
            let off = (*p - o) - (*p - o).dot(d) * d;
            assert!(
                off.length() < 1e-4 * (*p - o).length() && (*p - o).dot(d) > 0.0,
                "point {i} {p} is {} off world ray {k}",
                off.length()
            );
        }
    }
}
