//! The per-frame seam: what a frame source delivers for one camera frame
//! ([`SensorFrame`]) and what turns it into one estimate
//! ([`FrameProcessor`]).

use super::flow::MotionField;
use super::time::Micros;
use super::{GyroSample, RangeSample};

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
