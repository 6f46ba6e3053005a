//! Evaluation renders: a whole view at a given pose, with unjittered samples.

use glam::{Affine3A, Vec3};

use super::rays::Space;
use crate::geom::Pinhole;
use crate::geom::rays::{Ray, ray_from_pixel};
use crate::render::batch::{Fields, Sampling, render};

/// The colours of every pixel of `camera` at `pose`, row-major.
pub fn render_view(
    fields: Fields<'_>,
    camera: &Pinhole,
    pose: &Affine3A,
    space: &Space,
    sampling: Sampling,
) -> Vec<Vec3> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let rays: Vec<Ray> = (0..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .map(|(x, y)| space.warp(ray_from_pixel(camera, pose, x as f32, y as f32)))
        .collect();
    let s = Sampling {
        perturb: false,
        ..sampling
    };
    render(fields, &rays, s, 0)
        .iter()
        .map(|r| r.last().out.rgb.clamp(Vec3::ZERO, Vec3::ONE))
        .collect()
}
