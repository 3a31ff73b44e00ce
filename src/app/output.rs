//! Frame-synchronous output: the frame thread sends each flow message as
//! soon as the last frame it covers is processed, every message covering
//! the same whole number of frames, and each range reading once.
//!
//! The number of frames per message is the one nearest to BFLOW_RATE at
//! the measured frame rate (at 30 fps and 20 Hz: 2 frames, 15 Hz), so an
//! autopilot that divides by its own message intervals (ArduPilot's 4.6
//! driver) sees a steady rate, and the latency from a frame to its message
//! is the processing time alone. What goes out is chosen per link, for the
//! autopilot heard on it. Nothing here allocates per frame; the service
//! thread hands the live settings over in [`LiveOutput`].

use std::sync::Mutex;

use crate::app::settings::{OutputPlan, OutputSettings};
use crate::camera::mmal::CameraControls;
use crate::estimation::odometry::Estimate;
use crate::estimation::time::Micros;
use crate::estimation::RangeSample;
use crate::link::flow_window::{FlowAccumulator, FlowWindow};
use crate::link::hub::Outbox;
use crate::link::messages::{self, ArduPilotFlow, DistanceCadence, FlowContext};
use crate::platform::clock::monotonic_us;

/// What the service thread publishes for the frame thread: the output
/// parameters and, per link, the plan for the autopilot heard on it.
/// Copied with `clone_from`, which reuses the plans' buffer.
#[derive(Clone, Debug, PartialEq)]
pub struct LiveOutput {
    /// The output parameters.
    pub settings: OutputSettings,
    /// The messages and encodings of each link.
    pub plans: Vec<OutputPlan>,
    /// The camera controls (CAM_SHUTTER, CAM_EXPOSURE, CAM_AWB) a live
    /// camera is to run with.
    pub camera: CameraControls,
}

/// Intervals the frame period is the median of.
const PERIOD_WINDOW: usize = 15;
/// How far the ratio of message to frame period must move from the current
/// frame count before it changes (more than the 0.5 of plain rounding, so a
/// ratio of 1.5 does not flip between 1 and 2).
const HYSTERESIS: f32 = 0.6;

/// The frame period, measured, and the frames per message it gives.
#[derive(Clone, Debug, Default)]
pub struct FrameCadence {
    intervals: [Micros; PERIOD_WINDOW],
    filled: usize,
    next: usize,
    last_frame_us: Option<Micros>,
    frames_per_message: Option<u32>,
}

impl FrameCadence {
    /// Notes a frame taken at `t_us`.
    pub fn frame(&mut self, t_us: Micros) {
        if let Some(last) = self.last_frame_us {
            if t_us > last {
                self.intervals[self.next] = t_us - last;
                self.next = (self.next + 1) % PERIOD_WINDOW;
                self.filled = (self.filled + 1).min(PERIOD_WINDOW);
            }
        }
        self.last_frame_us = Some(t_us);
    }

    /// Median of the recent frame intervals (µs); `None` before two frames.
    pub fn frame_period_us(&self) -> Option<Micros> {
        if self.filled == 0 {
            return None;
        }
        let mut sorted = self.intervals;
        let recent = &mut sorted[..self.filled];
        recent.sort_unstable();
        Some(recent[self.filled / 2])
    }

    /// Frames per message for messages every `message_period_us`. Returns
    /// the count and whether it changed. The count is only settled (and
    /// reported as changed) once a whole window of intervals is measured:
    /// the first frames of a stream often come in a burst.
    pub fn frames_per_message(&mut self, message_period_us: Micros) -> (u32, bool) {
        let Some(frame_us) = self.frame_period_us() else {
            return (1, false);
        };
        let ratio = message_period_us as f32 / frame_us as f32;
        let nearest = (ratio.round() as u32).max(1);
        if self.filled < PERIOD_WINDOW {
            return (self.frames_per_message.unwrap_or(nearest), false);
        }
        let changed = match self.frames_per_message {
            Some(n) if (ratio - n as f32).abs() <= HYSTERESIS || n == nearest => false,
            _ => {
                self.frames_per_message = Some(nearest);
                true
            }
        };
        (self.frames_per_message.unwrap_or(nearest), changed)
    }

    /// Forgets the frame period (the source restarted).
    pub fn restart(&mut self) {
        *self = Self::default();
    }
}

/// Latencies in buckets of this width (µs).
const BUCKET_US: u64 = 50;
/// Buckets; the last one holds everything from 100 ms up.
const BUCKETS: usize = 2_000;

/// Distribution of the frame-to-message latency. Fixed size, no allocation
/// after creation.
#[derive(Clone, Debug)]
pub struct LatencyHistogram {
    counts: Box<[u32; BUCKETS]>,
    count: u64,
    sum_us: u64,
    max_us: u64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self {
            counts: Box::new([0; BUCKETS]),
            count: 0,
            sum_us: 0,
            max_us: 0,
        }
    }
}

/// A summary of a [`LatencyHistogram`] (µs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LatencySummary {
    /// Messages measured.
    pub count: u64,
    /// Mean.
    pub mean_us: u64,
    /// Median (to the bucket's upper edge).
    pub p50_us: u64,
    /// 99th percentile (to the bucket's upper edge).
    pub p99_us: u64,
    /// Largest.
    pub max_us: u64,
}

impl LatencyHistogram {
    /// Adds one latency.
    pub fn add(&mut self, us: u64) {
        let bucket = ((us / BUCKET_US) as usize).min(BUCKETS - 1);
        self.counts[bucket] += 1;
        self.count += 1;
        self.sum_us += us;
        self.max_us = self.max_us.max(us);
    }

    /// Mean, percentiles and maximum.
    pub fn summary(&self) -> LatencySummary {
        LatencySummary {
            count: self.count,
            mean_us: self.sum_us.checked_div(self.count).unwrap_or(0),
            p50_us: self.percentile(0.50),
            p99_us: self.percentile(0.99),
            max_us: self.max_us,
        }
    }

    /// Empties the histogram in place.
    pub fn reset(&mut self) {
        self.counts.fill(0);
        self.count = 0;
        self.sum_us = 0;
        self.max_us = 0;
    }

    fn percentile(&self, q: f64) -> u64 {
        if self.count == 0 {
            return 0;
        }
        let rank = ((self.count as f64 * q).ceil() as u64).max(1);
        let mut seen = 0u64;
        for (i, &c) in self.counts.iter().enumerate() {
            seen += u64::from(c);
            if seen >= rank {
                return ((i as u64 + 1) * BUCKET_US).min(self.max_us);
            }
        }
        self.max_us
    }
}

/// The latency over the last statistics period and since start.
#[derive(Debug, Default)]
pub struct Latencies {
    /// Since the last [`Latencies::take_period`].
    pub period: LatencyHistogram,
    /// Since start.
    pub total: LatencyHistogram,
}

impl Latencies {
    fn add(&mut self, us: u64) {
        self.period.add(us);
        self.total.add(us);
    }

    /// The period's summary; starts the next period.
    pub fn take_period(&mut self) -> LatencySummary {
        let s = self.period.summary();
        self.period.reset();
        s
    }
}

/// A change of the frames per message, to be reported by the caller.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CadenceChange {
    /// Frames per message now.
    pub frames_per_message: u32,
    /// The resulting message rate (Hz).
    pub rate_hz: f32,
    /// The measured frame rate (Hz).
    pub fps: f32,
}

/// One link's OPTICAL_FLOW state.
#[derive(Clone, Copy, Debug, Default)]
struct LinkFlow {
    ardupilot: ArduPilotFlow,
    last_sent_us: Option<Micros>,
}

/// The frame thread's output state.
#[derive(Debug)]
pub struct FlowOutput {
    accumulator: FlowAccumulator,
    cadence: FrameCadence,
    distance: DistanceCadence,
    links: Vec<LinkFlow>,
}

impl FlowOutput {
    /// Empty, for `links` links and frames below `min_quality` staying out
    /// of the flow.
    pub fn new(min_quality: u8, links: usize) -> Self {
        Self {
            accumulator: FlowAccumulator::new(min_quality),
            cadence: FrameCadence::default(),
            distance: DistanceCadence::default(),
            links: vec![LinkFlow::default(); links],
        }
    }

    /// Forgets the frame period (the source's time was re-anchored).
    pub fn restart(&mut self) {
        self.cadence.restart();
    }

    /// Adds one processed frame taken at `t_us` and sends what is due at
    /// `now_us`: DISTANCE_SENSOR when the reading is new (or just lost),
    /// the flow messages when the window holds its frames. Returns a change
    /// of the frames per message, if any.
    #[allow(clippy::too_many_arguments)]
    pub fn frame(
        &mut self,
        t_us: Micros,
        estimate: Option<&Estimate>,
        range: Option<RangeSample>,
        temperature_c: Option<f32>,
        live: &LiveOutput,
        now_us: Micros,
        outbox: &mut Outbox,
        latencies: &Mutex<Latencies>,
    ) -> Option<CadenceChange> {
        let settings = &live.settings;
        self.accumulator.set_min_quality(settings.min_quality);
        if let Some(e) = estimate {
            self.accumulator.add(e);
        }
        if let Some(r) = range {
            self.accumulator.add_range(r);
        }
        self.accumulator.set_temperature(temperature_c);
        self.cadence.frame(t_us);
        let acc = &self.accumulator;
        let ctx = context(settings, acc.last_range(), acc.temperature_c(), now_us);
        if self.distance.due(ctx.valid_range()) {
            let m = messages::distance_sensor(&ctx);
            for (link, plan) in live.plans.iter().enumerate() {
                if plan.messages.distance_sensor {
                    outbox.telemetry(link, &m);
                }
            }
        }
        let period_us = settings.flow_period.as_micros() as Micros;
        let (frames, changed) = self.cadence.frames_per_message(period_us);
        if self.accumulator.frames() >= frames {
            let window = self.accumulator.take();
            self.send_flow(&window, &ctx, live, outbox);
            if let Ok(mut l) = latencies.lock() {
                l.add(monotonic_us().saturating_sub(t_us));
            }
        }
        let frame_us = self.cadence.frame_period_us()?;
        changed.then(|| CadenceChange {
            frames_per_message: frames,
            rate_hz: 1e6 / (frames as f32 * frame_us as f32),
            fps: 1e6 / frame_us as f32,
        })
    }

    fn send_flow(
        &mut self,
        window: &FlowWindow,
        ctx: &FlowContext,
        live: &LiveOutput,
        outbox: &mut Outbox,
    ) {
        let rad = messages::optical_flow_rad(window, ctx);
        let rate = messages::flow_rate(window);
        let nominal_us = live.settings.flow_period.as_micros() as Micros;
        for (link, (plan, state)) in live.plans.iter().zip(&mut self.links).enumerate() {
            if plan.messages.optical_flow_rad {
                outbox.telemetry(link, &rad);
            }
            if !plan.messages.optical_flow {
                continue;
            }
            let flow_xy = if plan.ardupilot_flow_xy {
                let interval_us = state
                    .last_sent_us
                    .map_or(nominal_us, |last| ctx.now_us.saturating_sub(last));
                state.ardupilot.counts(rate, interval_us as f32 * 1e-6)
            } else {
                messages::deci_pixels(window, ctx)
            };
            outbox.telemetry(link, &messages::optical_flow(window, ctx, flow_xy));
            state.last_sent_us = Some(ctx.now_us);
        }
    }
}

/// The message context of `settings` with the newest `range` and
/// `temperature_c`, at `now_us`.
pub fn context(
    settings: &OutputSettings,
    range: Option<RangeSample>,
    temperature_c: Option<f32>,
    now_us: Micros,
) -> FlowContext {
    FlowContext {
        now_us,
        sensor_id: settings.sensor_id,
        focal_px: settings.focal_px,
        range,
        range_timeout_us: settings.range_timeout.as_micros() as Micros,
        range_limits: settings.range_limits,
        temperature_c,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_per_message_is_the_nearest_whole_number_and_stays() {
        let mut c = FrameCadence::default();
        assert_eq!(c.frames_per_message(50_000), (1, false), "no period yet");
        let mut t = 0;
        for _ in 0..20 {
            c.frame(t);
            t += 33_333;
        }
        assert_eq!(c.frame_period_us(), Some(33_333));
        assert_eq!(c.frames_per_message(50_000), (2, true), "30 fps, 20 Hz");
        assert_eq!(c.frames_per_message(50_000), (2, false));
        // A ratio just below 1.5 keeps 2 (hysteresis), a clear change moves.
        assert_eq!(c.frames_per_message(49_000), (2, false));
        assert_eq!(c.frames_per_message(33_333), (1, true));
        assert_eq!(c.frames_per_message(1_000), (1, false), "at least one");
    }

    #[test]
    fn a_burst_of_first_frames_is_not_reported_as_the_frame_rate() {
        let mut c = FrameCadence::default();
        // Three frames 11.7 ms apart (85.5 fps), then 30 fps.
        let mut t = 0;
        for i in 0..20 {
            t += if i < 3 { 11_700 } else { 33_333 };
            c.frame(t);
            let (frames, changed) = c.frames_per_message(50_000);
            if i < PERIOD_WINDOW {
                assert!(!changed, "frame {i}: settled on {frames}");
            } else if i == PERIOD_WINDOW {
                assert_eq!((frames, changed), (2, true), "frame {i}");
            }
        }
    }

    #[test]
    fn a_dropped_frame_does_not_move_the_period() {
        let mut c = FrameCadence::default();
        let mut t = 0;
        for i in 0..15 {
            t += if i == 7 { 66_666 } else { 33_333 };
            c.frame(t);
        }
        assert_eq!(c.frame_period_us(), Some(33_333));
    }

    #[test]
    fn latency_percentiles() {
        let mut h = LatencyHistogram::default();
        assert_eq!(h.summary(), LatencySummary::default());
        for us in 1..=100 {
            h.add(us * 100);
        }
        let s = h.summary();
        assert_eq!((s.count, s.max_us, s.mean_us), (100, 10_000, 5_050));
        assert_eq!(s.p50_us, 5_050, "upper edge of the 50-µs bucket");
        assert_eq!(s.p99_us, 9_950);
        h.add(10_000_000);
        assert_eq!(h.summary().max_us, 10_000_000, "beyond the last bucket");
        h.reset();
        assert_eq!(h.summary().count, 0);
    }
}
