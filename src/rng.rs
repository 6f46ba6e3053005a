//! The run's random numbers: SplitMix64, seeded from the config and saved in checkpoints,
//! and a counter-based variant for values that must not depend on the order (or thread) in
//! which they are drawn.

use serde::{Deserialize, Serialize};

/// SplitMix64 (Steele, Lea and Flood 2014): one `u64` of state.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq)]
pub struct SplitMix64 {
    /// The state.
    pub state: u64,
}

fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

impl SplitMix64 {
    /// From a seed.
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// The next value.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        mix(self.state)
    }

    /// Uniform in [0, 1), 24 bits.
    pub fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64 * n as f64) as usize % n.max(1)
    }
}

/// Uniform in [0, 1) from `(seed, a, b)` alone.
pub fn hash_unit(seed: u64, a: u64, b: u64) -> f32 {
    let z = mix(seed
        ^ mix(a.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ mix(b.wrapping_add(0x632b_e59b_d9b4_e019))));
    (z >> 40) as f32 / (1u64 << 24) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_are_uniform_enough() {
        let mut r = SplitMix64::new(1);
        let v: Vec<f32> = (0..10_000).map(|_| r.unit()).collect();
        let mean = v.iter().sum::<f32>() / v.len() as f32;
        assert!((mean - 0.5).abs() < 0.02, "{mean}");
        assert!(v.iter().all(|x| (0.0..1.0).contains(x)));
        let h: f32 = (0..10_000).map(|i| hash_unit(3, i, 7)).sum::<f32>() / 10_000.0;
        assert!((h - 0.5).abs() < 0.02, "{h}");
        assert!((0..100).all(|i| r.below(7) < 7 && hash_unit(1, i, i) < 1.0));
    }
}
