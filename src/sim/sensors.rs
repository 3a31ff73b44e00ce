//! Noise levels and the gyro and sonar models of the simulated rig.

use super::cme::CmeFaults;
use super::rng::Rng;
use super::trajectory::Pose;
use crate::estimation::time::Micros;
use crate::estimation::{GyroSample, RangeSample};

/// How imperfect the simulated sensors are.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NoiseLevel {
    /// Ideal sensors (the sonar still reads in 1 mm steps from 300 mm).
    None,
    /// Typical hardware.
    Nominal,
    /// Bad conditions: strong image noise and blur, flicker, a noisy gyro
    /// with a large bias, frequent sonar dropouts and outliers.
    Harsh,
}

impl NoiseLevel {
    /// All levels, in the order of their names.
    pub const ALL: [NoiseLevel; 3] = [Self::None, Self::Nominal, Self::Harsh];

    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Nominal => "nominal",
            Self::Harsh => "harsh",
        }
    }

    /// The model parameters of this level.
    pub fn params(self) -> NoiseParams {
        match self {
            Self::None => NoiseParams {
                image_sigma: 0.0,
                flicker_sigma: 0.0,
                exposure_s: 0.0,
                blur_subframes: 1,
                gyro_density_dps: 0.0,
                gyro_bias_dps: (0.0, 0.0),
                gyro_scale_error: 0.0,
                gyro_bias_tempco_dps: 0.0,
                gyro_warm_up_c: 0.0,
                gyro_lsb_dps: 0.0,
                sonar_sigma_m: 0.0,
                sonar_dropout: 0.0,
                sonar_outlier: 0.0,
                cme_faults: CmeFaults::NONE,
            },
            Self::Nominal => NoiseParams {
                image_sigma: 2.0,
                flicker_sigma: 0.01,
                exposure_s: 0.004,
                blur_subframes: 3,
                gyro_density_dps: 0.011,
                gyro_bias_dps: (0.5, 2.0),
                gyro_scale_error: 0.01,
                gyro_bias_tempco_dps: 0.02,
                gyro_warm_up_c: 4.0,
                gyro_lsb_dps: 0.00875,
                sonar_sigma_m: 0.002,
                sonar_dropout: 0.01,
                sonar_outlier: 0.005,
                cme_faults: CmeFaults::NOMINAL,
            },
            Self::Harsh => NoiseParams {
                image_sigma: 6.0,
                flicker_sigma: 0.04,
                exposure_s: 0.012,
                blur_subframes: 5,
                gyro_density_dps: 0.033,
                gyro_bias_dps: (2.0, 5.0),
                gyro_scale_error: 0.02,
                gyro_bias_tempco_dps: 0.04,
                gyro_warm_up_c: 10.0,
                gyro_lsb_dps: 0.00875,
                sonar_sigma_m: 0.005,
                sonar_dropout: 0.05,
                sonar_outlier: 0.03,
                cme_faults: CmeFaults::HARSH,
            },
        }
    }
}

impl std::fmt::Display for NoiseLevel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for NoiseLevel {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|n| n.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|n| n.name()).collect();
                format!("unknown noise level '{s}' (valid: {})", names.join(", "))
            })
    }
}

/// Parameters of the sensor models for one [`NoiseLevel`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NoiseParams {
    /// Per-pixel Gaussian noise σ, gray levels.
    pub image_sigma: f32,
    /// Per-frame global gain σ (brightness flicker), relative.
    pub flicker_sigma: f64,
    /// Exposure time over which motion blurs the image, s.
    pub exposure_s: f64,
    /// Sub-frame poses averaged over the exposure (1 = no blur).
    pub blur_subframes: u32,
    /// Gyro rate noise density, °/s/√Hz (L3GD20H: 0.011).
    pub gyro_density_dps: f64,
    /// Range of the per-axis constant gyro bias magnitude, °/s.
    pub gyro_bias_dps: (f64, f64),
    /// Largest per-axis gyro scale-factor error, relative (drawn uniformly
    /// within ±; the L3GD20H's sensitivity moves by ±2 % over temperature).
    pub gyro_scale_error: f64,
    /// Largest per-axis change of the gyro bias with temperature, °/s per
    /// °C (drawn uniformly within ±; L3GD20H typical: ±0.04).
    pub gyro_bias_tempco_dps: f64,
    /// Warm-up of the gyro after power-on, °C: the temperature rises by this
    /// much with a time constant of [`WARM_UP_TAU_S`].
    pub gyro_warm_up_c: f64,
    /// Gyro output resolution, °/s per LSB (0 = unquantised).
    pub gyro_lsb_dps: f64,
    /// Sonar range noise σ, m.
    pub sonar_sigma_m: f64,
    /// Probability that a sonar reading is missing.
    pub sonar_dropout: f64,
    /// Probability that a sonar reading is an outlier.
    pub sonar_outlier: f64,
    /// Failure modes of the VideoCore CME injected into the emulator.
    pub cme_faults: CmeFaults,
}

/// Gyro output data rate, Hz.
pub const GYRO_RATE_HZ: u32 = 800;
/// Gyro sample period, µs.
pub const GYRO_PERIOD_US: Micros = 1_000_000 / GYRO_RATE_HZ as Micros;
/// Sonar reading period (HRLV-EZ4 free-running), µs.
pub const SONAR_PERIOD_US: Micros = 100_000;
/// Closest distance the HRLV-EZ4 reports, m (closer targets read this).
pub const SONAR_MIN_M: f64 = 0.300;
/// Farthest distance the HRLV-EZ4 reports, m (no echo reads this).
pub const SONAR_MAX_M: f64 = 5.000;

/// Time constant of the gyro's warm-up after power-on, s.
pub const WARM_UP_TAU_S: f64 = 120.0;

/// L3GD20H-like gyro: true body rate × (1 + scale error) + bias + white
/// noise, quantised. The bias moves with the temperature, which rises
/// after power-on (t = 0) as the board warms up.
#[derive(Clone, Debug)]
pub struct GyroModel {
    bias: [f64; 3],
    scale_error: [f64; 3],
    /// Bias change per °C, rad/s.
    tempco: [f64; 3],
    start_c: f64,
    warm_up_c: f64,
    sigma: f64,
    lsb: f64,
    rng: Rng,
}

impl GyroModel {
    /// A gyro whose bias, scale, temperature behaviour and noise are drawn
    /// from `seed`.
    pub fn new(params: &NoiseParams, seed: u64) -> Self {
        let mut rng = Rng::substream(seed, 2);
        let deg = std::f64::consts::PI / 180.0;
        let (lo, hi) = params.gyro_bias_dps;
        let bias = [0; 3].map(|_| rng.sign() * rng.range(lo, hi) * deg);
        // White noise over the output bandwidth (half the data rate).
        let sigma = params.gyro_density_dps * deg * (GYRO_RATE_HZ as f64 / 2.0).sqrt();
        let mut errors = Rng::substream(seed, 7);
        let mut within = |limit: f64| errors.range(-limit, limit);
        Self {
            bias,
            scale_error: [0; 3].map(|_| within(params.gyro_scale_error)),
            tempco: [0; 3].map(|_| within(params.gyro_bias_tempco_dps) * deg),
            start_c: 15.0 + within(10.0).abs(),
            warm_up_c: params.gyro_warm_up_c,
            sigma,
            lsb: params.gyro_lsb_dps * deg,
            rng,
        }
    }

    /// The bias at power-on, rad/s (sensor frame).
    pub fn bias(&self) -> [f64; 3] {
        self.bias
    }

    /// The bias at `t_us`, rad/s (sensor frame).
    pub fn bias_at(&self, t_us: Micros) -> [f64; 3] {
        let warmed = self.temperature_c(t_us) - self.start_c;
        core::array::from_fn(|axis| self.bias[axis] + self.tempco[axis] * warmed)
    }

    /// The relative scale-factor error per axis.
    pub fn scale_error(&self) -> [f64; 3] {
        self.scale_error
    }

    /// The die temperature at `t_us`, °C.
    pub fn temperature_c(&self, t_us: Micros) -> f64 {
        let t = t_us as f64 * 1e-6;
        self.start_c + self.warm_up_c * (1.0 - (-t / WARM_UP_TAU_S).exp())
    }

    /// The reading at `t_us` for a true body rate `rate` (rad/s).
    pub fn sample(&mut self, t_us: Micros, rate: [f64; 3]) -> GyroSample {
        let bias = self.bias_at(t_us);
        let mut out = [0.0f32; 3];
        for (axis, o) in out.iter_mut().enumerate() {
            let measured = rate[axis] * (1.0 + self.scale_error[axis]);
            let mut value = measured + bias[axis] + self.sigma * self.rng.gaussian();
            if self.lsb > 0.0 {
                value = (value / self.lsb).round() * self.lsb;
            }
            *o = value as f32;
        }
        GyroSample { t_us, rate: out }
    }
}

/// HRLV-EZ4-like sonar: range along the sensor axis, 1 mm steps, 300 mm
/// minimum, 5 m maximum, noise, dropouts and outliers.
#[derive(Clone, Debug)]
pub struct SonarModel {
    params: NoiseParams,
    rng: Rng,
}

impl SonarModel {
    /// A sonar whose noise is drawn from `seed`.
    pub fn new(params: &NoiseParams, seed: u64) -> Self {
        Self {
            params: *params,
            rng: Rng::substream(seed, 3),
        }
    }

    /// The reading at `t_us` for the camera at `pose`, or `None` (dropout).
    pub fn sample(&mut self, t_us: Micros, pose: &Pose) -> Option<RangeSample> {
        let p = self.params;
        let dropout = self.rng.uniform() < p.sonar_dropout;
        let outlier = self.rng.uniform() < p.sonar_outlier;
        let noise = p.sonar_sigma_m * self.rng.gaussian();
        let true_range = true_range(pose);
        let spurious = self.rng.uniform();
        if dropout {
            return None;
        }
        let distance = if outlier {
            // Half lost echoes (maximum range), half early echoes.
            if spurious < 0.5 {
                SONAR_MAX_M
            } else {
                SONAR_MIN_M + (true_range - SONAR_MIN_M).max(0.0) * spurious
            }
        } else {
            true_range + noise
        };
        let mm = (distance.clamp(SONAR_MIN_M, SONAR_MAX_M) * 1000.0).round();
        Some(RangeSample {
            t_us,
            distance_m: (mm / 1000.0) as f32,
        })
    }
}

/// Distance from the camera to the ground along the optical axis, m.
pub fn true_range(pose: &Pose) -> f64 {
    let r = pose.rotation();
    pose.altitude / r[2][2].max(1e-3)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_gyro_reads_a_scaled_rate_and_a_bias_that_warms_up() {
        let params = NoiseParams {
            gyro_density_dps: 0.0,
            gyro_lsb_dps: 0.0,
            ..NoiseLevel::Nominal.params()
        };
        let deg = std::f64::consts::PI / 180.0;
        for seed in 1..20 {
            let mut gyro = GyroModel::new(&params, seed);
            let scale = gyro.scale_error();
            assert!(scale.iter().all(|s| s.abs() <= 0.01), "{scale:?}");
            let (t0, t1) = (1_000_000, 300_000_000);
            let warmed = gyro.temperature_c(t1) - gyro.temperature_c(t0);
            assert!(warmed > 0.9 * 4.0 && warmed < 4.0, "{warmed} °C");
            let rate = [0.5, -0.25, 1.0];
            let reading = gyro.sample(t1, rate);
            let bias = gyro.bias_at(t1);
            for axis in 0..3 {
                let expected = rate[axis] * (1.0 + scale[axis]) + bias[axis];
                let read = f64::from(reading.rate[axis]);
                assert!((read - expected).abs() < 1e-6, "axis {axis}");
                let drift = bias[axis] - gyro.bias_at(t0)[axis];
                assert!(drift.abs() <= 0.02 * deg * warmed + 1e-12, "axis {axis}");
            }
        }
    }
}
