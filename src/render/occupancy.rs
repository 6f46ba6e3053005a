//! Empty space along a trained field's rays: how much of the sampling an occupancy grid
//! (instant-ngp's: a cell is skipped where the field's density is below a threshold) could
//! skip. `sanerf-bench empty-space RUN` reports it for a run.

use glam::Vec3;

use super::batch::Pass;
use crate::nn::field::Field;
use crate::rng::hash_unit;

/// A `res^3` grid over the box `[lo, hi]` holding, per cell, the largest density that the
/// field gave at its probe points.
#[derive(Debug, Clone, PartialEq)]
pub struct OccupancyGrid {
    lo: Vec3,
    cell: Vec3,
    res: usize,
    max_sigma: Vec<f32>,
}

impl OccupancyGrid {
    /// Probes `field` at `probes` jittered points in each cell (hashed from `seed`).
    ///
    /// # Panics
    /// When `res` or `probes` is 0.
    pub fn from_field(
        field: &Field,
        (lo, hi): (Vec3, Vec3),
        res: usize,
        probes: usize,
        seed: u64,
    ) -> Self {
        assert!(res > 0 && probes > 0, "an empty grid");
        let cell = (hi - lo) / res as f32;
        let cells = res * res * res;
        let mut max_sigma = vec![f32::NEG_INFINITY; cells];
        for k in 0..probes as u64 {
            let points: Vec<Vec3> = (0..cells)
                .map(|i| {
                    let u = |axis: u64| hash_unit(seed, i as u64, 3 * k + axis);
                    let (x, y, z) = (i % res, (i / res) % res, i / (res * res));
                    lo + cell * Vec3::new(x as f32 + u(0), y as f32 + u(1), z as f32 + u(2))
                })
                .collect();
            for (m, s) in max_sigma.iter_mut().zip(field.forward(&points).sigma) {
                *m = m.max(s);
            }
        }
        Self {
            lo,
            cell,
            res,
            max_sigma,
        }
    }

    /// The index of the cell holding `p` (points outside the box: the nearest cell).
    pub fn cell_of(&self, p: Vec3) -> usize {
        let q = ((p - self.lo) / self.cell).floor();
        let c = |v: f32| (v.max(0.0) as usize).min(self.res - 1);
        (c(q.z) * self.res + c(q.y)) * self.res + c(q.x)
    }

    /// Whether the cell holding `p` had a density above `sigma`.
    pub fn occupied(&self, p: Vec3, sigma: f32) -> bool {
        self.max_sigma[self.cell_of(p)] > sigma
    }

    /// The fraction of cells with a density above `sigma`.
    pub fn occupied_fraction(&self, sigma: f32) -> f64 {
        let n = self.max_sigma.iter().filter(|s| **s > sigma).count();
        n as f64 / self.max_sigma.len() as f64
    }
}

/// What could be skipped of one pass's samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Sparsity {
    /// Samples.
    pub samples: usize,
    /// Samples whose opacity `1 - exp(-sigma delta)` is below the threshold.
    pub transparent: usize,
    /// Samples whose transmittance (before them) is below the threshold: hidden by the
    /// samples in front.
    pub occluded: usize,
    /// Samples that are either.
    pub either: usize,
}

impl std::ops::AddAssign for Sparsity {
    fn add_assign(&mut self, o: Self) {
        self.samples += o.samples;
        self.transparent += o.transparent;
        self.occluded += o.occluded;
        self.either += o.either;
    }
}

/// Counts the samples of `pass` whose opacity is below `alpha_min` and those whose
/// transmittance (the composite's) is below `transmittance_min`.
pub fn sparsity(pass: &Pass, alpha_min: f32, transmittance_min: f32) -> Sparsity {
    let mut s = Sparsity::default();
    for ((sigma, delta), tr) in pass
        .sigma
        .iter()
        .zip(&pass.delta)
        .zip(&pass.out.transmittance)
    {
        let alpha = 1.0 - (-sigma * delta).exp();
        let (t, o) = (alpha < alpha_min, *tr < transmittance_min);
        s.samples += 1;
        s.transparent += usize::from(t);
        s.occluded += usize::from(o);
        s.either += usize::from(t || o);
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::field::FieldConfig;
    use crate::render::volume::composite;

    #[test]
    fn sparsity_counts_clear_and_hidden_samples() {
        // Clear, clear, a wall (opacity 1 - e^-20), then two samples behind it.
        let (t, delta) = (vec![0.1, 0.2, 0.3, 0.4, 0.5], vec![0.1; 5]);
        let sigma = vec![0.0, 0.001, 200.0, 5.0, 0.0];
        let rgb = vec![Vec3::ZERO; 5];
        let pass = Pass {
            out: composite(&sigma, &rgb, &t, &delta),
            t,
            delta,
            sigma,
            rgb,
            point: None,
            reused: Vec::new(),
            enc: Vec::new(),
        };
        let s = sparsity(&pass, 1e-3, 1e-3);
        assert_eq!(
            s,
            Sparsity {
                samples: 5,
                transparent: 3,
                occluded: 2,
                either: 4
            }
        );
    }

    #[test]
    fn the_grid_holds_each_cells_largest_probe() {
        let mut rng = crate::rng::SplitMix64::new(3);
        let mut field = Field::new(FieldConfig::hashgrid(), &mut || rng.unit());
        // A field whose density varies from cell to cell (at its start it is flat).
        for p in field.params_mut() {
            p.iter_mut().for_each(|v| *v = (rng.unit() - 0.5) * 0.2);
        }
        let (lo, hi) = (Vec3::splat(-1.0), Vec3::splat(1.0));
        let grid = OccupancyGrid::from_field(&field, (lo, hi), 4, 3, 7);
        assert_eq!(grid.cell_of(lo), 0);
        assert_eq!(grid.cell_of(hi), 63);
        assert_eq!(grid.cell_of(Vec3::new(-0.9, -0.9, 0.6)), 48);
        assert_eq!(grid.cell_of(Vec3::splat(-5.0)), 0);
        // Each cell holds the largest density at its probes, which lie inside it.
        let mut best = Vec::new();
        for i in 0..64usize {
            let probes: Vec<Vec3> = (0..3u64)
                .map(|k| {
                    let u = |axis: u64| hash_unit(7, i as u64, 3 * k + axis);
                    let (x, y, z) = (i % 4, (i / 4) % 4, i / 16);
                    lo + grid.cell * Vec3::new(x as f32 + u(0), y as f32 + u(1), z as f32 + u(2))
                })
                .collect();
            assert!(probes.iter().all(|p| grid.cell_of(*p) == i));
            let sigma = field.forward(&probes).sigma;
            best.push(sigma.iter().copied().fold(f32::NEG_INFINITY, f32::max));
            assert_eq!(grid.max_sigma[i], best[i], "cell {i}: {sigma:?}");
            assert!(
                grid.occupied(probes[0], best[i] * 0.999) && !grid.occupied(probes[0], best[i])
            );
        }
        let mut sorted = best.clone();
        sorted.sort_by(f32::total_cmp);
        assert!(sorted[0] < sorted[63], "a flat field: {sorted:?}");
        let above = best.iter().filter(|b| **b > sorted[32]).count();
        assert!((grid.occupied_fraction(sorted[32]) - above as f64 / 64.0).abs() < 1e-12);
    }
}
