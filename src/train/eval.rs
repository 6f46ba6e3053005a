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
