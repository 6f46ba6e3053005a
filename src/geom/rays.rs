//! Rays from pixels, the NDC warp of forward-facing scenes, and stratified sampling
//! (DESIGN.md §3). Camera axes are OpenCV's (see [`crate::geom`]).

use glam::{Affine3A, Vec3};

use super::Pinhole;

/// A ray `o + t d` in the world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    /// Origin.
    pub origin: Vec3,
    /// Direction (not normalised: its camera-frame z is 1, so `t` is depth).
    pub direction: Vec3,
}

/// The ray through pixel `(x, y)` (OpenCV pixel centres) of `camera` at `world_from_camera`.
pub fn ray_from_pixel(camera: &Pinhole, world_from_camera: &Affine3A, x: f32, y: f32) -> Ray {
    let d_cam = Vec3::new(
        (x - camera.cx as f32) / camera.fx as f32,
        (y - camera.cy as f32) / camera.fy as f32,
        1.0,
    );
    Ray {
        origin: world_from_camera.translation.into(),
        direction: world_from_camera.transform_vector3(d_cam),
    }
}

/// NeRF's NDC warp for forward-facing scenes, in OpenCV axes (the camera looks along +z):
/// the origin is moved to the near plane `z = near`, then `x, y` are divided by depth and `z`
/// maps `[near, inf)` to `[-1, 1)`. `fx, fy, w, h` are the reference camera's. Equals
/// nerf-pytorch's `ndc_rays` with its y and z axes flipped.
pub fn ndc_ray(ray: Ray, fx: f32, fy: f32, width: f32, height: f32, near: f32) -> Ray {
    let (o, d) = (ray.origin, ray.direction);
    let t = (near - o.z) / d.z;
    let o = o + t * d;
    let (ax, ay) = (2.0 * fx / width, 2.0 * fy / height);
    let origin = Vec3::new(ax * o.x / o.z, ay * o.y / o.z, 1.0 - 2.0 * near / o.z);
    let direction = Vec3::new(
        ax * (d.x / d.z - o.x / o.z),
        ay * (d.y / d.z - o.y / o.z),
        2.0 * near / o.z,
    );
    Ray { origin, direction }
}

/// `n` stratified samples in `[near, far)`: one per equal bin, at `bin start + u_i * bin width`
/// with `u_i` in [0, 1) from the run's seeded RNG (0.5 for every bin gives the bin centres).
/// A missing `u_i` counts as 0.
pub fn stratified(near: f32, far: f32, n: usize, u: &[f32]) -> Vec<f32> {
    let width = (far - near) / n as f32;
    (0..n)
        .map(|i| near + width * (i as f32 + u.get(i).copied().unwrap_or(0.0)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_principal_point_ray_is_the_optical_axis() {
        let cam = Pinhole::centred(100.0, 64, 48);
        let pose = Affine3A::from_translation(Vec3::new(1.0, 2.0, 3.0));
        let r = ray_from_pixel(&cam, &pose, cam.cx as f32, cam.cy as f32);
        assert_eq!(r.origin, Vec3::new(1.0, 2.0, 3.0));
        assert!(r.direction.abs_diff_eq(Vec3::Z, 1e-6));
        // A pixel projects back onto its ray.
        let r = ray_from_pixel(&cam, &Affine3A::IDENTITY, 10.0, 40.0);
        let p = r.origin + 5.0 * r.direction;
        let (u, v) = (
            cam.fx as f32 * p.x / p.z + cam.cx as f32,
            cam.fy as f32 * p.y / p.z + cam.cy as f32,
        );
        assert!((u - 10.0).abs() < 1e-4 && (v - 40.0).abs() < 1e-4);
    }

    #[test]
    fn ndc_maps_depths_near_to_infinity_onto_minus_one_to_one() {
        let (fx, w, h, near) = (100.0, 64.0, 48.0, 1.0);
        let cam = Pinhole::centred(100.0, 64, 48);
        let r = ray_from_pixel(&cam, &Affine3A::IDENTITY, 3.0, 7.0);
        let n = ndc_ray(r, fx, fx, w, h, near);
        assert!(
            (n.origin.z + 1.0).abs() < 1e-6,
            "the near plane maps to z = -1"
        );
        // A world point at depth z on the ray maps to NDC z = 1 - 2 near / z, along the NDC ray.
        for depth in [2.0f32, 10.0, 1000.0] {
            let p = r.origin + depth * r.direction;
            let ndc = Vec3::new(
                2.0 * fx / w * p.x / p.z,
                2.0 * fx / h * p.y / p.z,
                1.0 - 2.0 * near / p.z,
            );
            let s = (ndc.z - n.origin.z) / n.direction.z;
            assert!(
                (n.origin + s * n.direction).abs_diff_eq(ndc, 1e-4),
                "depth {depth}"
            );
            assert!((0.0..=1.0).contains(&s));
        }
    }

    #[test]
    fn stratified_samples_stay_in_their_bins() {
        let t = stratified(2.0, 6.0, 4, &[0.0, 0.5, 0.99, 0.25]);
        assert_eq!(t, vec![2.0, 3.5, 4.99, 5.25]);
    }
}
