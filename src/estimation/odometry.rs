//! Odometry: similarity fit + range + gyro + frame interval → metric body
//! velocity, yaw, scale change, quality and integrated position.
//!
//! [`Pipeline`] is created once and fed one [`MotionField`] per frame
//! interval. Per frame it undistorts the correspondences, removes the
//! roll/pitch rotation measured by the gyro, fits a similarity previous →
//! current with RANSAC and turns it into metric motion with the range.
//! The yaw follows the gyro once [`heading`] knows its bias, the image
//! until then.

pub mod heading;

use nalgebra::{UnitQuaternion, Vector3};

use crate::estimation::flow::{ExpectedMotion, MotionField, MAX_VECTORS};
use crate::estimation::motion::camera::UndistortMap;
use crate::estimation::motion::gyro::{self, Derotation, IntervalRotation};
use crate::estimation::motion::{CameraModel, Fit, Ransac, RansacConfig};
use crate::estimation::time::Micros;
use crate::estimation::{GyroSample, RangeLimits, RangeSample};
use heading::{Heading, HeadingConfig, ImageMotion, ImageTurn};

/// The estimate for one frame interval, in the sensor frame (x right in the
/// image, y down in the image, z along the optical axis towards the ground).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Estimate {
    /// Timestamp of the current frame, CLOCK_MONOTONIC µs.
    pub t_us: Micros,
    /// Interval since the previous frame in µs.
    pub dt_us: u32,
    /// Flow angle over the interval about the sensor x and y axes (rad,
    /// right-hand rule, not gyro-compensated): under pure rotation it equals
    /// the integrated gyro angle. Only meaningful when `quality > 0`.
    pub flow_rad: [f32; 2],
    /// Integrated gyro angle over the interval about x, y, z (rad), about x
    /// and y corrected with the pipeline's online gyro bias estimate, about z
    /// only with the configured bias (the online z bias comes from the image);
    /// `None` without a gyro (or samples not covering the interval).
    pub gyro_rad: Option<[f32; 3]>,
    /// Metric velocity of the sensor over the ground along x and y (m/s);
    /// only with status `Ok` (0 without a range).
    pub velocity: [f32; 2],
    /// Rotation rate about the optical axis (rad/s): from the gyro once its
    /// bias is known ([`heading`]), from the image until then.
    pub yaw_rate: f32,
    /// Integrated yaw since start (rad).
    pub yaw: f32,
    /// Scale change of the image over the interval (1 = no change).
    pub scale: f32,
    /// Quality 0–255 of the image motion (flow angles, yaw), whether or not
    /// a range is known; 0 means the frame failed and the motion values are
    /// void.
    pub quality: u8,
    /// Number of RANSAC inliers.
    pub inliers: u16,
    /// Integrated position in the local frame (x, y in metres), fixed at the
    /// first frame's heading.
    pub position: [f32; 2],
    /// Tilt-corrected distance to the ground used for scaling (m), if known.
    pub distance_m: Option<f32>,
    /// What happened to the frame; anything but `Ok` and `NoRange` comes
    /// with quality 0.
    pub status: FrameStatus,
}

/// Outcome of one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum FrameStatus {
    /// Motion measured.
    #[default]
    Ok,
    /// The field is empty: first or intra frame, or every vector rejected.
    NoMotionInfo,
    /// The current timestamp is not after the previous one, or the interval
    /// exceeds [`PipelineConfig::max_interval_us`].
    BadInterval,
    /// Fewer usable vectors than [`PipelineConfig::min_vectors`].
    TooFewVectors,
    /// No consistent motion (too few inliers or too low an inlier ratio).
    NoConsensus,
    /// The image motion was measured (flow, yaw, quality > 0) but there is
    /// no valid range, so there is no metric velocity.
    NoRange,
    /// The fit found a consensus, but its velocity differs from the last
    /// measured one by more than [`PipelineConfig::max_acceleration`]
    /// allows: the whole view matched one period of a periodic texture off.
    Implausible,
}

/// Settings of the estimation pipeline.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PipelineConfig {
    /// Camera intrinsics and distortion.
    pub camera: CameraModel,
    /// Robust fit settings (threshold in ideal pixels).
    pub ransac: RansacConfig,
    /// CME vectors with a larger SAD are dropped by the selection
    /// ([`crate::estimation::flow::cme::select`]).
    pub max_sad: u16,
    /// Fewest vectors a frame needs.
    pub min_vectors: usize,
    /// Fewest inliers a fit needs.
    pub min_inliers: usize,
    /// Smallest inlier ratio a fit needs.
    pub min_inlier_ratio: f32,
    /// Inlier count at and above which quality is limited only by the ratio.
    pub full_quality_inliers: usize,
    /// Flow-rate precision (rad/s, one σ) the field's rounding may leave
    /// without reducing quality. A field rounded to steps of `s` px over a
    /// frame interval `dt` is known to `s/√12` px, i.e. `s/(√12·f·dt)`
    /// rad/s; beyond this value quality falls in proportion (CME's 2 px
    /// at 30 fps keeps full quality, at 90 fps about a third).
    pub full_quality_rate_sigma: f32,
    /// A range reading older than this is not used ([`latest_range`]).
    pub range_timeout_us: Micros,
    /// The rangefinder's shortest reading (m): it reads this for every
    /// closer target too, so a reading there only bounds the distance.
    /// Below it the range is carried on with the image scale change
    /// instead (see [`Pipeline::process_reading`]); `None` takes every
    /// reading as a distance.
    pub range_floor_m: Option<f32>,
    /// Gyro rates are held at most this long beyond the last sample.
    pub gyro_extrapolation_us: Micros,
    /// Longest frame interval accepted.
    pub max_interval_us: Micros,
    /// Time constant (s) of the leak of the gyro tilt estimate to level.
    pub tilt_leak_s: f32,
    /// After a failed frame the position keeps moving with the last good
    /// velocity for at most this long since that measurement.
    pub hold_max_us: Micros,
    /// Time constant (s) of the online roll/pitch gyro bias estimate (see
    /// [`GyroBias`]); `None` turns the online estimates off, including the
    /// image's part in the z bias (for a gyro calibrated beforehand, or
    /// motion that keeps turning one way).
    pub gyro_bias_tau_s: Option<f32>,
    /// The largest horizontal acceleration (m/s²) a frame's velocity may
    /// imply against the last measured one, beyond what the field's
    /// resolution allows (two vector steps and a pixel per frame); a frame
    /// beyond it is [`FrameStatus::Implausible`], `None` accepts any. Only
    /// with a gyro: without one the velocity still holds the rotation's flow.
    pub max_acceleration: Option<f32>,
    /// A gyro bias known beforehand (rad/s, e.g. from a calibration at
    /// rest); the online estimate starts from it instead of from scratch.
    /// With the online estimates off it is trusted as exact.
    pub gyro_bias: Option<[f32; 3]>,
    /// The gyro calibration in still periods, the z bias learnt from the
    /// image, and when the yaw follows the gyro.
    pub heading: HeadingConfig,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            camera: CameraModel::default(),
            ransac: RansacConfig::default(),
            max_sad: 6000,
            min_vectors: 20,
            min_inliers: 12,
            min_inlier_ratio: 0.25,
            full_quality_inliers: 100,
            full_quality_rate_sigma: 0.035,
            range_timeout_us: 500_000,
            range_floor_m: Some(RangeLimits::default().min_m),
            gyro_extrapolation_us: 5_000,
            max_interval_us: 500_000,
            tilt_leak_s: 2.0,
            hold_max_us: 100_000,
            // 1 g: a multicopter tilted 45°, past what a flow-held one does.
            max_acceleration: Some(10.0),
            gyro_bias_tau_s: Some(30.0),
            gyro_bias: None,
            heading: HeadingConfig::default(),
        }
    }
}

/// Readings that vote on the latest one in [`latest_range`].
pub const RANGE_VOTERS: usize = 3;

/// The range to use at `t_us`: the latest valid reading taken at or before
/// `t_us` and not older than `timeout_us`, unless it disagrees with the
/// median of the last three valid readings in that window (by more than
/// 10 % + 5 cm): then the median. This drops the isolated outliers of
/// ultrasonic sensors (a late echo, a max-range reading) without the lag a
/// plain median adds. `readings` must be sorted by time; invalid distances
/// (not finite or not positive) are skipped.
pub fn latest_range(readings: &[RangeSample], t_us: Micros, timeout_us: Micros) -> Option<f32> {
    latest_range_reading(readings, t_us, timeout_us).map(|r| r.distance_m)
}

/// [`latest_range`] with the time of the reading it picked.
pub fn latest_range_reading(
    readings: &[RangeSample],
    t_us: Micros,
    timeout_us: Micros,
) -> Option<RangeSample> {
    let upto = readings.partition_point(|r| r.t_us <= t_us);
    let mut recent = [RangeSample::default(); RANGE_VOTERS];
    let mut n = 0;
    for r in readings[..upto]
        .iter()
        .rev()
        .take_while(|r| t_us - r.t_us <= timeout_us)
        .filter(|r| valid_range(r.distance_m))
        .take(RANGE_VOTERS)
    {
        recent[n] = *r;
        n += 1;
    }
    let latest = *recent.first().filter(|_| n > 0)?;
    if n < RANGE_VOTERS {
        return Some(latest);
    }
    recent.sort_unstable_by(|a, b| a.distance_m.total_cmp(&b.distance_m));
    let median = recent[RANGE_VOTERS / 2];
    let tolerance = 0.1 * median.distance_m + 0.05;
    if libm::fabsf(latest.distance_m - median.distance_m) <= tolerance {
        Some(latest)
    } else {
        Some(median)
    }
}

fn valid_range(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

/// Vector steps of the field a frame's translation may jump by in
/// [`Pipeline::plausible`] (a step either way: 2-px CME vectors flip).
const JUMP_STEPS: f32 = 2.0;
/// Pixels a frame's translation may jump by in [`Pipeline::plausible`]
/// beyond the steps: the noise of sub-pixel sources.
const JUMP_FLOOR_PX: f32 = 1.0;

/// Readings this close above [`PipelineConfig::range_floor_m`] count as
/// floor readings (m; the HRLV-EZ4 reads in millimetres).
const FLOOR_TOLERANCE_M: f32 = 0.005;
/// Time constant (s) with which a range carried below the floor returns
/// to it: the image scale change carries a small bias (CME on circles at
/// 0.30 m: about 0.25 % of the distance per second on one run), which
/// this bounds over a long hover below the floor; a dip of a few seconds
/// is followed.
const FLOOR_RELAX_S: f32 = 30.0;

/// Largest image scale change per frame used to carry the range forward.
const MAX_FRAME_LOG_SCALE: f32 = 0.2;

/// The last range reading, carried forward to later frames with the image
/// scale change (the camera-to-ground distance shrinks by `1/s` when the
/// image grows by `s`): this removes the lag of a 10 Hz sonar while the
/// height changes.
#[derive(Clone, Copy, Debug, PartialEq)]
struct RangeAnchor {
    reading: RangeSample,
    /// ln(distance now / distance at the reading).
    log_change: f32,
}

/// Online estimate of the constant gyro bias about x and y (about z see
/// [`heading`]).
///
/// Roll and pitch of a vehicle stay within a few degrees, so over a long
/// window their true rates average to zero: the mean of the measured x/y
/// rates is their bias. The mean runs over a window growing from the first
/// frame up to `tau_s`, then forgets exponentially with that time constant.
/// While the window is shorter than [`BIAS_TRUST_S`] the correction is
/// scaled down in proportion: a mean over a fraction of a wobble period
/// says more about the wobble than about the bias.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GyroBias {
    /// The running mean (rad/s).
    mean: [f32; 2],
    /// Time (s) behind each axis' mean, at most the time constant.
    weight_s: [f32; 2],
}

/// Window length (s) from which the online bias estimate is fully trusted.
pub const BIAS_TRUST_S: f32 = 2.0;

/// Uncertainty (rad/s, 1σ) given to a configured z bias that the online
/// estimate may refine (0.1 °/s: the bias moves with temperature).
const CONFIGURED_BIAS_SIGMA: f32 = 1.75e-3;

impl GyroBias {
    /// A bias known beforehand, trusted as a full window.
    pub fn known(value: [f32; 2], tau_s: f32) -> Self {
        Self {
            mean: value,
            weight_s: [tau_s.max(BIAS_TRUST_S); 2],
        }
    }

    /// The bias to correct with (rad/s).
    pub fn value(&self) -> [f32; 2] {
        core::array::from_fn(|i| self.mean[i] * (self.weight_s[i] / BIAS_TRUST_S).min(1.0))
    }

    /// Adds the observation `rate` (rad/s) of `axis` over `dt` seconds.
    fn observe(&mut self, axis: usize, rate: f32, dt: f32, tau_s: f32) {
        let w = (self.weight_s[axis] + dt).min(tau_s.max(dt));
        self.mean[axis] += dt / w * (rate - self.mean[axis]);
        self.weight_s[axis] = w;
    }
}

/// Undistorted current-frame points by field index. Block-matching sources
/// (CME) give the same block centres every frame, so each is undistorted
/// once.
#[derive(Clone, Debug, Default)]
struct CentreCache {
    /// (raw pixel, normalized ideal point) per field index.
    entries: heapless::Vec<([f32; 2], [f32; 2]), MAX_VECTORS>,
}

impl CentreCache {
    /// The undistorted `raw`, the point at `index` of the field.
    fn undistort(&mut self, index: usize, raw: [f32; 2], map: &UndistortMap) -> [f32; 2] {
        match self.entries.get_mut(index) {
            Some((key, ideal)) if *key == raw => *ideal,
            Some(entry) => {
                *entry = (raw, map.undistort(raw));
                entry.1
            }
            None => {
                let ideal = map.undistort(raw);
                // Indices arrive in order, so `index == len` here; a field
                // never exceeds the capacity.
                let _ = self.entries.push((raw, ideal));
                ideal
            }
        }
    }
}

/// Metric motion measured over one interval.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Motion {
    velocity: [f32; 2],
    yaw_rate: f32,
    t_us: Micros,
}

/// The integrated yaw as two sums (rad).
#[derive(Clone, Copy, Debug, Default)]
struct YawSums {
    /// Turns measured by the image or held over a gap (wrapped).
    other: f32,
    /// The gyro's bias-corrected turns, before the scale correction: in
    /// f64, so that a small turn still adds up after hundreds of turns.
    gyro: f64,
}

impl YawSums {
    /// The yaw (rad, −π..π) with the gyro's turns divided by
    /// `1 + scale_error`.
    fn yaw(&self, scale_error: f32) -> f32 {
        let gyro = self.gyro / (1.0 + f64::from(scale_error));
        let gyro = libm::remainder(gyro, core::f64::consts::TAU) as f32;
        wrap_angle(self.other + gyro)
    }
}

/// The per-frame estimator. Create once; [`Pipeline::process`] allocates
/// nothing.
#[derive(Clone, Debug)]
pub struct Pipeline {
    config: PipelineConfig,
    undistort: UndistortMap,
    centres: CentreCache,
    ransac: Ransac,
    /// Tilt of the camera from level as a rotation vector in body x/y (rad).
    tilt: [f32; 2],
    yaw: YawSums,
    position: [f32; 2],
    last_motion: Option<Motion>,
    /// The last well measured frame's time and image motion.
    last_image_motion: Option<(Micros, ExpectedMotion)>,
    bias: GyroBias,
    heading: Heading,
    range: Option<RangeAnchor>,
}

impl Pipeline {
    /// A pipeline at the origin, level, heading 0.
    pub fn new(config: PipelineConfig) -> Self {
        Self {
            config,
            undistort: UndistortMap::new(config.camera),
            centres: CentreCache::default(),
            ransac: Ransac::new(config.ransac),
            tilt: [0.0; 2],
            yaw: YawSums::default(),
            position: [0.0; 2],
            last_motion: None,
            last_image_motion: None,
            bias: config.gyro_bias.map_or(GyroBias::default(), |b| {
                GyroBias::known([b[0], b[1]], config.gyro_bias_tau_s.unwrap_or(BIAS_TRUST_S))
            }),
            heading: Self::heading(&config),
            range: None,
        }
    }

    /// The bias filter for `config`: from scratch, from a configured bias
    /// to refine, or from a configured bias taken as exact with the online
    /// estimates off.
    fn heading(config: &PipelineConfig) -> Heading {
        let learn = config.gyro_bias_tau_s.is_some();
        let (bias, sigma) = match config.gyro_bias {
            Some(b) if learn => (b, CONFIGURED_BIAS_SIGMA),
            Some(b) => (b, 0.0),
            None => ([0.0; 3], config.heading.prior_sigma),
        };
        Heading::new(config.heading, bias, [sigma; 3], learn)
    }

    /// The current gyro bias estimate (rad/s): about x and y the one
    /// calibrated at rest while it lasts, else the mean of a still period
    /// under way (so that standing still reads as still from its first
    /// frames), else the long-term mean.
    pub fn gyro_bias(&self) -> [f32; 3] {
        let level = self.bias.value();
        let [x, y] = [0, 1].map(|axis| {
            let h = &self.heading;
            h.calibrated(axis)
                .or_else(|| h.provisional(axis))
                .unwrap_or(level[axis])
        });
        [x, y, self.heading.bias()]
    }

    /// The image motion the next frame is expected to show: that of the
    /// last frame measured with at least
    /// [`PipelineConfig::full_quality_inliers`] inliers (and plausible),
    /// unless it is older than [`PipelineConfig::hold_max_us`] by the last
    /// frame processed. Search-based flow estimators start from it
    /// ([`FlowEstimator::expect`](crate::estimation::flow::FlowEstimator::expect)).
    pub fn expected_motion(&self) -> Option<ExpectedMotion> {
        self.last_image_motion.map(|(_, motion)| motion)
    }

    /// Whether the yaw follows the gyro (its z bias is known well enough).
    pub fn yaw_from_gyro(&self) -> bool {
        self.heading.gyro_trusted()
    }

    /// The settings.
    pub fn config(&self) -> &PipelineConfig {
        &self.config
    }

    /// Estimates the motion between the frames at `t_prev_us` and `t_us`.
    ///
    /// `field` holds the correspondences (raw pixels), `gyro` samples
    /// around the interval (sorted; interpolated to its ends), `range_m` the
    /// distance along the optical axis at `t_us`, if known.
    pub fn process(
        &mut self,
        field: &MotionField,
        t_prev_us: Micros,
        t_us: Micros,
        gyro: &[GyroSample],
        range_m: Option<f32>,
    ) -> Estimate {
        let reading = range_m.map(|distance_m| RangeSample { t_us, distance_m });
        self.process_reading(field, t_prev_us, t_us, gyro, reading)
    }

    /// [`Pipeline::process`] with the latest range reading and its time
    /// (see [`latest_range_reading`]): a reading taken before `t_us` is
    /// carried forward with the image scale change, and so is a range
    /// carried below [`PipelineConfig::range_floor_m`] through readings
    /// at the floor.
    pub fn process_reading(
        &mut self,
        field: &MotionField,
        t_prev_us: Micros,
        t_us: Micros,
        gyro: &[GyroSample],
        reading: Option<RangeSample>,
    ) -> Estimate {
        let interval = t_us.checked_sub(t_prev_us).filter(|&dt| dt > 0);
        let mut est = Estimate {
            t_us,
            dt_us: interval.map_or(0, |dt| dt.min(u64::from(u32::MAX)) as u32),
            scale: 1.0,
            ..Estimate::default()
        };
        let Some(dt_us) = interval.filter(|&dt| dt <= self.config.max_interval_us) else {
            return self.fail(est, FrameStatus::BadInterval, None);
        };
        let dt = dt_us as f32 * 1e-6;
        let bias = self.gyro_bias();
        let rotation = self.integrate_gyro(gyro, t_prev_us, t_us, dt);
        est.gyro_rad = rotation.map(|r| self.reported_gyro_angle(r.angle, dt));
        self.update_tilt(rotation.as_ref(), dt);
        let reading = reading.filter(|r| valid_range(r.distance_m));

        let derotation = rotation
            .as_ref()
            .map_or(Derotation::identity(), Derotation::new);
        let fit = self.fit(field, &derotation);
        let scale = fit.as_ref().map_or(1.0, |f| f.model.scale());
        let range = self.carry_range(reading, t_prev_us, t_us, scale);
        let level = self.tilt_rotation().transform_vector(&Vector3::z()).z;
        est.distance_m = range.map(|r| r * level);
        let raw_rate = rotation.map(|r| core::array::from_fn(|i| r.angle[i] / dt + bias[i]));
        self.update_heading(raw_rate, &fit, field, dt);
        let fit = match fit {
            Ok(fit) => fit,
            Err(status) => return self.fail(est, status, rotation.as_ref()),
        };
        let focal = self.config.camera.focal();
        let phi = fit.model.angle();
        est.scale = fit.model.scale();
        est.inliers = fit.inliers.min(usize::from(u16::MAX)) as u16;
        let t_norm = [fit.model.tx / focal, fit.model.ty / focal];
        let displacement = range.map(|range| (range, self.ground_displacement(t_norm, range)));
        if let Some((range, d)) = displacement.filter(|_| rotation.is_some()) {
            let velocity = [d[0] / dt, d[1] / dt];
            if !self.plausible(velocity, range, t_us, dt, field.step_px) {
                return self.fail(est, FrameStatus::Implausible, rotation.as_ref());
            }
        }
        match self.image_motion(&fit, &derotation) {
            Some(motion) => self.last_image_motion = Some((t_us, motion)),
            None => self.forget_old_image_motion(t_us),
        }
        let turn = match self.yaw_step(rotation.as_ref()) {
            Some(gyro) => self.turn_with_gyro(gyro),
            None => self.turn_without_gyro(-phi),
        };
        est.yaw_rate = turn / dt;
        est.flow_rad = flow_angles(&fit, &derotation, focal);
        est.yaw = self.yaw();

        // The quality describes the image alone: the flow angles are good
        // with or without a range (an autopilot may have its own).
        est.quality = self.quality(&fit, field.step_px, dt);
        let Some((_, d)) = displacement else {
            self.hold_position(t_us, dt);
            est.position = self.position;
            est.status = FrameStatus::NoRange;
            return est;
        };
        est.velocity = [d[0] / dt, d[1] / dt];
        self.advance(d);
        self.last_motion = Some(Motion {
            velocity: est.velocity,
            yaw_rate: est.yaw_rate,
            t_us,
        });
        est.position = self.position;
        est
    }

    /// The range along the optical axis at `t1`: `reading` carried forward
    /// from its time with the image scale change `scale` of the interval
    /// `[t0, t1]` (and of earlier intervals since the reading).
    fn carry_range(
        &mut self,
        reading: Option<RangeSample>,
        t0: Micros,
        t1: Micros,
        scale: f32,
    ) -> Option<f32> {
        let Some(reading) = reading else {
            self.range = None;
            return None;
        };
        let change = (-libm::logf(scale)).clamp(-MAX_FRAME_LOG_SCALE, MAX_FRAME_LOG_SCALE);
        let change = if change.is_finite() { change } else { 0.0 };
        let anchor = match self.range {
            Some(a) if a.reading == reading => RangeAnchor {
                log_change: a.log_change + change,
                ..a
            },
            Some(a) if self.below_floor(&a, change, reading) => {
                let dt = t1.saturating_sub(t0) as f32 * 1e-6;
                RangeAnchor {
                    log_change: a.log_change * libm::expf(-dt / FLOOR_RELAX_S) + change,
                    ..a
                }
            }
            _ => {
                // Only the part of this interval after the reading counts.
                let after = t1.saturating_sub(reading.t_us.max(t0)) as f32;
                let fraction = after / t1.saturating_sub(t0).max(1) as f32;
                RangeAnchor {
                    reading,
                    log_change: change * fraction.clamp(0.0, 1.0),
                }
            }
        };
        self.range = Some(anchor);
        Some(anchor.reading.distance_m * libm::expf(anchor.log_change))
    }

    /// Whether `reading` is the rangefinder's floor reading while the range
    /// carried from `anchor` (with this interval's log `change`) is closer
    /// still: the reading says only that the ground is that close or
    /// closer, and the carried range knows more.
    fn below_floor(&self, anchor: &RangeAnchor, change: f32, reading: RangeSample) -> bool {
        let Some(floor) = self.config.range_floor_m else {
            return false;
        };
        let carried = anchor.reading.distance_m * libm::expf(anchor.log_change + change);
        reading.distance_m <= floor + FLOOR_TOLERANCE_M && carried < reading.distance_m
    }

    /// The interval's gyro angle as the outputs report it: about x and y
    /// corrected with the online bias (learnt from the gyro alone), about z
    /// only with the configured bias. The online z bias is partly learnt
    /// from the image yaw, and the gyro integrals must stay a measurement
    /// independent of the image for the flight controller.
    fn reported_gyro_angle(&self, corrected: [f32; 3], dt: f32) -> [f32; 3] {
        let online_z = self.heading.bias();
        let configured_z = self.config.gyro_bias.map_or(0.0, |b| b[2]);
        [
            corrected[0],
            corrected[1],
            corrected[2] + (online_z - configured_z) * dt,
        ]
    }

    /// Integrates the gyro corrected with the bias estimate so far, then
    /// updates the roll/pitch bias estimate with the interval's mean rates.
    fn integrate_gyro(
        &mut self,
        gyro: &[GyroSample],
        t0: Micros,
        t1: Micros,
        dt: f32,
    ) -> Option<IntervalRotation> {
        let bias = self.gyro_bias();
        let margin = self.config.gyro_extrapolation_us;
        let corrected = gyro::integrate(gyro, t0, t1, margin, bias)?;
        if let Some(tau) = self.config.gyro_bias_tau_s {
            for (axis, (angle, b)) in corrected.angle.iter().zip(bias).take(2).enumerate() {
                self.bias.observe(axis, angle / dt + b, dt, tau);
            }
        }
        Some(corrected)
    }

    /// Feeds the z bias filter with the interval's mean gyro rates (bias
    /// not removed) and what the image saw.
    fn update_heading(
        &mut self,
        raw_rate: Option<[f32; 3]>,
        fit: &Result<Fit, FrameStatus>,
        field: &MotionField,
        dt: f32,
    ) {
        let image = image_motion(field, fit);
        let resolution = field.step_px / (0.5 * field.width.min(field.height).max(1) as f32);
        let image_turn = fit.as_ref().ok().map(|f| ImageTurn {
            rate: -f.model.angle() / dt,
            resolution,
        });
        self.heading.update(raw_rate, dt, image, image_turn);
    }

    /// The gyro's turn over the interval (bias-corrected, not scaled), once
    /// its z bias is known.
    fn yaw_step(&self, rotation: Option<&IntervalRotation>) -> Option<f32> {
        rotation
            .filter(|_| self.heading.gyro_trusted())
            .map(|r| r.angle[2])
    }

    /// Turns by the gyro's bias-corrected `angle`; returns the turn (rad)
    /// with the current scale estimate.
    fn turn_with_gyro(&mut self, angle: f32) -> f32 {
        self.yaw.gyro += f64::from(angle);
        self.heading.unscaled(angle)
    }

    /// Turns by `turn` (rad) measured without the gyro; returns it.
    fn turn_without_gyro(&mut self, turn: f32) -> f32 {
        self.yaw.other = wrap_angle(self.yaw.other + turn);
        turn
    }

    /// The integrated yaw (rad, −π..π): every turn the gyro measured is
    /// divided by the current scale estimate, so a scale learnt on a later
    /// turn also corrects the earlier ones.
    fn yaw(&self) -> f32 {
        self.yaw.yaw(self.heading.scale_error())
    }

    /// Undistorts and derotates the field into the scratch buffers and runs
    /// the robust fit previous → current (ideal pixels about the principal
    /// point).
    fn fit(&mut self, field: &MotionField, derotation: &Derotation) -> Result<Fit, FrameStatus> {
        if field.vectors.is_empty() {
            return Err(FrameStatus::NoMotionInfo);
        }
        if self.undistort.prepare(field.width, field.height) {
            self.centres.entries.clear();
        }
        let map = &self.undistort;
        let focal = self.config.camera.focal();
        let scaled = |p: [f32; 2]| [p[0] * focal, p[1] * focal];
        self.ransac.clear();
        for (i, v) in field.vectors.iter().enumerate() {
            let prev = derotation.apply(map.undistort(v.prev));
            let cur = self.centres.undistort(i, v.cur, map);
            if !(prev[0].is_finite() && prev[1].is_finite()) {
                continue;
            }
            // The estimator holds as many pairs as a field.
            self.ransac.push(scaled(prev), scaled(cur));
        }
        if self.ransac.len() < self.config.min_vectors.max(2) {
            return Err(FrameStatus::TooFewVectors);
        }
        let fit = self.ransac.fit_pushed().ok_or(FrameStatus::NoConsensus)?;
        if fit.inliers < self.config.min_inliers.max(2)
            || fit.inlier_ratio() < self.config.min_inlier_ratio
        {
            return Err(FrameStatus::NoConsensus);
        }
        Ok(fit)
    }

    /// Quality 1–255 from the inlier ratio, reduced for few inliers and
    /// for a field too coarse for the frame interval `dt` (s): see
    /// [`PipelineConfig::full_quality_rate_sigma`].
    fn quality(&self, fit: &Fit, step_px: f32, dt: f32) -> u8 {
        let full = self.config.full_quality_inliers.max(1) as f32;
        let count_factor = (fit.inliers as f32 / full).min(1.0);
        let q = 255.0 * fit.inlier_ratio() * count_factor * self.precision_factor(step_px, dt);
        (q.clamp(1.0, 255.0) + 0.5) as u8
    }

    /// 1 while rounding to `step_px` over `dt` s leaves the flow rate
    /// within [`PipelineConfig::full_quality_rate_sigma`], else their ratio.
    fn precision_factor(&self, step_px: f32, dt: f32) -> f32 {
        let rounding_px = step_px / libm::sqrtf(12.0);
        let rate_sigma = rounding_px / (self.config.camera.focal() * dt);
        (self.config.full_quality_rate_sigma / rate_sigma).min(1.0)
    }

    /// Camera displacement over the interval in the current level heading
    /// frame (m), from the fitted translation `t_norm` (normalized units)
    /// and the range along the optical axis.
    ///
    /// The ground point seen at the image centre now was seen at `−t` (to
    /// first order), so the camera moved by `J·(−t)` with `J` the Jacobian of
    /// the image-to-ground mapping at the centre for the current tilt; for a
    /// level camera `J = Z·I`, i.e. `ΔX = −(Δu/f)·Z`.
    fn ground_displacement(&self, t_norm: [f32; 2], range: f32) -> [f32; 2] {
        let r = self.tilt_rotation().to_rotation_matrix();
        let m = r.matrix();
        let c3z = m[(2, 2)];
        let height = range * c3z;
        let jac =
            |i: usize, j: usize| height * (m[(i, j)] * c3z - m[(i, 2)] * m[(2, j)]) / (c3z * c3z);
        [
            -(jac(0, 0) * t_norm[0] + jac(0, 1) * t_norm[1]),
            -(jac(1, 0) * t_norm[0] + jac(1, 1) * t_norm[1]),
        ]
    }

    /// Whether `velocity` (m/s) is a change from the last measured velocity
    /// that the vehicle can make: within [`PipelineConfig::max_acceleration`]
    /// over the time since, plus what the field's resolution allows a frame
    /// of `dt` s at `range` m (two of its steps and [`JUMP_FLOOR_PX`]). The
    /// allowance grows while frames are refused, so a wrong reference holds
    /// for a few frames only.
    fn plausible(
        &self,
        velocity: [f32; 2],
        range: f32,
        t_us: Micros,
        dt: f32,
        step_px: f32,
    ) -> bool {
        let (Some(limit), Some(last)) = (self.config.max_acceleration, self.last_motion) else {
            return true;
        };
        let elapsed = t_us.saturating_sub(last.t_us) as f32 * 1e-6;
        let resolution_px = JUMP_STEPS * step_px + JUMP_FLOOR_PX;
        let resolution = resolution_px / self.config.camera.focal() * range / dt;
        let change = libm::hypotf(
            velocity[0] - last.velocity[0],
            velocity[1] - last.velocity[1],
        );
        change <= limit * elapsed + resolution
    }

    /// The frame's image motion in raw pixels, for the next frame's search:
    /// exact at the image centre, with the fit's rotation and scale about
    /// it (lens distortion neglected there). `None` for a fit with fewer
    /// than [`PipelineConfig::full_quality_inliers`] inliers.
    fn image_motion(&self, fit: &Fit, derotation: &Derotation) -> Option<ExpectedMotion> {
        if fit.inliers < self.config.full_quality_inliers {
            return None;
        }
        let camera = &self.config.camera;
        let prev = camera.project(centre_ray_before(fit, derotation, camera.focal())?);
        let centre = [camera.intrinsics.cx, camera.intrinsics.cy];
        // prev = M⁻¹(cur): the inverse's linear part, less the identity.
        let m = &fit.model;
        let det = m.a * m.a + m.b * m.b;
        let linear = [[m.a / det - 1.0, m.b / det], [-m.b / det, m.a / det - 1.0]];
        let motion = ExpectedMotion {
            centre,
            offset: [prev[0] - centre[0], prev[1] - centre[1]],
            linear,
        };
        let finite = motion
            .offset
            .iter()
            .chain(linear.iter().flatten())
            .all(|v| v.is_finite());
        finite.then_some(motion)
    }

    /// Forgets the last well measured image motion once it is older than a
    /// gap [`Pipeline::hold_position`] bridges, at `t_us`.
    fn forget_old_image_motion(&mut self, t_us: Micros) {
        let hold = self.config.hold_max_us;
        self.last_image_motion = self
            .last_image_motion
            .filter(|(t, _)| t_us.saturating_sub(*t) <= hold);
    }

    /// Moves the integrated position by `d` (current heading frame).
    fn advance(&mut self, d: [f32; 2]) {
        let yaw = self.yaw();
        let (s, c) = (libm::sinf(yaw), libm::cosf(yaw));
        self.position[0] += c * d[0] - s * d[1];
        self.position[1] += s * d[0] + c * d[1];
    }

    /// Bridges a short gap with the last good velocity: an isolated lost
    /// frame (intra frame, blur, a sonar dropout) is better carried over than
    /// counted as standing still, which would shorten every path; a longer
    /// outage stops the integration because the motion is unknown.
    fn hold_position(&mut self, t_us: Micros, dt: f32) {
        let Some(last) = self.last_motion else {
            return;
        };
        if t_us.saturating_sub(last.t_us) > self.config.hold_max_us {
            return;
        }
        self.advance([last.velocity[0] * dt, last.velocity[1] * dt]);
    }

    /// A failed frame: quality 0, motion values void, position only bridged
    /// over a short gap; the yaw follows the gyro (with the bias estimate so
    /// far), without one the last yaw rate over a short gap.
    fn fail(
        &mut self,
        mut est: Estimate,
        status: FrameStatus,
        rotation: Option<&IntervalRotation>,
    ) -> Estimate {
        let dt = est.dt_us as f32 * 1e-6;
        if status != FrameStatus::BadInterval {
            let hold = self.config.hold_max_us;
            let held = self
                .last_motion
                .filter(|last| est.t_us.saturating_sub(last.t_us) <= hold)
                .map(|last| last.yaw_rate * dt);
            // Even with its bias not yet known the gyro measures a turn
            // far better than the last rate held or no turn at all.
            match (rotation, held) {
                (Some(r), _) => _ = self.turn_with_gyro(r.angle[2]),
                (None, Some(turn)) => _ = self.turn_without_gyro(turn),
                (None, None) => {}
            }
            self.hold_position(est.t_us, dt);
        }
        self.forget_old_image_motion(est.t_us);
        est.status = status;
        est.quality = 0;
        est.yaw = self.yaw();
        est.position = self.position;
        est
    }

    /// Propagates the tilt estimate with the interval rotation and leaks it
    /// to level (there is no accelerometer to observe gravity).
    fn update_tilt(&mut self, rotation: Option<&IntervalRotation>, dt: f32) {
        let [mut x, mut y] = self.tilt;
        if let Some(r) = rotation {
            let (s, c) = (libm::sinf(r.angle[2]), libm::cosf(r.angle[2]));
            // The tilt vector is fixed in the level frame: in body axes it
            // turns opposite to the yaw.
            (x, y) = (c * x + s * y, -s * x + c * y);
            x += r.angle[0];
            y += r.angle[1];
        }
        let leak = libm::expf(-dt / self.config.tilt_leak_s.max(1e-3));
        self.tilt = [x * leak, y * leak];
    }

    /// Camera → level rotation for the current tilt estimate.
    fn tilt_rotation(&self) -> UnitQuaternion<f32> {
        UnitQuaternion::from_scaled_axis(Vector3::new(self.tilt[0], self.tilt[1], 0.0))
    }
}

/// Displacement (pixels, per axis) below which a vector shows no motion:
/// under one 2-px step of CME.
const STILL_IMAGE_PX: f32 = 0.5;

/// Whether the raw field shows the camera still, for the gyro bias
/// calibration. Judged before derotation, so an unknown gyro bias cannot
/// make a still image move: the image moves when at least half of the
/// vectors move by [`STILL_IMAGE_PX`] the same way along x, along y, or
/// about the frame centre (a turn), i.e. when a median displacement does.
///
/// Wrong vectors scattered about the true one do not move a median: a
/// still image over weak texture reads about half zero vectors and half
/// one-step errors in every direction, which a count of moving vectors
/// would take for motion, so that a standing vehicle never calibrated.
fn image_still(field: &MotionField) -> bool {
    let n = field.vectors.len();
    let centre = [field.width as f32 * 0.5, field.height as f32 * 0.5];
    let mut moved = [[0usize; 2]; 3];
    for v in &field.vectors {
        let d = [v.prev[0] - v.cur[0], v.prev[1] - v.cur[1]];
        let r = [v.cur[0] - centre[0], v.cur[1] - centre[1]];
        let radius = libm::hypotf(r[0], r[1]).max(1.0);
        let tangential = (r[0] * d[1] - r[1] * d[0]) / radius;
        for (count, shift) in moved.iter_mut().zip([d[0], d[1], tangential]) {
            count[0] += usize::from(shift >= STILL_IMAGE_PX);
            count[1] += usize::from(shift <= -STILL_IMAGE_PX);
        }
    }
    moved.iter().flatten().all(|&count| 2 * count < n)
}

/// What the frame says about standing still: an empty field (intra
/// frame) nothing; otherwise the medians of [`image_still`], except that
/// only a field with a consistent motion can say it moved. Over weak
/// texture half the vectors of a still image are wrong and their medians
/// may move; over a surface without texture no fit finds a consensus,
/// yet the medians of its random vectors stay still.
fn image_motion(field: &MotionField, fit: &Result<Fit, FrameStatus>) -> ImageMotion {
    if field.vectors.is_empty() {
        return ImageMotion::Unseen;
    }
    let consensus = !matches!(
        fit,
        Err(FrameStatus::TooFewVectors | FrameStatus::NoConsensus)
    );
    match (image_still(field), consensus) {
        (true, _) => ImageMotion::Still,
        (false, true) => ImageMotion::Moving,
        (false, false) => ImageMotion::Unclear,
    }
}

/// Uncompensated flow angles about x and y: the direction, in the previous
/// frame, of the ray now seen at the image centre. Under a pure rotation
/// +θ about x the centre ray was at `y = −tan θ`, giving `+θ`.
fn flow_angles(fit: &Fit, derotation: &Derotation, focal: f32) -> [f32; 2] {
    let Some(prev) = centre_ray_before(fit, derotation, focal) else {
        return [0.0; 2];
    };
    [-libm::atanf(prev[1]), libm::atanf(prev[0])]
}

/// The ray now seen at the image centre, as a normalized point of the
/// previous frame (rotation not removed); `None` for a degenerate fit.
fn centre_ray_before(fit: &Fit, derotation: &Derotation, focal: f32) -> Option<[f32; 2]> {
    let p = fit.model.apply_inverse([0.0, 0.0])?;
    Some(derotation.undo([p[0] / focal, p[1] / focal]))
}

/// Wraps an angle to (−π, π].
fn wrap_angle(a: f32) -> f32 {
    use core::f32::consts::{PI, TAU};
    let w = a - TAU * libm::floorf((a + PI) / TAU);
    if w <= -PI {
        w + TAU
    } else {
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_gyro_turns_add_up_after_many_turns() {
        // About 160 turns (1000 rad), then 1000 steps of 1e-5 rad: each
        // below f32's resolution at 1000 rad (6e-5).
        let mut sums = YawSums {
            other: 0.0,
            gyro: 1000.0,
        };
        let before = sums.yaw(0.0);
        for _ in 0..1000 {
            sums.gyro += f64::from(1e-5f32);
        }
        let turned = wrap_angle(sums.yaw(0.0) - before);
        assert!((turned - 1e-2).abs() < 1e-6, "turned {turned}");
        // The scale divides every turn, the whole ones included.
        sums.gyro = 2.0 * core::f64::consts::TAU * 1.01 + 0.5;
        let yaw = sums.yaw(0.01);
        assert!((yaw - 0.5 / 1.01).abs() < 1e-5, "yaw {yaw}");
    }
}
