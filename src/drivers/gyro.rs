//! From L3GD20H FIFO contents to timestamped gyro samples in the camera frame.
//!
//! [`GyroReader`] drains the FIFO when woken (INT2 edge or poll), gives every
//! sample a CLOCK_MONOTONIC time from a [`SampleClock`] fitted to the wake-up
//! anchors, removes the bias, maps the chip axes onto the camera axes and
//! reports lost data as an explicit [`GyroEvent::Gap`], never silently.

use crate::drivers::l3gd20h::{self, FifoStatus, L3gd20h, RawSample, FIFO_DEPTH};
use crate::drivers::sample_clock::SampleClock;
use crate::estimation::time::Micros;
use crate::estimation::GyroSample;
use embedded_hal::i2c::I2c;

/// What the reader emits, in time order.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum GyroEvent {
    /// A sample.
    Sample(GyroSample),
    /// Samples are missing between these two times (exclusive): any interval
    /// overlapping it is incomplete.
    Gap {
        /// Time of the last sample before the gap (0 if there was none).
        after_us: Micros,
        /// Time of the first sample after the gap.
        before_us: Micros,
    },
}

/// Why the reader was woken.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Wake {
    /// INT2 rising edge (FIFO reached the watermark) at this CLOCK_MONOTONIC time.
    Edge(Micros),
    /// A timed poll, no interrupt line.
    Poll,
}

/// Chip axes → camera axes: entry `k` is `±(1 + chip axis)` for camera axis `k`
/// (`[1, 2, 3]` is the identity, `[-2, 1, 3]` a 90° turn about z).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AxisMap([i8; 3]);

impl AxisMap {
    /// Chip axes are camera axes.
    pub const IDENTITY: AxisMap = AxisMap([1, 2, 3]);

    /// Validates a signed permutation.
    pub fn new(map: [i8; 3]) -> Option<AxisMap> {
        let mut seen = [false; 3];
        for &m in &map {
            let axis = (m.unsigned_abs() as usize).checked_sub(1)?;
            if axis > 2 || seen[axis] {
                return None;
            }
            seen[axis] = true;
        }
        Some(AxisMap(map))
    }

    /// Applies the map to a chip-frame vector.
    pub fn apply(&self, v: [f32; 3]) -> [f32; 3] {
        let pick = |m: i8| {
            let value = v[(m.unsigned_abs() - 1) as usize];
            if m < 0 {
                -value
            } else {
                value
            }
        };
        [pick(self.0[0]), pick(self.0[1]), pick(self.0[2])]
    }
}

/// Counters of what happened while reading.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct GyroCounters {
    /// Samples delivered.
    pub samples: u64,
    /// FIFO overruns seen (FIFO full: data may have been overwritten).
    pub overruns: u32,
    /// Gaps reported to the consumer.
    pub gaps: u32,
    /// Interrupt edges too old to be anchors (they predate the last drain).
    pub stale_edges: u32,
    /// Anchors rejected by the sample clock.
    pub clock_outliers: u32,
    /// Times the sample clock restarted after repeated outliers (timing
    /// re-anchored, no data lost).
    pub clock_restarts: u32,
}

/// Timestamps, scales and de-biases L3GD20H FIFO data.
pub struct GyroReader<I2C> {
    dev: L3gd20h<I2C>,
    clock: SampleClock,
    /// Sample number of the next sample to be read from the FIFO.
    next_index: u64,
    bias: [f32; 3],
    axes: AxisMap,
    last_t: Option<Micros>,
    gap_pending: bool,
    resync: bool,
    last_drain_us: Micros,
    counters: GyroCounters,
}

/// Most drain rounds in one wake-up (each takes the FIFO below the watermark).
const MAX_ROUNDS: usize = 4;

impl<I2C: I2c> GyroReader<I2C> {
    /// Wraps an initialised driver.
    pub fn new(dev: L3gd20h<I2C>, axes: AxisMap) -> Self {
        let nominal = dev.config().odr.hz();
        GyroReader {
            dev,
            clock: SampleClock::new(nominal),
            next_index: 0,
            bias: [0.0; 3],
            axes,
            last_t: None,
            gap_pending: false,
            resync: false,
            last_drain_us: 0,
            counters: GyroCounters::default(),
        }
    }

    /// The driver (for temperature reads or re-initialisation).
    pub fn device(&mut self) -> &mut L3gd20h<I2C> {
        &mut self.dev
    }

    /// Gives the driver back.
    pub fn into_device(self) -> L3gd20h<I2C> {
        self.dev
    }

    /// Bias subtracted from every sample, rad/s in camera axes.
    pub fn set_bias(&mut self, bias: [f32; 3]) {
        self.bias = bias;
    }

    /// The bias in use.
    pub fn bias(&self) -> [f32; 3] {
        self.bias
    }

    /// Measured output data rate in Hz.
    pub fn measured_odr_hz(&self) -> f64 {
        self.clock.rate_hz()
    }

    /// Counters so far.
    pub fn counters(&self) -> GyroCounters {
        GyroCounters {
            clock_outliers: self.clock.outliers(),
            clock_restarts: self.clock.restarts(),
            ..self.counters
        }
    }

    /// Marks everything until the next sample as missing (after a bus error or
    /// a re-initialisation): the next wake-up re-anchors the clock.
    pub fn mark_discontinuity(&mut self) {
        self.resync = true;
        self.gap_pending = self.last_t.is_some();
    }

    /// Drains the FIFO; `now` reads CLOCK_MONOTONIC µs, `sink` receives the
    /// events in time order. Returns the number of samples delivered.
    pub fn service(
        &mut self,
        wake: Wake,
        now: &mut impl FnMut() -> Micros,
        sink: &mut impl FnMut(GyroEvent),
    ) -> Result<usize, l3gd20h::Error<I2C::Error>> {
        let watermark = self.dev.config().watermark;
        let mut delivered = 0;
        for round in 0..MAX_ROUNDS {
            let before = now();
            let status = match self.dev.fifo_status() {
                Ok(s) => s,
                Err(e) => {
                    self.mark_discontinuity();
                    return Err(e);
                }
            };
            let t_status = before / 2 + now() / 2;
            if round > 0 && status.level < watermark {
                self.last_drain_us = before;
                break;
            }
            self.anchor_for(round, wake, &status, t_status);
            if status.level == 0 {
                self.last_drain_us = before;
                break;
            }
            match self.drain(status.level as usize, sink) {
                Ok(n) => delivered += n,
                Err(e) => {
                    self.mark_discontinuity();
                    return Err(e);
                }
            }
        }
        Ok(delivered)
    }

    /// Feeds the sample clock with what this status read tells about time.
    fn anchor_for(&mut self, round: usize, wake: Wake, status: &FifoStatus, t_status: Micros) {
        let half_period = (self.clock.period_us() / 2.0) as Micros;
        if status.overrun || self.resync {
            if status.overrun {
                self.counters.overruns += 1;
                self.gap_pending = self.last_t.is_some();
            }
            if status.level == 0 {
                return;
            }
            // Samples may be missing: the old anchors no longer apply.
            self.resync = false;
            self.clock.restart();
            let newest = self.next_index + status.level as u64 - 1;
            self.clock
                .anchor(newest, t_status.saturating_sub(half_period));
            return;
        }
        match wake {
            Wake::Edge(t_edge) if round == 0 => {
                if t_edge > self.last_drain_us {
                    let index = self.next_index + self.dev.config().watermark as u64 - 1;
                    self.anchor(index, t_edge);
                    return;
                }
                self.counters.stale_edges += 1;
            }
            Wake::Poll => {}
            Wake::Edge(_) => return,
        }
        if status.level > 0 && (wake == Wake::Poll || !self.clock.is_anchored()) {
            let newest = self.next_index + status.level as u64 - 1;
            self.anchor(newest, t_status.saturating_sub(half_period));
        }
    }

    fn anchor(&mut self, index: u64, t: Micros) {
        self.clock.anchor(index, t);
    }

    fn drain(
        &mut self,
        level: usize,
        sink: &mut impl FnMut(GyroEvent),
    ) -> Result<usize, l3gd20h::Error<I2C::Error>> {
        let mut raw: [RawSample; FIFO_DEPTH] = [[0; 3]; FIFO_DEPTH];
        let raw = &mut raw[..level.min(FIFO_DEPTH)];
        self.dev.read_fifo(raw)?;
        for (k, sample) in raw.iter().enumerate() {
            let index = self.next_index + k as u64;
            let t = self.sample_time(index);
            if self.gap_pending {
                self.gap_pending = false;
                self.counters.gaps += 1;
                sink(GyroEvent::Gap {
                    after_us: self.last_t.unwrap_or(0),
                    before_us: t,
                });
            }
            let rate = self.axes.apply(self.dev.to_rad_s(sample));
            let rate = [
                rate[0] - self.bias[0],
                rate[1] - self.bias[1],
                rate[2] - self.bias[2],
            ];
            sink(GyroEvent::Sample(GyroSample { t_us: t, rate }));
            self.last_t = Some(t);
        }
        self.next_index += raw.len() as u64;
        self.counters.samples += raw.len() as u64;
        Ok(raw.len())
    }

    /// The clock's time for `index`, kept strictly increasing.
    fn sample_time(&self, index: u64) -> Micros {
        let t = self.clock.time_of(index).unwrap_or(0);
        match self.last_t {
            Some(last) if t <= last => last + 1,
            _ => t,
        }
    }
}

/// Start-up bias estimate from samples taken at rest.
#[derive(Clone, Debug, Default)]
pub struct BiasEstimator {
    count: u32,
    sum: [f64; 3],
    sum_sq: [f64; 3],
}

/// The estimate was refused.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BiasError {
    /// Too few samples.
    TooFewSamples(u32),
    /// The rate varied more than allowed: the sensor was moving.
    NotAtRest {
        /// Largest per-axis standard deviation, rad/s.
        std_rad_s: f32,
    },
}

impl core::fmt::Display for BiasError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            BiasError::TooFewSamples(n) => write!(f, "only {n} samples for the gyro bias"),
            BiasError::NotAtRest { std_rad_s } => write!(
                f,
                "gyro not at rest during bias estimation (std {:.3} °/s)",
                std_rad_s.to_degrees()
            ),
        }
    }
}

impl BiasEstimator {
    /// Adds one rate sample (rad/s, bias not removed).
    pub fn add(&mut self, rate: [f32; 3]) {
        self.count += 1;
        for (axis, &r) in rate.iter().enumerate() {
            self.sum[axis] += r as f64;
            self.sum_sq[axis] += r as f64 * r as f64;
        }
    }

    /// Samples added.
    pub fn count(&self) -> u32 {
        self.count
    }

    /// Mean rate, accepted when every axis' standard deviation is below `max_std_rad_s`.
    pub fn finish(&self, min_samples: u32, max_std_rad_s: f32) -> Result<[f32; 3], BiasError> {
        if self.count < min_samples.max(2) {
            return Err(BiasError::TooFewSamples(self.count));
        }
        let n = self.count as f64;
        let mut mean = [0.0f32; 3];
        let mut worst = 0.0f64;
        for (axis, m_out) in mean.iter_mut().enumerate() {
            let m = self.sum[axis] / n;
            let var = (self.sum_sq[axis] / n - m * m).max(0.0);
            worst = worst.max(libm::sqrt(var));
            *m_out = m as f32;
        }
        if worst > max_std_rad_s as f64 {
            return Err(BiasError::NotAtRest {
                std_rad_s: worst as f32,
            });
        }
        Ok(mean)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axis_maps_are_signed_permutations() {
        assert!(AxisMap::new([1, 2, 3]).is_some());
        assert!(AxisMap::new([-2, 1, 3]).is_some());
        assert!(AxisMap::new([1, 1, 3]).is_none());
        assert!(AxisMap::new([0, 2, 3]).is_none());
        assert!(AxisMap::new([4, 2, 3]).is_none());
        let turned = AxisMap::new([-2, 1, 3]).unwrap();
        assert_eq!(turned.apply([1.0, 2.0, 3.0]), [-2.0, 1.0, 3.0]);
        assert_eq!(AxisMap::IDENTITY.apply([1.0, 2.0, 3.0]), [1.0, 2.0, 3.0]);
    }

    #[test]
    fn bias_is_the_mean_at_rest_and_refused_when_moving() {
        let mut rest = BiasEstimator::default();
        let mut moving = BiasEstimator::default();
        for k in 0..400 {
            let wobble = if k % 2 == 0 { 0.001 } else { -0.001 };
            rest.add([0.02 + wobble, -0.01, 0.005]);
            moving.add([0.02 + 0.2 * (k as f32 * 0.05).sin(), 0.0, 0.0]);
        }
        let bias = rest.finish(400, 0.0087).unwrap();
        assert!((bias[0] - 0.02).abs() < 1e-6 && (bias[1] + 0.01).abs() < 1e-6);
        assert!(matches!(
            moving.finish(400, 0.0087),
            Err(BiasError::NotAtRest { .. })
        ));
        assert_eq!(rest.finish(401, 0.0087), Err(BiasError::TooFewSamples(400)));
    }
}
