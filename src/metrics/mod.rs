//! Image metrics of the evaluation protocol (DESIGN.md §4): pure math, no ECS, no IO.
//!
//! - [`psnr`]: on values in [0, 1].
//! - [`ssim`]: Wang et al. with an 11x11 Gaussian window (sigma 1.5), population
//!   covariance, K1 0.01, K2 0.03, data range 1, mean over the channels, borders of
//!   radius 5 cropped after filtering with reflected edges. This equals
//!   `skimage.metrics.structural_similarity(gaussian_weights=True, sigma=1.5,
//!   use_sample_covariance=False, data_range=1, channel_axis=-1)`; `tests/metrics.rs`
//!   checks both against values made by `shared/baselines/metrics_check.py`.

/// An image of `f64` values in [0, 1], row-major, channels interleaved.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageF {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Channels per pixel.
    pub channels: usize,
    /// `width * height * channels` values.
    pub data: Vec<f64>,
}

impl ImageF {
    /// An 8-bit image scaled to [0, 1].
    pub fn from_u8(width: usize, height: usize, channels: usize, data: &[u8]) -> Self {
        Self {
            width,
            height,
            channels,
            data: data.iter().map(|&v| f64::from(v) / 255.0).collect(),
        }
    }

    /// An RGB image from `f32` colours, one per pixel, row-major.
    pub fn from_rgb(width: usize, height: usize, rgb: &[glam::Vec3]) -> Self {
        Self {
            width,
            height,
            channels: 3,
            data: rgb
                .iter()
                .flat_map(|c| c.to_array().map(f64::from))
                .collect(),
        }
    }
}

/// Window radius of [`ssim`]: `int(3.5 * sigma + 0.5)` as scikit-image truncates the Gaussian.
const SSIM_RADIUS: usize = 5;
/// Gaussian sigma of [`ssim`], pixels.
const SSIM_SIGMA: f64 = 1.5;
const SSIM_K1: f64 = 0.01;
const SSIM_K2: f64 = 0.03;

/// Peak signal-to-noise ratio in dB of two images with values in [0, 1]; infinite when equal.
///
/// # Panics
/// When the lengths differ.
pub fn psnr(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "psnr of images of different sizes");
    let mse = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>() / a.len().max(1) as f64;
    -10.0 * mse.log10()
}

/// Normalised 1-D Gaussian weights of radius [`SSIM_RADIUS`].
fn gaussian() -> [f64; 2 * SSIM_RADIUS + 1] {
    let mut g = [0.0; 2 * SSIM_RADIUS + 1];
    for (i, w) in g.iter_mut().enumerate() {
        let x = i as f64 - SSIM_RADIUS as f64;
        *w = (-0.5 * (x / SSIM_SIGMA).powi(2)).exp();
    }
    let sum: f64 = g.iter().sum();
    g.iter_mut().for_each(|w| *w /= sum);
    g
}

/// scipy.ndimage's `reflect` mode: `d c b a | a b c d | d c b a`.
fn reflect(i: isize, n: usize) -> usize {
    let n = n as isize;
    let period = 2 * n;
    let m = i.rem_euclid(period);
    (if m < n { m } else { period - m - 1 }) as usize
}

/// Separable Gaussian filtering of one plane (`w` x `h`), reflected edges.
fn filter(plane: &[f64], w: usize, h: usize, g: &[f64]) -> Vec<f64> {
    let r = SSIM_RADIUS as isize;
    let mut rows = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            rows[y * w + x] = g
                .iter()
                .enumerate()
                .map(|(k, gk)| gk * plane[y * w + reflect(x as isize + k as isize - r, w)])
                .sum();
        }
    }
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            out[y * w + x] = g
                .iter()
                .enumerate()
                .map(|(k, gk)| gk * rows[reflect(y as isize + k as isize - r, h) * w + x])
                .sum();
        }
    }
    out
}

/// Structural similarity of two images of the same shape, with the settings of the module doc.
///
/// # Panics
/// When the shapes differ or the image is smaller than the 11x11 window.
pub fn ssim(a: &ImageF, b: &ImageF) -> f64 {
    assert_eq!(
        (a.width, a.height, a.channels),
        (b.width, b.height, b.channels),
        "ssim of images of different shapes"
    );
    let (w, h, c) = (a.width, a.height, a.channels);
    assert!(
        w > 2 * SSIM_RADIUS && h > 2 * SSIM_RADIUS,
        "ssim needs images larger than its 11x11 window"
    );
    let g = gaussian();
    let (c1, c2) = (SSIM_K1 * SSIM_K1, SSIM_K2 * SSIM_K2);
    let mut total = 0.0;
    for ch in 0..c {
        let plane =
            |img: &ImageF| -> Vec<f64> { (0..w * h).map(|p| img.data[p * c + ch]).collect() };
        let (x, y) = (plane(a), plane(b));
        let product =
            |p: &[f64], q: &[f64]| -> Vec<f64> { p.iter().zip(q).map(|(u, v)| u * v).collect() };
        let (mx, my) = (filter(&x, w, h, &g), filter(&y, w, h, &g));
        let (sxx, syy, sxy) = (
            filter(&product(&x, &x), w, h, &g),
            filter(&product(&y, &y), w, h, &g),
            filter(&product(&x, &y), w, h, &g),
        );
        let mut sum = 0.0;
        let mut count = 0usize;
        for py in SSIM_RADIUS..h - SSIM_RADIUS {
            for px in SSIM_RADIUS..w - SSIM_RADIUS {
                let i = py * w + px;
                let (ux, uy) = (mx[i], my[i]);
                let (vx, vy, cxy) = (sxx[i] - ux * ux, syy[i] - uy * uy, sxy[i] - ux * uy);
                sum += ((2.0 * ux * uy + c1) * (2.0 * cxy + c2))
                    / ((ux * ux + uy * uy + c1) * (vx + vy + c2));
                count += 1;
            }
        }
        total += sum / count as f64;
    }
    total / c as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reflect_matches_scipy() {
        let got: Vec<usize> = (-4..8).map(|i| reflect(i, 4)).collect();
        assert_eq!(got, vec![3, 2, 1, 0, 0, 1, 2, 3, 3, 2, 1, 0]);
    }

    #[test]
    fn identical_images_score_one_and_infinity() {
        let img = ImageF {
            width: 16,
            height: 12,
            channels: 1,
            data: (0..192).map(|i| (i % 7) as f64 / 7.0).collect(),
        };
        assert!((ssim(&img, &img) - 1.0).abs() < 1e-12);
        assert!(psnr(&img.data, &img.data).is_infinite());
    }
}
