//! Layers with hand-written backward passes (issue #4), batch-major and row-major:
//! a batch of `b` rows of `n` features is a `b * n` slice. Each backward takes the
//! forward's inputs (and outputs where cheaper) and the gradient of the loss with
//! respect to the outputs, and returns the gradients with respect to the inputs and
//! the parameters. Every one is checked against central finite differences below.

use super::gemm::{Layout, gemm, product};

/// A dense layer `y = x W + b`, `W` stored `inputs x outputs` row-major.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Dense {
    /// Input features.
    pub inputs: usize,
    /// Output features.
    pub outputs: usize,
    /// `inputs * outputs` weights.
    pub weight: Vec<f32>,
    /// `outputs` biases.
    pub bias: Vec<f32>,
}

/// Gradients of a [`Dense`] layer.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseGrad {
    /// With respect to the input batch.
    pub input: Vec<f32>,
    /// With respect to the weights.
    pub weight: Vec<f32>,
    /// With respect to the biases.
    pub bias: Vec<f32>,
}

impl Dense {
    /// A layer with Xavier-uniform weights from `uniform`, a source of values in [0, 1), and zero biases.
    pub fn xavier(inputs: usize, outputs: usize, uniform: &mut impl FnMut() -> f32) -> Self {
        let limit = (6.0 / (inputs + outputs) as f32).sqrt();
        let weight = (0..inputs * outputs)
            .map(|_| (2.0 * uniform() - 1.0) * limit)
            .collect();
        Self {
            inputs,
            outputs,
            weight,
            bias: vec![0.0; outputs],
        }
    }

    /// `y = x W + b` for a batch of `x.len() / inputs` rows.
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let rows = x.len() / self.inputs;
        let mut y = self.bias.repeat(rows);
        gemm(
            x,
            Layout::Normal,
            &self.weight,
            Layout::Normal,
            rows,
            self.inputs,
            self.outputs,
            1.0,
            1.0,
            &mut y,
        );
        y
    }

    /// `dx = dy W^T` alone, for a backward pass that needs no parameter gradient.
    pub fn backward_input(&self, dy: &[f32]) -> Vec<f32> {
        let rows = dy.len() / self.outputs;
        product(
            dy,
            Layout::Normal,
            &self.weight,
            Layout::Transposed,
            (rows, self.outputs, self.inputs),
        )
    }

    /// `dx = dy W^T`, `dW = x^T dy`, `db = sum over rows of dy`.
    pub fn backward(&self, x: &[f32], dy: &[f32]) -> DenseGrad {
        let rows = x.len() / self.inputs;
        let input = self.backward_input(dy);
        let weight = product(
            x,
            Layout::Transposed,
            dy,
            Layout::Normal,
            (self.inputs, rows, self.outputs),
        );
        let mut bias = vec![0.0; self.outputs];
        for row in dy.chunks_exact(self.outputs) {
            bias.iter_mut().zip(row).for_each(|(b, g)| *b += g);
        }
        DenseGrad {
            input,
            weight,
            bias,
        }
    }
}

/// `max(x, 0)`.
pub fn relu(x: &[f32]) -> Vec<f32> {
    x.iter().map(|v| v.max(0.0)).collect()
}

/// [`relu`] in place, in parallel chunks.
pub fn relu_in_place(x: &mut [f32]) {
    use rayon::prelude::*;
    x.par_chunks_mut(1 << 14)
        .for_each(|c| c.iter_mut().for_each(|v| *v = v.max(0.0)));
}

/// [`relu_backward`] in place on `dy`, in parallel chunks.
pub fn relu_backward_in_place(x: &[f32], dy: &mut [f32]) {
    use rayon::prelude::*;
    dy.par_chunks_mut(1 << 14)
        .zip(x.par_chunks(1 << 14))
        .for_each(|(g, x)| {
            for (g, x) in g.iter_mut().zip(x) {
                if *x <= 0.0 || x.is_nan() {
                    *g = 0.0;
                }
            }
        });
}

/// Gradient of [`relu`]: `dy` where `x > 0`.
pub fn relu_backward(x: &[f32], dy: &[f32]) -> Vec<f32> {
    x.iter()
        .zip(dy)
        .map(|(x, g)| if *x > 0.0 { *g } else { 0.0 })
        .collect()
}

/// `ln(1 + e^x)`, computed without overflow.
pub fn softplus(x: &[f32]) -> Vec<f32> {
    x.iter()
        .map(|v| v.max(0.0) + (-v.abs()).exp().ln_1p())
        .collect()
}

/// Gradient of [`softplus`]: `dy * sigmoid(x)`.
pub fn softplus_backward(x: &[f32], dy: &[f32]) -> Vec<f32> {
    x.iter().zip(dy).map(|(x, g)| g * sigmoid_one(*x)).collect()
}

fn sigmoid_one(x: f32) -> f32 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// `1 / (1 + e^-x)`.
pub fn sigmoid(x: &[f32]) -> Vec<f32> {
    x.iter().map(|v| sigmoid_one(*v)).collect()
}

/// Gradient of [`sigmoid`] from its output `y`: `dy * y (1 - y)`.
pub fn sigmoid_backward(y: &[f32], dy: &[f32]) -> Vec<f32> {
    y.iter().zip(dy).map(|(y, g)| g * y * (1.0 - y)).collect()
}

/// NeRF's positional encoding of `dims`-vectors: `[x, sin(2^k x), cos(2^k x)]` for
/// `k < frequencies`, per component, as nerf-pytorch's embedder (`include_input`, log
/// sampling). Output width: `dims * (1 + 2 * frequencies)`.
pub fn positional_encoding(x: &[f32], dims: usize, frequencies: usize) -> Vec<f32> {
    let width = dims * (1 + 2 * frequencies);
    let mut out = Vec::with_capacity(x.len() / dims * width);
    for p in x.chunks_exact(dims) {
        out.extend_from_slice(p);
        for k in 0..frequencies {
            let f = (1u32 << k) as f32;
            out.extend(p.iter().map(|v| (f * v).sin()));
            out.extend(p.iter().map(|v| (f * v).cos()));
        }
    }
    out
}

/// Gradient of [`positional_encoding`] with respect to its input.
pub fn positional_encoding_backward(
    x: &[f32],
    dims: usize,
    frequencies: usize,
    dy: &[f32],
) -> Vec<f32> {
    let width = dims * (1 + 2 * frequencies);
    let mut dx = vec![0.0; x.len()];
    for ((p, g), d) in x
        .chunks_exact(dims)
        .zip(dy.chunks_exact(width))
        .zip(dx.chunks_exact_mut(dims))
    {
        d.copy_from_slice(&g[..dims]);
        for k in 0..frequencies {
            let f = (1u32 << k) as f32;
            let (gs, gc) = (
                &g[dims * (1 + 2 * k)..dims * (2 + 2 * k)],
                &g[dims * (2 + 2 * k)..dims * (3 + 2 * k)],
            );
            for c in 0..dims {
                d[c] += f * (gs[c] * (f * p[c]).cos() - gc[c] * (f * p[c]).sin());
            }
        }
    }
    dx
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_values as values;

    /// Checks `analytic` = d(sum c_i f(x)_i)/dx by central differences in f64 around f32 `x`.
    fn check(name: &str, x: &[f32], f: &dyn Fn(&[f32]) -> Vec<f32>, analytic: &[f32], c: &[f32]) {
        // eps and tolerances for f32 forward passes: |fd - analytic| <= abs + rel * |analytic|.
        let (eps, rel_tol, abs_tol) = (1e-2_f32, 2e-2_f64, 2e-3_f64);
        let loss = |x: &[f32]| -> f64 {
            f(x).iter()
                .zip(c)
                .map(|(y, c)| f64::from(*y) * f64::from(*c))
                .sum()
        };
        for i in 0..x.len() {
            let (mut plus, mut minus) = (x.to_vec(), x.to_vec());
            plus[i] += eps;
            minus[i] -= eps;
            let fd = (loss(&plus) - loss(&minus)) / (2.0 * f64::from(eps));
            let a = f64::from(analytic[i]);
            assert!(
                (fd - a).abs() <= abs_tol + rel_tol * a.abs(),
                "{name}[{i}]: finite difference {fd} vs analytic {a}"
            );
        }
    }

    #[test]
    fn dense_backward_matches_finite_differences() {
        let mut u = values(1, 64).into_iter().map(|v| (v + 1.0) / 2.0).cycle();
        let layer = Dense {
            bias: values(9, 4),
            ..Dense::xavier(5, 4, &mut || u.next().unwrap_or(0.5))
        };
        let x = values(2, 3 * 5);
        let c = values(3, 3 * 4);
        let g = layer.backward(&x, &c);
        check("dense dx", &x, &|x| layer.forward(x), &g.input, &c);
        check(
            "dense dW",
            &layer.weight,
            &|w| {
                Dense {
                    weight: w.to_vec(),
                    ..layer.clone()
                }
                .forward(&x)
            },
            &g.weight,
            &c,
        );
        check(
            "dense db",
            &layer.bias,
            &|b| {
                Dense {
                    bias: b.to_vec(),
                    ..layer.clone()
                }
                .forward(&x)
            },
            &g.bias,
            &c,
        );
    }

    #[test]
    fn activation_backwards_match_finite_differences() {
        // Keep ReLU inputs away from its kink at 0, where the derivative jumps.
        let x: Vec<f32> = values(4, 20)
            .iter()
            .map(|v| if v.abs() < 0.05 { v + 0.2 } else { *v } * 3.0)
            .collect();
        let c = values(5, 20);
        check("relu", &x, &relu, &relu_backward(&x, &c), &c);
        let mut y = x.clone();
        relu_in_place(&mut y);
        assert_eq!(y, relu(&x));
        let mut g = c.clone();
        relu_backward_in_place(&x, &mut g);
        assert_eq!(g, relu_backward(&x, &c));
        check("softplus", &x, &softplus, &softplus_backward(&x, &c), &c);
        check(
            "sigmoid",
            &x,
            &sigmoid,
            &sigmoid_backward(&sigmoid(&x), &c),
            &c,
        );
        assert!(softplus(&[100.0, -100.0]).iter().all(|v| v.is_finite()));
    }

    #[test]
    fn positional_encoding_backward_matches_finite_differences() {
        let (dims, freqs) = (3, 4);
        let x: Vec<f32> = values(6, 2 * dims).iter().map(|v| v * 0.5).collect();
        let c = values(7, 2 * dims * (1 + 2 * freqs));
        let dx = positional_encoding_backward(&x, dims, freqs, &c);
        // Frequencies up to 8 make the loss curvier: the 1e-2 step still resolves it to tolerance.
        check(
            "positional encoding",
            &x,
            &|x| positional_encoding(x, dims, freqs),
            &dx,
            &c,
        );
        assert_eq!(positional_encoding(&x, dims, 10).len(), 2 * 3 * 21);
    }
}
