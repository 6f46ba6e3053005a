//! The pose network of the paper's code (DESIGN.md §3): seven stride-2 convolutions with
//! kernels 7, 5, 3, 3, 3, 3, 3 and channels 16-32-64-128-256-256-256, ReLU, no batch norm,
//! Xavier initialisation; a 1x1 convolution to 12 channels; global average pooling; x 0.01.
//! The 12 outputs are two poses as `(tx, ty, tz, rx, ry, rz)`, `R = Rx Ry Rz` in radians
//! ([`crate::geom::euler`]). The input is the reference image stacked with two others on the
//! colour channels (9 channels), scaled to [-1, 1].

use super::conv::{Conv2d, global_average_pool, global_average_pool_backward};
use super::layers::{relu_backward_in_place, relu_in_place};

/// Input channels: three RGB images.
pub const INPUT_CHANNELS: usize = 9;
/// Output values: two poses of six.
pub const OUTPUTS: usize = 12;
/// Scale of the outputs (the paper's code).
pub const OUTPUT_SCALE: f32 = 0.01;
const KERNELS: [usize; 7] = [7, 5, 3, 3, 3, 3, 3];
const CHANNELS: [usize; 7] = [16, 32, 64, 128, 256, 256, 256];

/// The network's layers: seven stride-2 convolutions, then the 1x1 head.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PoseNet {
    /// The convolutions, in order; the last is the 1x1 head.
    pub layers: Vec<Conv2d>,
    /// The outputs' scale ([`OUTPUT_SCALE`] in the paper's code).
    pub scale: f32,
}

/// What the backward pass needs of a forward pass: each layer's input and size. A ReLU's
/// gradient reads the next layer's input: `relu(y) > 0` exactly where `y > 0`.
#[derive(Debug, Clone)]
pub struct PoseNetCache {
    inputs: Vec<(Vec<f32>, usize, usize)>,
    head_hw: usize,
}

/// Gradients of a [`PoseNet`] pass.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseNetGrad {
    /// Per layer, the weights' gradient.
    pub weights: Vec<Vec<f32>>,
    /// Per layer, the biases' gradient.
    pub biases: Vec<Vec<f32>>,
}

impl PoseNetGrad {
    /// The parameters' gradients as flat tensors, each layer's weight then bias (the order of
    /// `train::state::pose_net_params`).
    pub fn into_tensors(self) -> Vec<Vec<f32>> {
        self.weights
            .into_iter()
            .zip(self.biases)
            .flat_map(|(w, b)| [w, b])
            .collect()
    }
}

/// SplitMix64, for seeded initialisation.
fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// How the pose net's weights start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Init {
    /// Xavier-uniform with PyTorch's convolution fans (the paper's code). Through seven ReLU
    /// layers whose channels double, activations shrink about 6x in variance per layer, so the
    /// head starts from near-zero features and the outputs move mainly through its bias.
    Xavier,
    /// He-uniform (`limit = sqrt(6 / fan_in)`), which keeps activations at scale through the
    /// ReLU layers; the outputs respond to the weights from the first step.
    #[default]
    He,
}

impl PoseNet {
    /// Xavier-uniform weights (PyTorch's fans for convolutions) from `seed`, zero biases.
    pub fn new(seed: u64) -> Self {
        Self::with_init(seed, Init::Xavier)
    }

    /// Weights drawn as `init` says from `seed`, zero biases.
    pub fn with_init(seed: u64, init: Init) -> Self {
        let mut state = seed;
        let mut uniform = move || (splitmix(&mut state) >> 40) as f32 / (1u64 << 24) as f32;
        let mut inputs = INPUT_CHANNELS;
        let mut layers = Vec::with_capacity(8);
        let specs = KERNELS
            .iter()
            .zip(CHANNELS)
            .map(|(&k, c)| (k, c, 2))
            .chain([(1, OUTPUTS, 1)]);
        for (kernel, outputs, stride) in specs {
            let (fan_in, fan_out) = (inputs * kernel * kernel, outputs * kernel * kernel);
            let limit = match init {
                Init::Xavier => (6.0 / (fan_in + fan_out) as f32).sqrt(),
                Init::He => (6.0 / fan_in as f32).sqrt(),
            };
            let weight = (0..outputs * fan_in)
                .map(|_| (2.0 * uniform() - 1.0) * limit)
                .collect();
            layers.push(Conv2d {
                inputs,
                outputs,
                kernel,
                stride,
                weight,
                bias: vec![0.0; outputs],
            });
            inputs = outputs;
        }
        Self {
            layers,
            scale: OUTPUT_SCALE,
        }
    }

    /// The 12 outputs for a `9 x h x w` input in [-1, 1], and the cache for [`PoseNet::backward`]
    /// (which keeps `x`, the first layer's input).
    pub fn forward(&self, x: Vec<f32>, h: usize, w: usize) -> ([f32; OUTPUTS], PoseNetCache) {
        let mut cache = PoseNetCache {
            inputs: Vec::new(),
            head_hw: 0,
        };
        let (mut act, mut hh, mut ww) = (x, h, w);
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            let mut y = layer.forward(&act, hh, ww);
            let (oh, ow) = layer.output_size(hh, ww);
            cache.inputs.push((std::mem::take(&mut act), hh, ww));
            (hh, ww) = (oh, ow);
            if i < last {
                relu_in_place(&mut y);
            }
            act = y;
        }
        cache.head_hw = hh * ww;
        let pooled = global_average_pool(&act, OUTPUTS);
        let mut out = [0.0; OUTPUTS];
        for (o, p) in out.iter_mut().zip(&pooled) {
            *o = self.scale * p;
        }
        (out, cache)
    }

    /// The gradients of every layer's parameters and of the input, from `d_out`.
    pub fn backward(&self, cache: &PoseNetCache, d_out: &[f32; OUTPUTS]) -> PoseNetGrad {
        let scaled: Vec<f32> = d_out.iter().map(|g| self.scale * g).collect();
        let mut grad = global_average_pool_backward(&scaled, cache.head_hw);
        let n = self.layers.len();
        let (mut weights, mut biases) = (vec![Vec::new(); n], vec![Vec::new(); n]);
        for (i, layer) in self.layers.iter().enumerate().rev() {
            if i < n - 1 {
                relu_backward_in_place(&cache.inputs[i + 1].0, &mut grad);
            }
            let (x, h, w) = &cache.inputs[i];
            // The first layer's input is the images: no gradient is formed for it.
            let g = layer.backward(x, *h, *w, &grad, i > 0);
            weights[i] = g.weight;
            biases[i] = g.bias;
            grad = g.input;
        }
        PoseNetGrad { weights, biases }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn architecture_and_output_scale() {
        let net = PoseNet::new(7);
        let channels: Vec<usize> = net.layers.iter().map(|l| l.outputs).collect();
        assert_eq!(channels, vec![16, 32, 64, 128, 256, 256, 256, 12]);
        let kernels: Vec<usize> = net.layers.iter().map(|l| l.kernel).collect();
        assert_eq!(kernels, vec![7, 5, 3, 3, 3, 3, 3, 1]);
        let x: Vec<f32> = (0..9 * 32 * 24)
            .map(|i| ((i * 31 % 17) as f32 / 8.5) - 1.0)
            .collect();
        let (out, _) = net.forward(x, 24, 32);
        assert!(
            out.iter().all(|v| v.is_finite() && v.abs() < 0.1),
            "{out:?}"
        );
        assert_eq!(PoseNet::new(7), net, "the same seed gives the same weights");
    }

    #[test]
    fn backward_matches_finite_differences_end_to_end() {
        let mut net = PoseNet::new(3);
        // Non-zero biases so that ReLUs are active in deep layers of this tiny input.
        for l in &mut net.layers {
            l.bias
                .iter_mut()
                .enumerate()
                .for_each(|(i, b)| *b = 0.05 * ((i % 5) as f32 - 1.0));
        }
        let (h, w) = (16, 16);
        let x: Vec<f32> = (0..9 * h * w)
            .map(|i| ((i * 37 % 23) as f32 / 11.5) - 1.0)
            .collect();
        let d_out: [f32; OUTPUTS] = std::array::from_fn(|i| (i as f32 - 5.5) * 0.3);
        let (_, cache) = net.forward(x.clone(), h, w);
        let g = net.backward(&cache, &d_out);
        let loss = |net: &PoseNet, x: &[f32]| -> f64 {
            net.forward(x.to_vec(), h, w)
                .0
                .iter()
                .zip(&d_out)
                .map(|(y, g)| f64::from(*y) * f64::from(*g))
                .sum()
        };
        let eps = 1e-3f32;
        // In every layer, the weight with the largest gradient (so that the check is never 0 = 0).
        for (layer, grads) in g.weights.iter().enumerate() {
            let index = (0..grads.len())
                .max_by(|&i, &j| grads[i].abs().total_cmp(&grads[j].abs()))
                .unwrap_or(0);
            let (mut p, mut m) = (net.clone(), net.clone());
            p.layers[layer].weight[index] += eps;
            m.layers[layer].weight[index] -= eps;
            let fd = (loss(&p, &x) - loss(&m, &x)) / (2.0 * f64::from(eps));
            let a = f64::from(grads[index]);
            assert!(a.abs() > 1e-9, "layer {layer}: no gradient reaches it");
            // f32 forward passes of a loss of ~1e-3, and ReLU kinks within eps: 5 % relative.
            assert!(
                (fd - a).abs() <= 1e-8 + 0.05 * a.abs(),
                "layer {layer} weight {index}: finite difference {fd} vs analytic {a}"
            );
        }
    }
}
