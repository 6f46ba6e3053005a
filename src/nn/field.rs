//! Radiance fields: a point `x` to a density `sigma >= 0` and a colour in [0, 1]^3
//! (no view directions, as the paper's code). Two kinds (DESIGN.md §3):
//! - `mlp`, the paper code's field: positional encoding (10 frequencies, with the input),
//!   8 ReLU layers of 256 with the input concatenated after the fifth, a linear head to 4;
//!   density ReLU, colour sigmoid.
//! - `hashgrid`, the CPU default: a hash encoding of `x` in the scene's box, 2 ReLU layers
//!   of 64, a linear head to 4; density `exp` (clamped at e^15, instant-ngp's), colour sigmoid.
//!
//! The backward pass recomputes the forward of its batch (activation checkpointing), so that
//! memory stays at one batch's activations whatever the number of rays. It returns the
//! gradient with respect to the points, which carries the pose gradient, and the parameters'.

use glam::Vec3;
use serde::{Deserialize, Serialize};

use super::hash_grid::{HashGrid, HashGridConfig};
use super::layers::{
    Dense, positional_encoding, positional_encoding_backward, relu, relu_backward,
};

/// Which field.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum FieldKind {
    /// The paper code's 8x256 MLP with positional encoding.
    Mlp,
    /// Hash encoding and a small MLP (the CPU default).
    #[default]
    Hashgrid,
}

/// The shape of a field.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct FieldConfig {
    /// Which field.
    pub kind: FieldKind,
    /// Hidden width (mlp 256, hashgrid 64).
    pub hidden: usize,
    /// Hidden layers (mlp 8, hashgrid 2).
    pub depth: usize,
    /// Positional-encoding frequencies (mlp).
    pub frequencies: usize,
    /// The hash encoding (hashgrid).
    pub hash: HashGridConfig,
    /// The scene box that the hash encoding spans: min corner.
    pub box_min: [f32; 3],
    /// Max corner.
    pub box_max: [f32; 3],
}

impl Default for FieldConfig {
    fn default() -> Self {
        Self::hashgrid()
    }
}

impl FieldConfig {
    /// The CPU default: hash grid, 2 x 64, the NDC box.
    pub fn hashgrid() -> Self {
        Self {
            kind: FieldKind::Hashgrid,
            hidden: 64,
            depth: 2,
            frequencies: 10,
            hash: HashGridConfig::default(),
            box_min: [-1.5, -1.5, -1.0],
            box_max: [1.5, 1.5, 1.0],
        }
    }

    /// The paper code's MLP.
    pub fn mlp() -> Self {
        Self {
            kind: FieldKind::Mlp,
            hidden: 256,
            depth: 8,
            ..Self::hashgrid()
        }
    }
}

/// A field's parameters.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Field {
    /// Its shape.
    pub config: FieldConfig,
    /// The hash encoding (hashgrid only).
    pub grid: Option<HashGrid>,
    /// Hidden layers then the head.
    pub layers: Vec<Dense>,
}

/// What a field gives for a batch of points.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FieldOutput {
    /// Densities.
    pub sigma: Vec<f32>,
    /// Colours.
    pub rgb: Vec<Vec3>,
}

/// The gradient of one batch: parameters (as [`Field::params_mut`] orders them, the hash
/// table excluded) and points; `d_enc` is kept for [`Field::accumulate`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct BatchGrad {
    /// Dense layers' gradients, weight then bias per layer.
    pub dense: Vec<Vec<f32>>,
    /// The encoding's gradient (hashgrid), `points * width`.
    pub d_enc: Vec<f32>,
    /// With respect to each point.
    pub d_points: Vec<Vec3>,
}

/// What a backward pass forms.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wanted {
    /// The points' gradient alone (pose refinement against a frozen field).
    Points,
    /// The parameters' gradients and the points'.
    All,
    /// The parameters' gradients, and the points' unless the hash grid gives them: those come
    /// from [`Field::accumulate_with_points`], with the table's gradient, from one lookup of
    /// each sample's corners.
    Deferred,
    /// The parameters' gradients alone (a proposal field, whose loss does not reach the poses).
    Params,
}

const SKIP_AFTER: usize = 4;
const SIGMA_LOG_CAP: f32 = 15.0;

fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + (-v).exp())
}

/// A forward pass's activations: the encoding, each layer's input (kept when asked; the first
/// is the encoding) and the head's raw output. A hidden layer's ReLU is differentiated from
/// its output, the next layer's input (`relu(x) > 0` exactly where `x > 0`).
struct Tape {
    enc: Vec<f32>,
    inputs: Vec<Vec<f32>>,
    raw: Vec<f32>,
}

impl Field {
    /// A field with Xavier-uniform layers and a uniform hash table, from `uniform` in [0, 1).
    pub fn new(config: FieldConfig, uniform: &mut impl FnMut() -> f32) -> Self {
        let grid =
            (config.kind == FieldKind::Hashgrid).then(|| HashGrid::new(config.hash, uniform));
        let enc_width = match &grid {
            Some(g) => g.width(),
            None => 3 * (1 + 2 * config.frequencies),
        };
        let mut layers = Vec::with_capacity(config.depth + 1);
        let mut inputs = enc_width;
        for i in 0..config.depth {
            layers.push(Dense::xavier(inputs, config.hidden, uniform));
            inputs = config.hidden
                + if Self::skips(&config, i) {
                    enc_width
                } else {
                    0
                };
        }
        layers.push(Dense::xavier(inputs, 4, uniform));
        Self {
            config,
            grid,
            layers,
        }
    }

    fn skips(config: &FieldConfig, layer: usize) -> bool {
        config.kind == FieldKind::Mlp && layer == SKIP_AFTER && layer + 1 < config.depth
    }

    fn to_box(&self, p: Vec3) -> Vec3 {
        (p - Vec3::from(self.config.box_min)) / self.box_size()
    }

    /// The box's size, by which a gradient in the box's unit coordinates is divided to give
    /// one in `x`.
    fn box_size(&self) -> Vec3 {
        Vec3::from(self.config.box_max) - Vec3::from(self.config.box_min)
    }

    fn encode(&self, points: &[Vec3]) -> Vec<f32> {
        match &self.grid {
            Some(g) => {
                let unit: Vec<Vec3> = points.iter().map(|p| self.to_box(*p)).collect();
                g.forward(&unit)
            }
            None => {
                let flat: Vec<f32> = points.iter().flat_map(|p| p.to_array()).collect();
                positional_encoding(&flat, 3, self.config.frequencies)
            }
        }
    }

    /// The layers from `enc`, the encoding of `points`.
    fn run(&self, points: &[Vec3], enc: Vec<f32>, keep: bool) -> Tape {
        let n = points.len();
        let depth = self.layers.len() - 1;
        let mut tape = Tape {
            enc: Vec::new(),
            inputs: Vec::new(),
            raw: Vec::new(),
        };
        // The layers' input: the encoding itself (not a copy of it) until the first layer.
        let mut h: Option<Vec<f32>> = None;
        for (i, layer) in self.layers.iter().enumerate() {
            let y = layer.forward(h.as_deref().unwrap_or(&enc));
            if keep {
                tape.inputs.push(h.take().unwrap_or_else(|| enc.clone()));
            }
            if i == depth {
                tape.raw = y;
                break;
            }
            let mut next = relu(&y);
            if Self::skips(&self.config, i) {
                let (w, e) = (self.config.hidden, enc.len() / n.max(1));
                let mut cat = Vec::with_capacity(n * (w + e));
                for (hr, er) in next.chunks_exact(w).zip(enc.chunks_exact(e)) {
                    cat.extend_from_slice(er);
                    cat.extend_from_slice(hr);
                }
                next = cat;
            }
            h = Some(next);
        }
        tape.enc = enc;
        tape
    }

    fn density(&self, raw: f32) -> f32 {
        match self.config.kind {
            FieldKind::Mlp => raw.max(0.0),
            FieldKind::Hashgrid => raw.min(SIGMA_LOG_CAP).exp(),
        }
    }

    fn density_grad(&self, raw: f32) -> f32 {
        match self.config.kind {
            FieldKind::Mlp => f32::from(u8::from(raw > 0.0)),
            FieldKind::Hashgrid if raw < SIGMA_LOG_CAP => raw.exp(),
            FieldKind::Hashgrid => 0.0,
        }
    }

    /// Densities and colours at `points`.
    pub fn forward(&self, points: &[Vec3]) -> FieldOutput {
        self.forward_encoded(points, false).0
    }

    /// As [`Field::forward`], and with `keep` what [`Field::backward_encoded`] reuses, a row
    /// of floats a point: the hash encoding (hashgrid: most of its forward cost), or every
    /// layer's input and the head's output (mlp: its layers are its cost; 2178 floats a point
    /// with the paper's 8 x 256), so that the backward pass does not run the forward again.
    pub fn forward_encoded(&self, points: &[Vec3], keep: bool) -> (FieldOutput, Vec<f32>) {
        let tape = self.run(points, self.encode(points), keep && self.keeps_layers());
        let mut out = FieldOutput {
            sigma: Vec::with_capacity(points.len()),
            rgb: Vec::with_capacity(points.len()),
        };
        for r in tape.raw.chunks_exact(4) {
            out.sigma.push(self.density(r[0]));
            out.rgb
                .push(Vec3::new(sigmoid(r[1]), sigmoid(r[2]), sigmoid(r[3])));
        }
        let kept = match (keep, self.keeps_layers()) {
            (false, _) => Vec::new(),
            (true, true) => self.pack(&tape, points.len()),
            (true, false) => tape.enc,
        };
        (out, kept)
    }

    /// Whether a forward pass asked to keep its activations keeps every layer's input, not
    /// only the encoding: the MLP field, whose layers are most of its cost (a quarter of a
    /// training step's multiply-adds would recompute them), where the hash-grid field's
    /// encoding is most of its cost and its layers are cheap to recompute.
    fn keeps_layers(&self) -> bool {
        self.grid.is_none()
    }

    /// Floats a sample that [`Field::pack`] keeps: every layer's input, then the raw head.
    fn packed_width(&self) -> usize {
        self.layers.iter().map(|l| l.inputs).sum::<usize>() + 4
    }

    /// The tape's layer inputs and raw output, sample by sample (rows of `packed_width`), so
    /// that a batch's rows split per ray and join again as the encoding's do.
    fn pack(&self, tape: &Tape, n: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(n * self.packed_width());
        for j in 0..n {
            for (m, l) in tape.inputs.iter().zip(&self.layers) {
                out.extend_from_slice(&m[j * l.inputs..(j + 1) * l.inputs]);
            }
            out.extend_from_slice(&tape.raw[j * 4..(j + 1) * 4]);
        }
        out
    }

    /// The tape that [`Field::pack`] packed, for `n` samples.
    fn unpack(&self, packed: &[f32], n: usize) -> Tape {
        let width = self.packed_width();
        let mut inputs: Vec<Vec<f32>> = self
            .layers
            .iter()
            .map(|l| Vec::with_capacity(n * l.inputs))
            .collect();
        let mut raw = Vec::with_capacity(n * 4);
        for row in packed.chunks_exact(width) {
            let mut at = 0;
            for (m, l) in inputs.iter_mut().zip(&self.layers) {
                m.extend_from_slice(&row[at..at + l.inputs]);
                at += l.inputs;
            }
            raw.extend_from_slice(&row[at..at + 4]);
        }
        Tape {
            enc: inputs[0].clone(),
            inputs,
            raw,
        }
    }

    /// The gradient of a batch from `d_sigma` and `d_rgb` at `points` (recomputing the forward).
    pub fn backward(&self, points: &[Vec3], d_sigma: &[f32], d_rgb: &[Vec3]) -> BatchGrad {
        self.backward_encoded(points, Vec::new(), d_sigma, d_rgb, Wanted::All)
    }

    /// The backward pass from `enc`, what [`Field::forward_encoded`] kept of the points'
    /// forward pass (empty: recomputed; the same gradients, bit for bit); what it forms as `wanted` says (with [`Wanted::Points`], `dense`
    /// and `d_enc` come back empty: pose refinement against a frozen field needs none; with
    /// [`Wanted::Deferred`], a hash-grid field's `d_points`).
    pub fn backward_encoded(
        &self,
        points: &[Vec3],
        enc: Vec<f32>,
        d_sigma: &[f32],
        d_rgb: &[Vec3],
        wanted: Wanted,
    ) -> BatchGrad {
        let params = wanted != Wanted::Points;
        let n = points.len();
        let tape = if enc.is_empty() {
            self.run(points, self.encode(points), true)
        } else if self.keeps_layers() {
            self.unpack(&enc, n)
        } else {
            self.run(points, enc, true)
        };
        let mut d: Vec<f32> = Vec::with_capacity(4 * n);
        for ((r, ds), dc) in tape.raw.chunks_exact(4).zip(d_sigma).zip(d_rgb) {
            d.push(ds * self.density_grad(r[0]));
            for c in 0..3 {
                let s = sigmoid(r[1 + c]);
                d.push(dc[c] * s * (1.0 - s));
            }
        }
        let depth = self.layers.len() - 1;
        let enc_width = tape.enc.len() / n.max(1);
        let mut dense = vec![Vec::new(); 2 * self.layers.len()];
        // The skip connection's part of the encoding's gradient (the mlp field); none without
        // one, where the first layer's input gradient is the whole of it.
        let skip = (0..depth).any(|i| Self::skips(&self.config, i));
        let mut d_enc = if skip {
            vec![0.0; tape.enc.len()]
        } else {
            Vec::new()
        };
        for i in (0..=depth).rev() {
            if i < depth {
                if Self::skips(&self.config, i) {
                    // The next layer's input was [enc, h]: split its gradient.
                    let w = self.config.hidden;
                    let mut dh = Vec::with_capacity(n * w);
                    for (row, de) in d
                        .chunks_exact(enc_width + w)
                        .zip(d_enc.chunks_exact_mut(enc_width))
                    {
                        de.iter_mut()
                            .zip(&row[..enc_width])
                            .for_each(|(a, b)| *a += b);
                        dh.extend_from_slice(&row[enc_width..]);
                    }
                    d = dh;
                    let h: Vec<f32> = tape.inputs[i + 1]
                        .chunks_exact(enc_width + w)
                        .flat_map(|row| row[enc_width..].iter().copied())
                        .collect();
                    d = relu_backward(&h, &d);
                } else {
                    d = relu_backward(&tape.inputs[i + 1], &d);
                }
            }
            if params {
                let g = self.layers[i].backward(&tape.inputs[i], &d);
                dense[2 * i] = g.weight;
                dense[2 * i + 1] = g.bias;
                d = g.input;
            } else {
                d = self.layers[i].backward_input(&d);
            }
        }
        if skip {
            d_enc.iter_mut().zip(&d).for_each(|(a, b)| *a += b);
        } else {
            d_enc = d;
        }
        let d_points = match &self.grid {
            _ if wanted == Wanted::Params => Vec::new(),
            Some(_) if wanted == Wanted::Deferred => Vec::new(),
            Some(grid) => {
                let unit: Vec<Vec3> = points.iter().map(|p| self.to_box(*p)).collect();
                let scale = self.box_size();
                grid.backward_points(&unit, &d_enc)
                    .into_iter()
                    .map(|g| g / scale)
                    .collect()
            }
            None => {
                let flat: Vec<f32> = points.iter().flat_map(|p| p.to_array()).collect();
                positional_encoding_backward(&flat, 3, self.config.frequencies, &d_enc)
                    .chunks_exact(3)
                    .map(Vec3::from_slice)
                    .collect()
            }
        };
        BatchGrad {
            dense: if params { dense } else { Vec::new() },
            d_enc: if params && self.grid.is_some() {
                d_enc
            } else {
                Vec::new()
            },
            d_points,
        }
    }

    /// The parameters as flat tensors: the hash table first (hashgrid), then each layer's
    /// weight and bias.
    pub fn params_mut(&mut self) -> Vec<&mut [f32]> {
        let mut out: Vec<&mut [f32]> = Vec::new();
        if let Some(g) = &mut self.grid {
            out.push(&mut g.table);
        }
        for l in &mut self.layers {
            out.push(&mut l.weight);
            out.push(&mut l.bias);
        }
        out
    }

    /// Sums batch gradients (in order, so the result does not depend on the thread count)
    /// into tensors ordered as [`Field::params_mut`]; `points[k]` are batch `k`'s points.
    pub fn accumulate(&self, batches: &[(&[Vec3], &BatchGrad)]) -> Vec<Vec<f32>> {
        self.sum_grads(batches, false).0
    }

    /// As [`Field::accumulate`], for batches whose backward pass was [`Wanted::Deferred`]: with
    /// the hash grid's table gradient come each batch's point gradients, which that pass left
    /// out, bit-identical to those that [`Wanted::All`] gives. `None` for them without a hash
    /// grid, whose backward pass formed them.
    pub fn accumulate_with_points(
        &self,
        batches: &[(&[Vec3], &BatchGrad)],
    ) -> (Vec<Vec<f32>>, Option<Vec<Vec<Vec3>>>) {
        self.sum_grads(batches, true)
    }

    fn sum_grads(
        &self,
        batches: &[(&[Vec3], &BatchGrad)],
        with_points: bool,
    ) -> (Vec<Vec<f32>>, Option<Vec<Vec<Vec3>>>) {
        let mut out = Vec::new();
        let mut points = None;
        if let Some(grid) = &self.grid {
            let mut table = vec![0.0; grid.table.len()];
            let units: Vec<Vec<Vec3>> = batches
                .iter()
                .map(|(p, _)| p.iter().map(|q| self.to_box(*q)).collect())
                .collect();
            let pairs: Vec<(&[Vec3], &[f32])> = units
                .iter()
                .zip(batches)
                .map(|(u, (_, g))| (u.as_slice(), g.d_enc.as_slice()))
                .collect();
            if with_points {
                let scale = self.box_size();
                let mut d = grid.backward(&pairs, &mut table);
                d.iter_mut().flatten().for_each(|g| *g /= scale);
                points = Some(d);
            } else {
                grid.accumulate_table_grad(&pairs, &mut table);
            }
            out.push(table);
        }
        for k in 0..2 * self.layers.len() {
            let len = if k % 2 == 0 {
                self.layers[k / 2].weight.len()
            } else {
                self.layers[k / 2].bias.len()
            };
            let mut sum = vec![0.0f32; len];
            for (_, g) in batches {
                sum.iter_mut().zip(&g.dense[k]).for_each(|(a, b)| *a += b);
            }
            out.push(sum);
        }
        (out, points)
    }
}

/// The tests' small hash-grid field: 4 levels of 2^12 entries, 16 hidden units.
#[cfg(test)]
pub(crate) fn small_hash_config() -> FieldConfig {
    let mut cfg = FieldConfig::hashgrid();
    cfg.hidden = 16;
    cfg.hash = crate::nn::hash_grid::HashGridConfig {
        levels: 4,
        log2_table: 12,
        base_resolution: 4,
        max_resolution: 32,
    };
    cfg
}

/// A small hash-grid field for tests (4 levels of 2^12 entries, 16 hidden units), its
/// weights from `SplitMix64(init_seed)` and its table uniform in `±table_scale / 2` from
/// `SplitMix64(table_seed)`, so that it renders a non-trivial image.
#[cfg(test)]
pub(crate) fn small_hash_field(init_seed: u64, table_seed: u64, table_scale: f32) -> Field {
    use crate::rng::SplitMix64;
    let mut rng = SplitMix64::new(init_seed);
    let mut field = Field::new(small_hash_config(), &mut || rng.unit());
    if let Some(g) = &mut field.grid {
        let mut r = SplitMix64::new(table_seed);
        g.table
            .iter_mut()
            .for_each(|v| *v = table_scale * (r.unit() - 0.5));
    }
    field
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_values;

    fn small(kind: FieldKind) -> Field {
        let config = FieldConfig {
            kind,
            hidden: 8,
            depth: if kind == FieldKind::Mlp { 6 } else { 2 },
            frequencies: 3,
            hash: HashGridConfig {
                levels: 3,
                log2_table: 10,
                base_resolution: 4,
                max_resolution: 16,
            },
            box_min: [-1.0, -1.0, -1.0],
            box_max: [1.0, 1.0, 1.0],
        };
        let mut vals = test_values(9, 1 << 16).into_iter().cycle();
        let mut f = Field::new(config, &mut || vals.next().unwrap_or(0.0) * 0.5 + 0.5);
        if let Some(g) = &mut f.grid {
            g.table
                .iter_mut()
                .zip(test_values(4, 1 << 15))
                .for_each(|(t, v)| *t = v);
        }
        f
    }

    fn points(n: usize) -> Vec<Vec3> {
        test_values(21, 3 * n)
            .chunks_exact(3)
            .map(|c| Vec3::new(c[0], c[1], c[2]) * 0.9)
            .collect()
    }

    /// `L = sum w_s sigma + w_c . rgb`, in f64.
    fn loss(f: &Field, p: &[Vec3], ws: &[f32], wc: &[Vec3]) -> f64 {
        let o = f.forward(p);
        o.sigma
            .iter()
            .zip(ws)
            .map(|(a, b)| f64::from(a * b))
            .sum::<f64>()
            + o.rgb
                .iter()
                .zip(wc)
                .map(|(a, b)| f64::from(a.dot(*b)))
                .sum::<f64>()
    }

    fn check(kind: FieldKind) {
        let mut f = small(kind);
        let p = points(6);
        let ws: Vec<f32> = test_values(2, p.len()).iter().map(|v| v * 0.1).collect();
        let wc: Vec<Vec3> = test_values(3, 3 * p.len())
            .chunks_exact(3)
            .map(Vec3::from_slice)
            .collect();
        let g = f.backward(&p, &ws, &wc);
        let total = f.accumulate(&[(&p, &g)]);
        let eps = 1e-2f32;
        // Points.
        for (i, _) in p.iter().enumerate() {
            for axis in 0..3 {
                // A small step: the hash grid is piecewise trilinear, so a step must not
                // cross a cell boundary.
                let h = 1e-3;
                let (mut a, mut b) = (p.clone(), p.clone());
                a[i][axis] += h;
                b[i][axis] -= h;
                let fd = (loss(&f, &a, &ws, &wc) - loss(&f, &b, &ws, &wc)) / (2.0 * f64::from(h));
                let an = f64::from(g.d_points[i][axis]);
                assert!(
                    (fd - an).abs() < 3e-2 * (1.0 + fd.abs()),
                    "{kind:?} point {i} axis {axis}: analytic {an} vs finite difference {fd}"
                );
            }
        }
        // Parameters: a sample of each tensor.
        for (t, total_t) in total.iter().enumerate() {
            let len = f.params_mut()[t].len();
            for k in (0..len).step_by(len / 5 + 1) {
                let keep = f.params_mut()[t][k];
                f.params_mut()[t][k] = keep + eps;
                let a = loss(&f, &p, &ws, &wc);
                f.params_mut()[t][k] = keep - eps;
                let b = loss(&f, &p, &ws, &wc);
                f.params_mut()[t][k] = keep;
                let fd = (a - b) / (2.0 * f64::from(eps));
                let an = f64::from(total_t[k]);
                assert!(
                    (fd - an).abs() < 3e-2 * (1.0 + fd.abs()),
                    "{kind:?} tensor {t} entry {k}: analytic {an} vs finite difference {fd}"
                );
            }
        }
    }

    #[test]
    fn mlp_field_backward_matches_finite_differences() {
        check(FieldKind::Mlp);
    }

    #[test]
    fn hashgrid_field_backward_matches_finite_differences() {
        check(FieldKind::Hashgrid);
    }

    #[test]
    fn a_kept_forward_pass_gives_the_recomputed_gradients_bit_for_bit() {
        // The paper's depth and skip at a small width, and the hash-grid field.
        let mlp = FieldConfig {
            hidden: 16,
            ..FieldConfig::mlp()
        };
        for config in [mlp, small_hash_config()] {
            let mut vals = test_values(21, 1 << 20).into_iter();
            let f = Field::new(config, &mut || vals.next().unwrap_or(0.0) * 0.5 + 0.5);
            let p = points(37);
            let ws = test_values(22, p.len());
            let wc: Vec<Vec3> = test_values(23, 3 * p.len())
                .chunks_exact(3)
                .map(Vec3::from_slice)
                .collect();
            let (out, kept) = f.forward_encoded(&p, true);
            assert_eq!(out, f.forward(&p), "{:?}", config.kind);
            assert!(!kept.is_empty(), "{:?}", config.kind);
            for wanted in [Wanted::All, Wanted::Points, Wanted::Deferred] {
                assert_eq!(
                    f.backward_encoded(&p, kept.clone(), &ws, &wc, wanted),
                    f.backward_encoded(&p, Vec::new(), &ws, &wc, wanted),
                    "{:?} {wanted:?}",
                    config.kind
                );
            }
        }
    }

    #[test]
    fn the_paper_mlp_has_its_shape() {
        let f = Field::new(FieldConfig::mlp(), &mut || 0.5);
        let shapes: Vec<(usize, usize)> = f.layers.iter().map(|l| (l.inputs, l.outputs)).collect();
        assert_eq!(shapes[0], (63, 256));
        assert_eq!(shapes[5], (63 + 256, 256));
        assert_eq!(shapes[8], (256, 4));
        assert_eq!(shapes.len(), 9);
    }
}
