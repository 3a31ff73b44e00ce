//! A small deterministic pseudo-random generator (xoshiro256++ seeded by
//! SplitMix64), so that a scenario's seed fully determines its output.

/// SplitMix64 step: used to expand a seed and to hash integer keys.
pub fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hashes a seed and two signed integer keys (e.g. a ground cell) to 64 bits.
pub fn hash3(seed: u64, a: i64, b: i64) -> u64 {
    let mut s = seed ^ (a as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let x = splitmix64(&mut s);
    let mut s = x ^ (b as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    splitmix64(&mut s)
}

/// Maps 64 random bits to a uniform `f64` in [0, 1).
pub fn unit_f64(bits: u64) -> f64 {
    (bits >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// xoshiro256++ generator.
#[derive(Clone, Debug)]
pub struct Rng {
    s: [u64; 4],
}

impl Rng {
    /// A generator whose whole stream is determined by `seed`.
    pub fn new(seed: u64) -> Self {
        let mut sm = seed;
        Self {
            s: [
                splitmix64(&mut sm),
                splitmix64(&mut sm),
                splitmix64(&mut sm),
                splitmix64(&mut sm),
            ],
        }
    }

    /// An independent stream for a named purpose (e.g. gyro noise, sonar).
    pub fn substream(seed: u64, purpose: u64) -> Self {
        Self::new(hash3(seed, purpose as i64, 0x5EED))
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        unit_f64(self.next_u64())
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Standard normal deviate (Box-Muller).
    pub fn gaussian(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (core::f64::consts::TAU * u2).cos()
    }

    /// Cheap approximately normal deviate (zero mean, unit variance) from
    /// the sum of four 16-bit uniforms (Irwin-Hall); used for per-pixel noise.
    pub fn fast_gaussian(&mut self) -> f32 {
        let b = self.next_u64();
        let sum = (b & 0xFFFF) + ((b >> 16) & 0xFFFF) + ((b >> 32) & 0xFFFF) + (b >> 48);
        // Sum of 4 U(0,1): mean 2, variance 4/12.
        (sum as f32 * (1.0 / 65536.0) - 2.0) * 1.732_050_8
    }

    /// +1 or -1 with equal probability.
    pub fn sign(&mut self) -> f64 {
        if self.next_u64() & 1 == 0 {
            1.0
        } else {
            -1.0
        }
    }
}
