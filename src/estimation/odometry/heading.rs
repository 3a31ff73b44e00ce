//! Heading: the gyro bias calibrated in still periods and refined with the
//! image, and which sensor the yaw follows.
//!
//! The image measures the rotation about the optical axis in every frame,
//! but CME's 2-px vectors leave each frame's angle a few 1e-4 rad off (with
//! a small bias under steady translation and a dead zone for slow turns):
//! integrated, that is several tenths of a degree in half a minute. The
//! gyro is about ten times quieter per frame; its weaknesses are its bias,
//! 0.5–10 °/s on an L3GD20H, and its scale factor (the sensitivity moves by
//! ±2 % over temperature: a 1 % error is 1 % of every turn). [`Heading`]
//! tracks the bias of each axis and the scale factor about z with Kalman
//! filters fed by
//! - still periods ([`RestDetector`]): while image and gyro are still for
//!   at least [`HeadingConfig::rest_min_s`], the gyro reads its bias alone,
//!   to ~0.01 °/s within a second (the vehicle stands still after power-on);
//! - turns seen by the image, weighted with the image's per-frame error:
//!   gyro rate minus image rate on slow turns measures the bias, gyro rate
//!   over image rate on fast ones the scale (an image rate far off the
//!   prediction is ignored).
//!
//! Once the bias is known to [`HeadingConfig::trust_sigma`] the yaw follows
//! the gyro, divided by the estimated scale; until then it follows the
//! image.

/// Settings of the heading filter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HeadingConfig {
    /// Shortest still period (s) whose gyro readings calibrate the bias.
    pub rest_min_s: f32,
    /// Readings taken this long (s) before motion was detected are not used:
    /// motion starts slowly, below what image and gyro see at once.
    pub rest_guard_s: f32,
    /// Error (rad, 1σ) of the image's rotation angle in one frame.
    pub image_angle_sigma: f32,
    /// Image rotation rates above this (rad/s) do not update the bias but
    /// the scale: the 2-px vectors read large rotations off by a fraction
    /// of a percent, which would pass for bias.
    pub image_rate_gate: f32,
    /// Random walk of the gyro bias (rad/s/√s): how fast it may drift.
    pub bias_drift: f32,
    /// Uncertainty (rad/s, 1σ) below which an axis' bias counts as
    /// calibrated; about z the yaw then follows the gyro.
    pub trust_sigma: f32,
    /// Uncertainty (rad/s, 1σ) of the bias before any measurement.
    pub prior_sigma: f32,
    /// Uncertainty (relative, 1σ) of the z scale factor before any
    /// measurement; 0 takes the scale as exact.
    pub scale_prior_sigma: f32,
}

impl Default for HeadingConfig {
    fn default() -> Self {
        Self {
            rest_min_s: 1.0,
            rest_guard_s: 0.3,
            image_angle_sigma: 6e-4,
            image_rate_gate: 0.2,
            bias_drift: 3e-5,
            trust_sigma: 4e-4,
            // The L3GD20H's zero-rate level: ±10 °/s.
            prior_sigma: 10f32.to_radians(),
            scale_prior_sigma: 0.02,
        }
    }
}

/// Gyro rate deviation (rad/s, 0.15 °/s) always accepted as still.
const STILL_FLOOR: f32 = 2.6e-3;
/// Deviation accepted while the run is too short to know the noise (1 °/s).
const STILL_START: f32 = 1.75e-2;
/// Deviation accepted in units of the measured per-interval noise.
const STILL_SIGMAS: f32 = 5.0;
/// A turn teaches the scale only when the gyro says it turned the image by
/// at least this many of the field's vector steps per frame at half the
/// frame's smaller side: below, 2-px vectors (CME) read the rotation short
/// (at 30 fps no turn fast enough to teach the scale is that slow).
const SCALE_MIN_STEPS: f32 = 0.6;
/// Innovations beyond this many standard deviations are outliers.
const OUTLIER_SIGMAS: f32 = 4.0;
/// Intervals a run needs before its noise estimate is used.
const NOISE_MIN_INTERVALS: u32 = 8;
/// Intervals of a still run after which its mean serves as a provisional bias.
pub const PROVISIONAL_INTERVALS: u32 = 2;
/// Still intervals waiting for the guard time to pass.
const PENDING: usize = 256;

/// The image's rotation about the optical axis over one frame interval.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ImageTurn {
    /// Rotation rate (rad/s).
    pub rate: f32,
    /// The smallest rotation (rad) the field resolves in one frame: its
    /// vector step at half the frame's smaller side (0: continuous).
    pub resolution: f32,
}

/// One frame interval's mean gyro rate.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Interval {
    /// Mean rate over the interval (rad/s, bias not removed).
    rate: [f32; 3],
    /// End of the interval, seconds since the start of the run.
    end_s: f32,
}

/// What one frame says about the camera standing still.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageMotion {
    /// The image did not move.
    Still,
    /// The image moved: a still run ends.
    Moving,
    /// No vectors (an intra frame): the gyro decides.
    Unseen,
    /// Vectors that moved but without a consensus: they cannot tell a
    /// standing vehicle over weak texture from a steady turn, so a still
    /// run goes on through the frame (unless the gyro moves) but does not
    /// take its reading; a run needs [`NOISE_MIN_INTERVALS`] readings
    /// besides its length.
    Unclear,
}

/// A still reading ready for the bias estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StillReading {
    /// Mean gyro rate over one frame interval (rad/s, bias not removed).
    pub rate: [f32; 3],
    /// Variance of such a reading (rad²/s²), measured over the still run.
    pub variance: [f32; 3],
}

/// Finds runs of frames in which neither the image nor the gyro moves and
/// hands out their gyro readings once the run is long enough; readings
/// from the last [`HeadingConfig::rest_guard_s`] before motion are dropped.
#[derive(Clone, Debug, Default)]
pub struct RestDetector {
    /// Length of the current still run (s).
    run_s: f32,
    /// Intervals in the run.
    count: u32,
    /// Mean interval rate over the run.
    mean: [f32; 3],
    /// Sum of squared differences of consecutive interval rates.
    diff_sq: [f32; 3],
    /// The previous interval's rate.
    last: [f32; 3],
    /// Still intervals younger than the guard time, or all of them while
    /// the run is shorter than the minimum (the oldest make room).
    pending: heapless::Deque<Interval, PENDING>,
}

impl RestDetector {
    /// Feeds one frame interval: its mean gyro `rate` (rad/s, bias not
    /// removed), length `dt` (s) and what the image showed. Still readings
    /// old enough are passed to `accept`.
    pub fn step(
        &mut self,
        rate: [f32; 3],
        dt: f32,
        image: ImageMotion,
        config: &HeadingConfig,
        mut accept: impl FnMut(StillReading),
    ) {
        if image == ImageMotion::Moving || !self.gyro_still(rate) {
            self.reset();
            return;
        }
        if image == ImageMotion::Unclear {
            // The run goes on, without the reading.
            self.run_s += dt;
            return;
        }
        self.add(rate, dt);
        let variance = self.reading_variance();
        let long_enough = self.run_s >= config.rest_min_s && self.count >= NOISE_MIN_INTERVALS;
        while let Some(oldest) = self.pending.front().copied() {
            let old_enough = self.run_s - oldest.end_s >= config.rest_guard_s;
            if !(long_enough && old_enough) {
                break;
            }
            self.pending.pop_front();
            accept(StillReading {
                rate: oldest.rate,
                variance,
            });
        }
    }

    /// Ends the run under way.
    fn reset(&mut self) {
        self.run_s = 0.0;
        self.count = 0;
        self.mean = [0.0; 3];
        self.diff_sq = [0.0; 3];
        self.pending.clear();
    }

    /// Whether `rate` stays within the run's noise of the run's mean.
    fn gyro_still(&self, rate: [f32; 3]) -> bool {
        if self.count == 0 {
            return rate.iter().all(|r| r.is_finite());
        }
        let variance = self.reading_variance();
        (0..3).all(|axis| {
            let limit = if self.count >= NOISE_MIN_INTERVALS {
                (STILL_SIGMAS * libm::sqrtf(variance[axis])).max(STILL_FLOOR)
            } else {
                STILL_START
            };
            libm::fabsf(rate[axis] - self.mean[axis]) <= limit
        })
    }

    fn add(&mut self, rate: [f32; 3], dt: f32) {
        self.count += 1;
        let n = self.count as f32;
        for (axis, &r) in rate.iter().enumerate() {
            if self.count > 1 {
                let d = r - self.last[axis];
                self.diff_sq[axis] += d * d;
            }
            self.mean[axis] += (r - self.mean[axis]) / n;
        }
        self.last = rate;
        self.run_s += dt;
        let interval = Interval {
            rate,
            end_s: self.run_s,
        };
        if self.pending.is_full() {
            self.pending.pop_front();
        }
        // Room was made just above.
        let _ = self.pending.push_back(interval);
    }

    /// Variance of one interval's rate: half the mean squared difference
    /// of consecutive intervals (blind to a slow trend of the bias).
    fn reading_variance(&self) -> [f32; 3] {
        let pairs = self.count.saturating_sub(1).max(1) as f32;
        self.diff_sq.map(|s| s / (2.0 * pairs))
    }
}

/// The gyro bias on all three axes as far as still periods and the image
/// tell it, and whether the yaw may follow the gyro.
///
/// Still periods measure the bias on every axis; the image only about z.
/// An axis whose bias is known to [`HeadingConfig::trust_sigma`] is
/// "calibrated"; the drift lets that lapse after a few minutes without a
/// new still period or, about z, without slow turns.
#[derive(Clone, Debug)]
pub struct Heading {
    config: HeadingConfig,
    /// Bias estimate per axis (rad/s).
    bias: [f32; 3],
    /// Its variance (rad²/s²).
    variance: [f32; 3],
    /// Relative error of the gyro's z scale factor (it reads `1 + scale`
    /// times the true rate).
    scale: f32,
    /// Its variance.
    scale_variance: f32,
    /// Whether the image may update the z bias and scale.
    learn_from_image: bool,
    rest: RestDetector,
}

impl Heading {
    /// A filter starting from `bias` (rad/s) with uncertainty `sigma`
    /// (rad/s) per axis; `learn_from_image` lets slow turns refine z.
    pub fn new(
        config: HeadingConfig,
        bias: [f32; 3],
        sigma: [f32; 3],
        learn_from_image: bool,
    ) -> Self {
        Self {
            config,
            bias,
            variance: sigma.map(|s| s * s),
            scale: 0.0,
            scale_variance: config.scale_prior_sigma * config.scale_prior_sigma,
            learn_from_image,
            rest: RestDetector::default(),
        }
    }

    /// The z bias estimate (rad/s).
    pub fn bias(&self) -> f32 {
        self.bias[2]
    }

    /// The bias of `axis` (0–2) if it is calibrated.
    pub fn calibrated(&self, axis: usize) -> Option<f32> {
        let trust = self.config.trust_sigma * self.config.trust_sigma;
        (self.variance[axis] <= trust).then_some(self.bias[axis])
    }

    /// The mean rate of `axis` over the still run under way, once it has
    /// [`PROVISIONAL_INTERVALS`]: the bias to use before the run is long
    /// enough to calibrate.
    pub fn provisional(&self, axis: usize) -> Option<f32> {
        (self.rest.count >= PROVISIONAL_INTERVALS).then_some(self.rest.mean[axis])
    }

    /// The z rate the gyro's bias-corrected `reading` stands for (rad/s or
    /// an angle): the reading divided by the estimated scale.
    pub fn unscaled(&self, reading: f32) -> f32 {
        reading / (1.0 + self.scale)
    }

    /// The estimated relative error of the gyro's z scale factor.
    pub fn scale_error(&self) -> f32 {
        self.scale
    }

    /// Uncertainty of the z bias estimate (rad/s, 1σ).
    pub fn sigma(&self) -> f32 {
        libm::sqrtf(self.variance[2])
    }

    /// Whether the z bias is known well enough for the yaw to follow the gyro.
    pub fn gyro_trusted(&self) -> bool {
        self.calibrated(2).is_some()
    }

    /// Feeds one frame interval of `dt` s: the mean gyro `rate` (rad/s, bias
    /// not removed; `None` without a gyro), what the image showed of
    /// standing still and its rotation about the optical axis, if measured.
    pub fn update(
        &mut self,
        rate: Option<[f32; 3]>,
        dt: f32,
        image: ImageMotion,
        image_turn: Option<ImageTurn>,
    ) {
        let drift = self.config.bias_drift * self.config.bias_drift * dt;
        self.variance.iter_mut().for_each(|v| *v += drift);
        let Some(rate) = rate else {
            self.rest.reset();
            return;
        };
        let (bias, variance) = (&mut self.bias, &mut self.variance);
        self.rest
            .step(rate, dt, image, &self.config, |reading: StillReading| {
                for axis in 0..3 {
                    let (z, r) = (reading.rate[axis], reading.variance[axis]);
                    kalman(&mut bias[axis], &mut variance[axis], z, r);
                }
            });
        if let Some(image) = image_turn.filter(|_| self.learn_from_image) {
            self.learn_from_turn(rate[2], image, dt);
        }
    }

    /// Updates the z bias (slow turns) or scale (fast turns the image
    /// resolves, see [`SCALE_MIN_STEPS`]) with the gyro's mean `rate` and the
    /// image's turn over an interval of `dt` s; an image rate far off the
    /// prediction is ignored.
    fn learn_from_turn(&mut self, rate: f32, turn: ImageTurn, dt: f32) {
        let sigma = self.config.image_angle_sigma / dt.max(1e-3);
        let image = turn.rate;
        // How far the frame turned, by the gyro: a wrong fit would take
        // the image's own angle past the threshold.
        let turned = ((rate - self.bias[2]) * dt).abs();
        let resolved = turned >= SCALE_MIN_STEPS * turn.resolution;
        if image.abs() <= self.config.image_rate_gate {
            let z = rate - (1.0 + self.scale) * image;
            let r = sigma * sigma + image * image * self.scale_variance;
            gated_kalman(&mut self.bias[2], &mut self.variance[2], z, r);
        } else if resolved && self.scale_variance > 0.0 {
            // (rate − bias) / image − 1 is the scale error, to the image's
            // error and the bias' uncertainty over the image rate.
            let z = (rate - self.bias[2]) / image - 1.0;
            let r = (sigma * sigma + self.variance[2]) / (image * image);
            gated_kalman(&mut self.scale, &mut self.scale_variance, z, r);
        }
    }
}

/// [`kalman`], ignoring a measurement further than [`OUTLIER_SIGMAS`] from
/// the estimate.
fn gated_kalman(value: &mut f32, variance: &mut f32, z: f32, r: f32) {
    let innovation = z - *value;
    if innovation * innovation <= OUTLIER_SIGMAS * OUTLIER_SIGMAS * (*variance + r) {
        kalman(value, variance, z, r);
    }
}

/// Scalar Kalman update of `value` (variance `variance`) with a
/// measurement `z` of variance `r`; non-finite measurements are ignored.
fn kalman(value: &mut f32, variance: &mut f32, z: f32, r: f32) {
    if !(z.is_finite() && r.is_finite()) {
        return;
    }
    let gain = *variance / (*variance + r.max(1e-12));
    *value += gain * (z - *value);
    *variance *= 1.0 - gain;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimation::motion::ransac::SplitMix64;

    /// Gaussian noise for the synthetic gyro readings (Box-Muller).
    struct Rng(SplitMix64);

    impl Rng {
        fn new(seed: u64) -> Self {
            Self(SplitMix64::new(seed))
        }

        fn uniform(&mut self) -> f64 {
            (self.0.next_u64() >> 11) as f64 / (1u64 << 53) as f64
        }

        fn gaussian(&mut self) -> f64 {
            let u1 = 1.0 - self.uniform();
            let u2 = self.uniform();
            libm::sqrt(-2.0 * libm::log(u1)) * libm::cos(core::f64::consts::TAU * u2)
        }
    }

    const DT: f32 = 1.0 / 30.0;

    /// A turn at `rate` seen by vectors of continuous resolution.
    fn seen(rate: f32) -> Option<ImageTurn> {
        Some(ImageTurn {
            rate,
            resolution: 0.0,
        })
    }

    /// The image's verdict on a frame that does or does not move.
    fn moving(moves: bool) -> ImageMotion {
        if moves {
            ImageMotion::Moving
        } else {
            ImageMotion::Still
        }
    }

    /// Interval means of a gyro with `bias` about z and white noise.
    fn reading(rng: &mut Rng, bias: f32, true_rate: f32) -> [f32; 3] {
        let sigma = 7e-4;
        [0.0, 0.0, bias + true_rate].map(|r| r + sigma * rng.gaussian() as f32)
    }

    #[test]
    fn a_still_second_calibrates_the_bias() {
        let mut rng = Rng::new(7);
        let mut heading = Heading::new(HeadingConfig::default(), [0.0; 3], [0.17; 3], true);
        for _ in 0..60 {
            let r = reading(&mut rng, 0.03, 0.0);
            heading.update(Some(r), DT, ImageMotion::Still, seen(0.0));
        }
        assert!(heading.gyro_trusted(), "σ {}", heading.sigma());
        assert!((heading.bias() - 0.03).abs() < 4e-4, "{}", heading.bias());
    }

    #[test]
    fn too_short_a_rest_and_motion_do_not_calibrate() {
        let mut rng = Rng::new(8);
        let config = HeadingConfig::default();
        let mut heading = Heading::new(config, [0.0; 3], [0.17; 3], false);
        // Stops of 0.8 s between turns: never long enough.
        for k in 0..300 {
            let turning = (k / 24) % 2 == 1;
            let rate = if turning { 0.5 } else { 0.0 };
            let r = reading(&mut rng, 0.03, rate);
            heading.update(Some(r), DT, moving(turning), None);
        }
        assert!(!heading.gyro_trusted(), "bias {}", heading.bias());
        assert_eq!(heading.bias(), 0.0);
    }

    #[test]
    fn frames_without_consensus_neither_end_a_still_run_nor_give_readings() {
        let config = HeadingConfig::default();
        // 2 s at rest over weak texture, where two fits in three fail: the
        // still frames among them calibrate.
        let mut rng = Rng::new(12);
        let mut heading = Heading::new(config, [0.0; 3], [0.17; 3], false);
        for k in 0..60 {
            let image = [
                ImageMotion::Still,
                ImageMotion::Unclear,
                ImageMotion::Unclear,
            ][k % 3];
            heading.update(Some(reading(&mut rng, 0.03, 0.0)), DT, image, None);
        }
        assert!(heading.gyro_trusted(), "σ {}", heading.sigma());
        assert!((heading.bias() - 0.03).abs() < 4e-4, "{}", heading.bias());
        // A steady turn whose fits mostly fail looks still to the gyro
        // alone; the frames that do fit say it moves.
        let mut heading = Heading::new(config, [0.0; 3], [0.17; 3], false);
        for k in 0..300 {
            let image = [ImageMotion::Moving, ImageMotion::Unclear][usize::from(k % 5 != 0)];
            heading.update(Some(reading(&mut rng, 0.03, 0.2)), DT, image, None);
        }
        assert!(!heading.gyro_trusted(), "bias {}", heading.bias());
    }

    #[test]
    fn readings_just_before_motion_are_dropped() {
        let mut rng = Rng::new(9);
        let config = HeadingConfig::default();
        let mut heading = Heading::new(config, [0.0; 3], [0.17; 3], false);
        // 2 s still, then a turn ramping up slower than the detector sees.
        for k in 0..120 {
            let t = k as f32 * DT;
            let rate = if t < 2.0 { 0.0 } else { 0.05 * (t - 2.0) };
            let r = reading(&mut rng, -0.02, rate);
            heading.update(Some(r), DT, moving(rate.abs() >= 0.005), None);
        }
        assert!(heading.gyro_trusted());
        assert!((heading.bias() + 0.02).abs() < 4e-4, "{}", heading.bias());
    }

    #[test]
    fn slow_turns_teach_the_bias_through_the_image() {
        let mut rng = Rng::new(10);
        let mut heading = Heading::new(HeadingConfig::default(), [0.0; 3], [0.17; 3], true);
        for k in 0..12000 {
            let rate = 0.1 * (k as f32 * 0.01).sin();
            let image = rate + 6e-4 / DT * rng.gaussian() as f32;
            let r = reading(&mut rng, 0.04, rate);
            heading.update(Some(r), DT, ImageMotion::Moving, seen(image));
        }
        assert!((heading.bias() - 0.04).abs() < 1e-3, "{}", heading.bias());
        assert!(heading.gyro_trusted(), "σ {}", heading.sigma());
    }

    #[test]
    fn fast_turns_teach_the_scale_factor_and_slow_ones_the_bias_despite_it() {
        let mut rng = Rng::new(11);
        let mut heading = Heading::new(HeadingConfig::default(), [0.0; 3], [0.17; 3], true);
        // A gyro reading 1.5 % long; turns of up to 0.6 rad/s both ways.
        for k in 0..3000 {
            let rate = 0.6 * (k as f32 * 0.01).sin();
            let image = rate + 6e-4 / DT * rng.gaussian() as f32;
            let mut r = reading(&mut rng, 0.04, 0.0);
            r[2] += 1.015 * rate;
            heading.update(Some(r), DT, ImageMotion::Moving, seen(image));
        }
        let scale = heading.scale_error();
        assert!((scale - 0.015).abs() < 3e-3, "scale error {scale}");
        assert!((heading.bias() - 0.04).abs() < 1e-3, "{}", heading.bias());
        let unscaled = heading.unscaled(1.0 + scale);
        assert!((unscaled - 1.0).abs() < 1e-6, "{unscaled}");
    }

    #[test]
    fn turns_the_field_cannot_resolve_do_not_teach_the_scale() {
        // 0.3 rad/s at 90 fps turns the frame's edge by 0.8 px per frame:
        // less than half a 2-px step, more than a quarter-pel one.
        let dt = 1.0 / 90.0;
        for (step_px, learns) in [(2.0, false), (0.25, true)] {
            let mut heading = Heading::new(HeadingConfig::default(), [0.0; 3], [1e-4; 3], true);
            let turn = ImageTurn {
                rate: 0.3,
                resolution: step_px / 240.0,
            };
            for _ in 0..300 {
                heading.update(
                    Some([0.0, 0.0, 0.3 * 1.015]),
                    dt,
                    ImageMotion::Moving,
                    Some(turn),
                );
            }
            let scale = heading.scale_error();
            assert_eq!(
                scale > 0.01,
                learns,
                "step {step_px} px: scale error {scale}"
            );
        }
    }

    #[test]
    fn image_rates_far_off_the_gyro_and_bad_readings_are_ignored() {
        let mut heading = Heading::new(HeadingConfig::default(), [0.01; 3], [0.01; 3], true);
        // A fast turn read at half the gyro's rate, a slow one not seen.
        heading.update(Some([0.0, 0.0, 1.0]), DT, ImageMotion::Moving, seen(0.5));
        heading.update(Some([0.0, 0.0, 0.15]), DT, ImageMotion::Moving, seen(0.0));
        heading.update(
            Some([0.0, 0.0, f32::NAN]),
            DT,
            ImageMotion::Moving,
            seen(0.0),
        );
        assert_eq!((heading.bias(), heading.scale_error()), (0.01, 0.0));
        // Without a gyro the uncertainty only grows.
        let before = heading.sigma();
        heading.update(None, DT, ImageMotion::Still, seen(0.0));
        assert!(heading.sigma() > before);
    }
}
