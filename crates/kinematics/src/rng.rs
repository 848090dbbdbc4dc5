//! A small deterministic generator (SplitMix64) for IK random restarts, tests and
//! benchmarks: no_std, no allocation, reproducible from a seed.

/// SplitMix64: a 64-bit generator, reproducible from its seed.
#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// A generator starting from `seed`.
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// A standard normal sample (Box-Muller, one of the pair).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.next_f64().max(1e-300);
        let u2 = self.next_f64();
        libm::sqrt(-2.0 * libm::log(u1)) * libm::cos(2.0 * core::f64::consts::PI * u2)
    }
}

impl crate::model::RobotModel {
    /// A configuration drawn uniformly within the joint limits.
    pub fn random_config(&self, rng: &mut SplitMix64) -> crate::JointVector {
        let (lo, hi) = (self.lower_limits(), self.upper_limits());
        crate::JointVector::from_fn(|i, _| lo[i] + rng.next_f64() * (hi[i] - lo[i]))
    }
}
