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

/// The camera-frame direction (z = 1) through pixel `(x, y)` (OpenCV pixel centres), the lens
/// distortion undone ([`Pinhole::normalised`], in `f64`).
pub fn camera_direction(camera: &Pinhole, x: f32, y: f32) -> Vec3 {
    if camera.is_distorted() {
        let p = camera.normalised(f64::from(x), f64::from(y));
        return Vec3::new(p.x as f32, p.y as f32, 1.0);
    }
    Vec3::new(
        (x - camera.cx as f32) / camera.fx as f32,
        (y - camera.cy as f32) / camera.fy as f32,
        1.0,
    )
}

/// The ray through pixel `(x, y)` (OpenCV pixel centres) of `camera` at `world_from_camera`.
pub fn ray_from_pixel(camera: &Pinhole, world_from_camera: &Affine3A, x: f32, y: f32) -> Ray {
    let d_cam = camera_direction(camera, x, y);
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

/// Gradients of [`ndc_ray`] with respect to the input ray's origin and direction, from the
/// gradients `d_origin`, `d_direction` of the NDC ray. (The shifted origin lies on `z = near`,
/// so the NDC direction's z, `2`, is a constant.)
#[expect(
    clippy::too_many_arguments,
    reason = "ndc_ray's parameters, then the two gradients"
)]
pub fn ndc_ray_backward(
    ray: Ray,
    fx: f32,
    fy: f32,
    width: f32,
    height: f32,
    near: f32,
    d_origin: Vec3,
    d_direction: Vec3,
) -> (Vec3, Vec3) {
    let (o, d) = (ray.origin, ray.direction);
    let s = (near - o.z) / d.z;
    let (ax, ay) = (2.0 * fx / width, 2.0 * fy / height);
    // The shifted origin p = o + s d, with p.z = near.
    let g_px = ax / near * (d_origin.x - d_direction.x);
    let g_py = ay / near * (d_origin.y - d_direction.y);
    let along = g_px * d.x + g_py * d.y;
    let g_o = Vec3::new(g_px, g_py, -along / d.z);
    let g_d = Vec3::new(
        ax * d_direction.x / d.z + g_px * s,
        ay * d_direction.y / d.z + g_py * s,
        -(ax * d_direction.x * d.x + ay * d_direction.y * d.y) / (d.z * d.z) - s / d.z * along,
    );
    (g_o, g_d)
}

/// Hierarchical (importance) sampling, nerf-pytorch's `sample_pdf`: `u.len()` distances drawn
/// from the piecewise-constant density that `weights` put on the bins between consecutive
/// `bin_edges` (`weights.len() + 1` edges). `u` in [0, 1) (evenly spaced values give the
/// deterministic variant). No gradient flows through the samples. The result is sorted when
/// `u` is.
pub fn sample_pdf(bin_edges: &[f32], weights: &[f32], u: &[f32]) -> Vec<f32> {
    let n = weights.len();
    debug_assert_eq!(bin_edges.len(), n + 1, "one more edge than weights");
    let w: Vec<f32> = weights.iter().map(|w| w.max(0.0) + 1e-5).collect();
    let total: f32 = w.iter().sum();
    let mut cdf = Vec::with_capacity(n + 1);
    cdf.push(0.0f32);
    let mut acc = 0.0;
    for wi in &w {
        acc += wi / total;
        cdf.push(acc.min(1.0));
    }
    u.iter()
        .map(|&ui| {
            // The bin b with cdf[b] <= u < cdf[b + 1].
            let b = cdf.partition_point(|c| *c <= ui).clamp(1, n) - 1;
            let span = cdf[b + 1] - cdf[b];
            let f = if span < 1e-5 {
                0.0
            } else {
                (ui - cdf[b]) / span
            };
            bin_edges[b] + f.clamp(0.0, 1.0) * (bin_edges[b + 1] - bin_edges[b])
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Through the pixel where a distorted lens images a point, the ray leads to that point;
    /// the lens ignored, it misses by pixels at the image's edge.
    #[test]
    fn camera_direction_undoes_the_lens_distortion() {
        let mut cam = Pinhole::centred(447.0, 504, 378);
        cam.distortion = vec![0.025, -0.01, 0.0005, -0.0003];
        let mut worst = 0.0f32;
        let mut ignored = 0.0f32;
        for (x, y) in [
            (0.5, 0.4),
            (-0.55, 0.41),
            (0.1, -0.2),
            (-0.3, -0.3),
            (0.0, 0.0),
        ] {
            let px = cam.pixel(glam::DVec2::new(x, y));
            let d = camera_direction(&cam, px.x as f32, px.y as f32);
            worst = worst.max((d - Vec3::new(x as f32, y as f32, 1.0)).length() * 447.0);
            let plain = Pinhole::centred(447.0, 504, 378);
            let d = camera_direction(&plain, px.x as f32, px.y as f32);
            ignored = ignored.max((d - Vec3::new(x as f32, y as f32, 1.0)).length() * 447.0);
        }
        assert!(worst < 1e-3, "off by {worst} px");
        assert!(ignored > 2.0, "the lens ignored, off by only {ignored} px");
    }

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

    #[test]
    fn ndc_backward_matches_finite_differences() {
        let (fx, fy, w, h, near) = (60.0f32, 55.0, 64.0, 48.0, 1.0);
        let ray = Ray {
            origin: Vec3::new(0.1, -0.2, 0.05),
            direction: Vec3::new(0.2, 0.1, 1.1),
        };
        let (w_o, w_d) = (Vec3::new(0.3, -0.6, 0.2), Vec3::new(-0.4, 0.7, 0.5));
        let loss = |r: Ray| {
            let n = ndc_ray(r, fx, fy, w, h, near);
            w_o.dot(n.origin) + w_d.dot(n.direction)
        };
        let (g_o, g_d) = ndc_ray_backward(ray, fx, fy, w, h, near, w_o, w_d);
        let eps = 1e-3;
        for k in 0..6 {
            let bump = |sign: f32| {
                let mut r = ray;
                if k < 3 {
                    r.origin[k] += sign * eps;
                } else {
                    r.direction[k - 3] += sign * eps;
                }
                loss(r)
            };
            let fd = (bump(1.0) - bump(-1.0)) / (2.0 * eps);
            let an = if k < 3 { g_o[k] } else { g_d[k - 3] };
            assert!(
                (fd - an).abs() < 1e-2 * (1.0 + fd.abs()),
                "component {k}: analytic {an} vs finite difference {fd}"
            );
        }
    }

    #[test]
    fn importance_samples_follow_the_weights() {
        let edges = [0.0, 1.0, 2.0, 3.0, 4.0];
        let weights = [0.0, 1.0, 0.0, 0.0];
        let u: Vec<f32> = (0..10).map(|i| (i as f32 + 0.5) / 10.0).collect();
        let t = sample_pdf(&edges, &weights, &u);
        assert!(t.iter().all(|v| (1.0..=2.0).contains(v)), "{t:?}");
        assert!(t.windows(2).all(|p| p[0] <= p[1]), "sorted: {t:?}");
        // Uniform weights give uniform samples.
        let t = sample_pdf(&edges, &[1.0; 4], &[0.125, 0.625]);
        assert!(
            (t[0] - 0.5).abs() < 1e-4 && (t[1] - 2.5).abs() < 1e-4,
            "{t:?}"
        );
    }
}
