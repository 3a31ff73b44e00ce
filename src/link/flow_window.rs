//! Integration of per-frame estimates over one output message.
//!
//! Frames arrive at the camera rate, messages leave at the output rate; the
//! accumulator sums the frames in between the way OPTICAL_FLOW_RAD defines
//! it: flow and gyro angles over the frames with enough quality, the true
//! accumulated interval, and the average quality of all frames.

use crate::estimation::odometry::{Estimate, FrameStatus};
use crate::estimation::time::Micros;
use crate::estimation::RangeSample;

/// The integrated result of one output period.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FlowWindow {
    /// CLOCK_MONOTONIC µs of the newest frame in the window, if any.
    pub newest_frame_us: Option<Micros>,
    /// Sum of the intervals of the integrated frames (µs).
    pub integration_time_us: u32,
    /// Integrated flow angles about x and y (rad).
    pub flow_rad: [f32; 2],
    /// Integrated gyro angles about x, y, z (rad); `None` when a frame in the
    /// window had no gyro.
    pub gyro_rad: Option<[f32; 3]>,
    /// Average quality over all frames of the window (failed frames count 0).
    pub quality: u8,
    /// Mean metric velocity of the integrated frames that had a range
    /// (m/s); 0 when none had.
    pub velocity: [f32; 2],
    /// Frames seen / frames integrated.
    pub frames: u32,
    /// Frames that passed the quality threshold.
    pub integrated_frames: u32,
}

/// Sums estimates until the next output tick. Allocation-free.
#[derive(Clone, Debug)]
pub struct FlowAccumulator {
    min_quality: u8,
    window: FlowWindow,
    gyro_sum: [f32; 3],
    gyro_missing: bool,
    quality_sum: u32,
    velocity_sum: [f32; 2],
    /// Integrated frames with a metric velocity.
    velocity_frames: u32,
    last_range: Option<RangeSample>,
    temperature_c: Option<f32>,
}

impl FlowAccumulator {
    /// An empty accumulator; frames with quality below `min_quality` (at
    /// least 1) are not integrated.
    pub fn new(min_quality: u8) -> Self {
        Self {
            min_quality: min_quality.max(1),
            window: FlowWindow::default(),
            gyro_sum: [0.0; 3],
            gyro_missing: false,
            quality_sum: 0,
            velocity_sum: [0.0; 2],
            velocity_frames: 0,
            last_range: None,
            temperature_c: None,
        }
    }

    /// Changes the quality threshold (FLOW_MIN_QUAL, at least 1).
    pub fn set_min_quality(&mut self, q: u8) {
        self.min_quality = q.max(1);
    }

    /// Adds one frame's estimate.
    pub fn add(&mut self, e: &Estimate) {
        let w = &mut self.window;
        w.frames += 1;
        w.newest_frame_us = Some(e.t_us);
        self.quality_sum += e.quality as u32;
        if e.gyro_rad.is_none() {
            self.gyro_missing = true;
        }
        if e.quality < self.min_quality {
            return;
        }
        w.integrated_frames += 1;
        w.integration_time_us = w.integration_time_us.saturating_add(e.dt_us);
        w.flow_rad[0] += e.flow_rad[0];
        w.flow_rad[1] += e.flow_rad[1];
        if let Some(g) = e.gyro_rad {
            for (s, v) in self.gyro_sum.iter_mut().zip(g) {
                *s += v;
            }
        }
        if e.status == FrameStatus::Ok {
            self.velocity_frames += 1;
            self.velocity_sum[0] += e.velocity[0];
            self.velocity_sum[1] += e.velocity[1];
        }
    }

    /// Records a rangefinder reading (kept across windows).
    pub fn add_range(&mut self, r: RangeSample) {
        self.last_range = Some(r);
    }

    /// Records the sensor temperature (kept across windows).
    pub fn set_temperature(&mut self, celsius: Option<f32>) {
        self.temperature_c = celsius;
    }

    /// Frames added to the current window.
    pub fn frames(&self) -> u32 {
        self.window.frames
    }

    /// The newest range reading, if any.
    pub fn last_range(&self) -> Option<RangeSample> {
        self.last_range
    }

    /// The newest temperature, if known.
    pub fn temperature_c(&self) -> Option<f32> {
        self.temperature_c
    }

    /// Ends the window: returns it and starts the next one.
    pub fn take(&mut self) -> FlowWindow {
        let mut w = self.window;
        if let Some(q) = self.quality_sum.checked_div(w.frames) {
            w.quality = q.min(255) as u8;
        }
        if self.velocity_frames > 0 {
            let n = self.velocity_frames as f32;
            w.velocity = [self.velocity_sum[0] / n, self.velocity_sum[1] / n];
        }
        // Unknown (not zero) when a frame lacked the gyro or no frame came.
        w.gyro_rad = (w.frames > 0 && !self.gyro_missing).then_some(self.gyro_sum);
        self.window = FlowWindow::default();
        self.gyro_sum = [0.0; 3];
        self.gyro_missing = false;
        self.quality_sum = 0;
        self.velocity_sum = [0.0; 2];
        self.velocity_frames = 0;
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn estimate(t_us: Micros, quality: u8, flow: [f32; 2], gyro: Option<[f32; 3]>) -> Estimate {
        Estimate {
            t_us,
            dt_us: 33_333,
            flow_rad: flow,
            gyro_rad: gyro,
            velocity: [0.3, -0.1],
            quality,
            ..Estimate::default()
        }
    }

    #[test]
    fn frames_without_a_range_add_flow_but_no_velocity() {
        let mut acc = FlowAccumulator::new(1);
        acc.add(&estimate(1_000, 200, [0.01, 0.0], None));
        acc.add(&Estimate {
            status: FrameStatus::NoRange,
            velocity: [0.0; 2],
            ..estimate(2_000, 200, [0.01, 0.0], None)
        });
        let w = acc.take();
        assert_eq!(w.integrated_frames, 2);
        assert!((w.flow_rad[0] - 0.02).abs() < 1e-6);
        assert_eq!(w.velocity, [0.3, -0.1], "the mean of the ranged frame only");
        acc.add(&Estimate {
            status: FrameStatus::NoRange,
            velocity: [0.0; 2],
            ..estimate(3_000, 200, [0.01, 0.0], None)
        });
        let w = acc.take();
        assert_eq!((w.integrated_frames, w.velocity), (1, [0.0; 2]));
    }

    #[test]
    fn integrates_only_good_frames() {
        let mut acc = FlowAccumulator::new(1);
        acc.add(&estimate(1_000, 200, [0.01, -0.02], Some([0.01, 0.0, 0.1])));
        acc.add(&estimate(2_000, 0, [5.0, 5.0], Some([5.0, 5.0, 5.0])));
        acc.add(&estimate(3_000, 100, [0.01, -0.02], Some([0.01, 0.0, 0.1])));
        let w = acc.take();
        assert_eq!(w.frames, 3);
        assert_eq!(w.integrated_frames, 2);
        assert_eq!(w.integration_time_us, 66_666);
        assert!((w.flow_rad[0] - 0.02).abs() < 1e-6);
        assert!((w.flow_rad[1] + 0.04).abs() < 1e-6);
        let g = w.gyro_rad.unwrap();
        assert!((g[0] - 0.02).abs() < 1e-6 && (g[2] - 0.2).abs() < 1e-6);
        assert_eq!(w.quality, 100, "average over all three frames");
        assert_eq!(w.newest_frame_us, Some(3_000));
        assert!((w.velocity[0] - 0.3).abs() < 1e-6);
        let next = acc.take();
        assert_eq!(next.frames, 0);
        assert_eq!(next.integration_time_us, 0);
        assert_eq!(next.quality, 0);
        assert_eq!(next.newest_frame_us, None);
    }

    #[test]
    fn missing_gyro_is_none_not_zero() {
        let mut acc = FlowAccumulator::new(1);
        acc.add(&estimate(1_000, 200, [0.01, 0.0], Some([0.01, 0.0, 0.0])));
        acc.add(&estimate(2_000, 200, [0.01, 0.0], None));
        assert_eq!(acc.take().gyro_rad, None);
        acc.add(&estimate(3_000, 200, [0.01, 0.0], Some([0.01, 0.0, 0.0])));
        assert!(acc.take().gyro_rad.is_some());
        acc.add(&estimate(4_000, 0, [0.0, 0.0], None));
        assert_eq!(acc.take().gyro_rad, None, "failed frame without gyro");
        acc.add(&estimate(5_000, 0, [0.0, 0.0], Some([0.3, 0.0, 0.0])));
        assert_eq!(acc.take().gyro_rad, Some([0.0; 3]), "nothing integrated");
        assert_eq!(acc.take().gyro_rad, None, "no frame at all");
    }

    #[test]
    fn quality_threshold_applies() {
        let mut acc = FlowAccumulator::new(150);
        acc.add(&estimate(1_000, 100, [0.01, 0.0], None));
        let w = acc.take();
        assert_eq!(w.integrated_frames, 0);
        assert_eq!(w.integration_time_us, 0);
        assert_eq!(w.quality, 100);
    }
}
