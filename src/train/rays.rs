//! A step's rays (DESIGN.md §3, the paper's code): `rays_per_image` random pixels from each
//! of the triplet's three images, plus the rays through up to `keypoints` of its
//! correspondences in all three images, whose ground-truth colours are bilinear samples.
//! Forward-facing scenes are warped to NDC in the reference camera's frame.

use glam::{Affine3A, Vec3};

use crate::geom::Pinhole;
use crate::geom::rays::{Ray, camera_direction, ndc_ray, ndc_ray_backward, ray_from_pixel};
use crate::rng::SplitMix64;

/// An RGB image as `f32` in [0, 1], row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageF32 {
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// `width * height` colours.
    pub rgb: Vec<Vec3>,
}

impl ImageF32 {
    /// From 8-bit RGB.
    pub fn from_rgb8(width: usize, height: usize, rgb: &[u8]) -> Self {
        Self {
            width,
            height,
            rgb: rgb
                .chunks_exact(3)
                .map(|c| Vec3::new(f32::from(c[0]), f32::from(c[1]), f32::from(c[2])) / 255.0)
                .collect(),
        }
    }

    /// The colour at integer pixel `(x, y)`.
    pub fn at(&self, x: usize, y: usize) -> Vec3 {
        self.rgb[y * self.width + x]
    }

    /// Bilinear colour at `(x, y)` in OpenCV pixel coordinates (pixel centres at integers),
    /// clamped to the image.
    pub fn bilinear(&self, x: f32, y: f32) -> Vec3 {
        let x = x.clamp(0.0, (self.width - 1) as f32);
        let y = y.clamp(0.0, (self.height - 1) as f32);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let top = self.at(x0, y0) * (1.0 - fx) + self.at(x1, y0) * fx;
        let bottom = self.at(x0, y1) * (1.0 - fx) + self.at(x1, y1) * fx;
        top * (1.0 - fy) + bottom * fy
    }
}

/// How rays are warped before rendering.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Space {
    /// World (reference-camera) coordinates.
    Metric,
    /// NDC of the reference camera, near plane `near`.
    Ndc {
        /// Reference focal length x.
        fx: f32,
        /// Reference focal length y.
        fy: f32,
        /// Reference width.
        width: f32,
        /// Reference height.
        height: f32,
        /// Near plane.
        near: f32,
    },
}

impl Space {
    /// NDC of `camera` (the reference camera) with its near plane at `near`.
    pub fn ndc(camera: &Pinhole, near: f32) -> Self {
        Self::Ndc {
            fx: camera.fx as f32,
            fy: camera.fy as f32,
            width: camera.width as f32,
            height: camera.height as f32,
            near,
        }
    }

    /// The ray to render.
    pub fn warp(&self, r: Ray) -> Ray {
        match *self {
            Self::Metric => r,
            Self::Ndc {
                fx,
                fy,
                width,
                height,
                near,
            } => ndc_ray(r, fx, fy, width, height, near),
        }
    }

    /// The world point of a point in the warped space: the inverse of NDC's point map
    /// `(ax x / z, ay y / z, 1 - 2 near / z)`. `None` at or beyond infinity (`z' >= 1`).
    pub fn unwarp_point(&self, p: Vec3) -> Option<Vec3> {
        match *self {
            Self::Metric => Some(p),
            Self::Ndc {
                fx,
                fy,
                width,
                height,
                near,
            } => {
                if p.z >= 1.0 - 1e-6 {
                    return None;
                }
                let z = 2.0 * near / (1.0 - p.z);
                let (ax, ay) = (2.0 * fx / width, 2.0 * fy / height);
                Some(Vec3::new(p.x * z / ax, p.y * z / ay, z))
            }
        }
    }

    /// Gradients with respect to the world ray from those of the warped one.
    pub fn unwarp_grad(&self, r: Ray, d_origin: Vec3, d_direction: Vec3) -> (Vec3, Vec3) {
        match *self {
            Self::Metric => (d_origin, d_direction),
            Self::Ndc {
                fx,
                fy,
                width,
                height,
                near,
            } => ndc_ray_backward(r, fx, fy, width, height, near, d_origin, d_direction),
        }
    }
}

/// One triplet view as the batch sees it.
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    /// The image.
    pub image: &'a ImageF32,
    /// Its intrinsics.
    pub camera: &'a Pinhole,
    /// Its current world_from_camera.
    pub pose: Affine3A,
}

/// A step's rays.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RayBatch {
    /// Which triplet view (0 anchor, 1, 2) each ray comes from.
    pub view: Vec<u8>,
    /// Camera-frame direction of each ray (z = 1).
    pub d_cam: Vec<Vec3>,
    /// World-frame rays.
    pub world: Vec<Ray>,
    /// The rays to render (warped).
    pub rays: Vec<Ray>,
    /// Ground-truth colours.
    pub target: Vec<Vec3>,
    /// For each correspondence used, its three rays.
    pub keypoints: Vec<[usize; 3]>,
}

impl RayBatch {
    fn push(&mut self, view: u8, v: &View<'_>, x: f32, y: f32, target: Vec3, space: &Space) {
        let d_cam = camera_direction(v.camera, x, y);
        let world = ray_from_pixel(v.camera, &v.pose, x, y);
        self.view.push(view);
        self.d_cam.push(d_cam);
        self.rays.push(space.warp(world));
        self.world.push(world);
        self.target.push(target);
    }
}

/// Draws the batch: `per_image` random pixels per view, then up to `keypoints` of
/// `correspondences` (pixel positions in the three views), drawn without replacement.
pub fn draw_batch(
    views: [View<'_>; 3],
    correspondences: &[[[f32; 2]; 3]],
    per_image: usize,
    keypoints: usize,
    space: &Space,
    rng: &mut SplitMix64,
) -> RayBatch {
    let mut b = RayBatch::default();
    for (k, v) in views.iter().enumerate() {
        for _ in 0..per_image {
            let x = rng.below(v.image.width);
            let y = rng.below(v.image.height);
            b.push(k as u8, v, x as f32, y as f32, v.image.at(x, y), space);
        }
    }
    let mut order: Vec<usize> = (0..correspondences.len()).collect();
    let take = keypoints.min(order.len());
    for i in 0..take {
        let j = i + rng.below(order.len() - i);
        order.swap(i, j);
    }
    for &c in &order[..take] {
        let first = b.rays.len();
        for (k, v) in views.iter().enumerate() {
            let [x, y] = correspondences[c][k];
            b.push(k as u8, v, x, y, v.image.bilinear(x, y), space);
        }
        b.keypoints.push([first, first + 1, first + 2]);
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_interpolates_between_pixel_centres() {
        let img = ImageF32 {
            width: 2,
            height: 2,
            rgb: vec![Vec3::ZERO, Vec3::ONE, Vec3::ZERO, Vec3::ONE],
        };
        assert_eq!(img.bilinear(0.0, 0.0), Vec3::ZERO);
        assert!((img.bilinear(0.25, 0.5) - Vec3::splat(0.25)).length() < 1e-6);
        assert_eq!(img.bilinear(5.0, -3.0), Vec3::ONE);
    }

    /// Points along a warped ray map back onto the world ray, in order of depth; the warped
    /// origin maps to the near plane, and `z' = 1` to no point.
    #[test]
    fn ndc_points_unwarp_onto_the_world_ray() {
        let space = Space::ndc(&Pinhole::centred(50.0, 64, 48), 1.0);
        let world = Ray {
            origin: Vec3::new(0.2, -0.1, 0.05),
            direction: Vec3::new(0.1, 0.05, 1.0),
        };
        let ndc = space.warp(world);
        let mut last_z = 0.0;
        for t in [0.0, 0.3, 0.6, 0.9, 0.99] {
            let p = space.unwarp_point(ndc.origin + t * ndc.direction).unwrap();
            let off_ray = (p - world.origin).cross(world.direction).length();
            assert!(off_ray < 1e-4 * p.z, "t' {t}: {p} is {off_ray} off the ray");
            assert!(p.z > last_z, "t' {t}: depth {} after {last_z}", p.z);
            last_z = p.z;
        }
        let near = space.unwarp_point(ndc.origin).unwrap();
        assert!((near.z - 1.0).abs() < 1e-5, "origin maps to z = {}", near.z);
        assert_eq!(space.unwarp_point(ndc.origin + ndc.direction), None);
    }

    #[test]
    fn keypoint_rays_meet_at_the_point_they_see() {
        // Two cameras see a world point; its correspondence rays pass through it.
        let cam = Pinhole::centred(50.0, 64, 48);
        let img = ImageF32 {
            width: 64,
            height: 48,
            rgb: vec![Vec3::splat(0.5); 64 * 48],
        };
        let poses = [
            Affine3A::IDENTITY,
            Affine3A::from_translation(Vec3::new(0.3, 0.0, 0.0)),
            Affine3A::from_translation(Vec3::new(0.0, -0.2, 0.1)),
        ];
        let p = Vec3::new(0.2, 0.1, 3.0);
        let project = |pose: &Affine3A| {
            let q = pose.inverse().transform_point3(p);
            [
                cam.fx as f32 * q.x / q.z + cam.cx as f32,
                cam.fy as f32 * q.y / q.z + cam.cy as f32,
            ]
        };
        let corr = [[project(&poses[0]), project(&poses[1]), project(&poses[2])]];
        let views = poses.map(|pose| View {
            image: &img,
            camera: &cam,
            pose,
        });
        let b = draw_batch(views, &corr, 4, 20, &Space::Metric, &mut SplitMix64::new(3));
        assert_eq!(b.rays.len(), 3 * 4 + 3);
        assert_eq!(b.keypoints, vec![[12, 13, 14]]);
        for &r in &b.keypoints[0] {
            let ray = b.world[r];
            let s = (p.z - ray.origin.z) / ray.direction.z;
            assert!((ray.origin + s * ray.direction - p).length() < 1e-4);
        }
    }
}
