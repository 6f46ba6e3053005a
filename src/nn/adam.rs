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

    /// One step: `params -= lr * m_hat / (sqrt(v_hat) + eps)`.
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
        params
            .par_chunks_mut(CHUNK)
            .zip(grads.par_chunks(CHUNK))
            .zip(self.m.par_chunks_mut(CHUNK))
            .zip(self.v.par_chunks_mut(CHUNK))
            .for_each(|(((p, g), m), v)| {
                for (((p, g), m), v) in p.iter_mut().zip(g).zip(m).zip(v) {
                    *m = c.beta1 * *m + (1.0 - c.beta1) * g;
                    *v = c.beta2 * *v + (1.0 - c.beta2) * g * g;
                    *p -= lr * (*m / bc1) / ((*v / bc2).sqrt() + c.eps);
                }
            });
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
