//! The per-frame seam: what a frame source delivers for one camera frame
//! ([`SensorFrame`]) and what turns it into one estimate
//! ([`FrameProcessor`]).

use super::flow::{ExpectedMotion, MotionField};
use super::odometry::{latest_range_reading, Estimate, Pipeline, PipelineConfig, RANGE_VOTERS};
use super::time::Micros;
use super::{GyroSample, RangeLimits, RangeSample};

/// Most gyro samples a frame can carry (800 Hz at 2 fps).
pub const MAX_GYRO_PER_FRAME: usize = 512;
/// Most range readings a frame can carry.
pub const MAX_RANGE_PER_FRAME: usize = 16;

/// Everything the sensors produced for one camera frame.
#[derive(Clone, Debug)]
pub struct SensorFrame {
    /// Frame timestamp, µs.
    pub t_us: Micros,
    /// The correspondences between the previous and this frame.
    pub field: MotionField,
    /// Gyro samples with t in (previous frame, this frame]; empty and
    /// `gyro_present == false` without a gyro.
    pub gyro: heapless::Vec<GyroSample, MAX_GYRO_PER_FRAME>,
    /// Whether a gyro is present at all (an empty `gyro` then means a gap).
    pub gyro_present: bool,
    /// Range readings since the previous frame.
    pub range: heapless::Vec<RangeSample, MAX_RANGE_PER_FRAME>,
    /// Sensor temperature, if known.
    pub temperature_c: Option<f32>,
}

impl SensorFrame {
    /// An empty frame, heap-allocated once (the field is large).
    #[cfg(feature = "std")]
    pub fn boxed() -> Box<Self> {
        Box::new(Self {
            t_us: 0,
            field: MotionField::new(0, 0),
            gyro: heapless::Vec::new(),
            gyro_present: false,
            range: heapless::Vec::new(),
            temperature_c: None,
        })
    }

    /// Empties the gyro samples, range readings and temperature: a camera
    /// alone delivers none.
    pub fn clear_samples(&mut self) {
        self.gyro.clear();
        self.gyro_present = false;
        self.range.clear();
        self.temperature_c = None;
    }

    /// Shifts every timestamp by `offset_us` (source time → monotonic).
    pub fn shift_time(&mut self, offset_us: i64) {
        let shift = |t: Micros| t.saturating_add_signed(offset_us);
        self.t_us = shift(self.t_us);
        for g in &mut self.gyro {
            g.t_us = shift(g.t_us);
        }
        for r in &mut self.range {
            r.t_us = shift(r.t_us);
        }
    }
}

/// Settings of the [`FrameProcessor`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProcessorConfig {
    /// The estimation pipeline (camera, fit, odometry, heading).
    pub pipeline: PipelineConfig,
    /// Whether gyro samples are used (derotation, gyro integrals, heading).
    pub use_gyro: bool,
    /// Whether range readings are used (metric velocity, distance).
    pub use_range: bool,
    /// Readings outside these are not used.
    pub range_limits: RangeLimits,
    /// A calibrated gyro bias subtracted from every sample (rad/s).
    pub gyro_offset: [f32; 3],
}

impl Default for ProcessorConfig {
    fn default() -> Self {
        Self {
            pipeline: PipelineConfig::default(),
            use_gyro: true,
            use_range: true,
            range_limits: RangeLimits::default(),
            gyro_offset: [0.0; 3],
        }
    }
}

/// Turns one [`SensorFrame`] into one [`Estimate`]: the one per-frame path
/// of the daemon, `piflow replay/eval/bench` and the accuracy tests.
///
/// It owns the [`Pipeline`] (fit, odometry, gyro bias state) and what
/// spans frames: the previous frame's time, the gyro sample before the
/// interval (so the integration is bracketed when a source delivers only
/// the samples since the previous frame) and the last valid range readings
/// (voted on with [`latest_range_reading`]). Allocates nothing per frame.
#[derive(Clone, Debug)]
pub struct FrameProcessor {
    config: ProcessorConfig,
    pipeline: Pipeline,
    t_prev: Option<Micros>,
    /// The last gyro sample of the previous frame, offset removed.
    gyro_before: Option<GyroSample>,
    /// This interval's samples, bracketed and offset removed.
    gyro: heapless::Vec<GyroSample, { MAX_GYRO_PER_FRAME + 1 }>,
    /// The most recent valid range readings, oldest first.
    ranges: heapless::Vec<RangeSample, RANGE_VOTERS>,
    /// The reading the last frame used.
    range_used: Option<RangeSample>,
}

impl FrameProcessor {
    /// A processor at the origin, before its first frame.
    pub fn new(config: ProcessorConfig) -> Self {
        Self {
            config,
            pipeline: Pipeline::new(config.pipeline),
            t_prev: None,
            gyro_before: None,
            gyro: heapless::Vec::new(),
            ranges: heapless::Vec::new(),
            range_used: None,
        }
    }

    /// Forgets the previous frame: the next frame starts a new interval
    /// (after a gap in the source's time, e.g. a replay starting over).
    pub fn restart_interval(&mut self) {
        self.t_prev = None;
        self.gyro_before = None;
    }

    /// The range reading the last frame used (voted, not older than the
    /// range timeout), if any.
    pub fn range_used(&self) -> Option<RangeSample> {
        self.range_used
    }

    /// The image motion the next frame is expected to show (see
    /// [`Pipeline::expected_motion`]), for the flow estimator.
    pub fn expected_motion(&self) -> Option<ExpectedMotion> {
        self.pipeline.expected_motion()
    }

    /// Takes one frame; returns the estimate for the interval since the
    /// previous frame (none for the first frame).
    pub fn process(&mut self, frame: &SensorFrame) -> Option<Estimate> {
        self.take_ranges(frame);
        let timeout = self.config.pipeline.range_timeout_us;
        self.range_used = latest_range_reading(&self.ranges, frame.t_us, timeout);
        let use_gyro = self.config.use_gyro && frame.gyro_present;
        self.bracket_gyro(frame, use_gyro);
        let t_prev = self.t_prev.replace(frame.t_us)?;
        let gyro: &[GyroSample] = if use_gyro { &self.gyro } else { &[] };
        let estimate =
            self.pipeline
                .process_reading(&frame.field, t_prev, frame.t_us, gyro, self.range_used);
        self.gyro_before = self.gyro.last().copied();
        Some(estimate)
    }

    /// Keeps the latest valid readings of `frame` (within the range limits;
    /// none when the range is not used).
    fn take_ranges(&mut self, frame: &SensorFrame) {
        if !self.config.use_range {
            return;
        }
        let limits = self.config.range_limits;
        for r in frame.range.iter().filter(|r| limits.accepts(r.distance_m)) {
            if self.ranges.is_full() {
                self.ranges.remove(0);
            }
            // Cannot fail: a slot was freed above.
            let _ = self.ranges.push(*r);
        }
    }

    /// This interval's gyro samples with the offset removed, preceded by the
    /// previous frame's last sample when the frame's own start after the
    /// interval does.
    fn bracket_gyro(&mut self, frame: &SensorFrame, use_gyro: bool) {
        self.gyro.clear();
        if !use_gyro {
            self.gyro_before = None;
            return;
        }
        let offset = self.config.gyro_offset;
        let first = frame.gyro.first().map(|g| g.t_us);
        if let (Some(before), Some(t_prev), Some(first)) = (self.gyro_before, self.t_prev, first) {
            if first > t_prev && before.t_us <= t_prev {
                let _ = self.gyro.push(before);
            }
        }
        for g in &frame.gyro {
            let rate = core::array::from_fn(|i| g.rate[i] - offset[i]);
            if self.gyro.push(GyroSample { t_us: g.t_us, rate }).is_err() {
                break;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shift_time_moves_every_timestamp() {
        let mut f = SensorFrame::boxed();
        f.t_us = 1_000;
        f.gyro
            .push(GyroSample {
                t_us: 900,
                rate: [0.0; 3],
            })
            .unwrap();
        f.range
            .push(RangeSample {
                t_us: 800,
                distance_m: 1.0,
            })
            .unwrap();
        f.shift_time(5_000);
        assert_eq!(
            (f.t_us, f.gyro[0].t_us, f.range[0].t_us),
            (6_000, 5_900, 5_800)
        );
        f.shift_time(-5_000);
        assert_eq!(f.t_us, 1_000);
    }
}
