//! Adam with bias correction (Kingma & Ba), per-group learning rates and exponential
//! decay `lr(step) = lr * decay_rate^(step / decay_steps)`, as nerf-pytorch schedules it
//! (`lrate * 0.1^(step / (lrate_decay * 1000))`).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Parameters per parallel task of [`Adam::step`]: every element's update is its own, so the
/// result does not depend on the split.
const CHUNK: usize = 1 << 15;

/// Settings of one parameter group.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    /// Learning rate at step 0 (the paper's code: 5e-4).
    pub lr: f32,
    /// First-moment decay (0.9).
    pub beta1: f32,
    /// Second-moment decay (0.999).
    pub beta2: f32,
    /// Denominator guard (1e-8).
    pub eps: f32,
    /// The learning rate is multiplied by `decay_rate` every `decay_steps` steps (smoothly).
    pub decay_rate: f32,
    /// Steps per `decay_rate` factor; 0 disables decay.
    pub decay_steps: u64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            lr: 5e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            decay_rate: 0.1,
            decay_steps: 250_000,
        }
    }
}

/// The state of one parameter group: its moments and step count.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Adam {
    /// Settings.
    pub config: AdamConfig,
    /// First moments.
    pub m: Vec<f32>,
    /// Second moments.
    pub v: Vec<f32>,
    /// Steps taken.
    pub step: u64,
}

impl Adam {
    /// A fresh state for `len` parameters.
    pub fn new(config: AdamConfig, len: usize) -> Self {
        Self {
            config,
            m: vec![0.0; len],
            v: vec![0.0; len],
            step: 0,
        }
    }

    /// The learning rate of the next step.
    pub fn lr(&self) -> f32 {
        let c = &self.config;
        if c.decay_steps == 0 {
            return c.lr;
        }
        c.lr * c.decay_rate.powf(self.step as f32 / c.decay_steps as f32)
    }

    /// One step: `params -= lr * m_hat / (sqrt(v_hat) + eps)`, with the bias corrections
    /// `1 - beta^t` taken out of the loop as PyTorch's `Adam` takes them:
    /// `params -= (lr / bc1) * m / (sqrt(v) / sqrt(bc2) + eps)`, here with `1 / sqrt(bc2)` as a
    /// factor, so that an element costs one division and one square root (three divisions
    /// and a root before).
    ///
    /// # Panics
    /// When the lengths differ from the state's.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32]) {
        assert_eq!(params.len(), self.m.len(), "params length");
        assert_eq!(grads.len(), self.m.len(), "grads length");
        let lr = self.lr();
        self.step += 1;
        let c = self.config;
        let t = self.step as i32;
        let (bc1, bc2) = (1.0 - c.beta1.powi(t), 1.0 - c.beta2.powi(t));
        let k = Coefficients {
            beta1: c.beta1,
            beta2: c.beta2,
            eps: c.eps,
            step_size: lr / bc1,
            inv_sqrt_bc2: 1.0 / bc2.sqrt(),
        };
        params
            .par_chunks_mut(CHUNK)
            .zip(grads.par_chunks(CHUNK))
            .zip(self.m.par_chunks_mut(CHUNK))
            .zip(self.v.par_chunks_mut(CHUNK))
            .for_each(|(((p, g), m), v)| update_chunk(&k, p, g, m, v));
    }
}

/// What one step's element updates share.
#[derive(Clone, Copy)]
struct Coefficients {
    beta1: f32,
    beta2: f32,
    eps: f32,
    /// `lr / (1 - beta1^t)`.
    step_size: f32,
    /// `1 / sqrt(1 - beta2^t)`.
    inv_sqrt_bc2: f32,
}

/// The element updates of one chunk. Written once as [`update`]; where the CPU has AVX (and
/// `SANERF_SCALAR=1` does not keep the baseline, as for the other SIMD kernels) it runs
/// compiled for AVX, 8 lanes where the baseline has 4 (measured: 4.8 M parameters, one thread,
/// 6.7 ms a step with the three divisions, 4.8 ms with one, 3.6 ms with one and AVX). There is
/// no fused multiply-add in either (Rust contracts none), and each operation rounds as IEEE
/// 754 says, so the two give the same bits (`avx_update_is_the_baseline_update_bit_for_bit`).
fn update_chunk(k: &Coefficients, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if super::simd() && std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU has AVX (checked above).
        #[expect(unsafe_code, reason = "calling a function compiled for AVX")]
        unsafe {
            update_avx(k, p, g, m, v);
        }
        return;
    }
    update(k, p, g, m, v);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn update_avx(k: &Coefficients, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
    update(k, p, g, m, v);
}

#[inline(always)]
fn update(k: &Coefficients, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
    for (((p, g), m), v) in p.iter_mut().zip(g).zip(m).zip(v) {
        *m = k.beta1 * *m + (1.0 - k.beta1) * g;
        *v = k.beta2 * *v + (1.0 - k.beta2) * g * g;
        *p -= k.step_size * *m / (v.sqrt() * k.inv_sqrt_bc2 + k.eps);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_moves_each_parameter_by_lr_against_its_gradient() {
        let mut adam = Adam::new(
            AdamConfig {
                lr: 0.01,
                decay_steps: 0,
                ..AdamConfig::default()
            },
            3,
        );
        let mut p = vec![1.0, 2.0, 3.0];
        adam.step(&mut p, &[0.5, -20.0, 1e-3]);
        // Bias correction makes m_hat / sqrt(v_hat) = sign(g) on the first step.
        for (got, want) in p.iter().zip([0.99, 2.01, 2.99]) {
            assert!((got - want).abs() < 1e-5, "{got} != {want}");
        }
    }

    #[test]
    fn avx_update_is_the_baseline_update_bit_for_bit() {
        let k = Coefficients {
            beta1: 0.9,
            beta2: 0.99,
            eps: 1e-15,
            step_size: 1e-2 / 0.271,
            inv_sqrt_bc2: 1.0 / 0.0297f32.sqrt(),
        };
        // Lengths that leave a tail past the vector width; gradients over many magnitudes,
        // zeros and a denormal included.
        let n = 1003;
        let wave = |i: usize, f: f32, s: f32| (i as f32 * f).sin() * s;
        let g: Vec<f32> = (0..n)
            .map(|i| match i % 7 {
                0 => 0.0,
                1 => 1e-40,
                _ => wave(i, 0.37, 10f32.powi(i as i32 % 9 - 6)),
            })
            .collect();
        let p0: Vec<f32> = (0..n).map(|i| wave(i, 1.3, 1.0)).collect();
        let m0: Vec<f32> = (0..n).map(|i| wave(i, 0.7, 1e-3)).collect();
        let v0: Vec<f32> = (0..n).map(|i| wave(i, 0.2, 1e-5).abs()).collect();
        let (mut p, mut m, mut v) = (p0.clone(), m0.clone(), v0.clone());
        update(&k, &mut p, &g, &mut m, &mut v);
        let (mut pd, mut md, mut vd) = (p0, m0, v0);
        update_chunk(&k, &mut pd, &g, &mut md, &mut vd);
        for (i, (a, b)) in p.iter().zip(&pd).enumerate() {
            assert_eq!(a.to_bits(), b.to_bits(), "parameter {i}: {a} against {b}");
        }
        assert!(m.iter().zip(&md).all(|(a, b)| a.to_bits() == b.to_bits()));
        assert!(v.iter().zip(&vd).all(|(a, b)| a.to_bits() == b.to_bits()));
    }

    #[test]
    fn learning_rate_decays_exponentially() {
        let mut adam = Adam::new(
            AdamConfig {
                lr: 1.0,
                decay_rate: 0.5,
                decay_steps: 10,
                ..AdamConfig::default()
            },
            1,
        );
        let mut p = vec![0.0];
        for _ in 0..10 {
            adam.step(&mut p, &[1.0]);
        }
        assert!((adam.lr() - 0.5).abs() < 1e-6, "{}", adam.lr());
    }

    #[test]
    fn minimises_a_quadratic() {
        let mut adam = Adam::new(
            AdamConfig {
                lr: 0.05,
                decay_steps: 0,
                ..AdamConfig::default()
            },
            2,
        );
        let mut p = vec![3.0, -2.0];
        for _ in 0..2000 {
            let g = [2.0 * (p[0] - 1.0), 2.0 * (p[1] + 0.5)];
            adam.step(&mut p, &g);
        }
        assert!(
            (p[0] - 1.0).abs() < 1e-2 && (p[1] + 0.5).abs() < 1e-2,
            "{p:?}"
        );
    }
}
